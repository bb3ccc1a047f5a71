"""Where the frozen bed's fluid step spends its time (docs/performance.md log): the step kernel of
the default scene's frozen bed timed alone (CUDA events, warm-up, no graph) in variants that each
take one feature away — the partially saturated cells, the pressure faces, the fluid-cell list, the
solids themselves — against the empty box of the same lattice.  One JSON row per variant on stdout
and in $OUT/frozen_probe.json.  usage: python benchmarks/gpu_frozen_probe.py [cells_per_diameter] [device]"""
import dataclasses, json, os, sys, time
import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()
from warp_lbmdem.packing import Packing
from warp_lbmdem.kernels.collide_stream import make_step_kernel
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

cpd = int(sys.argv[1]) if len(sys.argv) > 1 else 36
dev = wp.get_device(sys.argv[2] if len(sys.argv) > 2 else None)
pk = "gpu_inputs/default_packing.npz"
scene = load_scene("default", overrides=[f"domain.cells_per_diameter={cpd}", "fluid.kinematic_viscosity_m2_s=5e-5",
                                         "fluid.solid_boundary=psm"])
sim = Simulation(scene, device=dev, packing=Packing.load(pk) if os.path.exists(pk) else None)
solver, model = sim.fluid_solver, sim.fluid_model
a, b = sim.fluid_state, sim._spare
psm = sim.psm.arrays
cells = model.cell_count
n_fluid = int(cells - model.solid.sum())
# "base": bounce-back stored in the solid nodes' slots (the solver's bounce_slots option); "pull":
# the solver's default kernel (the pull reads the cell's own opposite population where the link
# mask says solid).  The slots of state a are primed once, as the first slotted step would.
solver.prime_bounce_slots(a)
base = dataclasses.replace(model.step_config(), compact=False, bounce_slots=True)
pull = dataclasses.replace(base, bounce_slots=False)
repeats = int(os.environ.get("PROBE_REPEATS", "20" if dev.is_cuda else "2"))


def timed(cfg, dim, patch=None):
    """Seconds per launch of the kernel for cfg over dim threads (inputs of the solver, patched)."""
    kernel = make_step_kernel(cfg)
    inputs = solver._inputs(a, b, False, psm, 0)
    for i, v in (patch or {}).items():
        inputs[i] = v
    launch = lambda: wp.launch(kernel, dim=dim, inputs=inputs, device=dev)  # noqa: E731
    for _ in range(3):
        launch()
    wp.synchronize_device(dev)
    if dev.is_cuda:
        e0, e1 = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)
        wp.record_event(e0)
        for _ in range(repeats):
            launch()
        wp.record_event(e1)
        t = wp.get_event_elapsed_time(e0, e1) / 1e3 / repeats
        p = wp.get_cuda_kernel_properties(kernel, device=dev)
        return t, int(p["register_count"]), int(p["local_memory_size"])
    t0 = time.perf_counter()
    for _ in range(repeats):
        launch()
    wp.synchronize_device(dev)
    return (time.perf_counter() - t0) / repeats, None, None


lm = solver._link_mask
active_all = wp.array(np.arange(cells, dtype=np.int32), dtype=wp.int32, device=dev)
zero_mask = wp.zeros(cells, dtype=wp.uint32, device=dev)
no_entries = wp.full(cells, -1, dtype=wp.int32, device=dev)
active = solver._active if solver.compact else wp.array(
    np.flatnonzero((lm.numpy() & 1) == 0).astype(np.int32), dtype=wp.int32, device=dev)
n_act = int(active.shape[0])
IDX_PSM_INDEX, IDX_MASK, IDX_ACTIVE, IDX_CELL_EPS = 2, 24, 25, 28
no_eps = wp.zeros(cells, dtype=wp.float32, device=dev)
empty = dataclasses.replace(base, periodic=(True, True, True), bc_axis=-1, bc_low="none", bc_high="none",
                            solid=False, psm=False, fixed_grains=False, mask=False)
nopsm = dataclasses.replace(base, psm=False, fixed_grains=False)
periodic = dict(periodic=(True, True, True), bc_axis=-1, bc_low="none", bc_high="none")
variants = [  # most telling first: each row prints as it is timed
    ("whole lattice, bounce slots", base, cells, {}),
    ("fluid-cell list, bounce slots", dataclasses.replace(base, compact=True), n_act, {IDX_ACTIVE: active}),
    ("whole lattice, pull bounce (the default)", pull, cells, {}),
    ("fluid-cell list, pull bounce", dataclasses.replace(pull, compact=True), n_act, {IDX_ACTIVE: active}),
    ("empty box kernel, same lattice", empty, cells, {}),
    ("list, bounce slots, registers capped at 64", dataclasses.replace(base, compact=True, max_registers=64), n_act,
     {IDX_ACTIVE: active}),
    ("list, bounce slots, no PSM cells in the table", dataclasses.replace(base, compact=True), n_act,
     {IDX_ACTIVE: active, IDX_PSM_INDEX: no_entries, IDX_CELL_EPS: no_eps}),
    ("list, bounce slots, PSM compiled out (bounce-back bed)", dataclasses.replace(nopsm, compact=True), n_act,
     {IDX_ACTIVE: active}),
    ("list, PSM out, periodic z (no pressure faces)", dataclasses.replace(nopsm, compact=True, **periodic), n_act,
     {IDX_ACTIVE: active}),
    ("list, PSM out, periodic, z-sorted order kept, mask zero, all cells",
     dataclasses.replace(nopsm, compact=True, **periodic), cells, {IDX_ACTIVE: active_all, IDX_MASK: zero_mask}),
    ("whole lattice, PSM out, periodic, mask zero", dataclasses.replace(nopsm, **periodic), cells,
     {IDX_MASK: zero_mask}),
]
rows = []
for name, cfg, dim, patch in variants:
    t, regs, local = timed(cfg, dim, patch)
    row = {"variant": name, "threads": dim, "seconds": t, "thread_updates_per_s": dim / t,
           "registers": regs, "local_bytes": local}
    rows.append(row)
    print(json.dumps(row), flush=True)
summary = {"lattice": list(model.shape), "cells": cells, "fluid_cells": n_fluid, "list_cells": n_act,
           "psm_entries": sim.psm.entries_used(), "precision": model.precision, "device": dev.name}
print(json.dumps(summary), flush=True)
json.dump({"summary": summary, "rows": rows}, open(os.path.join(os.environ.get("OUT", "."), "frozen_probe.json"), "w"),
          indent=1)
