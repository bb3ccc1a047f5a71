"""The resolution ladder (run.resolutions / lbmdem run --converge): bookkeeping, the prolonged start,
the GCI band against a finer run, resume, and the single-level discretisation estimate."""

import json
import math

import numpy as np
import pytest

from warp_lbmdem.bench import lattice_bed
from warp_lbmdem.cli import main
from warp_lbmdem.convergence import convergence_study
from warp_lbmdem.convergence_model import CONVERGENCE_DATA, discretisation_estimate_for
from warp_lbmdem.ladder import run_ladder
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

SA = ["run.output_frames=0", "run.max_steps=4000", "fluid.tau=1.0"]


@pytest.fixture(scope="module")
def sphere_ladder(tmp_path_factory):
    out = tmp_path_factory.mktemp("ladder") / "sa"
    rc = main(["run", "sphere_array_sc", "--quiet", "--out", str(out), "--set", "run.resolutions=[8,10,12]",
               *sum((["--set", s] for s in SA), [])])
    assert rc == 0
    return out


def test_ladder_folder_and_results(sphere_ladder, capsys):
    d = json.loads((sphere_ladder / "results.json").read_text())
    lad = d["extra"]["ladder"]
    levels = lad["levels"]
    assert [r["cells_per_diameter"] for r in levels] == [8, 10, 12]
    for r in levels:  # every level is a complete run folder of its own
        sub = sphere_ladder / "levels" / f"cpd_{r['cells_per_diameter']:02d}"
        assert json.loads((sub / "results.json").read_text())["k_m_s"] == pytest.approx(r["k_m_s"], rel=1e-12)
    assert [r["started_from_coarser"] for r in levels] == [False, True, True]
    # the reported k is the study's extrapolation of the levels' k (the arithmetic is tests/test_convergence.py's)
    st = convergence_study([8, 10, 12], [r["k_m_s"] for r in levels]).as_dict()
    assert lad["k_extrapolated_m_s"] == pytest.approx(st["f_ext"], rel=1e-12)
    assert d["k_m_s"] == pytest.approx(st["f_ext"], rel=1e-12)
    assert d["extra"]["k_finest_m_s"] == levels[-1]["k_m_s"]
    lo, hi = d["k_band_m_s"]
    assert lo < d["k_m_s"] < hi
    assert "discretisation" in d["k_uncertainty"]["holds"][0]
    for name in ("scene.toml", "resolution_ladder.png", "velocity_slice.png"):
        assert (sphere_ladder / name).exists(), name


def test_ladder_prints_the_band(tmp_path, capsys):
    out = tmp_path / "sa"
    assert main(["run", "sphere_array_sc", "--quiet", "--converge", "--out", str(out), "--set",
                 "domain.cells_per_diameter=6", *sum((["--set", s] for s in SA), [])]) == 0
    text = capsys.readouterr().out
    assert "levels 6/8/10 cells/d" in text and "±" in text and "finest level" in text


def test_ladder_resume_keeps_finished_levels(sphere_ladder, tmp_path):
    import shutil

    part = tmp_path / "part"
    shutil.copytree(sphere_ladder, part)
    (part / "results.json").unlink()
    (part / ".incomplete").write_text("")  # killed during the last level
    last = part / "levels" / "cpd_12"
    (last / "results.json").unlink()
    (last / ".incomplete").write_text("")
    res, _ = run_ladder(load_scene("sphere_array_sc", overrides=SA + ["run.resolutions=[8,10,12]"]), part,
                        resume=True, progress=False)
    lv = res.extra["ladder"]["levels"]
    assert [r["kept_from_earlier_run"] for r in lv] == [True, True, False]
    # killed after the last level finished, before the ladder's own results.json: every level is kept
    (part / "results.json").unlink()
    (part / ".incomplete").write_text("")
    res2, _ = run_ladder(load_scene("sphere_array_sc", overrides=SA + ["run.resolutions=[8,10,12]"]), part,
                         resume=True, progress=False)
    assert all(r["kept_from_earlier_run"] for r in res2.extra["ladder"]["levels"])
    assert res2.k_m_s == pytest.approx(res.k_m_s, rel=1e-12)
    first = json.loads((sphere_ladder / "results.json").read_text())
    assert res.extra["ladder"]["k_finest_m_s"] == pytest.approx(first["extra"]["k_finest_m_s"], rel=1e-3)
    # a changed scene does not get the finished levels' k: refused, naming the key
    from warp_lbmdem.errors import SceneError

    (part / "results.json").unlink()
    (part / ".incomplete").write_text("")
    with pytest.raises(SceneError, match=r"cpd_08.*\n.*fluid.tau: 1.0 → 0.9"):
        run_ladder(load_scene("sphere_array_sc", overrides=SA + ["run.resolutions=[8,10,12]", "fluid.tau=0.9"]),
                   part, resume=True, progress=False)


