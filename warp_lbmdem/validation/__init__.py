"""Validation cases as one registry, used by ``lbmdem validate`` and by the tests.

Every case is a function ``fn(quick: bool, device: str, precision: str | None) -> list[CaseResult]``
registered with :func:`case`.  It calls the physics that the tests check
(:mod:`warp_lbmdem.validation.flows`, :mod:`warp_lbmdem.validation.cases_coupling`, :mod:`warp_lbmdem.validation.cases_dem`) —
nothing is computed twice — and turns each measured number into a row: the quantity, its
reference and where the reference comes from, the error, the tolerance, pass/fail.

``quick=True`` sizes the case for a 2-core CPU; ``quick=False`` runs the resolutions the
README validation table quotes.  ``precision`` (``fp64``/``fp32``/``fp16``) replaces the
case's own precision for fluid cases; ``None`` keeps each case's default.

**Pass rule.** ``|error| < tolerance × tolerance_scale`` (strict).  ``error`` is relative
(measured / reference − 1) unless the row says ``error_kind = "absolute"`` (measured −
reference: L2 errors, drifts, convergence orders, porosities).  A one-sided row
(``error_kind = "lower_bound"``: the reference is a bound the measured value must exceed, e.g.
the fluidised bed's expansion) has ``error = reference − measured`` (the shortfall, negative
when the bound is passed) and passes when ``error < tolerance`` (0: strictly above the bound).
``tolerance_scale`` (argument of :func:`run_cases`, hidden CLI option ``--tolerance-scale``, or
environment variable ``LBMDEM_VALIDATE_TOLERANCE_SCALE``) exists so that a test can prove the
command fails: 0 makes every two-sided row fail; it leaves one-sided rows as they are.

**Adding a case** (e.g. the settling sphere and fluidisation onset, listed in :data:`PLANNED`)::

    # warp_lbmdem/validation/cases_moving.py
    from . import case, row

    @case("settling_sphere", group="coupling", description="terminal velocity vs Stokes × wall correction")
    def _settling(quick, device, precision):
        r = settling_sphere(..., device=device, precision=precision or "fp32")
        return [row("settling_sphere", "terminal velocity (lattice)", r["u_t"], r["u_ref"],
                    "Stokes, Faxén/Haberman-Sayre wall factor", 0.05, device=device, settings="...")]

then add ``"warp_lbmdem.validation.cases_moving"`` to :data:`CASE_MODULES` (imported on first use of the
registry) and drop the name from :data:`PLANNED`.  ``wall_s`` is filled in by the runner.
"""

import dataclasses
import importlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SceneError

__all__ = ["CaseResult", "Case", "case", "row", "registry", "CASES", "PLANNED", "CASE_MODULES", "QUICK_DEFAULT",
           "run_cases", "format_table", "select", "results_from_json"]

TOLERANCE_SCALE_ENV = "LBMDEM_VALIDATE_TOLERANCE_SCALE"

# modules that register further cases with @case (imported by registry()); append yours here
CASE_MODULES: list[str] = ["warp_lbmdem.validation.cases_moving"]

# cases the validation plan names whose physics is not in the package yet (selecting one is an input error)
PLANNED: dict[str, str] = {}


@dataclass
class CaseResult:
    """One measured number against its reference."""

    name: str  # row name, e.g. "zick_homsy[phi=0.216]"
    quantity: str  # what was measured, with its unit or normalisation
    reference: float
    reference_source: str  # where the reference comes from (formula, paper, table)
    measured: float
    error: float  # relative (measured/reference - 1), absolute (measured - reference) or lower_bound
    #               (reference - measured), see error_kind
    tolerance: float
    passed: bool
    wall_s: float = 0.0  # wall time of the run that produced this row (rows of one run share it)
    device: str = ""
    case: str = ""  # registry name (filled in by the runner)
    error_kind: str = "relative"  # "relative", "absolute" or "lower_bound"
    settings: str = ""  # resolution, precision, parameters
    note: str = ""  # e.g. the exception that made a case fail
    case_wall_s: float = 0.0  # wall time of the whole case (filled in by the runner)

    def to_dict(self):
        d = dataclasses.asdict(self)
        for k in ("reference", "measured", "error", "tolerance"):
            v = d[k]
            d[k] = None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)
        return d


def row_passes(error, tolerance, error_kind):
    """The pass rule (module docstring): two-sided ``|error| < tolerance``, one-sided ``error < tolerance``."""
    if not (math.isfinite(error) and math.isfinite(tolerance)):
        return False
    return bool(error < tolerance if error_kind == "lower_bound" else abs(error) < tolerance)


