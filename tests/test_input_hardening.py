"""Bad input exits 2 with one line naming the option, key or file, before any work starts: the other
commands' options, bounded scene keys, keys a scene kind ignores, files that are not regular files,
nesting depth, archives, run-folder names, output paths and Warp's kernel cache. Cheap: --plan, or
the option checks that come before anything runs."""

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_lbmdem import run as run_mod
from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.scene import load_scene

REPO = Path(__file__).resolve().parents[1]


def exits_2(argv, capsys, *needles):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, (argv, rc, err)
    assert "Traceback" not in err and "internal error" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


@pytest.fixture
def alarm():
    """Fail (instead of hanging) a call that blocks for more than 30 s."""
    def boom(*_):
        raise TimeoutError("blocked")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(30)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


# ----------------------------------------------------------------------------- the other commands' options
@pytest.mark.parametrize("argv, needle", [
    (["stability", "--taus", "abc"], "--taus"),
    (["stability", "--taus", ""], "--taus"),
    (["stability", "--taus", "0.8,,1"], "--taus"),
    (["stability", "--taus", "0.5"], "--taus must be > 0.5"),
    (["stability", "--cells", "0"], "--cells must be ≥ 4"),
    (["stability", "--solid-fraction", "5"], "--solid-fraction must be > 0 and ≤ 0.523599"),
    (["stability", "--max-steps", "0"], "--max-steps must be ≥ 1"),
    (["stability", "--tolerance", "-1"], "--tolerance must be > 0 and < 1"),
    (["stability", "--machs", "nan"], "--machs"),
    (["stability", "--machs", "0.1,inf"], "--machs"),
    (["stability", "--collisions", ","], "--collisions"),
    (["bench", "dem", "--particles", "-10"], "--particles must be ≥ 1"),
    (["bench", "lbm", "--steps", "0"], "--steps must be ≥ 1"),
    (["bench", "lbm", "--steps", "-5"], "--steps must be ≥ 1"),
    (["bench", "lbm", "--size", "1300"], "int32 cell index"),
    (["bench", "lbm", "--size", "0"], "--size must be ≥ 2"),
    (["bench", "coupled", "--cells-per-diameter", "2"], "--cells-per-diameter"),
    (["bench", "lbm", "--threads", "0"], "--threads must be ≥ 1"),
    (["rev", "image_sample", "--tolerance", "5"], "--tolerance must be > 0 and < 1"),
    (["rev", "image_sample", "--max-tiles", "-1"], "--max-tiles must be ≥ 0"),
    (["rev", "image_sample", "--sizes", "abc"], "--sizes"),
    (["validate", "--tolerance-scale", "-1"], "--tolerance-scale"),
    (["validate", "--tolerance-scale", "nan"], "--tolerance-scale"),
    (["run", "default", "--plan", "--ranks", "0"], "--ranks must be"),
    (["run", "default", "--plan", "--ranks", "-1"], "--ranks must be"),
    (["run", "default", "--plan", "--ranks", "10000"], "--ranks 10000"),
    (["run", "default", "--ranks", "2"], "--ranks is used only with --plan"),
])
def test_command_options_are_checked_before_work(argv, needle, capsys, monkeypatch):
    from warp_lbmdem.studies import stability
    from warp_lbmdem import validation

    def never(*a, **k):
        raise AssertionError("the work started before the options were checked")

    monkeypatch.setattr(stability, "stability_map", never)
    monkeypatch.setattr(validation, "run_cases", never)
    exits_2(argv, capsys, needle)


def test_bench_lbm_box_beyond_memory_is_refused_by_the_plan_not_memoryerror(monkeypatch):
    from warp_lbmdem import memory_plan
    from warp_lbmdem.memory_plan import check_box

    monkeypatch.setattr(memory_plan, "device_memory", lambda device=None: (8 * 2**30, "cpu", False))
    with pytest.raises(SceneError, match=r"bench lbm --size.*needs ~.* GiB on cpu.*cells a side fit"):
        check_box((900, 900, 900), "fp32", "cpu")
    assert check_box((64, 64, 64), "fp32", "cpu") > 0


def test_plan_ranks_within_the_lattice_pass(capsys):
    assert main(["run", "default", "--plan", "--ranks", "2"]) == 0
    assert "rank" in capsys.readouterr().out


