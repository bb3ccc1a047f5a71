"""Grid convergence of a scalar result (the permeability k): observed order, Richardson, GCI.

Pure numpy + math: no Warp, safe to import anywhere (post-processing, reports, tests).

Grid Convergence Index
======================

A scalar ``f`` (here the permeability k, in any unit: the relative quantities below do not
depend on it) is computed at several resolutions ``N`` (cells per grain diameter, so the
grid spacing is h ∝ 1/N and the refinement ratio between two levels is r = N_fine/N_coarse
= h_coarse/h_fine).  The procedure is Roache's Grid Convergence Index as standardised by

* Celik, Ghia, Roache, Freitas, Coleman & Raad (2008), "Procedure for estimation and
  reporting of uncertainty due to discretization in CFD applications",
  J. Fluids Eng. 130, 078001 (the ASME/JFE editorial policy statement);
* ASME V&V 20-2009, *Standard for Verification and Validation in Computational Fluid
  Dynamics and Heat Transfer*, section 5 (same procedure, same notation);
* Roache (1994), J. Fluids Eng. 116, 405–413 and Roache (1998), *Verification and
  Validation in Computational Science and Engineering*, Hermosa (Fs, asymptotic check).

Conventions (Celik's numbering): **level 1 is the finest**.  Every function accepts the
levels in any order and sorts them finest first (largest N first); the results list them
in that order too.  With h ∝ 1/N,

    r21 = N1/N2,  r32 = N2/N3,  ε21 = f2 − f1,  ε32 = f3 − f2,  s = sign(ε32/ε21)

and the observed (apparent) order p solves, by fixed-point iteration (Celik eqs. 5a–c),

    p = |ln|ε32/ε21| + q(p)| / ln r21,   q(p) = ln((r21^p − s)/(r32^p − s)).

Then (Celik eqs. 6–8, with the safety factor Fs of Roache)

    f_ext   = (r21^p f1 − f2)/(r21^p − 1)                Richardson extrapolation
    e_a     = |(f1 − f2)/f1|                             approximate relative error
    e_ext   = |(f_ext − f1)/f_ext|                       extrapolated relative error
    GCI_fine = Fs e_a/(r21^p − 1),  Fs = 1.25 (≥ 3 levels) or 3.0 (2 levels)

and the band [f1 − GCI_fine |f1|, f1 + GCI_fine |f1|] in the units of f.  Roache's
asymptotic-range check is GCI23/(r21^p GCI12) ≈ 1, with GCI23 = Fs |(f2 − f3)/f2|/(r32^p − 1).
Note: with exactly three levels and the order p *observed* from those same levels, the
three values lie on k_inf + a N^−p exactly (monotonic case), so this ratio is exactly
f1/f2 — it tests only that the change between levels is small.  The discriminating tests
are the observed order against the formal one (``order_bounds``) and, with four or more
levels, the agreement of the orders from consecutive triplets (``p_spread_tol``); the
ratio computed with the *expected* order is reported too (``asymptotic_ratio_expected``).

Functions: :func:`observed_order`, :func:`richardson`, :func:`gci`,
:func:`convergence_study` (→ :class:`ConvergenceStudy`), :func:`fit_power_law`
(→ :class:`PowerLaw`), :func:`discretisation_estimate`, :func:`linear_resolution`.

The prolongation of a lattice field between resolutions is :mod:`warp_lbmdem.prolong`; the default
bed's measured convergence (the single-level estimate and the model correction) is
:mod:`warp_lbmdem.convergence_model`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "ObservedOrder",
    "GCIResult",
    "ConvergenceStudy",
    "PowerLaw",
    "observed_order",
    "richardson",
    "gci",
    "convergence_study",
    "fit_power_law",
    "discretisation_estimate",
    "linear_resolution",
]

FS_THREE_LEVELS = 1.25  #: Roache's safety factor with an observed order (≥ 3 levels)
FS_TWO_LEVELS = 3.0  #: Roache's safety factor with an assumed order (2 levels)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def _sorted_levels(N, f, minimum=2):
    """(N, f) as float arrays sorted finest first (N descending); validated."""
    N = np.asarray(N, dtype=np.float64).reshape(-1)
    f = np.asarray(f, dtype=np.float64).reshape(-1)
    if N.shape != f.shape:
        raise ValueError(f"N and f must have the same length, got {N.size} and {f.size}")
    if N.size < minimum:
        raise ValueError(f"need at least {minimum} levels, got {N.size}")
    if not (np.all(np.isfinite(N)) and np.all(N > 0)):
        raise ValueError(f"resolutions N must be finite and positive, got {N.tolist()}")
    if not np.all(np.isfinite(f)):
        raise ValueError(f"values f must be finite, got {f.tolist()}")
    order = np.argsort(-N, kind="stable")
    N, f = N[order], f[order]
    if np.any(np.diff(N) == 0):
        raise ValueError(f"resolutions N must be distinct, got {N.tolist()}")
    return N, f


def _rel(a, b):
    """|a − b|/|b|; 0 where a == b, nan where b == 0 ≠ a."""
    if a == b:
        return 0.0
    if b == 0:
        return math.nan
    return abs((a - b) / b)


def _log_rp_minus_s(x, s):
    """ln(e^x − s) for x = p ln r ≥ 0, s = ±1, without overflow (x may be large)."""
    if s > 0:
        if x <= 0:
            return -math.inf
        return math.log(math.expm1(x)) if x < 30.0 else x + math.log1p(-math.exp(-x))
    return x + math.log1p(math.exp(-x))


def _q(p, lr21, lr32, s):
    """Celik's q(p) = ln((r21^p − s)/(r32^p − s)); its p → 0 limit for s = +1."""
    if s > 0 and p * min(lr21, lr32) < 1e-12:
        return math.log(lr21 / lr32)
    return _log_rp_minus_s(p * lr21, s) - _log_rp_minus_s(p * lr32, s)


