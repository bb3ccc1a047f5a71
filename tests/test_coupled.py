"""Moving grains: the coupled scheduler (fluid step → force → sub-cycled DEM), settling sphere,
fluidisation onset against Terzaghi's i_c, and the loud failures of the coupling."""

import math

import numpy as np
import pytest

from warp_lbmdem import SceneError, StabilityError
from warp_lbmdem.references import (SETTLING_EXPERIMENTS, compare_settling_history, largest_settling_speed,
                                   match_settling_experiment, release_velocity_bbo, settling_experiment)
from warp_lbmdem.validation.cases_moving import (FLUIDIZATION_ONSET_TOL, SETTLING_DRAG_LAW_TOL, SETTLING_HISTORY_TOL,
                                                 SETTLING_MAX_TOL, SETTLING_QUICK, fluidization_overrides, quick_bed,
                                                 SETTLING_OILS, SETTLING_RE_QUICK_TOL, run_settling)
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation, settling_reference, terminal_velocity


def test_settling_reference_limits():
    # Stokes regime: the drag law must reduce to Stokes' velocity
    d, rs, rf, nu = 1e-4, 2650.0, 1000.0, 1e-3
    ref = settling_reference(d, rs, rf, nu)
    stokes = (rs - rf) * 9.81 * d * d / (18 * rf * nu)
    assert ref["unbounded_velocity_m_s"] == pytest.approx(stokes, rel=1e-3)
    # the wall factor lowers the velocity and tends to 1 for a far wall
    assert settling_reference(d, rs, rf, nu, box_width_m=4 * d)["wall_factor"] < 0.7
    assert settling_reference(d, rs, rf, nu, box_width_m=1e4 * d)["wall_factor"] > 0.999


def test_terminal_velocity_plateau_estimator():
    """Acceleration, a plateau jittering by ±3 %, deceleration at the floor: the plateau estimate is
    the true speed within 1 % while the largest sample overstates it."""
    rng = np.random.default_rng(1)
    dt, every, w0 = 1e-3, 50, 0.1
    steps = np.arange(1, 41) * every
    t = steps * dt
    true = w0 * (1.0 - np.exp(-t / 0.25)) * np.where(t > 1.6, np.exp(-(t - 1.6) / 0.1), 1.0)
    # heights from the true speed (exact), the sampled velocities with jitter
    fine = np.arange(0, steps[-1] + 1) * dt
    v_fine = w0 * (1.0 - np.exp(-fine / 0.25)) * np.where(fine > 1.6, np.exp(-(fine - 1.6) / 0.1), 1.0)
    z = 0.2 - np.concatenate([[0.0], np.cumsum(v_fine[1:]) * dt])[steps]
    w = -(true * (1.0 + 0.03 * rng.uniform(-1.0, 1.0, true.size)))
    out = terminal_velocity(steps, z, w, dt)
    assert out["terminal_velocity_estimator"] == "plateau displacement"
    assert out["terminal_velocity_m_s"] == pytest.approx(w0, rel=0.01)
    assert out["terminal_velocity_peak_m_s"] > 1.015 * w0
    a, b = out["terminal_window_steps"]
    assert 0.6 < a * dt and b * dt <= 1.65  # after the acceleration, before the floor
    # too few samples: the largest one
    few = terminal_velocity(steps[:2], z[:2], w[:2], dt)
    assert few["terminal_velocity_estimator"] == "largest sample"
    assert few["terminal_velocity_m_s"] == pytest.approx(-np.min(w[:2]))


