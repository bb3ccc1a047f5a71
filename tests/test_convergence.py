"""Tests of warp_lbmdem.convergence and warp_lbmdem.prolong (pure numpy: no Warp, fast)."""

import json
import math

import numpy as np
import pytest

from warp_lbmdem.convergence import (
    PowerLaw,
    convergence_study,
    discretisation_estimate,
    fit_power_law,
    gci,
    linear_resolution,
    observed_order,
    richardson,
)
from warp_lbmdem.prolong import prolong_field


# --------------------------------------------------------------------------------------
# Celik et al. (2008), Table 1, first column: φ = dimensionless reattachment length,
# N1, N2, N3 = 18000, 8000, 4500 cells of a 2-D grid, so h ∝ N^(−1/2), r21 = 1.5,
# r32 = 1.333; φ1, φ2, φ3 = 6.063, 5.972, 5.863.  Published: p = 1.53,
# φ_ext^21 = 6.1685, e_a^21 = 1.5 %, e_ext^21 = 1.71 %, GCI_fine^21 = 2.17 %.
# --------------------------------------------------------------------------------------

def test_celik_2008_table1_reattachment_length():
    N = linear_resolution([18000, 8000, 4500], dim=2)
    f = [6.063, 5.972, 5.863]
    o = observed_order(N, f)
    assert o.r21 == pytest.approx(1.5) and o.r32 == pytest.approx(1.333, abs=1e-3)
    assert o.convergence == "monotonic" and o.monotonic and o.reason == ""
    assert round(o.p, 2) == 1.53
    s = convergence_study(N, f)
    assert s.p_source == "observed" and s.safety == 1.25
    assert s.f_ext == pytest.approx(6.1685, abs=5e-5)
    assert s.e_a == pytest.approx(0.015, abs=5e-4)          # 1.5 %
    assert s.e_ext == pytest.approx(0.0171, abs=5e-5)       # 1.71 %
    assert s.gci_fine == pytest.approx(0.0217, abs=1e-4)    # 2.17 % (2.175 unrounded)
    assert s.levels[0] == pytest.approx(math.sqrt(18000))   # finest first
    assert s.values == [6.063, 5.972, 5.863]


# --------------------------------------------------------------------------------------
# Hand-worked example: f = 1 + 0.5 N^−2 at N = 8, 12, 16.
#   level 1 = N 16: f1 = 1 + 0.5/256 = 513/512;  f2 = 1 + 0.5/144 = 289/288;
#   f3 = 1 + 0.5/64 = 129/128.   r21 = 16/12 = 4/3, r32 = 12/8 = 3/2.
#   ε21 = f2 − f1 = 0.5 (1/144 − 1/256) = 7/4608;  ε32 = 0.5 (1/64 − 1/144) = 5/1152.
#   At p = 2: ln|ε32/ε21| = ln(20/7); q = ln((16/9 − 1)/(9/4 − 1)) = ln((7/9)/(5/4)) = ln(28/45);
#   (ln(20/7) + ln(28/45))/ln(4/3) = ln(16/9)/ln(4/3) = 2  ⇒ p = 2 exactly.
#   f_ext = (16/9 · 513/512 − 289/288)/(7/9) = 1.
#   e_a = (7/4608)/(513/512) = 7/4617;  GCI = 1.25 · (7/4617)/(7/9) = 11.25/4617 = 5/2052.
#   e_ext = |1 − 513/512| / 1 = 1/512.  Band = f1 (1 ∓ 5/2052).
#   Asymptotic ratio GCI23/(r21^p GCI12) = f1/f2 = (513/512)/(289/288) = 0.99848...
# --------------------------------------------------------------------------------------

def test_hand_worked_power_law_example():
    N = [8, 12, 16]
    f = [1 + 0.5 * n ** -2 for n in N]
    o = observed_order(N, f)
    assert o.p == pytest.approx(2.0, abs=1e-10)
    assert o.eps21 == pytest.approx(7 / 4608, rel=1e-12) and o.eps32 == pytest.approx(5 / 1152, rel=1e-12)
    assert richardson(N, f, 2.0) == pytest.approx(1.0, abs=1e-14)
    g = gci(N, f, 2.0)
    assert g.e_a == pytest.approx(7 / 4617, rel=1e-12)
    assert g.safety == 1.25
    assert g.gci_fine == pytest.approx(5 / 2052, rel=1e-12)
    f1 = 513 / 512
    assert g.band_low == pytest.approx(f1 * (1 - 5 / 2052), rel=1e-14)
    assert g.band_high == pytest.approx(f1 * (1 + 5 / 2052), rel=1e-14)
    s = convergence_study(N, f)
    assert s.p == pytest.approx(2.0, abs=1e-10) and s.f_ext == pytest.approx(1.0, abs=1e-12)
    assert s.e_ext == pytest.approx(1 / 512, rel=1e-9)
    assert s.gci_fine == pytest.approx(5 / 2052, rel=1e-9)
    assert s.asymptotic_ratio == pytest.approx((513 / 512) / (289 / 288), rel=1e-9)
    assert s.asymptotic and s.convergence == "monotonic"
    # r21 = 4/3 and r32 = 3/2 are both above Celik's 1.3: no remark at all
    assert s.warnings == []
    m = fit_power_law(N, f)
    assert (m.k_inf, m.a, m.p) == pytest.approx((1.0, 0.5, 2.0), abs=1e-9)


