"""Issue 41 (items 3 and 10): a resume checks the scene and packing against the checkpoint's
fingerprint, and falls back past a truncated or corrupt checkpoint (tiny runs, CPU-friendly)."""

import json
import shutil

import numpy as np
import pytest

from warp_lbmdem.errors import LbmDemError, SceneError
from warp_lbmdem.checkpoints import (checkpoints_newest_first, latest_checkpoint, load_checkpoint,
                                     load_latest_intact_checkpoint, save_checkpoint)
from warp_lbmdem.run_folder import INCOMPLETE_MARKER
from warp_lbmdem.packing import Packing
from warp_lbmdem.run import RESUME_MAY_CHANGE, run_scene
from warp_lbmdem.scene import load_scene

BASE = ["run.output_frames=0", "run.check_interval=100"]
RUN = ["run.max_steps=300", "run.min_steps=300", "run.checkpoint_interval=100"]


def _scene(*extra):
    return load_scene("poiseuille", overrides=BASE + RUN + list(extra))


def _killed(folder):
    """As a kill after the last checkpoint and before results.json leaves the folder."""
    (folder / "results.json").unlink()
    (folder / INCOMPLETE_MARKER).write_text("")


def _snapshot(folder):
    """Every file of the folder but the .incomplete marker (which RunFolder rewrites)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != INCOMPLETE_MARKER}


def _cli(folder, *sets, scene="poiseuille"):
    from warp_lbmdem.cli import main

    return main(["run", scene, "--out", str(folder), "--resume", "--quiet"]
                + [a for s in BASE + RUN + list(sets) for a in ("--set", s)])


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A poiseuille run of 300 steps with checkpoints at 200 and 300, killed before results.json;
    each test works on a copy."""
    src = tmp_path_factory.mktemp("ck") / "run"
    full, _ = run_scene(_scene(), src, progress=False)
    _killed(src)
    return src, full


@pytest.fixture
def run_copy(killed_run, tmp_path):
    src, full = killed_run
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst, full


# ----------------------------------------------------------------------------- item 3: the fingerprint


def test_checkpoint_records_the_fingerprint(run_copy):
    folder, _ = run_copy
    _, _, meta = load_checkpoint(latest_checkpoint(folder / "checkpoints"))
    fp = meta["fingerprint"]
    assert fp["scene"]["fluid"]["tau"] == 0.8 and fp["scene"]["domain"]["cells_per_diameter"] == 16
    assert fp["packing_sha256"] is None  # a duct has no packing


@pytest.mark.parametrize("changes,needles", [
    (["fluid.tau=0.9"], ["fluid.tau: 0.8 → 0.9"]),
    (["flow.hydraulic_gradient=0.02", "fluid.collision=bgk"],
     ["flow.hydraulic_gradient: 0.01 → 0.02", "fluid.collision: 'trt' → 'bgk'"]),
    (["domain.cells_per_diameter=12"], ["domain.cells_per_diameter: 16 → 12"]),  # was a reshape traceback
    (["fluid.precision=fp64"], ["fluid.precision: 'fp32' → 'fp64'"]),
])
def test_resume_with_changed_scene_is_refused(run_copy, changes, needles):
    folder, _ = run_copy
    before = _snapshot(folder)
    with pytest.raises(SceneError) as e:
        run_scene(_scene(*changes), folder, resume=True, progress=False)
    msg = str(e.value)
    for n in needles:
        assert n in msg
    assert "--overwrite" in msg and "original scene" in msg and "step_000000300.npz" in msg
    assert "run.max_steps" not in msg and "scene.name" not in msg
    assert _snapshot(folder) == before  # nothing written: scene.toml, checkpoints, no results.json


def test_cli_changed_scene_exit_2(run_copy, capsys):
    folder, _ = run_copy
    assert _cli(folder, "fluid.tau=0.9") == 2
    err = capsys.readouterr().err
    assert "fluid.tau: 0.8 → 0.9" in err and "Traceback" not in err
    assert not (folder / "results.json").exists()


def test_resume_with_keys_that_may_change(run_copy):
    """Run longer, other outputs, another name: the fingerprint does not hold these."""
    folder, full = run_copy
    assert {"run.max_steps", "run.output_frames", "run.checkpoint_interval", "scene.name"} <= RESUME_MAY_CHANGE
    sc = load_scene("poiseuille", overrides=BASE + ["run.max_steps=400", "run.min_steps=400",
                                                    "run.checkpoint_interval=200", "scene.name=longer",
                                                    "run.output_frames=2"])
    res, _ = run_scene(sc, folder, resume=True, progress=False)
    assert res.extra["resumed_from_step"] == 300
    assert res.steps == 400


