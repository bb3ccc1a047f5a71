"""Fluid solver: analytic flows, τ-independence, conservation, precision, stability at the extremes."""

import dataclasses
import math

import numpy as np
import pytest
import warp as wp

from warp_lbmdem import StabilityError
from warp_lbmdem import lbm
from warp_lbmdem.validation import flows
from warp_lbmdem.kernels.collide_stream import make_step_kernel
from warp_lbmdem.lbm import FluidModel, FluidSolver
from conftest import EPS, assert_same_or_close, reorder_tolerance
from warp_lbmdem.units import LatticeUnits


# --- analytic flows ----------------------------------------------------------------------
def test_poiseuille_body_force_trt_16_cells():
    r = flows.poiseuille_plane(height=16, tau=0.8, collision="trt")
    assert r["l2"] < 0.01
    # TRT with Lambda = 3/16 puts the half-way walls exactly: only round-off/convergence remain
    assert r["l2"] < 1e-4


def test_poiseuille_pressure_driven_zou_he():
    r = flows.poiseuille_plane(height=16, tau=0.8, collision="trt", driver="pressure")
    assert r["l2"] < 0.01


def test_poiseuille_second_order_bgk():
    # BGK's wall slip is O(dx^2): the error must fall about 4x when the resolution doubles
    e8 = flows.poiseuille_plane(height=8, tau=1.0, collision="bgk")["l2"]
    e16 = flows.poiseuille_plane(height=16, tau=1.0, collision="bgk")["l2"]
    assert 3.0 < e8 / e16 < 5.5


def test_square_duct_trt_accuracy_and_order():
    e8 = flows.square_duct(width=8, tau=1.0)["l2"]
    e16 = flows.square_duct(width=16, tau=1.0)["l2"]
    assert e16 < 0.01
    assert 3.0 < e8 / e16 < 6.0


def test_fp16_storage_poiseuille():
    r = flows.poiseuille_plane(height=16, tau=0.8, precision="fp16", tol=1e-3)
    assert r["l2"] < 0.03


def test_fp16_round_to_nearest_stagnates(monkeypatch):
    """Why fp16 storage rounds stochastically: round-to-nearest (the kernel's speed probe,
    StepConfig.fp16_rounding) freezes the profile percents off; the dither does not."""
    orig = lbm.FluidModel.step_config
    monkeypatch.setattr(lbm.FluidModel, "step_config",
                        lambda self, macro=False: dataclasses.replace(orig(self, macro), fp16_rounding="nearest"))
    nearest = flows.poiseuille_plane(height=16, tau=0.8, precision="fp16", tol=1e-3)["l2"]
    monkeypatch.setattr(lbm.FluidModel, "step_config", orig)
    stochastic = flows.poiseuille_plane(height=16, tau=0.8, precision="fp16", tol=1e-3)["l2"]
    assert nearest > 0.01 and nearest > 10.0 * stochastic, (nearest, stochastic)
    with pytest.raises(ValueError, match="fp16_rounding"):
        make_step_kernel(dataclasses.replace(orig(lbm.FluidModel(shape=(4, 4, 4))), fp16_rounding="floor"))


def test_fp64_poiseuille_exact():
    r = flows.poiseuille_plane(height=16, tau=0.8, precision="fp64", tol=1e-12)
    assert r["l2"] < 1e-7


# --- tau dependence of permeability ------------------------------------------------------
def test_trt_permeability_independent_of_tau_bgk_not():
    ks = {c: [flows.sc_array_bounce_back(n=12, tau=t, collision=c, precision="fp64", tol=1e-9)["permeability"]
              for t in (0.6, 1.0, 2.0)] for c in ("trt", "bgk")}
    spread = {c: (max(v) - min(v)) / np.mean(v) for c, v in ks.items()}
    assert spread["trt"] < 0.01, ks
    assert spread["bgk"] > spread["trt"]
    assert spread["bgk"] > 0.2  # BGK's permeability moves by tens of percent over this tau range


# --- conservation ------------------------------------------------------------------------
@pytest.mark.parametrize("precision,tol", [("fp32", 1e-6), ("fp64", 1e-12)])
def test_mass_conservation_closed_box(precision, tol, device):
    r = flows.mass_conservation_closed_box(precision=precision, n=12, steps=1000, device=device)
    assert r["rel_drift"] < tol


