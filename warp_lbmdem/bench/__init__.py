"""Benchmarks (``lbmdem bench …``): timed with warm-up and device synchronisation.

Numbers are printed and returned as dicts; nothing here asserts a speed.
"""

import math
import time

import numpy as np
import warp as wp

from ..lbm import FluidModel, FluidSolver

__all__ = ["copy_bandwidth", "bench_lbm", "bench_coupled", "bench_fluidization", "bench_gradient", "coupled_scenes",
           "fluidization_scene", "format_table", "moving_step_bytes"]


def copy_bandwidth(device, nbytes=1 << 30, repeats=20):
    """Device-to-device copy bandwidth in GB/s, counting bytes read plus bytes written."""
    device = wp.get_device(device)
    if device.is_cpu:
        nbytes = min(nbytes, 1 << 28)
    n = nbytes // 4
    a = wp.empty(n, dtype=wp.float32, device=device)
    b = wp.empty(n, dtype=wp.float32, device=device)
    a.fill_(1.0)
    wp.copy(b, a)
    wp.synchronize_device(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return 2.0 * n * 4 / t / 1e9


def kernel_resources(solver, macro=False):
    """Registers and local (spill) bytes per thread of the solver's step kernel on CUDA, else {}; with
    the split moving-grain step (``FluidSolver.moving_split``) the plain kernel's, and each grain
    kernel's as ``<part>_kernel_*`` (part: grain, or psm and covered)."""
    if not solver.device.is_cuda:
        return {}
    p = wp.get_cuda_kernel_properties(solver._kernels[bool(macro)], device=solver.device)
    out = {"kernel_registers": int(p["register_count"]), "kernel_local_bytes": int(p["local_memory_size"])}
    for part, kernel in getattr(solver, "_grain_kernels", {}).get(bool(macro), []):
        p = wp.get_cuda_kernel_properties(kernel, device=solver.device)
        out.update({f"{part}_kernel_registers": int(p["register_count"]),
                    f"{part}_kernel_local_bytes": int(p["local_memory_size"])})
    return out


def moving_step_bytes(sim):
    """The cells of a moving-grain lattice by what the fluid step does with them, and the bytes a step
    of the split kernels moves (docs/performance.md, "The moving-grain step on paper"), counted on the
    host from the current compact list and flags.

    plain: no partially saturated entry (the lean kernel); placeholder: an entry wholly inside a grain
    (flag 2 or 4); psm: the other entries, of which wall_link have a placeholder among their 18
    neighbours and multi_grain more than one grain slot in use.  Bytes (DRAM, each array element once;
    the neighbours' flags and entries and the grains' kinematics are counted as cache hits), for the
    default split (plain kernel, and one grain kernel each over the placeholders and the other
    entries): a lattice cell 4 (``psm_index``, the plain kernel's test), a slot of each list's fixed
    capacity 4 (``grain_cells``, ``covered_cells``), a plain cell 2·19·s (s: bytes of a stored
    population), a placeholder 2·19·s + 4 (its entry) + 1 (flag) + 4 (slot 0's grain) + 48 (the four
    slots' exchange, written), a partially saturated cell 2·19·s + 4 + 1 + 32 (four slots' grain and
    ε) + 48; the force reduction 68 per entry (cell, grains, exchange)."""
    m = sim.fluid_model
    psm = sim.psm
    nx, ny, nz = m.shape
    s = m.bytes_per_cell_update // (2 * 19)  # a stored population's bytes
    n_e = psm.entries_used()
    a = psm.arrays
    cells = a.psm_cell.numpy()[:n_e]
    part = a.psm_particle.numpy()[:n_e]
    eps = a.psm_eps.numpy()[:n_e]
    flags = m.flags.numpy()
    covered = np.isin(flags, (2, 4))
    placeholder = covered[cells]
    cov3 = covered.reshape(nz, ny, nx)
    near = np.zeros_like(cov3)
    from ..kernels.lattice import E

    for e in E[1:]:
        sh = cov3
        for axis, d in ((2, e[0]), (1, e[1]), (0, e[2])):
            if d:
                sh = np.roll(sh, d, axis=axis)
                if not m.periodic[2 - axis]:  # no wrap through a wall or a face
                    idx = [slice(None)] * 3
                    idx[axis] = slice(0, 1) if d > 0 else slice(-1, None)
                    sh[tuple(idx)] = False
        near |= sh
    psm_cells = ~placeholder
    wall = near.reshape(-1)[cells] & psm_cells
    multi = (np.sum((part >= 0) & (eps > 0), axis=1) > 1) & psm_cells
    n_ph = int(placeholder.sum())
    n_ps = int(psm_cells.sum())
    n_plain = m.cell_count - n_e
    pops = 2 * 19 * s
    fluid = 4 * m.cell_count + 8 * psm.capacity + n_plain * pops + n_ph * (pops + 57) + n_ps * (pops + 85)
    return {"plain_cells": n_plain, "placeholder_cells": n_ph, "psm_partial_cells": n_ps,
            "psm_wall_link_cells": int(wall.sum()), "psm_multi_grain_cells": int(multi.sum()),
            "fluid_bytes_per_step": int(fluid), "force_bytes_per_step": int(68 * n_e)}


def _time_steps(solver, a, b, steps, graph):
    """Median seconds per step over a few repeats of `steps` steps (pairs a→b→a)."""
    device = solver.device
    pairs = max(1, steps // 2)
    if graph and device.is_cuda:
        wp.capture_begin(device)
        try:
            for _ in range(pairs):
                solver.step(a, b)
                solver.step(b, a)
        finally:
            g = wp.capture_end(device)
        run = lambda: wp.capture_launch(g)  # noqa: E731
    else:
        def run():
            for _ in range(pairs):
                solver.step(a, b)
                solver.step(b, a)
    run()  # warm-up (and module load)
    wp.synchronize_device(device)
    times = []
    for _ in range(3 if device.is_cuda else 1):
        t0 = time.perf_counter()
        run()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / (2 * pairs)


def bench_lbm(size=64, steps=20, collision="trt", precision="fp32", device=None, threads=None, graph=True,
              comm="auto", weak=False):
    """Empty periodic box of size³ cells: MLUPS, bytes per cell update, GB/s and copy-bandwidth fraction.

    On several MPI ranks (``comm``; "auto": MPI.COMM_WORLD under mpiexec) the box is split in z-slabs
    (:mod:`warp_lbmdem.distributed`): strong scaling (the size³ box over the ranks) or, with ``weak``, a
    box of size × size × (size · ranks) (a size³ block a rank).  The time of a step is the slowest
    rank's; the row adds the rank count, the halo bytes a rank moves a step, their ratio to the step's
    own bytes, and the exchange's share of a step (the exchange timed alone)."""
    device = wp.get_device(device)
    if comm == "auto":
        from ..distributed import world

        comm = world()
    ranks = comm.Get_size() if comm is not None else 1
    nz = size * ranks if (weak and ranks > 1) else size
    from ..memory_plan import check_box

    check_box((size, size, nz), precision, device, ranks=ranks)  # refused before anything is allocated
    kw = dict(shape=(size, size, nz), tau=0.8, collision=collision, precision=precision, device=device)
    slab = None
    if ranks > 1:
        from ..distributed import DistributedFluidSolver, Slab

        slab = Slab(nz, ranks, comm.Get_rank(), periodic_z=True)
        model = FluidModel(**slab.model_kwargs(kw))
        solver = DistributedFluidSolver(model, slab, comm, threads=threads)
        graph = False  # the MPI exchange cannot be captured
    else:
        model = FluidModel(**kw)
        solver = FluidSolver(model, threads=threads)
    rng = np.random.default_rng(0)
    u0 = rng.uniform(-0.01, 0.01, size=(nz, size, size, 3))  # never time on zeros
    if slab is not None:
        u0 = slab.local_slice(u0)
    a, b = model.state(u=u0), model.state()
    solver.step(a, b)
    wp.synchronize_device(device)
    if comm is not None:
        comm.Barrier()
    t = _time_steps(solver, a, b, steps, graph)
    halo_t = 0.0
    if slab is not None:
        from mpi4py import MPI

        t = comm.allreduce(t, op=MPI.MAX)
        comm.Barrier()
        reps = max(4, steps)
        t0 = time.perf_counter()
        for _ in range(reps):
            solver.exchange.exchange(a)
        wp.synchronize_device(device)
        halo_t = comm.allreduce((time.perf_counter() - t0) / reps, op=MPI.MAX)
    cells = size * size * nz
    bpc = model.bytes_per_cell_update
    mlups = cells / t / 1e6
    gbs = mlups * 1e6 * bpc / 1e9
    out = {
        "benchmark": "lbm",
        "device": device.alias,
        "device_name": device.name,
        "size": size,
        "shape": [size, size, nz],
        "cells": cells,
        "steps": steps,
        "collision": collision,
        "precision": precision,
        "threads": solver.threads,
        "ranks": ranks,
        "seconds_per_step": t,
        "mlups": mlups,
        "bytes_per_cell_update": bpc,
        "achieved_gb_s": gbs,
    }
    if slab is not None:
        from ..distributed import comm_ratio

        block = max(b1 - b0 for b0, b1 in zip(slab.bounds[:-1], slab.bounds[1:]))
        out.update({"scaling": "weak" if weak else "strong", "halo_path": solver.exchange.path,
                    "halo_bytes_per_step_per_rank": int(solver.exchange.bytes_per_step),
                    "halo_to_step_bytes": comm_ratio(size, size, block, precision),
                    "halo_seconds_per_step": halo_t, "halo_fraction_of_step": halo_t / t if t else float("nan")})
    out.update(kernel_resources(solver))
    if device.is_cuda:
        bw = copy_bandwidth(device)
        out["copy_bandwidth_gb_s"] = bw
        out["fraction_of_copy_bandwidth"] = gbs / bw
    solver.close()
    return out


def format_table(rows):
    """Plain-text tables of benchmark dicts: one table per benchmark kind (its own columns)."""
    if isinstance(rows, dict):
        rows = [rows]
    groups = {}
    for r in rows:
        groups.setdefault(r.get("benchmark", "?"), []).append(r)
    return "\n\n".join(_one_table(g) for g in groups.values())


def _one_table(rows):
    keys = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    cells = [[_fmt(r.get(k, "")) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = "  ".join(k.ljust(w) for k, w in zip(keys, widths))
    out = [line, "-" * len(line)]
    for c in cells:
        out.append("  ".join(v.ljust(w) for v, w in zip(c, widths)))
    return "\n".join(out)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _timed_steps(sim, steps):
    """(seconds per step with no synchronisation inside the loop — graphs on CUDA —, graph
    replays used, seconds per stage from a second run synchronised around each stage).

    The warm-up runs two pairs, so both of ``advance``'s graphs (a pair ending with or without the
    macroscopic fields) are captured before the clock starts; the timed run is repeated and its
    median taken, as ``bench_lbm`` does.  A capture inside the timed runs is an error."""
    sim.advance(4)  # warm-up: module load, neighbour lists, the capture of both graphs
    sim.advance(4)
    wp.synchronize_device(sim.device)
    replays = sim.graph_replays
    captures = sim.graph_captures
    steps = max(2, steps - steps % 2)
    times = []
    for _ in range(3 if sim.device.is_cuda else 1):
        t0 = time.perf_counter()
        sim.advance(steps)
        wp.synchronize_device(sim.device)
        times.append((time.perf_counter() - t0) / steps)
    if sim.graph_captures != captures:
        raise RuntimeError(f"bench: {sim.graph_captures - captures} graph capture(s) inside the timed steps")
    replays = (sim.graph_replays - replays) // len(times)
    timers = {}
    n_split = max(2, min(steps, 20))
    for _ in range(n_split):
        sim.step(timers=timers)
    return float(np.median(times)), replays, {k: v / n_split for k, v in timers.items()}


#: the coupled bench's fluid viscosity at 8 cells per d50 (m²/s), raised from water's so that the moving bed
#: runs at the physical head without gradient scaling; at N cells per d50 it is scaled by 8 / N, which keeps
#: the lattice's density difference (∝ (Δx / ν)²) that of the 8 cells/d50 bed
COUPLED_VISCOSITY_8 = 5e-5


def bench_gradient(scene, packing=None, margin=4.0):
    """The hydraulic gradient a bench drives ``scene`` with, found before anything is allocated: the scene's
    (its first ``flow.gradient_steps`` entry, else ``flow.hydraulic_gradient``), raised where the lattice
    density difference it gives would be below ``margin`` times the floor that ``fluid.precision`` resolves
    (:data:`~warp_lbmdem.units.MIN_LATTICE_DRIVE`; the margin covers the estimate of a bed not yet packed).
    In the Darcy regime neither k nor the step's cost depends on it.  Returns (gradient, density difference)."""
    from ..memory_plan import _bed_geometry
    from ..units import MIN_LATTICE_DRIVE, LatticeUnits

    f = scene.fluid
    geo = _bed_geometry(scene, packing)
    units = LatticeUnits.from_grain(geo.d_ref, scene.domain.cells_per_diameter, nu=f.kinematic_viscosity_m2_s,
                                    tau=f.tau, rho=f.density_kg_m3)
    bed_cells = math.ceil(geo.z_extent / units.dx)
    steps = scene.flow.gradient_steps
    i0 = float(steps[0]) if steps else float(scene.flow.hydraulic_gradient)
    drho = units.density_difference_for_gradient(i0, bed_cells)
    floor = margin * MIN_LATTICE_DRIVE[f.precision][0]
    if drho >= floor:
        return i0, drho
    return i0 * floor / drho, floor


def coupled_scenes(cells_per_diameter=8, packing=None, viscosity=None, bed="both", storage="auto",
                   solid_boundary="interpolated"):
    """The scenes ``bench coupled`` runs, resolved and checked without allocating: a list of
    ("frozen" | "moving", scene).  ``viscosity`` (m²/s): default :data:`COUPLED_VISCOSITY_8` × 8 /
    ``cells_per_diameter``; each scene's gradient is :func:`bench_gradient`'s."""
    if bed not in ("both", "frozen", "moving"):
        raise ValueError(f"bench coupled: bed must be 'both', 'frozen' or 'moving', got {bed!r}")
    from ..scene import SCHEMA, load_scene

    storages = [x.strip() for x in str(storage).split(",") if x.strip()]
    choices = SCHEMA["fluid.storage"].choices
    for x in storages:  # all of them before the first row runs
        if x not in choices:
            raise ValueError(f"bench coupled: storage must be one of {choices} (or a comma list), got {x!r}")

    boundaries = [x.strip().partition(":")[::2] for x in str(solid_boundary).split(",") if x.strip()]
    rules = SCHEMA["fluid.interpolation"].choices
    for b, rule in boundaries:
        x = f"{b}:{rule}" if rule else b
        if b not in SCHEMA["fluid.solid_boundary"].choices or (rule and (b != "interpolated" or rule not in rules)):
            raise ValueError(f"bench coupled: solid_boundary must be one of {SCHEMA['fluid.solid_boundary'].choices} "
                             f"(interpolated:RULE with RULE one of {rules} for the interpolation; or a comma list), "
                             f"got {x!r}")
    if viscosity is None:
        viscosity = COUPLED_VISCOSITY_8 * 8.0 / float(cells_per_diameter)
    common = [f"domain.cells_per_diameter={cells_per_diameter}", f"fluid.kinematic_viscosity_m2_s={viscosity}"]

    def driven(overrides):
        scene = load_scene("default", overrides=common + overrides)
        i, _ = bench_gradient(scene, packing)
        return scene.with_overrides({"flow.hydraulic_gradient": i}) if i != scene.flow.hydraulic_gradient else scene

    out = []
    if bed != "moving":
        for b, rule in boundaries:  # (boundary, interpolation rule or "")
            extra = [f"fluid.interpolation={rule}"] if rule else []
            for x in storages:
                out.append(("frozen", driven(extra + [f"fluid.storage={x}", f"fluid.solid_boundary={b}"])))
    if bed != "frozen":
        out.append(("moving", driven(["particles.frozen=false"])))
    return out


def bench_coupled(cells_per_diameter=8, steps=20, device=None, packing=None, viscosity=None, bed="both",
                  storage="auto", solid_boundary="interpolated"):
    """Packed bed (the default scene's 300-grain sand, n = 0.40): two rows.

    frozen: fluid-only path around a frozen bed — fluid-cell updates per second (cells wholly
    inside grains are skipped) against the same lattice as an empty periodic box;
    moving: the fully coupled loop on the same bed — seconds per fluid step split into
    voxelise, fluid, forces and DEM sub-steps.  The fluid viscosity is raised (``viscosity``)
    so that the moving bed runs at the physical head without gradient scaling.
    ``bed``: "both", "frozen" or "moving" (which rows to run).
    ``storage``: the frozen bed's ``fluid.storage`` ("auto", "lattice", "fluid"), or several joined by
    commas, one frozen row each on the same packing and empty box.
    ``solid_boundary``: the frozen bed's ``fluid.solid_boundary``, ``interpolated:RULE`` for one
    ``fluid.interpolation`` (or a comma list: a row for each storage and boundary).
    The scenes, their viscosity and drive are :func:`coupled_scenes`'; each row names its gradient.
    """
    from ..packing import Packing

    if isinstance(packing, str):
        packing = Packing.load(packing)
    scenes = coupled_scenes(cells_per_diameter, packing, viscosity, bed, storage, solid_boundary)
    device = wp.get_device(device)
    rows = []
    empty = None
    for what, scene in scenes:
        if what == "frozen":
            rows.append(_bench_frozen(scene, device, packing, steps, empty))
            packing = packing or rows[-1]["_packing"]
            empty = rows[-1]["empty_box_mlups"]
        else:
            rows.append(_bench_moving(scene, device, packing, steps))
        rows[-1].update(hydraulic_gradient=scene.flow.hydraulic_gradient,
                        kinematic_viscosity_m2_s=scene.fluid.kinematic_viscosity_m2_s)
    for r in rows:
        r.pop("_packing", None)
    return rows


def _bench_frozen(scene, device, packing, steps, empty_mlups=None):
    from ..simulation import Simulation

    sim = Simulation(scene, device=device, packing=packing)
    packing = sim.packing
    t, replays, _ = _timed_steps(sim, steps)
    m = sim.fluid_model
    cells = m.cell_count
    fluid_cells = int(cells - m.solid.sum())
    if empty_mlups is None:
        empty_mlups = bench_lbm(size=int(round(cells ** (1 / 3))), steps=steps, device=device)["mlups"]
    return {"benchmark": "coupled_frozen", "device": device.alias, "device_name": device.name,
            "lattice": list(sim.shape), "cells": cells, "fluid_cells": fluid_cells, "grains": len(packing.radii),
            "storage": m.storage, "f_bytes_per_state": int(sim.fluid_state.f.capacity),
            "solid_boundary": scene.fluid.solid_boundary, "interpolation": m.interpolation,
            "cut_links": int(sim.solid_links.count) if m.interpolation != "none" else 0,
            "link_table_bytes": sim.fluid_solver.link_bytes,
            # the fewest bytes a fluid cell's update moves: 19 populations in and out, plus the link tables
            "bytes_per_fluid_cell": 2 * 19 * np.dtype(m.precision.replace("fp", "float")).itemsize
            + sim.fluid_solver.link_bytes / max(fluid_cells, 1),
            "seconds_per_step": t, "fluid_mlups": fluid_cells / t / 1e6, "lattice_mlups": cells / t / 1e6,
            "empty_box_mlups": empty_mlups, "fraction_of_empty_box": cells / t / 1e6 / empty_mlups,
            "fluid_fraction_of_empty_box": fluid_cells / t / 1e6 / empty_mlups,
            "psm_cells": sim.psm.entries_used(), "fluid_cell_list": sim.fluid_solver.compact,
            **kernel_resources(sim.fluid_solver), "graph_replays": replays,
            "_packing": packing}


def _bench_moving(scene, device, packing, steps):
    from ..simulation import Simulation

    sim2 = Simulation(scene, device=device, packing=packing)
    cells = sim2.fluid_model.cell_count
    t2, replays2, stages2 = _timed_steps(sim2, max(2, steps // 2))
    row = {"benchmark": "coupled_moving", "device": device.alias, "device_name": device.name, "lattice": list(sim2.shape), "cells": cells,
           "grains": len(sim2.packing.radii), "dem_substeps": sim2.dem_substeps, "seconds_per_step": t2,
           "graph_replays": replays2, "seconds_per_step_synchronised_split": sum(stages2.values()),
           **kernel_resources(sim2.fluid_solver)}
    for k, v in stages2.items():
        row[f"{k}_s"] = v
    row.update(_moving_split_row(sim2, stages2.get("fluid")))
    return row


def _moving_split_row(sim, fluid_s):
    """The moving-grain step's split mode, its cells by kind and bytes a step (:func:`moving_step_bytes`),
    and on CUDA the fluid stage's time against those bytes at the copy bandwidth."""
    out = {"moving_split": sim.fluid_solver.moving_split_mode}
    if sim.psm is None or not sim.fluid_model.moving_solids:
        return out
    out.update(moving_step_bytes(sim))
    if sim.device.is_cuda and fluid_s:
        bw = copy_bandwidth(sim.device)
        out["copy_bandwidth_gb_s"] = bw
        out["fluid_byte_bound_s"] = out["fluid_bytes_per_step"] / (bw * 1e9)
        out["fluid_fraction_of_byte_bound"] = out["fluid_byte_bound_s"] / fluid_s
    return out


def lattice_bed(grains, d_touch=1.0e-3, seed=0):
    """A body-centred cubic bed of ``grains`` spheres, d uniform in [0.8, 1.0] d_touch (no overlaps;
    porosity ≈ 0.50): a large bed for throughput benchmarks without a DEM packing run.
    Lateral sides periodic; ``porosity`` is measured analytically over the central region."""
    from ..packing import Packing

    rng = np.random.default_rng(seed)
    a = 2.0 * d_touch / math.sqrt(3.0)  # BCC: nearest neighbours at a √3 / 2 = d_touch
    nxy = max(2, int(round((grains / 2.0 / 1.4) ** (1.0 / 3.0))))  # the bed ~1.4x as tall as wide
    nz = int(math.ceil(grains / (2.0 * nxy * nxy)))
    ii = np.arange(nxy * nxy * nz)
    ix, iy, iz = ii % nxy, (ii // nxy) % nxy, ii // (nxy * nxy)
    corner = np.stack([ix, iy, iz], 1) * a
    pos = np.concatenate([corner + 0.25 * a, corner + 0.75 * a])[:grains]
    radii = 0.5 * d_touch * rng.uniform(0.8, 1.0, len(pos))
    lo = np.zeros(3)
    hi = np.array([nxy * a, nxy * a, nz * a + 0.5 * a])
    region_lo, region_hi = np.array([0.0, 0.0, 0.25 * hi[2]]), np.array([hi[0], hi[1], 0.75 * hi[2]])
    solid = 4.0 / 3.0 * math.pi * np.sum(radii**3)
    porosity = 1.0 - solid / float(np.prod(hi - lo))
    return Packing(positions=pos, radii=radii, box_lo=lo, box_hi=hi, periodic=(True, True, False),
                   porosity=porosity, porosity_uncertainty=0.0, region_lo=region_lo, region_hi=region_hi,
                   parameters={"generator": "bcc lattice (benchmark)", "grains": int(grains)})


def fluidization_scene(grains=50_000, cells_per_diameter=8):
    """``bench fluidization``'s scene and bed, resolved and checked without allocating: the fluidisation
    scene over a :func:`lattice_bed` of ``grains`` spheres at i = 0.5 (raised by :func:`bench_gradient`
    where the lattice would not resolve it)."""
    from ..scene import load_scene

    packing = lattice_bed(int(grains))
    ov = [f"domain.cells_per_diameter={cells_per_diameter}", "flow.gradient_steps=[0.5]", "run.output_frames=0",
          "domain.buffer_cells=8"]
    scene = load_scene("fluidization", overrides=ov)
    i, _ = bench_gradient(scene, packing)
    if i != 0.5:
        scene = scene.with_overrides({"flow.gradient_steps": [i]})
    return scene, packing


def bench_fluidization(grains=50_000, cells_per_diameter=8, steps=20, device=None, launch_sweep=None):
    """The fluidisation scene at size: upward flow through a ``grains``-sphere bed of free grains
    (BCC lattice bed, n ≈ 0.5), i = 0.5.  Seconds per coupled step (graphs on CUDA, no
    synchronisation inside), and the split voxelise / fluid / forces / DEM sub-steps from a
    synchronised run, with the fluid stage's MLUPS and the DEM's particle-steps per second.

    ``launch_sweep``: (block_dim, max_registers) pairs; the same simulation then steps again with each
    launch of the fluid kernels (``FluidSolver.set_launch``), one entry each in the row's
    ``launch_sweep`` (seconds a step, the fluid stage, the kernel's registers and spills)."""
    from ..simulation import Simulation

    device = wp.get_device(device)
    scene, packing = fluidization_scene(grains, cells_per_diameter)
    t_build = time.perf_counter()
    sim = Simulation(scene, device=device, packing=packing)
    t_build = time.perf_counter() - t_build
    t, replays, stages = _timed_steps(sim, steps)
    cells = sim.fluid_model.cell_count
    row = {"benchmark": "coupled_fluidization", "device": device.alias, "device_name": device.name,
           "lattice": list(sim.shape), "cells": cells, "grains": len(packing.radii),
           "porosity": packing.porosity, "hydraulic_gradient": scene.flow.gradient_steps[0],
           "dem_substeps": sim.dem_substeps, "seconds_per_step": t,
           "graph_replays": replays, "lattice_mlups": cells / t / 1e6, "setup_s": t_build,
           "psm_cells": sim.psm.entries_used(), "psm_capacity": sim.psm.capacity,
           **kernel_resources(sim.fluid_solver)}
    total = sum(stages.values())
    for k, v in stages.items():
        row[f"{k}_s"] = v
        row[f"{k}_fraction"] = v / total if total > 0 else float("nan")
    if stages.get("fluid"):
        row["fluid_stage_mlups"] = cells / stages["fluid"] / 1e6
    if stages.get("dem"):
        row["dem_particle_steps_per_s"] = len(packing.radii) * sim.dem_substeps / stages["dem"]
    row["bound_by"] = max(stages, key=stages.get) if stages else None
    row.update(_moving_split_row(sim, stages.get("fluid")))
    if launch_sweep:
        row["launch_sweep"] = []
        for block_dim, max_registers in launch_sweep:
            sim.set_fluid_launch(block_dim, max_registers)
            t_l, _, st = _timed_steps(sim, steps)
            row["launch_sweep"].append({"block_dim": block_dim, "max_registers": max_registers, "seconds_per_step": t_l,
                                        "fluid_s": st.get("fluid"), **kernel_resources(sim.fluid_solver)})
        sim.set_fluid_launch(256, 0)
    return row
