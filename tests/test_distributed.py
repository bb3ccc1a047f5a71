"""The lattice split over MPI ranks (warp_lbmdem.distributed): the z-slab decomposition, the block links,
the launcher detection, and — under ``mpiexec`` (tests/mpi_check.py) — N ranks against one rank: the
populations bit for bit at the model level, k exactly at the Simulation and CLI level."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_lbmdem.distributed import Slab, bytes_per_rank_step, launched_size, world
from warp_lbmdem.errors import SceneError
from warp_lbmdem.lbm import FluidModel
from warp_lbmdem.solid_links import sphere_links

HERE = Path(__file__).resolve().parent
MPI_CHECK = HERE / "mpi_check.py"
NZ = 17
SHAPE = (12, 10, NZ)
LAUNCHER_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE", "SLURM_NTASKS")


# ============================================================== Slab (no MPI)
@pytest.mark.parametrize("size, expect", [
    # (z0, z1, lo, hi, offset, local_nz, below, above) per rank
    (2, [(0, 8, 0, 1, 0, 9, None, 1), (8, 17, 1, 0, 7, 10, 0, None)]),
    (3, [(0, 5, 0, 1, 0, 6, None, 1), (5, 11, 1, 1, 4, 8, 0, 2), (11, 17, 1, 0, 10, 7, 1, None)]),
])
def test_slab_bounds_closed_z(size, expect):
    for rank, (z0, z1, lo, hi, off, lnz, below, above) in enumerate(expect):
        s = Slab(NZ, size, rank)
        assert (s.z0, s.z1, s.lo, s.hi, s.offset, s.local_nz) == (z0, z1, lo, hi, off, lnz)
        assert (s.below, s.above) == (below, above)
        assert s.owned_local == (lo, lo + z1 - z0)
        assert s.block == (off, lnz)
        assert s.local_z(z0) == lo and s.owns(z0) and s.owns(z1 - 1) and not s.owns(z1) and not s.owns(z0 - 1)
        assert s.describe() == {"ranks": size, "rank": rank, "layers": [z0, z1], "halo_below": lo,
                                "halo_above": hi, "local_layers": lnz}
    # the blocks tile the lattice
    assert Slab(NZ, size, 0).bounds == [e[0] for e in expect] + [NZ]


@pytest.mark.parametrize("size, expect", [
    (2, [(1, 1, -1, 10), (0, 0, 7, 11)]),  # two ranks: both neighbours are the other rank
    (3, [(2, 1, -1, 7), (0, 2, 4, 8), (1, 0, 10, 8)]),
])
def test_slab_periodic_ring(size, expect):
    for rank, (below, above, off, lnz) in enumerate(expect):
        s = Slab(NZ, size, rank, periodic_z=True)
        assert (s.below, s.above, s.lo, s.hi) == (below, above, 1, 1)
        assert (s.offset, s.local_nz) == (off, lnz)


def test_slab_one_rank_is_the_whole_lattice():
    s = Slab(NZ, 1, 0, periodic_z=True)
    assert (s.z0, s.z1, s.lo, s.hi, s.offset, s.local_nz, s.below, s.above) == (0, NZ, 0, 0, 0, NZ, None, None)
    kw = dict(shape=SHAPE, periodic=(True, True, True))
    assert s.model_kwargs(kw) == kw
    assert list(s.grains_near([[0, 0, 100.0]], [1.0], 0.0)) == [0]  # one rank voxelises every grain


@pytest.mark.parametrize("nz, size, thinnest", [(17, 9, 1), (3, 2, 1), (17, 17, 1)])
def test_slab_thinner_than_two_layers_refused(nz, size, thinnest):
    with pytest.raises(SceneError) as e:
        Slab(nz, size, 0)
    msg = str(e.value)
    assert f"{size} ranks" in msg and f"blocks of {thinnest} layer" in msg
    assert f"at most {nz // 2} ranks" in msg and "domain.cells_per_diameter" in msg


def test_slab_two_layers_a_block_is_enough():
    s = Slab(4, 2, 1)
    assert (s.z0, s.z1, s.local_nz) == (2, 4, 3)


@pytest.mark.parametrize("rank, size", [(2, 2), (-1, 2), (0, 0)])
def test_slab_rank_out_of_range(rank, size):
    with pytest.raises(SceneError, match="rank"):
        Slab(NZ, size, rank)


def test_slab_halo_is_one_layer():
    with pytest.raises(SceneError, match="one layer"):
        Slab(NZ, 2, 0, halo=2)


def _bed_kw():
    return dict(shape=SHAPE, tau=0.8, precision="fp32", periodic=(True, True, False), bc_axis=2,
                bc_low="pressure", bc_high="pressure", rho_low=1.005, rho_high=0.995)


@pytest.mark.parametrize("rank, low, high", [(0, "pressure", "none"), (1, "none", "none"), (2, "none", "pressure")])
def test_slab_model_kwargs_zou_he_faces_only_at_the_ends(rank, low, high):
    kw = _bed_kw()
    solid = np.zeros((NZ, 10, 12), bool)
    solid[np.arange(NZ), 0, np.arange(NZ) % 12] = True  # a marker per layer
    kw["solid"] = solid
    before = dict(kw)
    s = Slab(NZ, 3, rank)
    lk = s.model_kwargs(kw)
    assert kw == before and kw["shape"] == SHAPE  # the global arguments are not changed
    assert lk["shape"] == (12, 10, s.local_nz)
    assert lk["periodic"] == (True, True, False)
    assert (lk["bc_low"], lk["bc_high"]) == (low, high)
    assert (lk["rho_low"], lk["rho_high"]) == (1.005, 0.995)
    assert np.array_equal(lk["solid"], solid[s.offset:s.offset + s.local_nz])
    m = FluidModel(**lk)  # a valid local model
    assert m.shape == (12, 10, s.local_nz)


def test_slab_model_kwargs_periodic_z_closed_at_the_halos():
    kw = dict(shape=SHAPE, periodic=(True, False, True), body_force=(0.0, 0.0, 1e-5))
    lk = Slab(NZ, 2, 0, periodic_z=True).model_kwargs(kw)
    assert lk["periodic"] == (True, False, False) and lk["shape"] == (12, 10, 10)
    assert "bc_low" not in lk  # no Zou-He faces where the scene has none
    with pytest.raises(SceneError, match="16 layers"):
        Slab(16, 2, 0).model_kwargs(kw)


def test_slab_local_slice_wraps_on_a_periodic_z():
    field = np.arange(NZ)[:, None] * 10 + np.arange(3)[None, :]
    s0 = Slab(NZ, 3, 0, periodic_z=True)
    assert list(s0.local_slice(field)[:, 0]) == [160, 0, 10, 20, 30, 40, 50]
    assert list(s0.owned_slice(s0.local_slice(field))[:, 0]) == [0, 10, 20, 30, 40]
    s2 = Slab(NZ, 3, 2, periodic_z=True)
    assert list(s2.local_slice(field)[:, 0] // 10) == [10, 11, 12, 13, 14, 15, 16, 0]
    assert list(s2.owned_slice(s2.local_slice(field))[:, 0] // 10) == [11, 12, 13, 14, 15, 16]
    c0 = Slab(NZ, 3, 0)  # closed: no wrap, no halo below
    assert list(c0.local_slice(field)[:, 0] // 10) == [0, 1, 2, 3, 4, 5]


def test_slab_grains_near():
    s = Slab(NZ, 2, 0)  # local layers z in [0, 9)
    c = np.array([[1, 1, 11.5], [1, 1, 12.0], [1, 1, 5.0], [1, 1, 16.5], [1, 1, -2.5]], float)
    r = np.array([1.0, 1.0, 1.0, 0.5, 0.4])
    assert list(s.grains_near(c, r, 2.0)) == [0, 2]  # 11.5 - 3 < 9; 12 - 3 = 9 is not
    assert list(s.grains_near(c, r, 0.0)) == [2]
    p = Slab(NZ, 3, 0, periodic_z=True)  # local layers z in [-1, 6): the image of z = 16.5 is -0.5
    assert list(p.grains_near(c, r, 0.0)) == [2, 3]
    # z = -2.5 r 0.4 reaches -1.1 (not the halo) but its image 14.5 is in rank 2's block [10, 18)
    q = Slab(NZ, 3, 2, periodic_z=True)
    assert list(q.grains_near(c, r, 0.0)) == [0, 1, 3, 4]
    assert list(Slab(NZ, 3, 2).grains_near(c, r, 0.0)) == [0, 1, 3]


# ============================================================== launcher detection (no MPI)
@pytest.fixture
def no_launcher(monkeypatch):
    for var in LAUNCHER_VARS:
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def test_world_one_rank_without_a_launcher(no_launcher):
    assert launched_size() == 1
    assert world() is None
    no_launcher.setenv("PMI_SIZE", "1")
    assert world() is None


@pytest.mark.parametrize("var", LAUNCHER_VARS)
def test_launched_size_reads_each_launcher(no_launcher, var):
    no_launcher.setenv(var, "3")
    assert launched_size() == 3


def test_world_without_mpi4py_refused(no_launcher):
    no_launcher.setenv("PMI_SIZE", "2")
    no_launcher.setitem(sys.modules, "mpi4py", None)  # import mpi4py raises ImportError
    with pytest.raises(SceneError) as e:
        world()
    msg = str(e.value)
    assert "2 MPI ranks" in msg and "mpi4py" in msg and "pip install" in msg


def test_cli_without_mpi4py_exits_2(no_launcher, capsys):
    from warp_lbmdem.cli import main

    no_launcher.setenv("PMI_SIZE", "2")
    no_launcher.setitem(sys.modules, "mpi4py", None)
    assert main(["info"]) == 2
    err = capsys.readouterr().err
    assert "mpi4py" in err and "pip install" in err


# ============================================================== block links (no MPI)
def _global_cell(local_cell, z_off, nx, ny, nz):
    layer = nx * ny
    z = (local_cell // layer + z_off) % nz
    return z * layer + local_cell % layer


def _links_by_cell(links, cells, z_off=None, shape=None):
    """{(global cell, q): q_wall} of the cut links whose cell is in ``cells`` (local indices)."""
    keep = np.isin(links.link_cell, cells)
    lc, q, w = links.link_cell[keep], links.link_dir[keep], links.q_wall[keep]
    if z_off is not None:
        nx, ny, nz = shape
        lc = _global_cell(lc, z_off, nx, ny, nz)
    return dict(zip(zip(lc.tolist(), q.tolist()), w.tolist()))


def _spheres(seed, n, lo, hi):
    rng = np.random.default_rng(seed)
    return rng.uniform([0, 0, lo], [12, 10, hi], size=(n, 3)), rng.uniform(1.2, 2.2, n)


@pytest.mark.parametrize("periodic, block", [
    ((True, True, False), ("layers", 0, 9)),
    ((True, True, False), ("layers", 7, 10)),
    ((True, True, False), ("slab", 3, 1)),  # Slab(17, 3) rank 1, with only the grains its grains_near keeps
    ((True, True, True), ("layers", -1, 7)),  # a periodic block wrapping at the seam (layers 16, 0, ..., 5)
    ((True, True, True), ("slab", 6, 5)),  # Slab(17, 6, periodic) rank 5: layers 13 .. 16, 0
    ((False, True, True), ("slab", 6, 0)),  # walls in x; Slab(17, 6, periodic) rank 0: layers 16, 0, 1, 2
], ids=["closed-bottom", "closed-top", "closed-middle-near", "seam-below", "seam-above-near", "walls-seam-near"])
def test_sphere_links_block_equals_the_whole_lattice(periodic, block):
    nx, ny, nz = SHAPE
    c, r = _spheres(11, 16, 0.0, nz)
    if periodic[2]:  # two grains across the seam
        c = np.vstack([c, [[3.5, 4.2, 0.4], [8.3, 6.1, nz - 0.6]]])
        r = np.concatenate([r, [1.9, 1.7]])
    whole = sphere_links(SHAPE, periodic, c, r)
    kind, a, b = block
    if kind == "slab":  # a rank's block (layers and halos) and the grains it voxelises
        s = Slab(nz, a, b, periodic_z=periodic[2])
        z_off, n = s.block
        k = s.grains_near(c, r, 2.0)
        assert 0 < k.size < r.size
        c, r = c[k], r[k]
    else:
        z_off, n = a, b
    blk = sphere_links(SHAPE, periodic, c, r, block=(z_off, n))
    layers = np.arange(z_off, z_off + n) % nz
    assert blk.solid.shape == (n, ny, nx)
    assert np.array_equal(blk.solid, whole.solid[layers])
    assert blk.solid.any() and not blk.solid.all()
    layer = nx * ny
    inner_local = np.arange(layer, (n - 1) * layer)  # the block's layers but its first and last
    got = _links_by_cell(blk, inner_local, z_off, SHAPE)
    want = _links_by_cell(whole, _global_cell(inner_local, z_off, nx, ny, nz))
    assert len(want) > 50
    assert got.keys() == want.keys()
    assert all(got[key] == want[key] for key in want)  # the same float32 wall distances
    # the link mask of the inner layers (which pull sources are solid) too
    assert np.array_equal(blk.link_mask[inner_local], whole.link_mask[_global_cell(inner_local, z_off, nx, ny, nz)])


def test_sphere_links_block_closed_at_its_ends():
    """The block's z is closed: no cut link of its first / last layer points at a node beyond the block."""
    c, r = _spheres(4, 14, 2.0, 15.0)
    blk = sphere_links(SHAPE, (True, True, False), c, r, block=(5, 6))
    from warp_lbmdem.kernels.lattice import E

    z = blk.link_cell // (SHAPE[0] * SHAPE[1])
    ez = np.array([E[q][2] for q in blk.link_dir])
    src = z - ez  # the pull source x - e_q, a solid node inside the block
    assert np.any(z == 0) and np.any(z == 5)  # cut links on both end layers
    assert np.all((src >= 0) & (src < 6))


