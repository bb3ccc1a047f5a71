"""Graph capture: the steps that a CUDA graph holds (DEM sub-steps with the neighbour-list
decision on the device, the fluid step, the coupled step) replay to the same numbers as the
step-by-step host-driven path.  Warp records CPU graphs the same way, so this runs in CI."""

import os
import warnings

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.bench.dem import _bed
from warp_lbmdem.dem import DEMSolver, Material, ParticleModel

DEVICE = os.environ.get("LBMDEM_TEST_DEVICE", "cpu")  # the GPU session runs these on cuda:0 too


def _same(a, b):
    """Bit-identical on the CPU; on CUDA atomic sums reorder, so equal to float32 rounding."""
    if DEVICE == "cpu":
        np.testing.assert_array_equal(a, b)
    else:
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(np.max(np.abs(b))))


def _same_as_eager(graph, eager, eager_again):
    """Graph replay against host-driven steps.  CPU: bit-identical.  CUDA: the contact forces'
    atomic sums reorder from run to run, and 60-100 stiff contact steps amplify that (seen on an
    H100: 1 % in small velocity components, half of tiny tangential springs), so the replay may
    differ from the eager run by no more than a second eager run does (x 4, + float32 rounding)."""
    if DEVICE == "cpu":
        np.testing.assert_array_equal(graph, eager)
        return
    spread = float(np.max(np.abs(eager_again - eager)))
    scale = float(np.max(np.abs(eager)))
    assert float(np.max(np.abs(graph - eager))) <= 4.0 * spread + 1e-6 * scale, (spread, scale)


def _dem_bed(n=120, max_neighbours=None, skin=2e-6):
    radius, x, lo, hi = _bed(n, seed=3)
    mat = Material(E=6.1e8, nu=0.4, mu=0.5, e=0.3, density=2650.0)
    kw = {"skin": skin} if max_neighbours is None else {"max_neighbours": max_neighbours, "skin": skin}
    model = ParticleModel(radius, mat, box_lo=lo, box_hi=hi, periodic=(True, True, True), gravity=(0, 0, 0),
                          device=DEVICE, **kw)
    v = np.random.default_rng(4).normal(scale=0.3, size=x.shape)
    return model, model.state(x, velocities=v, overlap_tolerance=0.2)


def test_dem_steps_in_a_graph_match_host_driven_steps():
    model, a = _dem_bed()
    b, c = a.copy(), a.copy()
    solver_a, solver_b = DEMSolver(model, v_max=2.0), DEMSolver(model, v_max=2.0)
    solver_c = DEMSolver(model, v_max=2.0)
    solver_a.step(a)
    solver_b.step(b)
    solver_b.prepare_capture(b)
    chunk, chunks = 10, 6
    solver_c.run(c, 1 + chunk * chunks)
    builds_a0, builds_b0 = a.contacts.builds, b.contacts.builds
    with wp.ScopedCapture(device=DEVICE) as cap:
        for _ in range(chunk):
            solver_b.step(b)
    for _ in range(chunks):
        for _ in range(chunk):
            solver_a.step(a)
        wp.capture_launch(cap.graph)
        assert not solver_b.check_device_flags(b)
    rebuilds_a = a.contacts.builds - builds_a0
    rebuilds_b = b.contacts.builds - builds_b0
    assert rebuilds_a >= 3  # the grains move far enough for the decision to matter
    assert rebuilds_b == rebuilds_a
    _same(b.position.numpy(), a.position.numpy())
    _same_as_eager(b.velocity.numpy(), a.velocity.numpy(), c.velocity.numpy())
    _same_as_eager(b.contacts.xi.numpy(), a.contacts.xi.numpy(), c.contacts.xi.numpy())


