"""Grain–fluid coupling (partially saturated cells, SPEC §4–§6), checked against references.

Every test compares a measured number with a formula or a published table and states its
tolerance; the case functions live in :mod:`warp_lbmdem.validation.cases_coupling` (shared with
``lbmdem validate``).  Default tests run in a few minutes on 2 CPU cores; the ``slow`` ones
are the tighter/larger versions (``pytest -m slow``).
"""

import math

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.validation import cases_coupling as cc



# --- 1. solid fraction -------------------------------------------------------------------
@pytest.mark.parametrize("subsamples", [3, 4])
def test_solid_volume_10_cells_per_diameter(subsamples, device):
    # Σ ε Δx³ = (4/3) π a³ within 0.5 % for 16 random sub-cell offsets of the centre.
    # Measured max |error| (16 offsets): 2 subsamples/axis 0.32 %, 3: 0.25 %, 4 (default): 0.11 %.
    r = cc.solid_fraction_volume(cells_per_diameter=10, subsamples=subsamples, n_offsets=16, device=device)
    print(f"subsamples {subsamples}: max |ΔV/V| = {r['max_abs_error']:.2e}")
    assert r["max_abs_error"] < 0.005, r["errors"]


@pytest.mark.parametrize("where", ["corner", "centre"])
@pytest.mark.parametrize("subsamples", [3, 4])
def test_solid_fraction_mirror_and_axis_symmetry(where, subsamples, device):
    # a sphere centred on a cell corner / a cell centre: ε is invariant under the three mirror
    # planes through the centre and under axis permutations (sample points are symmetric in a cell).
    # a = 4.97, not 5: with a = 5 and an odd count some sample points lie exactly on the sphere and
    # float rounding of their coordinates breaks the tie differently on the two sides (1/27 of a cell)
    r = cc.solid_fraction_symmetry(radius=4.97, where=where, subsamples=subsamples, device=device)
    assert r["mirror"] < 1e-6
    assert r["permutation"] < 1e-6
    # at these symmetric centres the sub-sample points line up with the sphere's symmetry planes,
    # the worst case of the sampling error: measured up to 1.35 % (3 subsamples, a = 5, corner), 0.12–0.17 %
    # with 4: 4 (the default) is the smallest count that keeps these positions within 0.5 %
    print(f"{where}, {subsamples} subsamples: ΔV/V = {r['volume_error']:+.2e}")
    if subsamples >= 4:
        assert abs(r["volume_error"]) < 0.005


def test_solid_fraction_two_spheres_sharing_cells(device):
    # two slightly overlapping spheres (gap −0.6 cells) share cells: each particle's own Σ ε
    # equals that of the same sphere voxelised alone, and the cell field is min(Σ_p ε_p, 1)
    r = cc.solid_fraction_pair(radius=5.0, gap=-0.6, device=device)
    assert r["shared_cells"] > 0
    assert r["max_particle_diff"] < 1e-4 * r["alone"].max()
    assert r["field_diff"] < 1e-6
    exact = 4.0 / 3.0 * math.pi * 5.0**3
    assert np.all(np.abs(r["per_particle"] / exact - 1.0) < 0.005)


def test_solid_fraction_periodic_wrap(device):
    # a sphere crossing all three periodic faces: same total and the same field (rolled) as in the interior
    r = cc.solid_fraction_periodic_wrap(radius=5.0, device=device)
    assert r["rel_diff"] < 1e-6
    assert r["field_diff"] < 1e-6
    assert abs(r["per_particle"] / r["total_inside"] - 1.0) < 1e-6


# --- 2. simple cubic array vs Zick & Homsy -----------------------------------------------
def test_zick_homsy_table_read_from_reference():
    t = cc.zick_homsy_table()
    assert t[0.216] == pytest.approx(7.442)
    assert len(t) >= 7


