"""Permeability of a segmented 3-D image (issue 45): scene.kind = "image", warp_lbmdem.image.

Tiny images (≤ 22 x 22 x 44 voxels), CPU, seconds each.
"""

import json
import math
import warnings

import numpy as np
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.image import flood_fill, image_from_array, percolating_pores
from warp_lbmdem.scene import load_scene, scene_from_dict

G = 9.81
NU = 1e-6


def image_scene(voxel, **sections):
    data = {"scene": {"kind": "image"}, "image": {"voxel_size_m": voxel}, "fluid": {"tau": 1.0},
            "domain": {"buffer_cells": 2, "lateral": "periodic"},
            "run": {"max_steps": 30000, "min_steps": 1000, "convergence_tol": 1e-5, "check_interval": 200}}
    for sec, body in sections.items():
        data.setdefault(sec, {}).update(body)
    return scene_from_dict(data)


def run_image(scene, img, *, device):
    from warp_lbmdem.simulation import Simulation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulation(scene, device=device, image=img)
        return sim, sim.run()


def sc_array_image(d, L, reps):
    """A simple cubic array: a voxelised sphere of d voxels in a cube of L, repeated reps times along z."""
    c = np.arange(L) + 0.5 - L / 2
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    ball = x * x + y * y + z * z < (d / 2) ** 2
    return np.tile(ball, (reps, 1, 1)).astype(np.uint8), ball


def zick_homsy_K(phi):
    from warp_lbmdem.validation.cases_coupling import zick_homsy_table

    tab = zick_homsy_table()
    ph = sorted(tab)
    return float(np.interp(phi, ph, [tab[p] for p in ph]))


def periodic_body_force_K(ball, vox, tol, *, device):
    """K (m²) of the voxel solid ``ball`` (a cube) as a fully periodic cell driven by a body force along z,
    stepped by hand with the bare FluidSolver (no image route): the mean superficial velocity over the
    force, until it changes by less than ``tol`` (relative) per 200 steps."""
    from warp_lbmdem.lbm import FluidModel, FluidSolver

    g = 1e-6
    m = FluidModel(shape=ball.shape[::-1], tau=1.0, periodic=(True, True, True), body_force=(0.0, 0.0, g),
                   solid=ball, device=device)
    solver, a, b = FluidSolver(m), m.state(), m.state()
    prev = 0.0
    for _ in range(40):
        for k in range(200):
            solver.step(a, b, macro=(k == 199))
            a, b = b, a
        rho, u = a.rho_numpy(), a.velocity_numpy()[..., 2]
        U = float(np.mean(rho * u * ~ball)) / float(np.mean(rho))
        if abs(U - prev) < tol * abs(U):
            break
        prev = U
    return U * (1.0 / 6.0) / g * vox**2  # ν = (τ − ½)/3 = 1/6 at τ = 1


# ----------------------------------------------------------------------------- the flood fill
def test_flood_fill_and_percolation():
    pore = np.ones((6, 4, 4), dtype=bool)
    pore[3] = False  # a solid layer across the flow
    seed = np.zeros_like(pore)
    seed[0] = True
    reach = flood_fill(pore, seed)
    assert reach[:3].all() and not reach[3:].any()
    with pytest.raises(SceneError, match="does not percolate"):
        percolating_pores(~pore)
    pore[3, 0, 0] = True  # one hole: percolates; a closed pocket is not connected
    solid = ~pore
    solid[1, 2, 2] = False  # (a pore voxel joined to the rest: connected)
    conn, n = percolating_pores(solid)
    assert conn[3, 0, 0] and n == pytest.approx(pore.sum() / pore.size)
    # periodic lateral wrap-around joins a path that leaves through x = 0 and comes back at x = 3
    solid = np.ones((3, 1, 4), dtype=bool)
    solid[0, 0, 0] = solid[1, 0, 0] = solid[1, 0, 3] = solid[2, 0, 3] = False
    with pytest.raises(SceneError):
        percolating_pores(solid, periodic_lateral=False)
    assert percolating_pores(solid, periodic_lateral=True)[1] == pytest.approx(4 / 12)


# ----------------------------------------------------------------------------- the simple cubic array
@pytest.mark.parametrize("d, L, reps, tol", [(8, 11, 2, 0.15), (16, 22, 2, 0.06)])
def test_sc_array_image_against_zick_homsy(d, L, reps, tol, device):
    """A voxelised sphere array (two cubes along z), pressure-driven along z: porosity exact from the
    voxels, K within `tol` of Zick & Homsy at the nominal solid fraction φ = π d³/(6 L³) = 0.2014
    (measured: 8 voxels/d +9.3 %, 16 voxels/d −3.0 %; the staircase sphere's error)."""
    img, ball = sc_array_image(d, L, reps)
    vox = 1e-4 / d
    sim, r = run_image(image_scene(vox), img, device=device)
    assert r.converged
    assert r.porosity == 1.0 - ball.sum() / ball.size  # exact: voxels
    assert r.extra["connected_porosity"] == pytest.approx(r.porosity)
    phi = 4.0 / 3.0 * math.pi * (d / 2) ** 3 / L**3
    K_ref = (L * vox) ** 3 / (6.0 * math.pi * (d / 2 * vox) * zick_homsy_K(phi))
    assert math.isfinite(r.K_m2) and r.K_m2 > 0
    assert r.K_m2 == pytest.approx(K_ref, rel=tol)
    assert r.k_m_s == pytest.approx(r.K_m2 * G / NU)
    u = r.extra["superficial_velocity_m_s"]
    assert abs(u[0]) < 1e-3 * u[2] and abs(u[1]) < 1e-3 * u[2]


