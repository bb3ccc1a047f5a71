"""Run outputs: atomic files, run folder, USD stage, PNG figures, checkpoints."""

import json
import os

import numpy as np
import pytest

from warp_lbmdem import atomic
from warp_lbmdem.errors import LbmDemError, SceneError
from warp_lbmdem.atomic import atomic_save_npz, atomic_write_bytes, atomic_write_json
from warp_lbmdem.checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint
from warp_lbmdem.plots import plot_convergence, plot_fluidization, plot_heatmap, plot_pareto, plot_velocity_slice
from warp_lbmdem.run_folder import INCOMPLETE_MARKER, RunFolder
from warp_lbmdem.usd import UsdSceneWriter

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def only(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir())


# ---- atomic writes ----------------------------------------------------------------


def test_atomic_writes_leave_no_temp_files(tmp_path):
    atomic_write_bytes(tmp_path / "a.bin", b"hello")
    atomic_write_json(tmp_path / "r.json", {"k": 1})
    atomic_save_npz(tmp_path / "x.npz", a=np.arange(4))
    assert only(tmp_path) == ["a.bin", "r.json", "x.npz"]
    assert (tmp_path / "a.bin").read_bytes() == b"hello"
    assert np.array_equal(np.load(tmp_path / "x.npz")["a"], np.arange(4))
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o666 & ~umask  # like an ordinary new file