def test_old_checkpoint_without_fingerprint_resumes_with_warning(run_copy):
    folder, full = run_copy
    for p in checkpoints_newest_first(folder / "checkpoints"):  # as an older version wrote them
        step, arrays, meta = load_checkpoint(p)
        del meta["fingerprint"]
        save_checkpoint(p, step, arrays, meta)
    # the folder's scene.toml is the reference then: a changed key is still refused
    with pytest.raises(SceneError, match=r"scene\.toml(.|\n)*fluid\.tau: 0\.8 → 0\.9"):
        run_scene(_scene("fluid.tau=0.9"), folder, resume=True, progress=False)
    msgs = []
    res, _ = run_scene(_scene(), folder, resume=True, progress=False, log=msgs.append)
    assert any("warning" in m and "fingerprint" in m and "step_000000300.npz" in m for m in msgs)
    assert res.extra["resumed_from_step"] == 300
    assert res.k_m_s == full.k_m_s


def test_resume_without_checkpoint_checks_scene_toml(tmp_path):
    sc = load_scene("poiseuille", overrides=BASE + ["run.max_steps=100", "run.min_steps=100"])
    _, folder = run_scene(sc, tmp_path / "run", progress=False)
    _killed(folder)
    with pytest.raises(SceneError, match="scene.toml(.|\n)*fluid.tau"):
        run_scene(sc.with_overrides({"fluid.tau": 0.9}), folder, resume=True, progress=False)
    res, _ = run_scene(sc, folder, resume=True, progress=False)
    assert res.extra["resumed_from_step"] == 0


# the packing: a tiny BCC bed read from a file, 4 cells per diameter
def _bed_scene(path, *extra):
    return load_scene("default", overrides=["particles.source=file", f"particles.file={path}",
                                            "domain.cells_per_diameter=4"] + BASE + RUN + list(extra))


@pytest.fixture(scope="module")
def killed_bed(tmp_path_factory):
    from warp_lbmdem.bench import lattice_bed

    root = tmp_path_factory.mktemp("bed")
    lattice_bed(16, seed=0).save(root / "bed.npz")
    lattice_bed(16, seed=1).save(root / "other.npz")  # same layout, other radii
    run_scene(_bed_scene(root / "bed.npz"), root / "run", progress=False)
    _killed(root / "run")
    return root


@pytest.fixture
def bed_copy(killed_bed, tmp_path):
    shutil.copytree(killed_bed, tmp_path / "b")
    return tmp_path / "b"


def test_resume_with_other_packing_passed_is_refused(bed_copy):
    root = bed_copy
    before = _snapshot(root / "run")
    with pytest.raises(SceneError, match="packing passed to run_scene(.|\n)*--overwrite"):
        run_scene(_bed_scene(root / "bed.npz"), root / "run", resume=True, progress=False,
                  packing=Packing.load(root / "other.npz"))
    assert _snapshot(root / "run") == before
    # the same packing passed (as a ladder passes its own to every level) resumes
    res, _ = run_scene(_bed_scene(root / "bed.npz"), root / "run", resume=True, progress=False,
                       packing=Packing.load(root / "bed.npz"))
    assert res.extra["resumed_from_step"] == 300


def test_resume_with_changed_packing_file_is_refused(bed_copy):
    root = bed_copy
    # another file named by the scene key
    with pytest.raises(SceneError, match="particles.file .*other.npz.* holds another packing"):
        run_scene(_bed_scene(root / "other.npz"), root / "run", resume=True, progress=False)
    # the same path, its content replaced
    shutil.copy(root / "other.npz", root / "bed.npz")
    with pytest.raises(SceneError, match="particles.file .*bed.npz.* holds another packing"):
        run_scene(_bed_scene(root / "bed.npz"), root / "run", resume=True, progress=False)
    assert not (root / "run" / "results.json").exists()


def test_resume_with_packing_file_moved_is_accepted(bed_copy):
    root = bed_copy
    moved = root / "moved.npz"
    (root / "bed.npz").rename(moved)
    res, _ = run_scene(_bed_scene(moved), root / "run", resume=True, progress=False)
    assert res.extra["resumed_from_step"] == 300
    assert json.loads((root / "run" / "results.json").read_text())["scene_resolved"]["particles"]["file"] == str(moved)


# ----------------------------------------------------------------------------- item 10: corrupt checkpoints