def _is_zero(eps, scale, zero_tol):
    return abs(eps) <= zero_tol * scale


# --------------------------------------------------------------------------------------
# observed order
# --------------------------------------------------------------------------------------

@dataclass
class ObservedOrder:
    """Result of :func:`observed_order`.

    p : observed order (nan if it cannot be determined; see ``reason``).
    convergence : ``"monotonic"``, ``"oscillatory"`` (s < 0), ``"monotonic divergence"`` /
        ``"oscillatory divergence"`` (the differences grow with refinement: the expression
        inside Celik's absolute value is negative, so p is not an order of convergence),
        ``"flat"`` (ε21 = ε32 = 0: no change at all), or ``"undetermined"``.
    monotonic : s > 0 (None when s is undefined, i.e. ε21 or ε32 = 0).
    s : sign(ε32/ε21) (0 when undefined).
    r21, r32, eps21, eps32 : Celik's quantities (level 1 finest).
    iterations : fixed-point iterations used.
    reason : empty when p is a converged solution of the iteration; else why p is nan
        (or how it was found when the plain iteration failed).
    """

    p: float
    convergence: str
    monotonic: bool | None
    s: float
    r21: float
    r32: float
    eps21: float
    eps32: float
    iterations: int = 0
    reason: str = ""

    @property
    def converging(self):
        """True for monotonic or oscillatory convergence with a finite p."""
        return math.isfinite(self.p) and self.convergence in ("monotonic", "oscillatory")


def _polish(p, g, steps=6):
    """A few secant-Newton steps on h(p) = p − g(p), kept only while |h| decreases (the
    fixed-point iteration converges linearly and stops ~tol/(1 − g') short of the root)."""
    h = p - g(p)
    for _ in range(steps):
        if h == 0:
            break
        dp = 1e-7 * max(1.0, p)
        slope = (dp - (g(p + dp) - g(p))) / dp
        if slope == 0 or not math.isfinite(slope):
            break
        p_new = p - h / slope
        h_new = p_new - g(p_new) if math.isfinite(p_new) and p_new >= 0 else math.inf
        if not abs(h_new) < abs(h):
            break
        p, h = p_new, h_new
    return p


