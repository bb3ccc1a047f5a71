"""Extremes for the grains (issue 7, item 4).

Each case either runs within its stated tolerance or fails loudly (StabilityError / SceneError
naming the numbers), and the under-resolved cases warn:

1. very stiff contacts (E × 100): Hertz impact within 1 % at the new (smaller) critical step;
   the step of the original material is rejected, naming both numbers;
2. very soft contacts (E / 1000): Hertz impact within 1 %, the peak overlap is reported and
   stays below 0.2 R at 0.5 m/s;
3. high-speed impact (20 m/s): within 1 % at the v_max-based step; a step sized for 1 m/s on a
   material whose Hertz contact time (not Rayleigh) sets the step is a StabilityError;
4. grains resolved by < 3 cells per diameter (polydisperse bed, cells_per_diameter × d_min/d50 < 3):
   a RuntimeWarning naming d and the cell count, and the run still gives a finite k;
5. grains touching the inlet/outlet (pressure) planes (domain.buffer_cells = 0): runs, k finite
   and within 1 % of the buffered run;
6. dense packing (FCC, 12 contacts per grain) with too few neighbour slots: the slots grow with a
   warning (no contact dropped), the DEM stays stable, the coordination number is 12;
7. a grain crossing a periodic face while coupled: the hydrodynamic force before / at / after the
   crossing agrees within 2 %, no NaN.

Fast (well under a minute on a loaded 2-core CPU); the real-bed variant of case 5 is marked slow.
"""

import math
import warnings

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.validation.cases_coupling import _nt_b, sphere_psm
from warp_lbmdem.validation.cases_dem import hertz_theory, run_impact
from warp_lbmdem.dem import DEMSolver, Material, ParticleModel, Wall
from warp_lbmdem.errors import StabilityError
from warp_lbmdem.lbm import FluidSolver
from warp_lbmdem.packing import Packing
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

wp.config.quiet = True
NO_G = (0.0, 0.0, 0.0)
E_SCENE = 6.1e8  # the scenes' grain (source study, Table 2)
R = 0.5e-3  # a 1 mm grain


# ----------------------------------------------------------------------------- DEM impacts
def _impact(E, v, dt=None, v_max=None, steps_per_tc=None, r=R, *, device):
    """Elastic sphere on a same-material plane. dt: None = the solver's critical step at v_max (or
    t_c / steps_per_tc). Returns dict with measured/theory F, δ, t_c, the step and δ_max / R."""
    mat = Material(E=E, nu=0.4, mu=0.5, e=1.0, density=2650.0)
    model = ParticleModel([r], mat, walls=[Wall((0, 0, 0), (0, 0, 1))], gravity=NO_G, device=device)
    m = float(model.mass_np[0])
    d_th, f_th, t_th = hertz_theory(m, r, model._wall_moduli[0][0], v)
    if steps_per_tc is not None:
        dt = t_th / steps_per_tc
    state = model.state([[0.0, 0.0, r + 0.2 * d_th]], velocities=[[0.0, 0.0, -v]])
    solver = DEMSolver(model, dt=dt, v_max=v if v_max is None else v_max)
    f, d, t = run_impact(model, state, solver, lambda x: r - x[0, 2], 100000)
    return {"model": model, "solver": solver, "state": state, "force": f, "force_ref": f_th, "overlap": d,
            "overlap_ref": d_th, "duration": t, "duration_ref": t_th, "dt": solver.dt,
            "overlap_over_radius": d / r, "steps_per_contact": t_th / solver.dt,
            "rebound": float(state.velocity.numpy()[0, 2] / v)}


def _assert_hertz(r, rel=0.01):
    assert r["force"] == pytest.approx(r["force_ref"], rel=rel)
    assert r["overlap"] == pytest.approx(r["overlap_ref"], rel=rel)
    # contact time is counted in whole steps: within 1 % or one step
    assert abs(r["duration"] - r["duration_ref"]) <= max(rel * r["duration_ref"], 1.01 * r["dt"])
    assert r["rebound"] == pytest.approx(1.0, abs=0.01)


def test_very_stiff_contacts_hertz_at_new_critical_step(device):
    base = ParticleModel([R], Material(E=E_SCENE, nu=0.4), walls=[Wall()], gravity=NO_G, device=device)
    stiff = _impact(100 * E_SCENE, 0.5, device=device)  # dt = the stiff material's critical step
    # the stable step shrinks as E^-1/2 (Rayleigh): ×100 stiffer -> 10× smaller step
    assert stiff["dt"] == pytest.approx(base.critical_time_step(0.5) / 10.0, rel=1e-6)
    _assert_hertz(stiff)
    fine = _impact(100 * E_SCENE, 0.5, steps_per_tc=200, device=device)
    _assert_hertz(fine)
    assert abs(fine["duration"] / fine["duration_ref"] - 1.0) < 0.01
    # the original material's step on the stiff grains: rejected, naming both numbers
    dt_old = base.critical_time_step(0.5)
    with pytest.raises(StabilityError) as ei:
        DEMSolver(stiff["model"], dt=dt_old, v_max=0.5)
    msg = str(ei.value)
    assert f"{dt_old:.4g}" in msg and f"{stiff['dt']:.4g}" in msg, msg