@pytest.mark.slow
def test_settling_sphere_against_ten_cate_e4():
    """The settling scene reproduces ten Cate et al.'s (2002) experiment E4: at 6 cells/d the largest
    speed (from the displacement) within 3 % of their measured u_max and the measured history between
    0.15 and 1.05 s within 5 % (mean and largest difference), the tolerances cases_moving.run_settling
    explains; the drag law is reported as the secondary check."""
    sim, res = run_settling(quick=True)
    assert sim.dem_substeps >= 1
    ex = res.extra
    assert ex["stop"] == "stop_height"  # it fell to the floor, past the compared window
    e = ex["experiment"]
    print(e)
    assert e["experiment"] == "ten_cate_2002_E4" and e["samples_compared"] > 10
    assert abs(e["max_velocity_error"]) < SETTLING_MAX_TOL, e
    assert abs(e["history_mean_error"]) < SETTLING_HISTORY_TOL, e
    assert e["history_largest_difference"] < SETTLING_HISTORY_TOL, e
    # the regime of the experiment (Re ≈ 32 on the unbounded terminal velocity)
    assert 20.0 < ex["terminal_reynolds"] < 40.0
    assert abs(ex["terminal_velocity_error"]) < SETTLING_DRAG_LAW_TOL, ex
    w = np.asarray(sim.history["settling_velocity_m_s"])
    assert np.all(np.isfinite(w)) and w[-1] < 0.0  # it falls
    # moving grains: re-voxelised whenever the sphere has moved 0.05 cell, DEM sub-cycled every fluid step
    c = res.counters
    assert c["fluid_steps"] // 4 < c["voxelisations"] <= c["fluid_steps"] + 1
    assert c["dem_steps"] == c["fluid_steps"] * sim.dem_substeps


@pytest.mark.slow
def test_settling_sphere_in_ten_cates_other_oils():
    """The same sphere in E1-E3's oils (Re 1.5, 4.1, 11.6) at 6 cells/d: the largest speed within the
    10 % the quick validate case allows of each experiment's u_max (measured +5.4 / +7.3 / +3.9 %;
    within 3 % from 12 cells/d, docs/accuracy.md), and E1 compared with both of its digitised records."""
    for ex in SETTLING_OILS:
        sim, res = run_settling(quick=True, experiment=ex)
        e = res.extra["experiment"]
        assert e["experiment"] == f"ten_cate_2002_{ex}"
        assert abs(e["max_velocity_error"]) < SETTLING_RE_QUICK_TOL, (ex, e)
        assert sim.scene.domain.cells_per_diameter == 6
        assert ("trajectory_speed_error" in e) == (ex == "E1") and ("history_mean_error" in e) == (ex == "E1")


def test_settling_history_comparison_arithmetic():
    """compare_settling_history on a hand-made history: 2 % faster than E4's record everywhere reads
    +2 % (the mean) and a largest difference of 2 % of the record's largest speed over u_max; the
    largest speed is the displacement's, against Table 2's u_max; a run that stops before the window's
    end is not compared."""
    exp = settling_experiment("ten_cate_2002_E4")
    t = np.linspace(0.0, 1.08, 500)
    w = 1.02 * np.interp(t, exp["t_s"], exp["velocity_m_s"])
    c = compare_settling_history(t, w, exp)  # no gap given: integrated from the release
    sel = (exp["t_s"] > 0.15) & (exp["t_s"] < 1.05)
    assert c["history_mean_error"] == pytest.approx(0.02, abs=1e-3)
    assert c["history_largest_difference"] == pytest.approx(0.02 * exp["velocity_m_s"][sel].max() / 0.12224, abs=2e-3)
    assert c["experiment_max_velocity_m_s"] == 0.12224
    assert c["max_velocity_m_s"] == pytest.approx(1.02 * 0.12315, rel=3e-3)  # the record's plateau, 2 % up
    assert compare_settling_history(t[t < 1.0], w[t < 1.0], exp) is None  # never within 1 d of the floor
    # a fast run reaching the floor before the window's end keeps its largest speed, without the history
    fast = compare_settling_history(t / 1.05, w * 1.05, exp)
    assert fast["history_covered"] is False and "history_mean_error" not in fast
    assert fast["max_velocity_m_s"] == pytest.approx(1.05 * 1.02 * 0.12315, rel=3e-3)
    assert c["history_covered"] is True
    assert match_settling_experiment(0.015, 1120.0, 960.0, 0.058 / 960.0, (0.1, 0.1, 0.16), 0.1275) == "ten_cate_2002_E4"
    assert match_settling_experiment(0.015, 1120.0, 962.0, 1.175e-4, (0.12, 0.12, 0.2), 0.16125) is None  # SETTLING_QUICK
    for n, rho, mu in ((1, 970.0, 0.373), (2, 965.0, 0.212), (3, 962.0, 0.113)):
        assert match_settling_experiment(0.015, 1120.0, rho, mu / rho, (0.1, 0.1, 0.16), 0.1275) == f"ten_cate_2002_E{n}"


