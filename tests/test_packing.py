"""Packing generator: size distributions, porosity measurement, target porosity, save/load."""

import math

import numpy as np
import pytest

from warp_lbmdem.validation.cases_dem import packing_to_porosity
from warp_lbmdem.errors import SceneError
from warp_lbmdem.deposition import SizeDistribution, pack
from warp_lbmdem.packing import Packing, measure_porosity

# quick runs: fewer grains, softer grains (the step grows as 1/sqrt(E)), looser tolerance
QUICK = dict(n_particles=300, stiffness_scale=0.002, floor_margin=1.5, top_margin=1.5, device="cpu")


def test_uniform_distribution_is_uniform_by_mass():
    dist = SizeDistribution.wentworth_coarse_sand()
    d = dist.sample(40000, np.random.default_rng(1))
    assert d.min() >= 0.5e-3 and d.max() <= 1.0e-3
    m = d**3
    # mass uniform in d: the mass fraction below 0.75 mm is one half, below 0.6 mm one fifth
    assert m[d < 0.75e-3].sum() / m.sum() == pytest.approx(0.5, abs=0.01)
    assert m[d < 0.6e-3].sum() / m.sum() == pytest.approx(0.2, abs=0.01)


def test_sieve_table_mass_fractions():
    sizes = [0.25e-3, 0.5e-3, 1.0e-3, 2.0e-3]
    dist = SizeDistribution.from_sieve(sizes, [0, 10, 70, 100])
    assert np.allclose(dist.mass_fractions, [0.1, 0.6, 0.3])
    d = dist.sample(60000, np.random.default_rng(2))
    m = d**3
    for (a, b), f in zip(zip(sizes[:-1], sizes[1:]), [0.1, 0.6, 0.3]):
        assert m[(d >= a) & (d < b)].sum() / m.sum() == pytest.approx(f, abs=0.015)
    with pytest.raises(SceneError, match="percent_passing"):
        SizeDistribution.from_sieve(sizes, [0, 50, 40, 100])
    with pytest.raises(SceneError, match="sizes"):
        SizeDistribution((1e-3, 0.5e-3), (1.0,))


def test_porosity_of_simple_cubic_lattice():
    a, r = 1e-3, 0.45e-3
    g = (np.arange(8) + 0.5) * a
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    radii = np.full(len(x), r)
    exact = 1.0 - 4.0 / 3.0 * math.pi * r**3 / a**3
    # periodic lateral: exact cap volumes; region cut through the spheres' middles
    n, err, slabs = measure_porosity(x, radii, (0, 0, 2.0 * a), (8 * a, 8 * a, 6.0 * a), lateral_periodic=True)
    assert n == pytest.approx(exact, abs=1e-9)
    assert err == pytest.approx(0.0, abs=1e-9)
    # lateral cut through sphere centres: the quadrature handles the cut spheres
    n2, _, _ = measure_porosity(x, radii, (1.5 * a, 1.5 * a, 2.0 * a), (6.5 * a, 6.5 * a, 6.0 * a),
                                lateral_periodic=False)
    assert n2 == pytest.approx(exact, abs=2e-3)
    # a region cutting the spheres off-centre in z is still exact (caps)
    n3, _, s3 = measure_porosity(x, radii, (0, 0, 2.3 * a), (8 * a, 8 * a, 6.3 * a), lateral_periodic=True)
    assert n3 == pytest.approx(exact, abs=1e-9)
    assert np.ptp(s3) < 1e-9


def _quick_pack(target):
    r = packing_to_porosity(target, tolerance=0.01, seed=3, **QUICK)
    p = r["packing"]
    assert p.porosity == pytest.approx(target, abs=0.01)
    assert 0.0 < p.porosity_uncertainty < 0.02
    assert p.parameters["max_overlap"] < 0.05
    # independent re-measurement of the returned geometry
    assert r["remeasured"] == pytest.approx(p.porosity, abs=1e-6)
    # grains stay in the box above the floor, no big overlaps
    assert np.all(p.positions[:, 2] - p.radii > -0.05 * p.radii)
    return p


@pytest.mark.slow
def test_pack_quick_targets_by_the_porosity_search():
    # the whole search (3-6 depositions a target); a looser target needs more deposition friction
    loose, dense = _quick_pack(0.45), _quick_pack(0.40)
    assert loose.parameters["deposition_s"] > dense.parameters["deposition_s"]


