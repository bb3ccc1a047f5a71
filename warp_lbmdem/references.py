"""Closed-form references a run reports beside what it measures: the mass-median diameter of a
grading, Carman–Kozeny's k, a settling sphere's drag-law terminal velocity with its wall factor, and
the terminal (plateau) speed read from a sampled fall, the measured settling experiments of ten
Cate et al. (2002), E1-E4, with the comparison of a run's fall against them, and the dilute Stokes
drag of simple, body- and face-centred cubic sphere arrays (Hasimoto 1959; Sangani & Acrivos 1982)
with the lattice constants computed here by Ewald summation."""

import math
from pathlib import Path

import numpy as np

from .units import G

__all__ = ["mass_median_diameter", "carman_kozeny_k", "array_cell_edge", "array_drag_coefficient",
           "settling_reference", "terminal_velocity", "cubic_array_constant", "dilute_array_drag",
           "SETTLING_EXPERIMENTS", "settling_experiment", "match_settling_experiment", "largest_settling_speed",
           "compare_settling_history", "release_velocity_bbo"]

_DATA = Path(__file__).resolve().parent / "data"

# Measured settling experiments a settling_sphere scene is compared with when it reproduces one
# (sphere, fluid, box and release height within match_settling_experiment's tolerance): ten Cate et
# al. (2002), Phys. Fluids 14, 4012, experiments E1-E4, one sphere (d = 15 mm, 1120 kg/m³) released
# at rest 120 mm (8 d) above the floor of a 100 × 100 × 160 mm box, in four silicone oils.
# "max_velocity_m_s" is the largest settling speed the paper's Table 2 gives (u_max; the figures as
# waLBerla's SettlingSphere benchmark quotes them).  Where a digitised history is at hand ("file": the
# sphere's measured vertical velocity; "position_file": its gap to the floor), "window_s" is the span
# it is compared over (after the first samples, before the floor).  "history_checked": the velocity record
# is held to the 5 % target (validation) because its largest speed agrees with the paper's own u_max
# within 1 % (E3 −0.6 %, E4 +0.7 %); E1's and E2's records reach 6.4 % and 4.4 % above it, and are
# compared and reported only.
_TEN_CATE_BOX = {"diameter_m": 0.015, "solid_density_kg_m3": 1120.0, "box_m": (0.100, 0.100, 0.160),
                 "release_height_m": 0.1275}
SETTLING_EXPERIMENTS = {
    "ten_cate_2002_E1": dict(
        _TEN_CATE_BOX, fluid_density_kg_m3=970.0, dynamic_viscosity_pa_s=0.373, max_velocity_m_s=0.035986,
        source="ten Cate et al. (2002) experiment E1 (Re 1.5): u_max of their Table 2; velocity and position "
               "histories digitised by the SedFoam project",
        # The two digitised records disagree with each other and with u_max: the velocities plateau at
        # 3.76 cm/s (+4.6 % on u_max) and integrate to a fall of 8.1 d by 3.5 s (8.6 d by the record's
        # end) where 8.0 d were there to fall; the positions give 3.46 cm/s (−3.9 %).  They are compared and reported, and only u_max is
        # checked (validation.cases_moving).  The window ends at 2.5 s, more than 2 d above the floor in
        # both records, because the records place the slowing near the floor in time only to ~0.3 s.
        file="ten_cate_2002_E1.csv", position_file="ten_cate_2002_E1_position.csv",
        floor_time_s=4.1, window_s=(0.15, 2.5)),
    "ten_cate_2002_E2": dict(
        _TEN_CATE_BOX, fluid_density_kg_m3=965.0, dynamic_viscosity_pa_s=0.212, max_velocity_m_s=0.05718,
        source="ten Cate et al. (2002) experiment E2 (Re 4.1): u_max of their Table 2; velocity history "
               "digitised by the APES project",
        # the record plateaus 4.4 % above u_max (5.97 cm/s at 1.98 s) and integrates to a fall of 8.3 d
        # (8.0 d were there); the window ends where it is 2 d above the floor (1.73 s), as E1's
        file="ten_cate_2002_E2.csv", floor_time_s=2.5, window_s=(0.15, 1.7)),
    "ten_cate_2002_E3": dict(
        _TEN_CATE_BOX, fluid_density_kg_m3=962.0, dynamic_viscosity_pa_s=0.113, max_velocity_m_s=0.087269,
        source="ten Cate et al. (2002) experiment E3 (Re 11.6): u_max of their Table 2; velocity history "
               "digitised by the APES project",
        # the record's largest speed is 0.6 % below u_max, and it integrates to 8.2 d; the window ends
        # where it is 2 d above the floor (1.22 s)
        file="ten_cate_2002_E3.csv", floor_time_s=1.64, window_s=(0.15, 1.2), history_checked=True),
    "ten_cate_2002_E4": dict(
        _TEN_CATE_BOX, fluid_density_kg_m3=960.0, dynamic_viscosity_pa_s=0.058, max_velocity_m_s=0.12224,
        source="ten Cate et al. (2002) experiment E4 (Re 32): u_max of their Table 2; velocity history "
               "digitised by the Lethe project",
        file="ten_cate_2002_E4.csv", floor_time_s=1.09, window_s=(0.15, 1.05), history_checked=True),
}
# the largest speed is read from the sphere's displacement over this span (s), so that the ripple of
# its sampled velocity as it crosses lattice cells (about 1.4 % at 6-9 cells/d) does not lift it
SETTLING_MAX_SPAN_S = 0.1
# and only while the sphere is more than this many diameters above the floor, which slows it nearer
SETTLING_MAX_GAP_D = 1.0