def test_largest_settling_speed_reads_the_displacement_not_the_ripple():
    """The sampled speed of a PSM sphere ripples as it crosses cells; the largest speed is read from
    the displacement over 0.1 s, so a steady 3.6 cm/s fall with a ±3 % ripple of 20 ms period reads
    3.6 cm/s to 0.3 % (the raw samples' largest is 3 % high); only while more than a diameter above the
    floor, and None when the fall did not come that close (its largest speed may be ahead)."""
    d, v0 = 0.015, 0.036
    t = np.arange(0.0, 3.3, 0.001)
    w = v0 * np.minimum(1.0, t / 0.3) * (1.0 + 0.03 * np.sin(2 * np.pi * t / 0.02))
    gap = 0.12 - np.concatenate([[0.0], np.cumsum(np.diff(t) * 0.5 * (w[1:] + w[:-1]))])
    assert w.max() > 1.025 * v0
    assert largest_settling_speed(t, gap, d) == pytest.approx(v0, rel=3e-3)
    assert largest_settling_speed(t[t < 1.0], gap[t < 1.0], d) is None
    # a fall still gaining speed near the floor: the speed whose whole span is above one diameter
    wr = 0.01 + 0.01 * t
    gr = 0.05 - np.concatenate([[0.0], np.cumsum(np.diff(t) * 0.5 * (wr[1:] + wr[:-1]))])
    t1 = t[np.searchsorted(-gr, -d) - 1]  # the last sample above 1 d
    assert largest_settling_speed(t, gr, d) == pytest.approx(0.01 + 0.01 * (t1 - 0.05), rel=2e-3)
    # uneven sampling (1 ms, then 20 ms): the span is 0.1 s of time, not a count of samples
    tu = np.concatenate([np.arange(0.0, 1.0, 0.001), np.arange(1.0, 3.3, 0.02)])
    gu = np.interp(tu, t, gap)
    assert largest_settling_speed(tu, gu, d) == pytest.approx(v0, rel=5e-3)
    # an experiment with u_max only (E2 without its record): compared on the largest speed alone
    e2 = {k: v for k, v in settling_experiment("ten_cate_2002_E2").items() if k not in ("t_s", "velocity_m_s")}
    c = compare_settling_history(t, 0.05718 / v0 * w, e2, gap_m=0.12 - 0.05718 / v0 * (0.12 - gap))
    assert c["max_velocity_error"] == pytest.approx(0.0, abs=3e-3) and "history_mean_error" not in c


def test_ten_cate_e2_e3_records():
    """E2's and E3's digitised velocity records (the APES project's): E3's largest speed agrees with
    Table 2's u_max within 1 %, so its history is checked (as E4's); E2's plateaus 4.4 % above it and is
    compared and reported only.  Both integrate to about the 8 d there were to fall, and both windows
    end where the record is more than 2 d above the floor."""
    for name, rise, checked in (("ten_cate_2002_E2", 0.044, False), ("ten_cate_2002_E3", -0.006, True),
                                ("ten_cate_2002_E4", 0.007, True), ("ten_cate_2002_E1", 0.064, False)):
        e = settling_experiment(name)
        te, ve = e["t_s"], e["velocity_m_s"]
        assert ve.max() / e["max_velocity_m_s"] - 1.0 == pytest.approx(rise, abs=0.002), name
        assert bool(e.get("history_checked")) == checked, name
        if name in ("ten_cate_2002_E2", "ten_cate_2002_E3"):
            assert te[0] == 0.0 and ve[0] == 0.0 and np.all(np.diff(te) >= 0.0)
            fall = np.concatenate([[0.0], np.cumsum(np.diff(te) * 0.5 * (ve[1:] + ve[:-1]))])
            assert 8.1 * 0.015 < fall[-1] < 8.4 * 0.015, name
            gap_d = 8.0 - fall / 0.015
            assert np.interp(e["window_s"][1], te, gap_d) > 2.0, name