# ============================================================== under mpiexec
def _mpiexec():
    local = Path(sys.executable).parent / "mpiexec"
    return str(local) if local.exists() else shutil.which("mpiexec")


def _mpi_env(tmp=None):
    env = {k: v for k, v in os.environ.items() if k not in LAUNCHER_VARS}
    if tmp is not None:
        env["TMPDIR"] = str(tmp)
    return env


def _require_mpi():
    """The test extra installs mpi4py and MPICH (mpiexec): without them these tests fail, they do not skip."""
    import mpi4py  # noqa: F401

    assert _mpiexec() is not None, "mpiexec not found: pip install '.[test]' installs MPICH's mpiexec"


def run_check(tmp_path, n, case, *args, device, timeout=300):
    """mpiexec -n n python tests/mpi_check.py case OUT args on ``device`` (every rank on that one device);
    the JSON rank 0 wrote."""
    _require_mpi()
    out = Path(tmp_path) / f"{case}-{n}.json"
    cmd = [_mpiexec(), "-n", str(n), sys.executable, str(MPI_CHECK), case, str(out), *map(str, args)]
    env = {**_mpi_env(), "LBMDEM_TEST_DEVICE": device}  # mpi_check.py makes it Warp's default device
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=HERE.parent)
    assert p.returncode == 0, f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-4000:]}"
    d = json.loads(out.read_text())
    assert d["case"] == case and d["size"] == n
    assert [r["rank"] for r in d["ranks"]] == list(range(n))
    return d


