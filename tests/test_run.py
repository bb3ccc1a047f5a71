"""The product: `lbmdem run` end to end on the default scene, outputs, bad input, resume."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.checkpoints import load_checkpoint
from warp_lbmdem.packing import Packing
from warp_lbmdem.run import run_scene
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation


# the default scene on coarser levels: its three packings (each one deposition, from its calibration), the
# ladder at 5 and 6 cells per d50 on the first; the packaged scene as it ships is the slow test below
# the default sand's first three packings (with their calibrations) through the first packing's ladder, on
# coarser levels and shortened
SMALL_DEFAULT = ["--set", "particles.seeds=[0, 1, 2]", "--set",
                 "particles.seeds_deposition_s=[0.357153710561809, 0.3827585799434381, 0.3463276043474858]",
                 "--set", "run.sample_resolutions=first", "--set", "run.resolutions=[5, 6]", "--set", "run.max_steps=300",
                 "--set", "run.min_steps=300"]


@pytest.fixture(scope="module")
def default_set(tmp_path_factory):
    """The packaged default scene on coarser levels and shortened, run once through the CLI: its folder."""
    out = tmp_path_factory.mktemp("runs") / "default"
    rc = main(["run", "--out", str(out), "--quiet", *SMALL_DEFAULT, "--set", "run.output_frames=3",
               "--set", "run.check_interval=100"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def default_run(default_set):
    """The default run's first packing: a complete ladder run folder."""
    return default_set / "samples" / "seed_0"


def _check_default_results(folder):
    d = json.loads((folder / "results.json").read_text())
    for key in ("k_m_s", "K_m2", "porosity", "reynolds", "mach", "steps", "converged", "wall_time_s", "device",
                "units", "history", "scene_resolved", "counters"):
        assert key in d
    assert math.isfinite(d["k_m_s"]) and d["k_m_s"] > 0
    assert d["K_m2"] == pytest.approx(d["k_m_s"] * 1e-6 / 9.81)
    assert 0.35 < d["porosity"] < 0.45
    assert d["mach"] < 0.1
    # model only what a scene requires: a frozen bed is voxelised once and never steps the DEM
    assert d["counters"]["dem_steps"] == 0
    assert d["counters"]["voxelisations"] == 1
    # the permeability is within a factor 4 of Carman-Kozeny at these coarse resolutions
    assert 0.25 < d["k_m_s"] / d["carman_kozeny_k_m_s"] < 4.0
    assert not (folder / ".incomplete").exists()
    return d


def test_default_scene_results_json(default_run):
    _check_default_results(default_run)


@pytest.mark.slow
def test_packaged_default_scene_results_json(tmp_path):
    """The default scene as it ships (five packings of 300 grains, each through the measured model), shortened to
    600 steps a packing."""
    out = tmp_path / "default"
    assert main(["run", "--out", str(out), "--quiet", "--set", "run.max_steps=600", "--set", "run.output_frames=0",
                 "--set", "run.check_interval=100"]) == 0
    d = _check_default_results(out / "samples" / "seed_0")
    assert d["scene_resolved"]["particles"]["count"] == 300