def test_tradeoff_out_an_existing_file_is_refused_before_the_sweep(tmp_path, capsys, monkeypatch):
    from warp_lbmdem.studies import tradeoff

    monkeypatch.setattr(tradeoff, "run_tradeoff", lambda *a, **k: pytest.fail("the sweep ran"))
    f = tmp_path / "file.csv"
    f.write_text("x")
    exits_2(["tradeoff", "poiseuille", "--sweep", "fluid.tau=0.8,0.9", "--out", str(f)], capsys, "is a file")
    exits_2(["stability", "--out", str(f)], capsys, "is a file")
    assert f.read_text() == "x"


def test_validate_json_path_is_checked_before_the_cases_run(tmp_path, capsys, monkeypatch):
    from warp_lbmdem import validation

    monkeypatch.setattr(validation, "run_cases", lambda *a, **k: pytest.fail("the cases ran"))
    exits_2(["validate", "poiseuille", "--json", str(tmp_path)], capsys, "is a folder")
    exits_2(["validate", "poiseuille", "--json", str(tmp_path / "no" / "x.json")], capsys, "does not exist")
    monkeypatch.setenv("LBMDEM_VALIDATE_TOLERANCE_SCALE", "abc")
    exits_2(["validate", "poiseuille"], capsys, "LBMDEM_VALIDATE_TOLERANCE_SCALE")


def test_plan_refuses_what_the_run_refuses_at_once(capsys):
    exits_2(["run", "default", "--plan", "--set", "particles.count=50"], capsys, "particles.count = 50",
            "particles.count ≥")
    assert main(["run", "default", "--plan"]) == 0


# ----------------------------------------------------------------------------- bounded keys
@pytest.mark.parametrize("scene, key, value, needle", [
    ("default", "fluid.magic_lambda", "1e300", "fluid.magic_lambda must be ≤ 1"),
    ("default", "fluid.magic_lambda", "0", "fluid.magic_lambda must be > 0"),
    ("settling_sphere", "material.youngs_modulus_pa", "1e300", "material.youngs_modulus_pa must be ≤ 1e+13"),
    ("settling_sphere", "run.gravity_m_s2", "0", "run.gravity_m_s2 must be > 0"),
    ("default", "run.gravity_m_s2", "1e9", "run.gravity_m_s2 must be ≤"),
    ("default", "particles.size_min_m", "1e-300", "particles.size_max_m / particles.size_min_m must be ≤ 1e"),
    ("default", "particles.size_max_m", "1e300", "particles.size_max_m must be ≤ 10"),
])
def test_numeric_keys_are_bounded(scene, key, value, needle):
    with pytest.raises(SceneError, match=needle.replace("+", r"\+")):
        load_scene(scene, [f"{key}={value}"])


def test_the_packaged_values_stay_inside_the_new_bounds():
    assert load_scene("default", ["fluid.magic_lambda=0.25"]).fluid.magic_lambda == 0.25
    assert load_scene("settling_sphere").run.gravity_m_s2 == 9.81


def test_a_key_a_kind_ignores_is_refused():
    with pytest.raises(SceneError, match="domain.lateral = 'periodic' is not implemented for scene.kind = 'poiseuille'"):
        load_scene("poiseuille", ["domain.lateral=periodic"])
    # unset, it resolves to the walls the duct has (the printed error basis is the duct's exact flow)
    from warp_lbmdem.scene import scene_from_dict, scene_to_dict

    d = scene_to_dict(load_scene("poiseuille"))
    del d["domain"]["lateral"]
    sc = scene_from_dict(d)
    assert sc.domain.lateral == "walls"
    from warp_lbmdem.convergence_model import discretisation_estimate_for

    assert "open on its sides" not in discretisation_estimate_for(sc)["basis"]
    with pytest.raises(SceneError, match="domain.size_m is used only by"):
        load_scene("default", ["domain.size_m=[1e-3, 1e-3, 1e-3]"])
    with pytest.raises(SceneError, match="flow.gradient_steps is used only by scene.kind = 'fluidization'"):
        load_scene("default", ["flow.gradient_steps=[0.1, 0.2]"])
    assert load_scene("fluidization").flow.gradient_steps


def _rows(ns, ks):
    return [{"cells_per_diameter": n, "k_m_s": k} for n, k in zip(ns, ks)]


