"""Run folders: nothing lost, nothing silently wrong.  ``--overwrite`` removes an earlier run only once the
new input has passed, and only a run's files; ``--resume`` continues interrupted runs only; a ladder's
levels are planned up front and resume as the uninterrupted ladder runs; an interrupt (Ctrl-C, SIGTERM)
says what a resume will do; one run at a time per folder (its lock file).  Tiny runs, CPU-friendly."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from warp_lbmdem.checkpoints import latest_checkpoint
from warp_lbmdem.cli import main
from warp_lbmdem.run_folder import INCOMPLETE_MARKER, LOCK_NAME, PROLONG_FIELDS, RunFolder, foreign_entries

ROOT = Path(__file__).resolve().parents[1]
DUCT = ["run.output_frames=0", "run.check_interval=100", "run.max_steps=200", "run.min_steps=200"]
LADDER = ["run.output_frames=0", "run.check_interval=100", "run.max_steps=200", "run.min_steps=200",
          "run.resolutions=[6, 8, 10]"]


def _sets(sets):
    return [a for s in sets for a in ("--set", s)]


def _run(scene, out, sets, *extra):
    return main(["run", scene, "--out", str(out), "--quiet", *_sets(sets), *extra])


def _snapshot(folder):
    """Every file under ``folder`` with its bytes (the marker and lock included)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_duct(tmp_path_factory):
    out = tmp_path_factory.mktemp("duct") / "run"
    assert _run("poiseuille", out, DUCT + ["run.output_frames=1", "run.checkpoint_interval=100"]) == 0
    return out


@pytest.fixture(scope="module")
def finished_ladder(tmp_path_factory):
    out = tmp_path_factory.mktemp("ladder") / "run"
    assert _run("sphere_array_sc", out, LADDER) == 0
    return out


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


# ----------------------------------------------------------------------------- 1: check before touching


@pytest.mark.parametrize("case", ["memory", "nan_packing", "bad_key"])
def test_overwrite_with_a_refused_input_keeps_the_earlier_run(finished_duct, tmp_path, capsys, case):
    """The earlier run (results, checkpoints, pictures) is untouched when the new input is refused: a
    memory plan over the limit, a packing file with NaN, a key out of range."""
    out = _copy(finished_duct, tmp_path / "run")
    before = _snapshot(out)
    if case == "memory":
        rc = _run("poiseuille", out, DUCT + ["run.memory_limit_gb=0.001"], "--overwrite")
        needle = "memory plan"
    elif case == "nan_packing":
        bad = tmp_path / "bed.npz"
        np.savez(bad, positions=np.full((3, 3), np.nan), radii=np.full(3, 4e-4))
        rc = _run("default", out, ["particles.source=file", f"particles.file={bad}", "run.output_frames=0"],
                  "--overwrite", "--single")
        needle = "bed.npz"
    else:
        rc = _run("poiseuille", out, DUCT + ["fluid.tau=0.4"], "--overwrite")
        needle = "fluid.tau"
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert _snapshot(out) == before
    assert not RunFolder.is_incomplete(out)


def test_overwrite_of_a_ladder_whose_finest_level_does_not_fit_keeps_it(finished_ladder, tmp_path, capsys):
    out = _copy(finished_ladder, tmp_path / "run")
    before = _snapshot(out)
    limit = _limit_between_levels(8, 10)
    assert _run("sphere_array_sc", out, LADDER + [f"run.memory_limit_gb={limit}"], "--overwrite") == 2
    err = capsys.readouterr().err
    assert "10 cells/d" in err and "run.resolutions" in err and "memory plan" in err
    assert _snapshot(out) == before


