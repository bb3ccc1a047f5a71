"""Memory planned before it is allocated (issue 41, item 11): warp_lbmdem.memory_plan.

The estimate is checked against what a Simulation really holds (the bytes of every warp array it
keeps, found by walking its attributes) on tiny scenes; the refusals are checked to happen before
anything is built (the builders are replaced by ones that fail the test if called).
"""

import math
import warnings

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.memory_plan import INDEX_LIMIT, _generated_box, plan_memory
from warp_lbmdem.deposition import SizeDistribution
from warp_lbmdem.packing import PackingFileWarning
from warp_lbmdem.scene import load_scene

A = 1e-3  # lattice pitch of the test bed (m)
R = 0.45e-3  # grain radius (m)
CPU = (24 * 2**30, "cpu", False)  # device_info: a 24 GiB CPU, whatever this machine has


def bed_file(tmp_path, nx=4, ny=4, nz=6, name="bed.npz", extra=None):
    """A simple cubic lattice of spheres on a floor at z = 0 in a periodic box, as a packing file."""
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3)
    r = np.full(len(x), R)
    if extra is not None:
        x = np.vstack([x, extra])
        r = np.append(r, np.full(len(extra), R))
    path = tmp_path / name
    np.savez(path, positions=x, radii=r, periodic=np.array([True, True, False]))
    return path


def bed_scene(path, *sets):
    return load_scene("default", ["particles.source='file'", f"particles.file='{path}'", "run.resolutions=[6,8]",
                                  "domain.cells_per_diameter=6", "domain.buffer_cells=2", *sets])


def _walk(obj, seen, arrays, depth=0):
    if id(obj) in seen or depth > 8:
        return
    seen.add(id(obj))
    if isinstance(obj, wp.array):
        arrays[obj.ptr or id(obj)] = obj.capacity
    elif isinstance(obj, dict):
        for v in obj.values():
            _walk(v, seen, arrays, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _walk(v, seen, arrays, depth + 1)
    elif hasattr(obj, "__dict__") and type(obj).__module__.startswith("warp_lbmdem"):
        _walk(vars(obj), seen, arrays, depth + 1)


def warp_bytes(sim):
    """Bytes of every warp array a Simulation holds (each array once)."""
    arrays = {}
    _walk(sim, set(), arrays)
    return sum(arrays.values())


def quiet_sim(scene, **kw):
    from warp_lbmdem.simulation import Simulation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Simulation(scene, device="cpu", **kw)


# ----------------------------------------------------------------------------- the estimate against the allocation
@pytest.mark.parametrize("sets", [
    (),  # the default bed's model: interpolated (CLI) links, every cell stored
    ("fluid.solid_boundary='psm'",),
    ("fluid.storage='fluid'", "fluid.precision='fp64'"),
    ("fluid.precision='fp16'", "domain.buffer_cells=12"),
    ("particles.frozen=false", "fluid.kinematic_viscosity_m2_s=1e-4"),  # moving grains: DEM, moving flags
])
def test_estimate_matches_allocation_bed(tmp_path, sets):
    sc = bed_scene(bed_file(tmp_path), *sets)
    sim = quiet_sim(sc)
    plan = sim.memory_plan
    lv = plan.levels[0]
    assert lv.shape == sim.shape
    real = warp_bytes(sim)
    assert lv.device_bytes == pytest.approx(real, rel=0.3), (lv.parts, real)
    if getattr(sim, "solid_links", None) is not None:
        assert lv.links == pytest.approx(sim.solid_links.count, rel=0.3)
    if "particles.frozen=false" in sets:
        assert lv.parts["DEM"] > 0


@pytest.mark.parametrize("name, sets", [
    ("sphere_array_sc", ["domain.cells_per_diameter=8"]),
    ("sphere_array_sc", ["domain.cells_per_diameter=8", "fluid.solid_boundary='interpolated'"]),
    ("poiseuille", []),
    ("settling_sphere", ["domain.cells_per_diameter=6", "domain.size_m=[0.06, 0.06, 0.08]",
                         "particles.release_position_m=[0.03, 0.03, 0.05]"]),
])
def test_estimate_matches_allocation_other_kinds(name, sets):
    sc = load_scene(name, sets)
    sim = quiet_sim(sc)
    lv = sim.memory_plan.levels[0]
    assert lv.shape == sim.shape
    assert lv.device_bytes == pytest.approx(warp_bytes(sim), rel=0.3), lv.parts


def test_generated_box_matches_the_packing_generator():
    """The box a generated packing is planned on is pack()'s (aspect 3, the target porosity)."""
    sc = load_scene("default")
    p = sc.particles
    rng = np.random.default_rng(p.seed)
    d = SizeDistribution.uniform(p.size_min_m, p.size_max_m).sample(p.count, rng)
    v_solid = float(np.sum(np.pi / 6.0 * d**3))
    L_pack = max(4.0 * p.size_max_m, (v_solid / (1.0 - p.porosity) / 3.0) ** (1.0 / 3.0))
    L, h, v, s = _generated_box(sc, p.count)
    assert L == pytest.approx(L_pack, rel=0.05)
    assert v == pytest.approx(v_solid, rel=0.1)
    assert s == pytest.approx(float(np.sum(np.pi * d**2)), rel=0.1)


def test_cuda_plan_uses_fluid_storage_and_checks_host_memory(tmp_path):
    sc = bed_scene(bed_file(tmp_path), "fluid.storage='auto'")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PackingFileWarning)
        cpu = plan_memory(sc, device_info=CPU)
        gpu = plan_memory(sc, device_info=(80 * 2**30, "cuda:0", True))
    # storage "auto" is "fluid" on CUDA: only the fluid cells' populations are stored
    assert gpu.levels[-1].parts["fluid"] < cpu.levels[-1].parts["fluid"]
    assert gpu.host_peak_bytes > 0 and "host" in gpu.summary()
    assert gpu.peak_bytes == pytest.approx(gpu.peak_level.device_bytes)