def test_sc_array_zick_homsy_16_and_8_cells(device):
    # TRT, psm_omega='particle', τ = 1.  Measured at fc7127c: 16 cells/d −0.8 %, −1.2 %, −2.8 % (φ = 0.125,
    # 0.216, 0.343; ~8 s); 8 cells/d −4.8 %, −8.1 %, −15.1 %.  After 2925ffa (interior cells at
    # equilibrium): 16 cells/d −3.1 %, −5.0 %, −7.5 %; 8 cells/d −9.1 %, −13.1 %, −27.9 % (fails the 3 %).
    # Since then a fixed grain's wholly covered cells are bounce-back nodes: K from the flux is back to
    # −0.8/−1.2/−2.8 %.  K_force (measured force plus the pressure-gradient share of the solid volume)
    # was within 0.4–1.2 % with the Omega swap; with bounce-back nodes and link momentum it was −4.3, −2.6,
    # −0.1 %: links from cells with an entry but no slot of ε > 0 into the core lost their momentum.
    # Since they give the core's grain a slot: +0.40, −0.15, +1.19 % (docs/accuracy.md §1).
    r16 = cc.sc_array_zick_homsy(16, device=device)
    r8 = cc.sc_array_zick_homsy(8, device=device)
    for a, b in zip(r16["rows"], r8["rows"]):
        print(f"phi {a['phi']}: K/K_ZH - 1 = {a['error']:+.4f} (16 cells/d), {b['error']:+.4f} (8 cells/d); "
              f"K_force/K - 1 = {a['force_vs_flux']:+.4f}")
        assert abs(a["error"]) < 0.03
        assert abs(b["error"]) > abs(a["error"])  # coarser is worse
        assert abs(a["force_vs_flux"]) < 0.02


# --- 3. moving spheres ---------------------------------------------------------------------
@pytest.mark.slow  # the default run has the smaller diagonal case below
def test_dragged_sphere_drag_opposes_motion_stokes_hasimoto(device):
    # sphere a = 4 dragged at U = 0.004 (Re = 0.19) through a 32³ periodic box, re-voxelised each
    # step; a body force on the fluid returns the momentum the sphere gave it (mean pressure gradient),
    # so the flow is steady in the sphere frame.  Reference: 6πμa U(1−φ) K_Hasimoto(φ), φ = 0.0082.
    # Measured: ratio 0.978 after 2000 steps (~9 s), unchanged at 4000/6000 steps.
    r = cc.dragged_sphere(box=32, radius=4.0, u=(0.004, 0.0, 0.0), steps=2000, average=200, device=device)
    print(f"drag/reference = {r['ratio']:.4f}, steady drift {r['drift']:.2e}, step alternation {r['alternation']:.3f}")
    assert r["drag_along"] < 0.0  # against the motion
    assert np.linalg.norm(r["force"][1:]) < 1e-3 * abs(r["drag_along"])  # no lift for a symmetric case
    assert abs(r["ratio"] - 1.0) < 0.15
    assert r["drift"] < 0.02
    assert np.linalg.norm(r["fluid_mean_velocity"]) < 0.01 * 0.004


def test_dragged_sphere_diagonal_direction(device):
    # same along a diagonal direction (not a lattice axis): the drag is antiparallel to U
    u = np.array([0.003, -0.002, 0.001])
    r = cc.dragged_sphere(box=24, radius=3.0, u=tuple(u), steps=1200, average=200, device=device)
    cosang = float(r["force"] @ u) / (np.linalg.norm(r["force"]) * np.linalg.norm(u))
    print(f"cos(F, U) = {cosang:.5f}, ratio {r['ratio']:.4f}")
    assert cosang < -0.995
    assert abs(r["ratio"] - 1.0) < 0.15


@pytest.mark.parametrize("box, radius, steps, tol", [
    pytest.param(32, 4.0, 1000, 0.05, marks=pytest.mark.slow),
    (24, 3.0, 600, 0.10),  # the default run's: a = 3 is about 7 % under the rotlet
], ids=["a4", "a3"])
def test_spinning_sphere_torque_opposes_spin_rotlet(box, radius, steps, tol, device):
    # sphere a = 4 spinning at Ω = 5e-4 about z in a 32³ periodic box: T = −8πμa³Ω (+O(φ) from images).
    # Measured ratio 0.981 (a = 3 in 24³: 0.928, a = 5: 0.992), steady after 1000 steps (~4 s).
    r = cc.spinning_sphere(box=box, radius=radius, omega=(0.0, 0.0, 5e-4), steps=steps, average=200, device=device)
    print(f"torque/rotlet = {r['ratio']:.4f}, step alternation {r['alternation']:.2f}")
    assert r["torque_along"] < 0.0
    assert np.linalg.norm(r["torque"][:2]) < 1e-3 * abs(r["torque_along"])
    assert abs(r["ratio"] - 1.0) < tol
    assert np.linalg.norm(r["force"]) < 1e-4 * abs(r["torque_along"]) / 4.0  # a pure spin makes no net force


