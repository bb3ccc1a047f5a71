"""``lbmdem validate``: the command runs on CPU, its JSON lists every row, and it can fail.

The default suite runs three cheap quick cases through the command (``CHEAP``: the table, the JSON and the
verdict); every quick case but the ``heavy`` ones (``FAST``) and the whole ``--quick`` set are the
slow-marked tests (``pytest -m slow``).  The case functions have their own tests: the flows in
tests/test_lbm.py, the DEM cases in tests/test_dem.py, the coupling cases in tests/test_coupling.py,
``packing_porosity`` in tests/test_packing.py, the interpolated Zick & Homsy rows in tests/test_solid_links.py,
the dilute cubic arrays in tests/test_sphere_arrays.py, the settling sphere and fluidisation in
tests/test_coupled.py, the default bed's ladder in tests/test_ladder.py.
"""

import json
import os
import subprocess
import sys

import pytest

from warp_lbmdem import validation
from warp_lbmdem.cli import main

FAST = [c.name for c in validation.registry().values() if not c.heavy]
KEYS = ("name", "case", "quantity", "reference", "reference_source", "measured", "error", "tolerance", "passed",
        "wall_s", "device")


def _check_doc(doc, names):
    assert doc["device"] == "cpu"
    assert {r["case"] for r in doc["cases"]} == set(names)  # every case selected has its rows
    for r in doc["cases"]:
        for k in KEYS:
            assert k in r, (k, r)
        for k in ("reference", "measured", "error", "tolerance"):
            assert isinstance(r[k], float), (k, r)
        assert r["reference_source"]
        if r["error_kind"] == "lower_bound":  # one-sided: error = bound - measured
            assert r["error"] == pytest.approx(r["reference"] - r["measured"])
            assert r["passed"] is (r["error"] < r["tolerance"])
        else:
            assert r["passed"] is (abs(r["error"]) < r["tolerance"])
        assert r["device"] == "cpu"


def test_registry_has_the_issue_cases():
    reg = validation.registry()
    for name in ("poiseuille", "square_duct", "trt_tau_independence", "mass_conservation", "hertz_impact",
                 "restitution", "oblique_impact", "zick_homsy", "random_array_vdh", "dragged_sphere", "cubic_arrays_dilute",
                 "packing_porosity", "settling_sphere", "fluidization_onset"):
        assert name in reg
    assert len(FAST) >= 15


# the default run's cases: a fluid, a DEM and a coupling case (the others' functions have their own tests)
CHEAP = ["poiseuille", "restitution", "solid_fraction"]


@pytest.mark.parametrize("names", [CHEAP, pytest.param(FAST, marks=pytest.mark.slow)], ids=["cheap", "fast"])
def test_validate_quick_cpu_json(tmp_path, capsys, names):
    out = tmp_path / "v.json"
    rc = main(["validate", "--quick", "--device", "cpu", "--quiet", "--json", str(out), *names])
    table = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert rc == 0, table
    assert doc["all_passed"] and doc["quick"] and doc["n_failed"] == 0
    _check_doc(doc, names)
    for head in ("case", "reference (source)", "measured", "error", "tolerance", "pass", "wall s", "device"):
        assert head in table
    assert "FAIL" not in table


def test_validate_zero_tolerance_fails_subprocess(tmp_path):
    # the test hook (hidden --tolerance-scale; also $LBMDEM_VALIDATE_TOLERANCE_SCALE) multiplies every
    # tolerance: at 0 nothing can pass, and the real console command must exit non-zero
    out = tmp_path / "broken.json"
    cmd = [sys.executable, "-m", "warp_lbmdem.cli", "validate", "--quick", "--device", "cpu", "--quiet",
           "--tolerance-scale", "0", "--json", str(out), "poiseuille", "restitution"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "FAIL" in p.stdout
    doc = json.loads(out.read_text())
    assert not doc["all_passed"] and doc["n_failed"] == doc["n_rows"] == 5
    assert all(r["tolerance"] == 0.0 and not r["passed"] for r in doc["cases"])


def test_validate_env_hook_and_one_failing_row(tmp_path, monkeypatch, capsys):
    # only the environment hook, a single case: same verdict; a wrong reference also fails the row
    monkeypatch.setenv(validation.TOLERANCE_SCALE_ENV, "0")
    assert main(["validate", "--quick", "--device", "cpu", "--quiet", "oblique_impact"]) == 1
    monkeypatch.delenv(validation.TOLERANCE_SCALE_ENV)
    r = validation.row("x", "q", 1.05, 1.0, "made up", 0.01)
    assert not r.passed and r.error == pytest.approx(0.05)
    assert validation.row("x", "q", 1.005, 1.0, "made up", 0.01).passed
    capsys.readouterr()


def test_validate_bad_case_name_is_input_error(capsys):
    assert main(["validate", "no_such_case"]) == 2
    assert "no_such_case" in capsys.readouterr().err


def test_case_that_raises_is_a_failed_row(monkeypatch):
    @validation.case("_raises_for_test", "test", "raises")
    def _boom(quick, device, precision):
        from warp_lbmdem.validation.flows import ConvergenceError

        raise ConvergenceError("no steady state (test)")

    try:
        rows = validation.run_cases(["_raises_for_test"], device="cpu")
    finally:
        validation.CASES.pop("_raises_for_test")
    assert len(rows) == 1 and not rows[0].passed and "ConvergenceError" in rows[0].note


@pytest.mark.slow
def test_validate_whole_quick_set_cpu(tmp_path):
    out = tmp_path / "quick.json"
    rc = main(["validate", "--quick", "--device", "cpu", "--quiet", "--json", str(out)])
    doc = json.loads(out.read_text())
    failed = [r["name"] for r in doc["cases"] if not r["passed"]]
    assert rc == 0, failed
    _check_doc(doc, list(validation.registry()))


def test_one_sided_rows():
    """A lower-bound row (e.g. the fluidised bed's expansion) passes only above its bound; its
    JSON row holds floats like every other row, and the tolerance-scale hook leaves it alone."""
    up = validation.row("b", "expansion (d50)", 1.2, 0.5, "bound", 0.0, lower_bound=True)
    down = validation.row("b", "expansion (d50)", 0.4, 0.5, "bound", 0.0, lower_bound=True)
    at = validation.row("b", "expansion (d50)", 0.5, 0.5, "bound", 0.0, lower_bound=True)
    assert up.passed and not down.passed and not at.passed  # strict, like the two-sided rule
    assert up.error == pytest.approx(-0.7) and down.error == pytest.approx(0.1)
    d = up.to_dict()
    assert d["error_kind"] == "lower_bound" and all(isinstance(d[k], float) for k in
                                                   ("reference", "measured", "error", "tolerance"))
    assert "one-sided" in validation.format_table([up])