def _solve_order(lr21, lr32, ln_ratio, s, tol, max_iter, fallback=True):
    """Fixed-point iteration of Celik eq. 5; bracketing fallback.  → (p, iterations, note)."""
    g = lambda p: abs(ln_ratio + _q(p, lr21, lr32, s)) / lr21  # noqa: E731
    p = abs(ln_ratio) / lr21  # the constant-ratio value (q = 0) as a start
    for it in range(1, max_iter + 1):
        p_new = g(p)
        if not math.isfinite(p_new) or p_new > 1e6:
            break
        if abs(p_new - p) <= tol * max(1.0, abs(p_new)):
            return _polish(p_new, g), it, ""
        p = p_new
    if not fallback:
        return math.nan, max_iter, f"fixed-point iteration for p did not converge in {max_iter} iterations"
    # Fixed point not reached (|g'| ≥ 1 happens for very unequal ratios, r32 > r21²):
    # look for a root of p − g(p) by scanning and bisection.
    grid = np.linspace(0.0, 50.0, 5001)
    h = np.array([pp - g(pp) for pp in grid])
    idx = np.flatnonzero(np.isfinite(h[:-1]) & np.isfinite(h[1:]) & (np.sign(h[:-1]) != np.sign(h[1:])))
    if idx.size == 0:
        return math.nan, max_iter, f"fixed-point iteration for p did not converge in {max_iter} iterations " \
                                   "and no root of p = g(p) was found in [0, 50]"
    a, b = grid[idx[0]], grid[idx[0] + 1]
    ha = a - g(a)
    for _ in range(200):
        m = 0.5 * (a + b)
        hm = m - g(m)
        if hm == 0 or b - a <= tol * max(1.0, m):
            break
        if np.sign(hm) == np.sign(ha):
            a, ha = m, hm
        else:
            b = m
    note = "fixed-point iteration did not converge; p found by bracketing"
    if idx.size > 1:
        note += f" (the smallest of {idx.size} roots in [0, 50])"
    return float(0.5 * (a + b)), max_iter, note


def observed_order(N, f, tol=1e-12, max_iter=500, zero_tol=1e-13, fallback=True):
    """Observed order of convergence p from three levels (Celik et al. 2008, eq. 5).

    Parameters
    ----------
    N : resolutions (cells per grain diameter; h ∝ 1/N), any order, distinct.  With more
        than three levels the three finest are used.
    f : the result at each level (same order as ``N``).
    tol : relative tolerance on p of the fixed-point iteration.
    max_iter : fixed-point iterations allowed.
    fallback : when the iteration does not converge (it need not: |g'(p)| ≥ 1 for very
        unequal ratios, roughly r32 > r21²), look for the root of p = g(p) by scanning
        [0, 50] and bisection (noted in ``reason``); False: return nan with a reason.
    zero_tol : ε21 or ε32 counts as zero when |ε| ≤ zero_tol · max|f| (round-off).

    Returns
    -------
    :class:`ObservedOrder` — ``p`` (nan, with ``reason``, when ε21 or ε32 is zero or no
    solution is found), ``convergence`` (monotonic / oscillatory / … divergence / flat),
    ``monotonic`` (s > 0), and Celik's r21, r32, ε21, ε32.
    """
    N, f = _sorted_levels(N, f, minimum=3)
    N, f = N[:3], f[:3]
    r21, r32 = float(N[0] / N[1]), float(N[1] / N[2])
    eps21, eps32 = float(f[1] - f[0]), float(f[2] - f[1])
    scale = max(float(np.max(np.abs(f))), 1e-300)
    z21, z32 = _is_zero(eps21, scale, zero_tol), _is_zero(eps32, scale, zero_tol)
    base = dict(r21=r21, r32=r32, eps21=eps21, eps32=eps32)
    if z21 and z32:
        return ObservedOrder(math.nan, "flat", None, 0.0, **base,
                             reason="f is the same on all three levels (ε21 = ε32 = 0): grid independent "
                                    "to round-off; no order can be observed")
    if z21:
        return ObservedOrder(math.nan, "undetermined", None, 0.0, **base,
                             reason="the two finest levels agree (ε21 = 0) while the coarser pair differs: "
                                    "p → ∞ formally; no order can be observed")
    if z32:
        return ObservedOrder(math.nan, "undetermined", None, 0.0, **base,
                             reason="the two coarsest levels agree (ε32 = 0) while the finest pair differs: "
                                    "no order can be observed (the change grows with refinement)")
    s = 1.0 if eps32 / eps21 > 0 else -1.0
    lr21, lr32 = math.log(r21), math.log(r32)
    ln_ratio = math.log(abs(eps32 / eps21))
    p, it, note = _solve_order(lr21, lr32, ln_ratio, s, tol, max_iter, fallback)
    kind = "monotonic" if s > 0 else "oscillatory"
    if math.isfinite(p) and ln_ratio + _q(p, lr21, lr32, s) < 0:
        kind += " divergence"
        note = (note + "; " if note else "") + "the differences grow with refinement (divergence)"
    return ObservedOrder(p, kind if math.isfinite(p) else "undetermined", s > 0, s, **base,
                         iterations=it, reason=note)