def _per_spec(d):
    """{spec: [rank 0's result, rank 1's, ...]}"""
    out = {}
    for r in d["ranks"]:
        for x in r["results"]:
            out.setdefault(x.get("spec"), []).append(x)
    return out


def _halo_paths(device):
    """How the ranks' halos travel: through host memory on the CPU; on a GPU CUDA-aware MPI or pinned staging."""
    return {"host"} if device == "cpu" else {"cuda-aware", "pinned-host staging"}


def assert_bit_identical(results, n, device):
    """Every rank's owned layers hold the one-rank populations, ρ, u and solid flags exactly."""
    assert len(results) == n
    layers = [x["layers"] for x in results]
    assert layers[0][0] == 0 and layers[-1][1] == NZ and all(a[1] == b[0] for a, b in zip(layers, layers[1:]))
    for x in results:
        where = f"rank {x['rank']} layers {x['layers']}"
        assert x["f_identical"], f"{where}: populations differ in {x['f_cells_differing']} cells " \
                                 f"(max {x['f_max_abs_diff']:.3g})"
        assert x["f_max_abs_diff"] == 0.0
        assert x["rho_identical"] and x["u_identical"] and x["solid_identical"], where
        assert x["f_owned_nonzero"] > 0  # the flow moved off the rest state
        assert x["halo_path"] in _halo_paths(device)
    # the reductions over the ranks: the same on every rank, and the one rank's
    assert len({x["mass_ranks"] for x in results}) == 1
    m1 = results[0]["mass_one_rank"]
    assert abs(results[0]["mass_ranks"] - m1) <= 1e-12 * abs(m1)
    assert np.allclose(results[0]["momentum_ranks"], results[0]["momentum_one_rank"], rtol=1e-9, atol=1e-12)
    umax = {x["u_max_ranks"] for x in results}
    assert len(umax) == 1 and umax.pop() == results[0]["u_max_one_rank"] > 0.0
    assert max(x["u_max_owned"] for x in results) == pytest.approx(results[0]["u_max_one_rank"], rel=1e-6)


