"""Body- and face-centred sphere arrays (issue 46, item 2): particles.arrangement of scene.kind = "sphere_array"."""

import math

import numpy as np
import pytest

from warp_lbmdem.errors import SceneError
from warp_lbmdem.scene import ARRAY_SITES, ARRAY_TOUCHING, load_scene
from warp_lbmdem.simulation import Simulation
from warp_lbmdem.studies.tradeoff import drag_coefficient_from_k

QUICK = ["domain.cells_per_diameter=8", "run.max_steps=4000", "run.min_steps=400", "run.convergence_tol=1e-4",
         "fluid.tau=1.0", "run.output_frames=0"]


def _run(arrangement, phi, extra=(), *, device):
    sc = load_scene("sphere_array_sc", QUICK + [f"particles.arrangement={arrangement!r}",
                                                f"particles.solid_fraction={phi}"] + list(extra))
    sim = Simulation(sc, device=device)
    return sim, sim.run()


@pytest.mark.parametrize("arrangement", ["bcc", "fcc"])
def test_cubic_arrays_build_their_spheres_and_report_K(arrangement, device):
    """The cube holds 2 (bcc) or 4 (fcc) spheres at their sites, its edge gives the asked φ, and K is the
    drag per sphere: g L³ / (6π ν a k m), the same arithmetic as the simple cubic array's (m = 1)."""
    phi = 0.216
    sim, res = _run(arrangement, phi, device=device)
    m = len(ARRAY_SITES[arrangement])
    a = sim.scene.particles.radius_m
    L = sim.array_cell_m
    assert len(sim.grain_radii) == m
    assert m * 4.0 / 3.0 * math.pi * a**3 / L**3 == pytest.approx(phi, rel=1e-12)
    assert sim.shape[0] * sim.units.dx == pytest.approx(L, rel=1e-12)  # the lattice is one periodic cube
    arr = res.extra["array"]
    assert arr["arrangement"] == arrangement and arr["spheres_per_cell"] == m
    K = arr["drag_K"]
    g, nu = sim.scene.run.gravity_m_s2, sim.scene.fluid.kinematic_viscosity_m2_s
    assert K == pytest.approx(g * L**3 / (6.0 * math.pi * nu * a * res.k_m_s * m), rel=1e-12)
    # the lattice holds the spheres' volume (partially saturated cells: ε summed)
    assert float(np.sum(sim.solid_fraction)) / np.prod(sim.shape) == pytest.approx(phi, rel=0.02)
    # the drag of a dense array exceeds the dilute Stokes drag (K = 1) and stays finite
    assert 1.0 < K < 100.0 and res.converged


def test_simple_cubic_default_is_unchanged(device):
    """particles.arrangement = "sc" (the default) is the one-sphere cube, whose K follows Zick & Homsy."""
    sim, res = _run("sc", 0.216, device=device)
    assert len(sim.grain_radii) == 1 and res.extra["array"]["spheres_per_cell"] == 1
    assert res.extra["array"]["drag_K"] == pytest.approx(drag_coefficient_from_k(sim.scene, res.k_m_s), rel=1e-12)
    assert res.extra["array"]["drag_K"] == pytest.approx(7.442, rel=0.15)  # Zick & Homsy at 8 cells/d, PSM


def test_arrangement_limits_are_refused():
    for arrangement, touching in ARRAY_TOUCHING.items():
        load_scene("sphere_array_sc", [f"particles.arrangement={arrangement!r}", f"particles.solid_fraction={touching - 1e-4}"])
        with pytest.raises(SceneError, match=rf"particles.solid_fraction.*\(0, {touching:.4f}\]"):
            load_scene("sphere_array_sc", [f"particles.arrangement={arrangement!r}",
                                           f"particles.solid_fraction={touching + 1e-3}"])
    with pytest.raises(SceneError, match="particles.arrangement is used only by scene.kind = 'sphere_array'"):
        load_scene("default", ["particles.arrangement='bcc'"])


def test_sites_list_is_the_named_arrangement_bit_for_bit(device):
    """particles.arrangement = "sites" with the body-centred sites is the "bcc" array: the same lattice,
    spheres and k."""
    _, named = _run("bcc", 0.2, device=device)
    _, listed = _run("sites", 0.2, ["particles.sites=[[0.25, 0.25, 0.25], [0.75, 0.75, 0.75]]"], device=device)
    assert listed.k_m_s == named.k_m_s
    assert listed.extra["array"]["spheres_per_cell"] == 2 and listed.extra["array"]["arrangement"] == "sites"