def test_pack_known_deposition_parameter_and_save_load(tmp_path):
    """The default run's packing: the quick bed deposited once from the parameter its search found (the
    same bed bit for bit: the slow test below); it meets its target and survives a save and a load."""
    from warp_lbmdem.validation.cases_moving import quick_bed

    p = quick_bed()
    assert p.porosity == pytest.approx(0.40, abs=0.01)
    assert 0.0 < p.porosity_uncertainty < 0.02
    assert p.parameters["max_overlap"] < 0.05
    n, _, _ = measure_porosity(p.positions, p.radii, p.region_lo, p.region_hi, lateral_periodic=True)
    assert n == pytest.approx(p.porosity, abs=1e-6)  # independent re-measurement of the returned geometry
    assert np.all(p.positions[:, 2] - p.radii > -0.05 * p.radii)  # above the floor, no big overlaps
    path = tmp_path / "bed.npz"
    p.save(path)
    q = Packing.load(path)
    assert np.array_equal(q.positions, p.positions)
    assert np.array_equal(q.radii, p.radii)
    assert q.porosity == p.porosity
    assert q.parameters["target_porosity"] == 0.40
    assert q.periodic == (True, True, False)


def test_unreachable_target_states_range():
    with pytest.raises(SceneError, match=r"range \[0\.3"):
        pack(0.25, seed=1, **QUICK)
    with pytest.raises(SceneError, match="too shallow"):
        pack(0.4, n_particles=100, device="cpu")


def test_bad_packing_inputs():
    with pytest.raises(SceneError, match="lateral"):
        pack(0.4, lateral="sideways")
    with pytest.raises(SceneError, match="target_porosity"):
        pack(0.9)
    with pytest.raises(SceneError, match="d_min"):
        SizeDistribution.uniform(1e-3, 0.5e-3)


@pytest.mark.slow
@pytest.mark.parametrize("target", [0.40, 0.45])
def test_pack_1000_grains_to_target(target):
    p = pack(target, n_particles=1000, tolerance=0.005, seed=0, device="cpu")
    assert p.porosity == pytest.approx(target, abs=0.005)
    assert p.parameters["max_overlap"] < 0.03


def test_unpackable_count_is_refused_before_any_dem_step(monkeypatch):
    """Issue 41 item 12: a bed too shallow for its measurement region is refused up front (it had run
    ~70 s of DEM first), naming particles.count and the count it needs; the estimate matches a
    deposited bed (200 grains: 1.27 d_max estimated, 1.3 d_max deposited)."""
    from warp_lbmdem import deposition
    from warp_lbmdem.errors import SceneError
    from warp_lbmdem.deposition import SizeDistribution, bed_depth_estimate, min_packable_count
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import scene_packing

    d = SizeDistribution.wentworth_coarse_sand()
    shape = dict(aspect=3.0, floor_margin=1.0, top_margin=1.5)
    assert bed_depth_estimate(200, d, 0.4, **shape)[2] == pytest.approx(1.3, abs=0.1)
    need = min_packable_count(d, 0.4, 2.0, **shape)
    assert bed_depth_estimate(need, d, 0.4, **shape)[2] >= 2.0 > bed_depth_estimate(need - 1, d, 0.4, **shape)[2]
    monkeypatch.setattr(deposition, "pack", lambda *a, **k: pytest.fail("a deposition was started"))
    with pytest.raises(SceneError, match=rf"particles.count = 200 .* set particles.count ≥ {need}"):
        scene_packing(load_scene("default", overrides=["particles.count=200", "particles.seed=0"]))


@pytest.mark.slow
def test_quick_bed_from_its_known_deposition_parameter_is_the_searched_bed():
    """cases_moving.quick_bed starts from the deposition parameter the porosity search found for its seed:
    the same bed, bit for bit, as the whole search (which takes 3-6 depositions)."""
    from warp_lbmdem.validation.cases_moving import QUICK_BED_DEPOSITION_S, quick_bed

    searched = quick_bed(2, calibrate=True)
    assert searched.parameters["deposition_s"] == QUICK_BED_DEPOSITION_S[2]
    assert np.array_equal(quick_bed(2).positions, searched.positions)
