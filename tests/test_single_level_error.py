"""Every single-level k carries its discretisation error: estimated from the default bed's measured
convergence (a frozen bed of spheres), measured against the exact flow (the duct), or plainly
"unknown" with the reason (arrays, images, moving grains)."""

import json
import math

import pytest

from warp_lbmdem.bench import lattice_bed
from warp_lbmdem.cli import main
from warp_lbmdem.convergence_model import discretisation_estimate_for
from warp_lbmdem.ladder import single_level_line
from warp_lbmdem.references import duct_k
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation


def test_duct_k_limits():
    # square duct: U = 0.0351443 G a² / μ (Shah & London 1978: f_D Re = 56.91, U = 2 G a² / (56.91 μ))
    assert duct_k(1e-3, 1e-3, nu=1e-6, g=1.0) == pytest.approx(0.0351443 * 1e-6 / 1e-6, rel=1e-5)
    # a wide slot tends to the plane channel's h² / 12, and the sides are interchangeable
    assert duct_k(1.0, 1e-4, nu=1.0, g=1.0) == pytest.approx(1e-8 / 12.0, rel=2e-3)
    assert duct_k(2e-3, 1e-3) == pytest.approx(duct_k(1e-3, 2e-3), rel=1e-12)
    assert duct_k(2e-3, 1e-3) < duct_k(1e6, 1e-3)


def test_poiseuille_run_reports_its_error_against_the_exact_duct(tmp_path, capsys):
    err = {}
    for n in (8, 16):
        out = tmp_path / f"p{n}"
        assert main(["run", "poiseuille", "--quiet", "--out", str(out), "--set", f"domain.cells_per_diameter={n}"]) == 0
        line = capsys.readouterr().out
        d = json.loads((out / "results.json").read_text())
        disc = d["extra"]["discretisation"]
        assert "exact flow" in disc["basis"] and "discretisation error of k =" in line, line
        assert d["extra"]["exact_k_m_s"] == pytest.approx(duct_k(1e-3, 1e-3), rel=1e-9)
        assert disc["relative"] == pytest.approx(d["k_m_s"] / d["extra"]["exact_k_m_s"] - 1.0, rel=1e-9)
        err[n] = disc["relative"]
    # TRT with Λ = 3/16 and half-way walls: second order in the duct (measured +1.41 % and +0.37 %)
    assert 0.0 < err[16] < err[8] < 0.03
    assert 3.0 < err[8] / err[16] < 5.0, err


@pytest.mark.parametrize("name, over, needle", [
    ("sphere_array_sc", [], "regular array"),
    ("image_sample", [], "voxel image"),
    ("default", ["particles.frozen=false"], "moving grains"),
    ("fluidization", [], "moving grains"),
])
def test_scenes_without_a_measured_model_say_unknown(name, over, needle):
    e = discretisation_estimate_for(load_scene(name, overrides=over))
    assert not math.isfinite(e["relative"]) and e["basis"].startswith("unknown") and needle in e["basis"], e


def test_a_frozen_bed_run_carries_the_bed_estimate():
    sc = load_scene("default", overrides=["domain.cells_per_diameter=6", "run.output_frames=0", "run.max_steps=300",
                                          "run.min_steps=100"])
    r = Simulation(sc, packing=lattice_bed(30)).run()
    d = r.extra["discretisation"]
    assert d["model"] == "interpolated:cli" and 0.05 < d["relative"] < 0.5, d  # +17.7 % at 6 cells/d measured
    line = single_level_line(r)
    assert "discretisation error of k ≈ +" in line and "grid-converged k ≈" in line
    assert f"{r.k_m_s / (1.0 + d['relative']):.4g}" in line