def test_sc_array_image_against_the_periodic_body_force_flow(device):
    """The image route's measurement (pressure faces, buffers, the plane pressures' fitted slope) against
    the same voxel sphere in a fully periodic cube driven by a body force (no faces, no planes: the
    staircase array's own K): within 6 % (measured −4.6 % for 2 cubes, −1.8 % for 6)."""
    d, L = 8, 11
    img, ball = sc_array_image(d, L, 2)
    vox = 1e-4 / d
    _, r = run_image(image_scene(vox), img, device=device)
    assert r.K_m2 == pytest.approx(periodic_body_force_K(ball, vox, 1e-6, device=device), rel=0.06)


# ----------------------------------------------------------------------------- a slot between plates
@pytest.mark.parametrize("axis", ["z", "x"])
def test_slot_image_against_poiseuille(axis, device):
    """Two solid plates (one voxel thick) normal to y, periodic in the third axis: K = h²/12 · h/H
    (superficial over the whole section), h = H − 2 (half-way walls); the flow along x runs on the
    turned image."""
    H, n_flow, n_other = 10, 16, 4
    img = np.zeros((n_flow if axis == "z" else n_other, H, n_flow if axis == "x" else n_other), dtype=np.uint8)
    img[:, 0, :] = 1
    img[:, -1, :] = 1
    vox = 1e-5
    sim, r = run_image(image_scene(vox, domain={"flow_axis": axis}), img, device=device)
    h = H - 2
    K = (h * vox) ** 2 / 12.0 * h / H
    assert r.K_m2 == pytest.approx(K, rel=0.01)
    assert r.extra["image"]["flow_axis"] == axis


# ----------------------------------------------------------------------------- the tensor
def test_layered_image_tensor(device):
    """Layers normal to z of two simple cubic arrays (sphere of 4 and of 7 voxels in cubes of 8, 16 voxels
    each): the tensor is diagonal and symmetric, k_xx = k_yy (the layers' symmetry), the smallest principal
    value along z, and the diagonal lies between the harmonic and arithmetic means of the layers' own k
    (k_zz is 0.94 × the harmonic mean, measured: the layers' interfaces add resistance; 10 % allowed)."""
    def cube(d, L=8):
        c = np.arange(L) + 0.5 - L / 2
        z, y, x = np.meshgrid(c, c, c, indexing="ij")
        return x * x + y * y + z * z < (d / 2) ** 2

    a, b = np.tile(cube(4), (2, 2, 2)), np.tile(cube(7), (2, 2, 2))
    k_a = run_image(image_scene(1e-5), np.tile(a, (2, 1, 1)).astype(np.uint8), device=device)[1].k_m_s
    k_b = run_image(image_scene(1e-5), np.tile(b, (2, 1, 1)).astype(np.uint8), device=device)[1].k_m_s
    harmonic, arithmetic = 2.0 / (1.0 / k_a + 1.0 / k_b), 0.5 * (k_a + k_b)
    _, r = run_image(image_scene(1e-5, image={"tensor": True}), np.concatenate([a, b]).astype(np.uint8), device=device)
    k = np.asarray(r.extra["k_tensor_m_s"])
    t = r.extra["tensor"]
    assert k.shape == (3, 3)
    diag = np.diag(k)
    assert np.all(np.abs(k - np.diag(diag)) < 1e-4 * diag.max())
    assert max(t["symmetry_error"].values()) < 1e-3
    assert diag[0] == pytest.approx(diag[1], rel=1e-3)
    assert np.all(diag >= 0.9 * harmonic) and np.all(diag <= arithmetic)
    assert diag[2] < diag[0]
    assert abs(t["principal_directions"][0][2]) == pytest.approx(1.0, abs=1e-3)  # the smallest: along z
    assert t["anisotropy_ratio"] == pytest.approx(diag[0] / diag[2], rel=1e-3)
    assert r.k_m_s == pytest.approx(diag[2])  # the run along domain.flow_axis = z is the result's k
    assert set(t["runs"]) == {"x", "y", "z"}


# ----------------------------------------------------------------------------- refusals (exit 2)
def test_non_percolating_image_is_refused(tmp_path, device):
    img = np.zeros((12, 6, 6), dtype=np.uint8)
    img[6] = 1
    np.save(tmp_path / "closed.npy", img)
    scene = tmp_path / "s.toml"
    scene.write_text('[scene]\nkind = "image"\n[image]\nfile = "closed.npy"\nvoxel_size_m = 1e-5\n')
    with pytest.raises(SceneError, match="does not percolate"):
        run_image(load_scene(scene), None, device=device)
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    # along x it percolates
    assert percolating_pores(image_from_array(img, 1e-5).oriented(0))[1] > 0


def test_raw_file_of_the_wrong_size_names_image_shape(tmp_path, capsys):
    np.zeros((4, 5, 6), dtype=np.uint16).tofile(tmp_path / "img.raw")
    scene = tmp_path / "s.toml"
    scene.write_text('[scene]\nkind = "image"\n[image]\nfile = "img.raw"\nshape = [4, 5, 7]\ndtype = "uint16"\n'
                     'voxel_size_m = 1e-5\n')
    with pytest.raises(SceneError, match="image.shape"):
        load_scene(scene)
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "image.shape = [4, 5, 7]" in capsys.readouterr().err
    assert load_scene(scene, ["image.shape=[4, 5, 6]"]).image.shape == (4, 5, 6)  # the right size loads