# --- CPU slab threading ------------------------------------------------------------------
@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_slab_launch_bit_identical(precision):
    n = 10
    solid = flows.sphere_mask(n, 3.0)
    m = FluidModel(shape=(n, n, n), tau=0.9, precision=precision, solid=solid, body_force=(1e-5, 0, 0),
                   device="cpu")  # the slabs are CPU threads: this test is the CPU's own
    rng = np.random.default_rng(2)
    u0 = rng.uniform(-0.01, 0.01, size=(n, n, n, 3))
    results = []
    for threads in (1, 2, 3):
        s = FluidSolver(m, threads=threads)
        out = s.run(m.state(u=u0), m.state(), 25)
        results.append(out.f.numpy().copy())
        s.close()
    assert np.array_equal(results[0], results[1])
    assert np.array_equal(results[0], results[2])


@pytest.mark.parametrize("precision", ["fp32", "fp16", "fp64"])
def test_bounce_slots_match_the_pulled_bounce_back(precision, device):
    """Fixed solids: a population heading into a solid node is stored in that node's slot, where the
    next step's pull reads its bounce-back (FluidSolver(bounce_slots=True), an option) instead of the
    pull choosing the cell's own opposite population by the link mask.  Both give the fluid cells'
    populations bit for bit: a sphere, a solid slab across the periodic x boundary, walls on y,
    pressure faces on z, a body force, and a non-uniform start whose slots the first step primes.
    Skipping the priming, or a write to f without mark_modified, changes the result."""
    n = 10
    solid = flows.sphere_mask(n, 3.0)
    solid[2:5, :, 0] = True  # (z, y, x): solid cells on x = 0 beside x = n - 1 through the periodic wrap
    rng = np.random.default_rng(5)
    u0 = rng.uniform(-0.01, 0.01, size=(n, n, n, 3))

    def run(bounce_slots, prime=True, poke=False):
        m = FluidModel(shape=(n, n, n), tau=0.9, precision=precision, solid=solid, periodic=(True, False, False),
                       bc_axis=2, bc_low="pressure", bc_high="pressure", rho_low=1.003, rho_high=0.997,
                       body_force=(1e-5, 0, 0), device=device)
        s = FluidSolver(m, threads=2, bounce_slots=bounce_slots)
        a, b = m.state(u=u0), m.state()
        if not prime:
            a._bounce_token = s._token  # pretend a step wrote the slots
        for i in range(20):
            s.step(a, b, macro=(i == 19))
            a, b = b, a
            if poke and i == 9:
                f = a.f.numpy()
                f[:, ~solid.reshape(-1)] *= 0.5
                a.f.assign(f)
                if poke == "marked":
                    a.mark_modified()
        s.close()
        return s.bounce_slots, a.f.numpy()[:, ~solid.reshape(-1)].copy()

    on, f_slots = run(True)
    off, f_pull = run(False)
    assert on and not off
    assert np.abs(f_pull).max() > 1e-4
    np.testing.assert_array_equal(f_slots, f_pull)
    assert not np.array_equal(run(True, prime=False)[1], f_pull)
    np.testing.assert_array_equal(run(True, poke="marked")[1], run(False, poke="marked")[1])
    assert not np.array_equal(run(True, poke="unmarked")[1], run(False, poke="unmarked")[1])