def test_very_soft_contacts_overlap_reported_and_bounded(device):
    soft = _impact(E_SCENE / 1000.0, 0.5, device=device)
    _assert_hertz(soft)
    fine = _impact(E_SCENE / 1000.0, 0.5, steps_per_tc=200, device=device)
    _assert_hertz(fine)
    # the peak overlap is reported by the impact helper and agrees with Hertz: ~14 % of R at
    # 0.5 m/s (the scene material: 0.9 %); below 0.2 R, the edge of the small-strain Hertz range
    print(f"E/1000: delta_max/R = {soft['overlap_over_radius']:.3f}, dt = {soft['dt']:.3g} s, "
          f"{soft['steps_per_contact']:.1f} steps per contact")
    assert 0.05 < soft["overlap_over_radius"] < 0.2
    # same impact on the scene's material: a small-strain contact
    assert _impact(E_SCENE, 0.5, device=device)["overlap_over_radius"] < 0.01


def test_high_speed_impact_20_m_s(device):
    fast = _impact(E_SCENE, 20.0, steps_per_tc=200, device=device)
    _assert_hertz(fast)
    # the critical step at v_max = 20 m/s: for this material Rayleigh sets it (the Hertz contact
    # time at 20 m/s is still 2× longer), so it equals the 1 m/s step and F, δ stay within 1 %
    at_crit = _impact(E_SCENE, 20.0, device=device)
    m = at_crit["model"]
    assert m.critical_time_step(20.0) == pytest.approx(m.critical_time_step(1.0))
    assert at_crit["force"] == pytest.approx(at_crit["force_ref"], rel=0.01)
    assert at_crit["overlap"] == pytest.approx(at_crit["overlap_ref"], rel=0.01)
    assert at_crit["solver"].check_velocity(at_crit["state"]) == pytest.approx(20.0, rel=0.01)
    # a material whose step is set by the Hertz contact time at 20 m/s (E / 1000): a step
    # sized for 1 m/s is too long at 20 m/s -> StabilityError with the speed and both steps
    soft = ParticleModel([R], Material(E=E_SCENE / 1000.0, nu=0.4), walls=[Wall()], gravity=NO_G, device=device)
    assert soft.critical_time_step(20.0) < soft.critical_time_step(1.0)
    solver = DEMSolver(soft, v_max=1.0)
    st = soft.state([[0.0, 0.0, 2 * R]], velocities=[[0.0, 0.0, -20.0]])
    with pytest.raises(StabilityError, match="20 m/s") as ei:
        solver.check_velocity(st)
    msg = str(ei.value)
    assert f"{solver.dt:.4g}" in msg and f"{soft.critical_time_step(20.0):.4g}" in msg, msg
    # and the v_max-based solver is accepted
    assert DEMSolver(soft, v_max=20.0).check_velocity(st) == pytest.approx(20.0, rel=1e-5)


# ----------------------------------------------------------------------------- beds in the fluid
def lattice_bed(d_big=1.0e-3, d_small=0.45e-3, nxy=3, nz=4, gap=1.05, small_layers=(1,)):
    """A simple cubic bed of d_big grains (periodic sides) with d_small grains at the body centres
    of the layers in ``small_layers``: a cheap polydisperse packing (d50 = d_big)."""
    a = gap * d_big
    pos, rad = [], []
    for k in range(nz):
        for j in range(nxy):
            for i in range(nxy):
                pos.append(((i + 0.5) * a, (j + 0.5) * a, 0.5 * d_big + k * a))
                rad.append(0.5 * d_big)
    for k in small_layers:
        for j in range(nxy):
            for i in range(nxy):
                pos.append(((i + 1.0) * a, (j + 1.0) * a, 0.5 * d_big + (k + 0.5) * a))
                rad.append(0.5 * d_small)
    pos, rad = np.array(pos), np.array(rad)
    top = float(np.max(pos[:, 2] + rad))
    hi = np.array([nxy * a, nxy * a, top + 0.5 * d_big])
    n = 1.0 - float(np.sum(4.0 / 3.0 * np.pi * rad**3)) / (hi[0] * hi[1] * top)
    return Packing(positions=pos, radii=rad, box_lo=np.zeros(3), box_hi=hi, periodic=(True, True, False),
                   porosity=n, porosity_uncertainty=0.0, region_lo=np.array([0.0, 0.0, 0.5 * a]),
                   region_hi=np.array([hi[0], hi[1], top - 0.5 * a]))