def test_release_velocity_bbo_limits():
    """The Basset-Boussinesq-Oseen reference for the start of a fall: without the history force it is
    the exponential approach v_t (1 - exp(-t/τ)), τ = (m + m_f/2) / (3π μ d); with it, in the Stokes
    regime, the speed approaches v_t as 1 - v/v_t = a / √(π ν t) (Basset's algebraic tail), which the
    exponential alone would not show (its deficit at t = 500 τ is e^-500)."""
    d, rs, rf, mu, g = 0.01, 1120.0, 1000.0, 10.0, 9.81
    vt = (rs - rf) * g * d * d / (18.0 * mu)
    vol = math.pi * d**3 / 6.0
    tau = (rs * vol + 0.5 * rf * vol) / (3.0 * math.pi * mu * d)
    t = np.array([tau, 3.0 * tau])
    v = release_velocity_bbo(t, d, rs, rf, mu, g, basset=False, dt_s=tau / 200.0)
    np.testing.assert_allclose(v / vt, 1.0 - np.exp(-t / tau), rtol=5e-3)
    t = np.array([0.25, 0.5])
    deficit = 1.0 - release_velocity_bbo(t, d, rs, rf, mu, g, dt_s=1e-4) / vt
    np.testing.assert_allclose(deficit, 0.5 * d / np.sqrt(math.pi * mu / rf * t), rtol=0.05)


def test_ten_cate_e1_records_and_trajectory_comparison():
    """E1 carries two digitised records: its velocities (plateau 3.76 cm/s, 4.6 % above Table 2's
    u_max 3.599) integrate to more than the 8 d there were to fall, its positions (8.0 d to the floor)
    to 3.46 cm/s; a run that follows the position record reads a trajectory error of zero."""
    e = settling_experiment("ten_cate_2002_E1")
    assert e["max_velocity_m_s"] == SETTLING_EXPERIMENTS["ten_cate_2002_E1"]["max_velocity_m_s"] == 0.035986
    te, ve = e["t_s"], e["velocity_m_s"]
    fall = np.sum(np.diff(te) * 0.5 * (ve[1:] + ve[:-1]))
    assert fall > 8.5 * 0.015  # the velocity record's known inconsistency (references.SETTLING_EXPERIMENTS)
    assert e["gap_m"][0] == pytest.approx(8.0 * 0.015, rel=0.01) and e["gap_m"][-1] < 0.1 * 0.015
    t = np.linspace(0.0, 3.3, 700)
    gap = np.interp(t, np.concatenate([[0.0], e["position_t_s"]]), np.concatenate([[0.12], e["gap_m"]]))
    w = np.interp(t, te, ve)
    c = compare_settling_history(t, w, e, gap_m=gap)
    assert c["trajectory_speed_error"] == pytest.approx(0.0, abs=1e-3)  # (the test grid re-samples the record)
    assert c["trajectory_largest_difference_d"] < 0.01
    assert c["experiment_trajectory_speed_m_s"] == pytest.approx(0.0341, rel=0.01)
    assert c["history_mean_error"] == pytest.approx(0.0, abs=1e-3) and c["window_s"] == [0.15, 2.5]
    # a run falling 3 % faster than the position record, 2 % slower than the velocity record
    fall = 0.12 - gap
    c3 = compare_settling_history(t, 0.98 * w, e, gap_m=0.12 - 1.03 * fall)
    assert c3["trajectory_speed_error"] == pytest.approx(0.03, abs=1e-3)
    assert c3["trajectory_largest_difference_d"] == pytest.approx(0.03 * np.interp(2.4414, t, fall) / 0.015, rel=0.02)
    assert c3["history_mean_error"] == pytest.approx(-0.02, abs=1e-3)