# --------------------------------------------------------------------------------------
# Richardson extrapolation and GCI
# --------------------------------------------------------------------------------------

def richardson(N, f, p):
    """Richardson extrapolation from the two finest levels: (r21^p f1 − f2)/(r21^p − 1).

    N, f : levels in any order (≥ 2); p : order (observed or assumed).  Returns a float
    (nan if p is nan or p ≤ 0).  Celik et al. (2008) eq. 6.
    """
    N, f = _sorted_levels(N, f, minimum=2)
    p = float(p)
    if not math.isfinite(p) or p <= 0:
        return math.nan
    rp = (N[0] / N[1]) ** p
    # = (r21^p f1 − f2)/(r21^p − 1), written as a correction of f1 (exact when f1 = f2)
    return float(f[0] + (f[0] - f[1]) / (rp - 1.0))


@dataclass
class GCIResult:
    """Result of :func:`gci`.  Relative quantities are fractions (0.0217 = 2.17 %).

    gci_fine : GCI12 = Fs e_a/(r21^p − 1), relative to |f1|.
    gci_23 : GCI23 = Fs |(f2 − f3)/f2|/(r32^p − 1), relative to |f2| (nan with 2 levels).
    e_a : |(f1 − f2)/f1|.
    safety : Fs used.  p, r21, r32 : as used.  f1 : finest value.
    band_low, band_high : f1 ∓ gci_fine |f1|, in the units of f.
    """

    gci_fine: float
    gci_23: float
    e_a: float
    safety: float
    p: float
    r21: float
    r32: float
    f1: float
    band_low: float
    band_high: float


def gci(N, f, p, safety=None):
    """Grid Convergence Index of the finest level (Celik et al. 2008 eq. 8; Roache 1998).

    Parameters
    ----------
    N, f : levels in any order (≥ 2).
    p : order of convergence (observed, or assumed with two levels).
    safety : Fs; default 1.25 with three or more levels, 3.0 with two (Roache).

    Returns
    -------
    :class:`GCIResult` (nan fields where p is nan or ≤ 0).
    """
    N, f = _sorted_levels(N, f, minimum=2)
    if safety is None:
        safety = FS_THREE_LEVELS if N.size >= 3 else FS_TWO_LEVELS
    safety, p = float(safety), float(p)
    r21 = float(N[0] / N[1])
    r32 = float(N[1] / N[2]) if N.size >= 3 else math.nan
    e_a = float(_rel(float(f[1]), float(f[0])))
    ok = math.isfinite(p) and p > 0
    g12 = safety * e_a / (r21 ** p - 1.0) if ok else math.nan
    g23 = safety * _rel(float(f[2]), float(f[1])) / (r32 ** p - 1.0) if ok and N.size >= 3 else math.nan
    f1 = float(f[0])
    return GCIResult(gci_fine=g12, gci_23=g23, e_a=e_a, safety=safety, p=p, r21=r21, r32=r32, f1=f1,
                     band_low=f1 - g12 * abs(f1), band_high=f1 + g12 * abs(f1))


# --------------------------------------------------------------------------------------
# power-law model
# --------------------------------------------------------------------------------------

@dataclass
class PowerLaw:
    """Convergence model k(N) = k_inf + a N^−p (h ∝ 1/N).  ``reason`` is empty when valid."""

    k_inf: float
    a: float
    p: float
    reason: str = ""

    def __call__(self, N):
        """k(N); float for a scalar N, ndarray otherwise."""
        return self.k_inf + _model_term(self.a, self.p, N)

    def as_dict(self):
        return {"k_inf": float(self.k_inf), "a": float(self.a), "p": float(self.p), "reason": self.reason}


def _model_term(a, p, N):
    N = np.asarray(N, dtype=np.float64)
    if a == 0:
        out = np.zeros_like(N)
    else:
        out = a * N ** (-p)
    return float(out) if out.ndim == 0 else out