def test_prolonged_start_is_near_the_steady_flow():
    """A finer level started from the coarser level's steady flow begins close to its own steady k."""
    bed = lattice_bed(60)
    over = ["run.output_frames=0", "run.max_steps=3000", "domain.cells_per_diameter=6"]
    coarse = Simulation(load_scene("default", overrides=over), packing=bed)
    rc = coarse.run()
    fine = Simulation(load_scene("default", overrides=over[:2] + ["domain.cells_per_diameter=9"]), packing=bed,
                      initial_fields=coarse.steady_fields())
    fine.advance(100)
    k100 = fine.measure()["k_m_s"]
    rf = fine.run()
    assert rf.converged
    assert abs(k100 / rf.k_m_s - 1.0) < 0.05  # from rest, k at step 100 is far from steady
    assert abs(rc.k_m_s / rf.k_m_s - 1.0) > 0.005  # (the levels do differ)


@pytest.mark.slow
def test_gci_band_covers_the_fine_grid_limit_on_a_small_bed():
    """A 30-grain lattice bed: the ladder 6/8/10 cells/d, its band against the same bed at 16 cells/d
    (measured on the CPU: 0.019297, 0.017511, 0.017435 and 0.017027 m/s; 0.017083 at 24 cells/d, the
    bed's fine-grid limit to about 0.3 %).  The observed p = 10.8: with it the band was ± 0.05 % and
    missed; with Fs = 3 and p = 2 it was ± 2.3 % and held the 16 cells/d value by 0.03 %; the data-range
    floor (1.25 × 0.001862 m/s) makes it ± 13.4 %."""
    bed = lattice_bed(30)
    over = ["run.output_frames=0", "run.max_steps=6000", "run.convergence_tol=2e-4"]
    ks = []
    for n in (6, 8, 10, 16):
        ks.append(Simulation(load_scene("default", overrides=over + [f"domain.cells_per_diameter={n}"]),
                             packing=bed).run().k_m_s)
    from warp_lbmdem.ladder import ladder_summary

    rows = [{"cells_per_diameter": n, "k_m_s": k} for n, k in zip((6, 8, 10), ks[:3])]
    s = ladder_summary(rows, convergence_study([6, 8, 10], ks[:3]))
    lo, hi = s["k_band_m_s"]
    assert lo <= ks[3] <= hi, (ks, s["k_band_m_s"], s["warnings"])
    assert not s["asymptotic"] and s["study"]["p_band"] <= 2.0 and s["study"]["band_from"] == "data range"
    assert ks[3] - lo > 0.05 * ks[3]  # held with room, not by a hair


def test_data_range_floor_hand_worked():
    """The floor's arithmetic on the small bed's levels: GCI (Fs = 3, p = 2) = 3 · |0.017435 − 0.017511| /
    0.017435 / (1.25² − 1) = 0.023248, a half-width of 0.00040533 m/s; 1.25 × (0.019297 − 0.017435) =
    0.0023275 m/s is larger, so the band is the extrapolated 0.0174275 ± 0.0023275.  A ladder inside the
    asymptotic range keeps its GCI band (no floor)."""
    from warp_lbmdem.ladder import ladder_summary

    ks = [0.019297, 0.017511, 0.017435]
    rows = [{"cells_per_diameter": n, "k_m_s": k} for n, k in zip((6, 8, 10), ks)]
    s = ladder_summary(rows, convergence_study([6, 8, 10], ks))
    assert s["gci_fine"] == pytest.approx(3.0 * 0.076 / 17.435 / 0.5625, rel=1e-9)
    assert s["study"]["data_range_half_width_m_s"] == pytest.approx(1.25 * 0.001862, rel=1e-9)
    assert s["k_extrapolated_m_s"] == pytest.approx(0.0174275, abs=2e-7)
    lo, hi = s["k_band_m_s"]
    assert hi - s["k_extrapolated_m_s"] == pytest.approx(0.0023275, rel=1e-9)
    assert s["k_extrapolated_m_s"] - lo == pytest.approx(0.0023275, rel=1e-9)
    assert "data range" in s["uncertainty"]["holds"][0]
    # a coarser fourth level does not widen it: the floor spans the three levels the study uses
    rows4 = [{"cells_per_diameter": 4, "k_m_s": 0.03}] + rows
    s4 = ladder_summary(rows4, convergence_study([4, 6, 8, 10], [0.03] + ks))
    assert s4["study"]["data_range_half_width_m_s"] == pytest.approx(1.25 * 0.001862, rel=1e-9)
    # second-order levels 1 + N^-2 at 8/12/16: asymptotic, the GCI band (Fs = 1.25) stays
    ks2 = [1.0 + n**-2.0 for n in (8, 12, 16)]
    rows2 = [{"cells_per_diameter": n, "k_m_s": k} for n, k in zip((8, 12, 16), ks2)]
    s2 = ladder_summary(rows2, convergence_study([8, 12, 16], ks2))
    assert s2["asymptotic"] and "band_from" not in s2["study"]
    assert s2["k_band_m_s"][1] - s2["k_extrapolated_m_s"] == pytest.approx(s2["gci_fine"] * ks2[-1], rel=1e-12)