def test_default_scene_usd_stage(default_run):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(default_run / "scene.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(1.0)
    assert UsdGeom.GetStageUpAxis(stage) == "Z"
    assert stage.GetTimeCodesPerSecond() > 0
    assert stage.GetEndTimeCode() > stage.GetStartTimeCode()
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Grains"))
    samples = pts.GetPointsAttr().GetTimeSamples()
    assert len(samples) == 3
    n = len(Packing.load(default_run / "packing.npz").radii)
    assert len(pts.GetPointsAttr().Get(samples[0])) == n
    assert len(pts.GetWidthsAttr().Get(samples[0])) == n
    mesh = stage.GetPrimAtPath("/World/Fluid/slice_y")
    assert mesh.IsValid()


def test_default_scene_pngs(default_run):
    for name in ("velocity_slice.png", "convergence.png"):
        data = (default_run / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


@pytest.mark.parametrize("args,needle", [
    (["--set", "fluid.taux=1"], "fluid.taux"),
    (["--set", "run.max_steps=abc"], "run.max_steps"),
    (["--set", "fluid.tau=0.5"], "fluid.tau"),
    (["--set", "particles.size_min_m=-1e-3"], "particles.size_min_m"),
    (["--set", "particles.porosity=0.9"], "particles.porosity"),
])
def test_bad_input_exit_code_2_names_key(tmp_path, capsys, args, needle):
    out = tmp_path / "bad"
    rc = main(["run", "--out", str(out), "--quiet"] + args)
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()  # no half-written folder


def test_unreadable_scene_file_exit_code_2(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2
    assert "missing.toml" in capsys.readouterr().err


def test_console_script_info():
    r = subprocess.run([sys.executable, "-m", "warp_lbmdem.cli", "info"], capture_output=True, text=True)
    assert r.returncode == 0
    assert "warp" in r.stdout and "cpu" in r.stdout


def test_resume_reaches_same_k(default_run, tmp_path):
    packing = Packing.load(default_run / "packing.npz")
    overrides = ["run.max_steps=400", "run.check_interval=100", "run.checkpoint_interval=200",
                 "run.output_frames=0", "run.min_steps=400", "run.resolutions=[5, 6]"]
    scene = load_scene("default", overrides=overrides)
    full, _ = run_scene(scene, tmp_path / "full", progress=False, packing=packing)
    # "interrupted": the same run stopped at step 200 (its last checkpoint) ...
    part = tmp_path / "part"
    run_scene(load_scene("default", overrides=overrides + ["run.max_steps=200", "run.min_steps=200"]), part,
              progress=False, packing=packing)
    (part / ".incomplete").write_text("")  # as a killed run leaves it
    # ... then resumed to 400
    first_wall = load_checkpoint(sorted((part / "checkpoints").glob("step_*.npz"))[-1])[2]["wall_time_s"]
    resumed, _ = run_scene(scene, part, resume=True, progress=False, packing=packing)
    assert resumed.extra["resumed_from_step"] == 200
    # wall_time_s covers both segments: the first one's time up to its checkpoint plus this one's
    assert first_wall > 0 and resumed.extra["segment_wall_time_s"] > 0
    assert resumed.wall_time_s == pytest.approx(first_wall + resumed.extra["segment_wall_time_s"])
    assert resumed.steps == full.steps == 400
    assert resumed.k_m_s == pytest.approx(full.k_m_s, rel=1e-6)
    # the checkpoint holds every lattice cell: the run resumes with the fluid cells stored only
    # (fluid.storage = "fluid"), whose steps are the lattice storage's bit for bit
    (part / ".incomplete").write_text("")
    for ck in sorted((part / "checkpoints").glob("step_*.npz"))[1:]:
        ck.unlink()  # back to the step-200 checkpoint
    fluid = load_scene("default", overrides=overrides + ["fluid.storage=fluid"])
    resumed2, _ = run_scene(fluid, part, resume=True, progress=False, packing=packing)
    assert resumed2.extra["resumed_from_step"] == 200
    assert resumed2.k_m_s == full.k_m_s


def test_python_api_user_kernel_between_steps(default_run):
    import warp as wp

    @wp.kernel
    def count_fast(u: wp.array(dtype=wp.vec3), limit: float, n: wp.array(dtype=wp.int32)):
        i = wp.tid()
        if wp.length(u[i]) > limit:
            wp.atomic_add(n, 0, 1)

    scene = load_scene("default", overrides=["run.max_steps=200", "run.min_steps=0"])
    sim = Simulation(scene, packing=Packing.load(default_run / "packing.npz"))
    seen = []

    def cb(s):
        if s.step_count % 100 == 0:  # run() writes u on the last step of each check interval
            n = wp.zeros(1, dtype=wp.int32)
            wp.launch(count_fast, dim=s.fluid_state.u.shape[0], inputs=[s.fluid_state.u, 0.0, n])
            seen.append(int(n.numpy()[0]))

    sim.callbacks.append(cb)
    res = sim.run()
    assert seen and all(v > 0 for v in seen)
    assert np.isfinite(res.k_m_s)


def test_resume_moving_grains_same_trajectory(tmp_path):
    """A settling-sphere run stopped at its checkpoint and resumed follows the uninterrupted run:
    the checkpoint holds the grains, their contacts, the cell flags and the last voxelisation."""
    from warp_lbmdem.validation.cases_moving import SETTLING_QUICK

    overrides = SETTLING_QUICK + ["run.max_steps=300", "run.check_interval=50", "run.checkpoint_interval=150",
                                  "run.output_frames=0", "run.min_steps=300"]
    full, _ = run_scene(load_scene("settling_sphere", overrides=overrides), tmp_path / "full", progress=False)
    part = tmp_path / "part"
    run_scene(load_scene("settling_sphere", overrides=overrides + ["run.max_steps=150", "run.min_steps=150"]), part,
              progress=False)
    (part / ".incomplete").write_text("")
    resumed, _ = run_scene(load_scene("settling_sphere", overrides=overrides), part, resume=True, progress=False)
    assert resumed.extra["resumed_from_step"] == 150
    assert resumed.steps == full.steps == 300
    w_full = np.asarray(full.history["settling_velocity_m_s"])
    w_res = np.asarray(resumed.history["settling_velocity_m_s"])
    assert w_res.shape == w_full.shape
    assert np.allclose(w_res, w_full, rtol=1e-5, atol=1e-9)
    assert np.allclose(resumed.history["height_m"], full.history["height_m"], rtol=1e-6)
    assert resumed.counters == full.counters  # fluid steps, DEM steps, voxelisations continue


def test_fluidization_resume_mid_gradient(tmp_path):
    """A fluidisation run killed in its second gradient step resumes from the checkpoint there: the
    finished step's row is kept, the running one continues from its start, and the table equals
    the uninterrupted run's."""
    from warp_lbmdem.validation.cases_moving import fluidization_overrides, quick_bed

    ov = fluidization_overrides(True) + ["flow.gradient_steps=[0.5,0.8]", "run.max_steps=200", "run.min_steps=200",
                                         "run.check_interval=50", "run.checkpoint_interval=100"]
    full, folder = run_scene(load_scene("fluidization", overrides=ov), tmp_path / "run", progress=False,
                             packing=quick_bed())
    ck = sorted((folder / "checkpoints").glob("step_*.npz"))
    assert [p.name for p in ck][-2:] == ["step_000000300.npz", "step_000000400.npz"]
    ck[-1].unlink()  # as if killed between steps 300 and 400 (inside the second gradient step)
    (folder / ".incomplete").write_text("")
    resumed, _ = run_scene(load_scene("fluidization", overrides=ov), folder, resume=True, progress=False,
                           packing=quick_bed())
    assert resumed.extra["resumed_from_step"] == 300
    a, b = full.extra["fluidization"], resumed.extra["fluidization"]
    assert len(b["steps"]) == len(a["steps"]) == 2
    for ra, rb in zip(a["steps"], b["steps"]):
        assert rb["steps"] == ra["steps"]
        assert rb["lift_over_weight"] == pytest.approx(ra["lift_over_weight"], rel=1e-6)
        assert rb["bed_height_m"] == pytest.approx(ra["bed_height_m"], rel=1e-9)
    assert b["onset_gradient"] == pytest.approx(a["onset_gradient"], rel=1e-6)


def test_sample_set_with_the_ladder_on_the_first_packing(default_set):
    """The default scene's path on coarse levels: three packings, each one deposition (their calibrations
    given), the ladder on the first, the others at its coarsest level through its grid ratio; the top
    results.json holds the sand's k, both parts of the band and no single packing's lattice figures."""
    out = default_set
    d = json.loads((out / "results.json").read_text())
    s = d["extra"]["samples"]
    first = json.loads((out / "samples" / "seed_0" / "results.json").read_text())
    lad = first["extra"]["ladder"]
    ratio = lad["k_extrapolated_m_s"] / next(r["k_m_s"] for r in lad["levels"] if r["cells_per_diameter"] == 5)
    ks = [first["k_m_s"]]
    for seed in (1, 2):
        one = json.loads((out / "samples" / f"seed_{seed}" / "results.json").read_text())
        assert one["scene_resolved"]["domain"]["cells_per_diameter"] == 5
        ks.append(ratio * one["k_m_s"])
        assert abs(one["porosity"] - 0.40) <= 0.005  # one deposition, at the target porosity
    assert [p["k_m_s"] for p in s["samples"]] == pytest.approx(ks, rel=1e-12)
    assert d["k_m_s"] == pytest.approx(np.mean(ks), rel=1e-12)
    u = d["k_uncertainty"]
    assert u["relative"] == pytest.approx(math.hypot(u["sampling_relative"], u["grid_relative"]))
    assert u["grid_relative"] == pytest.approx(0.5 * (lad["k_band_m_s"][1] - lad["k_band_m_s"][0]) / first["k_m_s"])
    for key in ("steps", "hydraulic_gradient", "discharge_velocity_m_s", "history"):
        assert key not in d
    assert d["device_name"] and d["warp_version"]
    from warp_lbmdem.ladder import samples_line

    line = samples_line(s)
    assert "mean of 3 packings" in line and "sampling ±" in line and "grid ±" in line
    assert (out / "resolution_ladder.png").is_file()  # the first packing's pictures at the top


def test_the_default_plan_takes_each_packing_to_the_limit_by_the_measured_model(tmp_path, capsys):
    """The default scene's plan (run.sample_resolutions = "model") through the CLI, on two of its packings and
    shortened: each packing's one level at 8 cells/d50 divided by 1 + e of the measured model, the grid part
    that correction's uncertainty, and the printed line naming both parts."""
    from warp_lbmdem.convergence_model import model_correction

    out = tmp_path / "m"
    rc = main(["run", "--out", str(out), "--quiet", "--set", "particles.seeds=[0, 1]", "--set",
               "particles.seeds_deposition_s=[0.357153710561809, 0.3827585799434381]", "--set", "run.max_steps=300",
               "--set", "run.min_steps=300", "--set", "run.output_frames=0"])
    assert rc == 0
    printed = capsys.readouterr().out
    mc = model_correction("interpolated", "cli", 8)
    d = json.loads((out / "results.json").read_text())
    ks = []
    for seed in (0, 1):
        one = json.loads((out / "samples" / f"seed_{seed}" / "results.json").read_text())
        assert one["scene_resolved"]["domain"]["cells_per_diameter"] == 8 and "ladder" not in (one.get("extra") or {})
        ks.append(one["k_m_s"] / (1 + mc["relative"]))
    assert [p["k_m_s"] for p in d["extra"]["samples"]["samples"]] == pytest.approx(ks, rel=1e-12)
    assert d["k_m_s"] == pytest.approx(np.mean(ks), rel=1e-12)
    assert d["k_uncertainty"]["grid_relative"] == pytest.approx(mc["uncertainty"], rel=1e-9)
    gm = d["extra"]["samples"]["grid_model"]
    assert gm["model"] == "interpolated:cli" and gm["relative"] == mc["relative"] and "spread between packings" in gm["basis"]
    assert "mean of 2 packings" in printed and f"grid ±{mc['uncertainty'] * 100:.1f} %" in printed


def test_a_resumed_sample_set_keeps_only_samples_that_ran_what_it_asks(default_set, tmp_path):
    """A sample set interrupted after its samples finished: a resume with the same scene writes the same k;
    one that asks another plan (each packing its own ladder) refuses the kept samples instead of mixing a
    single level's k with extrapolated ones."""
    import shutil

    from warp_lbmdem.run_folder import INCOMPLETE_MARKER

    def interrupted(name):
        out = tmp_path / name
        shutil.copytree(default_set, out)
        (out / "results.json").unlink()
        (out / INCOMPLETE_MARKER).write_text("")
        return out

    args = ["run", "--quiet", *SMALL_DEFAULT, "--set", "run.output_frames=3", "--set", "run.check_interval=100"]
    same = interrupted("same")
    assert main([*args, "--out", str(same), "--resume"]) == 0
    k = json.loads((default_set / "results.json").read_text())["k_m_s"]
    assert json.loads((same / "results.json").read_text())["k_m_s"] == k
    other = interrupted("other")
    assert main([*args, "--set", "run.sample_resolutions=each", "--out", str(other), "--resume"]) == 2
    assert not (other / "results.json").exists()