def test_failure_mid_write_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "results.json"
    atomic_write_json(target, {"k": 1.0})
    old = target.read_bytes()

    # an object that cannot be serialised: nothing touches the disk
    with pytest.raises(TypeError):
        atomic_write_json(target, {"k": object()})
    assert target.read_bytes() == old and only(tmp_path) == ["results.json"]

    # the rename fails after the temporary file was written
    def boom(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write_json(target, {"k": 2.0})
    with pytest.raises(OSError):
        atomic_save_npz(tmp_path / "results.json", a=np.zeros(3))
    monkeypatch.undo()
    assert target.read_bytes() == old and only(tmp_path) == ["results.json"]


def test_failure_while_writing_npz_keeps_old_file(tmp_path):
    target = tmp_path / "state.npz"
    atomic_save_npz(target, a=np.ones(3))

    class Bad:
        def numpy(self):
            raise RuntimeError("device lost")

    with pytest.raises(RuntimeError):
        atomic_save_npz(target, a=np.zeros(3), b=Bad())
    assert np.array_equal(np.load(target)["a"], np.ones(3))
    assert only(tmp_path) == ["state.npz"]


def test_json_conversions(tmp_path):
    p = atomic_write_json(tmp_path / "r.json", {
        "f32": np.float32(1.5), "i64": np.int64(3), "arr": np.arange(3), "nan": float("nan"),
        "inf": np.float64("inf"), "t": (1, 2), "b": np.bool_(True), "path": tmp_path,
    })
    d = json.loads(p.read_text())
    assert d == {"f32": 1.5, "i64": 3, "arr": [0, 1, 2], "nan": None, "inf": None, "t": [1, 2], "b": True,
                 "path": str(tmp_path)}
    p = atomic_write_json(tmp_path / "s.json", [float("nan"), -float("inf")], nonfinite="string")
    assert json.loads(p.read_text()) == ["NaN", "-Infinity"]


# ---- run folder -------------------------------------------------------------------


def test_run_folder_marker_and_finish(tmp_path):
    run = RunFolder(tmp_path / "run1")
    assert (run.path / INCOMPLETE_MARKER).exists() and RunFolder.is_incomplete(run.path)
    run.write_json("results.json", {"scene": "s", "kind": "permeability", "k_m_s": 0.004})
    run.finish()
    assert not RunFolder.is_incomplete(run.path)
    assert only(run.path) == ["results.json"]
    with pytest.raises(SceneError, match="already holds a run: pick another folder, or --resume"):
        RunFolder(tmp_path / "run1")
    RunFolder(tmp_path / "run1", overwrite=True).finish()


def test_failed_run_before_output_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with RunFolder(tmp_path / "run2"):
            raise RuntimeError("tau <= 1/2")
    assert not (tmp_path / "run2").exists()


def test_failed_run_after_output_keeps_it_marked(tmp_path):
    with pytest.raises(RuntimeError):
        with RunFolder(tmp_path / "run3") as run:
            run.write_text("log.txt", "step 1\n")
            raise RuntimeError("NaN at step 2")
    assert (tmp_path / "run3" / "log.txt").exists() and RunFolder.is_incomplete(tmp_path / "run3")
    with RunFolder(tmp_path / "run4") as run:
        run.write_text("a.txt", "x")
    assert not RunFolder.is_incomplete(tmp_path / "run4")


def test_checkpoint_round_trip_and_resume(tmp_path):
    f = np.random.default_rng(0).random((19, 4, 5, 6)).astype(np.float32)
    meta = {"scene": "default", "tau": 0.8, "history": [1.0, float("nan")], "n": np.int32(7)}
    p = save_checkpoint(tmp_path / "ck.npz", 1234, {"f": f, "pos": np.zeros((3, 3))}, meta)
    step, arrays, meta2 = load_checkpoint(p)
    assert step == 1234
    assert set(arrays) == {"f", "pos"} and arrays["f"].dtype == np.float32
    assert np.array_equal(arrays["f"], f)
    assert meta2 == {"scene": "default", "tau": 0.8, "history": [1.0, None], "n": 7}

    run = RunFolder(tmp_path / "run")
    for s in (100, 200, 300):
        run.save_checkpoint(s, {"f": f}, {"s": s}, keep=2)
    assert latest_checkpoint(run.checkpoint_dir).name == "step_000000300.npz"
    assert len(list(run.checkpoint_dir.glob("*.npz"))) == 2
    resumed = RunFolder(tmp_path / "run", resume=True)
    assert load_checkpoint(resumed.latest_checkpoint())[0] == 300

    atomic_save_npz(tmp_path / "plain.npz", a=np.zeros(2))
    with pytest.raises(LbmDemError, match="not a warp-lbmdem checkpoint"):
        load_checkpoint(tmp_path / "plain.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(LbmDemError, match="cannot read checkpoint"):
        load_checkpoint(tmp_path / "junk.npz")
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path / "x.npz", 1, {"__step__": f}, {})


# ---- USD --------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_stage(tmp_path, suffix):
    from pxr import Usd, UsdGeom

    rng = np.random.default_rng(1)
    n, frames = 7, 4
    path = tmp_path / f"scene{suffix}"
    w = UsdSceneWriter(path, meters_per_unit=1e-3, up_axis="Z", time_codes_per_second=12)
    for t in range(frames):
        pos = rng.random((n, 3)) * 1e-3
        q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        w.add_grains_frame(t, pos, np.full(n, 0.25e-3), rng.random((n, 3)) * 1e-2, orientations=q)
        vel = rng.random((10, 8, 3)) * 1e-3
        vel[2:4, 2:4] = np.nan  # solid
        w.add_velocity_slice("mid-plane", t, (0, 0, 0.5e-3), (1, 0, 0), (0, 1, 0), vel, 1e-4, arrows_per_side=4)
    w.add_domain_box((0, 0, 0), (1e-3, 1e-3, 1e-3))
    assert w.save() == path
    assert only(tmp_path) == [path.name]

    st = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(st) == pytest.approx(1e-3)
    assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.z
    assert st.GetTimeCodesPerSecond() == 12
    assert (st.GetStartTimeCode(), st.GetEndTimeCode()) == (0, frames - 1)
    assert st.GetDefaultPrim().GetPath() == "/World"

    g = UsdGeom.Points(st.GetPrimAtPath("/World/Grains"))
    assert g
    assert g.GetPointsAttr().GetTimeSamples() == list(range(frames))
    assert g.GetWidthsAttr().GetTimeSamples() == list(range(frames))
    assert g.GetVelocitiesAttr().GetTimeSamples() == list(range(frames))
    pts = np.array(g.GetPointsAttr().Get(2))
    assert pts.shape == (n, 3) and pts.max() <= 1.0 + 1e-6  # mm, stage units
    assert np.allclose(np.array(g.GetWidthsAttr().Get(0)), 0.5)  # 2 r = 0.5 mm
    q = UsdGeom.PrimvarsAPI(g).GetPrimvar("orientations").Get(0)
    assert len(q) == n and q[0].GetReal() == pytest.approx(1.0)

    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/World/Fluid/mid_plane"))
    assert len(mesh.GetFaceVertexCountsAttr().Get()) == 10 * 8
    assert len(mesh.GetPointsAttr().Get()) == 11 * 9
    color = mesh.GetDisplayColorPrimvar()
    assert color.GetInterpolation() == UsdGeom.Tokens.uniform
    assert color.GetAttr().GetTimeSamples() == list(range(frames))
    assert len(color.Get(1)) == 80
    curves = UsdGeom.BasisCurves(st.GetPrimAtPath("/World/Fluid/mid_plane_arrows"))
    assert curves.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    counts = list(curves.GetCurveVertexCountsAttr().Get())
    assert set(counts) == {2} and len(curves.GetPointsAttr().Get(0)) == 2 * len(counts)
    assert UsdGeom.BasisCurves(st.GetPrimAtPath("/World/Domain"))


@pytest.mark.parametrize("shape", [(32, 1), (1, 40), (64, 2)])
def test_usd_slice_one_cell_thin(tmp_path, shape):
    """A slice one or two cells thin (poiseuille at ≥ 32 cells/d: the flow axis is one cell) gets its
    arrows too (issue 41 item 12: a zero-size reduction had ended such a run)."""
    from pxr import Usd, UsdGeom

    w = UsdSceneWriter(tmp_path / "s.usda", meters_per_unit=1.0, up_axis="Z", time_codes_per_second=1)
    vel = np.ones(shape + (3,)) * 1e-3
    w.add_velocity_slice("slice_y", 0, (0, 0, 0), (1, 0, 0), (0, 0, 1), vel, 1e-4, arrows_per_side=16)
    w.save()
    st = Usd.Stage.Open(str(tmp_path / "s.usda"))
    curves = UsdGeom.BasisCurves(st.GetPrimAtPath("/World/Fluid/slice_y_arrows"))
    assert len(curves.GetCurveVertexCountsAttr().Get()) >= 1


def test_poiseuille_usd_at_32_cells_per_diameter(tmp_path):
    from warp_lbmdem.run import run_scene
    from warp_lbmdem.scene import load_scene

    sc = load_scene("poiseuille", overrides=["domain.cells_per_diameter=32", "run.max_steps=100",
                                             "run.min_steps=100", "run.check_interval=50", "run.output_frames=2"])
    res, folder = run_scene(sc, tmp_path / "run", progress=False)
    assert (folder / "scene.usda").exists() and (folder / "results.json").exists()


def test_usd_voxel_surface(tmp_path):
    """The pore surface of an image sample: one solid voxel in pore space is a cube of 6 faces on 8
    corners; two solid voxels side by side 10 faces on 12 corners (the shared face is not drawn); an
    all-pore or all-solid lattice has none; above max_faces nothing is written (the count negated)."""
    from pxr import Usd, UsdGeom

    w = UsdSceneWriter(tmp_path / "s.usda", meters_per_unit=1.0)
    one = np.zeros((3, 3, 3), dtype=bool)
    one[1, 1, 1] = True
    assert w.add_voxel_surface(one, origin=(0.0, 0.0, -0.5), cell_size=0.5, name="One") == 6
    two = np.zeros((3, 3, 4), dtype=bool)
    two[1, 1, 1:3] = True  # along x
    assert w.add_voxel_surface(two, origin=(0.0, 0.0, 0.0), cell_size=1.0, name="Two") == 10
    assert w.add_voxel_surface(np.zeros((2, 2, 2), bool), (0, 0, 0), 1.0, name="None") == 0
    assert w.add_voxel_surface(two, (0, 0, 0), 1.0, name="Big", max_faces=9) == -10
    w.save()
    st = Usd.Stage.Open(str(tmp_path / "s.usda"))
    m = UsdGeom.Mesh(st.GetPrimAtPath("/World/One"))
    pts = np.asarray(m.GetPointsAttr().Get())
    assert len(pts) == 8 and list(m.GetFaceVertexCountsAttr().Get()) == [4] * 6
    # the cube of cell (z, y, x) = (1, 1, 1): x, y in [0.5, 1], z in [-0.5 + 0.5, -0.5 + 1]
    assert np.allclose(pts.min(0), (0.5, 0.5, 0.0)) and np.allclose(pts.max(0), (1.0, 1.0, 0.5))
    idx = np.asarray(m.GetFaceVertexIndicesAttr().Get()).reshape(-1, 4)
    assert all(len(set(q)) == 4 for q in idx)  # every face has 4 distinct corners
    m2 = UsdGeom.Mesh(st.GetPrimAtPath("/World/Two"))
    assert len(m2.GetPointsAttr().Get()) == 12 and len(m2.GetFaceVertexCountsAttr().Get()) == 10
    assert not st.GetPrimAtPath("/World/None").IsValid() and not st.GetPrimAtPath("/World/Big").IsValid()


def test_usd_save_failure_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "s.usda"
    w = UsdSceneWriter(path)
    w.add_grains_frame(0, np.zeros((1, 3)), np.ones(1) * 1e-3)
    w.save()
    old = path.read_bytes()
    w.add_grains_frame(1, np.ones((1, 3)), np.ones(1) * 1e-3)
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (_ for _ in ()).throw(OSError("full")))
    with pytest.raises(OSError):
        w.save()
    monkeypatch.undo()
    assert path.read_bytes() == old and only(tmp_path) == ["s.usda"]