def test_image_validation_messages(tmp_path, device):
    with pytest.raises(SceneError, match="image.file.*no such file"):
        image_scene(1e-5, image={"file": str(tmp_path / "missing.npy")})
    with pytest.raises(SceneError, match="image.voxel_size_m is required"):
        scene_from_dict({"scene": {"kind": "image"}})
    with pytest.raises(SceneError, match="image.voxel_size_m must be > 0"):
        image_scene(-1.0)
    with pytest.raises(SceneError, match="image.tensor"):
        load_scene("default", ["image.tensor=true"])
    np.save(tmp_path / "flat.npy", np.zeros((4, 4), dtype=np.uint8))
    sc = image_scene(1e-5, image={"file": str(tmp_path / "flat.npy")})
    with pytest.raises(SceneError, match="3-D"):
        run_image(sc, None, device=device)
    with pytest.raises(SceneError, match="no pore voxel"):
        run_image(image_scene(1e-5), np.ones((6, 4, 4), dtype=np.uint8), device=device)


# ----------------------------------------------------------------------------- the command line
def test_lbmdem_run_on_an_image_scene_file(tmp_path):
    img = np.zeros((8, 6, 6), dtype=np.uint8)
    img[:, 2:4, 2:4] = 1  # a square rod along z (labels 1 and 2 solid)
    img[0, 0, 0] = 2
    np.savez(tmp_path / "img.npz", image=img)
    scene = tmp_path / "rod.toml"
    scene.write_text('[scene]\nkind = "image"\n[image]\nfile = "img.npz"\nvoxel_size_m = 1e-5\nsolid_labels = [1, 2]\n'
                     '[domain]\nbuffer_cells = 1\n[run]\nmax_steps = 400\nmin_steps = 200\noutput_frames = 1\n')
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["kind"] == "image" and res["k_m_s"] > 0
    assert "k_tensor_m_s" not in res["extra"]
    assert main(["run", str(scene), "--out", str(tmp_path / "t"), "--quiet", "--set", "image.tensor=true"]) == 0
    res = json.loads((tmp_path / "t" / "results.json").read_text())
    assert np.asarray(res["extra"]["k_tensor_m_s"]).shape == (3, 3)
    assert res["porosity"] == pytest.approx(1.0 - (img > 0).mean())
    assert res["extra"]["image"]["shape_zyx"] == [8, 6, 6]
    # the run folder's USD holds the pore space's surface: the rod's 4 long sides (2 × 8 faces each), its
    # two ends against the buffer layers (2 × 2 each), and the stray solid voxel's faces inside the
    # lattice (+x, +y, +z and −z against the buffer; the others lie on the lattice's outer faces)
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(out / "scene.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/PoreSurface"))
    assert mesh and len(mesh.GetFaceVertexCountsAttr().Get()) == 4 * 2 * 8 + 2 * 4 + 4


def test_packaged_image_sample_scene_plans():
    from warp_lbmdem.memory_plan import plan_memory

    sc = load_scene("image_sample")
    plan = plan_memory(sc, device_info=(24 * 2**30, "cpu", False))
    plan.check()
    assert plan.levels[0].shape == (32, 32, 40 + 2 * sc.domain.buffer_cells)
    xs = load_scene("image_sample", ["domain.flow_axis='x'"])
    assert plan_memory(xs, device_info=(24 * 2**30, "cpu", False)).levels[0].shape == (32, 40, 32 + 2 * 3)


@pytest.mark.parametrize("sets", [(), ("fluid.storage='fluid'",), ("domain.flow_axis='y'", "fluid.precision='fp64'")])
def test_image_memory_plan_matches_allocation(sets, device):
    from test_memory_plan import warp_bytes

    from warp_lbmdem.simulation import Simulation

    sc = load_scene("image_sample", list(sets))
    sim = Simulation(sc, device=device)
    lv = sim.memory_plan.levels[0]
    assert lv.shape == sim.shape
    assert lv.device_bytes == pytest.approx(warp_bytes(sim), rel=0.3), lv.parts


def test_duct_image_with_lateral_walls_against_the_series(device):
    """domain.lateral = "walls": a rectangular duct, b = 8 voxels between the lattice's x walls (half-way
    outside the image) and a = 16 between two solid plates of the image (y), against the series solution
    K = b²/12 (1 − 192 b/(π⁵ a) Σ_odd tanh(nπa/2b)/n⁵), superficial over the image's section."""
    b, a, n_flow = 8, 16, 12
    img = np.zeros((n_flow, a + 2, b), dtype=np.uint8)
    img[:, 0, :] = 1
    img[:, -1, :] = 1
    vox = 1e-5
    _, r = run_image(image_scene(vox, domain={"lateral": "walls"}), img, device=device)
    series = sum(math.tanh(n * math.pi * a / (2 * b)) / n**5 for n in range(1, 40, 2))
    K = b**2 / 12.0 * (1.0 - 192.0 * b / (math.pi**5 * a) * series) * a / (a + 2) * vox**2
    assert r.K_m2 == pytest.approx(K, rel=0.02)