def test_sites_touching_fraction_and_checks():
    from warp_lbmdem.scene import touching_fraction

    for name in ("sc", "bcc", "fcc"):
        assert touching_fraction(ARRAY_SITES[name]) == pytest.approx(ARRAY_TOUCHING[name], rel=1e-12)
    # a simple tetragonal pair (two spheres along z, half an edge apart): they touch at d = ½
    assert touching_fraction([[0.5, 0.5, 0.25], [0.5, 0.5, 0.75]]) == pytest.approx(2 * math.pi / 48)
    with pytest.raises(SceneError, match="above the touching spheres' 0.1309 of the 2 particles.sites"):
        load_scene("sphere_array_sc", ["particles.arrangement='sites'", "particles.solid_fraction=0.2",
                                       "particles.sites=[[0.5, 0.5, 0.25], [0.5, 0.5, 0.75]]"])
    with pytest.raises(SceneError, match="goes with particles.arrangement"):
        load_scene("sphere_array_sc", ["particles.sites=[[0.5, 0.5, 0.5]]"])
    with pytest.raises(SceneError, match="goes with particles.arrangement"):
        load_scene("sphere_array_sc", ["particles.arrangement='sites'"])
    with pytest.raises(SceneError, match=r"particles.sites must be each coordinate"):
        load_scene("sphere_array_sc", ["particles.arrangement='sites'", "particles.sites=[[0.5, 0.5, 1.5]]"])
    with pytest.raises(SceneError, match="list of \\[x, y, z\\] lists"):
        load_scene("sphere_array_sc", ["particles.arrangement='sites'", "particles.sites=[0.5, 0.5, 0.5]"])
    with pytest.raises(SceneError, match="used only by scene.kind = 'sphere_array'"):
        load_scene("default", ["particles.sites=[[0.5, 0.5, 0.5]]"])


# ----------------------------------------------------------------------------- the dilute references
def test_cubic_array_constants_are_the_lattices_madelung_constants():
    """α of 1/K = 1 − α φ^{1/3} + φ by Ewald summation: Hasimoto's 1.7601 for the simple cubic array (and
    ξ = α (4π/3)^{1/3} = 2.837297, the periodic box's finite-size constant), the body- and face-centred
    lattices' Wigner–Seitz Madelung constants 1.791859 and 1.791747, converged in the number of shells."""
    from warp_lbmdem.references import cubic_array_constant, dilute_array_drag

    sc = cubic_array_constant("sc")
    assert sc == pytest.approx(1.7601, abs=5e-5)
    assert sc * (4.0 * math.pi / 3.0) ** (1.0 / 3.0) == pytest.approx(2.837297, abs=2e-6)
    assert cubic_array_constant("bcc") == pytest.approx(1.791859, abs=2e-6)
    assert cubic_array_constant("fcc") == pytest.approx(1.791747, abs=2e-6)
    for arr in ("sc", "bcc", "fcc"):
        assert cubic_array_constant(arr, shells=5) == pytest.approx(cubic_array_constant(arr), abs=1e-10)
    # the simple cubic series against Zick & Homsy's K = 2.008 at φ = 0.027 (the O(φ²) terms left out: 0.2 %)
    assert dilute_array_drag(0.027, "sc") == pytest.approx(2.008, rel=3e-3)


@pytest.mark.slow  # a validation run; the arrays themselves are built and measured above
def test_dilute_bcc_array_against_the_lattice_sum(device):
    """The body-centred array at φ = 0.027 (two spheres of 8 cells/d in a 27³ cube, the interpolated
    boundary): K within 1 % of 1 / (1 − α φ^{1/3} + φ) (measured +0.18 %)."""
    from warp_lbmdem.references import dilute_array_drag

    sim, r = _run("bcc", 0.027, ["fluid.solid_boundary='interpolated'", "run.convergence_tol=1e-5",
                                 "run.max_steps=20000"], device=device)
    assert r.converged
    assert r.extra["array"]["drag_K"] == pytest.approx(dilute_array_drag(0.027, "bcc"), rel=0.01)