def _truncate(p):
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _empty(p):
    p.write_bytes(b"")


def _flip(p):  # a bit flipped in the middle of the populations: the zip's CRC catches it
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _garbage(p):
    p.write_text("not a checkpoint\n")


@pytest.mark.parametrize("spoil", [_truncate, _empty, _flip, _garbage])
def test_load_checkpoint_corrupt_is_lbmdem_error(run_copy, spoil):
    folder, _ = run_copy
    p = latest_checkpoint(folder / "checkpoints")
    spoil(p)
    with pytest.raises(LbmDemError, match="step_000000300.npz"):
        load_checkpoint(p)
    loaded, bad = load_latest_intact_checkpoint(folder / "checkpoints")
    assert loaded[0].name == "step_000000200.npz" and loaded[1] == 200
    assert [b[0].name for b in bad] == ["step_000000300.npz"]


def test_checkpoints_newest_first(tmp_path):
    d = tmp_path / "checkpoints"
    assert checkpoints_newest_first(d) == [] and latest_checkpoint(d) is None
    d.mkdir()
    for name in ("step_000000900.npz", "step_000001000.npz", "step_000000100.npz", "step_000000200.npz.corrupt",
                 ".step_000002000.0123456789ab.tmp.npz", "notes.txt"):
        (d / name).write_bytes(b"x")
    assert [p.name for p in checkpoints_newest_first(d)] == ["step_000001000.npz", "step_000000900.npz",
                                                           "step_000000100.npz"]
    assert latest_checkpoint(d).name == "step_000001000.npz"


def test_resume_falls_back_past_corrupt_latest(run_copy):
    folder, full = run_copy
    bad = folder / "checkpoints" / "step_000000300.npz"
    _truncate(bad)
    msgs = []
    res, _ = run_scene(_scene(), folder, resume=True, progress=False, log=msgs.append)
    assert any("step_000000300.npz" in m and "cannot read" in m and "step_000000200.npz" in m for m in msgs)
    assert res.extra["resumed_from_step"] == 200
    assert res.steps == 300
    assert res.k_m_s == pytest.approx(full.k_m_s, rel=1e-6)
    # the bad file is set aside (kept for inspection), and the step it held written again
    assert (folder / "checkpoints" / "step_000000300.npz.corrupt").exists()
    step, _, meta = load_checkpoint(bad)
    assert step == 300 and "fingerprint" in meta


def test_resume_with_every_checkpoint_corrupt_is_refused(run_copy, capsys):
    folder, _ = run_copy
    for p in checkpoints_newest_first(folder / "checkpoints"):
        _truncate(p)
    before = _snapshot(folder)
    with pytest.raises(SceneError) as e:
        run_scene(_scene(), folder, resume=True, progress=False)
    msg = str(e.value)
    assert "step_000000300.npz" in msg and "step_000000200.npz" in msg and "--overwrite" in msg
    assert _snapshot(folder) == before
    assert _cli(folder) == 2
    err = capsys.readouterr().err
    assert "no checkpoint can be read" in err and "Traceback" not in err
    # --overwrite starts again
    from warp_lbmdem.cli import main

    assert main(["run", "poiseuille", "--out", str(folder), "--overwrite", "--quiet"]
                + [a for s in BASE + RUN for a in ("--set", s)]) == 0
    assert np.isfinite(json.loads((folder / "results.json").read_text())["k_m_s"])


def test_ladder_resume_passes_the_checks(killed_bed, tmp_path):
    """A ladder passes its packing.npz to every level: a level killed after a checkpoint resumes from
    it (the same packing, the level's scene), and a changed key is still refused."""
    from warp_lbmdem.ladder import level_folder, run_ladder

    sc = _bed_scene(killed_bed / "bed.npz", "run.resolutions=[4,5]")
    out = tmp_path / "ladder"
    full, _ = run_ladder(sc, out, progress=False)
    last = level_folder(out, 5)
    _killed(out)
    _killed(last)
    res, _ = run_ladder(sc, out, resume=True, progress=False)
    lv = res.extra["ladder"]["levels"]
    assert [r["kept_from_earlier_run"] for r in lv] == [True, False]
    assert json.loads((last / "results.json").read_text())["extra"]["resumed_from_step"] == 300
    assert res.k_m_s == pytest.approx(full.k_m_s, rel=1e-9)
    _killed(out)
    _killed(last)
    with pytest.raises(SceneError, match="fluid.tau: 0.8 → 0.9"):
        run_ladder(sc.with_overrides({"fluid.tau": 0.9}), out, resume=True, progress=False)
