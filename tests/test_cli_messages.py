"""Issue 41, minor items: what the command line prints when a run stops or is of a kind without k."""

from pathlib import Path

import pytest

from warp_lbmdem import run as run_mod
from warp_lbmdem.cli import main
from warp_lbmdem.errors import StabilityError
from warp_lbmdem.simulation import Results


def _fake_run(results=None, exc=None):
    def fake(scene, out, **kw):
        if exc is not None:
            raise exc
        return results, Path(out)

    return fake


def test_settling_sphere_prints_its_terminal_velocity_not_a_porosity(tmp_path, capsys, monkeypatch):
    r = Results(scene="settling_sphere", kind="settling_sphere", device="cpu", reynolds=0.5,
                extra={"terminal_velocity_m_s": 0.0123, "reference_velocity_m_s": 0.0131})
    monkeypatch.setattr(run_mod, "run_scene", _fake_run(r))
    assert main(["run", "settling_sphere", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "terminal velocity = 0.0123 m/s" in out and "drag law = 0.0131 m/s" in out
    assert "nan" not in out and "experiment" not in out
    # a scene that reproduces a measured experiment prints the comparison with it first
    r.extra["experiment"] = {"experiment": "ten_cate_2002_E4", "max_velocity_m_s": 0.1238,
                             "experiment_max_velocity_m_s": 0.1232, "max_velocity_error": 0.0053,
                             "history_mean_error": -0.0155, "history_largest_difference": 0.041, "window_s": [0.15, 1.05]}
    assert main(["run", "settling_sphere", "--out", str(tmp_path / "r2"), "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("largest settling speed = 0.1238 m/s   experiment = 0.1232 m/s (+0.5%)")
    assert "mean -1.6%, largest difference 4.1%   (ten_cate_2002_E4)" in out[0]
    assert out[1].startswith("terminal velocity = 0.0123 m/s")
    # a comparison without history keys (an experiment with its largest speed only): no history in the line
    r.extra["experiment"] = {"experiment": "ten_cate_2002_E2", "max_velocity_m_s": 0.0585,
                             "experiment_max_velocity_m_s": 0.05718, "max_velocity_error": 0.0235}
    assert main(["run", "settling_sphere", "--out", str(tmp_path / "r3"), "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "largest settling speed = 0.0585 m/s   experiment = 0.05718 m/s (+2.4%)   (ten_cate_2002_E2)"


@pytest.mark.parametrize("error, keys", [
    (StabilityError("fluid blew up at step 40: non-finite", step=40, cell=(1, 2, 3)),
     ("flow.hydraulic_gradient", "fluid.tau", "domain.cells_per_diameter")),
    (StabilityError("grain 3 has a non-finite position or velocity at fluid step 5", step=5, particle=3),
     ("particles.stiffness_scale", "run.dem_substeps")),
    (StabilityError("the DEM needs 20000 sub-steps per fluid step"), ("run.dem_substeps_max",)),
])
def test_instability_names_the_keys_to_change(tmp_path, capsys, monkeypatch, error, keys):
    monkeypatch.setattr(run_mod, "run_scene", _fake_run(exc=error))
    assert main(["run", "poiseuille", "--out", str(tmp_path / "r"), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "to make it stable" in err
    for k in keys:
        assert k in err, err


def test_interrupt_says_how_to_continue_on_its_own_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(run_mod, "run_scene", _fake_run(exc=KeyboardInterrupt()))
    assert main(["run", "poiseuille", "--out", str(tmp_path / "r"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("\nlbmdem: interrupted") and "--resume" in err


def test_an_unexpected_error_is_one_line_without_a_traceback(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(run_mod, "run_scene", _fake_run(exc=ZeroDivisionError("float division by zero")))
    assert main(["run", "poiseuille", "--out", str(tmp_path / "r"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "internal error: ZeroDivisionError" in err and "--debug" in err and "Traceback" not in err
    with pytest.raises(ZeroDivisionError):
        main(["--debug", "run", "poiseuille", "--out", str(tmp_path / "r2"), "--quiet"])


def test_unavailable_device_is_exit_2_listing_the_devices(tmp_path, capsys):
    assert main(["run", "poiseuille", "--device", "tpu:7", "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--device 'tpu:7' is not available here" in err and "devices: cpu" in err
    assert not (tmp_path / "r").exists()


def test_no_cuda_driver_warning_on_a_cpu_run():
    """Warp's native start-up warning about a missing CUDA driver is dropped unless a CUDA device was
    asked for (a fresh process: Warp prints it once, at initialisation)."""
    import subprocess
    import sys

    code = "import sys; from warp_lbmdem.cli import main; sys.exit(main(['info']))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "CUDA driver" not in r.stderr and "device cpu" in r.stdout


def test_a_predicted_mach_number_too_high_says_to_lower_tau(tmp_path, capsys):
    """Ten Cate's sphere at 4 cells/d and τ 0.53: the lattice velocity grows with τ − ½ at a fixed Δx, so
    the message names the τ that fits (not "raise tau"), and the run stops before anything is allocated."""
    rc = main(["run", "settling_sphere", "--set", "domain.cells_per_diameter=4", "--out", str(tmp_path / "r"),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "lower fluid.tau to at most 0.52" in err and "raise tau" not in err
    assert "lower fluid.tau (as the message says) or raise domain.cells_per_diameter" in err