def settling_experiment(name="ten_cate_2002_E4"):
    """One entry of SETTLING_EXPERIMENTS, with its digitised history where it has one: ``t_s`` and
    ``velocity_m_s`` (downward positive, m/s), and ``position_t_s`` and ``gap_m`` (the sphere's lowest
    point above the floor), read from warp_lbmdem/data."""
    exp = dict(SETTLING_EXPERIMENTS[name])
    exp["name"] = name
    if "file" in exp:
        data = _read_csv(exp["file"])
        exp["t_s"] = data[:, 0]
        exp["velocity_m_s"] = -data[:, 1] / 100.0  # the file: cm/s, downward negative
    if "position_file" in exp:  # a measured trajectory: the gap to the floor in diameters
        pos = _read_csv(exp["position_file"])
        exp["position_t_s"] = pos[:, 0]
        exp["gap_m"] = pos[:, 1] * exp["diameter_m"]
    return exp


def _read_csv(file):
    rows = [ln for ln in (_DATA / file).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return np.array([[float(x) for x in ln.split(",")] for ln in rows[1:]])  # rows[0]: the header


def match_settling_experiment(d, rho_s, rho_f, nu, box_m, release_height_m, rtol=0.005):
    """The name of the experiment a settling scene reproduces (every quantity within ``rtol``), or None."""
    for name, e in SETTLING_EXPERIMENTS.items():
        want = [e["diameter_m"], e["solid_density_kg_m3"], e["fluid_density_kg_m3"],
                e["dynamic_viscosity_pa_s"] / e["fluid_density_kg_m3"], *e["box_m"], e["release_height_m"]]
        have = [d, rho_s, rho_f, nu, *box_m, release_height_m]
        if all(h is not None and math.isfinite(h) and abs(h / w - 1.0) <= rtol for h, w in zip(have, want)):
            return name
    return None


def largest_settling_speed(t_s, gap_m, diameter_m, span_s=SETTLING_MAX_SPAN_S, min_gap_d=SETTLING_MAX_GAP_D):
    """The largest settling speed of a fall sampled at times ``t_s`` with the sphere's gap to the floor
    ``gap_m``: the displacement over ``span_s`` (the gap's change between the samples nearest
    t − span/2 and t + span/2, over their time apart), taken over spans whose both ends are more
    than ``min_gap_d`` diameters above the floor.  None if the fall never came that close to the
    floor (the largest speed may then still be ahead) or has no such span."""
    t = np.asarray(t_s, dtype=float)
    g = np.asarray(gap_m, dtype=float)
    if t.size < 3 or not np.all(np.isfinite(g)) or g.min() > min_gap_d * diameter_m:
        return None
    lo = np.searchsorted(t, t - 0.5 * span_s)  # the sample at or after t - span/2
    hi = np.minimum(np.searchsorted(t, t + 0.5 * span_s), t.size - 1)
    ok = (hi > lo) & (t[hi] - t[lo] >= 0.5 * span_s) & (g[lo] > min_gap_d * diameter_m) & (g[hi] > min_gap_d * diameter_m)
    if not ok.any():
        return None
    v = -(g[hi[ok]] - g[lo[ok]]) / (t[hi[ok]] - t[lo[ok]])
    return float(v.max())


def compare_settling_history(t_s, velocity_m_s, exp, gap_m=None):
    """A run's fall (times ``t_s`` after the release, downward speed ``velocity_m_s``, and the sphere's
    gap to the floor ``gap_m``, its lowest point above the floor) against a measured experiment
    (``settling_experiment``).

    The largest speed (``largest_settling_speed``: from the displacement, while more than a diameter
    above the floor) against the experiment's u_max; None if the run did not come within a diameter of
    the floor.  Where the experiment has a velocity history: over its window, the mean of model /
    experiment − 1 at the experiment's samples and the largest difference there as a fraction of u_max
    (only ``history_covered`` False if the run stopped before the window's end).  Where it has a
    trajectory too (three samples or more in the window): the largest difference
    of the gaps at the trajectory's samples in the window (in diameters), and the mean speed of a straight
    line through those samples (the run's gaps at the same times against the experiment's)."""
    t = np.asarray(t_s, dtype=float)
    w = np.asarray(velocity_m_s, dtype=float)
    if t.size < 3:
        return None
    d = exp["diameter_m"]
    if gap_m is None:  # the gap from the speed, released at rest at the experiment's height at t = 0
        tt, ww = (t, w) if t[0] <= 0.0 else (np.concatenate([[0.0], t]), np.concatenate([[0.0], w]))
        fall = np.concatenate([[0.0], np.cumsum(np.diff(tt) * 0.5 * (ww[1:] + ww[:-1]))])
        gap_m = exp["release_height_m"] - 0.5 * d - fall[tt.size - t.size:]
    g = np.asarray(gap_m, dtype=float)
    v_max = largest_settling_speed(t, g, d)
    if v_max is None:
        return None
    v_ref = exp["max_velocity_m_s"]
    out = {"experiment": exp["name"], "experiment_source": exp["source"],
           "max_velocity_m_s": v_max, "experiment_max_velocity_m_s": v_ref, "max_velocity_error": v_max / v_ref - 1.0,
           "max_velocity_rule": f"displacement over {SETTLING_MAX_SPAN_S:g} s, gap > {SETTLING_MAX_GAP_D:g} d"}
    if "t_s" in exp:
        te, ve = exp["t_s"], exp["velocity_m_s"]
        a, b = exp["window_s"]
        out["window_s"] = [a, b]
        out["history_covered"] = bool(t[-1] >= b)
        if not out["history_covered"]:  # stopped before the window's end: the largest speed alone
            return out
        sel = (te > a) & (te < b)
        wi = np.interp(te[sel], t, w)
        out.update({"history_max_velocity_m_s": float(ve[te < b].max()),
                    "history_mean_error": float(np.mean(wi / ve[sel] - 1.0)),
                    "history_largest_difference": float(np.max(np.abs(wi - ve[sel])) / v_ref),
                    "samples_compared": int(sel.sum())})
        tp, gp = exp.get("position_t_s"), exp.get("gap_m")
        sp = (tp > a) & (tp < b) if tp is not None else None
        if sp is not None and sp.sum() >= 3:
            gi = np.interp(tp[sp], t, g)
            s_run, s_exp = -np.polyfit(tp[sp], gi, 1)[0], -np.polyfit(tp[sp], gp[sp], 1)[0]
            out.update({"trajectory_largest_difference_d": float(np.max(np.abs(gi - gp[sp])) / d),
                        "trajectory_speed_m_s": float(s_run), "experiment_trajectory_speed_m_s": float(s_exp),
                        "trajectory_speed_error": float(s_run / s_exp - 1.0), "trajectory_samples": int(sp.sum())})
    return out


def release_velocity_bbo(t_s, diameter_m, solid_density_kg_m3, fluid_density_kg_m3, dynamic_viscosity_pa_s,
                         g=G, basset=True, dt_s=2e-4):
    """The speed (m/s) at times ``t_s`` of a sphere released from rest in an unbounded fluid, from the
    Basset–Boussinesq–Oseen equation: (m + m_f/2) dv/dt = (m − m_f) g − 3π μ d v (1 + 0.15 Re^0.687)
    − (3/2) d² √(π ρ_f μ) ∫₀ᵗ (dv/dτ) / √(t − τ) dτ (Schiller–Naumann's steady drag, Basset's history
    force), stepped at ``dt_s`` with the history integral's kernel integrated exactly over each step.
    A reference for the start of a fall, before the walls matter: at a finite Re the history force
    decays faster than Basset's kernel, so the equation's speed is the lower of the two there."""
    d, mu, rf = diameter_m, dynamic_viscosity_pa_s, fluid_density_kg_m3
    vol = math.pi * d**3 / 6.0
    m, mf = solid_density_kg_m3 * vol, rf * vol
    t_end = float(np.max(t_s))
    n = max(1, int(math.ceil(t_end / dt_s)))
    dt = t_end / n
    t = np.arange(n + 1) * dt
    v = np.zeros(n + 1)
    a = np.zeros(n)
    c_b = 1.5 * d * d * math.sqrt(math.pi * rf * mu) if basset else 0.0
    for k in range(n):
        re = rf * v[k] * d / mu
        drag = 3.0 * math.pi * mu * d * v[k] * _schiller_naumann(re)
        tk = t[k + 1]
        hist = c_b * float(np.dot(a[:k], 2.0 * (np.sqrt(tk - t[:k]) - np.sqrt(tk - t[1:k + 1])))) if k else 0.0
        a[k] = ((m - mf) * g - drag - hist) / (m + 0.5 * mf + c_b * 2.0 * math.sqrt(dt))  # this step's part implicit
        v[k + 1] = v[k] + a[k] * dt
    return np.interp(t_s, t, v)


def mass_median_diameter(d):
    """d50 as a sieve gives it: the diameter below which half the grains' mass lies."""
    d = np.sort(np.asarray(d, dtype=np.float64))
    m = np.cumsum(d**3)
    return float(np.interp(0.5 * m[-1], m, d))


def carman_kozeny_k(d_m, porosity, nu=1e-6, g=G):
    """Hydraulic conductivity (m/s) from Carman–Kozeny: K = d² n³ / (180 (1 − n)²), k = K g / ν."""
    K = d_m**2 * porosity**3 / (180.0 * (1.0 - porosity) ** 2)
    return K * g / nu


def duct_k(width_m, height_m, nu=1e-6, g=G, terms=50):
    """Hydraulic conductivity (m/s) of laminar flow in a rectangular duct of sides width × height (no
    slip on all four walls): the mean velocity of the Fourier-series solution (e.g. White, Viscous
    Fluid Flow, §3-3), U = G h²/(12 μ) [1 − (192 h / (π⁵ w)) Σ_{n odd} tanh(n π w / (2 h)) / n⁵] with
    h ≤ w, and k = U / i = g h² [...] / (12 ν)."""
    w, h = max(width_m, height_m), min(width_m, height_m)
    n = np.arange(1, 2 * terms, 2, dtype=np.float64)
    series = float(np.sum(np.tanh(n * math.pi * w / (2.0 * h)) / n**5))
    return g * h * h / (12.0 * nu) * (1.0 - 192.0 * h / (math.pi**5 * w) * series)


def array_cell_edge(radius_m, solid_fraction, spheres=1):
    """The edge L (m) of a cubic array's periodic cube holding ``spheres`` spheres of ``radius_m`` at
    ``solid_fraction``: spheres · (4/3)π a³ = φ L³."""
    return 2.0 * radius_m / (6.0 * solid_fraction / (math.pi * spheres)) ** (1.0 / 3.0)


def array_drag_coefficient(k_m_s, cell_m, radius_m, spheres, nu, g=G):
    """Zick & Homsy's drag coefficient K = F / (6π μ a V_d) of a sphere array from its hydraulic
    conductivity k: each of the cube's m spheres carries F = ρ g i L³ / m and V_d = k i, so
    K = g L³ / (6π ν a k m)."""
    return g * cell_m**3 / (6.0 * math.pi * nu * radius_m * k_m_s * spheres)


# primitive vectors of the cubic Bravais lattices (edge of the cubic cell 1; one sphere a primitive cell)
_CUBIC_PRIMITIVE = {"sc": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
                    "bcc": ((-0.5, 0.5, 0.5), (0.5, -0.5, 0.5), (0.5, 0.5, -0.5)),
                    "fcc": ((0.0, 0.5, 0.5), (0.5, 0.0, 0.5), (0.5, 0.5, 0.0))}
_CUBIC_CONSTANT = {}


def cubic_array_constant(arrangement, shells=8):
    """α of 1/K = 1 − α φ^{1/3} + φ + O(φ²), the dilute drag of a cubic array of spheres (Hasimoto 1959;
    Sangani & Acrivos 1982): the regular part at a sphere of the mean-free periodic Stokeslet of the
    lattice is −ξ/(6πμ V^{1/3}) (isotropic for a cubic lattice), and its trace is (2/μ) times the
    regular part φ₀ of the periodic Coulomb potential with a neutralising background, so
    α = −4π V^{1/3} φ₀ / (4π/3)^{1/3}, the lattice's Madelung constant in Wigner–Seitz units.
    φ₀ by Ewald summation (splitting η = √π / V^{1/3}, ``shells`` lattice shells a side in both sums:
    converged to 1e-12 at 8). Gives 1.760119 for "sc" (Hasimoto's 1.7601), 1.791859 "bcc", 1.791747 "fcc"."""
    key = (arrangement, int(shells))
    if key in _CUBIC_CONSTANT:
        return _CUBIC_CONSTANT[key]
    from math import erfc

    a = np.asarray(_CUBIC_PRIMITIVE[arrangement], dtype=np.float64)
    vol = abs(float(np.linalg.det(a)))
    b = 2.0 * math.pi * np.linalg.inv(a).T
    eta = math.sqrt(math.pi) / vol ** (1.0 / 3.0)
    r = np.arange(-shells, shells + 1)
    ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    ijk = ijk[np.any(ijk != 0, axis=1)].astype(np.float64)
    dist = np.linalg.norm(ijk @ a, axis=1)
    k2 = np.sum((ijk @ b) ** 2, axis=1)
    real = sum(erfc(eta * x) / (4.0 * math.pi * x) for x in dist)
    recip = float(np.sum(np.exp(-k2 / (4.0 * eta * eta)) / k2)) / vol
    phi0 = real + recip - eta / (2.0 * math.pi**1.5) - 1.0 / (4.0 * eta * eta * vol)
    alpha = -4.0 * math.pi * vol ** (1.0 / 3.0) * phi0 / (4.0 * math.pi / 3.0) ** (1.0 / 3.0)
    _CUBIC_CONSTANT[key] = alpha
    return alpha


def dilute_array_drag(solid_fraction, arrangement):
    """Zick & Homsy's K = F / (6π μ a V_d) of a dilute cubic array, 1 / (1 − α φ^{1/3} + φ) with α from
    :func:`cubic_array_constant` (the φ term is the spheres' finite size, the same for every lattice).
    The neglected O(φ²) terms are −1.5593 φ² + 3.9799 φ^{8/3} − … for the simple cubic array: 0.22 % of K
    at φ = 0.027 (the series then matches Zick & Homsy's 2.008 to 0.03 %), 0.01 % at φ = 0.008."""
    phi = float(solid_fraction)
    return 1.0 / (1.0 - cubic_array_constant(arrangement) * phi ** (1.0 / 3.0) + phi)


def _schiller_naumann(re):
    """Schiller–Naumann's factor on Stokes drag, 1 + 0.15 Re^0.687 (C_D = 24/Re times it)."""
    return 1.0 + 0.15 * re**0.687


def settling_reference(d, rho_s, rho_f, nu, g=G, box_width_m=None):
    """Terminal velocity of a sphere: Schiller–Naumann drag, C_D = 24/Re (1 + 0.15 Re^0.687)
    (within about 5 % of the standard drag curve for Re < 800), times the Di Felice (1996)
    wall factor ((1 − λ)/(1 − 0.33 λ))^α, α = (3.3 + 0.085 Re)/(1 + 0.1 Re), λ = d / D,
    written for a tube of diameter D and used here for a square box of side L with the
    area-equivalent diameter D = L √(4/π)."""
    w = (rho_s - rho_f) * g * d * d / (18.0 * rho_f * nu)  # Stokes start
    for _ in range(200):
        re = max(w * d / nu, 1e-12)
        cd = 24.0 / re * _schiller_naumann(re)
        w_new = math.sqrt(4.0 * (rho_s - rho_f) * g * d / (3.0 * rho_f * cd))
        if abs(w_new - w) < 1e-12 * w_new:
            break
        w = 0.5 * (w + w_new)
    re = w * d / nu
    factor = 1.0
    if box_width_m:
        lam = d / (box_width_m * math.sqrt(4.0 / math.pi))
        alpha = (3.3 + 0.085 * re) / (1.0 + 0.1 * re)
        for _ in range(50):  # the wall factor depends on the (wall-corrected) Reynolds number
            alpha = (3.3 + 0.085 * re) / (1.0 + 0.1 * re)
            factor = ((1.0 - lam) / (1.0 - 0.33 * lam)) ** alpha
            re = w * factor * d / nu
    return {"reference_velocity_m_s": w * factor, "unbounded_velocity_m_s": w, "wall_factor": factor,
            "reference_reynolds": w * factor * d / nu,
            "reference_source": "Schiller-Naumann drag + Di Felice (1996) wall factor"}


def terminal_velocity(steps, heights, velocities, dt, level=0.97):
    """Terminal (plateau) speed of a settling grain from its sampled height and vertical velocity.

    The instantaneous velocity jitters by a few per cent (the momentum of cells that change status
    at the grain's surface is booked in one step), so its largest sample overstates the terminal
    speed.  The plateau is the run of samples whose 3-sample running mean speed is at least
    ``level`` × its largest value (after the acceleration, before the floor); the terminal speed
    is the displacement over that window divided by its duration.  Fewer than 3 samples in the
    window: the largest sampled speed.
    """
    steps = np.asarray(steps, dtype=float)
    z = np.asarray(heights, dtype=float)
    speed = -np.asarray(velocities, dtype=float)
    n = speed.size
    out = {"terminal_velocity_peak_m_s": float(np.max(speed)) if n else float("nan")}
    smooth = np.convolve(speed, np.ones(3) / 3.0, mode="same") if n >= 3 else speed
    if n >= 3:
        smooth[0], smooth[-1] = speed[0], speed[-1]
    inside = np.flatnonzero(smooth >= level * np.max(smooth)) if n else np.array([], dtype=int)
    if inside.size and inside[-1] - inside[0] + 1 >= 3:
        a, b = int(inside[0]), int(inside[-1])
        w_t = float((z[a] - z[b]) / ((steps[b] - steps[a]) * dt))
        scatter = float(np.std(speed[a:b + 1]) / max(np.mean(speed[a:b + 1]), 1e-30))
        out.update(terminal_velocity_m_s=w_t, terminal_window_steps=[int(steps[a]), int(steps[b])],
                   terminal_velocity_scatter=scatter, terminal_velocity_estimator="plateau displacement")
    else:
        out.update(terminal_velocity_m_s=out["terminal_velocity_peak_m_s"], terminal_window_steps=None,
                   terminal_velocity_scatter=float("nan"), terminal_velocity_estimator="largest sample")
    return out