def row(name, quantity, measured, reference, source, tolerance, *, absolute=False, lower_bound=False, device="",
        settings="", note=""):
    """A CaseResult with its error and pass flag computed: relative unless ``absolute``; with
    ``lower_bound``, one-sided (measured must exceed the reference by more than −tolerance)."""
    measured = float(measured)
    reference = float(reference)
    if lower_bound:
        kind, err = "lower_bound", reference - measured
    elif absolute:
        kind, err = "absolute", measured - reference
    else:
        kind, err = "relative", (measured / reference - 1.0 if reference != 0.0 else math.inf)
    return CaseResult(name=name, quantity=quantity, reference=reference, reference_source=source, measured=measured,
                      error=float(err), tolerance=float(tolerance), passed=row_passes(err, tolerance, kind),
                      device=str(device), error_kind=kind, settings=settings, note=note)


@dataclass
class Case:
    name: str
    fn: object
    group: str
    description: str
    heavy: bool = False  # quick size still takes most of a minute on a 2-core CPU (left to the slow test)


CASES: dict[str, Case] = {}


def case(name, group, description, heavy=False):
    """Decorator: register ``fn(quick, device, precision) -> list[CaseResult]`` under ``name``."""

    def deco(fn):
        if name in CASES:
            raise ValueError(f"validation case {name!r} registered twice")
        CASES[name] = Case(name, fn, group, description, heavy)
        return fn

    return deco


_loaded = False


def registry() -> dict:
    """All registered cases, in registration order (imports :data:`CASE_MODULES` once)."""
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in CASE_MODULES:
            importlib.import_module(mod)
    return CASES


QUICK_DEFAULT = None  # all cases


def select(names=None):
    """The Case objects named (all when empty).  Unknown or planned names raise SceneError."""
    reg = registry()
    if not names:
        return list(reg.values())
    out = []
    for n in names:
        if n in reg:
            out.append(reg[n])
        elif n in PLANNED:
            raise SceneError(f"validation case {n!r} is not implemented yet: {PLANNED[n]}")
        else:
            groups = [c for c in reg.values() if c.group == n]
            if not groups:
                raise SceneError(f"unknown validation case {n!r}; known: {', '.join(reg)} "
                                 f"(or a group: {', '.join(sorted({c.group for c in reg.values()}))})")
            out.extend(groups)
    seen = set()
    return [c for c in out if not (c.name in seen or seen.add(c.name))]


def _tolerance_scale(value):
    if value is not None:
        return float(value)
    env = os.environ.get(TOLERANCE_SCALE_ENV)
    if not env:
        return 1.0
    try:
        scale = float(env)
    except ValueError:
        scale = math.nan
    if not (math.isfinite(scale) and scale >= 0):
        from ..errors import SceneError

        raise SceneError(f"${TOLERANCE_SCALE_ENV} must be a number ≥ 0, got {env!r}")
    return scale


def run_cases(names=None, quick=True, device=None, precision=None, tolerance_scale=None, log=None):
    """Run the selected cases; returns the list of CaseResult rows (a case that raises gives one failed row)."""
    import warp as wp

    wp.init()
    dev = wp.get_device(device)
    dev_name = str(dev.alias)
    if precision not in (None, "fp64", "fp32", "fp16"):
        raise SceneError(f"--precision must be fp64, fp32 or fp16, got {precision!r}")
    scale = _tolerance_scale(tolerance_scale)
    results = []
    for c in select(names):
        if log:
            log(f"{c.name} ...")
        t0 = time.perf_counter()
        try:
            rows = c.fn(quick, dev_name, precision)
        except Exception as e:  # noqa: BLE001 — a case that raises (instability, no convergence) is a fail row
            rows = [CaseResult(name=c.name, quantity=c.description, reference=math.nan, reference_source="",
                               measured=math.nan, error=math.nan, tolerance=math.nan, passed=False,
                               note=f"{type(e).__name__}: {e}")]
        wall = time.perf_counter() - t0
        for r in rows:
            r.case = c.name
            r.device = dev_name
            r.case_wall_s = wall
            if not r.wall_s:
                r.wall_s = wall
            if scale != 1.0 and math.isfinite(r.tolerance) and r.error_kind != "lower_bound":
                r.tolerance *= scale
                r.passed = row_passes(r.error, r.tolerance, r.error_kind)
        if log:
            log(f"{c.name}: {'pass' if all(r.passed for r in rows) else 'FAIL'} ({wall:.1f} s)")
        results.extend(rows)
    return results


def results_from_json(doc):
    """CaseResult rows back from a ``--json`` document (or its ``cases`` list)."""
    rows = doc["cases"] if isinstance(doc, dict) else doc
    names = {f.name for f in dataclasses.fields(CaseResult)}
    out = []
    for d in rows:
        d = {k: (math.nan if d[k] is None and k in ("reference", "measured", "error", "tolerance") else v)
             for k, v in d.items() if k in names}
        out.append(CaseResult(**d))
    return out


def _fmt(v, kind=None):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if kind == "relative":
        return f"{100 * v:+.3g} %"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e5):
        return f"{v:.3g}"
    return f"{v:.4g}"