def test_a_ladder_band_reaching_a_negative_k_is_not_given():
    from warp_lbmdem.convergence import convergence_study
    from warp_lbmdem.ladder import ladder_summary, uncertainty_line

    ns, ks = [4, 5], [2.0e-3, 1.0e-3]  # two coarse levels far apart: the GCI is wider than k
    s = ladder_summary(_rows(ns, ks), convergence_study(ns, ks))
    assert all(math.isnan(x) for x in s["k_band_m_s"]) and math.isnan(s["uncertainty"]["relative"])
    line = uncertainty_line(s)
    assert "no uncertainty band" in line and "cannot be estimated" in line and "nan" not in line
    # levels that agree keep their band, above zero
    ns, ks = [8, 10, 12], [5.40e-3, 5.55e-3, 5.63e-3]
    s = ladder_summary(_rows(ns, ks), convergence_study(ns, ks))
    lo, hi = s["k_band_m_s"]
    assert 0 < lo < hi and "±" in uncertainty_line(s)


def test_samples_with_an_unestimated_band_give_no_band_of_the_mean():
    from warp_lbmdem.ladder import samples_line, samples_summary

    per = [{"k_m_s": 1e-3, "porosity": 0.4, "k_band_m_s": [0.9e-3, 1.1e-3]},
           {"k_m_s": 1.1e-3, "porosity": 0.41, "k_band_m_s": [None, None]}]
    s = samples_summary(per)
    assert math.isnan(s["uncertainty"]["relative"])
    assert "no uncertainty band" in samples_line(s) and "nan" not in samples_line(s)


# ----------------------------------------------------------------------------- files and start-up
def test_a_fifo_scene_file_is_refused_not_read(tmp_path, capsys, alarm):
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    exits_2(["run", str(fifo), "--plan"], capsys, "FIFO", "scene.toml")


@pytest.mark.parametrize("dev", ["/dev/zero", "/dev/urandom"])
def test_a_device_as_scene_or_packing_file_is_refused(dev, capsys, alarm):
    exits_2(["run", dev, "--plan"], capsys, "a device", dev)
    exits_2(["run", "default", "--plan", "--set", "particles.source=file", "--set", f"particles.file={dev}"],
            capsys, "particles.file", "a device")


def test_a_scene_file_larger_than_the_bound_is_refused(tmp_path, capsys):
    from warp_lbmdem.files import MAX_SCENE_BYTES

    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(MAX_SCENE_BYTES + 1)
    exits_2(["run", str(big), "--plan"], capsys, "big.toml", "more than")


def test_values_nested_thousands_deep_exit_2(tmp_path, capsys):
    deep = tmp_path / "deep.toml"
    deep.write_text("[fluid]\ntau = " + "[" * 5000 + "]" * 5000 + "\n")
    exits_2(["run", str(deep), "--plan"], capsys, "nested too deeply")
    exits_2(["run", "default", "--plan", "--set", "fluid.tau=" + "[" * 5000 + "]" * 5000], capsys,
            "nested too deeply")
    exits_2(["run", "default", "--plan", "--set", "fluid.tau=" + "{a=" * 5000 + "1" + "}" * 5000], capsys,
            "nested too deeply")
    # nested a few hundred deep (TOML parses it): the key's type error, its value shortened
    err = exits_2(["run", "default", "--plan", "--set", "fluid.tau=" + "[" * 300 + "1" + "]" * 300], capsys,
                  "fluid.tau must be a number")
    assert len(err) < 400


def test_a_packing_zip_bomb_is_refused_before_it_is_inflated(tmp_path, capsys, monkeypatch):
    """Zeros deflate ~1000 times; real grain positions hardly at all (the floor lowered so that the
    archive stays small)."""
    from warp_lbmdem import files, packing

    monkeypatch.setattr(files, "INFLATION_FLOOR", 2**20)
    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, positions=np.zeros((200_000, 3)), radii=np.full(200_000, 1e-4))
    assert bomb.stat().st_size < 100_000
    real = np.load
    monkeypatch.setattr(packing.np, "load", lambda *a, **k: pytest.fail("inflated") if str(a[0]) == str(bomb)
                        else real(*a, **k))
    exits_2(["run", "default", "--plan", "--set", "particles.source=file", "--set", f"particles.file={bomb}"],
            capsys, "bomb.npz", "'positions'", "before it is inflated")


