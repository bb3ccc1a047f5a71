"""A scene and its seed give the same bed on every device: generated beds are deposited by the CPU's DEM
(contact forces added in a fixed order), whatever device the run uses, and results.json names the bed."""

import numpy as np
import pytest

import warp_lbmdem.packing as packing_mod
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import scene_packing


def test_a_generated_bed_is_deposited_on_the_cpu_whatever_the_run_device(monkeypatch):
    seen = {}

    def fake_pack(**kw):
        seen.update(kw)
        raise RuntimeError("stop before the deposition")

    monkeypatch.setattr(packing_mod, "pack", fake_pack)
    with pytest.raises(RuntimeError, match="stop before"):
        scene_packing(load_scene("default", overrides=["particles.seed=3"]))
    assert seen["device"] == "cpu" and seen["seed"] == 3


def test_the_cpu_deposition_is_deterministic(tmp_path):
    """Two CPU depositions of the same grains and seed (one deposition each, as a scene's calibrated packing
    is made): the same grains bit for bit, the same fingerprint, and the saved file (written atomically: no
    temporary left) reads back as the same bed."""
    from warp_lbmdem.packing import Packing, pack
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