def format_table(results, markdown=False):
    """One table: case, quantity, reference (source), measured, error, tolerance, pass, wall s, device."""
    head = ["case", "quantity", "reference (source)", "measured", "error", "tolerance", "pass", "wall s", "device",
            "settings"]
    body = []
    for r in results:
        tol = ("—" if not math.isfinite(r.tolerance) else
               f"{100 * r.tolerance:.3g} %" if r.error_kind == "relative" else
               f"< {r.tolerance:.3g} (one-sided)" if r.error_kind == "lower_bound" else f"{r.tolerance:.3g}")
        ref = f"{_fmt(r.reference)} ({r.reference_source})" if r.reference_source else _fmt(r.reference)
        body.append([r.name, r.quantity + (f" — {r.note}" if r.note else ""), ref, _fmt(r.measured),
                     _fmt(r.error, r.error_kind), tol, "pass" if r.passed else "FAIL", f"{r.wall_s:.1f}", r.device,
                     r.settings])
    if markdown:
        esc = lambda x: x.replace("|", "\\|")  # noqa: E731
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(esc(x) for x in b) + " |" for b in body]
    else:
        w = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
        lines = ["  ".join(x.ljust(w[i]) for i, x in enumerate(head)), "  ".join("-" * k for k in w)]
        lines += ["  ".join(x.ljust(w[i]) for i, x in enumerate(b)) for b in body]
    n_fail = sum(not r.passed for r in results)
    total = sum({r.case: r.case_wall_s for r in results}.values())
    lines.append("")
    lines.append(f"{len(results) - n_fail}/{len(results)} passed" + (f", {n_fail} FAILED" if n_fail else "")
                 + f"; {total:.0f} s")
    return "\n".join(lines)


# =============================================================================== the cases
# fluid (flows.py) -------------------------------------------------------------------------
def _p(precision, default="fp32"):
    return precision or default


_TOL_L2 = {"fp64": 0.01, "fp32": 0.01, "fp16": 0.03}
_CONV = {"fp64": 1e-9, "fp32": 1e-8, "fp16": 1e-3}


@case("poiseuille", "fluid", "plane Poiseuille, TRT, body force (Guo)")
def _poiseuille(quick, device, precision):
    from .flows import poiseuille_plane

    p = _p(precision)
    r = poiseuille_plane(height=16, tau=0.8, collision="trt", precision=p, tol=_CONV[p], device=device)
    return [row("poiseuille[trt,16]", "L2 error of u(y)", r["l2"], 0.0, "analytic parabola", _TOL_L2[p],
                absolute=True, settings=f"16 cells, τ 0.8, {p}")]


@case("poiseuille_zou_he", "fluid", "pressure-driven Poiseuille, Zou-He density faces")
def _poiseuille_zh(quick, device, precision):
    from .flows import poiseuille_plane

    p = _p(precision)
    r = poiseuille_plane(height=16, tau=0.8, collision="trt", driver="pressure", precision=p, tol=_CONV[p],
                         device=device)
    return [row("poiseuille_zou_he[16]", "L2 error of u(y), mid-channel", r["l2"], 0.0,
                "analytic parabola, local dp/dx", _TOL_L2[p], absolute=True, settings=f"16×32 cells, τ 0.8, {p}")]


@case("poiseuille_bgk_order", "fluid", "BGK plane Poiseuille, second order in Δx (τ = 1)")
def _poiseuille_bgk(quick, device, precision):
    from .flows import poiseuille_plane

    p = _p(precision)
    e8 = poiseuille_plane(height=8, tau=1.0, collision="bgk", precision=p, tol=_CONV[p], device=device)["l2"]
    e16 = poiseuille_plane(height=16, tau=1.0, collision="bgk", precision=p, tol=_CONV[p], device=device)["l2"]
    return [row("poiseuille_bgk_order[8→16]", "order log2(e8/e16) of the L2 error", math.log2(e8 / e16), 2.0,
                "second-order half-way wall slip", 0.5, absolute=True, settings=f"e8 {e8:.2e}, e16 {e16:.2e}, {p}")]


@case("square_duct", "fluid", "square duct TRT, accuracy at 16 cells and order 8 → 16")
def _duct(quick, device, precision):
    from .flows import square_duct

    p = _p(precision)
    e8 = square_duct(width=8, tau=1.0, precision=p, tol=_CONV[p], device=device)["l2"]
    e16 = square_duct(width=16, tau=1.0, precision=p, tol=_CONV[p], device=device)["l2"]
    src = "Fourier series (rectangular duct)"
    return [row("square_duct[16]", "L2 error of u(y, z)", e16, 0.0, src, _TOL_L2[p], absolute=True,
                settings=f"16² cells, τ 1, {p}"),
            row("square_duct_order[8→16]", "order log2(e8/e16)", math.log2(e8 / e16), 2.0, src, 0.6,
                absolute=True, settings=f"e8 {e8:.2e}, e16 {e16:.2e}")]