@pytest.mark.parametrize("p_true", [1.0, 2.0, 3.0])
def test_synthetic_power_law_non_integer_ratios(p_true):
    k_inf, a = 2.5e-11, -3.7e-11
    N = np.array([9.0, 12.3, 17.1, 23.9])       # ratios 1.367, 1.390, 1.398
    f = k_inf + a * N ** -p_true
    rng = np.random.default_rng(1)
    perm = rng.permutation(N.size)               # input order does not matter
    s = convergence_study(N[perm], f[perm], expected_order=p_true)
    assert s.levels == sorted(N.tolist(), reverse=True)
    assert s.p == pytest.approx(p_true, abs=1e-8)
    assert s.p_triplets == pytest.approx([p_true, p_true], abs=1e-8)
    assert s.f_ext_triplets == pytest.approx([k_inf, k_inf], rel=1e-8)
    assert s.f_ext == pytest.approx(k_inf, rel=1e-10)
    assert s.e_ext == pytest.approx(abs(f[-1] - k_inf) / k_inf, rel=1e-6)
    assert s.band_low <= k_inf <= s.band_high
    assert s.asymptotic, s.warnings
    m = fit_power_law(N, f)
    assert m.k_inf == pytest.approx(k_inf, rel=1e-10)
    assert m.a == pytest.approx(a, rel=1e-6) and m.p == pytest.approx(p_true, abs=1e-8)
    assert m(N) == pytest.approx(f, rel=1e-10)


def test_oscillatory_is_flagged():
    # finest first: 1.00, 0.99, 1.02 → ε21 = −0.01, ε32 = +0.03: s < 0, |ε32| > |ε21| (converging)
    N, f = [20, 14, 10], [1.00, 0.99, 1.02]
    o = observed_order(N, f)
    assert o.s == -1 and o.monotonic is False and o.convergence == "oscillatory"
    assert math.isfinite(o.p) and o.p > 0
    s = convergence_study(N, f)
    assert s.convergence == "oscillatory" and not s.asymptotic
    assert any("oscillatory" in w for w in s.warnings)
    assert fit_power_law(N, f).reason and math.isnan(fit_power_law(N, f).k_inf)


def test_divergence_is_flagged():
    # the change grows with refinement: ε21 = −0.04, ε32 = −0.01
    s = convergence_study([20, 14, 10], [1.0, 1.04, 1.05])
    assert "divergence" in s.convergence and not s.asymptotic
    assert s.p_source == "expected" and s.safety == 3.0
    assert any("divergence" in w for w in s.warnings)


def test_two_levels_uses_expected_order_and_fs3():
    N, f = [10, 15], [1.02, 1.01]
    s = convergence_study(N, f, expected_order=2.0)
    assert s.p == 2.0 and s.p_source == "expected" and math.isnan(s.p_observed)
    assert s.safety == 3.0 and not s.asymptotic
    assert any("two levels" in w for w in s.warnings)
    # by hand: r = 1.5, r^2 − 1 = 1.25, e_a = 0.01/1.01, GCI = 3 e_a/1.25
    assert s.gci_fine == pytest.approx(3 * (0.01 / 1.01) / 1.25, rel=1e-12)
    assert s.f_ext == pytest.approx((2.25 * 1.01 - 1.02) / 1.25, rel=1e-12)
    assert gci(N, f, 2.0).safety == 3.0
    assert gci(N, f, 2.0, safety=1.25).gci_fine == pytest.approx(1.25 * (0.01 / 1.01) / 1.25)


