"""Graph capture: the steps that a CUDA graph holds (DEM sub-steps with the neighbour-list
decision on the device, the fluid step, the coupled step) replay to the same numbers as the
step-by-step host-driven path.  Warp records CPU graphs the same way, so this runs in CI."""

import warnings

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.bench.dem import _bed
from warp_lbmdem.dem import DEMSolver, Material, ParticleModel

F32_EPS = float(np.finfo(np.float32).eps)


def _same(a, b, on_cpu):
    """Bit-identical on the CPU (one thread at a time: every sum in the same order); on CUDA the
    coupling's force reduction sums with atomics, so equal to float32 rounding there."""
    if on_cpu:
        np.testing.assert_array_equal(a, b)
    else:
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(np.max(np.abs(b))))


# A grain's contact force is summed with atomics, from both partners of every pair (kernels/contacts.py):
# on CUDA the order of those float32 additions changes from run to run, so two runs of the same DEM
# steps differ by rounding, and the graph replay cannot be compared with the host-driven steps bit for
# bit.  A reordered sum of at most `max_neighbours` terms differs by at most max_neighbours · eps of
# the largest term; as a velocity, at most max_neighbours · eps · dv, dv the largest velocity change a
# contact force makes in one step (|F| dt / m).  Each step adds one such difference, and over a few
# tens of steps the stiff contacts let them add up but not grow (a CPU run with that much noise put in
# every step stays below a tenth of steps · max_neighbours · eps · dv up to 60 steps): GROWTH allows 4
# times that.  Past about a hundred steps the bed's chaos amplifies the difference (the same noisy run
# is off by 0.4 % at 105 steps), so the DEM comparisons stay within a few tens of steps, the long graph
# test chunk by chunk, each chunk starting both runs from the same state.
GROWTH = 4.0


class _Tracked:
    """Host-driven DEM steps that record dv = max |F| dt / m over the steps they took."""

    def __init__(self, solver):
        self.solver = solver
        self.dv = 0.0

    def step(self, state, steps=1):
        m = self.solver.model
        for _ in range(steps):
            self.solver.step(state)
            f = np.abs(state.force.numpy()).max(axis=1)
            self.dv = max(self.dv, float(np.max(f * self.solver.dt / m.mass_np)))


def _dem_close(graph, eager, steps, dv, dt, max_neighbours, on_cpu):
    """The graph state against the host-driven one after ``steps`` steps from the same state: positions,
    velocities and the tangential springs (matched by pair, not by list slot)."""
    if on_cpu:
        for name in ("position", "velocity", "angular_velocity"):
            np.testing.assert_array_equal(getattr(graph, name).numpy(), getattr(eager, name).numpy(), err_msg=name)
        np.testing.assert_array_equal(graph.contacts.xi.numpy(), eager.contacts.xi.numpy())
        return
    tol_v = GROWTH * steps * max_neighbours * F32_EPS * dv
    # the positions and springs integrate the velocity difference (over at most `steps` steps of dt),
    # on top of their own float32 rounding
    tol_x = tol_v * steps * dt
    x = eager.position.numpy()
    np.testing.assert_allclose(graph.position.numpy(), x, rtol=0.0, atol=tol_x + 4.0 * F32_EPS * float(np.abs(x).max()))
    np.testing.assert_allclose(graph.velocity.numpy(), eager.velocity.numpy(), rtol=0.0, atol=tol_v)
    gi, gj, gxi = graph.contacts.pairs()
    ei, ej, exi = eager.contacts.pairs()
    g = {(int(i), int(j)): xi for i, j, xi in zip(gi, gj, gxi)}
    e = {(int(i), int(j)): xi for i, j, xi in zip(ei, ej, exi)}
    assert g.keys() == e.keys()
    if e:
        worst = max(float(np.abs(g[k] - e[k]).max()) for k in e)
        scale = float(np.abs(exi).max())
        assert worst <= tol_x + 4.0 * F32_EPS * scale, (worst, tol_x, scale)


def _resync(dst, src):
    """dst := src (every particle array and the contact list with its history), in place; the host clocks stay."""
    for name in type(src).ARRAYS:
        wp.copy(getattr(dst, name), getattr(src, name))
    for name in type(src.contacts).ARRAYS:
        wp.copy(getattr(dst.contacts, name), getattr(src.contacts, name))


def _dem_bed(device, n=120, max_neighbours=None, skin=2e-6):
    radius, x, lo, hi = _bed(n, seed=3)
    mat = Material(E=6.1e8, nu=0.4, mu=0.5, e=0.3, density=2650.0)
    kw = {"skin": skin} if max_neighbours is None else {"max_neighbours": max_neighbours, "skin": skin}
    model = ParticleModel(radius, mat, box_lo=lo, box_hi=hi, periodic=(True, True, True), gravity=(0, 0, 0),
                          device=device, **kw)
    v = np.random.default_rng(4).normal(scale=0.3, size=x.shape)
    return model, model.state(x, velocities=v, overlap_tolerance=0.2)