def fit_power_law(N, f, zero_tol=1e-13):
    """Fit k(N) = k_inf + a N^−p through three levels exactly.

    The three finest levels are used; p is Celik's observed order (:func:`observed_order`),
    k_inf the Richardson extrapolation with it and a = (f1 − k_inf) N1^p, so the fit goes
    through the three values exactly whenever the convergence is monotonic.

    Returns :class:`PowerLaw`.  Flat data give a = 0, p = nan (k(N) = k_inf everywhere);
    oscillatory or divergent data, for which no monotone power law exists, and data with no
    observable order give nan fields and a ``reason``.
    """
    Ns, fs = _sorted_levels(N, f, minimum=3)
    o = observed_order(Ns, fs, zero_tol=zero_tol)
    if o.convergence == "flat":
        return PowerLaw(float(fs[0]), 0.0, math.nan, o.reason)
    if o.convergence != "monotonic" or not math.isfinite(o.p) or o.p <= 0:
        why = o.reason or f"convergence is {o.convergence}: no monotone power law through the three levels"
        return PowerLaw(math.nan, math.nan, math.nan, why)
    k_inf = richardson(Ns, fs, o.p)
    return PowerLaw(k_inf, float((fs[0] - k_inf) * Ns[0] ** o.p), float(o.p), o.reason)


def discretisation_estimate(N, model):
    """Relative discretisation error of a single-level run at resolution N.

    Given a convergence model measured earlier on a similar geometry (the same kind of
    packing and boundary treatment), k(N) = k_inf + a N^−p (``model``: a :class:`PowerLaw`
    or a mapping with keys ``k_inf``, ``a``, ``p``, e.g. ``study.power_law().as_dict()``),
    the estimated relative error of a run at N is

        e(N) = (k(N) − k_inf)/k(N) = a N^−p / (k_inf + a N^−p),

    signed: e > 0 means the run over-predicts k.  It is unit-free, so it transfers to a
    run whose k is in other units; a corrected value is k_run (1 − e), and |e| is the
    uncertainty to quote (times a safety factor if wanted — this function adds none).

    Returns a float for scalar N, an ndarray for array N; 0 where a = 0 (flat model);
    nan where the model is invalid.
    """
    if isinstance(model, PowerLaw):
        k_inf, a, p = model.k_inf, model.a, model.p
    elif isinstance(model, Mapping):
        k_inf, a, p = (float(model[key]) for key in ("k_inf", "a", "p"))
    else:
        raise TypeError(f"model must be a PowerLaw or a mapping with k_inf, a, p; got {type(model).__name__}")
    term = _model_term(float(a), float(p), N)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.asarray(term) / (k_inf + np.asarray(term))
    if a == 0:
        e = np.zeros_like(e)
    return float(e) if e.ndim == 0 else e


def linear_resolution(n_cells, dim=3, volume=1.0):
    """Representative resolution 1/h = (n_cells/volume)^(1/dim) (Celik et al. eq. 1).

    For feeding total cell counts (as in Celik's examples) to the functions here, which
    expect a linear resolution N ∝ 1/h.
    """
    return (np.asarray(n_cells, dtype=np.float64) / volume) ** (1.0 / dim)


# --------------------------------------------------------------------------------------
# convergence study
# --------------------------------------------------------------------------------------