@pytest.mark.parametrize("precision", ["fp32", "fp16", "fp64"])
def test_fluid_storage_matches_the_lattice_storage(precision, device, on_cpu):
    """FluidModel(storage="fluid") keeps the populations of the fluid cells only (FluidLayout: column
    r = the r-th fluid cell), finding each pulled node's column from per-row bitmask words.  Over
    a sphere, a solid slab across the periodic x boundary, walls on y (or x), pressure faces on z, a
    body force and a non-uniform start, on rows of one 32-cell word and of two, it gives the lattice storage's populations, ρ, u and totals bit
    for bit, with one CPU slab or three; its f has only the fluid columns; f_lattice/set_f_lattice
    round-trip, and f_numpy reads the rest equilibrium in solid cells."""
    rng = np.random.default_rng(5)
    # rows of one word; and of two, whose x ∓ 1 cross a word boundary, with walls on x or on y
    for nx, periodic in ((10, (True, False, False)), (37, (False, True, False)), (64, (True, False, False))):
        n = 10
        solid = np.zeros((n, n, nx), dtype=bool)
        solid[:, :, :10] = flows.sphere_mask(n, 3.0)
        solid[2:5, :, 0] = True  # (z, y, x): solid cells on x = 0 beside x = nx - 1 through the periodic wrap
        solid[7, 3, 4:9] = True  # a lone solid run inside a row
        if nx > 32:
            solid[:, :, 10:] = rng.random((n, n, nx - 10)) < 0.3  # solid and fluid on both sides of x = 32
            solid[5, :, nx - 1] = True  # and on x = nx - 1 beside x = 0
        fluid = ~solid.reshape(-1)
        u0 = rng.uniform(-0.01, 0.01, size=(n, n, nx, 3))

        def run(storage, threads):
            m = FluidModel(shape=(nx, n, n), tau=0.9, precision=precision, solid=solid, periodic=periodic,
                           bc_axis=2, bc_low="pressure", bc_high="pressure", rho_low=1.003, rho_high=0.997,
                           body_force=(1e-5, 0, 0), device=device, storage=storage)
            s = FluidSolver(m, threads=threads)
            a, b = m.state(u=u0), m.state()
            for i in range(20):
                s.step(a, b, macro=(i == 19))
                a, b = b, a
            s.close()
            return m, a, s.totals(a)

        m_l, lat, tot_l = run("lattice", 2)
        assert np.abs(lat.f.numpy()[:, fluid]).max() > 1e-4  # the flow is not at rest
        for threads in (1, 3):
            m_f, flu, tot_f = run("fluid", threads)
            assert flu.f.shape == (19, int(fluid.sum()))
            # (on a GPU the two storages' kernels are compiled apart, and nvcc fuses their multiply-adds in
            # its own way: the same sums to the rounding of a reordered sum; the totals are atomic sums)
            tol = reorder_tolerance(precision, 20, 19)
            assert_same_or_close(flu.f.numpy(), lat.f.numpy()[:, fluid], on_cpu, tol, "f")
            assert_same_or_close(flu.rho.numpy(), lat.rho.numpy(), on_cpu, tol, "rho")
            assert_same_or_close(flu.u.numpy(), lat.u.numpy(), on_cpu, tol, "u")
            n_cells = int(fluid.sum())
            assert_same_or_close(tot_f[0], tot_l[0], on_cpu, n_cells * EPS["fp64"] * 4, "mass")
            assert_same_or_close(tot_f[1], tot_l[1], on_cpu, n_cells * EPS["fp64"] * 4 + tol, "momentum")
    dense = flu.f_lattice()
    np.testing.assert_array_equal(dense[:, fluid], flu.f.numpy())
    assert not dense[:, ~fluid].any()
    np.testing.assert_allclose(flu.f_numpy().reshape(19, -1)[:, ~fluid],
                               np.broadcast_to(np.asarray(lbm.W)[:, None], (19, int((~fluid).sum()))))
    other = m_f.state()
    other.set_f_lattice(lat.f.numpy())
    np.testing.assert_array_equal(other.f.numpy(), lat.f.numpy()[:, fluid])


