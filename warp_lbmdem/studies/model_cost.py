"""Model only what a scene requires, measured: the frozen-bed path against the full coupled loop.

:func:`frozen_vs_coupled` runs the default scene's bed twice with equal settings and to the
same convergence criterion:

* **frozen** (``particles.frozen = true``): voxelise once, fluid steps only (cells wholly inside
  grains become bounce-back nodes that the fluid kernel skips), no DEM step;
* **coupled** (``particles.frozen = false``): every fluid step re-voxelises the grains,
  reduces the hydrodynamic force and torque and runs n = ceil(Δt_LBM / Δt_DEM) DEM sub-steps.

The fluid viscosity is raised (default 5e-5 m²/s) because moving grains cannot use the gradient
scaling of the frozen path, and the gradient i = 0.1 is far below Terzaghi's i_c ≈ 1, so the
grains stay put and both runs must give the same k.  The returned dict holds the wall time of
each, the speed-up, k of each and their relative difference, and the counters (fluid steps,
DEM steps, voxelisations) that show which stages ran.
"""

import platform
import time

import numpy as np
import warp as wp

__all__ = ["frozen_vs_coupled", "format_report"]


def frozen_vs_coupled(packing=None, cells_per_diameter=6, viscosity=5e-5, gradient=0.1, max_steps=3000,
                      min_steps=500, convergence_tol=1e-3, check_interval=100, stiffness_scale=0.01, device=None,
                      extra=()):
    """Run the default scene's bed frozen and coupled with equal settings; returns a dict.

    packing : a :class:`~warp_lbmdem.packing.Packing` (or .npz path) shared by both runs
        (None: the default scene packs one, once).
    stiffness_scale : particles.stiffness_scale of both runs (the frozen path ignores it).  The
        packing generator deposits with E × 0.01, so the packed overlaps are in equilibrium only
        for that stiffness (as in the fluidization scene); at the full E the bed's initial overlaps
        push the grains apart (measured: grains moved 6 d50 and k was meaningless).
    extra : further ``key=value`` overrides applied to both runs.
    """
    from ..packing import Packing
    from ..scene import load_scene
    from ..simulation import Simulation

    device = wp.get_device(device)
    if isinstance(packing, str):
        packing = Packing.load(packing)
    common = ["fluid.solid_boundary=psm", f"domain.cells_per_diameter={cells_per_diameter}", f"fluid.kinematic_viscosity_m2_s={viscosity}",
              f"flow.hydraulic_gradient={gradient}", f"run.max_steps={max_steps}", f"run.min_steps={min_steps}",
              f"run.convergence_tol={convergence_tol}", f"run.check_interval={check_interval}",
              f"particles.stiffness_scale={stiffness_scale}", "run.output_frames=0"] + list(extra)
    out = {"device": device.alias, "device_name": device.name, "machine": f"{platform.machine()} "
           f"{platform.processor() or ''}".strip(), "cells_per_diameter": cells_per_diameter,
           "viscosity_m2_s": viscosity, "hydraulic_gradient": gradient, "stiffness_scale": stiffness_scale, "max_steps": max_steps,
           "convergence_tol": convergence_tol}
    for label, frozen in (("frozen", True), ("coupled", False)):
        t0 = time.perf_counter()
        sim = Simulation(load_scene("default", overrides=common + [f"particles.frozen={str(frozen).lower()}"]),
                         device=device, packing=packing)
        t_build = time.perf_counter() - t0
        packing = sim.packing
        x0 = None if frozen else sim.dem_state.position.numpy().astype(np.float64)
        res = sim.run()
        row = {"wall_time_s": res.wall_time_s, "build_time_s": t_build, "k_m_s": res.k_m_s,
               "steps": res.steps, "converged": res.converged, "counters": dict(res.counters),
               "lattice_gradient_scale": res.extra.get("lattice_gradient_scale", 1.0),
               "seconds_per_step": res.wall_time_s / max(res.steps, 1)}
        if not frozen:
            x1 = sim.dem_state.position.numpy().astype(np.float64)
            row["dem_substeps"] = sim.dem_substeps
            row["max_grain_displacement_d50"] = float(np.max(np.linalg.norm(x1 - x0, axis=1)) / sim.d50)
        out[label] = row
        out.setdefault("lattice", list(sim.shape))
        out.setdefault("grains", len(packing.radii))
    f, c = out["frozen"], out["coupled"]
    out["speedup"] = c["wall_time_s"] / f["wall_time_s"]
    out["speedup_per_step"] = c["seconds_per_step"] / f["seconds_per_step"]
    out["k_relative_difference"] = c["k_m_s"] / f["k_m_s"] - 1.0
    return out


def format_report(r):
    """Markdown table of a :func:`frozen_vs_coupled` result."""
    lines = ["| path | fluid steps | DEM steps | voxelisations | wall time (s) | s / step | k (m/s) |",
             "|---|---|---|---|---|---|---|"]
    for label in ("frozen", "coupled"):
        x = r[label]
        c = x["counters"]
        lines.append(f"| {label} | {c['fluid_steps']} | {c['dem_steps']} | {c['voxelisations']} | "
                     f"{x['wall_time_s']:.1f} | {x['seconds_per_step'] * 1e3:.1f} ms | {x['k_m_s']:.4e} |")
    lines.append("")
    lines.append(f"speed-up {r['speedup']:.1f}x (per step {r['speedup_per_step']:.1f}x), k differs by "
                 f"{100 * r['k_relative_difference']:+.2f} %")
    return "\n".join(lines)