# --- 4. momentum conservation --------------------------------------------------------------
@pytest.mark.parametrize("precision,tol", [("fp64", 1e-6), ("fp32", 1e-5)])
def test_momentum_fluid_plus_free_particle_conserved(precision, tol, device):
    # closed periodic box, random initial fluid velocity, free sphere (ρ_s/ρ_f = 2.65) integrated with
    # the hydrodynamic force and re-voxelised each step; 500 steps.  P = Σ_fluid ρu (stored
    # post-collision populations, which already hold this step's exchange) + m v (after v += F/m).
    # Measured: fp64 drift 1.3e-8, fp32 6.6e-6 (round-off of the fp32 populations).
    # psm_omega='source': the default 'particle' variant is unstable with a free particle (see below).
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=500, precision=precision, psm_omega="source",
                                          device=device)
    print(f"{precision}: max |ΔP|/scale = {r['max_rel_drift']:.2e}, particle Δp/scale = "
          f"{r['particle_momentum_change']:.3f}, mass drift {r['mass_drift']:.1e}")
    assert r["particle_momentum_change"] > 0.05  # the exchange is not trivial
    assert r["max_rel_drift"] < tol


# the particle variant with moving interiors runs by default in the virtual-mass test below
@pytest.mark.parametrize("variant", ["source", pytest.param("particle", marks=pytest.mark.slow)])
def test_momentum_and_mass_conserved_with_moving_bounce_back_interiors(variant, device):
    # particles.interior = "bounce_back" (the Simulation default for moving grains): cells wholly
    # inside the sphere are moving bounce-back nodes.  Link momentum 2 f + 6 w e.U_w, the fluid
    # a newly covered cell swallows and the placeholder a newly uncovered cell releases all go to
    # the grain, so fluid + particle keep their momentum; fluid + placeholders keep their mass.
    # Measured (fp64, 500 steps): drift 1.7e-9 (source) / 3.6e-9 (particle), mass 6e-15; stable.
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=500, precision="fp64", psm_omega=variant,
                                          moving_solids=True, device=device)
    assert r["particle_momentum_change"] > 0.05
    assert r["max_rel_drift"] < 1e-6
    assert r["mass_drift"] < 1e-12
    assert r["max_speed_ratio"] < 2.0


def test_momentum_conserved_with_virtual_mass(device):
    # the scenes' virtual mass C_v = 1: (m + m_v) Δv = F + m_v Δv_prev.  Its terms telescope, so
    # fluid + m v + m_v Δv_last is constant (measured fp64 4.2e-9); without the in-flight term
    # m_v Δv_last the sum is off by up to ~1e-2 of the scale in the first steps' transient.
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=500, precision="fp64", psm_omega="particle",
                                          moving_solids=True, device=device, virtual_mass=1.0)
    assert r["particle_momentum_change"] > 0.05
    assert r["max_rel_drift"] < 1e-6
    assert r["max_rel_drift_uncounted"] > 100 * r["max_rel_drift"]
    assert r["max_speed_ratio"] < 2.0


def test_momentum_conserved_per_step_particle_variant(device):
    # the 'particle' variant exchanges momentum conservatively too (checked over the first 15 steps,
    # before its instability has grown): fp64 drift ≲ 1e-8
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=15, precision="fp64", psm_omega="particle",
                                          device=device)
    assert r["max_rel_drift"] < 1e-6


def test_free_particle_stable_default_variant(device):
    # before 2925ffa, psm_omega='particle' reflected the fluid inside covered cells about U_p every step
    # (j' = 2ρU_p − j): with a free grain, w' = −(1 + 2ρV/m) w, ×1e30 in 40 steps at ρ_s/ρ_f = 2.65.
    # Interior cells are now reset to equilibrium at U_p: the grain must stay bounded.
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=100, precision="fp64", psm_omega="particle",
                                          device=device)
    assert np.all(np.isfinite(r["speed_history"]))
    assert r["max_speed_ratio"] < 2.0