def test_overwrite_of_an_image_ladder_with_a_closed_image_keeps_it(tmp_path, capsys):
    rod = np.zeros((8, 6, 6), dtype=np.uint8)
    rod[:, 2:4, 2:4] = 1
    np.save(tmp_path / "rod.npy", rod)
    closed = np.zeros((8, 6, 6), dtype=np.uint8)
    closed[4] = 1  # a solid layer across the flow: no pore path
    np.save(tmp_path / "closed.npy", closed)
    body = ('[scene]\nkind = "image"\n[image]\nfile = "{}"\nvoxel_size_m = 1e-5\n[flow]\nhydraulic_gradient = 1.0\n'
            '[domain]\nbuffer_cells = 1\n'
            '[run]\nmax_steps = 200\nmin_steps = 200\ncheck_interval = 100\noutput_frames = 0\nresolutions = [1, 2]\n')
    (tmp_path / "rod.toml").write_text(body.format("rod.npy"))
    (tmp_path / "closed.toml").write_text(body.format("closed.npy"))
    out = tmp_path / "run"
    assert main(["run", str(tmp_path / "rod.toml"), "--out", str(out), "--quiet"]) == 0
    before = _snapshot(out)
    capsys.readouterr()
    assert main(["run", str(tmp_path / "closed.toml"), "--out", str(out), "--quiet", "--overwrite"]) == 2
    assert "percolate" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_overwrite_refuses_a_folder_that_holds_a_users_files(finished_duct, tmp_path, capsys):
    """A results.json among a user's own files, and a run folder the user added files to: refused, exit 2,
    nothing removed (the user's samples/, levels/, checkpoints/ were deleted before)."""
    mine = tmp_path / "mine"
    for d in ("samples", "levels", "checkpoints"):
        (mine / d).mkdir(parents=True)
        (mine / d / "data.csv").write_text("1,2\n")
    (mine / "results.json").write_text('{"k": 1}\n')
    (mine / "thesis.tex").write_text("x")
    before = _snapshot(mine)
    assert _run("poiseuille", mine, DUCT, "--overwrite") == 2
    err = capsys.readouterr().err
    assert "not a run folder" in err and "thesis.tex" in err and str(mine) in err
    assert _snapshot(mine) == before
    # a real run folder with a file of the user's in it (its checkpoints/): refused as well
    out = _copy(finished_duct, tmp_path / "run")
    (out / "checkpoints" / "notes.txt").write_text("mine")
    before = _snapshot(out)
    assert _run("poiseuille", out, DUCT, "--overwrite") == 2
    assert "checkpoints/notes.txt" in capsys.readouterr().err
    assert _snapshot(out) == before
    # a folder of other files only
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.txt").write_text("a")
    assert _run("poiseuille", other, DUCT, "--overwrite") == 2
    assert "a.txt" in capsys.readouterr().err and (other / "a.txt").read_text() == "a"
    assert sorted(p.name for p in other.iterdir()) == ["a.txt"]


def test_foreign_entries_accepts_a_run_folder_only(finished_ladder, tmp_path):
    assert foreign_entries(finished_ladder) == []
    out = _copy(finished_ladder, tmp_path / "run")
    (out / "levels" / "cpd_08" / "plot.py").write_text("")
    (out / "levels" / "extra").mkdir()
    assert foreign_entries(out) == ["levels/extra/", "levels/cpd_08/plot.py"]


def test_overwrite_leaves_only_the_new_runs_files(finished_duct, tmp_path):
    """The earlier run's files the new run does not write (its scene.usda, checkpoints) go too: what the
    folder holds afterwards is the new run's."""
    out = _copy(finished_duct, tmp_path / "run")
    assert (out / "scene.usda").exists()
    assert _run("poiseuille", out, DUCT, "--overwrite") == 0  # output_frames = 0: no scene.usda
    assert not (out / "scene.usda").exists()
    assert sorted(p.name for p in out.iterdir()) == ["convergence.png", "results.json", "scene.toml",
                                                      "velocity_slice.png"]


def test_resume_refuses_a_finished_ladder(finished_ladder, tmp_path, capsys):
    out = _copy(finished_ladder, tmp_path / "run")
    before = _snapshot(out)
    assert _run("sphere_array_sc", out, LADDER, "--resume") == 2
    err = capsys.readouterr().err
    assert "complete run" in err and str(out) in err
    assert _snapshot(out) == before


