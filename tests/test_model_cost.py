"""Model only what a scene requires (issue 7, item 5): the frozen-bed path against the full
coupled loop on the same bed, equal settings (warp_lbmdem.studies.model_cost.frozen_vs_coupled).

The bed is the 300-grain deposit of cases_moving.quick_bed() (n = 0.40, periodic sides) with
gravity on and i = 0.1 upward (≪ i_c ≈ 1), so the grains stay put under their submerged weight.
The coupled run's k is the mean of its last 8 checks (the grains' contact vibration makes one
snapshot of V_d noisy: ±5 %).  The longer runs of docs/accuracy.md give −1.6 % (8000 steps).
"""

import math
import warnings

import pytest

from warp_lbmdem.validation.cases_moving import quick_bed
from warp_lbmdem.studies.model_cost import format_report, frozen_vs_coupled


def _compare(**kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return frozen_vs_coupled(packing=quick_bed(), convergence_tol=1e-9, extra=["run.average_checks=8"], **kw)


@pytest.fixture(scope="module")
def result():
    # the default run's: 4 cells per d50 (the flow settles in (4/6)^2 as many steps), 1,200 steps:
    # the coupled k -2.8 % from the frozen one
    return _compare(cells_per_diameter=4, max_steps=1200, min_steps=1200)


@pytest.fixture(scope="module")
def result_6():
    # 6 cells per d50, 2,500 steps, k the mean of the last 8 checks: the coupled k +0.66 % from the frozen one
    # (4,000 steps and 20 checks: +0.24 %, twice the time)
    return _compare(cells_per_diameter=6, max_steps=2500, min_steps=2500)


def _skips_dem_and_revoxelisation(result, steps):
    f, c = result["frozen"], result["coupled"]
    print(format_report(result))
    assert f["counters"]["dem_steps"] == 0 and f["counters"]["voxelisations"] == 1
    assert c["counters"]["fluid_steps"] == steps
    # the coupled loop sub-cycles the DEM every fluid step
    assert c["dem_substeps"] >= 1
    assert c["counters"]["dem_steps"] == steps * c["dem_substeps"]
    assert c["counters"]["voxelisations"] >= 1
    assert c["max_grain_displacement_d50"] < 0.1  # the grains stayed put
    assert math.isfinite(f["k_m_s"]) and math.isfinite(c["k_m_s"]) and f["k_m_s"] > 0 and c["k_m_s"] > 0
    assert result["speedup"] > 1.0


def test_frozen_path_skips_dem_and_revoxelisation(result):
    _skips_dem_and_revoxelisation(result, 1200)


def test_frozen_and_coupled_k_agree(result):
    # moving bounce-back interiors (particles.interior = "bounce_back"): measured -2.8 % here, +1..+3 % at
    # 6 cells per d50, against +22.5 % with the equilibrium interiors, whose fluid mass diffused through the grains
    assert result["coupled"]["k_m_s"] == pytest.approx(result["frozen"]["k_m_s"], rel=0.05)


@pytest.mark.slow
def test_frozen_and_coupled_k_agree_at_6_cells(result_6):
    _skips_dem_and_revoxelisation(result_6, 2500)
    assert result_6["coupled"]["k_m_s"] == pytest.approx(result_6["frozen"]["k_m_s"], rel=0.05)


@pytest.mark.slow
def test_equilibrium_interiors_leak():
    """The older model, kept as an option, is measurably off on the same bed (why the default changed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = frozen_vs_coupled(packing=quick_bed(), max_steps=1500, min_steps=1500, convergence_tol=1e-9,
                              extra=["run.average_checks=5", "particles.interior=equilibrium"])
    assert r["k_relative_difference"] > 0.10
