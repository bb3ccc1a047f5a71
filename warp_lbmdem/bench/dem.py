"""DEM benchmark: particle-steps per second and where the step time goes.

``bench_dem(n_particles)`` builds a confined bed: a jittered cubic lattice of Table-2 sand
(0.5-1.0 mm diameters, radii clipped so that the larger grains touch their lattice
neighbours with <= 1.2 % overlap) in a triply periodic box, gives the grains a random
velocity (2 cm/s) so the neighbour list is rebuilt now and then, and times
``DEMSolver.step`` (real stiffness, dt = 0.2 x Rayleigh step).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import warp as wp

from warp_lbmdem.dem import DEMSolver, Material, ParticleModel

__all__ = ["bench_dem"]


def _bed(n_particles: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    d_lo, d_hi = 0.5e-3, 1.0e-3
    radius = 0.5 * rng.uniform(d_lo, d_hi, n_particles)
    pitch = 0.56e-3  # below 90 % of the 0.5-1.0 mm diameters: ~5 lattice contacts per grain (dense)
    nx = max(4, int(round(n_particles ** (1.0 / 3.0))))
    ny = nx
    nz = max(4, int(math.ceil(n_particles / (nx * ny))))
    ii = np.arange(n_particles)
    ix, iy, iz = ii % nx, (ii // nx) % ny, ii // (nx * ny)
    x = np.stack([(ix + 0.5) * pitch, (iy + 0.5) * pitch, (iz + 0.5) * pitch], axis=1)
    x += rng.normal(scale=0.001e-3, size=x.shape)
    # keep lattice overlaps modest: shrink the radii that overlap a lattice neighbour too much
    radius = np.minimum(radius, 0.5 * pitch * 1.012)
    box_lo = (0.0, 0.0, 0.0)
    box_hi = (nx * pitch, ny * pitch, nz * pitch)
    return radius, x, box_lo, box_hi


def bench_dem(n_particles: int = 10_000, device=None, steps: int = 200, warmup: int = 10, seed: int = 0,
              graph: bool = True) -> dict:
    """Time ``steps`` DEM steps of an ``n_particles`` bed; returns a dict of figures.

    Keys: particles, steps, device, dt, particle_steps_per_s, steps_per_s, time_per_step_s,
    contacts_per_particle, wall_contacts, rebuilds, time_per_step_split_s (neighbours,
    contacts, integrate), fraction_split."""
    from ..memory_plan import check_dem

    wp.init()
    device = wp.get_device(device)
    check_dem(n_particles, device)  # refused before anything is allocated
    radius, x, box_lo, box_hi = _bed(int(n_particles), seed)
    mat = Material(E=6.1e8, nu=0.4, mu=0.5, e=0.3, density=2650.0)
    model = ParticleModel(radius, mat, box_lo=box_lo, box_hi=box_hi, periodic=(True, True, True),
                          gravity=(0, 0, 0), device=device)
    rng = np.random.default_rng(seed + 1)
    v = rng.normal(scale=0.02, size=x.shape)
    state = model.state(x, velocities=v, overlap_tolerance=0.2)
    solver = DEMSolver(model, v_max=1.0)
    for _ in range(warmup):
        solver.step(state)
    wp.synchronize_device(device)
    builds0 = state.contacts.builds
    # headline: no synchronisation inside the loop; on CUDA the steps replay from a graph
    # (DEMSolver.advance: chunks of `chunk` steps, the neighbour-list decision on the device)
    graphed = bool(graph and device.is_cuda)
    chunk = min(steps, 50)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solver.advance(state, chunk, graphs=graphed, chunk=chunk)  # warm-up: capture, first launch
    graph_error = next((str(w.message) for w in caught if "graph" in str(w.message)), None)
    graphed = graphed and not solver._graph_broken
    wp.synchronize_device(device)
    reps = max(1, steps // chunk)
    t0 = time.perf_counter()
    solver.advance(state, reps * chunk, graphs=graphed, chunk=chunk)
    wp.synchronize_device(device)
    wall_time = time.perf_counter() - t0
    rebuilds = state.contacts.builds - builds0
    steps_timed = reps * chunk
    # split: a second, shorter run with a synchronisation around each stage (slower in total)
    timers: dict = {}
    split_steps = max(1, min(steps_timed, 50))
    for _ in range(split_steps):
        solver.step(state, timers=timers)
    wp.synchronize_device(device)
    cc = state.contact_count.numpy()
    contacts, walls = int(cc[0]), int(cc[1])
    split = {k: timers[k] / split_steps for k in ("neighbours", "contacts", "integrate")}
    total = sum(split.values())
    steps = steps_timed
    return {
        "benchmark": "dem",
        "device_name": device.name,
        "particles": int(n_particles),
        "steps": int(steps),
        "device": str(device),
        "dt": solver.dt,
        "particle_steps_per_s": n_particles * steps / wall_time,
        "steps_per_s": steps / wall_time,
        "time_per_step_s": wall_time / steps,
        "contacts_per_particle": 2.0 * contacts / n_particles,
        "wall_contacts": walls,
        "rebuilds": int(rebuilds),
        "graph": graphed,
        "graph_error": graph_error,
        "time_per_step_split_s": split,
        "fraction_split": {k: v / total for k, v in split.items()} if total > 0 else {},
    }


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(bench_dem(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000), indent=2))