def test_real_numbers_pass_the_inflation_check(tmp_path, monkeypatch):
    from warp_lbmdem import files
    from warp_lbmdem.files import npz_members

    monkeypatch.setattr(files, "INFLATION_FLOOR", 2**20)
    rng = np.random.default_rng(0)
    p = tmp_path / "real.npz"
    np.savez_compressed(p, positions=rng.uniform(0, 1e-2, (200_000, 3)), radii=rng.uniform(1e-4, 2e-4, 200_000))
    assert npz_members(p, "real.npz")["positions"] == ((200_000, 3), np.dtype(float))


@pytest.mark.parametrize("name", ["../../x", "/abs/olute", "..", "a b/../c"])
def test_the_default_run_folder_stays_inside_runs(name, tmp_path, capsys, monkeypatch):
    seen = []

    def fake(scene, out, **kw):
        seen.append(Path(out))
        raise SceneError("stop here")

    monkeypatch.setattr(run_mod, "run_scene", fake)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "poiseuille", "--quiet", "--set", f"scene.name={name!r}".replace("'", '"')]) == 2
    (out,) = seen
    assert out.parent == Path("runs") and not out.is_absolute() and ".." not in out.parts
    assert (tmp_path / out).resolve().is_relative_to(tmp_path / "runs")


def test_an_out_name_too_long_exits_2(tmp_path, capsys):
    exits_2(["run", "poiseuille", "--quiet", "--out", str(tmp_path / ("x" * 300))], capsys, "--out", "bytes")


def test_an_out_below_a_folder_that_cannot_be_searched_exits_2(tmp_path, capsys, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    # (as root every folder can be searched: the permission is denied through os.access)
    monkeypatch.setattr(os, "access", lambda p, m, **k: False if Path(p) == locked and m & os.X_OK else real(p, m, **k))
    exits_2(["run", "poiseuille", "--quiet", "--out", str(locked / "run")], capsys, "cannot be searched", "locked")


def _cli(env_extra, *argv):
    env = {k: v for k, v in os.environ.items() if k not in ("WARP_CACHE_PATH", "XDG_CACHE_HOME")}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-m", "warp_lbmdem.cli", *argv], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)


def test_a_warp_cache_path_that_is_not_a_folder_is_one_line_exit_2(tmp_path):
    f = tmp_path / "not_a_folder"
    f.write_text("")
    r = _cli({"WARP_CACHE_PATH": str(f)}, "run", "poiseuille", "--plan")
    assert r.returncode == 2, r.stderr
    assert "WARP_CACHE_PATH" in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_an_unwritable_default_kernel_cache_falls_back_to_a_temporary_one(tmp_path):
    home = tmp_path / "home_is_a_file"
    home.write_text("")
    r = _cli({"HOME": str(home)}, "run", "poiseuille", "--plan")
    assert r.returncode == 0, r.stderr
    assert "temporary cache" in r.stderr and "Traceback" not in r.stderr
    assert "plan of scene poiseuille" in r.stdout


_TOKENS = ["abc", "", ",", "nan", "inf", "-1", "0", "1e300", "0.8,0.8", "0.6,x", " ", "1,2,3", "-0", "1e-300"]


@pytest.mark.parametrize("i", range(30))
def test_fuzzed_command_options_never_start_work_on_bad_input(i, capsys, monkeypatch):
    """Random values for the numeric options of stability and bench: exit 2 naming the option (argparse's
    own exit 2 for a value that is not a number), or the work starts with values in range."""
    from warp_lbmdem import bench
    from warp_lbmdem.studies import stability

    class Started(BaseException):  # (not an Exception: the command line would report it as an internal error)
        pass

    def started(*a, **k):
        raise Started

    monkeypatch.setattr(stability, "stability_map", started)
    monkeypatch.setattr(bench, "bench_lbm", started)
    rng = np.random.default_rng(2000 + i)
    opt = str(rng.choice(["--taus", "--machs", "--cells", "--solid-fraction", "--tolerance", "--max-steps",
                          "bench:--size", "bench:--steps", "bench:--threads"]))
    tok = str(rng.choice(_TOKENS))
    argv = (["bench", "lbm", opt[6:], tok] if opt.startswith("bench:") else ["stability", opt, tok])
    try:
        rc = main(argv)
    except Started:
        return  # (a value in range: the work would start)
    except SystemExit as e:  # argparse: not an int / float at all
        assert e.code == 2
        return
    err = capsys.readouterr().err
    assert rc == 2 and opt.split(":")[-1] in err and "internal error" not in err, (argv, rc, err)