@dataclass
class ConvergenceStudy:
    """Result of :func:`convergence_study`.  Relative quantities are fractions.

    levels : resolutions N, **finest first** (descending N; Celik's level 1 first).
    values : f at each level, same order.
    r21, r32 : refinement ratios of the three finest levels (r32 nan with two levels).
    p : order used for f_ext and the GCI; ``p_source`` says where it came from:
        ``"observed"`` (Celik's iteration on the three finest levels) or ``"expected"``
        (``expected_order``: two levels, or no usable observed order).
    p_observed : Celik's observed order from the three finest levels (nan if unavailable).
    p_expected : the formal order given.
    convergence : see :class:`ObservedOrder` (``"two levels"`` with two levels).
    p_triplets : observed order of every consecutive triplet (finest triplet first);
        ``triplet_levels`` their N; ``f_ext_triplets`` the Richardson value of each.
    f_ext : Richardson extrapolation with p.  e_a : |(f1 − f2)/f1|.
    e_ext : |(f_ext − f1)/f_ext|, the relative error of the finest level against f_ext.
    gci_fine : GCI12 (relative to |f1|); gci_23 : GCI23; safety : Fs used.
    band_low, band_high : f1 ∓ gci_fine |f1|.
    asymptotic_ratio : Roache's GCI23/(r21^p GCI12), with the p used (≈ 1 in the asymptotic
        range; = f1/f2 exactly for three monotone levels with the observed p).
    asymptotic_ratio_expected : the same with p = p_expected.
    asymptotic : True only if all checks pass (monotonic, p within the bounds, consistent
        triplet orders, ratio within tolerance, ≥ 3 levels).
    warnings : human-readable reasons for every failed check (and other remarks).
    """

    levels: list
    values: list
    r21: float
    r32: float
    p: float
    p_source: str
    p_observed: float
    p_expected: float
    convergence: str
    p_triplets: list
    triplet_levels: list
    f_ext_triplets: list
    f_ext: float
    e_a: float
    e_ext: float
    gci_fine: float
    gci_23: float
    safety: float
    band_low: float
    band_high: float
    asymptotic_ratio: float
    asymptotic_ratio_expected: float
    asymptotic: bool
    warnings: list = field(default_factory=list)

    def as_dict(self):
        """Plain Python floats, lists, str, bool (JSON-serialisable; NaN allowed)."""
        def plain(v):
            if isinstance(v, (list, tuple, np.ndarray)):
                return [plain(x) for x in v]
            if isinstance(v, (bool, np.bool_)):
                return bool(v)
            if isinstance(v, (int, float, np.integer, np.floating)):
                return float(v)
            return v
        return {k: plain(v) for k, v in asdict(self).items()}

    def power_law(self):
        """The model k(N) = f_ext + a N^−p through the finest level (for
        :func:`discretisation_estimate`); nan fields if f_ext or p is unavailable."""
        if not (math.isfinite(self.f_ext) and math.isfinite(self.p)):
            return PowerLaw(math.nan, math.nan, math.nan, "no extrapolated value")
        N1, f1 = self.levels[0], self.values[0]
        return PowerLaw(self.f_ext, (f1 - self.f_ext) * N1 ** self.p, self.p)


