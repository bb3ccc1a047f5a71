"""Validation cases of the particle solver (SPEC §6) and of the packing generator.

Each function builds its case, runs it and returns a dict with the measured value(s) and the
reference, so that ``tests/test_dem.py``, ``tests/test_packing.py`` and ``lbmdem validate``
(:mod:`warp_lbmdem.validation`) share one implementation.

* :func:`hertz_theory` — peak overlap, peak force, contact duration of an elastic Hertz impact;
* :func:`run_impact` / :func:`wall_impact` — one sphere on a plane, stepped until the contact opens;
* :func:`hertz_wall_impact` — elastic impact: F_max, δ_max, t_c vs Hertz theory;
* :func:`restitution_wall` — rebound ratio vs the material's e;
* :func:`oblique_impact` — gross sliding: Δv_t = μ(1 + e)v_n, ω = 5Δv_t/(2R);
* :func:`packing_to_porosity` — :func:`warp_lbmdem.deposition.pack` to a target porosity, re-measured.
"""

import math
import time

import numpy as np

from ..dem import DEMSolver, Material, ParticleModel, Wall
from ..errors import LbmDemError

__all__ = [
    "hertz_theory",
    "run_impact",
    "wall_impact",
    "hertz_wall_impact",
    "restitution_wall",
    "oblique_impact",
    "packing_to_porosity",
]

NO_G = (0.0, 0.0, 0.0)


def hertz_theory(m_eff, r_eff, e_star, v):
    """Elastic Hertz impact at approach speed v: (δ_max, F_max, t_c)."""
    d_max = (15.0 * m_eff * v * v / (16.0 * e_star * math.sqrt(r_eff))) ** 0.4
    f_max = 4.0 / 3.0 * e_star * math.sqrt(r_eff) * d_max**1.5
    t_c = 2.9439 * d_max / v
    return d_max, f_max, t_c


def run_impact(model, state, solver, overlap_fn, max_steps):
    """Step until the contact has opened again; returns (max |F|, max overlap, contact time).

    Raises LbmDemError if the contact never started or did not end within max_steps.
    """
    f_max = d_max = 0.0
    n_contact = 0
    started = False
    d = 0.0
    for _ in range(max_steps):
        solver.step(state)
        d = overlap_fn(state.position.numpy())
        f = float(np.max(np.linalg.norm(state.force.numpy(), axis=1)))
        if d > 0.0:
            started = True
            n_contact += 1
            d_max = max(d_max, d)
            f_max = max(f_max, f)
        elif started:
            break
    if not (started and d <= 0.0):
        raise LbmDemError("contact did not end")
    return f_max, d_max, n_contact * solver.dt


def wall_impact(material, v, r=1e-3, vt=0.0, wall_material=None, steps_per_tc=200, omega=None, device="cpu",
                wall_kw=None):
    """A sphere of radius r hitting the plane z = 0 at normal speed v (tangential vt), no gravity.
    ``wall_kw``: more :class:`Wall` arguments (``rigid``, ``e``, ``mu``).

    Returns (model, state after the rebound, (δ_th, F_th, t_th), (F_max, δ_max, t_c measured)).
    """
    model = ParticleModel([r], material, walls=[Wall((0, 0, 0), (0, 0, 1), material=wall_material, **(wall_kw or {}))], gravity=NO_G,
                          device=device)
    e_star = model._wall_moduli[0][0]
    m = float(model.mass_np[0])
    d_max, f_max, t_c = hertz_theory(m, r, e_star, v)
    state = model.state([[0.0, 0.0, r + 0.2 * d_max]], velocities=[[vt, 0.0, -v]], angular_velocities=omega)
    solver = DEMSolver(model, dt=t_c / steps_per_tc, v_max=v)
    meas = run_impact(model, state, solver, lambda x: r - x[0, 2], 20 * steps_per_tc)
    return model, state, (d_max, f_max, t_c), meas