def test_single_level_carries_a_discretisation_estimate():
    sc = load_scene("default", overrides=["domain.cells_per_diameter=8"])
    e = discretisation_estimate_for(sc)
    assert math.isfinite(e["relative"]) and 0.0 < e["relative"] < 0.2, e
    # relative to the grid-converged k: k(8) = k_inf (1 + (a 8^-p + b 8^-q) / k_inf) of the bed's model
    m = json.loads(CONVERGENCE_DATA.read_text())["models"]["interpolated:cli"]
    assert e["relative"] == pytest.approx((m["a"] * 8.0 ** -m["p"] + m["b"] * 8.0 ** -m["q"]) / m["k_inf"], rel=1e-12)
    measured = m["k"][m["levels"].index(8)] / m["k_inf"] - 1.0  # +5.8 % above the bed's grid limit
    assert e["relative"] == pytest.approx(measured, abs=0.005)
    assert "default bed" in e["basis"]
    psm = discretisation_estimate_for(load_scene("default", overrides=["fluid.solid_boundary=psm"]))
    assert math.isfinite(psm["relative"]) and psm["relative"] > e["relative"]
    unknown = discretisation_estimate_for(load_scene("default", overrides=["fluid.interpolation=quadratic"]))
    assert not math.isfinite(unknown["relative"]) and unknown["basis"].startswith("unknown")
    assert np.isfinite(discretisation_estimate_for(sc, n=12)["relative"])


@pytest.mark.parametrize("over, needle", [
    (["run.resolutions=[8, 6]"], "run.resolutions"),
    (["run.resolutions=[8]"], "run.resolutions"),
    (["run.resolutions=[3, 8]"], "run.resolutions"),
    (["run.resolutions=[8, 10.5]"], "run.resolutions"),
    (["run.resolutions=[8, 10]", "particles.frozen=false"], "particles.frozen"),
    (["particles.deposition_s=1.5"], "particles.deposition_s"),
    (["fluid.solid_boundary=sharp"], "fluid.solid_boundary"),
    (["fluid.interpolation=cubic"], "fluid.interpolation"),
])
def test_bad_ladder_and_boundary_keys_exit_2(over, needle, capsys, tmp_path):
    args = ["run", "default", "--quiet", "--out", str(tmp_path / "x")]
    for o in over:
        args += ["--set", o]
    assert main(args) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_samples_summary_arithmetic():
    from warp_lbmdem.ladder import samples_summary, student_t975

    per = [{"seed": s, "k_m_s": k, "porosity": 0.4, "k_band_m_s": [0.97 * k, 1.03 * k]}
           for s, k in zip((0, 1, 2), (1.00e-3, 1.02e-3, 1.04e-3))]
    out = samples_summary(per)
    assert out["k_mean_m_s"] == pytest.approx(1.02e-3)
    assert out["k_std_m_s"] == pytest.approx(0.02e-3)  # sample standard deviation
    sem = 0.02e-3 / math.sqrt(3)
    assert out["k_sem_m_s"] == pytest.approx(sem)
    assert student_t975(2) == pytest.approx(4.303, abs=1e-3)
    sampling = 4.303 * sem / 1.02e-3  # the 95 % t-interval of the mean, 2 degrees of freedom
    assert out["sampling_relative"] == pytest.approx(sampling, rel=1e-4)
    total = math.sqrt(sampling**2 + 0.03**2)
    assert out["uncertainty"]["relative"] == pytest.approx(total, rel=1e-4)
    assert out["uncertainty"]["sampling_relative"] == out["sampling_relative"]
    assert out["uncertainty"]["grid_relative"] == pytest.approx(0.03)
    assert out["k_band_m_s"] == pytest.approx([1.02e-3 * (1 - total), 1.02e-3 * (1 + total)], rel=1e-4)
    one_level = samples_summary([dict(p, k_band_m_s=None) for p in per])
    assert one_level["uncertainty"]["relative"] == pytest.approx(sampling, rel=1e-4)
    assert "no grid part" in one_level["uncertainty"]["holds"][1]


