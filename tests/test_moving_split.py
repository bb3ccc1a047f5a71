"""The split moving-grain step (``FluidSolver(moving_split=True)``, the default): a lean kernel
over the cells with no partially saturated entry and the grain kernel over the compact list give
the fused kernel's populations bit for bit on the CPU (the same arithmetic per cell).

On CUDA the voxeliser hands out list entries and grain slots with atomics, so the two runs may
store the same cell's grains in another entry or another slot: the grain tables are compared as
sets per cell there, and the fields at the float rounding that reordered sums allow (``_tolerance``).
"""

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.kernels.collide_stream import PSM_SLOTS
from warp_lbmdem.lbm import FluidSolver
from warp_lbmdem.validation.cases_coupling import sphere_psm
from conftest import reorder_tolerance

# the longest sum in one cell's update: the 19 populations into ρ and u, and the grain slots' terms
TERMS_PER_CELL = 19 + PSM_SLOTS


def _tolerance(precision, steps):
    """Absolute tolerance, as a fraction of a field's largest magnitude, between two runs whose sums are
    added in another order (CUDA atomics, another kernel's instruction order): conftest.reorder_tolerance
    over one cell's longest sum; the prescribed grain motion gives the difference nothing to grow on."""
    return reorder_tolerance(precision, steps, TERMS_PER_CELL)


def _close(a, b, tol):
    scale = float(np.max(np.abs(b)))
    np.testing.assert_allclose(a, b, rtol=0.0, atol=tol * scale)