def hertz_wall_impact(v=0.5, r=1e-3, steps_per_tc=200, device="cpu"):
    """Elastic (e = 1) sphere on a plane: peak force, peak overlap, contact time and energy vs Hertz.

    Returns dict(force, force_ref, overlap, overlap_ref, duration, duration_ref, energy_ratio, rebound_ratio).
    """
    mat = Material(E=1e7, nu=0.3, mu=0.5, e=1.0, density=2650.0)
    model, state, (d_th, f_th, t_th), (f, d, t) = wall_impact(mat, v=v, r=r, steps_per_tc=steps_per_tc,
                                                              device=device)
    ke_ratio = state.kinetic_energy() / (0.5 * float(model.mass_np[0]) * v * v)
    return {"force": f, "force_ref": f_th, "overlap": d, "overlap_ref": d_th, "duration": t, "duration_ref": t_th,
            "energy_ratio": float(ke_ratio), "rebound_ratio": float(state.velocity.numpy()[0][2] / v),
            "state": state, "model": model}


def restitution_wall(e, v=0.5, r=1e-3, steps_per_tc=200, device="cpu"):
    """Rebound ratio v_out/v_in of a sphere on a plane (Hertz with calibrated damping) vs e."""
    mat = Material(E=1e7, nu=0.3, mu=0.5, e=e)
    _, state, _, _ = wall_impact(mat, v=v, r=r, steps_per_tc=steps_per_tc, device=device)
    return {"ratio": float(state.velocity.numpy()[0, 2] / v), "e": e}


def oblique_impact(mu=0.3, e=0.5, vn=0.5, vt=2.0, r=1e-3, steps_per_tc=200, device="cpu"):
    """Oblique impact in gross sliding: rebound, Coulomb tangential impulse and spin-up.

    Returns dict(vn_ratio (v_n,out / v_n), dvt (v_t lost), dvt_ref (μ(1 + e)v_n), dvt_ref_measured_e
    (μ(v_n + v_n,out)), omega (ω_y), omega_ref (5Δv_t/(2R)), omega_off_axis (max |ω_x|, |ω_z| / |ω_y|),
    slip (contact-point speed at the end, > 0 = still sliding)).
    """
    mat = Material(E=1e7, nu=0.3, mu=mu, e=e)
    _, state, _, _ = wall_impact(mat, v=vn, vt=vt, r=r, steps_per_tc=steps_per_tc, device=device)
    vel = state.velocity.numpy()[0].astype(np.float64)
    w = state.angular_velocity.numpy()[0].astype(np.float64)
    vn_out = float(vel[2])
    dvt = float(vt - vel[0])
    return {"vn_ratio": vn_out / vn, "e": e, "dvt": dvt, "dvt_ref": mu * (1.0 + e) * vn,
            "dvt_ref_measured_e": mu * (vn + vn_out), "omega": float(w[1]), "omega_ref": 5.0 * dvt / (2.0 * r),
            "omega_off_axis": float(max(abs(w[0]), abs(w[2])) / max(abs(w[1]), 1e-30)),
            "slip": float(vel[0] - w[1] * r), "velocity": vel, "angular_velocity": w}


def packing_to_porosity(target=0.40, n_particles=300, tolerance=0.01, seed=3, device="cpu", **pack_kw):
    """Pack a bed to a target porosity and measure it again independently from the returned geometry.

    Returns dict(porosity, remeasured, uncertainty, target, max_overlap, packing, seconds).
    """
    from ..deposition import pack
    from ..packing import measure_porosity

    t0 = time.perf_counter()
    p = pack(target, n_particles=n_particles, tolerance=tolerance, seed=seed, device=device, **pack_kw)
    n, _, _ = measure_porosity(p.positions, p.radii, p.region_lo, p.region_hi,
                               lateral_periodic=(pack_kw.get("lateral", "periodic") == "periodic"))
    return {"porosity": float(p.porosity), "remeasured": float(n), "uncertainty": float(p.porosity_uncertainty),
            "target": target, "max_overlap": float(p.parameters["max_overlap"]), "packing": p,
            "seconds": time.perf_counter() - t0}