def test_fast_particle_is_loud_unless_allowed():
    sim = Simulation(load_scene("settling_sphere", overrides=SETTLING_QUICK))
    v = sim.dem_state.velocity.numpy()
    v[0] = (0.0, 0.0, -0.5 * sim.units.dx / sim.units.dt)  # half a cell per fluid step
    sim.dem_state.velocity.assign(v)
    with pytest.raises(StabilityError, match="grain 0") as ei:
        sim.check_particles()
    assert ei.value.particle == 0
    sim2 = Simulation(load_scene("settling_sphere", overrides=SETTLING_QUICK + ["run.allow_fast_particles=true"]))
    sim2.dem_state.velocity.assign(v)
    assert sim2.check_particles() == pytest.approx(0.5, rel=1e-5)


def test_dem_substep_limit_is_loud():
    with pytest.raises(StabilityError, match="sub-steps") as ei:
        Simulation(load_scene("settling_sphere", overrides=SETTLING_QUICK + ["particles.stiffness_scale=1.0",
                                                                             "run.dem_substeps_max=2"]))
    assert "dem_substeps_max" in str(ei.value)


@pytest.fixture(scope="module")
def bed():
    """One deposited coarse-sand bed (300 grains, n = 0.40) shared by the fluidisation tests."""
    return quick_bed()


def test_moving_grains_refuse_gradient_scaling(bed):
    # with water the head of the fluidisation scene needs Δρ >> 3 % on the lattice: a clear error
    with pytest.raises(SceneError, match="viscosity"):
        Simulation(load_scene("fluidization", overrides=["fluid.kinematic_viscosity_m2_s=1e-6",
                                                         "domain.cells_per_diameter=6", "domain.buffer_cells=6"]),
                   packing=bed)