@case("poiseuille_fp16", "fluid", "plane Poiseuille with fp16 storage (stochastic rounding)")
def _poiseuille_fp16(quick, device, precision):
    from .flows import poiseuille_plane

    r = poiseuille_plane(height=16, tau=0.8, precision="fp16", tol=1e-3, device=device)
    return [row("poiseuille_fp16[16]", "L2 error of u(y)", r["l2"], 0.0, "analytic parabola", 0.03, absolute=True,
                settings="16 cells, τ 0.8, fp16 storage (always)")]


@case("trt_tau_independence", "fluid", "SC sphere array (bounce-back): permeability spread over τ = 0.6, 1, 2")
def _tau_independence(quick, device, precision):
    import numpy as np

    from .flows import sc_array_bounce_back

    p = _p(precision, "fp64")
    tol = {"fp64": 1e-9, "fp32": 1e-7, "fp16": 1e-3}[p]
    ks = [sc_array_bounce_back(n=12, tau=t, collision="trt", precision=p, tol=tol, device=device)["permeability"]
          for t in (0.6, 1.0, 2.0)]
    spread = (max(ks) - min(ks)) / float(np.mean(ks))
    return [row("trt_tau_independence[12]", "(K_max − K_min)/K̄ over τ 0.6, 1, 2", spread, 0.0,
                "TRT Λ = 3/16: K independent of τ (Ginzburg)", 0.01, absolute=True,
                settings=f"12³, φ 0.216, {p}, K = {', '.join(f'{k:.4g}' for k in ks)}")]


_MASS_TOL = {"fp64": 1e-12, "fp32": 1e-6, "fp16": 1e-3}


@case("mass_conservation", "fluid", "closed box with an obstacle, 1000 steps, random start")
def _mass(quick, device, precision):
    from .flows import mass_conservation_closed_box

    out = []
    for p in ([precision] if precision else ["fp32", "fp64"]):
        r = mass_conservation_closed_box(precision=p, n=12, steps=1000, device=device)
        out.append(row(f"mass_conservation[{p}]", "|Δm|/m after 1000 steps", r["rel_drift"], 0.0, "conserved",
                       _MASS_TOL[p], absolute=True, settings=f"12³, τ 0.7, {p}"))
    return out


# particles (cases_dem.py) -----------------------------------------------------------------
_HERTZ = "Hertz theory (Johnson 1985)"


@case("hertz_impact", "dem", "elastic sphere on a plane: peak force, peak overlap, contact time")
def _hertz(quick, device, precision):
    from .cases_dem import hertz_wall_impact

    r = hertz_wall_impact(v=0.5, steps_per_tc=200, device=device)
    s = "R 1 mm, E 1e7 Pa, v 0.5 m/s, 200 steps per t_c"
    return [row("hertz_impact.force", "peak force F_max (N)", r["force"], r["force_ref"], _HERTZ, 0.01, settings=s),
            row("hertz_impact.overlap", "peak overlap δ_max (m)", r["overlap"], r["overlap_ref"], _HERTZ, 0.01,
                settings=s),
            row("hertz_impact.duration", "contact time t_c (s)", r["duration"], r["duration_ref"],
                "Hertz: t_c = 2.9439 δ_max / v", 0.01, settings=s),
            row("hertz_impact.energy", "kinetic energy out / in", r["energy_ratio"], 1.0, "elastic: conserved", 0.005,
                absolute=True, settings=s)]


@case("restitution", "dem", "rebound ratio of a sphere on a plane vs the material's e")
def _restitution(quick, device, precision):
    from .cases_dem import restitution_wall

    return [row(f"restitution[e={e}]", "v_out / v_in", restitution_wall(e, v=0.5, device=device)["ratio"], e,
                "material e (SPEC §6; calibrated damping)", 0.02, settings="R 1 mm, v 0.5 m/s")
            for e in (0.1, 0.3, 0.5, 0.9)]


@case("oblique_impact", "dem", "oblique impact in gross sliding: rebound, Coulomb impulse, spin-up")
def _oblique(quick, device, precision):
    from .cases_dem import oblique_impact

    r = oblique_impact(mu=0.3, e=0.5, vn=0.5, vt=2.0, device=device)
    s = "μ 0.3, e 0.5, v_n 0.5, v_t 2 m/s"
    return [row("oblique_impact.vn", "v_n,out / v_n", r["vn_ratio"], 0.5, "material e", 0.02, settings=s),
            row("oblique_impact.dvt", "tangential velocity lost Δv_t (m/s)", r["dvt"], r["dvt_ref"],
                "Coulomb: Δv_t = μ(1 + e)v_n", 0.02, settings=s),
            row("oblique_impact.spin", "spin ω (rad/s)", r["omega"], r["omega_ref"], "ω = 5Δv_t / (2R)", 0.01,
                settings=s)]