def test_usd_writer_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        UsdSceneWriter(tmp_path / "s.txt")
    with pytest.raises(ValueError):
        UsdSceneWriter(tmp_path / "s.usda", up_axis="X")
    w = UsdSceneWriter(tmp_path / "s.usda")
    with pytest.raises(ValueError):
        w.add_grains_frame(0, np.zeros((3, 3)), np.ones(2))


# ---- PNG --------------------------------------------------------------------------


def is_png(p):
    data = p.read_bytes()
    return len(data) > 1000 and data[:8] == PNG_SIGNATURE


def test_pngs(tmp_path):
    speed = np.random.default_rng(2).random((24, 16))
    speed[5:8, 5:8] = np.nan
    plots = [
        plot_velocity_slice(tmp_path / "slice.png", speed, (0, 1.5e-3, 0, 1e-3), [(0.5e-3, 0.5e-3, 0.2e-3)], "mid-plane"),
        plot_convergence(tmp_path / "conv.png", [100, 200, 300], [1e-3, 1.2e-3, 1.21e-3], "V_d (m/s)", reference=1.2e-3),
        plot_fluidization(tmp_path / "fluid.png", [0.2, 0.6, 1.0, 1.4], [100, 300, 400, 400], [0.01, 0.01, 0.011, 0.013],
                          0.99, weight_pressure=400),
        plot_pareto(tmp_path / "pareto.png", [1.0, 10.0, 100.0], [0.3, 0.1, 0.12], ["6 c/d", "8 c/d", "12 c/d"]),
        plot_heatmap(tmp_path / "map.png", [0.55, 0.8, 1.2], [6, 8], [["ok", "ok", "NaN"], ["ok", "slow", "ok"]],
                     annotations=[["1%", "2%", ""], ["3%", "4%", "5%"]], xlabel="tau", ylabel="cells/d"),
        plot_heatmap(tmp_path / "map2.png", ["a", "b"], ["c"], np.array([[0, 1]]), class_names=["stable", "unstable"]),
    ]
    for p in plots:
        assert is_png(p), p
    assert only(tmp_path) == sorted(p.name for p in plots)
