"""The default bed's measured grid convergence, per boundary model (``data/convergence_default_bed.json``,
k(N) = k_inf + a N^-p [+ b N^-q]): the estimated discretisation error of a single run
(:func:`discretisation_estimate_for`, and why it does not apply to a scene) and the correction of a
run to the grid limit with its uncertainty (:func:`model_correction`, ``run.sample_resolutions =
"model"``).

json + math: no Warp.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .convergence import _model_term

__all__ = ["CONVERGENCE_DATA", "MODEL_COVERAGE", "discretisation_estimate_for", "model_correction"]


# the default bed's measured convergence per boundary model (tools/fit_convergence_model.py writes it
# from levels of 6 to 64 cells/d on the CPU and an H100, docs/accuracy.md), as k(N) = k_inf + a N^-p
# [+ b N^-q], k_inf the bed's measured grid limit (its "limit" record)
CONVERGENCE_DATA = Path(__file__).parent / "data" / "convergence_default_bed.json"


def _model_key(scene):
    f = scene.fluid
    return f"interpolated:{f.interpolation}" if f.solid_boundary == "interpolated" else f.solid_boundary


def _estimate_does_not_apply(scene):
    """Why the default bed's measured convergence says nothing of this scene's error (None: it applies)."""
    kind = scene.kind
    if kind == "sphere_array":
        return ("a regular array's error is not a random bed's (at 8 cells/d its K moves by several % with "
                "the spheres' place within their cells, and its sign changes: docs/accuracy.md §2.2a); "
                "lbmdem validate zick_homsy_interpolated gives the error against Zick & Homsy")
    if kind == "image":
        return ("a voxel image's geometry is not the bed's spheres; run.resolutions (image.cells_per_voxel "
                "levels) measures this sample's own")
    if kind in ("permeability", "fluidization") and not scene.particles.frozen:
        return ("moving grains (particles.frozen = false) are partially saturated cells whose error is "
                "measured only for frozen beds")
    if kind == "fluidization":
        return "a fluidisation run's k is that of a bed that moves; no convergence is measured for it"
    if kind == "poiseuille":
        return ("a duct open on its sides (domain.lateral is not \"walls\") has no exact flow to compare with"
                if scene.domain.lateral != "walls" else "the run gave no positive k to compare with the exact duct flow")
    if kind != "permeability":
        return f"scene.kind = {kind!r} has no measured convergence"
    return None


def discretisation_estimate_for(scene, n=None):
    """The relative discretisation error of a single run at n cells/d (default the scene's), from the
    default bed's measured convergence of the scene's boundary model: {"relative": e (k_run =
    k_inf (1 + e), e relative to the grid-converged k), "basis": text}, or {"relative": nan, "basis":
    why unknown}.  Only a frozen bed of spheres (scene.kind = "permeability") takes the bed's model;
    every other scene that prints a k gets "unknown" with the reason and what measures it."""
    why = _estimate_does_not_apply(scene)
    if why is not None:
        return {"relative": float("nan"), "basis": f"unknown: {why}"}
    n = int(scene.domain.cells_per_diameter if n is None else n)
    key = _model_key(scene)
    try:
        data = json.loads(CONVERGENCE_DATA.read_text())
    except (OSError, ValueError):
        return {"relative": float("nan"), "basis": "unknown: no measured convergence model is installed"}
    model = data.get("models", {}).get(key)
    if model is None:
        return {"relative": float("nan"), "basis": f"unknown: no measured convergence model for {key}"}
    lo, hi = model["levels"][0], model["levels"][-1]
    # relative to the grid-converged k (the convention of docs/accuracy.md's tables): k_run = k_inf (1 + e),
    # e = a N^-p / k_inf (discretisation_estimate's is relative to the run's own k instead)
    # (a second term b N^-q where the measured error changes sign between the levels)
    k_inf, a, p, b, q = (float(model.get(x, 0.0)) for x in ("k_inf", "a", "p", "b", "q"))
    e = (_model_term(a, p, n) + _model_term(b, q, n)) / k_inf if k_inf > 0 and math.isfinite(k_inf) else float("nan")
    if not math.isfinite(e):
        return {"relative": float("nan"), "basis": f"unknown: the measured convergence model for {key} is not usable "
                                                   f"(k_inf = {k_inf:g})"}
    note = "" if lo <= n <= hi else f"; {n} cells/d is outside the measured {lo}-{hi}"
    return {"relative": e, "basis": f"the default bed's measured convergence with {key} ({lo}-{hi} cells/d, "
                                    f"docs/accuracy.md): an estimate for other beds{note}; "
                                    f"lbmdem run --converge measures this sample's own", "model": key}


#: the coverage factor of the model correction's standard uncertainties (its residual, the error's spread
#: between packings): about 95 %, as the band's sampling part
MODEL_COVERAGE = 2.0


def model_correction(solid_boundary: str, interpolation: str, n: int):
    """The measured convergence model's correction of a run at n cells/d50 to the grid limit
    (``run.sample_resolutions = "model"``): {"relative": e (k_run = k_inf (1 + e)), "uncertainty": u
    (relative half-width, √(the limit's half-range² + (2 × the model's residual rms)² + (2 × the error's
    standard deviation between packings)²): about 95 %, the residual and the spread being standard
    deviations, the limit's range a bound), "packing_spread_relative", "model",
    "levels", "basis"}, or {"error": why it cannot be used} (no model for the boundary, n outside the
    measured levels, no measured limit)."""
    key = f"interpolated:{interpolation}" if solid_boundary == "interpolated" else solid_boundary
    try:
        data = json.loads(CONVERGENCE_DATA.read_text())
    except (OSError, ValueError):
        return {"error": "no measured convergence model is installed"}
    models = data.get("models", {})
    model = models.get(key)
    if model is None:
        return {"error": f"no measured convergence model for fluid.solid_boundary {key!r} "
                         f"(measured: {', '.join(sorted(models))})"}
    lo, hi = int(model["levels"][0]), int(model["levels"][-1])
    if not lo <= int(n) <= hi:
        return {"error": f"domain.cells_per_diameter = {n} is outside the levels measured with {key}, {lo}..{hi}"}
    limit = data.get("limit") or {}
    k_inf = float(model.get("k_inf", float("nan")))
    rng = limit.get("range_m_s")
    if not rng or not k_inf > 0:
        return {"error": "the convergence data hold no measured grid limit"}
    a, p, b, q = (float(model.get(x, 0.0)) for x in ("a", "p", "b", "q"))
    e = (_model_term(a, p, n) + _model_term(b, q, n)) / k_inf
    half = 0.5 * (float(rng[1]) - float(rng[0])) / k_inf
    resid = float(model.get("residual_rms_relative", float("nan")))
    # the error differs from packing to packing: its spread measured at this level, or at the nearest coarser
    # level measured (coarser levels spread more)
    sp = model.get("packing_spread") or {}
    at = [(lv, sd) for lv, sd in zip(sp.get("levels", ()), sp.get("sd_relative", ())) if lv <= int(n)]
    if not at:
        measured = ", ".join(str(x) for x in sp.get("levels", ())) or "none"
        return {"error": f"the packing-to-packing spread of the error with {key} is not measured at or below "
                         f"{n} cells/d50 (measured at: {measured}): each packing's correction would hold an unknown "
                         f"error"}
    lv_sd, spread = at[-1]
    u = math.sqrt(half**2 + (MODEL_COVERAGE * resid) ** 2 + (MODEL_COVERAGE * spread) ** 2)
    if not (math.isfinite(e) and math.isfinite(u)):
        return {"error": f"the measured convergence model for {key} is not usable"}
    return {"relative": float(e), "uncertainty": float(u), "model": key, "levels": [lo, hi],
            "packing_spread_relative": float(spread),
            "basis": f"the default bed's measured convergence with {key} ({lo}-{hi} cells/d50): the run's k at {n} "
                     f"cells/d50 is {e * 100:+.2f} % from the grid limit; the band's grid part is the limit's half-range "
                     f"{half * 100:.2f} % ⊕ {MODEL_COVERAGE:g} × the model's residual {resid * 100:.2f} % ⊕ "
                     f"{MODEL_COVERAGE:g} × the error's spread between packings {spread * 100:.2f} % (measured at "
                     f"{lv_sd} cells/d50)"}