def test_mass_conserved_source_variant(device):
    # Ω_0 of the rest population, f_0^eq(U_p) − f_0^eq(U_f), is applied in the 'source' variant
    # (without it mass drifted by ~B w_0 1.5 ρ (U_p² − U_f²) per covered cell per step: 1.9e-6 over
    # 500 steps); now both variants conserve mass to round-off (measured 6e-15 in fp64).
    for variant in ("source", "particle"):
        r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=200, precision="fp64", psm_omega=variant,
                                              device=device)
        assert r["mass_drift"] < 1e-12, variant


# --- 5. random array vs van der Hoef et al. (2005) ----------------------------------------
@pytest.mark.slow
def test_random_array_van_der_hoef_quick(device):
    # 108 equal spheres (hard-sphere Monte Carlo from FCC), φ = 0.45, 12 cells/d, 60³ box, within 10 %.
    # Monodisperse: the Sauter mean d32 = Σd³/Σd² is the diameter.  Measured +3.8 % (CPU).
    # (At 8 cells/d the same arrays give +18.7 %, +25.4 %, +21.5 % for seeds 0, 1, 2: PSM under-resolves
    # the narrow gaps and under-predicts the drag, as in the Zick & Homsy case; the interpolated
    # boundary gives −4.9 / +3.3 / −0.8 %: docs/accuracy.md §2.2b.)
    r = cc.random_array_permeability(n_cells_fcc=3, solid_fraction=0.45, cells_per_diameter=12.0, device=device)
    print(f"quick: K/K_vdH - 1 = {r['error']:+.4f} (φ {r['phi']:.4f}, d32 {r['d32']:.3f} cells, "
          f"{r['count']} grains, box {r['box']}, {r['steps']} steps, Re {r['re']:.3f}, {r['seconds']:.1f} s)")
    assert r["min_gap"] >= 0.0
    assert abs(r["phi_lattice"] / r["phi"] - 1.0) < 0.005
    assert r["re"] < 0.1
    assert abs(r["error"]) < 0.10


def test_random_array_van_der_hoef_coarse(device):
    # the default run's: 32 spheres at 8 cells/d (27³ box).  PSM under-resolves the gaps at 8 cells/d and
    # under-predicts the drag, so K lies above van der Hoef's by the documented +19..+25 % of the 108-sphere
    # arrays (measured +27 % with these 32): the arrays, their lattice φ and the permeability path, not its accuracy
    r = cc.random_array_permeability(n_cells_fcc=2, solid_fraction=0.45, cells_per_diameter=8.0, device=device)
    assert r["count"] == 32 and r["min_gap"] >= 0.0
    assert abs(r["phi_lattice"] / r["phi"] - 1.0) < 0.005
    assert r["re"] < 0.1
    assert 0.0 < r["error"] < 0.4


@pytest.mark.slow
def test_random_array_van_der_hoef_256_grains(device):
    # 256 spheres, φ = 0.45, 16 cells/d (107³ box): within 10 %.  Measured +6.5 % (600 steps, ~50 s);
    # the quick case's +3.8 % is unchanged in fp64 to tol 1e-8 (1200 steps): the spread is sample-to-sample
    r = cc.random_array_permeability(n_cells_fcc=4, solid_fraction=0.45, cells_per_diameter=16.0, device=device)
    print(f"slow: K/K_vdH - 1 = {r['error']:+.4f} ({r['count']} grains, box {r['box']}, {r['steps']} steps, "
          f"{r['seconds']:.1f} s)")
    assert abs(r["error"]) < 0.10


@pytest.mark.slow
def test_dragged_sphere_finer_within_5_percent(device):
    # a = 6 in a 48³ box (φ = 0.0082 as in the quick test): drag within 5 % of Stokes × Hasimoto.
    # Measured ratio 0.992 (~23 s)
    r = cc.dragged_sphere(box=48, radius=6.0, u=(0.003, 0.0, 0.0), steps=4000, average=400, device=device)
    print(f"slow drag/reference = {r['ratio']:.4f} ({r['seconds']:.0f} s)")
    assert r["drag_along"] < 0.0
    assert abs(r["ratio"] - 1.0) < 0.05