def test_sampling_band_covers_the_true_mean_95_percent_of_the_time():
    """Synthetic sands whose answer is known: packings' k drawn around a true k (6 % scatter, as the default
    sand's), each with a ±3 % grid band and a grid error drawn inside it; the combined band of the mean holds
    the true k in about 95 % of the sets for 3 and for 8 packings (a 1-σ band would hold it in ~60 %)."""
    from warp_lbmdem.ladder import samples_summary

    rng = np.random.default_rng(7)
    k_true = 5.8e-3
    for n in (3, 8):
        hits = 0
        trials = 2000
        for _ in range(trials):
            grid = rng.uniform(-0.03, 0.03) / 1.96 * 1.0  # one grid error for the sand's geometry
            k = k_true * (1.0 + rng.normal(0.0, 0.06, n)) * (1.0 + grid)
            per = [{"seed": i, "k_m_s": float(x), "porosity": 0.4, "k_band_m_s": [0.97 * x, 1.03 * x]}
                   for i, x in enumerate(k)]
            lo, hi = samples_summary(per)["k_band_m_s"]
            hits += lo <= k_true <= hi
        assert 0.94 <= hits / trials <= 0.995, (n, hits / trials)


def test_first_ladder_ratio_takes_every_packing_to_the_limit():
    """run.sample_resolutions = "first": the other packings' coarsest level times the first ladder's ratio."""
    from warp_lbmdem.ladder import _sample_k, samples_summary

    levels = [{"cells_per_diameter": 8, "k_m_s": 6.0e-3}, {"cells_per_diameter": 10, "k_m_s": 5.9e-3},
              {"cells_per_diameter": 12, "k_m_s": 5.85e-3}]
    per = [{"seed": 0, "k_run_m_s": 5.7e-3, "porosity": 0.40, "k_band_m_s": [5.1e-3, 6.3e-3], "levels": levels},
           {"seed": 1, "k_run_m_s": 6.3e-3, "porosity": 0.41, "k_band_m_s": None, "levels": None},
           {"seed": 2, "k_run_m_s": 5.4e-3, "porosity": 0.39, "k_band_m_s": None, "levels": None}]
    out = _sample_k(per, 8)
    ratio = 5.7e-3 / 6.0e-3
    assert [p["k_m_s"] for p in out] == pytest.approx([5.7e-3, ratio * 6.3e-3, ratio * 5.4e-3])
    assert out[1]["k_level_m_s"] == 6.3e-3 and out[1]["grid_ratio"] == pytest.approx(ratio)
    assert "levels" not in out[0] and "k_run_m_s" not in out[2]
    s = samples_summary(out)
    assert s["discretisation_relative"] == pytest.approx(0.6e-3 / 5.7e-3)  # the first ladder's band alone
    assert "first packing's ladder band" in s["uncertainty"]["holds"][1]
    assert [p["k_m_s"] for p in _sample_k(per)] == [5.7e-3, 6.3e-3, 5.4e-3]  # "each": every sample's own k