def test_fluid_layout_columns_and_bad_storage(device):
    """The layout's row words give each fluid cell its column (rank in lattice order) and say which
    cells are solid, on a row longer than one 32-bit word (the last word part padding); a model
    without fixed solids, or with moving ones, has no fluid storage."""
    from warp_lbmdem.errors import SceneError
    from warp_lbmdem.kernels.collide_stream import ROW_PREFIX_SHIFT

    rng = np.random.default_rng(1)
    solid = rng.random((3, 4, 70)) < 0.4
    flat = solid.reshape(-1)
    ranks = np.cumsum(~flat) - 1
    lay = lbm.FluidLayout(solid, device)
    assert lay.words == 3 and lay.count == int((~solid).sum())
    words = lay.row_words.numpy()
    cells = list(rng.integers(0, solid.size, size=300)) + [np.ravel_multi_index((1, 2, x), solid.shape)
                                                           for x in (0, 31, 32, 63, 64, 69)]
    for cell in cells:
        z, y, x = np.unravel_index(cell, solid.shape)
        w = int(words[(z * 4 + y) * 3 + x // 32])
        mask, prefix = w & 0xFFFFFFFF, w >> ROW_PREFIX_SHIFT
        assert int(lay.mask_numpy[(z * 4 + y) * 3 + x // 32]) == mask
        assert bool(mask >> (x % 32) & 1) == (not flat[cell])
        if x // 32 == 2:
            assert mask >> 6 == 0  # padding past x = 69 is never fluid
        if not flat[cell]:
            assert prefix + bin(mask & ((1 << (x % 32)) - 1)).count("1") == ranks[cell]
            assert lay.cells_numpy[ranks[cell]] == cell
    with pytest.raises(SceneError, match="fixed solid flags"):
        FluidSolver(FluidModel(shape=(8, 8, 8), storage="fluid", device=device))
    with pytest.raises(SceneError, match="moving_solids"):
        FluidModel(shape=(8, 8, 8), storage="fluid", psm=True, moving_solids=True, device=device)
    with pytest.raises(SceneError, match="storage must be one of"):
        FluidModel(shape=(8, 8, 8), storage="sparse", device=device)


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_flat_index_matches_the_2d_index(monkeypatch, precision, device):
    """Lattices of 2^31 / 19 cells or more address populations through Warp's 2-D index
    (StepConfig.flat_index off); on a small lattice both paths give the same populations bit for
    bit, here with solids, a body force and pressure faces."""
    n = 10
    solid = flows.sphere_mask(n, 3.0)

    def run():
        m = FluidModel(shape=(n, n, n), tau=0.9, precision=precision, solid=solid, periodic=(True, True, False),
                       bc_axis=2, bc_low="pressure", bc_high="pressure", rho_low=1.003, rho_high=0.997,
                       body_force=(1e-5, 0, 0), device=device)
        s = FluidSolver(m, threads=1)
        out = s.run(m.state(), m.state(), 25)
        f = out.f.numpy().copy()
        s.close()
        return m.step_config().flat_index, f

    was_flat, flat = run()
    orig = lbm.FluidModel.step_config
    monkeypatch.setattr(lbm.FluidModel, "step_config",
                        lambda self, macro=False: dataclasses.replace(orig(self, macro), flat_index=False))
    was_flat2, wide = run()
    assert was_flat and not was_flat2
    assert np.abs(flat).max() > 1e-4
    np.testing.assert_array_equal(wide, flat)


@pytest.mark.parametrize("cfg", [dict(psm=True), dict(psm=True, moving_solid=True),
                                 dict(psm=True, fixed_grains=True, exchange=False, solid=True, mask=True)])
def test_fp16_kernel_builds_with_grains(cfg, device):
    """fp16 storage with partially saturated cells of moving, spinning and fixed grains compiles (a
    name shared by the rounding and the grain-velocity code once broke the moving configurations)."""
    from warp_lbmdem.kernels.collide_stream import StepConfig

    kernel = make_step_kernel(StepConfig(precision="fp16", **cfg))
    exe = kernel.module.load(wp.get_device(device))
    assert exe is not None and exe.get_kernel_hooks(kernel).forward  # compiled, with an entry point


# --- stability at the extremes -----------------------------------------------------------
@pytest.mark.parametrize("tau", [0.5 + 1e-3, 0.51, 0.6, 1.0, 2.0, 5.0, 10.0])
def test_poiseuille_extreme_tau_is_accurate(tau, device):
    """TRT (Λ = 3/16 puts the bounce-back walls half-way exactly) stays stable and accurate from τ just above
    1/2 (ν = 3e-4: the slowest case, about 3e5 steps to steady) to τ = 10: no StabilityError, no
    ConvergenceError within max_steps, the profile within 0.1 % (measured: about 1e-4 near 1/2)."""
    height = 8 if tau < 0.55 else 16
    r = flows.poiseuille_plane(height=height, tau=tau, collision="trt", precision="fp32", tol=1e-7,
                               max_steps=400000, device=device)
    assert np.all(np.isfinite(r["u"]))
    assert r["l2"] < 1e-3, f"tau={tau}: l2={r['l2']}"


@pytest.mark.parametrize("tau", [0.5, 0.4, 0.0, -1.0])
def test_tau_at_or_below_half_rejected_before_any_step(tau, device):
    with pytest.raises(StabilityError, match="tau"):
        FluidModel(shape=(4, 4, 4), tau=tau, device=device)
    with pytest.raises(StabilityError, match="tau"):
        LatticeUnits.from_grain(1e-3, 10, tau=tau)


def test_mach_0_2_flow_raises():
    with pytest.raises(StabilityError, match="Mach|Ma"):
        flows.poiseuille_plane(height=16, tau=0.8, u_max=0.2 * math.sqrt(1 / 3))
    units = LatticeUnits.from_grain(0.75e-3, 12, nu=1e-6, tau=1.0)
    with pytest.raises(StabilityError, match="Mach"):
        units.check_mach(0.2 * units.velocity_scale / math.sqrt(3))
    with pytest.warns(UserWarning, match="Mach"):
        units.check_mach(0.07 * units.velocity_scale / math.sqrt(3))


def test_guard_catches_runaway_velocity_with_step_and_cell(device):
    # a body force far too large: the velocity passes Ma 0.3 and the guard must stop the run
    m = FluidModel(shape=(4, 8, 1), tau=0.8, periodic=(True, False, True), body_force=(5e-3, 0, 0), device=device)
    s = FluidSolver(m)
    with pytest.raises(StabilityError) as ei:
        s.run(m.state(), m.state(), 20000, check_interval=50)
    assert ei.value.step is not None and ei.value.cell is not None


def test_guard_catches_nan(device):
    m = FluidModel(shape=(6, 6, 6), tau=0.8, device=device)
    s = FluidSolver(m)
    a = m.state()
    f = a.f.numpy()
    f[3, 100] = np.nan
    a.f.assign(f)
    with pytest.raises(StabilityError, match="non-finite"):
        s.run(a, m.state(), 10, check_interval=5)


def test_units_conversion_roundtrip():
    u = LatticeUnits.from_grain(0.75e-3, 12, nu=1e-6, tau=1.0)
    assert u.dx == pytest.approx(62.5e-6)
    assert u.dt == pytest.approx((1.0 - 0.5) / 3.0 * u.dx**2 / 1e-6)
    assert u.dt == pytest.approx(6.5e-4, rel=0.01)  # SPEC.md §3 example
    assert u.velocity_to_physical(u.velocity_to_lattice(0.01)) == pytest.approx(0.01)
    assert u.force_scale == pytest.approx(1000.0 * u.dx**4 / u.dt**2)
    # a pressure difference becomes the density difference 3 Δp (p = ρ c_s²)
    assert u.density_difference_for_pressure(u.pressure_scale) == pytest.approx(3.0)


def test_changed_parameters_take_effect_between_steps(device):
    # the solver reuses recorded launches: a body force changed between steps must be used
    m = FluidModel(shape=(2, 8, 1), tau=1.0, periodic=(True, False, True), body_force=(1e-6, 0, 0), device=device)
    s = FluidSolver(m)
    a, b = m.state(), m.state()
    out = s.run(a, b, 3000)
    u1 = out.velocity_numpy()[0, :, 0, 0].copy()
    m.body_force = (2e-6, 0.0, 0.0)
    other = b if out is a else a
    out = s.run(out, other, 3000)
    u2 = out.velocity_numpy()[0, :, 0, 0]
    assert np.allclose(u2, 2.0 * u1, rtol=1e-3)


@pytest.mark.parametrize("precision", ["fp16", "fp32", "fp64"])
def test_a_uniform_state_is_the_lattice_wide_build_bit_for_bit(precision, device):
    """FluidModel.state(rho, u) of scalars fills the 19 stored values of one cell on the device (no host copy
    of the lattice); they are the per-cell build's populations and fields bit for bit, with lattice and
    fluid storage, at rest and moving (where the fluid storage's solid cells read ρ = 1, u = 0)."""
    rng = np.random.default_rng(1)
    solid = rng.random((6, 7, 9)) < 0.3
    for storage in ("lattice", "fluid"):
        m = FluidModel(shape=(9, 7, 6), tau=0.8, precision=precision, solid=solid, periodic=(True, True, True),
                       device=device, storage=storage)
        for rho, u in ((1.0, (0.0, 0.0, 0.0)), (1.003, (0.01, -0.02, 0.005))):
            a = m.state(rho=rho, u=u)
            b = m.state(rho=np.full((6, 7, 9), rho), u=np.broadcast_to(np.array(u), (6, 7, 9, 3)).copy())
            for k in ("f", "rho", "u"):
                np.testing.assert_array_equal(getattr(a, k).numpy(), getattr(b, k).numpy(), err_msg=f"{storage} {k}")