@pytest.mark.parametrize("n", [2, 3])
def test_mpi_duct_bit_identical(tmp_path, n, device):
    d = run_check(tmp_path, n, "duct", device=device)
    res = _per_spec(d)[None]
    assert_bit_identical(res, n, device)
    for x in res:
        assert x["solid_owned"] == 0
        faces = (x["below"] is not None) + (x["above"] is not None)
        assert x["halo_bytes_per_step"] == faces * bytes_per_rank_step(12, 10, "fp32")
        # the stability guard: one block blows up, every rank raises naming the cell in global coordinates
        b = x["blow_up"]
        assert b["raised"] and b["cell"] == b["expected_cell"]
        assert f"(x, y, z) = ({b['cell'][0]}, {b['cell'][1]}, {b['cell'][2]})" in b["message"]
        assert b["expected_cell"][2] == res[-1]["layers"][0] + 1


BED_SPECS = ["fp32:lattice", "fp64:lattice", "fp16:lattice", "fp32:fluid", "fp64:fluid", "fp16:fluid",
             "fp32:lattice:linear:2:serial"]


# the default run: every precision, both storages, the interpolated links with CPU slabs and the serial halo;
# the other storage of each precision under -m slow
SLOW_BED_SPECS = ("fp16:lattice", "fp32:fluid", "fp64:fluid")