def test_dem_overflow_inside_a_graph_is_reported_and_grown():
    model, st = _dem_bed(max_neighbours=2)
    solver = DEMSolver(model, v_max=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solver.step(st)  # host-driven: grows the list to fit
    cap0 = st.contacts.capacity
    st.contacts.capacity = 2  # pretend the list is small again, keep its arrays
    st.contacts._next = None
    solver.prepare_capture(st)
    st.contacts.capacity = 2
    with wp.ScopedCapture(device=DEVICE) as cap:
        for _ in range(40):
            solver.step(st)
    wp.capture_launch(cap.graph)
    with pytest.warns(RuntimeWarning, match="overflowed inside a graph"):
        assert solver.check_device_flags(st)
    assert st.contacts.capacity >= cap0


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_fluid_steps_in_a_graph_match(precision):
    from warp_lbmdem.lbm import FluidModel, FluidSolver

    shape = (8, 6, 10)
    rng = np.random.default_rng(5)
    u0 = rng.uniform(-0.02, 0.02, size=(shape[2], shape[1], shape[0], 3))
    model = FluidModel(shape=shape, tau=0.7, collision="trt", precision=precision, body_force=(1e-5, 0, 0),
                       device=DEVICE)
    results = []
    for graph in (False, True):
        solver = FluidSolver(model, threads=2)
        a, b = model.state(u=u0), model.state()
        if graph:
            with wp.ScopedCapture(device=DEVICE) as cap:
                solver.step(a, b)
                solver.step(b, a, macro=True)
            for _ in range(5):
                wp.capture_launch(cap.graph)
        else:
            for _ in range(5):
                solver.step(a, b)
                solver.step(b, a, macro=True)
        results.append((a.f.numpy().astype(np.float64), a.u.numpy(), solver._seed.numpy()))
    _same(results[1][0], results[0][0])
    _same(results[1][1], results[0][1])
    if precision == "fp16":
        assert results[0][2][0] == 10 and np.array_equal(results[1][2], results[0][2])


def _run_sim(name, overrides, graphs, packing=None):
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    sim = Simulation(load_scene(name, overrides=overrides), device=DEVICE, packing=packing)
    sim.use_graphs = graphs
    res = sim.run()
    return sim, res


def test_settling_sphere_from_graphs_matches_eager():
    """Moving grain: re-voxelise decision, fluid step, force, DEM sub-steps in one graph."""
    from warp_lbmdem.validation.cases_moving import SETTLING_QUICK

    ov = SETTLING_QUICK + ["run.max_steps=150", "run.check_interval=50", "run.min_steps=150"]
    eager, r_e = _run_sim("settling_sphere", ov, graphs=False)
    graph, r_g = _run_sim("settling_sphere", ov, graphs=True)
    assert graph.graph_replays == 50 and eager.graph_replays == 0  # intervals 2 and 3: 25 pairs each
    assert r_g.counters["dem_steps"] == r_e.counters["dem_steps"]
    assert r_g.counters["voxelisations"] == pytest.approx(r_e.counters["voxelisations"], abs=0 if DEVICE == "cpu" else 2)
    assert r_e.counters["voxelisations"] > 10
    _same(graph.dem_state.position.numpy(), eager.dem_state.position.numpy())
    _same(graph.fluid_state.f.numpy(), eager.fluid_state.f.numpy())
    assert graph.dem_state.step_count == eager.dem_state.step_count
    assert graph.fluid_solver.steps_done == eager.fluid_solver.steps_done == 150


def test_frozen_array_from_graphs_matches_eager():
    ov = ["domain.cells_per_diameter=8", "run.max_steps=120", "run.check_interval=40", "run.min_steps=120"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False)
    graph, r_g = _run_sim("sphere_array_sc", ov, graphs=True)
    assert graph.graph_replays > 0
    assert r_g.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if DEVICE == "cpu" else 1e-5)
    _same(graph.fluid_state.f.numpy(), eager.fluid_state.f.numpy())


def test_failed_capture_warns_and_steps_without_graphs(monkeypatch):
    import warp_lbmdem.simulation as simulation

    class Broken:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            raise RuntimeError("conditional graph nodes not supported (test)")

        def __exit__(self, *exc):
            return False

    ov = ["domain.cells_per_diameter=8", "run.max_steps=80", "run.check_interval=40", "run.min_steps=80"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False)
    monkeypatch.setattr(simulation.wp, "ScopedCapture", Broken)
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        broken, r_b = _run_sim("sphere_array_sc", ov, graphs=True)
    assert broken.graph_replays == 0 and broken._graph_error
    assert r_b.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if DEVICE == "cpu" else 1e-5)


def test_failed_graph_instantiation_warns_and_steps_without_graphs(monkeypatch):
    """Seen on an H100: the capture succeeded but the first launch could not instantiate it."""
    import warp_lbmdem.simulation as simulation

    def broken_launch(graph, stream=None):
        raise RuntimeError("Graph creation error: invalid argument (test)")

    ov = ["domain.cells_per_diameter=8", "run.max_steps=80", "run.check_interval=40", "run.min_steps=80"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False)
    monkeypatch.setattr(simulation.wp, "capture_launch", broken_launch)
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        broken, r_b = _run_sim("sphere_array_sc", ov, graphs=True)
    assert broken.graph_replays == 0 and "Graph creation" in broken._graph_error
    assert broken.step_count == 80
    assert r_b.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if DEVICE == "cpu" else 1e-5)


def test_dem_advance_replays_graphs_like_run():
    """DEMSolver.advance (graph chunks, used by packing and bench dem) = step-by-step run,
    with the host clock and step count kept; a material change makes a new graph."""
    model, a = _dem_bed()
    b, c = a.copy(), a.copy()
    solver_a, solver_b = DEMSolver(model, v_max=2.0), DEMSolver(model, v_max=2.0)
    DEMSolver(model, v_max=2.0).run(c, 105)
    solver_a.run(a, 65)
    solver_b.advance(b, 65, graphs=True, chunk=20)  # 3 replays + 5 eager steps
    solver_b.advance(b, 40, graphs=True, chunk=20)  # the cached graph, 2 replays
    solver_a.run(a, 40)
    assert len(solver_b._graphs) == 1 and not solver_b._graph_broken
    assert b.step_count == a.step_count == 105
    assert abs(b.time - a.time) < 1e-12 * max(a.time, 1.0)
    _same(b.position.numpy(), a.position.numpy())
    _same_as_eager(b.contacts.xi.numpy(), a.contacts.xi.numpy(), c.contacts.xi.numpy())
    graph = next(iter(solver_b._graphs.values()))[0]
    model.set_material(model.material)
    solver_b.advance(b, 20, graphs=True, chunk=20)
    assert next(iter(solver_b._graphs.values()))[0] is not graph


def test_benchmark_timing_captures_its_graphs_before_the_clock():
    """`bench coupled` times `advance` from graphs: the warm-up captures both pair graphs (with and
    without the macroscopic fields), so no capture (Python launches, instantiation) is timed."""
    from warp_lbmdem.bench import _timed_steps
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    sim = Simulation(load_scene("sphere_array_sc", overrides=["domain.cells_per_diameter=8"]), device=DEVICE)
    sim.use_graphs = True
    t, replays, stages = _timed_steps(sim, 6)
    assert sim.graph_captures == 2 and len(sim._graphs) == 2
    assert replays == 3 and t > 0.0 and stages["fluid"] > 0.0