@case("packing_porosity", "dem", "DEM packing to a target porosity (re-measured from the geometry)", heavy=True)
def _packing(quick, device, precision):
    from .cases_dem import packing_to_porosity

    out = []
    if quick:
        runs = [(0.40, dict(n_particles=300, tolerance=0.01, seed=3, stiffness_scale=0.002, floor_margin=1.5,
                            top_margin=1.5))]
    else:
        runs = [(t, dict(n_particles=1000, tolerance=0.005, seed=0)) for t in (0.40, 0.45)]
    for target, kw in runs:
        t0 = time.perf_counter()
        r = packing_to_porosity(target, device=device, **kw)
        wall = time.perf_counter() - t0
        s = f"{kw['n_particles']} grains, Wentworth coarse sand"
        a = row(f"packing_porosity[{target}]", "porosity n (central region)", r["porosity"], target,
                "requested target", kw["tolerance"], absolute=True, settings=s)
        b = row(f"packing_porosity[{target}].remeasured", "porosity re-measured from positions/radii",
                r["remeasured"], r["porosity"], "the reported n", 1e-6, absolute=True, settings=s)
        a.wall_s = b.wall_s = wall
        out += [a, b]
    return out


# coupling (cases_coupling.py) -------------------------------------------------------------
@case("solid_fraction", "coupling", "Σε of a sphere at random sub-cell offsets vs (4/3)πa³")
def _solid_fraction(quick, device, precision):
    from .cases_coupling import solid_fraction_volume

    r = solid_fraction_volume(cells_per_diameter=10, subsamples=4, n_offsets=8 if quick else 16, device=device)
    return [row("solid_fraction[10 cells/d]", "max |ΣεΔx³ / V − 1| over offsets", r["max_abs_error"], 0.0,
                "sphere volume (4/3)πa³", 0.005, absolute=True,
                settings=f"4³ subsamples, {len(r['errors'])} offsets")]


@case("zick_homsy", "coupling", "SC sphere array, PSM, vs Zick & Homsy (1982) at φ = 0.125, 0.216, 0.343")
def _zick_homsy(quick, device, precision):
    from .cases_coupling import sc_array_zick_homsy

    p = _p(precision)
    r = sc_array_zick_homsy(16, device=device, precision=p)
    out = []
    for x in r["rows"]:
        rr = row(f"zick_homsy[φ={x['phi']}]", "dimensionless drag K", x["K"], x["K_ref"],
                 "Zick & Homsy 1982 (zick_homsy_sc.csv)", 0.03,
                 settings=f"16 cells/d ({x['cells']}³), TRT τ 1, {p}")
        rr.wall_s = x["seconds"]
        out.append(rr)
        # the hydrodynamic force on the sphere (plus the pressure gradient's share of its volume)
        # balances the driving force that the flux says: the momentum bookkeeping of its links
        rf = row(f"zick_homsy[φ={x['phi']}].force", "K from the force on the sphere", x["K_force"], x["K"],
                 "K from the flux, same run (force balance)", 0.02,
                 settings=f"16 cells/d ({x['cells']}³), TRT τ 1, {p}")
        rf.wall_s = 0.0
        out.append(rf)
    return out


@case("zick_homsy_interpolated", "coupling",
      "SC sphere array, interpolated bounce-back (CLI and the parabolic rule), vs Zick & Homsy (1982); "
      "the CLI's K independent of τ; the parabolic rule exact for Poiseuille", heavy=True)