def test_run_log_prints_the_plan(tmp_path):
    lines = []
    sim = quiet_sim(bed_scene(bed_file(tmp_path)), log=lines.append)
    plan_lines = [m for m in lines if m.startswith("memory plan:")]
    assert plan_lines, lines
    nx, ny, nz = sim.shape
    assert f"lattice {nx} x {ny} x {nz} = {nx * ny * nz:,} cells" in plan_lines[0]
    assert "on cpu" in plan_lines[0] and "fluid" in plan_lines[0] and "allowed" in plan_lines[0]


# ----------------------------------------------------------------------------- refusals, before anything is built
@pytest.fixture
def no_build(monkeypatch):
    """Fail the test if a Simulation gets as far as packing grains or allocating a lattice."""
    import warp_lbmdem.deposition as p
    import warp_lbmdem.simulation as s

    def boom(*a, **k):
        raise AssertionError("allocated before the plan refused")

    monkeypatch.setattr(p, "pack", boom)  # a generated packing (a packing file is read: numpy only)
    monkeypatch.setattr(s, "FluidModel", boom)
    monkeypatch.setattr(s, "PsmLattice", boom)


def refused(scene):
    with pytest.raises(SceneError) as e:
        quiet_sim(scene)
    return str(e.value)


def test_cells_per_diameter_over_the_limit_is_refused(no_build):
    sc = load_scene("default", ["run.resolutions=[8,10]", "domain.cells_per_diameter=48", "run.memory_limit_gb=2"])
    msg = refused(sc)
    assert "domain.cells_per_diameter = 48" in msg and "run.memory_limit_gb = 2" in msg
    assert "above the limit of 2 GiB" in msg
    fit = int(msg.split("at most ")[1].split(" fits")[0])
    assert 4 <= fit < 48
    # the value it names does fit
    ok = plan_memory(sc.with_overrides({"domain.cells_per_diameter": fit}), device_info=CPU, levels=[fit])
    assert ok.peak_bytes <= 2 * 2**30


def test_huge_buffer_is_refused_naming_buffer_cells(no_build):
    msg = refused(load_scene("default", ["run.resolutions=[8,10]", "domain.buffer_cells=100000",
                                         "run.memory_limit_gb=16"]))
    assert msg.startswith("memory plan:") and "above the limit of 16 GiB (run.memory_limit_gb = 16)" in msg
    assert "domain.buffer_cells = 100,000" in msg and "at most" in msg
    if "domain.cells_per_diameter" in msg:  # the buffer is named first: it is what to change
        assert msg.index("domain.buffer_cells") < msg.index("domain.cells_per_diameter")


def test_buffer_beyond_the_int32_index_is_refused(no_build):
    msg = refused(load_scene("default", ["run.resolutions=[8,10]", "domain.buffer_cells=10000000"]))
    assert "int32" in msg and f"{INDEX_LIMIT:,}" in msg
    assert "domain.cells_per_diameter = 8" in msg and "domain.buffer_cells" in msg


def test_huge_particle_count_is_refused_before_packing(no_build):
    msg = refused(load_scene("default", ["run.resolutions=[8,10]", "particles.count=100000000"]))
    assert "particles.count = 100,000,000" in msg and "domain.cells_per_diameter" in msg
    assert "int32" in msg  # 3.5e10 cells
    msg = refused(load_scene("default", ["run.resolutions=[8,10]", "particles.count=2000000",
                                         "run.memory_limit_gb=64"]))
    assert "memory plan:" in msg and "particles.count = 2,000,000" in msg and "at most ~" in msg