def test_flat_and_zero_differences():
    o = observed_order([10, 14, 20], [0.7, 0.7, 0.7])
    assert math.isnan(o.p) and o.convergence == "flat" and o.reason
    s = convergence_study([10, 14, 20], [0.7, 0.7, 0.7])
    assert s.gci_fine == 0.0 and s.f_ext == 0.7 and s.band_low == s.band_high == 0.7
    assert not s.asymptotic and any("flat" in w for w in s.warnings)
    m = fit_power_law([10, 14, 20], [0.7, 0.7, 0.7])
    assert m.a == 0.0 and discretisation_estimate(12, m) == 0.0
    for f in ([1.0, 1.0, 1.1], [1.0, 1.1, 1.1]):        # N = 20, 14, 10 finest first
        o = observed_order([20, 14, 10], f)
        assert math.isnan(o.p) and o.convergence == "undetermined" and o.reason
        s = convergence_study([20, 14, 10], f)
        assert s.p_source == "expected" and not s.asymptotic and math.isfinite(s.gci_fine)


def test_iteration_non_convergence_is_clean():
    # very unequal ratios (r21 = 1.11, r32 = 9): the plain fixed-point iteration does not converge
    N = [100.0, 90.0, 10.0]
    f = [1 + n ** -2 for n in N]
    o = observed_order(N, f, max_iter=50, fallback=False)
    assert math.isnan(o.p) and "did not converge" in o.reason and o.convergence == "undetermined"
    o = observed_order(N, f)
    assert o.p == pytest.approx(2.0, abs=1e-8) and "bracketing" in o.reason


def test_asymptotic_ratio_on_exact_power_law():
    N = np.array([11.0, 15.0, 21.0])
    f = 1.0 + 0.3 * N ** -2.0
    s = convergence_study(N, f)
    assert s.asymptotic_ratio == pytest.approx(f[-1] / f[-2], rel=1e-9)   # = f1/f2
    assert s.asymptotic_ratio == pytest.approx(1.0, abs=2e-3)
    assert s.asymptotic_ratio_expected == pytest.approx(s.asymptotic_ratio, rel=1e-9)


def test_band_covers_k_inf_and_order_check():
    k_inf = 4.2e-10
    N = np.array([6.0, 9.0, 13.5])
    s2 = convergence_study(N, k_inf * (1 + 0.8 * N ** -2.0))
    assert s2.band_low <= k_inf <= s2.band_high and s2.asymptotic
    s07 = convergence_study(N, k_inf * (1 + 0.8 * N ** -0.7), expected_order=2.0)
    assert s07.p == pytest.approx(0.7, abs=1e-8)
    assert not s07.asymptotic
    assert any("outside" in w for w in s07.warnings)
    # with the bounds as parameters it can be accepted
    assert convergence_study(N, k_inf * (1 + 0.8 * N ** -0.7), expected_order=2.0,
                             order_bounds=(0.3, 1.5), ratio_tol=0.5).asymptotic
    # the expected-order ratio is the discriminating one there
    assert abs(s07.asymptotic_ratio_expected - 1) > abs(s07.asymptotic_ratio - 1)


def test_four_levels_triplet_spread_flagged():
    N = np.array([6.0, 9.0, 13.5, 20.25])
    f = 1.0 + 2.0 * N ** -1.0 + 40.0 * N ** -3.0      # order changes across the levels
    s = convergence_study(N, f, expected_order=1.0, p_spread_tol=0.2)
    assert len(s.p_triplets) == 2 and len(s.triplet_levels) == 2
    assert s.triplet_levels[0] == [20.25, 13.5, 9.0]
    assert abs(s.p_triplets[0] - s.p_triplets[1]) > 0.2
    assert s.p == pytest.approx(s.p_triplets[0])        # three finest
    assert not s.asymptotic and any("triplets" in w for w in s.warnings)


def test_as_dict_json_and_power_law_roundtrip():
    N = np.array([8.0, 11.0, 16.0])
    f = 3.0 - 2.0 * N ** -1.5
    s = convergence_study(N, f)
    d = s.as_dict()
    text = json.dumps(d)                                # NaN allowed, numpy types gone
    back = json.loads(text)
    assert back["p"] == pytest.approx(1.5) and isinstance(back["warnings"], list)
    assert all(type(v) in (float, str, bool, list) for v in d.values())
    model = s.power_law()
    assert model.k_inf == pytest.approx(3.0) and model.p == pytest.approx(1.5)
    # discretisation_estimate: e(N) = a N^-p / k(N) = (k(N) − k_inf)/k(N)
    e = discretisation_estimate(10.0, model.as_dict())
    k10 = 3.0 - 2.0 * 10 ** -1.5
    assert e == pytest.approx((k10 - 3.0) / k10, rel=1e-8)
    arr = discretisation_estimate(np.array([10.0, 20.0]), model)
    assert arr.shape == (2,) and abs(arr[1]) < abs(arr[0])
    assert discretisation_estimate(10.0, {"k_inf": 1.0, "a": 2.0, "p": 1.0}) == pytest.approx(0.2 / 1.2)
    with pytest.raises(TypeError):
        discretisation_estimate(10.0, (1.0, 2.0, 1.0))
    assert isinstance(fit_power_law(N, f), PowerLaw)


