"""Validation cases of the grain–fluid coupling (partially saturated cells, SPEC §4–§6).

Every function builds its case in lattice units (Δx = Δt = 1, ρ_f = 1), runs it and returns
a dict with the measured value(s), the reference and the relative error, so that the tests
and a ``lbmdem validate`` command share one implementation.

* :func:`solid_fraction_volume` — Σ ε of a sphere vs its volume, random sub-cell offsets;
* :func:`solid_fraction_symmetry` — mirror/permutation symmetry of ε about a cell corner or centre;
* :func:`solid_fraction_pair` / :func:`solid_fraction_periodic_wrap` — shared cells, periodic images;
* :func:`sc_array_zick_homsy` — simple cubic array vs Zick & Homsy (1982), read from the reference CSV;
* :func:`dragged_sphere` / :func:`spinning_sphere` — moving sphere in a periodic box vs Stokes ×
  Hasimoto (1959) periodic correction; rotlet torque 8πμa³Ω;
* :func:`momentum_exchange_conservation` — fluid + free particle total momentum;
* :func:`random_array_permeability` — random periodic hard-sphere array vs van der Hoef et al. (2005).
"""

import csv
import math
import time
from pathlib import Path

import numpy as np
import warp as wp

from ..coupling import PsmLattice, moving_surface_model_kw
from ..lbm import FluidModel, FluidSolver

__all__ = [
    "sphere_psm",
    "per_particle_volume",
    "solid_fraction_volume",
    "solid_fraction_symmetry",
    "solid_fraction_pair",
    "solid_fraction_periodic_wrap",
    "zick_homsy_table",
    "sc_array_zick_homsy",
    "hasimoto_K",
    "cubic_array_scene",
    "dragged_sphere",
    "spinning_sphere",
    "momentum_exchange_conservation",
    "van_der_hoef_permeability",
    "random_hard_sphere_array",
    "random_array_permeability",
]



