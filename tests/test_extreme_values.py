"""Extreme but finite inputs (issue 41, item 9): exit 2 with a message naming the key, never an
overflow (exit 1) or an "instability" (exit 3), and never a silently wrong result.

* the unit conversion's derived numbers (warp_lbmdem.units.check_conversion) are checked in decades
  before any lattice is sized from them;
* a drive too weak for the arithmetic to resolve (warp_lbmdem.units.check_lattice_drive) is refused;
* packing files with zero radii or grossly overlapping grains are refused on load
  (warp_lbmdem.packing.load_packing_file).
"""

import warnings

import numpy as np
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.scene import load_scene
from warp_lbmdem.units import CONVERSION_RANGE, MIN_LATTICE_DRIVE, check_conversion, check_lattice_drive

A = 1e-3
R = 0.45e-3


def bed(tmp_path, name="bed.npz", scale=1.0, radii=None, positions=None):
    i, j, k = np.meshgrid(np.arange(4), np.arange(4), np.arange(6), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3) * scale
    r = np.full(len(x), R * scale) if radii is None else radii
    path = tmp_path / name
    np.savez(path, positions=x if positions is None else positions, radii=r)
    return path


def plan_cli(capsys, *args):
    rc = main(["run", "--plan", "--device", "cpu", "--quiet", *args])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.err


# ----------------------------------------------------------------------------- the unit conversion
@pytest.mark.parametrize("key, value, factor", [
    ("fluid.kinematic_viscosity_m2_s", 1e-300, "time step"),
    ("fluid.kinematic_viscosity_m2_s", 1e300, "time step"),
    ("fluid.density_kg_m3", 1e-300, "pressure scale"),
    ("fluid.density_kg_m3", 1e300, "pressure scale"),
])
def test_extreme_fluid_values_exit_2_naming_the_key(capsys, key, value, factor):
    rc, err = plan_cli(capsys, "--set", f"{key}={value}")
    assert rc == 2, err
    assert f"{key} = {value:.4g}" in err and factor in err
    assert "allowed here:" in err and f"{key} in [" in err


def test_extreme_viscosity_refused_before_anything_is_built(monkeypatch):
    import warp_lbmdem.deposition as p
    import warp_lbmdem.simulation as s

    monkeypatch.setattr(p, "pack", lambda *a, **k: pytest.fail("packed"))
    with pytest.raises(SceneError, match="fluid.kinematic_viscosity_m2_s = 1e-300"):
        s.Simulation(load_scene("default", ["fluid.kinematic_viscosity_m2_s=1e-300"]), device="cpu")


def test_the_key_named_has_the_allowed_range_that_works():
    """The range the message gives for the key that drives the factor does pass the check."""
    with pytest.raises(SceneError) as e:
        check_conversion(1e-4, nu=1e-300, tau=0.8, rho=1e3, length_key="d50", cells_per_diameter=8)
    lo, hi = (float(v) for v in str(e.value).split("fluid.kinematic_viscosity_m2_s in [")[1].split("]")[0].split(","))
    for nu in (lo * 1.01, hi / 1.01, 1e-6):
        check_conversion(1e-4, nu=nu, tau=0.8, rho=1e3)
    with pytest.raises(SceneError):
        check_conversion(1e-4, nu=lo / 1.1, tau=0.8, rho=1e3)
    assert CONVERSION_RANGE[0] < 1e-100 and CONVERSION_RANGE[1] > 1e100


@pytest.mark.parametrize("scene, sets, key", [
    ("sphere_array_sc", ["particles.radius_m=1e-300"], "particles.radius_m"),
    ("settling_sphere", ["particles.radius_m=1e-100", "domain.size_m=[1e-99, 1e-99, 1e-99]",
                         "particles.release_position_m=[5e-100, 5e-100, 5e-100]"], "particles.radius_m"),
    ("poiseuille", ["domain.size_m=[1e-300, 1e-300, 1e-300]"], "domain.size_m"),
    ("default", ["particles.size_min_m=1e-300", "particles.size_max_m=2e-300"], "particles.size_min_m"),
])
def test_extreme_lengths_exit_2_naming_the_key(capsys, scene, sets, key):
    args = [scene]
    for s in sets:
        args += ["--set", s]
    rc, err = plan_cli(capsys, *args)
    assert rc == 2, err
    assert key in err and "Δx" in err and "allowed here:" in err