def _zick_homsy_interpolated(quick, device, precision):
    from .cases_coupling import zick_homsy_table
    from .flows import channel_sharp_error, sc_array_sharp

    p = _p(precision)
    table = zick_homsy_table()
    out = []
    # CLI: 12 cells/d within 3.5 % (measured −0.3 / +1.7 / +2.9 %), 8 cells/d recorded within 8 % (−3.5 / −6.8 /
    # −4.8 %); the parabolic rule: 12 cells/d within 1 % (−0.51 / −0.03 / +0.10 %), 8 within 10 % (−3.1 / −5.2 / −9.6 %)
    for name, scheme, label, cpd, tol in (("interpolated", "cli", "CLI", 8, 0.08), ("interpolated", "cli", "CLI", 12, 0.035),
                                          ("parabolic", "parabolic", "parabolic rule", 8, 0.10),
                                          ("parabolic", "parabolic", "parabolic rule", 12, 0.01)):
        for phi in (0.125, 0.216, 0.343):
            t0 = time.perf_counter()
            r = sc_array_sharp(cpd, phi, tau=1.0, interpolation=scheme, precision=p, device=device)
            rr = row(f"zick_homsy_{name}[{cpd},φ={phi}]", "dimensionless drag K", r["K"], table[phi],
                     "Zick & Homsy 1982 (zick_homsy_sc.csv)", tol,
                     settings=f"{cpd} cells/d ({r['cells']}³), {label}, TRT τ 1 Λ 3/16, {p}, "
                              f"{r['rules'].get(scheme, 0)} of {r['links']} cut links on it")
            rr.wall_s = time.perf_counter() - t0
            out.append(rr)
    t0 = time.perf_counter()
    err = max(channel_sharp_error("parabolic", tau=t, magic_lambda=lam, device=device)
              for t, lam in ((0.8, 3.0 / 16.0), (2.0, 3.0 / 16.0), (1.0, 1.0 / 12.0)))
    rp = row("parabolic_poiseuille", "largest |u − u_exact| / u_max at the nodes", err, 0.0,
             "the exact parabola: walls 0.3 and 0.2 of a link from the nodes", 1e-6, absolute=True,
             settings="force-driven channel, 6 fluid nodes, fp64, τ 0.8 / 2 (Λ 3/16) and 1 (Λ 1/12); the CLI is "
                      "2.8–4.9 % off here")
    rp.wall_s = time.perf_counter() - t0
    out.append(rp)
    t0 = time.perf_counter()
    ks = [sc_array_sharp(8, 0.216, tau=t, interpolation="cli", precision="fp64", device=device, tol=1e-9)["K"]
          for t in (0.6, 1.0, 2.0)]
    spread = (max(ks) - min(ks)) / (sum(ks) / 3.0)
    rt = row("cli_tau_independence[8]", "(K_max − K_min)/K̄ over τ 0.6, 1, 2", spread, 0.0,
             "TRT Λ = 3/16 with CLI: K independent of τ (Ginzburg et al. 2008)", 0.001, absolute=True,
             settings="8 cells/d, φ 0.216, fp64, K = " + ", ".join(f"{k:.4f}" for k in ks))
    rt.wall_s = time.perf_counter() - t0
    out.append(rt)
    return out


@case("cubic_arrays_dilute", "coupling",
      "simple, body- and face-centred sphere arrays (scene sphere_array_sc, interpolated boundary) at φ = 0.027 vs "
      "the dilute Stokes drag 1/(1 − α φ^{1/3} + φ), α the lattice sum (Hasimoto 1959; Sangani & Acrivos 1982)",
      heavy=True)