def _bed_run(tmp_path_factory, device, specs):
    _require_mpi()
    return _per_spec(run_check(tmp_path_factory.mktemp("bed"), 2, "bed", *specs, device=device))


@pytest.fixture(scope="module")
def bed_run(tmp_path_factory, device):
    return _bed_run(tmp_path_factory, device, [s for s in BED_SPECS if s not in SLOW_BED_SPECS])


@pytest.fixture(scope="module")
def bed_run_slow(tmp_path_factory, device):
    return _bed_run(tmp_path_factory, device, SLOW_BED_SPECS)


@pytest.mark.parametrize("spec", [pytest.param(s, marks=pytest.mark.slow) if s in SLOW_BED_SPECS else s
                                  for s in BED_SPECS])
def test_mpi_bed_bit_identical(spec, device, request):
    res = request.getfixturevalue("bed_run_slow" if spec in SLOW_BED_SPECS else "bed_run")[spec]
    assert_bit_identical(res, 2, device)
    prec, storage = spec.split(":")[:2]
    assert all(x["precision"] == prec and x["storage"] == storage for x in res)
    assert all(x["solid_owned"] > 0 for x in res)  # grains in both blocks, links cut at the face
    assert res[0]["threads"] == (2 if spec.endswith("serial") else 1)
    assert res[0]["overlap"] == (not spec.endswith("serial"))


def test_mpi_bed_the_precisions_differ(bed_run):
    """(the comparisons above are of distinct runs: fp16 / fp32 / fp64 give distinct flows)"""
    u = {s: bed_run[s][0]["u_max_one_rank"] for s in ("fp32:lattice", "fp64:lattice", "fp16:fluid")}
    assert len(set(u.values())) == 3


@pytest.mark.slow
def test_mpi_bed_the_storage_does_not_change_the_flow(bed_run, bed_run_slow):
    assert bed_run["fp32:lattice"][0]["u_max_one_rank"] == bed_run_slow["fp32:fluid"][0]["u_max_one_rank"]


