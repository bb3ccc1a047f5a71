"""The benchmarks run and report every figure they promise (speed itself is never asserted)."""

import math

import numpy as np

from warp_lbmdem.bench import bench_fluidization, bench_lbm, lattice_bed
from warp_lbmdem.bench.dem import bench_dem


def test_lattice_bed_has_no_overlaps_and_the_stated_porosity():
    pk = lattice_bed(500)
    assert pk.count == 500
    x, r = pk.positions, pk.radii
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1) - (r[:, None] + r[None, :])
    np.fill_diagonal(d, 1.0)
    assert d.min() >= -1e-12
    assert 0.45 < pk.porosity < 0.65


def test_bench_rows_are_complete():
    r = bench_lbm(size=16, steps=4, device="cpu")
    assert r["mlups"] > 0 and r["bytes_per_cell_update"] == 152
    d = bench_dem(300, device="cpu", steps=20, warmup=2)
    assert d["particle_steps_per_s"] > 0 and d["contacts_per_particle"] > 1.0
    assert set(d["time_per_step_split_s"]) == {"neighbours", "contacts", "integrate"}
    f = bench_fluidization(grains=120, cells_per_diameter=5, steps=2, device="cpu")
    assert f["grains"] == 120 and f["dem_substeps"] >= 1
    for key in ("voxelise_s", "fluid_s", "forces_s", "dem_s"):
        assert math.isfinite(f[key]) and f[key] > 0
    assert abs(sum(f[k] for k in f if k.endswith("_fraction")) - 1.0) < 1e-9
    assert f["bound_by"] in ("voxelise", "fluid", "forces", "dem")


def test_bench_coupled_rows():
    """Frozen-bed row (fluid updates against the empty box of as many cells) and moving-bed
    row (the split), on a given packing; ``bed`` picks the rows."""
    from warp_lbmdem.bench import bench_coupled

    pk = lattice_bed(60)
    rows = bench_coupled(cells_per_diameter=5, steps=2, device="cpu", packing=pk)
    assert [r["benchmark"] for r in rows] == ["coupled_frozen", "coupled_moving"]
    fz, mv = rows
    assert 0 < fz["fluid_cells"] < fz["cells"] and fz["empty_box_mlups"] > 0
    assert math.isclose(fz["fluid_fraction_of_empty_box"], fz["fluid_mlups"] / fz["empty_box_mlups"])
    assert mv["dem_substeps"] >= 1 and all(mv[f"{k}_s"] > 0 for k in ("fluid", "dem"))
    only = bench_coupled(cells_per_diameter=5, steps=2, device="cpu", packing=pk, bed="frozen")
    assert [r["benchmark"] for r in only] == ["coupled_frozen"]


def test_bench_sizes_follow_the_device():
    """`bench all` on the CPU takes the CPU sizes, on CUDA the targets' sizes; flags win."""
    from warp_lbmdem.cli import CPU_SIZES, CUDA_SIZES, _sizes, build_parser

    p = build_parser()
    cuda, n = _sizes(p.parse_args(["bench", "all", "--device", "cpu"]))
    assert not cuda and n == CPU_SIZES
    _, n = _sizes(p.parse_args(["bench", "all", "--device", "cpu", "--size", "32", "--particles", "500"]))
    assert n["size"] == 32 and n["particles"] == 500 and n["steps"] == CPU_SIZES["steps"]
    assert CUDA_SIZES["size"] == 256 and CUDA_SIZES["particles"] == 1_000_000