def test_measured_model_takes_every_packing_to_the_limit():
    """run.sample_resolutions = "model": each packing's one level divided by 1 + e of the measured
    convergence model, its band ± the model's uncertainty, which is the band's grid part."""
    from warp_lbmdem.convergence_model import model_correction
    from warp_lbmdem.ladder import _sample_k, samples_summary

    mc = model_correction("interpolated", "parabolic", 16)
    # the model goes through the bed's measured levels: at 16 cells/d50 the measured k is 1.42 % above the limit
    assert 0.010 < mc["relative"] < 0.020 and 0.005 < mc["uncertainty"] < 0.02 and mc["model"] == "interpolated:parabolic"
    per = [{"seed": s, "k_run_m_s": k, "porosity": 0.4, "k_band_m_s": None, "levels": None}
           for s, k in ((0, 5.89e-3), (1, 5.69e-3), (2, 5.40e-3))]
    out = _sample_k(per, None, mc)
    assert [p["k_m_s"] for p in out] == pytest.approx([p["k_run_m_s"] / (1 + mc["relative"]) for p in per])
    assert out[1]["k_level_m_s"] == 5.69e-3 and out[1]["grid_model_relative"] == mc["relative"]
    s = samples_summary(out)
    assert s["discretisation_relative"] == pytest.approx(mc["uncertainty"])
    assert "measured convergence model" in s["uncertainty"]["holds"][1]
    assert s["uncertainty"]["relative"] == pytest.approx((s["sampling_relative"] ** 2 + mc["uncertainty"] ** 2) ** 0.5)
    for args, needle in ((("interpolated", "parabolic", 80), "outside the levels measured"),
                         (("bounce_back", "cli", 16), "outside the levels measured with bounce_back, 6..12"),
                         (("interpolated", "quadratic", 16), "no measured convergence model")):
        assert needle in model_correction(*args)["error"]


def test_the_scene_files_cuda_table_applies_on_a_gpu_only():
    """The default scene's [cuda] table (eight packings at 16 cells/d50, parabolic rule, the measured model)
    replaces the file's keys on a CUDA device; an override still wins; its keys are checked on every device."""
    from warp_lbmdem.errors import SceneError
    from warp_lbmdem.scene import check_model_plan, load_scene, scene_from_dict

    cpu, gpu = load_scene("default", device="cpu"), load_scene("default", device="cuda:0")
    assert (cpu.fluid.interpolation, cpu.run.sample_resolutions, cpu.domain.cells_per_diameter) == ("cli", "model", 8)
    assert cpu.run.resolutions is None and len(cpu.particles.seeds) == len(cpu.particles.seeds_deposition_s) == 5
    assert (gpu.fluid.interpolation, gpu.domain.cells_per_diameter, gpu.run.sample_resolutions) == ("parabolic", 16, "model")
    assert gpu.run.resolutions is None and len(gpu.particles.seeds) == len(gpu.particles.seeds_deposition_s) == 8
    assert load_scene("default") == cpu  # (no device named: the file's own keys)
    assert load_scene("default", ["domain.cells_per_diameter=24"], device="cuda:0").domain.cells_per_diameter == 24
    one = load_scene("default", ["particles.seed=3"], device="cuda:0")  # one bed: the sampling plan goes
    assert one.particles.seeds is None and one.run.sample_resolutions == "each"
    with pytest.raises(SceneError, match=r"fluid\.nope.*in \[cuda\]"):
        scene_from_dict({"fluid": {"tau": 0.8}, "cuda": {"fluid": {"nope": 1}}})
    # the plan is checked where it runs (lbmdem run, --plan), not on load: a Simulation of one bed does not use it
    for over, needle in ((["domain.cells_per_diameter=64"], r"outside the levels measured.*or run one packing with --single"),
                         (["particles.porosity=0.45"], r"this sand differs \(particles\.porosity = 0\.45, the default's 0\.4\)"),
                         (["particles.size_max_m=1.5e-3"], r"size_max_m / size_min_m = 3"),
                         (["fluid.solid_boundary=psm"], r"spread of the error with psm is not measured")):
        sc = load_scene("default", over, device="cuda:0")
        with pytest.raises(SceneError, match=needle):
            check_model_plan(sc)
    assert check_model_plan(load_scene("default", ["particles.count=600", "particles.size_min_m=1e-3",
                                                   "particles.size_max_m=2e-3"], device="cuda:0"))["model"] \
        == "interpolated:parabolic"  # (the same sand at another size)
    lad = load_scene("default", ["run.resolutions=[8, 10, 12]"])  # a ladder asked for: on the first packing
    assert lad.run.sample_resolutions == "first" and lad.particles.seeds == (0, 1, 2, 3, 4)
    with pytest.raises(SceneError, match=r"unset run\.resolutions"):
        load_scene("default", ["run.sample_resolutions=model", "run.resolutions=[8, 10, 12]"])