@pytest.mark.parametrize("n, specs", [(2, ["fp32:lattice", "fp16:fluid"]),
                                      pytest.param(3, ["fp32:lattice", "fp64:fluid"], marks=pytest.mark.slow)])
def test_mpi_ring_across_the_periodic_seam(tmp_path, n, specs, device):
    by = _per_spec(run_check(tmp_path, n, "ring", *specs, device=device))
    assert sorted(by) == sorted(specs)
    for spec in specs:
        res = by[spec]
        assert_bit_identical(res, n, device)
        assert res[0]["grains_across_seam"] >= 2
        for x in res:  # a ring: every rank has both neighbours
            assert x["below"] == (x["rank"] - 1) % n and x["above"] == (x["rank"] + 1) % n
            assert x["local_nz"] == x["layers"][1] - x["layers"][0] + 2
        assert res[0]["solid_owned"] > 0 and res[-1]["solid_owned"] > 0  # the seam's grains on both sides


# ------------------------------------------------------------------ Simulation level
@pytest.fixture(scope="module")
def packing_file(tmp_path_factory):
    """A small packing of the default scene's grains (240: the fewest it packs at about this count; ~15 s)."""
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import scene_packing

    path = tmp_path_factory.mktemp("packing") / "pk240.npz"
    scene_packing(load_scene("default", overrides=["particles.count=240"])).save(path)
    return path


def _same(a, b):
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def assert_sim_identical(d, n, device):
    for r in d["ranks"]:
        x = r["results"][0]
        for key in ("k_m_s", "discharge_velocity_m_s", "pressure_drop_pa", "porosity", "steps"):
            assert _same(x["ranks"][key], x["one_rank"][key]), (key, x["ranks"][key], x["one_rank"][key])
        assert math.isfinite(x["ranks"]["k_m_s"]) and x["ranks"]["k_m_s"] > 0
        assert x["history_ranks"] == x["history_one_rank"] and len(x["history_ranks"]) == 2
        assert x["mpi_one_rank"] is None  # comm=None runs the whole lattice
        mpi = x["mpi"]
        nz = x["lattice_shape"][2]
        assert mpi["ranks"] == n and mpi["split_axis"] == "z" and mpi["halo_path"] in _halo_paths(device)
        assert len(mpi["layers"]) == n and mpi["layers"][0][0] == 0 and mpi["layers"][-1][1] == nz
        assert all(a[1] == b[0] and b[1] - b[0] >= 2 for a, b in zip(mpi["layers"], mpi["layers"][1:]))
        assert x["slab"]["layers"] == mpi["layers"][x["rank"]]
        assert x["cut_links"][0] == x["cut_links"][1] > 0
    assert len({r["results"][0]["ranks"]["k_m_s"] for r in d["ranks"]}) == 1


def test_mpi_simulation_default_bed_k_identical(tmp_path, packing_file, device):
    d = run_check(tmp_path, 2, "sim", packing_file, device=device)
    assert_sim_identical(d, 2, device)
    x = d["ranks"][0]["results"][0]
    assert x["ranks"]["pressure_drop_pa"] > 0  # pressure-driven: the planes' pressures from both blocks


def test_mpi_simulation_sphere_array_k_identical(tmp_path, device):
    """Fully periodic (the ranks a ring) and body-force driven, at the Simulation level."""
    n = 2
    d = run_check(tmp_path, n, "sphere_array", device=device)
    assert_sim_identical(d, n, device)
    x = d["ranks"][0]["results"][0]
    assert x["lattice_shape"][2] >= 2 * n and math.isnan(x["ranks"]["pressure_drop_pa"])  # body-force driven


@pytest.mark.parametrize("scene, overrides, why", [
    ("sphere_array_sc", ["domain.cells_per_diameter=8"], "partially saturated cells"),  # psm on a periodic z
    ("default", ["fluid.interpolation=quadratic", "domain.cells_per_diameter=5"], "quadratic"),
])
def test_mpi_simulation_refused_on_several_ranks(tmp_path, packing_file, scene, overrides, why, device):
    if scene == "default":
        overrides = overrides + ["particles.source=file", f"particles.file={packing_file}"]
    d = run_check(tmp_path, 2, "refused", scene, *overrides, device=device)
    for r in d["ranks"]:
        x = r["results"][0]
        assert x["raised"] == "SceneError", x
        assert "2 MPI ranks" in x["message"] and "one rank only" in x["message"] and why in x["message"]