BED_SETTINGS = ["flow.hydraulic_gradient=0.01", "run.max_steps=3000", "run.output_frames=0"]


def _bed_sim(packing, *overrides, device):
    return Simulation(load_scene("default", overrides=BED_SETTINGS + list(overrides)), device=device, packing=packing)


def _resolution_warnings(caught):
    return [str(w.message) for w in caught if "cells per diameter" in str(w.message)]


def test_grains_below_three_cells_warn(device):
    bed = lattice_bed()  # d50 = 1 mm, d_min = 0.45 mm
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim = _bed_sim(bed, "domain.cells_per_diameter=4", device=device)  # 4 × 0.45 = 1.8 cells
        res = sim.run()
    msgs = _resolution_warnings(caught)
    assert len(msgs) == 1, [str(w.message) for w in caught]
    cells = 0.45e-3 / sim.units.dx  # ~1.8 (dx is rounded to a whole number of cells across the box)
    assert cells < 2.0
    assert "d = 0.45 mm" in msgs[0] and f"{cells:.2f} cells" in msgs[0] and "9 of 45 grains" in msgs[0], msgs[0]
    assert math.isfinite(res.k_m_s) and res.k_m_s > 0 and res.converged
    # 8 cells per d50: the fine grains get 3.6 cells, no warning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _bed_sim(bed, "domain.cells_per_diameter=8", device=device)
    assert not _resolution_warnings(caught)


def test_grains_touching_pressure_planes(device):
    """buffer_cells = 0: the bed's end grains reach the inlet and outlet (Zou–He pressure) layers.
    Decision: allowed — it runs, k is finite and within 1 % of the buffered run (measured +0.02 %)."""
    bed = lattice_bed(nz=3, small_layers=())  # the top caps reach 0.7 cell into the outlet layer
    ks = {}
    for buf in (4, 0):
        sim = _bed_sim(bed, "domain.cells_per_diameter=6", f"domain.buffer_cells={buf}", device=device)
        eps = sim.solid_fraction
        if buf == 0:
            assert eps[0].max() > 0.5 and eps[-1].max() > 0.5  # grains in both face layers
        res = sim.run()
        assert res.converged and math.isfinite(res.k_m_s) and res.k_m_s > 0
        assert np.all(np.isfinite(sim.fluid_state.rho_numpy()))
        ks[buf] = res.k_m_s
    assert ks[0] == pytest.approx(ks[4], rel=0.01)


@pytest.mark.slow
def test_grains_touching_pressure_planes_packed_bed():
    from warp_lbmdem.validation.cases_moving import quick_bed

    bed = quick_bed()
    k = [Simulation(load_scene("default", overrides=[f"domain.buffer_cells={b}", "run.output_frames=0"]),
                    packing=bed).run().k_m_s for b in (4, 0)]
    assert all(math.isfinite(x) and x > 0 for x in k)
    assert k[1] == pytest.approx(k[0], rel=0.03)


# ----------------------------------------------------------------------------- dense packing
def test_dense_packing_many_contacts_slots_grow(device):
    """FCC in a periodic box, 0.5 % overlap: 12 contacts per grain (6 per grain in the half list)
    with only 4 slots: the list grows with a warning, every contact is kept, the DEM is stable."""
    r, cells = R, 3
    nn = 2.0 * r * (1.0 - 0.005)  # nearest-neighbour distance
    a = nn * math.sqrt(2.0)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    pos = np.array([(np.array([i, j, k]) + b + 0.25) * a for i in range(cells) for j in range(cells)
                    for k in range(cells) for b in basis])
    n = len(pos)
    rng = np.random.default_rng(1)
    pos += rng.normal(scale=1e-3 * r, size=pos.shape)
    vel = rng.normal(scale=1e-3, size=pos.shape)
    model = ParticleModel(np.full(n, r), Material(E=E_SCENE, nu=0.4, mu=0.5, e=0.3), box_lo=np.zeros(3),
                          box_hi=np.full(3, cells * a), periodic=(True, True, True), gravity=NO_G, max_neighbours=4,
                          device=device)
    with pytest.warns(RuntimeWarning, match="neighbour list overflow.*4 slots"):
        state = model.state(pos, velocities=vel)
    assert state.contacts.capacity >= 6
    solver = DEMSolver(model, v_max=0.1)
    # elastic energy stored in the 12 overlaps per grain: the most the motion may take
    e_star = model._pair_moduli[0]
    delta = 2.0 * r - nn
    elastic = 6 * n * 8.0 / 15.0 * e_star * math.sqrt(0.5 * r) * delta**2.5
    ke = [state.kinetic_energy()]
    for _ in range(8):
        for _ in range(50):
            solver.step(state)
        ke.append(state.kinetic_energy())
    x = state.position.numpy()
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(state.velocity.numpy()))
    z = state.contact_number.numpy()
    pairs, walls = (int(c) for c in state.contact_count.numpy())
    coordination = 2.0 * pairs / n
    print(f"dense FCC: {n} grains, {pairs} contacts, coordination number {coordination:.2f}, "
          f"slots {state.contacts.capacity}")
    assert pairs == 6 * n and coordination == pytest.approx(12.0) and np.all(z == 12)
    print("kinetic energy / initial elastic energy:", [f"{k / elastic:.2e}" for k in ke])
    assert max(ke) < ke[0] + elastic  # no energy from nowhere (a too-long step would blow up)
    assert ke[-1] < max(ke)  # damped (e = 0.3)
    assert float(np.max(np.linalg.norm(state.velocity.numpy(), axis=1))) < 0.1