def _cubic_arrays_dilute(quick, device, precision):
    import warnings

    from ..references import cubic_array_constant, dilute_array_drag
    from ..simulation import Simulation
    from .cases_coupling import cubic_array_scene

    p = _p(precision)
    phi = 0.027
    # measured (2-core AMD EPYC, fp32): 8 cells/d sc −0.95 %, bcc +0.18 %, fcc −2.08 %
    cpd, tol = (8, 0.03) if quick else (12, 0.02)
    out = []
    for arr in ("sc", "bcc", "fcc"):
        t0 = time.perf_counter()
        sc = cubic_array_scene(arr, phi, cpd, precision=p, extra=["run.max_steps=60000"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = Simulation(sc, device=device)
            r = sim.run()
        rr = row(f"cubic_array_dilute[{arr},{cpd}]", "dimensionless drag K per sphere", r.extra["array"]["drag_K"],
                 dilute_array_drag(phi, arr), f"1/(1 − α φ^(1/3) + φ), α = {cubic_array_constant(arr):.6f} (Ewald "
                 "lattice sum; O(φ²) left out, 0.2 % for sc)", tol,
                 settings=f"φ {phi}, {cpd} cells/d, {sim.shape[0]}³, {len(sim.grain_radii)} sphere(s), interpolated "
                          f"(CLI), TRT τ 1, {p}, {r.steps} steps" + ("" if r.converged else ", NOT converged"))
        rr.wall_s = time.perf_counter() - t0
        out.append(rr)
    return out


@case("random_array_vdh", "coupling", "random frozen monodisperse array φ = 0.45 vs van der Hoef et al. (2005)")
def _random_array(quick, device, precision):
    from .cases_coupling import random_array_permeability

    p = _p(precision)
    m, cpd = (3, 12.0) if quick else (4, 16.0)
    r = random_array_permeability(n_cells_fcc=m, solid_fraction=0.45, cells_per_diameter=cpd, precision=p,
                                  device=device)
    rows = [row(f"random_array_vdh[{int(cpd)} cells/d]", "permeability K (lattice units²)", r["K"], r["K_ref"],
                "van der Hoef, Beetstra & Kuipers 2005 fit", 0.10,
                settings=f"{r['count']} grains, {r['box']}³, Re {r['re']:.2g}, {p}, partially saturated cells")]
    # the frozen grains' default boundary on the same 108-sphere array (measured −4.9 % at 8 and −7.2 % at
    # 12 cells/d; the half-way bounce-back −8.1 % at 12: docs/accuracy.md §2.2b; seeds 1 and 2 at 8 cells/d +3.3 and −0.8 %)
    cpd = 8.0 if quick else 12.0
    r = random_array_permeability(n_cells_fcc=3, solid_fraction=0.45, cells_per_diameter=cpd, precision=p,
                                  device=device, boundary="interpolated", interpolation="cli")
    rows.append(row(f"random_array_vdh[cli,{int(cpd)} cells/d]", "permeability K (lattice units²)", r["K"], r["K_ref"],
                    "van der Hoef, Beetstra & Kuipers 2005 fit", 0.10,
                    settings=f"{r['count']} grains, {r['box']}³, Re {r['re']:.2g}, {p}, interpolated bounce-back (CLI), "
                             f"{r['links']} cut links"))
    return rows


@case("default_bed_ladder", "coupling",
      "the default scene's ladder 8/10/12 cells/d50 (CLI) against the bed's measured fine-grid limit", heavy=True)
def _default_bed_ladder(quick, device, precision):
    import json
    import tempfile

    from ..convergence_model import CONVERGENCE_DATA
    from ..ladder import run_ladder
    from ..scene import load_scene

    limit = json.loads(CONVERGENCE_DATA.read_text())["limit"]
    k_lim = limit["k_m_s"]
    lo_lim, hi_lim = limit["range_m_s"]
    src = (f"the same bed's grid limit, {lo_lim:.5g}-{hi_lim:.5g} m/s: three boundary rules at 48 cells/d50 and "
           "the CLI's Richardson extrapolation through 48/64 (warp_lbmdem/data/convergence_default_bed.json)")
    t0 = time.perf_counter()
    # (the first packing alone, with the scene file's calibration of it, through the ladder)
    sc = load_scene("default", overrides={"run.output_frames": 0, "fluid.precision": _p(precision),
                                          "particles.seeds": None, "run.resolutions": [8, 10, 12]})
    with tempfile.TemporaryDirectory() as tmp:
        res, _ = run_ladder(sc, Path(tmp) / "ladder", device=device, progress=False)
    lad = res.extra["ladder"]
    lo, hi = lad["k_band_m_s"]
    settings = (f"levels {'/'.join(str(r['cells_per_diameter']) for r in lad['levels'])}, p = {lad['order_used']:.2f}, "
                f"band ± {lad['uncertainty']['relative'] * 100:.1f} %, {_p(precision)}")
    a = row("default_bed_ladder.k", "extrapolated k (m/s)", lad["k_extrapolated_m_s"], k_lim, src, 0.02, settings=settings)
    b = row("default_bed_ladder.band", "place of the limit in the band (0: lower edge, 1: upper)",
            (k_lim - lo) / (hi - lo), 0.5, "inside the band", 0.5, absolute=True, settings=settings)
    a.wall_s = b.wall_s = time.perf_counter() - t0
    return [a, b]


@case("dragged_sphere", "coupling", "sphere dragged through quiescent periodic fluid vs Stokes × Hasimoto")
def _dragged(quick, device, precision):
    from .cases_coupling import dragged_sphere

    p = _p(precision)
    if quick:
        box, a, u, steps, avg, tol = 32, 4.0, 0.004, 2000, 200, 0.15
    else:
        box, a, u, steps, avg, tol = 48, 6.0, 0.003, 4000, 400, 0.05
    rows = []
    # the scenes' surface of moving grains (PSM), and (full only) Ladd's staircase, particles.surface = "bounce_back"
    for surface in ("psm",) if quick else ("psm", "bounce_back"):
        r = dragged_sphere(box=box, radius=a, u=(u, 0.0, 0.0), steps=steps, average=avg, precision=p, device=device,
                           surface=surface)
        rows.append(row(f"dragged_sphere[a={a:g}]" + ("" if surface == "psm" else "[staircase]"),
                        "|F·Û| / (6πμaU(1−φ)K_Hasimoto(φ))", r["ratio"], 1.0,
                        "Stokes drag × Hasimoto 1959 periodic correction", tol,
                        settings=f"{box}³, U {u}, Re {r['re']:.2g}, {steps} steps, {p}, particles.surface = '{surface}'"))
    return rows


@case("spinning_sphere", "coupling", "sphere spinning in place: torque vs the rotlet 8πμa³Ω")
def _spinning(quick, device, precision):
    from .cases_coupling import spinning_sphere

    p = _p(precision)
    r = spinning_sphere(box=32, radius=4.0, omega=(0.0, 0.0, 5e-4), steps=1000, average=200, precision=p,
                        device=device)
    return [row("spinning_sphere[a=4]", "|T·Ω̂| / (8πμa³Ω)", r["ratio"], 1.0, "rotlet (images O(φ) not corrected)",
                0.05, settings=f"32³, Ω 5e-4, {p}")]


@case("momentum_conservation", "coupling", "fluid + free particle total momentum, closed periodic box")
def _momentum(quick, device, precision):
    from .cases_coupling import momentum_exchange_conservation

    p = _p(precision, "fp64")
    tol = {"fp64": 1e-6, "fp32": 1e-5, "fp16": 1e-2}[p]
    # the model a scene runs for moving grains: bounce-back interiors, Ω^s with f_-i^eq(U_p)
    # (measured drift fp64 3.8e-9, fp32 6.7e-6, fp16 2.2e-5)
    rows = []
    for cv in (0.0, 1.0):  # the plain update, and the scenes' virtual mass C_v = 1 (its in-flight term counted)
        r = momentum_exchange_conservation(box=16, radius=3.0, steps=500, precision=p, psm_omega="particle",
                                           moving_solids=True, device=device, virtual_mass=cv)
        name = f"momentum_conservation[{p}]" + ("" if cv == 0.0 else f"[C_v={cv:g}]")
        what = "max |P(t) − P(0)| / scale over 500 steps" + ("" if cv == 0.0 else ", P with m_v ΔU_last")
        rows.append(row(name, what, r["max_rel_drift"], 0.0, "conserved", tol, absolute=True,
                        settings=f"16³, a 3, ρ_s/ρ_f 2.65, bounce-back interior, particle Ω^s, particle Δp/scale "
                                 f"{r['particle_momentum_change']:.2f}"
                                 + ("" if cv == 0.0 else f", without m_v ΔU_last {r['max_rel_drift_uncounted']:.1e}")))
    # Ladd's staircase surface (particles.surface = "bounce_back"): link momenta at the midpoints only
    r = momentum_exchange_conservation(box=16, radius=3.0, steps=500, precision=p, psm_omega="particle",
                                       moving_solids=True, device=device, virtual_mass=1.0, surface="bounce_back")
    rows.append(row(f"momentum_conservation[{p}][staircase]", "max |P(t) − P(0)| / scale over 500 steps, P with "
                    "m_v ΔU_last", r["max_rel_drift"], 0.0, "conserved", tol, absolute=True,
                    settings=f"16³, a 3, ρ_s/ρ_f 2.65, particles.surface = 'bounce_back', C_v 1, particle Δp/scale "
                             f"{r['particle_momentum_change']:.2f}"))
    return rows


# =============================================================================== command line
def cmd_validate(args):
    """``lbmdem validate``: run, print the table, write JSON; exit 0 only if every row passes."""
    import json
    import sys

    import warp as wp

    if args.list:
        for c in registry().values():
            print(f"{c.name:24s} {c.group:9s} {c.description}")
        for n, why in PLANNED.items():
            print(f"{n:24s} {'planned':9s} not implemented yet: {why}")
        return 0
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING  # keep stdout to the table (no init / module-load lines)
    cases = select(args.cases)  # bad names fail before anything runs
    from ..options import in_range, out_file

    out_file(args.json, "--json")  # where the rows go: checked before the cases run
    in_range("--tolerance-scale", args.tolerance_scale, ge=0)
    _tolerance_scale(args.tolerance_scale)  # (its environment variable too)
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    results = run_cases([c.name for c in cases], quick=args.quick, device=args.device, precision=args.precision,
                        tolerance_scale=args.tolerance_scale, log=log)
    total = time.perf_counter() - t0
    print(format_table(results, markdown=args.markdown))
    dev = wp.get_device(args.device)
    ok = all(r.passed for r in results)
    if args.json:
        from pathlib import Path

        from ..atomic import atomic_write_text

        doc = {"command": "lbmdem validate", "quick": bool(args.quick), "precision": args.precision,
               "device": str(dev.alias), "device_name": dev.name, "warp_version": wp.__version__,
               "all_passed": ok, "n_cases": len(cases), "n_rows": len(results),
               "n_failed": sum(not r.passed for r in results), "wall_time_s": total,
               "tolerance_scale": _tolerance_scale(args.tolerance_scale),
               "cases": [r.to_dict() for r in results]}
        atomic_write_text(Path(args.json), json.dumps(doc, indent=2) + "\n")
    return 0 if ok else 1


def add_parser(sub):
    """Register ``validate`` on the ``lbmdem`` sub-parser collection."""
    import argparse

    s = sub.add_parser("validate", help="run the validation cases, print one table; exit 0 only if all pass")
    s.add_argument("cases", nargs="*", metavar="CASE", help="case or group names (default: all; see --list)")
    s.add_argument("--quick", action="store_true", help="sizes for a 2-core CPU (a few minutes)")
    s.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    s.add_argument("--precision", default=None, choices=["fp64", "fp32", "fp16"],
                   help="fluid precision for every fluid case (default: each case's own)")
    s.add_argument("--json", default=None, metavar="FILE", help="write every row as JSON")
    s.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    s.add_argument("--list", action="store_true", help="list the cases and exit")
    s.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    # test hook: multiplies every tolerance (0 makes every row fail); also $LBMDEM_VALIDATE_TOLERANCE_SCALE
    s.add_argument("--tolerance-scale", type=float, default=None, help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_validate)
    return s