def test_input_validation():
    with pytest.raises(ValueError):
        convergence_study([10], [1.0])
    with pytest.raises(ValueError):
        convergence_study([10, 10, 20], [1.0, 1.1, 1.2])
    with pytest.raises(ValueError):
        observed_order([10, 20], [1.0, 1.1])
    assert math.isnan(richardson([10, 20], [1.0, 1.1], math.nan))


# --------------------------------------------------------------------------------------
# prolongation
# --------------------------------------------------------------------------------------

def _centres(n, origin, dx):
    return origin + (np.arange(n) + 0.5) * dx


def _grid(shape_xyz, origin, dx):
    x = _centres(shape_xyz[0], origin[0], dx)
    y = _centres(shape_xyz[1], origin[1], dx)
    z = _centres(shape_xyz[2], origin[2], dx)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")     # (nz, ny, nx)
    return X, Y, Z


def _lin(X, Y, Z):
    return 1.0 + 2.0 * X - 3.0 * Y + 0.5 * Z


def test_prolong_linear_exact_with_clamp():
    sc, oc, dc = (6, 5, 7), np.array([0.3, -0.2, 1.0]), 1.0
    sf, of, df = (17, 13, 19), np.array([0.25, -0.3, 0.9]), 0.37
    Xc, Yc, Zc = _grid(sc, oc, dc)
    vals = _lin(Xc, Yc, Zc)
    out = prolong_field(vals, oc, dc, sf, of, df, periodic=(False, False, False))
    assert out.shape == (sf[2], sf[1], sf[0])
    Xf, Yf, Zf = _grid(sf, of, df)

    def clip(A, a):
        return np.clip(A, oc[a] + 0.5 * dc, oc[a] + (sc[a] - 0.5) * dc)

    # exact in the interior, and clamped (edge values) outside the first/last centres
    np.testing.assert_allclose(out, _lin(clip(Xf, 0), clip(Yf, 1), clip(Zf, 2)), rtol=0, atol=1e-12)
    interior = ((Xf >= oc[0] + 0.5) & (Xf <= oc[0] + sc[0] - 0.5) & (Yf >= oc[1] + 0.5)
                & (Yf <= oc[1] + sc[1] - 0.5) & (Zf >= oc[2] + 0.5) & (Zf <= oc[2] + sc[2] - 0.5))
    assert interior.sum() > 100
    np.testing.assert_allclose(out[interior], _lin(Xf, Yf, Zf)[interior], atol=1e-12)
    # vector field: each component independently; float32 kept
    vec = np.stack([vals, 2 * vals, -vals], axis=-1).astype(np.float32)
    outv = prolong_field(vec, oc, dc, sf, of, df, periodic=(False, False, False))
    assert outv.shape == (sf[2], sf[1], sf[0], 3) and outv.dtype == np.float32
    np.testing.assert_allclose(outv[..., 1], 2 * out, rtol=1e-5, atol=1e-4)


def test_prolong_periodic_wrap():
    nx = 4
    vals = np.broadcast_to(np.arange(nx, dtype=float), (3, 2, nx)).copy()   # v = i along x
    # fine centres at x = 0.1 and 3.9 (origin 0.05, dx 0.1 → centres 0.1 ... 3.9)
    sf = (39, 2, 3)
    out = prolong_field(vals, (0, 0, 0), 1.0, sf, (0.05, 0.0, 0.0), (0.1, 1.0, 1.0),
                        periodic=(True, True, False))
    xf = 0.05 + (np.arange(39) + 0.5) * 0.1
    # x = 3.9: t = 3.4 between i = 3 (3) and i = 0 (0, wrapped), w = 0.4 → 1.8
    assert out[0, 0, -1] == pytest.approx(3 * 0.6 + 0 * 0.4)
    # x = 0.1: t = −0.4 → between i = 3 (wrapped, 3) and i = 0, weight 0.6 on i = 0 → 1.2
    assert xf[0] == pytest.approx(0.1)
    assert out[0, 0, 0] == pytest.approx(3 * 0.4)
    # interior linear
    inside = (xf >= 0.5) & (xf <= 3.5)
    np.testing.assert_allclose(out[1, 1, inside], xf[inside] - 0.5, atol=1e-12)
    # shifting the fine lattice by one period changes nothing; non-periodic does clamp
    out2 = prolong_field(vals, (0, 0, 0), 1.0, sf, (0.05 + nx, 0.0, 0.0), (0.1, 1.0, 1.0),
                         periodic=(True, True, False))
    np.testing.assert_allclose(out2, out, atol=1e-12)
    outc = prolong_field(vals, (0, 0, 0), 1.0, sf, (0.05, 0.0, 0.0), (0.1, 1.0, 1.0),
                         periodic=(False, True, False))
    assert outc[0, 0, -1] == pytest.approx(3.0) and outc[0, 0, 0] == pytest.approx(0.0)