def test_single_runs_the_first_seeds_packing_at_one_level():
    from warp_lbmdem.commands import single_scene
    from warp_lbmdem.scene import load_scene

    sc = load_scene("default", overrides=["particles.seeds=[3, 1]", "particles.seeds_deposition_s=[0.2, 0.3]",
                                          "run.sample_resolutions=first"])
    one = single_scene(sc)
    assert one.run.resolutions is None and one.particles.seeds is None and one.particles.seed == 3
    assert one.particles.deposition_s == 0.2 and one.run.sample_resolutions == "each"


@pytest.mark.parametrize("over,needle", [
    (["particles.seeds_deposition_s=[0.3]"], "particles.seeds_deposition_s"),
    (["particles.seeds=[0, 1]", "particles.seeds_deposition_s=[0.3]"], "particles.seeds_deposition_s"),
    (["particles.seeds=[0, 1]", "particles.seeds_deposition_s=[0.3, 1.5]"], "particles.seeds_deposition_s"),
    (["run.sample_resolutions=first", "run.resolutions=[8, 10, 12]"], "run.sample_resolutions"),
    (["particles.seeds=[0, 1]", "run.sample_resolutions=first", "run.resolutions=[]"], "run.resolutions"),
])
def test_sample_keys_checked(over, needle):
    from warp_lbmdem.errors import SceneError
    from warp_lbmdem.scene import load_scene

    with pytest.raises(SceneError, match=needle.replace(".", r"\.")):
        load_scene("permeability_n039", overrides=over)


@pytest.mark.parametrize("over", [["particles.seeds=[0]"], ["particles.seeds=[1, 1]"],
                                  ["particles.seeds=[0, 1]", "particles.frozen=false"]])
def test_bad_seeds_exit_2(over, capsys, tmp_path):
    args = ["run", "permeability_n039", "--quiet", "--out", str(tmp_path / "x")]
    for o in over:
        args += ["--set", o]
    assert main(args) == 2
    assert "particles.seeds" in capsys.readouterr().err


@pytest.mark.slow
def test_several_seeds_end_to_end(tmp_path, capsys):
    """`particles.seeds`: one packing and run per seed (single level, 6 cells/d), each in its own folder;
    the run folder's k is their mean, with their scatter."""
    out = tmp_path / "s"
    rc = main(["run", "default", "--quiet", "--out", str(out), "--set", "particles.seeds=[0, 1]",
               "--set", "run.sample_resolutions=each", "--set", "domain.cells_per_diameter=6",
               "--set", "run.output_frames=0"])
    assert rc == 0
    line = capsys.readouterr().out
    d = json.loads((out / "results.json").read_text())
    ks = [json.loads((out / "samples" / f"seed_{s}" / "results.json").read_text())["k_m_s"] for s in (0, 1)]
    s = d["extra"]["samples"]
    assert ks[0] != ks[1]  # two packings
    assert d["k_m_s"] == pytest.approx(sum(ks) / 2, rel=1e-12) == s["k_mean_m_s"]
    assert s["k_std_m_s"] == pytest.approx(abs(ks[0] - ks[1]) / math.sqrt(2), rel=1e-9)
    assert "k =" in line and "between the packings" in line


def test_progress_names_the_level(tmp_path, capsys):
    rc = main(["run", "sphere_array_sc", "--out", str(tmp_path / "p"), "--set", "run.resolutions=[6, 8]",
               "--set", "run.max_steps=1200", "--set", "run.output_frames=0"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "level 1/2 (6 cells/d)" in err and "level 2/2 (8 cells/d)" in err, err[-2000:]



@pytest.mark.parametrize("over", [["particles.seed=4"], ["particles.frozen=false"], ["scene.kind=fluidization"]])
def test_an_override_to_one_bed_takes_the_scene_files_seeds_away(over):
    """The default scene packs five seeds; an override that makes it one bed (its seed, moving grains, another
    kind) runs that bed, and overriding the seeds drops the file's calibrations of its own seeds."""
    sc = load_scene("default", overrides=over)
    assert sc.particles.seeds is None and sc.particles.seeds_deposition_s is None
    assert sc.run.sample_resolutions == "each"
    both = load_scene("default", overrides=over[:1] + ["particles.seeds=[4, 5]"]) if over[0].startswith("particles.seed=") \
        else None
    if both is not None:
        assert both.particles.seeds == (4, 5) and both.particles.seeds_deposition_s is None
    assert load_scene("default").particles.seeds == (0, 1, 2, 3, 4)
