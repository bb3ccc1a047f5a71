"""The default bed's measured convergence (warp_lbmdem/data/convergence_default_bed.json): made by the fit
script from the resolution studies in docs/accuracy/, its limit bracketed by the finest levels, its models
reproducing the measured levels."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_lbmdem.convergence_model import CONVERGENCE_DATA

ROOT = Path(__file__).resolve().parents[1]
STUDIES = [ROOT / "docs" / "accuracy" / "default_bed_resolution_cpu.jsonl",
           ROOT / "docs" / "accuracy" / "default_bed_resolution_h100.jsonl"]
# three packings of the default sand (seeds 0, 1, 2) at several levels: each model's packing-to-packing spread
SEEDS = ROOT / "docs" / "accuracy" / "default_bed_seeds.jsonl"
DATA = json.loads(CONVERGENCE_DATA.read_text())


def _levels(boundary):
    out = {}
    for f in STUDIES:
        for line in f.read_text().splitlines():
            r = json.loads(line)
            if r["boundary"] == boundary:
                out[int(r["cells_per_diameter"])] = r["k_m_s"]
    return out


def test_the_packaged_data_is_the_fit_scripts_output(tmp_path):
    lim = DATA["limit"]
    out = tmp_path / "conv.json"
    subprocess.run([sys.executable, str(ROOT / "tools" / "fit_convergence_model.py"), str(out), "--limit",
                    repr(lim["k_m_s"]), *(repr(x) for x in lim["range_m_s"]), lim["basis"], "--spread", str(SEEDS),
                    *map(str, STUDIES)],
                   check=True, capture_output=True)
    assert json.loads(out.read_text()) == DATA


def test_the_limit_is_bracketed_by_the_finest_levels():
    """The CLI approaches from below past 12 cells/d50, partially saturated cells from above: the limit and
    its range lie between the CLI's finest level and PSM's."""
    lo, hi = DATA["limit"]["range_m_s"]
    k = DATA["limit"]["k_m_s"]
    cli, psm, par = _levels("interpolated:cli"), _levels("psm"), _levels("interpolated:parabolic")
    assert max(cli) >= 64 and max(psm) >= 48 and max(par) >= 48
    assert lo < cli[max(cli)] < k <= psm[max(psm)] < hi
    assert lo < par[max(par)] < hi
    assert all(cli[a] < cli[b] for a, b in zip(sorted(n for n in cli if n >= 20), sorted(n for n in cli if n >= 20)[1:]))
    for m in DATA["models"].values():
        assert m["k_inf"] == k


@pytest.mark.parametrize("boundary,tol", [("interpolated:cli", 0.008), ("interpolated:parabolic", 0.008),
                                          ("interpolated:linear", 0.012), ("psm", 0.02), ("bounce_back", 0.035)])
def test_each_model_reproduces_its_measured_levels(boundary, tol):
    m = DATA["models"][boundary]
    n = np.array(m["levels"], dtype=float)
    k = np.array(m["k"])
    pred = m["k_inf"] + m["a"] * n ** -m["p"] + m.get("b", 0.0) * n ** -m.get("q", 1.0)
    use = n >= 8  # the coarsest level a run uses
    err = np.abs(pred[use] - k[use]) / m["k_inf"]
    assert err.max() <= tol, dict(zip(n[use].astype(int), np.round(err * 100, 2)))


def test_the_packing_spread_is_the_seeds_measured_scatter():
    """Each model's packing_spread: at every level measured on three packings, the sample standard deviation
    of k / k_ref − 1, k_ref each packing's parabolic k at its finest level (24 cells/d50)."""
    rows = [json.loads(line) for line in SEEDS.read_text().splitlines()]
    ref = {r["seed"]: r["k_m_s"] for r in rows if r["boundary"] == "interpolated:parabolic" and r["cells_per_diameter"] == 24}
    assert sorted(ref) == [0, 1, 2]
    for b in ("interpolated:cli", "interpolated:parabolic"):
        sp = DATA["models"][b]["packing_spread"]
        for n, sd in zip(sp["levels"], sp["sd_relative"]):
            e = [r["k_m_s"] / ref[r["seed"]] - 1 for r in rows if r["boundary"] == b and r["cells_per_diameter"] == n]
            assert sd == pytest.approx(float(np.std(e, ddof=1)), rel=1e-12)
    assert DATA["models"]["interpolated:parabolic"]["packing_spread"]["levels"] == [12, 16]
