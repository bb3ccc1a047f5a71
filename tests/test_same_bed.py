"""A scene and its seed give the same bed on every device: generated beds are deposited by the CPU's DEM
(contact forces added in a fixed order), whatever device the run uses, and results.json names the bed."""

import numpy as np
import pytest

import warp_lbmdem.deposition as deposition_mod
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import scene_packing


def test_a_generated_bed_is_deposited_on_the_cpu_whatever_the_run_device(monkeypatch):
    seen = {}

    def fake_pack(**kw):
        seen.update(kw)
        raise RuntimeError("stop before the deposition")

    monkeypatch.setattr(deposition_mod, "pack", fake_pack)
    with pytest.raises(RuntimeError, match="stop before"):
        scene_packing(load_scene("default", overrides=["particles.seed=3"]))
    assert seen["device"] == "cpu" and seen["seed"] == 3


def test_the_cpu_deposition_is_deterministic(tmp_path):
    """Two CPU depositions of the same grains and seed (one deposition each, as a scene's calibrated packing
    is made): the same grains bit for bit, the same fingerprint, and the saved file (written atomically: no
    temporary left) reads back as the same bed."""
    from warp_lbmdem.deposition import pack
    from warp_lbmdem.packing import Packing
    from warp_lbmdem.run import packing_fingerprint

    kw = dict(target_porosity=None, n_particles=240, seed=5, deposition_s=0.36, device="cpu", aspect=3.0,
              floor_margin=1.0, top_margin=1.5)
    a, b = pack(**kw), pack(**kw)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.radii, b.radii)
    assert packing_fingerprint(a) == packing_fingerprint(b)
    a.save(tmp_path / "bed.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["bed.npz"]
    assert packing_fingerprint(Packing.load(tmp_path / "bed.npz")) == packing_fingerprint(a)


def test_bench_dem_refuses_a_bed_beyond_memory_before_allocating(monkeypatch):
    from warp_lbmdem import memory_plan
    from warp_lbmdem.errors import SceneError

    monkeypatch.setattr(memory_plan, "device_memory", lambda device=None: (2 * 2**30, "cpu", False))
    assert memory_plan.check_dem(10_000) < 2**30
    with pytest.raises(SceneError, match=r"bench dem --particles: 100,000,000 grains need .* grains fit"):
        memory_plan.check_dem(100_000_000)


def test_a_packing_deposited_in_a_worker_process_is_the_runs_own(monkeypatch):
    """The sample set's packings deposited beside the run (warp_lbmdem.prepack, spawned processes) are the
    grains the run's own process deposits, bit for bit; a worker that fails hands back None (the run then
    packs, and reports, itself); $LBMDEM_PACK_WORKERS caps the workers (0 or 1: none) and is checked."""
    import warp_lbmdem.scene
    from warp_lbmdem import prepack
    from warp_lbmdem.errors import SceneError
    from warp_lbmdem.run import packing_fingerprint

    ov = {"particles.count": 280, "particles.seeds": None, "particles.porosity": None, "particles.seed": 4}
    good = load_scene("default", overrides=ov)
    bad = load_scene("default", overrides={**ov, "particles.count": 3})  # (too few grains for the bed: refused)
    monkeypatch.setattr(prepack, "worker_count", lambda n: 2)
    with prepack.Prepacker({0: good, 1: bad}, device="cpu") as pp:
        assert pp.get(0) is None  # (a CPU run: its lattice steps take every core, so no workers)
    monkeypatch.setattr(warp_lbmdem.scene, "is_cuda_device", lambda d: True)
    with prepack.Prepacker({0: good, 1: bad}, device="cuda:0") as pp:
        own = scene_packing(good)  # (meanwhile, in this process)
        got = {i: pp.get(i) for i in (0, 1)}
        assert pp.get(0) is None  # (handed out once)
    assert got[1] is None
    assert packing_fingerprint(got[0]) == packing_fingerprint(own)
    monkeypatch.undo()
    monkeypatch.setenv(prepack.WORKERS_ENV, "1")
    assert prepack.worker_count(8) == 0
    monkeypatch.setenv(prepack.WORKERS_ENV, "x")
    with pytest.raises(SceneError, match=r"\$LBMDEM_PACK_WORKERS must be an integer"):
        prepack.worker_count(8)
