"""lbmdem tradeoff and lbmdem stability: tiny sweeps, references, classification on a small grid."""

import csv
import json
import math

import numpy as np
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.scene import load_scene
from warp_lbmdem.studies.tradeoff import (
    drag_coefficient_from_k,
    duct_mean_velocity_factor,
    parse_sweeps,
    reference_k,
    run_tradeoff,
    settings_grid,
    zick_homsy_K,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _rows(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------------------- tradeoff
def test_sweep_parsing_and_grid():
    sw = parse_sweeps(["domain.cells_per_diameter=6,8,12", "fluid.collision=trt,bgk"])
    assert sw == [("domain.cells_per_diameter", [6, 8, 12]), ("fluid.collision", ["trt", "bgk"])]
    assert len(settings_grid(sw)) == 6
    oat = settings_grid(sw, one_at_a_time=True)
    assert oat[0] == {"domain.cells_per_diameter": 6, "fluid.collision": "trt"}
    assert len(oat) == 1 + 2 + 1
    with pytest.raises(SceneError, match="unknown scene key"):
        parse_sweeps(["fluid.nonsense=1,2"])
    with pytest.raises(SceneError, match="KEY=V1"):
        parse_sweeps(["fluid.tau"])


def test_tradeoff_cli_tiny_sweep(tmp_path):
    """The command on a tiny sweep: one CSV row per setting, a PNG, errors against Zick & Homsy."""
    out = tmp_path / "tr"
    rc = main(["tradeoff", "sphere_array_sc", "--sweep", "domain.cells_per_diameter=6,8", "--sweep",
               "fluid.collision=trt,bgk", "--out", str(out), "--quiet"])
    assert rc == 0
    rows = _rows(out / "tradeoff.csv")
    assert len(rows) == 4
    assert {(r["domain.cells_per_diameter"], r["fluid.collision"]) for r in rows} == \
        {("6", "trt"), ("6", "bgk"), ("8", "trt"), ("8", "bgk")}
    for r in rows:
        assert r["status"] == "ok"
        assert "Zick & Homsy" in r["reference"]
        assert math.isfinite(float(r["error_rel"])) and abs(float(r["error_rel"])) < 0.3
        assert float(r["wall_time_s"]) > 0
        assert r["device"] == "cpu"
    # the drag coefficient column is Zick & Homsy's K; the reference row of the table is 7.442
    assert all(5.0 < float(r["K_drag"]) < 9.0 for r in rows)
    assert (out / "tradeoff.png").read_bytes()[:8] == PNG_MAGIC
    assert json.loads((out / "tradeoff.json").read_text())["rows"][0]["k_m_s"] > 0


def test_sphere_array_K_from_k_matches_flows():
    """K = g L³ / (6π ν a k) from the scene run agrees with warp_lbmdem.validation.flows.sc_array_psm on the same lattice."""
    from warp_lbmdem.validation import flows
    from warp_lbmdem.simulation import Simulation

    sc = load_scene("sphere_array_sc", overrides={"domain.cells_per_diameter": 8})
    res = Simulation(sc, device="cpu").run()
    K = drag_coefficient_from_k(sc, res.k_m_s)
    f = flows.sc_array_psm(cells_per_diameter=8, solid_fraction=sc.particles.solid_fraction, tau=sc.fluid.tau,
                           device="cpu")
    assert res.extra["lattice_shape"] == [f["cells"]] * 3
    assert K == pytest.approx(f["K"], rel=2e-3)
    k_ref, desc = reference_k(sc)
    assert drag_coefficient_from_k(sc, k_ref) == pytest.approx(7.442, rel=1e-9)
    assert "Zick & Homsy" in desc


def test_zick_homsy_table_and_duct_reference():
    assert zick_homsy_K(0.216) == pytest.approx(7.442)
    assert 7.442 < zick_homsy_K(0.25) < 15.4
    with pytest.raises(SceneError):
        zick_homsy_K(0.01)
    # square duct: U = 0.03514 G a² / μ (the poiseuille scene's comment)
    assert duct_mean_velocity_factor(1.0, 1.0) == pytest.approx(0.035144, rel=1e-4)
    # a very wide duct tends to the plane channel, h² / 12
    assert duct_mean_velocity_factor(1.0, 200.0) == pytest.approx(1.0 / 12.0, rel=5e-3)


def test_tradeoff_poiseuille_against_analytic():
    sc = load_scene("poiseuille")
    res = run_tradeoff(sc, parse_sweeps(["domain.cells_per_diameter=8,16"]), device="cpu")
    rows = res["rows"]
    assert "analytic" in res["reference"]
    assert abs(rows[1]["error_rel"]) < abs(rows[0]["error_rel"]) < 0.03


def _lattice_packing(path):
    """A small regular bed (simple cubic, 3 × 3 × 4 grains of 0.8 mm at 1 mm spacing), saved as a packing file."""
    from warp_lbmdem.packing import Packing

    g = (np.arange(3) + 0.5) * 1e-3
    z = (np.arange(4) + 0.5) * 1e-3
    X, Y, Z = np.meshgrid(g, g, z, indexing="ij")
    pos = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    r = np.full(len(pos), 0.4e-3)
    vol = 3e-3 * 3e-3 * 4e-3
    pk = Packing(positions=pos, radii=r, box_lo=np.zeros(3), box_hi=np.array([3e-3, 3e-3, 5e-3]),
                 periodic=(True, True, False), porosity=1.0 - float(np.sum(4.0 / 3.0 * np.pi * r**3)) / vol,
                 porosity_uncertainty=0.0, region_lo=np.array([0.0, 0.0, 0.5e-3]),
                 region_hi=np.array([3e-3, 3e-3, 3.5e-3]))
    pk.save(path)
    return path


def test_tradeoff_bed_uses_finest_run(tmp_path):
    """Without an analytic reference the finest run of the sweep is the reference, and says so."""
    f = _lattice_packing(tmp_path / "bed.npz")
    res = run_tradeoff("default", parse_sweeps(["domain.cells_per_diameter=4,6", "fluid.precision=fp16,fp32"]),
                       device="cpu", overrides={"particles.source": "file", "particles.file": str(f),
                                                "run.max_steps": 400, "run.min_steps": 200,
                                                "domain.buffer_cells": 2})
    rows = res["rows"]
    assert len(rows) == 4
    ref = [r for r in rows if r["is_reference"]]
    assert len(ref) == 1 and ref[0]["domain.cells_per_diameter"] == 6 and ref[0]["fluid.precision"] == "fp32"
    assert ref[0]["error_rel"] == 0.0
    assert res["reference"].startswith("finest run of the sweep (cpd=6 fp32")
    assert all(math.isfinite(r["error_rel"]) for r in rows)


# ---------------------------------------------------------------------------- stability
@pytest.fixture(scope="module")
def small_map():
    from warp_lbmdem.studies.stability import stability_map

    return stability_map(taus=(0.5001, 1.0, 5.0), machs=(0.01, 0.3), collisions=("bgk", "trt"), max_steps=3000,
                         device="cpu")


def test_stability_classes_on_a_small_grid(small_map):
    look = {(r["collision"], r["mach"], r["tau"]): r for r in small_map["rows"]}
    assert look[("trt", 0.01, 1.0)]["class"] == "accurate"
    assert look[("trt", 0.3, 0.5001)]["class"] == "unstable"      # StabilityError, not a NaN
    assert look[("bgk", 0.01, 5.0)]["class"] == "inaccurate"      # BGK's τ-dependent walls: K far off
    assert look[("bgk", 0.01, 5.0)]["error"] > 1.0
    assert look[("bgk", 0.01, 0.5001)]["class"] == "not converged"  # ConvergenceError within 3000 steps
    assert set(small_map["counts"]) == {"accurate", "inaccurate", "unstable", "not converged"}
    assert sum(small_map["counts"].values()) == 12
    for r in small_map["rows"]:
        # nothing ends as a silent NaN or an unflagged wrong answer
        if r["class"] in ("accurate", "inaccurate"):
            assert math.isfinite(r["K"]) and math.isfinite(r["error"])
            assert (abs(r["error"]) <= 0.02) == (r["class"] == "accurate")
        else:
            assert r["message"]


def test_stability_cli_writes_csv_and_heatmap(tmp_path):
    out = tmp_path / "st"
    rc = main(["stability", "--taus", "0.8,5", "--machs", "0.01", "--collisions", "trt,bgk", "--out", str(out),
               "--quiet"])
    assert rc == 0
    rows = _rows(out / "stability.csv")
    assert len(rows) == 4
    assert {r["class"] for r in rows} == {"accurate", "inaccurate"}
    assert (out / "stability.png").read_bytes()[:8] == PNG_MAGIC


def test_settling_tradeoff_against_the_experiment():
    """A settling sweep whose runs all reproduce ten Cate's E4 measures the largest speed against the
    measured u_max (not the drag law), and keeps the history's errors per row."""
    res = run_tradeoff("settling_sphere", parse_sweeps(["fluid.tau=0.53"]), device="cpu",
                       overrides={"domain.cells_per_diameter": 6, "run.max_steps": 1500})
    r = res["rows"][0]
    assert res["reference"].startswith("largest settling speed: measured u_max (ten_cate_2002_E4)")
    assert r["k_m_s"] == r["settling_max_m_s"] and r["reference_k_m_s"] == 0.12224
    assert abs(r["error_rel"]) < 0.03 and abs(r["history_mean_error"]) < 0.05
