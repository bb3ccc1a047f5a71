"""Issue 41: --resume / --overwrite guards on a run folder (tiny poiseuille runs, CPU-friendly)."""

import json
import math

import pytest

from warp_lbmdem.errors import SceneError
from warp_lbmdem.checkpoints import latest_checkpoint
from warp_lbmdem.run_folder import INCOMPLETE_MARKER, RunFolder
from warp_lbmdem.run import run_scene
from warp_lbmdem.scene import load_scene

BASE = ["run.output_frames=0", "run.check_interval=100"]


def _scene(*extra):
    return load_scene("poiseuille", overrides=BASE + list(extra))


def _k(folder):
    return json.loads((folder / "results.json").read_text())["k_m_s"]


def _killed(folder):
    """As a kill after the last checkpoint and before results.json leaves the folder."""
    (folder / "results.json").unlink()
    (folder / INCOMPLETE_MARKER).write_text("")


def test_resume_finished_run_is_refused(tmp_path, capsys):
    sc = _scene("run.max_steps=100", "run.min_steps=100", "run.checkpoint_interval=100")
    res, folder = run_scene(sc, tmp_path / "run", progress=False)
    before = (folder / "results.json").read_text()
    with pytest.raises(SceneError, match="complete.*--overwrite"):
        run_scene(sc, folder, resume=True, progress=False)
    assert (folder / "results.json").read_text() == before
    assert not RunFolder.is_incomplete(folder)
    # the CLI: exit code 2, the result kept
    from warp_lbmdem.cli import main

    assert main(["run", "poiseuille", "--out", str(folder), "--resume", "--quiet"]
                + [a for s in BASE for a in ("--set", s)]) == 2
    assert (folder / "results.json").read_text() == before


def test_resume_at_max_steps_checkpoint_reproduces_result(tmp_path):
    sc = _scene("run.max_steps=300", "run.min_steps=300", "run.checkpoint_interval=300")
    full, folder = run_scene(sc, tmp_path / "run", progress=False)
    assert math.isfinite(full.k_m_s)
    _killed(folder)
    resumed, _ = run_scene(sc, folder, resume=True, progress=False)
    assert resumed.extra["resumed_from_step"] == 300
    assert resumed.steps == 300
    assert resumed.k_m_s == full.k_m_s
    assert resumed.converged == full.converged
    assert _k(folder) == full.k_m_s
    assert not RunFolder.is_incomplete(folder)


def test_resume_at_converged_checkpoint_reproduces_result(tmp_path):
    sc = _scene("run.max_steps=1000", "run.min_steps=200", "run.convergence_tol=1e6", "run.checkpoint_interval=100")
    full, folder = run_scene(sc, tmp_path / "run", progress=False)
    assert full.converged and full.steps == 200
    _killed(folder)
    resumed, _ = run_scene(sc, folder, resume=True, progress=False)
    assert resumed.extra["resumed_from_step"] == 200
    assert resumed.steps == 200 and resumed.converged
    assert resumed.k_m_s == full.k_m_s
    assert _k(folder) == full.k_m_s


def test_overwrite_removes_previous_checkpoints(tmp_path):
    sc = _scene("run.max_steps=200", "run.min_steps=200", "run.checkpoint_interval=100")
    _, folder = run_scene(sc, tmp_path / "run", progress=False)
    assert latest_checkpoint(folder / "checkpoints") is not None
    rf = RunFolder(folder, overwrite=True)
    assert rf.latest_checkpoint() is None
    assert not (folder / "checkpoints").exists()
    assert not (folder / "results.json").exists()  # the earlier run's result is not the new run's
    # a new run without checkpoints, then killed and resumed, starts from 0, not from the other run
    sc0 = _scene("run.max_steps=100", "run.min_steps=100")
    run_scene(sc0, folder, overwrite=True, progress=False)
    (folder / INCOMPLETE_MARKER).write_text("")
    res, _ = run_scene(sc0, folder, resume=True, progress=False)
    assert res.extra["resumed_from_step"] == 0


def test_checkpoint_interval_rounded_to_check_interval(tmp_path):
    msgs = []
    sc = _scene("run.max_steps=300", "run.min_steps=300", "run.checkpoint_interval=150")
    res, folder = run_scene(sc, tmp_path / "run", progress=False, log=msgs.append)
    assert res.extra["checkpoint_interval_used"] == 200
    assert any("checkpoint_interval" in m and "200" in m for m in msgs)
    assert [p.name for p in (folder / "checkpoints").glob("step_*.npz")] == ["step_000000200.npz"]


def test_resume_removes_stale_temp_files(tmp_path):
    rf = RunFolder(tmp_path / "run")
    rf.write_text("scene.toml", "")
    tmp_ck = rf.checkpoint_dir / ".step_000000300.0123456789ab.tmp.npz"
    tmp_res = rf.path / ".results.0123456789ab.tmp.json"
    tmp_ck.parent.mkdir(parents=True)
    tmp_ck.write_bytes(b"partial")
    tmp_res.write_text("{")
    keep = rf.checkpoint_dir / "step_000000200.npz"
    keep.write_bytes(b"x")
    RunFolder(rf.path, resume=True)
    assert not tmp_ck.exists() and not tmp_res.exists()
    assert keep.exists()