# ----------------------------------------------------------------------------- periodic crossing
def test_grain_crossing_periodic_face_while_coupled(device):
    """A sphere (radius 3 cells) dragged at U = 0.02 along x through a fully periodic 16³ box,
    re-voxelised every step (PsmLattice wraps it across x = 0 / 16); as in cases_coupling.
    dragged_sphere, a uniform body force returns the momentum it gives the fluid.  The drag
    averaged over two cells of travel before, while straddling and after the face agrees
    within 2 %; the transverse force stays small; nothing is NaN."""
    n, radius, u, tau = 16, 3.0, 0.02, 1.0
    x0 = 4.25
    model, psm = sphere_psm((n, n, n), [[x0, 8.5, 8.5]], [radius], velocities=[[u, 0, 0]], device=device, tau=tau,
                            body_force=(1e-30, 0.0, 0.0))
    d = model.device
    solver = FluidSolver(model)
    a_st, b_st = model.state(), model.state()
    vel = wp.array([[u, 0.0, 0.0]], dtype=wp.vec3, device=d)
    zero = wp.zeros(1, dtype=wp.vec3, device=d)
    rad = wp.array([radius], dtype=float, device=d)
    fluid_weight = float(np.sum(1.0 - _nt_b(psm.solid_fraction().astype(np.float64), tau)))
    model.body_force = (0.0, 0.0, 0.0)
    steps = 1000
    hist = np.zeros((steps, 3))
    xs = np.zeros(steps)
    pos = np.array([x0, 8.5, 8.5])
    for s in range(steps):
        solver.step(a_st, b_st, psm=psm.arrays)
        a_st, b_st = b_st, a_st
        f = psm.hydrodynamic_forces()[0].numpy()[0].astype(np.float64)
        hist[s] = f
        xs[s] = pos[0]
        model.body_force = tuple(float(c) for c in f / fluid_weight)
        pos = pos + np.array([u, 0.0, 0.0])
        psm.update(wp.array([pos], dtype=wp.vec3, device=d), vel, zero, rad, check=False)
    psm.check_overflow()
    solver.close()
    assert np.all(np.isfinite(hist)) and np.all(np.isfinite(a_st.f.numpy()))

    def window(lo, hi):  # drag over the steps whose centre lies in [lo, hi) (two cells of travel)
        sel = (xs >= lo) & (xs < hi)
        return hist[sel].mean(axis=0)

    before = window(10.0, 12.0)  # sphere inside the box (leading edge at x < 15)
    straddle = window(15.0, 17.0)  # centre on the face: half the sphere on each side
    after = window(19.0, 21.0)  # centre at x = 3..5 of the box (trailing edge past the face)
    print("drag before / at / after the periodic face:", before[0], straddle[0], after[0])
    assert before[0] < 0.0  # opposes the motion
    for f in (straddle, after):
        assert f[0] == pytest.approx(before[0], rel=0.02)
        assert np.all(np.abs(f[1:]) < 0.02 * abs(before[0]))
    # step-to-step continuity through the crossing: no jump larger than the sub-cell ripple
    pairs = 0.5 * (hist[1:, 0] + hist[:-1, 0])
    sel = (xs[1:] > 12.0) & (xs[1:] < 20.0)
    assert np.max(np.abs(np.diff(pairs[sel]))) < 0.05 * abs(before[0])