@pytest.mark.slow
def test_fluidization_onset_near_terzaghi(bed, tmp_path):
    """Upward flow raised in steps: the lift the coupling puts on the grains reaches their
    submerged weight at a gradient across the bed within 5 % of i_c = (G_s − 1)(1 − n), and the bed
    expands above it.
    Run through the product workflow, so its outputs (fluidisation PNG, USD frames) are checked too."""
    from warp_lbmdem.run import run_scene

    scene = load_scene("fluidization", overrides=fluidization_overrides(True) + ["run.output_frames=3"])
    res, folder = run_scene(scene, tmp_path / "fluid", packing=bed, progress=False)
    data = (folder / "fluidization.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    assert (folder / "scene.usda").exists() and (folder / "results.json").exists()
    fl = res.extra["fluidization"]
    print({k: v for k, v in fl.items() if k != "steps"})
    for r in fl["steps"]:
        print(r)
    steps = fl["steps"]
    assert len(steps) == 3
    # below onset the bed does not move; above it, it heaves
    assert steps[0]["expansion_d50"] < 0.1
    assert steps[-1]["expansion_d50"] > 0.5
    assert math.isfinite(fl["onset_gradient"])
    assert abs(fl["onset_error"]) < FLUIDIZATION_ONSET_TOL, fl
    # the lift grows with the gradient while the bed is fixed (Darcy)
    assert steps[1]["lift_over_weight"] > steps[0]["lift_over_weight"] * 1.3


def test_forced_dem_substeps_below_stable_is_loud():
    # run.dem_substeps fixes the sub-step count; fewer than the stable count names both time steps
    with pytest.raises(StabilityError, match="stable limit"):
        Simulation(load_scene("settling_sphere", overrides=SETTLING_QUICK + ["run.dem_substeps=1"]))
    sim = Simulation(load_scene("settling_sphere", overrides=SETTLING_QUICK + ["run.dem_substeps=40"]))
    assert sim.dem_substeps == 40


def test_light_grain_needs_virtual_mass():
    """ρ_s/ρ_f = 1.16, B = ε, 8 sub-samples per edge: the plain explicit update flips the grain's
    velocity every step and blows up (the added-mass mode, docs/accuracy.md); with the virtual mass
    C_v = 1 (Schwarz et al. 2015) the same sphere accelerates smoothly downwards."""
    ov = SETTLING_QUICK + ["fluid.psm_weighting=epsilon", "fluid.solid_subsamples=8", "run.max_steps=200",
                           "run.check_interval=50"]
    with pytest.raises(StabilityError):
        Simulation(load_scene("settling_sphere", overrides=ov + ["particles.virtual_mass=0"])).run()
    sim = Simulation(load_scene("settling_sphere", overrides=ov + ["particles.virtual_mass=1"]))
    w = []
    for _ in range(200):
        sim.step()
        w.append(float(sim.dem_state.velocity.numpy()[0][2]))
    w = np.asarray(w)
    assert np.all(w[10:] < 0.0)  # falling, no sign flips
    # step-to-step jitter (second difference) small against the speed: no period-2 mode
    jitter = np.max(np.abs(np.diff(w[10:], 2))) / abs(w[-1])
    assert jitter < 0.1, jitter
    assert -w[-1] > 2.0 * -w[19]  # still accelerating downwards


@pytest.mark.filterwarnings("ignore:Mach number")
def test_settling_run_starts_at_release_position_and_stops_below_stop_height():
    """Issue 46: particles.release_position_m is where the sphere starts; run.stop_height_m, not the
    convergence test (the speed plateaus mid-fall), ends a settling run (tiny box, 4 cells/d)."""
    ov = ["domain.size_m=[0.06,0.06,0.09]", "domain.cells_per_diameter=4", "fluid.tau=0.53", "run.max_steps=600",
          "fluid.density_kg_m3=962", "fluid.kinematic_viscosity_m2_s=1.175e-4",  # E3's oil: Ma < 0.1 at 4 cells/d
          "run.check_interval=20", "run.output_frames=0", "run.min_steps=0", "run.convergence_tol=1e300",
          "particles.release_position_m=[0.027,0.03,0.06]", "run.stop_height_m=0.045"]
    sim = Simulation(load_scene("settling_sphere", overrides=ov))
    res = sim.run()
    h = sim.history["height_m"]
    assert res.extra["release_position_m"] == [0.027, 0.03, 0.06]
    assert 0.059 < h[0] < 0.06  # the first check, 20 steps after the release at z = 0.06
    # a huge convergence_tol would have stopped any other kind at the first check
    assert res.steps < 600 and res.extra["stop"] == "stop_height" and res.converged
    assert h[-1] < 0.045 <= h[-2]
    x = sim.dem_state.position.numpy()[0]
    assert x[0] == pytest.approx(0.027, abs=1e-3) and x[1] == pytest.approx(0.03, abs=1e-3)


def test_history_rows_pass_fail_and_uncovered():
    """The velocity-history rows of the settling cases: two rows held to the tolerance when the run
    covered the record's window (each fails on its own), one failed row when it reached the floor first."""
    from warp_lbmdem.validation.cases_moving import _history_rows

    e = {"experiment_source": "ten Cate", "window_s": (0.15, 1.2), "history_covered": True,
         "history_mean_error": 0.02, "history_largest_difference": 0.041}
    rows = _history_rows("settling_sphere_E3", e, 0.05, "cpu", "")
    assert [r.passed for r in rows] == [True, True]
    assert [r.passed for r in _history_rows("x", {**e, "history_mean_error": -0.06}, 0.05, "cpu", "")] == [False, True]
    assert [r.passed for r in _history_rows("x", {**e, "history_largest_difference": 0.051}, 0.05, "cpu", "")] == [True, False]
    short = _history_rows("x", {"experiment_source": "s", "window_s": (0.15, 1.2), "history_covered": False}, 0.05, "cpu", "")
    assert len(short) == 1 and not short[0].passed and "1.2 s" in short[0].note