def convergence_study(N, f, expected_order=2.0, order_bounds=(0.5, 1.5), p_spread_tol=0.5,
                      ratio_tol=0.1, safety=None, min_ratio=1.3, zero_tol=1e-13):
    """Grid-convergence study of a scalar f at resolutions N (Celik et al. 2008; Roache).

    Parameters
    ----------
    N : resolutions (cells per grain diameter, h ∝ 1/N), any order, distinct, ≥ 2 levels.
    f : the result at each level (permeability, any unit).
    expected_order : the formal order of the scheme (2 for LBM with accurate walls; voxel
        bounce-back on curved grains often shows 1–2).  Used as p with two levels, or when
        no order can be observed (flat, divergent or unsolvable data).
    order_bounds : (lo, hi) factors: the observed p is "far from expected" outside
        [lo · expected_order, hi · expected_order].
    p_spread_tol : with ≥ 4 levels, flag if the triplet orders differ by more than this
        (absolute, max − min).
    ratio_tol : flag if |asymptotic_ratio − 1| > ratio_tol.
    safety : Fs; default 1.25 with an observed order, 3.0 when p is assumed (two levels or
        no observable order).
    min_ratio : remark (not a failed check) when a refinement ratio is below it (Celik
        recommends r > 1.3).
    zero_tol : see :func:`observed_order`.

    Returns
    -------
    :class:`ConvergenceStudy` (``.as_dict()`` for JSON).  With ≥ 4 levels the three finest
    give p, f_ext and the GCI; every consecutive triplet's p is reported as well.
    """
    Ns, fs = _sorted_levels(N, f, minimum=2)
    n = Ns.size
    warnings = []
    pe = float(expected_order)
    r21 = Ns[0] / Ns[1]
    r32 = Ns[1] / Ns[2] if n >= 3 else math.nan
    ratios = Ns[:-1] / Ns[1:]
    if np.any(ratios < min_ratio):
        warnings.append(f"refinement ratio(s) {np.round(ratios, 3).tolist()} below {min_ratio} "
                        "(Celik et al. recommend r > 1.3 so that discretisation error dominates other errors)")

    p_triplets, triplet_levels, f_ext_triplets = [], [], []
    if n >= 3:
        for i in range(n - 2):
            o_i = observed_order(Ns[i:i + 3], fs[i:i + 3], zero_tol=zero_tol)
            p_i = o_i.p if o_i.converging else math.nan
            p_triplets.append(p_i)
            triplet_levels.append(Ns[i:i + 3].tolist())
            f_ext_triplets.append(richardson(Ns[i:i + 2], fs[i:i + 2], p_i))
        o = observed_order(Ns[:3], fs[:3], zero_tol=zero_tol)
        convergence, p_obs = o.convergence, o.p
        if o.reason:
            warnings.append(o.reason)
    else:
        o = None
        convergence, p_obs = "two levels", math.nan

    asymptotic = n >= 3
    if n < 3:
        p, p_source = pe, "expected"
        warnings.append(f"only two levels: the order cannot be observed; used expected_order = {pe:g} and "
                        f"Fs = {FS_TWO_LEVELS:g} (Roache); the asymptotic range cannot be checked")
    elif o.converging:
        p, p_source = p_obs, "observed"
    else:
        p, p_source = pe, "expected"
        asymptotic = False
        if convergence == "flat":
            warnings.append(f"flat: f does not change between levels; used expected_order = {pe:g} "
                            "(GCI = 0); check that the levels really differ")
        else:
            warnings.append(f"no usable observed order (convergence: {convergence}); used expected_order = {pe:g} "
                            f"and Fs = {FS_TWO_LEVELS:g}")

    if safety is None:
        safety = FS_THREE_LEVELS if p_source == "observed" else FS_TWO_LEVELS
    g = gci(Ns, fs, p, safety=safety)
    f_ext = richardson(Ns, fs, p)
    e_ext = _rel(float(fs[0]), f_ext) if math.isfinite(f_ext) else math.nan

    def ratio_with(pp):
        if n < 3:
            return math.nan
        gg = gci(Ns, fs, pp, safety=safety)
        denom = r21 ** pp * gg.gci_fine
        if denom == 0 or not math.isfinite(denom):
            return math.nan
        return gg.gci_23 / denom

    a_ratio, a_ratio_pe = ratio_with(p), ratio_with(pe)

    if n >= 3 and p_source == "observed":
        if convergence == "oscillatory":
            asymptotic = False
            warnings.append("oscillatory convergence (ε32/ε21 < 0): f_ext and the GCI are unreliable; "
                            "refine further or quote the oscillation range as the uncertainty")
        lo, hi = order_bounds[0] * pe, order_bounds[1] * pe
        if not (lo <= p_obs <= hi):
            asymptotic = False
            warnings.append(f"observed order p = {p_obs:.3g} is outside [{lo:.3g}, {hi:.3g}] around the "
                            f"expected {pe:g}: not in the asymptotic range")
        if not (math.isfinite(a_ratio) and abs(a_ratio - 1.0) <= ratio_tol):
            asymptotic = False
            warnings.append(f"asymptotic ratio GCI23/(r21^p GCI12) = {a_ratio:.4g}, not within {ratio_tol:g} of 1")
    if n >= 4:
        finite = [x for x in p_triplets if math.isfinite(x)]
        if len(finite) < len(p_triplets):
            asymptotic = False
            warnings.append(f"orders of consecutive triplets {p_triplets}: some triplet has no observable "
                            "(converging) order")
        elif max(finite) - min(finite) > p_spread_tol:
            asymptotic = False
            warnings.append(f"orders of consecutive triplets {np.round(finite, 3).tolist()} differ by "
                            f"{max(finite) - min(finite):.3g} > {p_spread_tol:g}: not in the asymptotic range")

    return ConvergenceStudy(
        levels=Ns.tolist(), values=fs.tolist(), r21=float(r21), r32=float(r32), p=float(p), p_source=p_source,
        p_observed=float(p_obs), p_expected=pe, convergence=convergence, p_triplets=p_triplets,
        triplet_levels=triplet_levels, f_ext_triplets=f_ext_triplets, f_ext=float(f_ext), e_a=g.e_a,
        e_ext=float(e_ext), gci_fine=g.gci_fine, gci_23=g.gci_23, safety=g.safety, band_low=g.band_low,
        band_high=g.band_high, asymptotic_ratio=float(a_ratio), asymptotic_ratio_expected=float(a_ratio_pe),
        asymptotic=bool(asymptotic), warnings=warnings)