def test_mpi_settling_sphere_follows_one_rank(tmp_path, device):
    """A moving grain (partially saturated cells and the DEM) in a closed box on two ranks: the force summed over
    the blocks moves every rank's copy of the grain alike, along one rank's trajectory.  (Not bit for bit: the
    blocks voxelise the grain in their own coordinates.)"""
    d = run_check(tmp_path, 2, "settling", device=device)
    for r in d["ranks"]:
        x = r["results"][0]
        assert x["steps"] == [40, 40] and x["mpi"]["ranks"] == 2
        assert x["mpi"].get("grain_divergence_max_m", 0.0) == 0.0
        h1, hn = x["history_one_rank"], x["history_ranks"]
        assert h1["step"] == hn["step"] == [20, 40]
        for key in ("height_m", "settling_velocity_m_s"):
            assert np.allclose(hn[key], h1[key], rtol=1e-6, atol=0.0), key
        assert hn["settling_velocity_m_s"][-1] < hn["settling_velocity_m_s"][0] < 0  # it falls, faster
        assert np.allclose(hn["mach"], h1["mach"], rtol=1e-5)


# ------------------------------------------------------------------ the command line
CLI_SETS = ["domain.cells_per_diameter=5", "run.max_steps=200", "run.min_steps=200", "run.output_frames=0"]


def _lbmdem():
    exe = Path(sys.executable).parent / "lbmdem"
    return str(exe) if exe.exists() else shutil.which("lbmdem")


def _cli(tmp_path, n, *args, timeout=300):
    _require_mpi()
    assert _lbmdem() is not None, "the lbmdem script is not installed: pip install '.[test]'"
    scratch = Path(tmp_path) / "scratch"
    scratch.mkdir(exist_ok=True)
    cmd = [_mpiexec(), "-n", str(n), _lbmdem(), *args]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=_mpi_env(scratch),
                       cwd=str(tmp_path))
    return p, scratch


def test_cli_two_ranks_k_equals_one_rank(tmp_path, packing_file):
    from warp_lbmdem.cli import main

    sets = [a for s in CLI_SETS + ["particles.source=file", f"particles.file={packing_file}"] for a in ("--set", s)]
    out2 = tmp_path / "two"
    p, scratch = _cli(tmp_path, 2, "run", "default", "--single", "--out", str(out2), *sets)
    assert p.returncode == 0, p.stderr[-4000:]
    assert "2 MPI ranks" in p.stdout and "k = " in p.stdout
    assert p.stdout.count("k = ") == 1  # rank 0 prints the result, once
    d2 = json.loads((out2 / "results.json").read_text())
    assert d2["extra"]["mpi"]["ranks"] == 2
    assert list(scratch.iterdir()) == []  # rank 1's scratch run folder was removed
    out1 = tmp_path / "one"
    assert main(["run", "default", "--single", "--quiet", "--out", str(out1), *sets]) == 0
    d1 = json.loads((out1 / "results.json").read_text())
    assert "mpi" not in d1["extra"]
    assert d2["k_m_s"] == d1["k_m_s"] and math.isfinite(d1["k_m_s"])
    assert d2["discharge_velocity_m_s"] == d1["discharge_velocity_m_s"]
    assert d2["pressure_drop_pa"] == d1["pressure_drop_pa"]
    assert d2["steps"] == d1["steps"] == 200


def test_cli_two_ranks_refused_scene_exits_2(tmp_path):
    out = tmp_path / "refused"
    p, _ = _cli(tmp_path, 2, "run", "sphere_array_sc", "--out", str(out), "--set", "domain.cells_per_diameter=8")
    assert p.returncode == 2, p.stderr[-4000:]
    assert "one rank" in p.stderr and "lbmdem: error:" in p.stderr
    assert not out.exists()  # refused before anything was written


