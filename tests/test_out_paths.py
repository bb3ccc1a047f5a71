"""Issue 41 item 8: `lbmdem run --out` at paths that cannot hold a run folder exits 2 naming the path;
a folder that fails mid-run ends with a message (exit 1), its checkpoints intact."""

import os
import stat
from pathlib import Path

import pytest

from warp_lbmdem.cli import main

QUICK = ["--set", "run.output_frames=0", "--set", "run.check_interval=100", "--set", "run.max_steps=200",
         "--set", "run.min_steps=200", "--set", "run.checkpoint_interval=100", "--quiet"]


def _run(out, *extra):
    return main(["run", "poiseuille", "--out", str(out), *QUICK, *extra])


def test_out_at_an_existing_file(tmp_path, capsys):
    f = tmp_path / "results.txt"
    f.write_text("keep me")
    assert _run(f) == 2
    err = capsys.readouterr().err
    assert "results.txt" in err and "not a folder" in err
    assert f.read_text() == "keep me"


def test_out_under_a_file(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    assert _run(f / "run") == 2
    err = capsys.readouterr().err
    assert "notes.txt" in err and "cannot write the run folder" in err
    assert f.read_text() == "keep me"


def test_out_at_an_existing_run_folder(tmp_path, capsys):
    assert _run(tmp_path / "run") == 0
    before = (tmp_path / "run" / "results.json").read_text()
    capsys.readouterr()
    assert _run(tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--resume" in err and "--overwrite" in err
    assert (tmp_path / "run" / "results.json").read_text() == before


def test_out_at_a_folder_of_other_files(tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    assert _run(tmp_path / "mine") == 2
    assert "already holds other files" in capsys.readouterr().err


def test_resume_of_a_folder_that_does_not_exist(tmp_path, capsys):
    assert _run(tmp_path / "nothing", "--resume") == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()


def _unwritable_folder(tmp_path):
    """An existing folder in which this user cannot create anything: a folder without write permission; as
    root, whom permissions do not stop (CI runs as root), the proc file system's root, where nobody can."""
    if os.name == "posix" and os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
        return ro
    proc = Path("/proc")
    if not proc.is_dir():
        pytest.fail("running as root (or not on POSIX) needs /proc as the folder nobody can write into")
    return proc


def test_out_in_a_read_only_folder(tmp_path, capsys):
    ro = _unwritable_folder(tmp_path)
    try:
        assert _run(ro / "lbmdem-run") == 2
        err = capsys.readouterr().err
        assert "cannot write the run folder" in err and "lbmdem-run" in err
        assert not (ro / "lbmdem-run").exists()
    finally:
        if ro != Path("/proc"):
            ro.chmod(stat.S_IRWXU)


def test_folder_failing_mid_run_ends_with_a_message(tmp_path, capsys, monkeypatch):
    """A write failing after the first checkpoint (as a folder turned read-only or a full disk): exit 1 with
    the file named and no traceback; the checkpoint written before is intact and the run resumes."""
    from warp_lbmdem import checkpoints

    real = checkpoints.atomic_save_npz
    calls = []

    def failing(path, *a, **kw):
        calls.append(path)
        if len(calls) == 2:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, *a, **kw)

    monkeypatch.setattr(checkpoints, "atomic_save_npz", failing)
    out = tmp_path / "run"
    assert _run(out) == 1
    err = capsys.readouterr().err
    assert "Permission denied" in err and "--resume" in err and "Traceback" not in err
    ck = sorted((out / "checkpoints").glob("step_*.npz"))
    assert [p.name for p in ck] == ["step_000000100.npz"]
    monkeypatch.setattr(checkpoints, "atomic_save_npz", real)
    assert _run(out, "--resume") == 0
    assert (out / "results.json").exists()