def test_dem_steps_in_a_graph_match_host_driven_steps(device, on_cpu):
    model, a = _dem_bed(device)
    b = a.copy()
    eager = _Tracked(DEMSolver(model, v_max=2.0))
    solver_b = DEMSolver(model, v_max=2.0)
    eager.step(a)
    solver_b.step(b)
    solver_b.prepare_capture(b)
    chunk, chunks = 10, 6
    with wp.ScopedCapture(device=device) as cap:
        for _ in range(chunk):
            solver_b.step(b)
    rebuilds = 0
    for _ in range(chunks):
        _resync(a, b)  # both start the chunk from the graph's state (a no-op on the CPU)
        builds_a0, builds_b0 = a.contacts.builds, b.contacts.builds
        eager.dv = 0.0
        eager.step(a, chunk)
        wp.capture_launch(cap.graph)
        assert not solver_b.check_device_flags(b)
        b.time, b.step_count = a.time, a.step_count  # the graph does not advance the host's clock
        assert b.contacts.builds - builds_b0 == a.contacts.builds - builds_a0
        rebuilds += a.contacts.builds - builds_a0
        _dem_close(b, a, chunk, eager.dv, eager.solver.dt, model.max_neighbours, on_cpu)
    assert rebuilds >= 3  # the grains move far enough for the decision to matter


def test_dem_overflow_inside_a_graph_is_reported_and_grown(device):
    model, st = _dem_bed(device, max_neighbours=2)
    solver = DEMSolver(model, v_max=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solver.step(st)  # host-driven: grows the list to fit
    cap0 = st.contacts.capacity
    st.contacts.capacity = 2  # pretend the list is small again, keep its arrays
    st.contacts._next = None
    solver.prepare_capture(st)
    st.contacts.capacity = 2
    with wp.ScopedCapture(device=device) as cap:
        for _ in range(40):
            solver.step(st)
    wp.capture_launch(cap.graph)
    with pytest.warns(RuntimeWarning, match="overflowed inside a graph"):
        assert solver.check_device_flags(st)
    assert st.contacts.capacity >= cap0


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_fluid_steps_in_a_graph_match(precision, device, on_cpu):
    from warp_lbmdem.lbm import FluidModel, FluidSolver

    shape = (8, 6, 10)
    rng = np.random.default_rng(5)
    u0 = rng.uniform(-0.02, 0.02, size=(shape[2], shape[1], shape[0], 3))
    model = FluidModel(shape=shape, tau=0.7, collision="trt", precision=precision, body_force=(1e-5, 0, 0),
                       device=device)
    results = []
    for graph in (False, True):
        solver = FluidSolver(model, threads=2)
        a, b = model.state(u=u0), model.state()
        if graph:
            with wp.ScopedCapture(device=device) as cap:
                solver.step(a, b)
                solver.step(b, a, macro=True)
            for _ in range(5):
                wp.capture_launch(cap.graph)
        else:
            for _ in range(5):
                solver.step(a, b)
                solver.step(b, a, macro=True)
        results.append((a.f.numpy().astype(np.float64), a.u.numpy(), solver._seed.numpy()))
    _same(results[1][0], results[0][0], on_cpu)
    _same(results[1][1], results[0][1], on_cpu)
    if precision == "fp16":
        assert results[0][2][0] == 10 and np.array_equal(results[1][2], results[0][2])


def _run_sim(name, overrides, graphs, packing=None, *, device):
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    sim = Simulation(load_scene(name, overrides=overrides), device=device, packing=packing)
    sim.use_graphs = graphs
    res = sim.run()
    return sim, res


def test_settling_sphere_from_graphs_matches_eager(device, on_cpu):
    """Moving grain: re-voxelise decision, fluid step, force, DEM sub-steps in one graph."""
    from warp_lbmdem.validation.cases_moving import SETTLING_QUICK

    ov = SETTLING_QUICK + ["run.max_steps=150", "run.check_interval=50", "run.min_steps=150"]
    eager, r_e = _run_sim("settling_sphere", ov, graphs=False, device=device)
    graph, r_g = _run_sim("settling_sphere", ov, graphs=True, device=device)
    assert graph.graph_replays == 50 and eager.graph_replays == 0  # intervals 2 and 3: 25 pairs each
    assert r_g.counters["dem_steps"] == r_e.counters["dem_steps"]
    assert r_g.counters["voxelisations"] == pytest.approx(r_e.counters["voxelisations"], abs=0 if on_cpu else 2)
    assert r_e.counters["voxelisations"] > 10
    _same(graph.dem_state.position.numpy(), eager.dem_state.position.numpy(), on_cpu)
    _same(graph.fluid_state.f.numpy(), eager.fluid_state.f.numpy(), on_cpu)
    assert graph.dem_state.step_count == eager.dem_state.step_count
    assert graph.fluid_solver.steps_done == eager.fluid_solver.steps_done == 150


def test_frozen_array_from_graphs_matches_eager(device, on_cpu):
    ov = ["domain.cells_per_diameter=8", "run.max_steps=120", "run.check_interval=40", "run.min_steps=120"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False, device=device)
    graph, r_g = _run_sim("sphere_array_sc", ov, graphs=True, device=device)
    assert graph.graph_replays > 0
    assert r_g.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if on_cpu else 1e-5)
    _same(graph.fluid_state.f.numpy(), eager.fluid_state.f.numpy(), on_cpu)