def test_prolong_identity_and_refinement_by_two():
    rng = np.random.default_rng(0)
    vals = rng.random((4, 5, 6))
    same = prolong_field(vals, (0, 0, 0), 1.0, (6, 5, 4), (0, 0, 0), 1.0)
    np.testing.assert_allclose(same, vals, atol=1e-14)
    fine = prolong_field(vals, (0, 0, 0), 1.0, (12, 10, 8), (0, 0, 0), 0.5, periodic=(True, True, True))
    assert fine.shape == (8, 10, 12)
    # periodic refinement by 2 conserves the mean (the stencil weights are 1/4, 3/4 per axis)
    assert fine.mean() == pytest.approx(vals.mean(), rel=1e-12)


def test_prolong_weighted_recovers_constant_near_solid():
    sc = (8, 8, 8)
    Xc, Yc, Zc = _grid(sc, (0, 0, 0), 1.0)
    solid = (Xc - 4) ** 2 + (Yc - 4) ** 2 + (Zc - 4) ** 2 < 2.5 ** 2     # a grain
    wgt = (~solid).astype(float)
    u0 = np.array([0.01, -0.002, 0.03])
    u = np.where(solid[..., None], 0.0, u0)                              # u = 0 stored in solid
    rho = np.where(solid, 1.0, 1.02)                                     # ρ = 1 stored in solid
    sf = (24, 24, 24)
    out = prolong_field(u, (0, 0, 0), 1.0, sf, (0, 0, 0), 1 / 3, periodic=(True, True, True), weight=wgt)
    assert out.shape == (24, 24, 24, 3)
    # the grain (radius 2.5 coarse cells) is within fill reach: the constant is recovered everywhere
    np.testing.assert_allclose(out, np.broadcast_to(u0, out.shape), rtol=1e-12, atol=1e-15)
    r = prolong_field(rho, (0, 0, 0), 1.0, sf, (0, 0, 0), 1 / 3, periodic=(True, True, True), weight=wgt)
    np.testing.assert_allclose(r, 1.02, rtol=1e-12)
    # without the weight the solid drags the fluid next to the grain towards u = 0
    plain = prolong_field(u, (0, 0, 0), 1.0, sf, (0, 0, 0), 1 / 3, periodic=(True, True, True))
    Xf, Yf, Zf = _grid(sf, (0, 0, 0), 1 / 3)
    near = np.abs(np.sqrt((Xf - 4) ** 2 + (Yf - 4) ** 2 + (Zf - 4) ** 2) - 3.0) < 0.3
    assert near.any() and np.min(plain[near][:, 2]) < 0.9 * u0[2]
    # far inside a big solid block (beyond fill_passes) the value is 0
    big = np.zeros((8, 8, 8), bool)
    big[:, :, 1:7] = True
    ub = np.where(big[..., None], 0.0, u0)
    ob = prolong_field(ub, (0, 0, 0), 1.0, sf, (0, 0, 0), 1 / 3, periodic=(True, True, True),
                       weight=(~big).astype(float), fill_passes=1)
    xf = (np.arange(24) + 0.5) / 3
    assert np.all(ob[:, :, np.abs(xf - 4) < 1.0] == 0.0)
    np.testing.assert_allclose(ob[:, :, xf < 1.0], np.broadcast_to(u0, ob[:, :, xf < 1.0].shape), rtol=1e-12)


def test_prolong_large_is_vectorised_and_fast():
    import time
    v = np.random.default_rng(2).random((40, 40, 40, 3)).astype(np.float32)
    w = np.ones((40, 40, 40), np.float32)
    w[10:20, 10:20, 10:20] = 0
    t = time.perf_counter()
    out = prolong_field(v, (0, 0, 0), 1.0, (100, 100, 100), (0, 0, 0), 0.4, weight=w)
    assert out.shape == (100, 100, 100, 3) and np.isfinite(out).all()
    assert time.perf_counter() - t < 5.0