def test_packing_file_of_tiny_grains_exits_2(tmp_path, capsys):
    # grains of 4.5e-64 m: the file is read, the unit conversion refuses them (Δt²/Δx out of range)
    path = bed(tmp_path, scale=1e-60)
    rc, err = plan_cli(capsys, "--set", "particles.source='file'", "--set", f"particles.file='{path}'",
                       "--single")
    assert rc == 2, err
    assert "bed.npz" in err and "radii (d50)" in err and "Δx" in err and "allowed here:" in err
    # grains of 4.5e-294 m: beyond what the file's checks compute with (r³ underflows)
    path = bed(tmp_path, name="tiny.npz", scale=1e-290)
    rc, err = plan_cli(capsys, "--set", "particles.source='file'", "--set", f"particles.file='{path}'",
                       "--single")
    assert rc == 2, err
    assert "tiny.npz" in err and "'radii' must lie in [1e-100, 1e+100] m" in err


# ----------------------------------------------------------------------------- a drive below the precision
def test_tiny_gradient_on_a_bed_is_refused(tmp_path):
    from warp_lbmdem.simulation import Simulation

    path = bed(tmp_path)
    sc = load_scene("default", ["particles.source='file'", f"particles.file='{path}'", "run.resolutions=[6,8]",
                                "domain.cells_per_diameter=6", "flow.hydraulic_gradient=1e-300"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SceneError) as e:
            Simulation(sc, device="cpu")
    msg = str(e.value)
    assert "flow.hydraulic_gradient = 1e-300" in msg and "density difference" in msg
    assert "fluid.precision = 'fp32'" in msg and "flow.hydraulic_gradient ≥" in msg
    need = float(msg.split("flow.hydraulic_gradient ≥ ")[1].split(" ")[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Simulation(sc.with_overrides({"flow.hydraulic_gradient": need * 1.01}), device="cpu")


@pytest.mark.parametrize("scene, sets", [
    ("sphere_array_sc", ["domain.cells_per_diameter=8"]),
    ("poiseuille", []),
])
def test_tiny_gradient_with_a_body_force_is_refused(scene, sets):
    from warp_lbmdem.simulation import Simulation

    with pytest.raises(SceneError, match=r"flow.hydraulic_gradient = 1e-300 drives the lattice with a body force"):
        Simulation(load_scene(scene, sets + ["flow.hydraulic_gradient=1e-300"]), device="cpu")
    # fp16 storage resolves less: a gradient fp32 runs is refused there
    with pytest.raises(SceneError, match="fluid.precision = 'fp16'"):
        Simulation(load_scene(scene, sets + ["flow.hydraulic_gradient=1e-14", "fluid.precision='fp16'"]),
                   device="cpu")
    Simulation(load_scene(scene, sets + ["flow.hydraulic_gradient=1e-14"]), device="cpu")


def test_drive_floors():
    for prec, (drho, force) in MIN_LATTICE_DRIVE.items():
        check_lattice_drive(drho, prec, "flow.hydraulic_gradient", 0.1)
        check_lattice_drive(force, prec, "flow.hydraulic_gradient", 0.1, body_force=True)
        with pytest.raises(SceneError, match="flow.hydraulic_gradient ≥ 0.2"):
            check_lattice_drive(drho / 2, prec, "flow.hydraulic_gradient", 0.1)


# ----------------------------------------------------------------------------- packing files
def run_file(tmp_path, capsys, path):
    rc = main(["run", "default", "--quiet", "--device", "cpu", "--single", "--set", "particles.source='file'",
               "--set", f"particles.file='{path}'", "--set", "domain.cells_per_diameter=4", "--set",
               "run.max_steps=20", "--set", "run.min_steps=0", "--set", "run.output_frames=0",
               "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def test_zero_radius_in_a_packing_file_exits_2(tmp_path, capsys):
    r = np.full(96, R)
    r[7] = 0.0
    rc, err = run_file(tmp_path, capsys, bed(tmp_path, radii=r))
    assert rc == 2, err
    assert "bed.npz" in err and "'radii' must be > 0" in err and "grain 7" in err


def test_massively_overlapping_grains_in_a_packing_file_exit_2(tmp_path, capsys):
    i, j, k = np.meshgrid(np.arange(4), np.arange(4), np.arange(6), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3) * 0.3  # pitch 0.3 mm, r 0.45
    rc, err = run_file(tmp_path, capsys, bed(tmp_path, positions=x))
    assert rc == 2, err
    assert "bed.npz" in err and "overlap" in err and "50 % of the smaller radius" in err


def test_slightly_overlapping_grains_still_run(tmp_path, capsys):
    """Touching grains (a DEM packing's overlaps, here 10 % of a radius) are not refused."""
    i, j, k = np.meshgrid(np.arange(4), np.arange(4), np.arange(6), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3) * 0.85  # pitch 0.85 mm
    rc, err = run_file(tmp_path, capsys, bed(tmp_path, positions=x))
    assert rc == 0, err