def test_failed_capture_warns_and_steps_without_graphs(monkeypatch, device, on_cpu):
    import warp_lbmdem.simulation as simulation

    class Broken:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            raise RuntimeError("conditional graph nodes not supported (test)")

        def __exit__(self, *exc):
            return False

    ov = ["domain.cells_per_diameter=8", "run.max_steps=80", "run.check_interval=40", "run.min_steps=80"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False, device=device)
    monkeypatch.setattr(simulation.wp, "ScopedCapture", Broken)
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        broken, r_b = _run_sim("sphere_array_sc", ov, graphs=True, device=device)
    assert broken.graph_replays == 0 and broken._graph_error
    assert r_b.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if on_cpu else 1e-5)


def test_failed_graph_instantiation_warns_and_steps_without_graphs(monkeypatch, device, on_cpu):
    """Seen on an H100: the capture succeeded but the first launch could not instantiate it."""
    import warp_lbmdem.simulation as simulation

    def broken_launch(graph, stream=None):
        raise RuntimeError("Graph creation error: invalid argument (test)")

    ov = ["domain.cells_per_diameter=8", "run.max_steps=80", "run.check_interval=40", "run.min_steps=80"]
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False, device=device)
    monkeypatch.setattr(simulation.wp, "capture_launch", broken_launch)
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        broken, r_b = _run_sim("sphere_array_sc", ov, graphs=True, device=device)
    assert broken.graph_replays == 0 and "Graph creation" in broken._graph_error
    assert broken.step_count == 80
    assert r_b.k_m_s == pytest.approx(r_e.k_m_s, rel=0 if on_cpu else 1e-5)


def test_dem_advance_replays_graphs_like_run(device, on_cpu):
    """DEMSolver.advance (graph chunks, used by packing and bench dem) = step-by-step run,
    with the host clock and step count kept; a material change makes a new graph."""
    model, a = _dem_bed(device)
    b = a.copy()
    eager = _Tracked(DEMSolver(model, v_max=2.0))
    solver_b = DEMSolver(model, v_max=2.0)
    # few steps: the comparison stays where rounding differences add up without the chaos of the bed
    eager.step(a, 17)
    solver_b.advance(b, 17, graphs=True, chunk=5)  # 3 replays + 2 eager steps
    solver_b.advance(b, 10, graphs=True, chunk=5)  # the cached graph, 2 replays
    eager.step(a, 10)
    assert len(solver_b._graphs) == 1 and not solver_b._graph_broken
    assert b.step_count == a.step_count == 27
    assert abs(b.time - a.time) < 1e-12 * max(a.time, 1.0)
    _dem_close(b, a, 27, eager.dv, eager.solver.dt, model.max_neighbours, on_cpu)
    graph = next(iter(solver_b._graphs.values()))[0]
    model.set_material(model.material)
    solver_b.advance(b, 5, graphs=True, chunk=5)
    assert next(iter(solver_b._graphs.values()))[0] is not graph


def test_benchmark_timing_captures_its_graphs_before_the_clock(device):
    """`bench coupled` times `advance` from graphs: the warm-up captures both pair graphs (with and
    without the macroscopic fields), so no capture (Python launches, instantiation) is timed."""
    from warp_lbmdem.bench import _timed_steps
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    sim = Simulation(load_scene("sphere_array_sc", overrides=["domain.cells_per_diameter=8"]), device=device)
    sim.use_graphs = True
    t, replays, stages = _timed_steps(sim, 6)
    assert sim.graph_captures == 2 and len(sim._graphs) == 2
    assert replays == 3 and t > 0.0 and stages["fluid"] > 0.0


@pytest.mark.cuda
def test_cuda_defaults_take_the_graphs_and_the_fluid_cell_launch(device):
    """On a GPU the defaults are the paths the CPU takes only when asked: a Simulation steps from graphs
    (use_graphs None), the fixed-solid fluid step launches over the fluid cells only (compact) and in one
    launch (no CPU slab threads).  The default run gives the host-driven run's k."""
    from warp_lbmdem.lbm import FluidModel, FluidSolver
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    ov = ["domain.cells_per_diameter=8", "run.max_steps=120", "run.check_interval=40", "run.min_steps=120"]
    default = Simulation(load_scene("sphere_array_sc", overrides=ov), device=device)
    assert default.use_graphs is None and default.graphs_active()
    r_d = default.run()
    assert default.graph_replays > 0
    eager, r_e = _run_sim("sphere_array_sc", ov, graphs=False, device=device)
    assert eager.graph_replays == 0
    assert r_d.k_m_s == pytest.approx(r_e.k_m_s, rel=1e-5)
    solid = np.zeros((8, 8, 8), dtype=bool)
    solid[2:5, 2:5, 2:5] = True
    s = FluidSolver(FluidModel(shape=(8, 8, 8), solid=solid, device=device), threads=4)
    assert s.compact and s.threads == 1
    s.close()