def reference_dir():
    """The reference tables: $LBMDEM_REFERENCE_DIR if set, else the copies packaged with
    warp_lbmdem (warp_lbmdem/data, identical to the source study's shared/reference CSVs), so
    the validation runs from an installed package on any machine."""
    import os

    env = os.environ.get("LBMDEM_REFERENCE_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "data"


# ----------------------------------------------------------------------------- geometry
def _v3(a, device):
    return wp.array(np.asarray(a, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)


def sphere_psm(shape, centres, radii, subsamples=4, periodic=(True, True, True), velocities=None, omegas=None,
               device="cpu", tau=1.0, surface="psm", **model_kw):
    """A PSM fluid model of ``shape`` with spheres voxelised at ``centres`` (lattice units).

    surface : "psm", or "bounce_back" (Ladd's staircase of moving grains: moving_solids and no
    partially saturated weight, as particles.surface = "bounce_back" builds it).
    Returns (model, psm) with dx = dt = 1 (positions are in cells).
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    n = len(radii)
    model_kw = {**model_kw, **moving_surface_model_kw(surface)}
    model = FluidModel(shape=shape, tau=tau, psm=True, periodic=periodic, device=device, **model_kw)
    psm = PsmLattice(model, n, dx=1.0, dt=1.0, subsamples=subsamples, max_radius_m=float(radii.max()), surface=surface)
    d = model.device
    vel = np.zeros((n, 3)) if velocities is None else velocities
    om = np.zeros((n, 3)) if omegas is None else omegas
    psm.update(_v3(centres, d), _v3(vel, d), _v3(om, d), wp.array(radii.astype(np.float32), dtype=float, device=d))
    return model, psm


def per_particle_volume(psm):
    """Σ ε per particle (float64), from the compact cell list."""
    a = psm.arrays
    n_e = psm.entries_used()
    part = a.psm_particle.numpy()[:n_e]
    eps = a.psm_eps.numpy()[:n_e].astype(np.float64)
    out = np.zeros(psm.n)
    ok = part >= 0
    np.add.at(out, part[ok], eps[ok])
    return out


def solid_fraction_volume(cells_per_diameter=10, subsamples=4, n_offsets=8, seed=0, device="cpu"):
    """Σ ε Δx³ of one sphere at random sub-cell offsets vs (4/3)πa³.

    Returns dict(errors (relative, per offset), max_abs_error, subsamples, cells_per_diameter).
    """
    rng = np.random.default_rng(seed)
    a = 0.5 * cells_per_diameter
    n = int(math.ceil(2 * a)) + 4
    exact = 4.0 / 3.0 * math.pi * a**3
    errors = []
    for _ in range(n_offsets):
        c = np.full(3, n / 2.0) + rng.random(3)
        _, psm = sphere_psm((n, n, n), [c], [a], subsamples=subsamples, device=device)
        vol = float(psm.solid_fraction().astype(np.float64).sum())
        errors.append(vol / exact - 1.0)
    errors = np.array(errors)
    return {"errors": errors, "max_abs_error": float(np.max(np.abs(errors))), "subsamples": subsamples,
            "cells_per_diameter": cells_per_diameter, "reference": exact}


def solid_fraction_symmetry(radius=5.0, where="corner", subsamples=4, device="cpu"):
    """ε of a sphere centred on a cell corner (integer coordinates) or a cell centre (half-integer).

    Returns dict(mirror (max |ε − mirrored ε| over the three axes), permutation (max |ε − ε transposed|
    over the axis permutations), volume_error).
    """
    n = 2 * int(math.ceil(radius)) + 4
    c0 = n / 2.0 if where == "corner" else n / 2.0 + 0.5
    _, psm = sphere_psm((n, n, n), [[c0] * 3], [radius], subsamples=subsamples, device=device)
    eps = psm.solid_fraction().astype(np.float64)  # (z, y, x)
    # mirror about the plane x = c0: cell i ↔ cell 2 c0 − 1 − i
    m = int(round(2 * c0 - 1))
    idx = m - np.arange(n)
    valid = (idx >= 0) & (idx < n)
    mirror = 0.0
    for ax in range(3):
        sl = [slice(None)] * 3
        sl[ax] = np.arange(n)[valid]
        sl2 = [slice(None)] * 3
        sl2[ax] = idx[valid]
        mirror = max(mirror, float(np.max(np.abs(eps[tuple(sl)] - eps[tuple(sl2)]))))
        # the cells without a mirror image inside the box must be empty
        out = [slice(None)] * 3
        out[ax] = np.arange(n)[~valid]
        mirror = max(mirror, float(np.max(np.abs(eps[tuple(out)]), initial=0.0)))
    perm = max(float(np.max(np.abs(eps - np.transpose(eps, p)))) for p in
               [(1, 0, 2), (0, 2, 1), (2, 1, 0), (1, 2, 0), (2, 0, 1)])
    exact = 4.0 / 3.0 * math.pi * radius**3
    return {"mirror": mirror, "permutation": perm, "volume_error": float(eps.sum() / exact - 1.0),
            "where": where}


def solid_fraction_pair(radius=5.0, gap=-0.6, subsamples=4, device="cpu"):
    """Two spheres a surface gap ``gap`` (cells; negative = overlap) apart along a diagonal.

    Each particle's Σ ε must equal that of the same sphere voxelised alone; the cell field is
    min(Σ_p ε_p, 1). Returns dict(per_particle, alone, max_particle_diff, shared_cells, field_diff).
    """
    n = int(4 * radius + 10)
    c1 = np.array([n / 2.0 - radius * 0.6 - 0.13, n / 2.0 - 0.21, n / 2.0 + 0.37])
    direction = np.array([1.0, 0.4, -0.3])
    direction /= np.linalg.norm(direction)
    c2 = c1 + direction * (2 * radius + gap)
    _, psm = sphere_psm((n, n, n), [c1, c2], [radius, radius], subsamples=subsamples, device=device)
    pp = per_particle_volume(psm)
    alone = []
    fields = []
    for c in (c1, c2):
        _, p1 = sphere_psm((n, n, n), [c], [radius], subsamples=subsamples, device=device)
        alone.append(per_particle_volume(p1)[0])
        fields.append(p1.solid_fraction().astype(np.float64))
    both = psm.solid_fraction().astype(np.float64)
    expect = np.minimum(fields[0] + fields[1], 1.0)
    shared = int(np.sum((fields[0] > 0) & (fields[1] > 0)))
    return {"per_particle": pp, "alone": np.array(alone),
            "max_particle_diff": float(np.max(np.abs(pp - np.array(alone)))),
            "shared_cells": shared, "field_diff": float(np.max(np.abs(both - expect)))}


def solid_fraction_periodic_wrap(radius=5.0, subsamples=4, device="cpu"):
    """A sphere crossing the periodic faces (on all three axes) vs the same sphere in the interior.

    Returns dict(total_wrapped, total_inside, rel_diff, field_diff (max |ε_wrapped − rolled ε_inside|)).
    """
    n = int(2 * radius + 8)
    frac = np.array([0.31, 0.77, 0.52])
    inside = np.full(3, n // 2) + frac
    shift = n // 2  # integer shift: moves the centre to 'frac', next to the low faces
    wrapped = inside - shift
    _, p_in = sphere_psm((n, n, n), [inside], [radius], subsamples=subsamples, device=device)
    _, p_wr = sphere_psm((n, n, n), [wrapped], [radius], subsamples=subsamples, device=device)
    e_in = p_in.solid_fraction().astype(np.float64)
    e_wr = p_wr.solid_fraction().astype(np.float64)
    rolled = np.roll(e_in, shift=(-shift, -shift, -shift), axis=(0, 1, 2))
    t_in, t_wr = float(e_in.sum()), float(e_wr.sum())
    return {"total_wrapped": t_wr, "total_inside": t_in, "rel_diff": abs(t_wr / t_in - 1.0),
            "field_diff": float(np.max(np.abs(e_wr - rolled))), "per_particle": float(per_particle_volume(p_wr)[0])}


# ----------------------------------------------------------------------------- sphere arrays
def zick_homsy_table(path=None):
    """{solid fraction: K} from the reference CSV (Zick & Homsy 1982, simple cubic array)."""
    path = Path(path) if path else reference_dir() / "zick_homsy_sc.csv"
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(rows)
    return {float(r["solid_fraction"]): float(r["K"]) for r in reader}


def sc_array_zick_homsy(cells_per_diameter=16, solid_fractions=(0.125, 0.216, 0.343), tau=1.0, collision="trt",
                        psm_omega="particle", precision="fp32", device="cpu", **kw):
    """Simple cubic array (one PSM sphere per periodic cell, Guo force) vs Zick & Homsy's K.

    Returns dict(rows=[dict(phi, K, K_ref, error, K_force, force_vs_flux, cells, steps, seconds)], max_abs_error,
    max_force_vs_flux).
    """
    from .flows import sc_array_psm

    table = zick_homsy_table()
    rows = []
    for phi in solid_fractions:
        t0 = time.perf_counter()
        r = sc_array_psm(cells_per_diameter=cells_per_diameter, solid_fraction=phi, tau=tau, collision=collision,
                         precision=precision, psm_omega=psm_omega, device=device, **kw)
        k_ref = table[float(phi)]
        rows.append({"phi": phi, "K": r["K"], "K_ref": k_ref, "error": r["K"] / k_ref - 1.0, "K_force": r["K_force"],
                     "force_vs_flux": r["K_force"] / r["K"] - 1.0, "cells": r["cells"], "steps": r["steps"],
                     "seconds": time.perf_counter() - t0})
    return {"rows": rows, "max_abs_error": max(abs(r["error"]) for r in rows),
            "max_force_vs_flux": max(abs(r["force_vs_flux"]) for r in rows), "cells_per_diameter": cells_per_diameter}


# ----------------------------------------------------------------------------- moving spheres
def hasimoto_K(phi):
    """Dimensionless drag of a simple cubic array, dilute expansion (Hasimoto 1959; Sangani & Acrivos 1982):
    the lattice-sum series of references.dilute_array_drag with the simple cubic O(φ²) term."""
    from ..references import cubic_array_constant

    return 1.0 / (1.0 - cubic_array_constant("sc") * phi ** (1.0 / 3.0) + phi - 1.5593 * phi**2)


def cubic_array_scene(arrangement, solid_fraction, cells_per_diameter, precision="fp32", extra=()):
    """The scene sphere_array_sc as a simple, body- or face-centred array at a solid fraction and
    resolution, with the interpolated boundary (CLI), TRT τ 1, no output frames: the runs compared with
    references.dilute_array_drag (validate's cubic_arrays_dilute, tools/cubic_arrays.py)."""
    from ..scene import load_scene

    return load_scene("sphere_array_sc", [f"particles.arrangement='{arrangement}'",
                                          f"particles.solid_fraction={solid_fraction}",
                                          f"domain.cells_per_diameter={cells_per_diameter}",
                                          "fluid.solid_boundary='interpolated'", "fluid.tau=1.0",
                                          f"fluid.precision='{precision}'", "run.output_frames=0",
                                          "run.max_steps=200000"] + list(extra))


def dragged_sphere(box=32, radius=4.0, u=(0.004, 0.0, 0.0), tau=1.0, steps=3000, average=500, subsamples=4,
                   precision="fp32", psm_omega="particle", device="cpu", moving_solids=True, surface="psm"):
    """A sphere dragged at constant velocity through a fully periodic box of fluid at rest.

    The sphere is re-voxelised at its new position every step.  In a periodic box the drag
    would accelerate the fluid for ever; as in a periodic array (the frame of Zick & Homsy and
    Hasimoto), a uniform body force on the fluid (a mean pressure gradient) cancels the
    momentum the sphere gave the fluid in the previous step, so the mean fluid momentum stays
    ~0 and the flow becomes steady in the particle frame.  In that frame the superficial
    velocity is U_s = −U (1 − φ), and the reference drag is 6 π μ a |U_s| K_Hasimoto(φ).

    Returns dict(force (mean over the last ``average`` steps, lattice units), drag_along (F·Û, < 0
    means opposing the motion), reference (|F| expected), ratio (|F·Û| / reference), fluid_momentum
    (mean fluid velocity at the end), re (U d / ν), seconds).
    """
    t0 = time.perf_counter()
    n = int(box)
    u = np.asarray(u, dtype=np.float64)
    nu = (tau - 0.5) / 3.0
    # a nonzero placeholder compiles the Guo-forcing branch; the value is set every step
    model, psm = sphere_psm((n, n, n), [[n / 2.0] * 3], [radius], subsamples=subsamples, velocities=[u],
                            device=device, tau=tau, precision=precision, psm_omega=psm_omega,
                            body_force=(1e-30, 0.0, 0.0), moving_solids=moving_solids, surface=surface)
    d = model.device
    solver = FluidSolver(model)
    a_st, b_st = model.state(), model.state()
    vel = _v3(u, d)
    zero = _v3(np.zeros(3), d)
    rad = wp.array([radius], dtype=float, device=d)
    pos = np.full(3, n / 2.0)
    eps = psm.solid_fraction().astype(np.float64)
    fluid_weight = float(np.sum(1.0 - _nt_b(eps, tau)))
    if surface == "bounce_back":  # no partial weights: the fluid cells are those that are not placeholders
        fluid_weight = float(np.sum(model.flags.numpy() == 0))
    model.body_force = (0.0, 0.0, 0.0)
    hist = []
    for s in range(steps):
        solver.step(a_st, b_st, macro=(s == steps - 1), psm=psm.arrays)
        a_st, b_st = b_st, a_st
        f_lu, _ = psm.hydrodynamic_forces()
        f = f_lu.numpy()[0].astype(np.float64)
        hist.append(f)
        # the fluid got −f this step; the body force (weighted 1 − B per cell) takes it back next step
        g = f / fluid_weight
        model.body_force = tuple(float(x) for x in g)
        pos = pos + u
        psm.update(_v3(pos, d), vel, zero, rad, check=False)
    psm.check_overflow()
    solver.close()
    hist = np.array(hist)
    f_mean = hist[-average:].mean(axis=0)
    umag = float(np.linalg.norm(u))
    uhat = u / umag
    vol = 4.0 / 3.0 * math.pi * radius**3
    phi = vol / n**3
    ref = 6.0 * math.pi * nu * radius * umag * (1.0 - phi) * hasimoto_K(phi)
    _, mom = solver.totals(a_st)
    along = float(f_mean @ uhat)
    # the 'particle' variant makes the exchange alternate from step to step (the fluid inside the
    # sphere is reflected about U_p each step): compare means of consecutive step pairs
    pairs = 0.5 * (hist[-average:][0::2] + hist[-average:][1::2])
    drift = float(np.linalg.norm(pairs[0] - pairs[-1]) / max(abs(along), 1e-30))
    alternation = float(np.linalg.norm(hist[-1] - hist[-2]) / max(abs(along), 1e-30))
    return {"force": f_mean, "drag_along": along, "reference": ref, "ratio": abs(along) / ref,
            "fluid_mean_velocity": mom / n**3, "re": umag * 2 * radius / nu, "phi": phi, "K_hasimoto": hasimoto_K(phi),
            "drift": drift, "alternation": alternation, "history": hist, "seconds": time.perf_counter() - t0, "eps_total": float(eps.sum())}


def _nt_b(eps, tau):
    tm = tau - 0.5
    return eps * tm / ((1.0 - eps) + tm)


def spinning_sphere(box=32, radius=4.0, omega=(0.0, 0.0, 5e-4), tau=1.0, steps=2000, average=200, subsamples=4,
                    precision="fp32", psm_omega="particle", device="cpu", moving_solids=True, surface="psm"):
    """A sphere spinning in place in a periodic box: torque vs the rotlet 8 π μ a³ Ω.

    The periodic images change it by O(φ) (the rotlet's gradient at a neighbour, a³/L³); not
    corrected.  Returns dict(torque, torque_along (T·Ω̂, < 0 opposes the spin), reference, ratio, force).
    """
    t0 = time.perf_counter()
    n = int(box)
    om = np.asarray(omega, dtype=np.float64)
    nu = (tau - 0.5) / 3.0
    c = np.full(3, n / 2.0)
    model, psm = sphere_psm((n, n, n), [c], [radius], subsamples=subsamples, omegas=[om], device=device, tau=tau,
                            precision=precision, psm_omega=psm_omega, moving_solids=moving_solids, surface=surface)
    solver = FluidSolver(model)
    a_st, b_st = model.state(), model.state()
    tq, fs = [], []
    for s in range(steps):
        solver.step(a_st, b_st, macro=(s == steps - 1), psm=psm.arrays)
        a_st, b_st = b_st, a_st
        if s >= steps - average:
            f_lu, t_lu = psm.hydrodynamic_forces()
            tq.append(t_lu.numpy()[0].astype(np.float64))
            fs.append(f_lu.numpy()[0].astype(np.float64))
    solver.close()
    t_mean = np.mean(tq, axis=0)
    ohat = om / np.linalg.norm(om)
    ref = 8.0 * math.pi * nu * radius**3 * float(np.linalg.norm(om))
    along = float(t_mean @ ohat)
    tq = np.array(tq)
    pairs = 0.5 * (tq[0::2] + tq[1::2])
    drift = float(np.linalg.norm(pairs[0] - pairs[-1]) / abs(along))
    alternation = float(np.linalg.norm(tq[-1] - tq[-2]) / abs(along))
    return {"torque": t_mean, "torque_along": along, "reference": ref, "ratio": abs(along) / ref,
            "force": np.mean(fs, axis=0), "drift": drift, "alternation": alternation, "phi": 4.0 / 3.0 * math.pi * radius**3 / n**3,
            "seconds": time.perf_counter() - t0}


def momentum_exchange_conservation(box=16, radius=3.0, density_ratio=2.65, u_fluid=0.01, u_particle=(0.01, 0.004, 0.0),
                                   steps=500, tau=0.8, precision="fp64", subsamples=4, seed=1, psm_omega="source",
                                   device="cpu", moving_solids=False, virtual_mass=0.0, surface="psm"):
    """A free sphere and fluid in a closed, fully periodic box, no external force.

    The fluid starts at equilibrium with a random (zero-mean is not required) velocity field,
    the particle with ``u_particle``.  Each step: the fused step gives the fluid Σ B Ω e (this
    momentum is already in the stored post-collision populations that totals() sums); the
    particle gets the opposite, v += F_lu / m_lu, m_lu = ρ_s/ρ_f · (4/3)πa³; it moves and is
    re-voxelised.  Then P = P_fluid(stored) + m v must be constant.

    virtual_mass: C_v of the scenes' update (m + m_v) Δv = F + m_v Δv_prev, m_v = C_v V (fluid
    density 1); its terms telescope, so P + m_v Δv_last is what stays constant (the momentum "in
    flight"): max_rel_drift counts it, max_rel_drift_uncounted does not.
    surface: "psm", or "bounce_back" (Ladd's staircase, :func:`sphere_psm`; implies moving_solids).

    Returns dict(p0, p_end, max_rel_drift (max_t |P(t) − P(0)| / scale), scale (|m v_0| + Σ|ρ u| of the fluid),
    particle_momentum_change (|m v_end − m v_0| / scale: the exchange was not trivial), mass_drift).
    """
    t0 = time.perf_counter()
    n = int(box)
    rng = np.random.default_rng(seed)
    up = np.asarray(u_particle, dtype=np.float64)
    c = np.full(3, n / 2.0) + rng.random(3)
    model, psm = sphere_psm((n, n, n), [c], [radius], subsamples=subsamples, velocities=[up], device=device, tau=tau,
                            precision=precision, psm_omega=psm_omega, moving_solids=moving_solids, surface=surface)
    d = model.device
    # a smooth random velocity field (a few Fourier modes) plus a uniform part
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5,) * 3, indexing="ij")
    u = np.zeros((n, n, n, 3))
    for _ in range(6):
        k = rng.integers(-2, 3, size=3)
        ph = rng.random() * 2 * math.pi
        amp = rng.normal(size=3)
        u += amp * np.sin(2 * math.pi * (k[0] * x + k[1] * y + k[2] * z) / n + ph)[..., None]
    u = u_fluid * u / np.max(np.abs(u)) + rng.normal(size=3) * 0.3 * u_fluid
    rho = 1.0 + 0.001 * rng.standard_normal((n, n, n))
    solver = FluidSolver(model)
    a_st = model.state(rho=rho, u=u)
    b_st = model.state()
    m = density_ratio * 4.0 / 3.0 * math.pi * radius**3
    mass0, pf0 = solver.totals(a_st)
    mass0 = solver.totals(a_st, placeholders=True)[0]  # moving solids: the placeholders keep their fluid's mass
    p0 = pf0 + m * up
    scale = float(np.linalg.norm(m * up) + np.sum(np.linalg.norm(rho[..., None] * u, axis=-1)))
    scale = max(scale, 1e-30)
    v = up.copy()
    pos = c.copy()
    zero = _v3(np.zeros(3), d)
    rad = wp.array([radius], dtype=float, device=d)
    mv = float(virtual_mass) * 4.0 / 3.0 * math.pi * radius**3
    dv = np.zeros(3)
    drifts, raw, mass_drift, speeds = [], [], 0.0, []
    for s in range(steps):
        solver.step(a_st, b_st, psm=psm.arrays)
        a_st, b_st = b_st, a_st
        f_lu, _ = psm.hydrodynamic_forces()
        f = f_lu.numpy()[0].astype(np.float64)
        dv = (f + mv * dv) / (m + mv)
        v = v + dv
        pos = pos + v
        psm.update(_v3(pos, d), _v3(v, d), zero, rad, check=False)
        _, pf = solver.totals(a_st)
        mass = solver.totals(a_st, placeholders=True)[0]
        raw.append(float(np.linalg.norm(pf + m * v - p0)) / scale)
        drifts.append(float(np.linalg.norm(pf + m * v + mv * dv - p0)) / scale)
        speeds.append(float(np.linalg.norm(v)))
        mass_drift = max(mass_drift, abs(mass / mass0 - 1.0))
    psm.check_overflow()
    solver.close()
    return {"p0": p0, "p_end": pf + m * v, "max_rel_drift": max(drifts), "drift_history": np.array(drifts),
            "max_rel_drift_uncounted": max(raw), "virtual_mass": float(virtual_mass),
            "scale": scale, "particle_momentum_change": float(np.linalg.norm(m * (v - up))) / scale,
            "mass_drift": mass_drift, "speed_history": np.array(speeds),
            "max_speed_ratio": max(speeds) / max(float(np.linalg.norm(up)), 1e-30), "seconds": time.perf_counter() - t0, "precision": precision}


# ----------------------------------------------------------------------------- random arrays
def van_der_hoef_permeability(phi, d):
    """Permeability of a random monodisperse array, the LBM fit of van der Hoef, Beetstra & Kuipers (2005).

    K = (1 − φ) d² / (18 φ F),  F = 10 φ / (1 − φ)² + (1 − φ)² (1 + 1.5 √φ).
    """
    F = 10.0 * phi / (1.0 - phi) ** 2 + (1.0 - phi) ** 2 * (1.0 + 1.5 * math.sqrt(phi))
    return (1.0 - phi) * d * d / (18.0 * phi * F)


def random_hard_sphere_array(n_cells_fcc=3, solid_fraction=0.45, diameter=8.0, sweeps=200, seed=0):
    """A random periodic array of equal spheres: an equilibrium hard-sphere fluid, the kind of
    configuration van der Hoef et al. (2005) fitted (Monte Carlo from an FCC start, which melts
    below φ ≈ 0.494).

    N = 4 m³ spheres (m = n_cells_fcc) in a cube of integer side L (lattice units); the diameter is
    adjusted from ``diameter`` so that φ is exact for that L.  Returns dict(positions (N, 3),
    diameter, box, phi, acceptance, min_gap).
    """
    rng = np.random.default_rng(seed)
    m = int(n_cells_fcc)
    n = 4 * m**3
    vol_target = n * math.pi / 6.0 * diameter**3 / solid_fraction
    box = int(round(vol_target ** (1.0 / 3.0)))
    d = (6.0 * solid_fraction * box**3 / (math.pi * n)) ** (1.0 / 3.0)
    a = box / m
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.array([[i, j, k] for i in range(m) for j in range(m) for k in range(m)], dtype=float)
    pos = ((grid[:, None, :] + basis[None, :, :]).reshape(-1, 3) + 0.25) * a
    step = 0.15 * d
    d2 = d * d
    accepted = tried = 0
    for sweep in range(sweeps):
        acc_sweep = 0
        for i in rng.permutation(n):
            trial = pos[i] + rng.uniform(-step, step, 3)
            trial -= box * np.floor(trial / box)
            r = pos - trial
            r -= box * np.round(r / box)
            dist2 = np.einsum("ij,ij->i", r, r)
            dist2[i] = np.inf
            if np.all(dist2 >= d2):
                pos[i] = trial
                acc_sweep += 1
        accepted += acc_sweep
        tried += n
        # keep the acceptance near 40 %
        rate = acc_sweep / n
        step *= 1.1 if rate > 0.45 else (0.9 if rate < 0.35 else 1.0)
        step = min(step, 0.5 * d)
    r = pos[:, None, :] - pos[None, :, :]
    r -= box * np.round(r / box)
    dist = np.sqrt(np.einsum("ijk,ijk->ij", r, r)) + np.eye(n) * 1e9
    return {"positions": pos, "diameter": d, "box": box, "phi": n * math.pi / 6.0 * d**3 / box**3,
            "acceptance": accepted / tried, "min_gap": float(dist.min() - d), "count": n}


def random_array_permeability(n_cells_fcc=3, solid_fraction=0.45, cells_per_diameter=8.0, tau=1.0, collision="trt",
                              psm_omega="particle", precision="fp32", subsamples=4, seed=0, sweeps=200,
                              u_target=5e-4, tol=1e-5, max_steps=100000, device="cpu", boundary="psm",
                              interpolation="cli"):
    """Permeability of a frozen random periodic array (fully periodic box, Guo body force along x)
    vs van der Hoef et al. (2005) at the array's solid fraction.

    boundary : "psm" (partially saturated cells, wholly covered cells solid: the scenes' model of
        moving grains), "interpolated" (the sharp spheres with ``interpolation`` on their cut links,
        as fluid.solid_boundary = "interpolated" builds a frozen bed) or "bounce_back" (half-way).

    Monodisperse, so the Sauter mean diameter Σd³/Σd² is the diameter itself (reported as d32).
    K = ν U / g (lattice units², fluid density 1), U the superficial velocity (flux over the whole
    cross-section, fluid part of each cell: Σ ρu (1 − ε) / (N ρ̄)).
    Returns dict(K, K_ref, error, phi, phi_lattice, d32, count, box, steps, re, seconds).
    """
    from .flows import run_to_steady

    if boundary not in ("psm", "interpolated", "bounce_back"):
        raise ValueError(f"boundary must be 'psm', 'interpolated' or 'bounce_back', got {boundary!r}")
    t0 = time.perf_counter()
    arr = random_hard_sphere_array(n_cells_fcc, solid_fraction, cells_per_diameter, sweeps=sweeps, seed=seed)
    n = arr["box"]
    d = arr["diameter"]
    radii = np.full(arr["count"], 0.5 * d)
    d32 = float(np.sum((2 * radii) ** 3) / np.sum((2 * radii) ** 2))
    phi = arr["phi"]
    k_ref = van_der_hoef_permeability(phi, d32)
    nu = (tau - 0.5) / 3.0
    g = u_target * nu / k_ref  # aims at U ≈ u_target
    if boundary != "psm":
        from ..solid_links import sphere_links
        from .flows import _steady_superficial_x

        links = sphere_links((n, n, n), (True, True, True), arr["positions"], radii, device=device)
        model = FluidModel(shape=(n, n, n), tau=tau, collision=collision, precision=precision,
                           body_force=(g, 0.0, 0.0), device=device)
        model.set_solid_links(links, interpolation if boundary == "interpolated" else "none")
        U, steps, rules = _steady_superficial_x(model, links.solid, nu, tol, max_steps)
        K = nu * U / g
        return {"K": K, "K_ref": k_ref, "error": K / k_ref - 1.0, "phi": phi,
                "phi_lattice": float(links.solid.mean()), "d32": d32, "count": arr["count"], "box": n,
                "steps": steps, "re": U * d32 / nu, "U": U, "links": links.count, "rules": rules,
                "acceptance": arr["acceptance"], "min_gap": arr["min_gap"], "seconds": time.perf_counter() - t0}
    model, psm = sphere_psm((n, n, n), arr["positions"], radii, subsamples=subsamples, device=device, tau=tau,
                            collision=collision, precision=precision, psm_omega=psm_omega, body_force=(g, 0.0, 0.0))
    eps = psm.solid_fraction().astype(np.float64)
    # fixed grains: wholly covered cells are bounce-back nodes (as Simulation does for frozen beds)
    from ..coupling import FULLY_COVERED

    model.set_solid(eps >= FULLY_COVERED)
    solver = FluidSolver(model)
    interval = max(200, int(0.1 * d * d / nu))
    obs = lambda st: np.array([st.u.numpy()[:, 0].sum()])  # noqa: E731
    state, steps = run_to_steady(solver, model.state(), model.state(), tol=tol, interval=interval,
                                 max_steps=max_steps, observable=obs, psm=psm.arrays)
    rho = state.rho_numpy().astype(np.float64)
    ju = state.velocity_numpy()[..., 0].astype(np.float64) * rho
    U = float(np.sum(ju * (1.0 - eps)) / ju.size / np.mean(rho))
    solver.close()
    K = nu * U / g
    return {"K": K, "K_ref": k_ref, "error": K / k_ref - 1.0, "phi": phi, "phi_lattice": float(eps.sum()) / n**3,
            "d32": d32, "count": arr["count"], "box": n, "steps": steps, "re": U * d32 / nu, "U": U,
            "acceptance": arr["acceptance"], "min_gap": arr["min_gap"], "seconds": time.perf_counter() - t0}