def test_cli_two_ranks_resume_of_a_one_rank_checkpoint_exits_2(tmp_path, packing_file):
    """A checkpoint holds the lattice of the rank count that wrote it: a one-rank run's, resumed on two ranks, is
    refused (exit 2) naming both counts, and the folder is left for a one-rank resume."""
    from warp_lbmdem.cli import main
    from warp_lbmdem.run_folder import INCOMPLETE_MARKER

    sets = [a for s in CLI_SETS + ["particles.source=file", f"particles.file={packing_file}",
                                   "run.checkpoint_interval=100"] for a in ("--set", s)]
    out = tmp_path / "one"
    assert main(["run", "default", "--single", "--quiet", "--out", str(out), *sets]) == 0
    assert sorted(p.name for p in (out / "checkpoints").glob("step_*.npz")) == ["step_000000100.npz",
                                                                               "step_000000200.npz"]
    (out / "results.json").unlink()  # as killed after its last checkpoint
    (out / INCOMPLETE_MARKER).write_text("")
    p, _ = _cli(tmp_path, 2, "run", "default", "--single", "--resume", "--out", str(out), *sets, timeout=120)
    assert p.returncode == 2, p.stderr[-4000:]
    assert "written by 1 MPI rank(s), this run has 2" in p.stderr and "without mpiexec" in p.stderr
    assert not (out / "results.json").exists() and (out / INCOMPLETE_MARKER).exists()
    assert (out / "checkpoints" / "step_000000200.npz").exists()


def test_cli_two_ranks_resume_of_no_run_folder_exits_2(tmp_path):
    out = tmp_path / "resume"
    p, _ = _cli(tmp_path, 2, "run", "default", "--resume", "--out", str(out), timeout=120)
    assert p.returncode == 2, p.stderr[-4000:]
    assert "--resume" in p.stderr and str(out) in p.stderr
    assert not out.exists()


def test_cli_two_ranks_checkpoint_and_resume(tmp_path, packing_file):
    """Two ranks write a checkpoint per rank (checkpoints/ranks/) and rank 0 the one naming the rank count; a run
    stopped at step 100 and resumed on two ranks reaches the uninterrupted run's k exactly; a one-rank resume of it
    is refused (exit 2) naming the count to use."""
    from warp_lbmdem.cli import main
    from warp_lbmdem.checkpoints import load_checkpoint
    from warp_lbmdem.run_folder import INCOMPLETE_MARKER

    def sets(steps):
        extra = ["particles.source=file", f"particles.file={packing_file}", "run.checkpoint_interval=100",
                 f"run.max_steps={steps}", f"run.min_steps={steps}"]
        return [a for s in CLI_SETS + extra for a in ("--set", s)]

    full, part = tmp_path / "full", tmp_path / "part"
    p, _ = _cli(tmp_path, 2, "run", "default", "--single", "--quiet", "--out", str(full), *sets(200))
    assert p.returncode == 0, p.stderr[-4000:]
    p, _ = _cli(tmp_path, 2, "run", "default", "--single", "--quiet", "--out", str(part), *sets(100))
    assert p.returncode == 0, p.stderr[-4000:]
    ranks = sorted(q.name for q in (part / "checkpoints" / "ranks").glob("*.npz"))
    assert ranks == ["rank_00000_step_000000100.npz", "rank_00001_step_000000100.npz"]
    _, _, meta = load_checkpoint(part / "checkpoints" / "step_000000100.npz")
    assert meta["mpi"]["ranks"] == 2 and len(meta["mpi"]["layers"]) == 2
    (part / INCOMPLETE_MARKER).write_text("")  # as killed after the checkpoint
    (part / "results.json").unlink()
    assert main(["run", "default", "--single", "--quiet", "--resume", "--out", str(part), *sets(200)]) == 2
    p, _ = _cli(tmp_path, 2, "run", "default", "--single", "--quiet", "--resume", "--out", str(part), *sets(200))
    assert p.returncode == 0, p.stderr[-4000:]
    a = json.loads((full / "results.json").read_text())
    b = json.loads((part / "results.json").read_text())
    assert b["extra"]["resumed_from_step"] == 100 and b["steps"] == a["steps"] == 200
    assert b["k_m_s"] == a["k_m_s"] and math.isfinite(a["k_m_s"])