def _v3(a, device):
    return wp.array(np.asarray(a, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)


def _moving_grains(split, precision, periodic, bc, device, steps=24):
    """Three grains (two of them overlapping: cells of two grains) moving and spinning through a box,
    re-voxelised every third step so that cells are newly covered and uncovered; some steps write ρ
    and u.  Returns the arrays the step writes."""
    shape = (18, 16, 20)
    centres = np.array([[5.2, 5.1, 6.3], [9.9, 8.4, 9.7], [12.6, 11.2, 13.1]])
    radii = np.array([3.1, 2.6, 3.4])
    vel = np.array([[0.03, 0.01, 0.02], [-0.02, 0.015, 0.01], [0.01, -0.02, -0.03]])
    om = np.array([[0.0, 0.0, 0.01], [0.005, -0.004, 0.0], [0.0, 0.006, -0.003]])
    kw = dict(bc_axis=2, bc_low="pressure", bc_high="pressure", rho_low=1.002, rho_high=1.0) if bc else {}
    model, psm = sphere_psm(shape, centres, radii, periodic=periodic, velocities=vel, omegas=om, device=device,
                            tau=0.8, precision=precision, moving_solids=True, **kw)
    solver = FluidSolver(model, moving_split=split)
    assert solver.moving_split_mode == (split or "off")
    rng = np.random.default_rng(5)
    nx, ny, nz = shape
    u0 = 0.01 * rng.standard_normal((nz, ny, nx, 3))
    a, b = model.state(rho=1.0 + 0.001 * rng.standard_normal((nz, ny, nx)), u=u0), model.state()
    rad = wp.array(radii.astype(np.float32), dtype=float, device=device)
    pos = centres.copy()
    flags_seen = set()
    forces = []
    for s in range(steps):
        solver.step(a, b, macro=(s % 5 == 4 or s == steps - 1), psm=psm.arrays)
        a, b = b, a
        f_lu, t_lu = psm.hydrodynamic_forces()
        forces.append((f_lu.numpy().copy(), t_lu.numpy().copy()))
        if s == steps - 1:  # the exchange of the last step, before the re-voxelisation below clears it
            stepped = _grain_arrays(psm)
        flags_seen |= set(np.unique(model.flags.numpy()).tolist())
        pos = pos + vel * 3.0 if s % 3 == 2 else pos
        if s % 3 == 2:
            psm.update(_v3(pos, device), _v3(vel, device), _v3(om, device), rad, check=False)
            flags_seen |= set(np.unique(model.flags.numpy()).tolist())  # 4 and 5 live until the next step
        else:
            psm.update_kinematics(_v3(pos, device), _v3(vel, device), _v3(om, device), rad)
    psm.check_overflow()
    out = {"f": a.f.numpy().astype(np.float64), "rho": a.rho.numpy().copy(), "u": a.u.numpy().copy(),
           "flags": model.flags.numpy().copy(), "force": np.array([f for f, _ in forces]),
           "torque": np.array([t for _, t in forces]), "stepped": stepped, "final": _grain_arrays(psm),
           "steps": steps, "max_radius": float(radii.max()) + psm.margin}
    solver.close()
    return out, flags_seen


def _grain_arrays(psm):
    arr = psm.arrays
    return {"exchange": arr.psm_exchange.numpy().copy(), "particle": arr.psm_particle.numpy().copy(),
            "eps": arr.psm_eps.numpy().copy(), "cell": arr.psm_cell.numpy().copy(), "entries": psm.entries_used()}


def _grains_by_cell(out):
    """{cell: {grain: (ε, exchange)}} of the compact list, whatever entry and slot hold them."""
    n = out["entries"]
    table = {}
    for e in range(n):
        pids = [int(p) for p in out["particle"][e] if p >= 0]
        assert len(set(pids)) == len(pids), f"a grain twice in one cell: {pids}"
        cell = int(out["cell"][e])
        assert cell not in table, f"cell {cell} has two entries"
        table[cell] = {int(p): (float(out["eps"][e, k]), out["exchange"][e, k].astype(np.float64))
                       for k, p in enumerate(out["particle"][e]) if p >= 0}
    # the slots past the list are empty
    assert np.all(out["particle"][n:] == -1) and np.all(out["exchange"][n:] == 0.0)
    return table


def _same_grain_tables(split, fused, tol):
    """The same cells hold the same grains with the same ε (each is computed on its own: no sum to
    reorder), and each (cell, grain) the same exchange to the fields' tolerance."""
    a, b = _grains_by_cell(split), _grains_by_cell(fused)
    assert a.keys() == b.keys()
    scale = max((float(np.abs(x).max()) for row in b.values() for _, x in row.values()), default=0.0)
    worst = 0.0
    for cell, row in b.items():
        assert a[cell].keys() == row.keys(), (cell, sorted(a[cell]), sorted(row))
        for p, (eps, ex) in row.items():
            assert a[cell][p][0] == eps, (cell, p)
            worst = max(worst, float(np.abs(a[cell][p][1] - ex).max()))
    assert worst <= tol * scale, (worst, scale)


@pytest.mark.parametrize("precision,periodic,bc,mode", [
    ("fp32", (True, True, True), False, "lists"),
    ("fp32", (True, True, True), False, "grain"),
    ("fp32", (True, False, False), True, "lists"),  # walls on y, pressure faces on z
    ("fp16", (True, True, False), True, "lists"),
    ("fp64", (False, True, True), False, "lists"),
])
def test_split_moving_step_matches_the_fused_kernel(precision, periodic, bc, mode, device, on_cpu):
    """Plain kernel + grain kernel(s) ("lists": placeholders and the other entries apart; "grain": the
    whole list in one) against the fused kernel: populations, fields, flags, exchange, forces."""
    fused, seen = _moving_grains(False, precision, periodic, bc, device)
    split, seen_split = _moving_grains(mode, precision, periodic, bc, device)
    # the case has placeholders, newly covered and newly uncovered cells, and fluid beside them
    assert seen == seen_split == {0, 2, 4, 5}
    for when in ("stepped", "final"):
        assert fused[when]["entries"] == split[when]["entries"] > 0
    assert np.abs(fused["force"]).max() > 0.0
    assert np.abs(fused["stepped"]["exchange"]).max() > 0.0
    np.testing.assert_array_equal(split["flags"], fused["flags"])  # from ε sums of multiples of 1/64: exact
    tol = _tolerance(precision, fused["steps"])
    # the exchange and the forces are float32 arrays whatever the precision of the populations
    tol_grains = _tolerance("fp32" if precision == "fp64" else precision, fused["steps"])
    for when in ("stepped", "final"):
        _same_grain_tables(split[when], fused[when], tol_grains)
    if on_cpu:  # one thread at a time: the same entries, slots and sums, bit for bit
        for k in ("f", "rho", "u", "force", "torque"):
            np.testing.assert_array_equal(split[k], fused[k], err_msg=k)
        for when in ("stepped", "final"):
            for k in ("exchange", "particle", "eps", "cell"):
                np.testing.assert_array_equal(split[when][k], fused[when][k], err_msg=f"{when} {k}")
        return
    for k in ("f", "rho", "u"):
        _close(split[k], fused[k], tol)
    # a grain's force sums its entries' exchange (at most `entries` terms, each within tol of the
    # largest exchange); the torque's lever arm is at most the grain's radius plus the list's margin
    ex_scale = float(np.abs(fused["stepped"]["exchange"]).max())
    n = fused["stepped"]["entries"]
    np.testing.assert_allclose(split["force"], fused["force"], rtol=0.0, atol=2.0 * n * tol_grains * ex_scale)
    np.testing.assert_allclose(split["torque"], fused["torque"], rtol=0.0,
                               atol=2.0 * n * tol_grains * ex_scale * fused["max_radius"])


def _fluidization(split, monkeypatch, steps, device):
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    monkeypatch.setattr(FluidSolver, "moving_split_default", split)
    monkeypatch.delenv("LBMDEM_MOVING_SPLIT", raising=False)
    from warp_lbmdem.bench import lattice_bed

    ov = ["domain.cells_per_diameter=5", "domain.buffer_cells=4", "flow.gradient_steps=[1.2]",
          "run.output_frames=0", "run.check_interval=10", f"run.min_steps={steps}", f"run.max_steps={steps}"]
    sim = Simulation(load_scene("fluidization", overrides=ov), device=device, packing=lattice_bed(60))
    assert sim.fluid_solver.moving_split == split
    sim.use_graphs = True  # Warp records CPU graphs too: the split launches inside a captured step pair
    sim.advance(steps)
    out = {"f": sim.fluid_state.f.numpy().astype(np.float64), "pos": sim.dem_state.position.numpy().copy(),
           "vel": sim.dem_state.velocity.numpy().copy(), "flags": sim.fluid_model.flags.numpy().copy(),
           "voxelisations": sim.psm.voxelisations, "replays": sim.graph_replays,
           "precision": sim.fluid_model.precision}
    sim.fluid_solver.close()
    return out


def test_split_fluidization_bed_matches_the_fused_kernel(monkeypatch, device, on_cpu):
    """The coupled loop of a small fluidisation bed (voxelise, fluid, forces, DEM; step pairs from
    graphs): the same grains and populations with the split step."""
    steps = 40
    fused = _fluidization(False, monkeypatch, steps, device)
    split = _fluidization(True, monkeypatch, steps, device)
    assert split["replays"] == fused["replays"] > 0
    assert split["voxelisations"] == fused["voxelisations"] >= 2  # a re-voxelisation inside the graphs
    np.testing.assert_array_equal(split["flags"], fused["flags"])
    if on_cpu:
        for k in ("f", "pos", "vel"):
            np.testing.assert_array_equal(split[k], fused[k], err_msg=k)
        return
    # the grains start apart on a lattice and the bed is only fluidised for these few steps: the
    # forces' reordered sums reach the grains as they reach the fluid, without contacts to amplify them
    tol = _tolerance(fused["precision"], steps)
    for k in ("f", "vel"):
        _close(split[k], fused[k], tol)
    # positions: the difference of the velocities integrated, on top of coordinates of order the box
    span = float(np.max(np.abs(fused["pos"])))
    vel_scale = float(np.max(np.abs(fused["vel"])))
    assert float(np.max(np.abs(split["pos"] - fused["pos"]))) <= tol * span + tol * vel_scale * steps


def test_environment_variable_turns_the_split_off(monkeypatch, device):
    model, _ = sphere_psm((12, 12, 12), [[6.0, 6.0, 6.0]], [3.0], device=device, moving_solids=True)
    monkeypatch.setenv("LBMDEM_MOVING_SPLIT", "0")
    assert not FluidSolver(model).moving_split
    monkeypatch.setenv("LBMDEM_MOVING_SPLIT", "1")
    assert FluidSolver(model).moving_split_mode == "lists"
    monkeypatch.setenv("LBMDEM_MOVING_SPLIT", "grain")
    assert FluidSolver(model).moving_split_mode == "grain"
    # grains that are not moving bounce-back interiors keep the one kernel
    still, _ = sphere_psm((12, 12, 12), [[6.0, 6.0, 6.0]], [3.0], device=device)
    assert not FluidSolver(still).moving_split


def test_grain_tables_compare_as_sets_per_cell():
    """The comparison the CUDA runs rely on: entries and slots in another order are the same table;
    a grain moved to another cell, a changed ε or exchange is not."""
    rng = np.random.default_rng(2)
    n, cap = 5, 8
    particle = np.full((cap, PSM_SLOTS), -1, dtype=np.int32)
    eps = np.zeros((cap, PSM_SLOTS), dtype=np.float32)
    exchange = np.zeros((cap, PSM_SLOTS, 3), dtype=np.float32)
    for e, grains in enumerate([[0], [0, 1], [2, 1, 0], [1], [2]]):
        particle[e, :len(grains)] = grains
        eps[e, :len(grains)] = rng.integers(1, 64, len(grains)) / 64.0
        exchange[e, :len(grains)] = rng.normal(size=(len(grains), 3))
    table = {"particle": particle, "eps": eps, "exchange": exchange,
             "cell": np.array([7, 3, 11, 0, 5, -1, -1, -1], dtype=np.int32), "entries": n}
    rows = np.r_[rng.permutation(n), np.arange(n, cap)]
    shuffled = {k: (v[rows].copy() if isinstance(v, np.ndarray) else v) for k, v in table.items()}
    slots = [2, 0, 1, 3]  # entry 2 holds three grains: put them in other slots
    for k in ("particle", "eps", "exchange"):
        e2 = int(np.flatnonzero(rows == 2)[0])
        shuffled[k][e2] = shuffled[k][e2][slots]
    _same_grain_tables(shuffled, table, tol=0.0)
    moved = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in table.items()}
    moved["particle"][4, 0] = 1  # the grain of cell 5 is another one
    with pytest.raises(AssertionError):
        _same_grain_tables(moved, table, tol=0.0)
    nudged = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in table.items()}
    nudged["exchange"][1, 1, 0] += 1e-3
    _same_grain_tables(nudged, table, tol=1e-2)
    with pytest.raises(AssertionError):
        _same_grain_tables(nudged, table, tol=1e-5)
    nudged["eps"][2, 2] = 0.5 if nudged["eps"][2, 2] != 0.5 else 0.25
    with pytest.raises(AssertionError):
        _same_grain_tables(nudged, table, tol=1e-2)