def test_reference_tables_travel_with_the_package():
    """The validation reads its reference CSVs from the package, not from a checkout's shared/."""
    from pathlib import Path

    import warp_lbmdem
    from warp_lbmdem.validation.cases_coupling import reference_dir, zick_homsy_table

    d = reference_dir()
    assert Path(warp_lbmdem.__file__).resolve().parent in d.resolve().parents or \
        d.resolve() == Path(warp_lbmdem.__file__).resolve().parent / "data"
    assert zick_homsy_table()[0.125] == 4.292


def test_force_reduction_matches_a_direct_sum(device):
    """The chunked force/torque reduction equals Σ over a grain's (cell, slot) entries, with
    grains sharing cells and wrapping a periodic face."""
    import numpy as np
    import warp as wp

    from warp_lbmdem import coupling
    from warp_lbmdem.coupling import PsmLattice
    from warp_lbmdem.lbm import FluidModel

    model = FluidModel(shape=(20, 16, 18), tau=0.8, psm=True, device=device)
    pos = np.array([[5.0, 8.0, 9.0], [9.5, 8.0, 9.0], [19.0, 3.0, 4.0]])
    psm = PsmLattice(model, 3, dx=1.0, dt=1.0, max_radius_m=3.0)
    zero = wp.zeros(3, dtype=wp.vec3, device=device)
    psm.update(wp.array(pos, dtype=wp.vec3, device=device), zero, zero,
               wp.array([3.0, 2.5, 3.0], dtype=float, device=device))
    a = psm.arrays
    n = psm.entries_used()
    rng = np.random.default_rng(0)
    ex = rng.normal(size=a.psm_exchange.shape + (3,)).astype(np.float32)
    a.psm_exchange.assign(wp.array(ex, dtype=wp.vec3, device=device))
    f8, t8 = (x.numpy().copy() for x in psm.hydrodynamic_forces())
    pid = a.psm_particle.numpy()[:n]
    cells = a.psm_cell.numpy()[:n]
    xyz = np.stack([cells % 20, (cells // 20) % 16, cells // 320], 1) + 0.5
    plu = a.particle_pos.numpy()
    f_ref = np.zeros((3, 3))
    t_ref = np.zeros((3, 3))
    shape = np.array([20, 16, 18])
    for e in range(n):
        for k in range(pid.shape[1]):
            p = pid[e, k]
            if p >= 0:
                r = xyz[e] - plu[p]
                r -= shape * np.round(r / shape)  # periodic minimum image
                f = -ex[e, k].astype(np.float64)
                f_ref[p] += f
                t_ref[p] += np.cross(r, f)
    assert (pid >= 0).sum(axis=1).max() >= 2  # some cells are shared
    np.testing.assert_allclose(f8, f_ref, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(t8, t_ref, rtol=1e-4, atol=1e-2)
    coupling.FORCE_CHUNK = 1
    try:
        f1, t1 = (x.numpy().copy() for x in psm.hydrodynamic_forces())
    finally:
        coupling.FORCE_CHUNK = 8
    np.testing.assert_allclose(f1, f8, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("kind", ["moving", "fixed"])
def test_grain_touching_a_domain_wall_feels_no_force_from_the_wall(kind, device):
    """A grain at rest against a bounce-back wall of the domain, in fluid at rest: the wall's
    bounce-back is not the grain's, so the force is zero (the bug it guards against charged the
    wall's pressure, ~ρ0/3 a cell face, to the grain: -8 lattice units here)."""
    from warp_lbmdem.coupling import FULLY_COVERED
    from warp_lbmdem.lbm import FluidSolver

    kw = {"moving_solids": True} if kind == "moving" else {"fixed_grains": True}
    forces = []
    for zc in (4.2, 8.0):  # touching the z = 0 wall (cells at z = 0 partially covered), and clear of it
        model, psm = cc.sphere_psm((16, 16, 16), [[8.0, 8.0, zc]], [4.0], periodic=(True, True, False),
                                   device=device, **kw)
        if kind == "fixed":
            model.set_solid(psm.solid_fraction() >= FULLY_COVERED)
        assert (psm.solid_fraction()[0] > 0).any() == (zc < 5)  # (z, y, x): the wall layer is covered
        solver = FluidSolver(model)
        a, b = model.state(), model.state()
        for _ in range(10):
            solver.step(a, b, psm=psm.arrays)
            a, b = b, a
        solver.close()
        forces.append(psm.hydrodynamic_forces()[0].numpy()[0])
    print(kind, forces)
    for f in forces:
        assert np.abs(f).max() < 1e-4, forces


def test_grain_larger_than_the_lattice_was_built_for_is_an_error(device):
    # the voxeliser's threads cover the bounding box of the largest grain the lattice was built
    # for; a larger grain would lose cells silently, so it is an error that names the radius
    from warp_lbmdem import LbmDemError
    from warp_lbmdem.coupling import PsmLattice
    from warp_lbmdem.lbm import FluidModel

    model = FluidModel(shape=(16, 16, 16), psm=True, device=device)
    psm = PsmLattice(model, 1, dx=1.0, dt=1.0, max_radius_m=2.0)
    d = model.device
    z = wp.zeros(1, dtype=wp.vec3, device=d)
    centre = wp.array([[8.0, 8.0, 8.0]], dtype=wp.vec3, device=d)
    psm.update(centre, z, z, wp.array([2.0], dtype=float, device=d))  # as built: fine
    with pytest.raises(LbmDemError, match="max_radius_m"):
        psm.update(centre, z, z, wp.array([3.5], dtype=float, device=d))


def test_partially_saturated_list_overflow_is_an_error(device):
    # a cell list too small for the grains is reported, not silently truncated (this check read
    # its flags through a view that its own reset cleared on the CPU, until 2026-12-15)
    from warp_lbmdem import LbmDemError
    from warp_lbmdem.coupling import PsmLattice
    from warp_lbmdem.lbm import FluidModel

    model = FluidModel(shape=(16, 16, 16), psm=True, device=device)
    psm = PsmLattice(model, 1, dx=1.0, dt=1.0, max_radius_m=3.0, capacity=20)
    d = model.device
    z = wp.zeros(1, dtype=wp.vec3, device=d)
    with pytest.raises(LbmDemError, match="capacity 20"):
        psm.update(wp.array([[8.0, 8.0, 8.0]], dtype=wp.vec3, device=d), z, z, wp.array([3.0], dtype=float, device=d))


def test_fluid_storage_with_grains_at_rest_matches_the_lattice_storage():
    """FluidModel(storage="fluid") around grains at rest: partially saturated cells of two grains,
    fully covered bounce-back cells and pressure faces give the lattice storage's fluid populations
    and momentum exchange bit for bit, with the exchange (ε from the grain slots) and without it
    (the frozen bed: ε per column, gathered from the coupling's per-cell field).  When the coupling
    re-voxelises (grains moved between steps), the solver gathers ε again.
    CPU only: two voxelisations are compared bit for bit, and on CUDA the voxeliser's atomics may put a
    cell's grains in other slots from one to the next (the split-vs-fused test compares per cell there)."""
    from warp_lbmdem.coupling import PsmLattice
    from warp_lbmdem.coupling import FULLY_COVERED
    from warp_lbmdem.lbm import FluidModel, FluidSolver

    def run(storage, exchange, move=False):
        model = FluidModel(shape=(14, 12, 16), tau=0.7, psm=True, fixed_grains=True, psm_exchange=exchange,
                           periodic=(True, True, False), bc_axis=2, bc_low="pressure", bc_high="pressure",
                           rho_low=1.002, rho_high=0.998, storage=storage, device="cpu")
        psm = PsmLattice(model, 2, dx=1.0, dt=1.0, max_radius_m=3.6)
        zero = wp.zeros(2, dtype=wp.vec3, device="cpu")
        radii = wp.array([3.6, 3.1], dtype=float, device="cpu")
        psm.update(wp.array([[4.0, 6.0, 6.5], [11.0, 5.0, 10.0]], dtype=wp.vec3, device="cpu"), zero, zero, radii)
        model.set_solid(psm.solid_fraction() >= FULLY_COVERED)
        solver = FluidSolver(model, threads=2)
        a, b = model.state(), model.state()
        for i in range(30):
            if move and i == 15:  # new ε under the same solid flags
                psm.update(wp.array([[4.3, 6.0, 6.5], [11.0, 5.2, 10.0]], dtype=wp.vec3, device="cpu"), zero, zero,
                           radii)
            solver.step(a, b, macro=(i % 10 == 9), psm=psm.arrays)
            a, b = b, a
        solver.close()
        return a, psm.arrays.psm_exchange.numpy().copy(), ~model.solid.reshape(-1)

    for exchange in (True, False):
        lat, x_l, fluid = run("lattice", exchange)
        flu, x_f, _ = run("fluid", exchange)
        assert flu.f.shape[1] == fluid.sum() < fluid.size
        assert np.abs(lat.f.numpy()[:, fluid]).max() > 1e-4  # the flow is not at rest
        np.testing.assert_array_equal(flu.f.numpy(), lat.f.numpy()[:, fluid])
        np.testing.assert_array_equal(flu.u.numpy(), lat.u.numpy())
        np.testing.assert_array_equal(x_f, x_l)
        assert (np.abs(x_l).max() > 0.0) == exchange
    lat, _, fluid = run("lattice", False, move=True)
    flu, _, _ = run("fluid", False, move=True)
    np.testing.assert_array_equal(flu.f.numpy(), lat.f.numpy()[:, fluid])
    assert not np.array_equal(flu.f.numpy(), run("fluid", False)[0].f.numpy())


def test_fluid_cell_list_launch_matches_the_lattice_launch():
    """FluidSolver(compact=True) launches over the fluid cells only (the CUDA default for fixed
    solids); its populations and exchange equal the whole-lattice launch's bit for bit, here with
    partially saturated cells of two grains at rest, fully covered bounce-back cells and
    pressure faces on a non-periodic axis.  Without the exchange (a frozen bed) the kernel reads
    each cell's total ε from a per-cell field instead of the grain slots: the populations are the
    same bit for bit.  The old bounce-back (the pull reads the cell's own opposite population where
    the link mask says solid) gives the fluid cells' populations and the exchange bit for bit as
    the bounce slots (the default), with both launches.
    CPU only: two voxelisations are compared bit for bit, and on CUDA the voxeliser's atomics may put a
    cell's grains in other slots from one to the next (the split-vs-fused test compares per cell there)."""
    from warp_lbmdem.coupling import PsmLattice
    from warp_lbmdem.coupling import FULLY_COVERED
    from warp_lbmdem.lbm import FluidModel, FluidSolver

    def run(compact, exchange, bounce_slots=True):
        model = FluidModel(shape=(14, 12, 16), tau=0.7, psm=True, fixed_grains=True, psm_exchange=exchange,
                           periodic=(True, True, False), bc_axis=2, bc_low="pressure", bc_high="pressure",
                           rho_low=1.002, rho_high=0.998, device="cpu")
        psm = PsmLattice(model, 2, dx=1.0, dt=1.0, max_radius_m=3.6)
        zero = wp.zeros(2, dtype=wp.vec3, device="cpu")
        psm.update(wp.array([[4.0, 6.0, 6.5], [11.0, 5.0, 10.0]], dtype=wp.vec3, device="cpu"), zero, zero,
                   wp.array([3.6, 3.1], dtype=float, device="cpu"))
        model.set_solid(psm.solid_fraction() >= FULLY_COVERED)
        solver = FluidSolver(model, threads=1, compact=compact, bounce_slots=bounce_slots)
        assert solver.bounce_slots == bounce_slots
        a, b = model.state(), model.state()
        for i in range(30):
            solver.step(a, b, macro=(i % 10 == 9), psm=psm.arrays)
            a, b = b, a
        return solver, a.f.numpy().copy(), psm.arrays.psm_exchange.numpy().copy(), model.solid.sum()

    s0, f0, x0, n_solid = run(False, True)
    s1, f1, x1, _ = run(True, True)
    assert not s0.compact and s1.compact and n_solid > 0
    assert s1._n_active == f0.shape[1] - n_solid
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_array_equal(x1, x0)
    assert np.abs(f0).max() > 1e-4  # the flow is not at rest
    assert np.abs(x0).max() > 0.0
    for compact in (False, True):
        _, f2, x2, _ = run(compact, False)
        np.testing.assert_array_equal(f2, f0)
        assert not x2.any()  # no exchange written
    fluid = (s0._link_mask.numpy() & 1) == 0
    for compact, exchange in ((False, True), (True, True), (False, False)):
        _, f3, x3, _ = run(compact, exchange, bounce_slots=False)
        np.testing.assert_array_equal(f3[:, fluid], f0[:, fluid])
        if exchange:
            np.testing.assert_array_equal(x3, x0)


# --- moving grains with Ladd's staircase surface (particles.surface = "bounce_back") ---------------
def test_staircase_covers_the_cells_whose_centre_is_inside(device):
    # the centre rule: a cell is a moving bounce-back node exactly when its centre lies inside the sphere
    # (here one that crosses a periodic face), and every neighbour of such a node has an entry (its links'
    # momentum needs one)
    n, a = 14, 3.3
    c = np.array([0.6, 6.37, 7.81])  # within a radius of the x = 0 face: the sphere wraps
    model, psm = cc.sphere_psm((n, n, n), [c], [a], surface="bounce_back", device=device)
    flags = model.flags.numpy().reshape(n, n, n)  # (z, y, x)
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5,) * 3, indexing="ij")
    d = np.stack([x - c[0], y - c[1], z - c[2]])
    d = d - n * np.round(d / n)  # minimum image
    inside = np.sum(d * d, axis=0) < a * a
    assert inside.sum() > 100
    np.testing.assert_array_equal(np.isin(flags, (2, 4)), inside)
    listed = psm.arrays.psm_index.numpy().reshape(n, n, n) >= 0
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if 0 < dx * dx + dy * dy + dz * dz < 3:
                    assert listed[np.roll(inside, (dz, dy, dx), axis=(0, 1, 2))].all()


def test_staircase_conserves_momentum_and_mass(device):
    # a free sphere in a closed periodic box with Ladd's staircase surface: the link momenta at the
    # midpoints, the fluid a covered cell swallows and the placeholder an uncovered cell releases all go
    # to the grain.  Measured (fp64, 300 steps, C_v = 1): drift 3.5e-9, mass 5e-15.
    r = cc.momentum_exchange_conservation(box=16, radius=3.0, steps=300, precision="fp64", psm_omega="particle",
                                          moving_solids=True, virtual_mass=1.0, surface="bounce_back", device=device)
    assert r["particle_momentum_change"] > 0.05
    assert r["max_rel_drift"] < 1e-6
    assert r["mass_drift"] < 1e-12
    assert r["max_speed_ratio"] < 2.0


@pytest.mark.slow
def test_staircase_dragged_sphere_stokes_hasimoto(device):
    # a sphere (a = 4) dragged through a periodic box with the staircase surface: drag within 3 % of
    # Stokes × Hasimoto.  Measured +1.2 % (PSM: −3.1 %), 76 s on a 2-core CPU.
    r = cc.dragged_sphere(box=32, radius=4.0, u=(0.004, 0.0, 0.0), steps=2000, average=200, surface="bounce_back",
                          device=device)
    assert r["drag_along"] < 0
    assert abs(r["ratio"] - 1.0) < 0.03


def test_staircase_slot_zero_is_the_grain_holding_the_centre(device):
    # two overlapping spheres: each covered cell's slot 0 (whose velocity its moving walls take) is the
    # grain that holds the cell's centre deepest; in one of these cells the other grain has the larger ε
    # (the fraction rule's pick would fail there)
    n = 20
    c = np.array([[8.023, 10.118, 10.36], [5.705, 6.395, 10.677]])
    a = np.array([3.0, 2.9])
    model, psm = cc.sphere_psm((n, n, n), c, a, surface="bounce_back", device=device)
    flags = model.flags.numpy()
    idx = psm.arrays.psm_index.numpy()
    part = psm.arrays.psm_particle.numpy()
    eps = psm.arrays.psm_eps.numpy()
    cells = np.flatnonzero(np.isin(flags, (2, 4)))
    assert len(cells) > 150
    e = idx[cells]
    x, y, z = cells % n + 0.5, (cells // n) % n + 0.5, cells // (n * n) + 0.5
    d = np.stack([x, y, z], 1)[:, None, :] - c[None, :, :]
    d -= n * np.round(d / n)  # minimum image
    deepest = np.argmax(a[None, :] - np.linalg.norm(d, axis=2), axis=1)
    np.testing.assert_array_equal(part[e, 0], deepest)
    by_eps = part[e, np.argmax(np.where(part[e] >= 0, eps[e], -1.0), axis=1)]
    assert np.sum(by_eps != deepest) >= 1