def test_packing_stage_alone_can_be_refused(no_build):
    msg = refused(load_scene("packing", ["particles.count=100000000", "run.memory_limit_gb=16"]))
    assert "packing stage" in msg and "particles.count = 100,000,000" in msg and "DEM deposition" in msg


def test_stray_grain_in_a_packing_file_is_named(tmp_path, no_build):
    path = bed_file(tmp_path, extra=[[2 * A, 2 * A, 5.0]])  # one grain 5 m above a 6 mm bed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PackingFileWarning)
        sc = bed_scene(path, "run.memory_limit_gb=1")
        msg = refused(sc)
    assert "packing file" in msg and "bed.npz" in msg
    assert "grain 96 at z = 5 m" in msg and "remove that grain" in msg
    # far enough and it is the int32 index that refuses, naming the resolution too
    path = bed_file(tmp_path, extra=[[2 * A, 2 * A, 5000.0]], name="far.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PackingFileWarning)
        msg = refused(bed_scene(path))
    assert "int32" in msg and "domain.cells_per_diameter = 6" in msg and "grain 96" in msg


def test_stray_grain_that_fits_is_noted(tmp_path):
    path = bed_file(tmp_path, extra=[[2 * A, 2 * A, 0.1]])  # 10 cm above the bed: the lattice fits, mostly empty
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PackingFileWarning)
        plan = plan_memory(bed_scene(path), device_info=CPU)
    plan.check()
    assert any("grain 96 at z = 0.1 m" in n for n in plan.notes)
    assert "note: the packing's grain 96" in plan.report()


def test_packing_file_box_far_larger_than_its_grains(tmp_path, no_build):
    """A packing file whose box is huge for its grains: the refusal names the file's box."""
    i, j, k = np.meshgrid(np.arange(4), np.arange(4), np.arange(6), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3)  # a 4 mm bed ...
    path = tmp_path / "box.npz"
    np.savez(path, positions=x, radii=np.full(len(x), R), box_lo=np.zeros(3), box_hi=np.array([2.0, 2.0, 6 * A]),
             region_lo=np.array([0.0, 0.0, 2 * A]), region_hi=np.array([2.0, 2.0, 4 * A]))  # ... in a 2 m box
    msg = refused(bed_scene(path, "run.memory_limit_gb=16"))
    assert "the box of the packing file" in msg and "box.npz" in msg and "2 x 2 m" in msg
    assert "store a smaller bed" in msg


def test_a_plan_that_fits_builds(tmp_path):
    sim = quiet_sim(bed_scene(bed_file(tmp_path), "run.memory_limit_gb=1"))
    assert sim.memory_plan.peak_bytes < 2**30


# ----------------------------------------------------------------------------- the command line
def test_cli_plan_prints_the_plan_and_allocates_nothing(tmp_path, capsys, monkeypatch):
    import warp_lbmdem.simulation as s

    monkeypatch.setattr(s.Simulation, "__init__", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    out = tmp_path / "run"
    rc = main(["run", "--plan", "--device", "cpu", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert not out.exists()
    sc = load_scene("default")
    for n in sc.run.resolutions or (sc.domain.cells_per_diameter,):  # (the default's packings: one level each)
        assert f"level {n} cells/d: lattice" in text
    assert "cells" in text and "fluid" in text and "PSM" in text and "steps: at most 3,000 fluid steps" in text
    assert "peak:" in text and "allowed" in text


def test_cli_memory_limit_refuses_with_exit_2(tmp_path, capsys):
    rc = main(["run", "--plan", "--device", "cpu", "--memory-limit-gb", "0.05"])
    captured = capsys.readouterr()
    assert rc == 2
    # (at the default's 8 cells/d50 the grains come first; even 4 cells/d50 would not fit in 0.05 GiB)
    assert "run.memory_limit_gb = 0.05" in captured.err and "lower particles.count = 300" in captured.err
    assert "Traceback" not in captured.err
    rc = main(["run", "--plan", "--device", "cpu", "--memory-limit-gb", "-1"])
    assert rc == 2 and "run.memory_limit_gb must be > 0" in capsys.readouterr().err


def test_cli_run_refuses_before_writing_a_folder(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "--device", "cpu", "--quiet", "--single", "--out", str(out), "--set",
               "domain.cells_per_diameter=64", "--memory-limit-gb", "4"])
    err = capsys.readouterr().err
    assert rc == 2 and "domain.cells_per_diameter = 64" in err
    assert not out.exists() or not any(out.iterdir())


def test_plan_of_every_packaged_scene():
    from warp_lbmdem.scene import packaged_scene_names

    for name in packaged_scene_names():
        plan = plan_memory(load_scene(name), device_info=CPU)
        plan.check()
        assert plan.peak_bytes > 0 and math.isfinite(plan.peak_bytes)
        assert plan.report().startswith(f"plan of scene {name}")