def test_resume_refuses_a_finished_sample_set(finished_duct, tmp_path, capsys):
    """A sample set (particles.seeds) that has finished: refused before any packing is made.  (The folder
    is laid out as run_samples leaves it, its results files a finished run's.)"""
    out = tmp_path / "set"
    for sub in (out, out / "samples" / "seed_0", out / "samples" / "seed_1"):
        sub.mkdir(parents=True)
        for name in ("results.json", "scene.toml"):
            (sub / name).write_bytes((finished_duct / name).read_bytes())
    before = _snapshot(out)
    t0 = time.perf_counter()
    assert _run("default", out, ["particles.seeds=[0, 1]"], "--single", "--resume") == 2
    assert time.perf_counter() - t0 < 20  # (refused at once: no deposition ran)
    assert "complete run" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_resume_refuses_an_empty_or_foreign_folder(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run("poiseuille", empty, DUCT, "--resume") == 2
    err = capsys.readouterr().err
    assert "empty" in err and "nothing to resume" in err and str(empty) in err
    assert list(empty.iterdir()) == []
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    assert _run("poiseuille", other, DUCT, "--resume") == 2
    err = capsys.readouterr().err
    assert "not an interrupted run folder" in err and "thesis.tex" in err and str(other) in err
    assert sorted(p.name for p in other.iterdir()) == ["thesis.tex"]


# ----------------------------------------------------------------------------- 2: ladders


def _limit_between_levels(a, b):
    """A memory limit (GiB) that the sphere array's level ``a`` fits and level ``b`` does not."""
    from warp_lbmdem.memory_plan import plan_memory
    from warp_lbmdem.scene import load_scene

    sc = load_scene("sphere_array_sc", overrides=LADDER)
    peak = [plan_memory(sc.with_overrides({"domain.cells_per_diameter": n, "run.resolutions": None}), device="cpu",
                        levels=[n]).peak_bytes for n in (a, b)]
    assert peak[0] < peak[1]
    return 0.5 * (peak[0] + peak[1]) / 2**30


def test_ladder_refused_before_its_first_level_when_a_finer_one_does_not_fit(tmp_path, capsys):
    out = tmp_path / "run"
    limit = _limit_between_levels(8, 10)
    t0 = time.perf_counter()
    assert _run("sphere_array_sc", out, LADDER + [f"run.memory_limit_gb={limit}"]) == 2
    err = capsys.readouterr().err
    assert "10 cells/d" in err and "run.resolutions" in err
    assert not out.exists()  # no level ran: nothing written
    assert time.perf_counter() - t0 < 10


def _interrupt_level(monkeypatch, cpd):
    """Ctrl-C as the ladder's level at ``cpd`` cells/d starts stepping (before its first checkpoint)."""
    from warp_lbmdem.simulation import Simulation

    real = Simulation.run

    def run(self, *a, **kw):
        if self.scene.domain.cells_per_diameter == cpd:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(Simulation, "run", run)
    return real


def test_ladder_interrupted_between_levels_resumes_to_the_same_k(finished_ladder, tmp_path, capsys, monkeypatch):
    """Killed as the finest level starts, before its first checkpoint (the default: none): the message says
    the resume starts it from the coarser level's flow, and it does, to the uninterrupted ladder's k."""
    out = tmp_path / "run"
    real = _interrupt_level(monkeypatch, 10)
    assert _run("sphere_array_sc", out, LADDER) == 1
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err and str(out) in err
    assert "keeps the finished levels 6 and 8 cells/d" in err
    assert "runs the 10 cells/d level again from step 0, from the 8 cells/d level's flow" in err
    assert "run.checkpoint_interval = 0 writes none" in err
    assert (out / "levels" / "cpd_08" / PROLONG_FIELDS).exists()
    assert not (out / LOCK_NAME).exists() and RunFolder.is_incomplete(out)
    monkeypatch.setattr("warp_lbmdem.simulation.Simulation.run", real)
    assert _run("sphere_array_sc", out, LADDER, "--resume") == 0
    got = json.loads((out / "results.json").read_text())
    ref = json.loads((finished_ladder / "results.json").read_text())
    assert got["k_m_s"] == ref["k_m_s"]
    lv = got["extra"]["ladder"]["levels"]
    assert [r["kept_from_earlier_run"] for r in lv] == [True, True, False]
    assert lv[2]["started_from_coarser"] and lv[2]["k_m_s"] == ref["extra"]["ladder"]["levels"][2]["k_m_s"]
    assert not list(out.rglob(PROLONG_FIELDS))  # the kept flow is dropped once the ladder has finished
    assert not list(out.rglob(LOCK_NAME))


def test_single_run_interrupt_says_what_resume_does(tmp_path, capsys, monkeypatch):
    """Without checkpoints (run.checkpoint_interval = 0) the message says the resume starts from step 0,
    and it does; with one, it names the step the resume continues from."""
    from warp_lbmdem.run_folder import RunFolder as RF

    out = tmp_path / "run"
    real = _interrupt_level(monkeypatch, 16)  # the duct's cells per diameter
    assert _run("poiseuille", out, DUCT) == 1
    err = capsys.readouterr().err
    assert "runs it again from step 0: no checkpoint had been written (run.checkpoint_interval = 0" in err
    monkeypatch.setattr("warp_lbmdem.simulation.Simulation.run", real)
    assert _run("poiseuille", out, DUCT, "--resume") == 0
    assert json.loads((out / "results.json").read_text())["extra"]["resumed_from_step"] == 0
    # interrupted just after the checkpoint of step 100
    out2 = tmp_path / "run2"
    save = RF.save_checkpoint

    def save_then_stop(self, step, *a, **kw):
        p = save(self, step, *a, **kw)
        if step == 100:
            raise KeyboardInterrupt
        return p

    monkeypatch.setattr(RF, "save_checkpoint", save_then_stop)
    assert _run("poiseuille", out2, DUCT + ["run.checkpoint_interval=100"]) == 1
    assert "continues it from its newest checkpoint, step 100" in capsys.readouterr().err
    monkeypatch.setattr(RF, "save_checkpoint", save)
    assert _run("poiseuille", out2, DUCT + ["run.checkpoint_interval=100"], "--resume") == 0
    assert json.loads((out2 / "results.json").read_text())["extra"]["resumed_from_step"] == 100


def test_interrupt_during_an_overwrite_before_it_starts_leaves_the_earlier_run(finished_duct, tmp_path, capsys,
                                                                               monkeypatch):
    out = _copy(finished_duct, tmp_path / "run")
    before = _snapshot(out)
    from warp_lbmdem.simulation import Simulation

    def stop(self, *a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(Simulation, "__init__", stop)
    assert _run("poiseuille", out, DUCT, "--overwrite") == 1
    err = capsys.readouterr().err
    assert "had not started" in err and "as it was" in err
    assert _snapshot(out) == before


def _cli_process(args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "warp_lbmdem.cli", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(path, proc, seconds=60):
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < seconds, f"{path} did not appear"
        time.sleep(0.05)


@pytest.mark.skipif(os.name != "posix", reason="SIGTERM")
def test_sigterm_ends_with_a_message_and_exit_1(tmp_path):
    out = tmp_path / "run"
    proc = _cli_process(["run", "poiseuille", "--out", str(out), "--quiet",
                         *_sets(["run.output_frames=0", "run.check_interval=100", "run.max_steps=10000000",
                                 "run.min_steps=10000000", "run.checkpoint_interval=100"])])
    try:
        _wait_for(out / "checkpoints", proc)
        t0 = time.monotonic()  # a whole checkpoint written (the message then names the newest one)
        while latest_checkpoint(out / "checkpoints") is None:
            assert proc.poll() is None and time.monotonic() - t0 < 60, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "terminated (SIGTERM)" in err and "--resume" in err and "continues it from its newest checkpoint" in err
    assert "Traceback" not in err
    assert RunFolder.is_incomplete(out) and not (out / LOCK_NAME).exists()


# ----------------------------------------------------------------------------- 3: one run per folder


HOLD = ("import sys, time\nfrom warp_lbmdem.run_folder import RunFolder\n"
        "f = RunFolder(sys.argv[1], resume=True, lock=True)\n"
        "print('held', flush=True)\ntime.sleep(120)\n")


@pytest.mark.skipif(os.name != "posix", reason="process ids and signals")
def test_a_folder_in_use_is_refused_and_a_stale_lock_taken_over(finished_duct, tmp_path, capsys):
    out = _copy(finished_duct, tmp_path / "run")
    (out / INCOMPLETE_MARKER).write_text("")  # an interrupted run, which the holder is running again
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        lock = json.loads((out / LOCK_NAME).read_text())
        assert lock["pid"] == holder.pid and lock["host"]
        for extra in ([], ["--resume"], ["--overwrite"]):
            assert _run("poiseuille", out, DUCT, *extra) == 2, extra
            err = capsys.readouterr().err
            assert f"in use by process {holder.pid}" in err and LOCK_NAME in err, err
        assert (out / "results.json").exists()  # (the overwrite removed nothing)
        with pytest.raises(Exception, match=f"in use by process {holder.pid}"):
            RunFolder(tmp_path / "run", resume=True, lock=True)
    finally:
        holder.kill()  # as kill -9: the lock file stays behind
        holder.wait()
    assert (out / LOCK_NAME).exists()
    assert main(["run", "poiseuille", "--out", str(out), *_sets(DUCT), "--overwrite"]) == 0
    text = capsys.readouterr().out
    assert f"taking over the stale lock of process {holder.pid}" in text and "no longer runs" in text
    assert not (out / LOCK_NAME).exists()


def test_lock_is_released_on_exit_and_refused_within_one_process(tmp_path):
    with RunFolder(tmp_path / "run", lock=True) as rf:
        assert json.loads((rf.path / LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(Exception, match="in use by process"):
            RunFolder(tmp_path / "run", resume=True, lock=True)
        rf.write_text("scene.toml", "")
    assert not (tmp_path / "run" / LOCK_NAME).exists()
    # refused input: the folder a run created is removed with its lock
    with pytest.raises(RuntimeError):
        with RunFolder(tmp_path / "new", lock=True, start=False):
            raise RuntimeError("refused")
    assert not (tmp_path / "new").exists()