# ----------------------------------------------------------------------------- a packing: grains and voxels
def _plane_k(sim, planes, fit):
    """k (lattice units, up to a constant) of ``sim``'s current field measured as Simulation.measure does,
    between ``planes``: two planes (a packed bed) or the slope fitted over every plane (an image)."""
    rho, vel = sim.fluid_state.rho_numpy(), sim.fluid_state.velocity_numpy()
    w = 1.0 - np.asarray(sim.solid_fraction)
    z_a, z_b = planes
    p = [float(np.sum(rho[z] * w[z]) / np.sum(w[z])) for z in range(z_a, z_b + 1)]
    drho = -np.polyfit(np.arange(z_a, z_b + 1.0), p, 1)[0] * (z_b - z_a) if fit else p[0] - p[-1]
    flux = (rho * vel[..., 2] * w)[z_a:z_b + 1].sum(axis=(1, 2)) / (rho.shape[1] * rho.shape[2])
    return float(np.mean(flux)) / float(np.mean(rho[z_a:z_b + 1])) / drho * (z_b - z_a)


@pytest.mark.parametrize("steady", [pytest.param(True, marks=pytest.mark.slow), False])
def test_voxelised_packing_image_against_the_grain_path(tmp_path, device, steady):
    """A packing run through the grain path (particles.source = "file", fluid.solid_boundary = "bounce_back",
    8 cells/d) and its solid nodes (sim.solid_links.solid, the bed without the z buffers) run as an image
    (voxel = the bed's Δx, same buffers, lateral periodic, τ, gradient): the same lattice, so the same
    steady field (measured: |Δρ| 4e-7, |Δu| 4e-4 of max u); k differs only by the measurement. The bed
    takes the pressure at two planes at the packing's region (19 and 38 of 58 here, 2 mm of the 6 mm
    bed), the image fits the slope over every plane from a sixth of the sample from each end (11 to 47):
    measured k_image / k_bed − 1 = −7.3 % (k_bed 0.0687, k_image 0.0636 m/s), of which the bed's two
    planes against a fit over the same span −9.8 % (a jittered simple cubic bed: the planes cut the
    grains at a phase) and the image's longer span +2.7 %. Each path's k is reproduced from the other
    path's field with its rule to 1e-3; the k's agree within 10 % (figures at run.convergence_tol 1e-5).
    Without ``steady`` (the default suite) both paths run the same 600 steps from rest: the same lattice gives
    the same transient field, and each k is still the other field measured with its rule."""
    from test_packing_file import A, full_arrays, lattice

    from warp_lbmdem.simulation import Simulation

    nx, ny, nz = 3, 3, 6
    x, r = lattice(nx, ny, nz)
    x = x + np.random.default_rng(0).uniform(-0.04 * A, 0.04 * A, x.shape)  # still 0.02 mm apart at least
    arrays = full_arrays(x, r, nx, ny, nz)
    arrays["region_hi"] = np.array([nx * A, ny * A, (nz - 2) * A])
    np.savez(tmp_path / "bed.npz", **arrays)
    run = ({"max_steps": 20000, "min_steps": 1000, "convergence_tol": 1e-4, "check_interval": 200} if steady else
           {"max_steps": 600, "min_steps": 600, "convergence_tol": 1e-3, "check_interval": 200})
    bed_sc = load_scene("default", ["scene.kind='permeability'", "particles.source='file'",
                                    f"particles.file='{tmp_path / 'bed.npz'}'", "fluid.solid_boundary='bounce_back'",
                                    "domain.cells_per_diameter=8", "domain.lateral='periodic'", "fluid.tau=1.0",
                                    "domain.buffer_cells=2"] + [f"run.{k}={v}" for k, v in run.items()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bed = Simulation(bed_sc, device=device)
        rb = bed.run()
    buf = bed_sc.domain.buffer_cells
    solid = bed.solid_links.solid
    assert not solid[:buf].any() and not solid[-buf:].any()  # the buffers are fluid
    f = bed_sc.fluid
    img_sc = image_scene(bed.units.dx, fluid={"kinematic_viscosity_m2_s": f.kinematic_viscosity_m2_s,
                                              "density_kg_m3": f.density_kg_m3},
                         flow={"hydraulic_gradient": bed_sc.flow.gradients[0]}, domain={"buffer_cells": buf}, run=run)
    img, ri = run_image(img_sc, solid[buf:-buf], device=device)
    assert (rb.converged and ri.converged) or not steady
    assert img.shape == bed.shape and (img.rho_low, img.rho_high) == (bed.rho_low, bed.rho_high)
    assert np.array_equal(np.asarray(img.solid_fraction) > 0.5, solid)  # the same lattice
    assert ri.extra["connected_porosity"] == pytest.approx(ri.porosity)
    assert ri.porosity == pytest.approx(rb.porosity, abs=0.005)  # voxels against the spheres' volume
    u_max = np.abs(bed.fluid_state.velocity_numpy()).max()
    assert np.abs(img.fluid_state.velocity_numpy() - bed.fluid_state.velocity_numpy()).max() < 2e-3 * u_max
    assert rb.extra["measurement_planes"] == [19, 38] and ri.extra["measurement_planes"] == [11, 47]
    # each k is the other field measured with its rule: the difference is the measurement's
    ratio = _plane_k(bed, img.planes, True) / _plane_k(bed, bed.planes, False)
    assert ri.k_m_s / rb.k_m_s == pytest.approx(ratio, rel=1e-3)
    assert ri.k_m_s / rb.k_m_s == pytest.approx(_plane_k(img, img.planes, True) / _plane_k(img, bed.planes, False),
                                                rel=1e-3)
    if steady:
        assert ri.k_m_s == pytest.approx(rb.k_m_s, rel=0.10)


# ----------------------------------------------------------------------------- TIFF input
def test_tiff_stack_and_folder_of_slices_read_like_the_npy(tmp_path, monkeypatch, device):
    """A multi-page TIFF and a folder of 2-D TIFF slices (natural name order: slice_2 before slice_10)
    give the same image and the same run as the .npy of the array; a folder with a slice of another
    shape, a folder read as another format, or a TIFF without tifffile is refused naming the file
    (tifffile comes with the test extra)."""
    import tifffile

    from warp_lbmdem import image as im

    rng = np.random.default_rng(3)
    img = (rng.random((12, 7, 5)) < 0.3).astype(np.uint16)  # [z, y, x]
    img[:, 3, 2] = 0  # a straight pore along z: it percolates
    np.save(tmp_path / "img.npy", img)
    tifffile.imwrite(tmp_path / "stack.tif", img)
    (tmp_path / "slices").mkdir()
    for z in range(img.shape[0]):
        tifffile.imwrite(tmp_path / "slices" / f"slice_{z}.tif", img[z])
    assert [f.name for f in im.tiff_slices(tmp_path / "slices")][:3] == ["slice_0.tif", "slice_1.tif", "slice_2.tif"]
    assert im.tiff_slices(tmp_path / "slices")[-1].name == "slice_11.tif"
    scenes = {}
    for name in ("img.npy", "stack.tif", "slices"):
        (tmp_path / f"{name}.toml").write_text(f'[scene]\nkind = "image"\n[image]\nfile = "{name}"\n'
                                               'voxel_size_m = 1e-5\n[run]\nmax_steps = 40\nmin_steps = 40\n')
        scenes[name] = load_scene(tmp_path / f"{name}.toml")
        p = scenes[name].image
        assert im.image_file_shape(p) == (12, 7, 5)
        assert np.array_equal(im.read_image_array(p.file, p.format, p.shape, p.dtype, p.byte_order, p.npz_key), img)
    (_, a), (_, b) = run_image(scenes["img.npy"], None, device=device), run_image(scenes["slices"], None, device=device)
    assert a.porosity == b.porosity and a.k_m_s == b.k_m_s
    tifffile.imwrite(tmp_path / "slices" / "slice_12.tif", np.zeros((7, 6), dtype=np.uint16))
    with pytest.raises(SceneError, match="slice_12.tif"):
        im.image_file_shape(load_scene(tmp_path / "slices.toml").image)
    with pytest.raises(SceneError, match="is a folder"):
        load_scene(tmp_path / "slices.toml", ["image.format=npy"])
    monkeypatch.setattr(im, "tifffile_available", lambda: False)
    with pytest.raises(SceneError, match="stack.tif.*tifffile"):
        im.image_file_shape(scenes["stack.tif"].image)


# ----------------------------------------------------------------------------- resampled lattices and the ladder
def _slot(H=10, n_flow=16, n_other=4, wall=1):
    img = np.zeros((n_flow, H, n_other), dtype=np.uint8)
    img[:, :wall, :] = 1
    img[:, H - wall:, :] = 1
    return img


def test_refined_slot_keeps_poiseuille(device):
    """A slot whose walls lie on voxel faces, refined to 2³ cells a voxel: the same slot, for which the
    half-way walls are exact, so K = h²/12 · h/H as at one cell a voxel; Δx, the buffers (the same
    length in metres) and the planes are the bookkeeping checked."""
    img = _slot(H=12, n_flow=48, wall=2)  # long enough that the planes leave the entrance flow out
    vox, h = 1e-5, 8
    sim, r = run_image(image_scene(vox, image={"cells_per_voxel": 2}), img, device=device)
    assert r.K_m2 == pytest.approx((h * vox) ** 2 / 12.0 * h / 12, rel=0.01)
    info = r.extra["image"]
    assert info["lattice_dx_m"] == pytest.approx(vox / 2)
    assert sim.shape == (8, 24, 96 + 2 * 2 * 2) and info["buffer_cells"] == 4
    assert sim.planes == (4 + 2 * 8, 4 + 2 * 40)  # twice the one-cell-a-voxel planes (2 + 8, 2 + 40)


def test_coarsened_slot_is_the_coarse_image(device):
    """2³ voxels a cell: the lattice, Δx and k are those of the image drawn at the coarse voxels."""
    vox = 1e-5
    _, fine = run_image(image_scene(vox, image={"voxels_per_cell": 2}), _slot(H=12, n_flow=48, wall=2), device=device)
    sim, coarse = run_image(image_scene(2 * vox), _slot(H=6, n_flow=24, wall=1), device=device)
    assert fine.extra["image"]["lattice_dx_m"] == pytest.approx(2 * vox)
    assert fine.k_m_s == pytest.approx(coarse.k_m_s, rel=1e-5)  # (the steady test stops them apart)
    assert fine.extra["image"]["lattice_porosity"] == pytest.approx(4 / 6)


def test_coarsened_image_crops_and_reports(device):
    img = _slot(H=12, n_flow=25, wall=2)  # 25 layers: one cropped at v = 2
    sim, r = run_image(image_scene(1e-5, image={"voxels_per_cell": 2}, run={"max_steps": 200, "min_steps": 100}),
                       img, device=device)
    assert r.extra["image"]["cropped_voxels_xyz"] == [0, 0, 1]
    assert sim.shape[2] == 12 + 2 * 2


def test_image_resampling_keys_are_checked():
    with pytest.raises(SceneError, match="refine or coarsen"):
        image_scene(1e-5, image={"cells_per_voxel": 2, "voxels_per_cell": 2})
    with pytest.raises(SceneError, match="image.cells_per_voxel resamples an image"):
        scene_from_dict({"image": {"cells_per_voxel": 2}})
    with pytest.raises(SceneError, match="cells-per-voxel values, each in 1..8"):
        image_scene(1e-5, run={"resolutions": [1, 16]})
    with pytest.raises(SceneError, match="image.tensor"):
        image_scene(1e-5, run={"resolutions": [1, 2]}, image={"tensor": True})


def test_image_ladder_extrapolates_the_voxel_geometry(tmp_path, device):
    """A simple cubic array of voxel spheres (d = 4 voxels) run at 1, 2 and 3 cells per voxel: the
    ladder's rows are cells per voxel, each finer level starts from the coarser one's flow, and the
    extrapolated k lies beyond the finest level on the side the levels move to."""
    from warp_lbmdem.ladder import run_ladder

    img, _ = sc_array_image(4, 6, 3)
    np.save(tmp_path / "sc.npy", img)
    sc = image_scene(1e-5, image={"file": str(tmp_path / "sc.npy")},
                     run={"resolutions": [1, 2, 3], "convergence_tol": 1e-3, "min_steps": 200, "check_interval": 100})
    res, _ = run_ladder(sc, tmp_path / "out", device=device, progress=False)
    lad = res.extra["ladder"]
    rows = lad["levels"]
    assert [r["cells_per_voxel"] for r in rows] == [1, 2, 3] and "cells_per_diameter" not in rows[0]
    assert all(r.get("started_from_coarser") for r in rows[1:])
    ks = [r["k_m_s"] for r in rows]
    assert ks[0] != ks[1] != ks[2]
    if (ks[2] - ks[1]) * (ks[1] - ks[0]) > 0:  # monotonic: the extrapolation continues the trend
        assert (res.k_m_s - ks[2]) * (ks[2] - ks[1]) > 0
    assert (tmp_path / "out" / "levels" / "cpv_03" / "results.json").exists()
    from warp_lbmdem.ladder import uncertainty_line

    assert "cells/voxel" in uncertainty_line(lad)


# ----------------------------------------------------------------------------- grey levels: partially saturated cells
def test_grey_binary_image_is_the_labelled_image_with_psm_cells(device):
    """A grey image of only 0 and 255 is the labelled image: ε is 0 or 1, no partially saturated cell,
    the same k as the bounce-back voxels."""
    img = _slot(H=10, n_flow=16, wall=1)
    _, lab = run_image(image_scene(1e-5), img, device=device)
    sim, grey = run_image(image_scene(1e-5, image={"grey": True, "grey_range": [0, 255]}), img * 255, device=device)
    assert grey.k_m_s == pytest.approx(lab.k_m_s, rel=1e-4)
    assert grey.extra["image"]["partially_saturated_cells"] == 0
    assert grey.extra["image"]["solid_boundary"].startswith("psm")


def test_grey_walls_narrow_the_slot_like_psm(device):
    """Walls of a slot drawn with a grey rim (ε = ½ in the layer beside each wall): the slot is
    narrower than the all-pore one and wider than with solid rims; k lies between the two labelled
    slots' and the porosity counts half of each rim."""
    H = 12
    sharp_wide = _slot(H=H, n_flow=24, wall=1)
    sharp_narrow = _slot(H=H, n_flow=24, wall=2)
    grey = sharp_wide.astype(np.float32) * 200
    grey[:, 1, :] = 100
    grey[:, H - 2, :] = 100
    _, kw = run_image(image_scene(1e-5), sharp_wide, device=device)
    _, kn = run_image(image_scene(1e-5), sharp_narrow, device=device)
    sim, kg = run_image(image_scene(1e-5, image={"grey": True, "grey_range": [0, 200]}), grey, device=device)
    assert kn.k_m_s < kg.k_m_s < kw.k_m_s
    assert kg.porosity == pytest.approx(1.0 - (2 + 2 * 0.5) / H, rel=1e-6)
    assert kg.extra["image"]["partially_saturated_cells"] == 2 * 24 * 4


def test_grey_coarsening_averages_the_solid_fraction(device):
    """A labelled slot coarsened as grey levels (2³ voxels a cell): a wall 3 voxels thick becomes one
    solid cell and one cell of ε = ½; the porosity is the voxels'."""
    img = _slot(H=12, n_flow=24, wall=3)
    sim, r = run_image(image_scene(1e-5, image={"grey": True, "grey_range": [0, 1], "voxels_per_cell": 2}), img,
                       device=device)
    eps = sim.solid_fraction[sim.planes[0], :, 0]
    assert np.allclose(eps, [1.0, 0.5, 0.0, 0.0, 0.5, 1.0])
    assert r.porosity == pytest.approx(0.5)


def test_grey_keys_are_checked():
    with pytest.raises(SceneError, match="image.grey_range must be two different"):
        image_scene(1e-5, image={"grey": True})
    with pytest.raises(SceneError, match="only with image.grey = true"):
        image_scene(1e-5, image={"grey_range": [0, 1]})
    with pytest.raises(SceneError, match="image.solid_labels is not used"):
        image_scene(1e-5, image={"grey": True, "grey_range": [0, 1], "solid_labels": [2]})


@pytest.mark.parametrize("periodic", [False, True])
def test_device_flood_fill_matches_the_numpy_one(periodic, device):
    """The in-place sweeps on the device (kernels/flood.py) reach exactly the voxels the numpy dilation
    does: random pore spaces, and a serpentine channel whose path turns back against each sweep."""
    rng = np.random.default_rng(4)
    for trial in range(3):
        pore = rng.random((14, 11, 9)) < 0.62
        seed = np.zeros_like(pore)
        seed[0] = True
        ref = flood_fill(pore, seed, periodic)
        got = flood_fill(pore, seed, periodic, device=device)
        assert np.array_equal(got, ref), trial
    snake = np.zeros((12, 9, 3), dtype=bool)  # rows along y joined at alternate ends: against every sweep
    for z in range(0, 12, 2):
        snake[z, :, 1] = True
        if z + 1 < 12:
            snake[z + 1, 0 if z % 4 == 2 else 8, 1] = True
    seed = np.zeros_like(snake)
    seed[0] = True
    ref = flood_fill(snake, seed, periodic)
    assert np.array_equal(flood_fill(snake, seed, periodic, device=device), ref)
    connected, _ = percolating_pores(~snake, periodic, device=device)
    assert np.array_equal(connected, percolating_pores(~snake, periodic)[0])


def test_inclined_stripes_give_a_full_symmetric_tensor(device):
    """Slabs 4 voxels thick inclined at 45° in the xy plane (solid and pore alternating along x + y,
    uniform along z): the tensor has large off-diagonals K_xy = K_yx (the flow driven along x runs
    along the slabs, sideways), its symmetry error is far below the issue's 2 % on this converged run
    (measured 1.1e-5 here, 4e-5 at 32³), and the principal value along the slabs equals K_zz, the same
    channel met straight (measured to 0.8 % here, 0.02 % at 32³)."""
    L, w = 16, 4
    z, y, x = np.meshgrid(np.arange(L), np.arange(L), np.arange(L), indexing="ij")
    img = (((x + y) // w) % 2 == 1).astype(np.uint8)
    sc = image_scene(1e-5, image={"tensor": True}, run={"convergence_tol": 1e-5, "max_steps": 60000,
                                                        "min_steps": 2000})
    _, r = run_image(sc, img, device=device)
    k = np.asarray(r.extra["k_tensor_m_s"])
    t = r.extra["tensor"]
    assert k[0, 1] < -0.9 * k[0, 0] and k[1, 0] < -0.9 * k[0, 0]
    assert t["symmetry_error"]["xy"] < 2e-3
    assert k[0, 0] - k[0, 1] == pytest.approx(k[2, 2], rel=0.01)  # along (1, −1, 0): the slabs' channel


def test_lbmdem_run_on_a_grey_image_scene_file(tmp_path):
    """A grey-level image through the command line: the run folder, its USD (the pore surface of the
    cells at least half solid, no grains) and results.json."""
    img = np.zeros((12, 8, 8), dtype=np.float32)
    img[:, 3:5, 3:5] = 1.0  # a rod along z ...
    img[:, 2, 3:5] = 0.5  # ... with a grey rim on one side
    np.save(tmp_path / "grey.npy", img)
    scene = tmp_path / "grey.toml"
    scene.write_text('[scene]\nkind = "image"\n[image]\nfile = "grey.npy"\nvoxel_size_m = 1e-5\ngrey = true\n'
                     'grey_range = [0.0, 1.0]\n[domain]\nbuffer_cells = 1\n[run]\nmax_steps = 400\nmin_steps = 200\n'
                     'output_frames = 1\n')
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["k_m_s"] > 0 and res["extra"]["image"]["partially_saturated_cells"] == 2 * 12
    assert res["porosity"] == pytest.approx(1.0 - (4 + 2 * 0.5) / 64)
    assert (out / "scene.usda").exists()


# ----------------------------------------------------------------------------- a periodic sample, a body force
def periodic_overlapping_spheres(L, d, count, seed):
    """A periodic L³ image of ``count`` overlapping spheres of d voxels at random centres (1 = solid)."""
    rng = np.random.default_rng(seed)
    c = np.arange(L) + 0.5
    img = np.zeros((L, L, L), dtype=bool)
    for p in rng.uniform(0, L, size=(count, 3)):
        dz, dy, dx = [(c - p[a] + L / 2) % L - L / 2 for a in range(3)]  # the nearest periodic image
        img |= dz[:, None, None] ** 2 + dy[None, :, None] ** 2 + dx[None, None, :] ** 2 < (d / 2) ** 2
    return img.astype(np.uint8)


def test_body_force_image_is_the_periodic_array(device):
    """flow.driver = "body_force": the image of one voxel sphere is the periodic cube itself (no buffers,
    no faces), so its K is the hand-built periodic flow's (the test above) to the convergence tolerance."""
    d, L = 8, 11
    _, ball = sc_array_image(d, L, 1)
    vox = 1e-4 / d
    sim, r = run_image(image_scene(vox, flow={"driver": "body_force"}), ball.astype(np.uint8), device=device)
    assert sim.shape == (L, L, L) and sim.planes is None
    info = r.extra["image"]
    assert info["buffer_cells"] == 0 and info["drive"].startswith("body force, periodic along every axis")
    assert r.K_m2 == pytest.approx(periodic_body_force_K(ball, vox, 1e-7, device=device), rel=2e-3)


def test_body_force_tensor_of_a_periodic_sample_is_symmetric(device):
    """A periodic random sample of overlapping spheres driven by a body force along x, y and z: the full
    tensor with off-diagonals of the size of the small sample's anisotropy, and symmetric to far below the
    issue's 2 % (measured 1e-5 on 32³; the pressure faces give 12 % on 64³, the faces not being a periodic
    medium's)."""
    img = periodic_overlapping_spheres(16, 6.0, 14, 3)
    sc = image_scene(1e-5, image={"tensor": True}, flow={"driver": "body_force"})
    _, r = run_image(sc, img, device=device)
    t = r.extra["tensor"]
    K = np.asarray(t["K_tensor_m2"])
    assert np.all(np.diag(K) > 0)
    off = max(abs(K[a, b]) for a in range(3) for b in range(3) if a != b) / np.mean(np.diag(K))
    assert off > 0.01  # a full tensor: this sample is not isotropic at 16³
    assert max(t["symmetry_error"].values()) < 1e-3
    assert t["drive"].startswith("body force")


def test_mirror_makes_a_sample_periodic_along_the_flow(device):
    """image.mirror: a slot of constant width is its own mirror, so its K is the unmirrored one, on a lattice
    twice as long; on a cropped sample (faces that do not match) each run's mirror makes the tensor's
    off-diagonals vanish by symmetry, and they are not reported as a symmetry check."""
    H, n = 10, 12
    slot = np.zeros((n, H, 4), dtype=np.uint8)
    slot[:, 0, :] = slot[:, -1, :] = 1
    base = dict(flow={"driver": "body_force"})
    _, plain = run_image(image_scene(1e-5, **base), slot, device=device)
    sim, mirrored = run_image(image_scene(1e-5, image={"mirror": True}, **base), slot, device=device)
    assert sim.shape == (4, H, 2 * n) and mirrored.extra["image"]["mirrored"]
    assert mirrored.K_m2 == pytest.approx(plain.K_m2, rel=1e-4)
    h = H - 2
    assert plain.K_m2 == pytest.approx((h * 1e-5) ** 2 / 12.0 * h / H, rel=0.01)
    ramp = slot.copy()
    for z in range(n):
        ramp[z, 1:1 + z // 3, :] = 1  # the lower wall rises along z: not its own mirror
    _, r = run_image(image_scene(1e-5, image={"mirror": True}, run={"convergence_tol": 1e-7}, **base), ramp,
                     device=device)
    both = np.concatenate([ramp, ramp[::-1]]).astype(bool)
    # the ramp and its mirror
    assert r.K_m2 == pytest.approx(periodic_body_force_K(both, 1e-5, 1e-7, device=device), rel=2e-3)
    assert r.K_m2 != pytest.approx(periodic_body_force_K(np.concatenate([ramp, ramp]).astype(bool), 1e-5, 1e-7,
                                                         device=device),
                                   rel=0.01)  # not the ramp twice
    cut = periodic_overlapping_spheres(20, 6.0, 24, 5)[:14, :14, :14]  # a crop: its faces do not match
    sc = image_scene(1e-5, image={"mirror": True, "tensor": True}, **base)
    _, r = run_image(sc, cut, device=device)
    t = r.extra["tensor"]
    K = np.asarray(t["K_tensor_m2"])
    assert t["symmetry_error"] is None and "mirror" in t["note"]
    assert np.all(np.diag(K) > 0)
    assert max(abs(K[a, b]) for a in range(3) for b in range(3) if a != b) < 1e-4 * np.mean(np.diag(K))
    # unmirrored: faces joined as they are
    _, r0 = run_image(image_scene(1e-5, image={"tensor": True}, **base), cut, device=device)
    K0 = np.asarray(r0.extra["tensor"]["K_tensor_m2"])
    assert max(abs(K0[a, b]) for a in range(3) for b in range(3) if a != b) > 1e-2 * np.mean(np.diag(K0))


def test_body_force_image_keys_and_percolation_are_checked(device):
    with pytest.raises(SceneError, match="image.mirror .*flow.driver = 'body_force'"):
        image_scene(1e-5, image={"mirror": True})
    img = np.zeros((12, 6, 6), dtype=np.uint8)
    img[6] = 1  # a solid layer across the flow: no path through the periodic sample
    with pytest.raises(SceneError, match="crosses the periodic sample"):
        run_image(image_scene(1e-5, flow={"driver": "body_force"}), img, device=device)


def test_body_force_image_memory_plan_has_no_buffers():
    from warp_lbmdem.memory_plan import plan_memory

    for sets, nz in (([], 40), (["image.mirror=true"], 80)):
        sc = load_scene("image_sample", ["flow.driver='body_force'"] + sets)
        assert plan_memory(sc, device_info=(24 * 2**30, "cpu", False)).levels[0].shape == (32, 32, nz)


def test_body_force_warns_when_the_faces_along_the_flow_do_not_match(device):
    """A cut from a larger periodic sample has faces as unrelated as two distant layers: the body-force run
    warns and names image.mirror; the periodic sample itself, or the mirrored cut, runs without it."""
    from warp_lbmdem.image import face_mismatch
    from warp_lbmdem.simulation import Simulation

    whole = periodic_overlapping_spheres(24, 8.0, 20, 1)
    cut = whole[:15]
    assert face_mismatch(whole)[0] < 2 * face_mismatch(whole)[1]
    sc = image_scene(1e-5, flow={"driver": "body_force"})
    with pytest.warns(UserWarning, match="image.mirror = true"):
        sim = Simulation(sc, device=device, image=cut)
    faces = sim.image_info["faces_along_the_flow"]
    assert faces["changed_across_the_periodic_boundary"] > 2 * faces["changed_between_layers_inside"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Simulation(sc, device=device, image=whole)
        Simulation(image_scene(1e-5, flow={"driver": "body_force"}, image={"mirror": True}), device=device, image=cut)
