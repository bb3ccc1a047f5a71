"""Fit k(N) = k_inf + a N^-p per boundary model to resolution studies (tools/converge_study.py's JSON
lines) and write warp_lbmdem/data/convergence_default_bed.json, which single-level runs use for their
discretisation estimate (warp_lbmdem.convergence_model.discretisation_estimate_for).

usage: python tools/fit_convergence_model.py OUT.json [--k-inf-from BOUNDARY | --limit K LO HI BASIS]
       [--spread SEEDS.jsonl ...] STUDY.jsonl [...]

k_inf is the Richardson extrapolation of the three finest levels (observed order; the expected order 2
when the three do not converge monotonically); with --k-inf-from every model takes that boundary's
k_inf (the bed's grid-converged k does not depend on the boundary model: a model measured at coarse
levels only gets the limit the finest study measured).  a and p are then fitted by least squares to
log(k − k_inf) against log N over the levels with k − k_inf of one sign; where the error changes sign
between the levels, k − k_inf = a N^-2 + b N^-q (second order, and one higher-order term).  --limit K LO HI BASIS: every
model takes the bed's measured grid limit K (m/s), known to [LO, HI], for the reason BASIS (written into
the file's "limit" record, which the default_bed_ladder validation row compares with).  --spread
SEEDS.jsonl: studies of several packings of the sand (rows with "seed"); each model gets the measured
packing-to-packing spread of its relative error per level ("packing_spread"), which the error of a
correction by the model (run.sample_resolutions = "model") includes.
"""

import json
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, __import__("os").path.join(__import__("os").path.dirname(__file__), ".."))

from warp_lbmdem.convergence import convergence_study  # noqa: E402


def fit(levels, ks, k_inf=None):
    order = np.argsort(levels)
    n = np.asarray(levels, dtype=float)[order]
    k = np.asarray(ks, dtype=float)[order]
    st = convergence_study(n[-3:], k[-3:]).as_dict()
    if k_inf is None:
        k_inf = st["f_ext"]
    e = (k - k_inf) / k_inf  # the relative error each level's k has
    out = {"k_inf": float(k_inf), "levels": [int(x) for x in n], "k": [float(x) for x in k],
           "finest_three": st["levels"], "observed_order_finest": st["p_observed"], "warnings": st["warnings"]}
    # least squares in the relative error itself (what a single run's estimate is used for): one term
    # e = c N^-p, or, where the error changes sign between the levels, a second-order leading term and
    # one higher-order term of the other sign, e = c N^-2 + c2 N^-q
    two = not np.all(np.sign(e) == np.sign(e[0])) and len(n) >= 5
    best = None
    # two terms: each level's error to about a tenth of itself (a fine level's to 0.1 %); one term: plain
    w = 1.0 / (np.abs(e) + 0.01) if two else np.ones_like(e)
    for x in np.arange(2.2 if two else 0.5, 8.0, 0.005):
        A = np.stack([n**-2.0, n**-x], 1) if two else (n**-x)[:, None]
        coef, *_ = np.linalg.lstsq(A * w[:, None], e * w, rcond=None)
        r = float(np.sum(((A @ coef - e) * w) ** 2))
        if best is None or r < best[0]:
            best = (r, x, coef)
    r, x, coef = best
    if two:
        out.update(a=float(coef[0] * k_inf), p=2.0, b=float(coef[1] * k_inf), q=float(x))
    else:
        out.update(a=float(coef[0] * k_inf), p=float(x))
    A = np.stack([n**-2.0, n**-x], 1) if two else (n**-x)[:, None]
    out["residual_rms_relative"] = float(np.sqrt(np.mean((A @ coef - e) ** 2)))
    return out


#: the level each packing's own grid limit is read at in a study of several packings (--spread): the
#: parabolic rule at its finest level there (within 0.2 % of the first packing's limit from 24 cells/d50)
SPREAD_REFERENCE = "interpolated:parabolic"


def packing_spread(files):
    """{boundary: {"levels", "sd_relative", "seeds", "reference"}} from studies of several packings (rows with
    "seed"): at each level measured on three packings or more, the sample standard deviation over the
    packings of the level's relative error e = k / k_ref − 1, k_ref the packing's SPREAD_REFERENCE k at its
    finest level (levels coarser than it only)."""
    by = defaultdict(dict)  # (boundary, seed) -> {n: k}
    for f in files:
        for line in open(f):
            if line.startswith("{"):
                r = json.loads(line)
                by[(r["boundary"], int(r["seed"]))][int(r["cells_per_diameter"])] = r["k_m_s"]
    ref = {seed: (max(lv), lv[max(lv)]) for (b, seed), lv in by.items() if b == SPREAD_REFERENCE}
    out = {}
    for b in sorted({b for b, _ in by}):
        levels = sorted({n for (bb, seed), lv in by.items() if bb == b and seed in ref for n in lv})
        rows = {"levels": [], "sd_relative": [], "seeds": [], "reference": f"{SPREAD_REFERENCE} at each packing's "
                                                                            "finest level"}
        for n in levels:
            e = [lv[n] / ref[seed][1] - 1.0 for (bb, seed), lv in sorted(by.items())
                 if bb == b and seed in ref and n in lv and n < ref[seed][0]]
            if len(e) >= 3:
                rows["levels"].append(n)
                rows["sd_relative"].append(float(np.std(e, ddof=1)))
                rows["seeds"].append(len(e))
        if rows["levels"]:
            out[b] = rows
    return out


def main(argv):
    out, files = argv[0], argv[1:]
    spread_files = []
    while "--spread" in files:
        i = files.index("--spread")
        spread_files.append(files[i + 1])
        files = files[:i] + files[i + 2:]
    common = limit = None
    if files and files[0] == "--k-inf-from":
        common, files = files[1], files[2:]
    elif files and files[0] == "--limit":
        limit = {"k_m_s": float(files[1]), "range_m_s": [float(files[2]), float(files[3])], "basis": files[4]}
        files = files[5:]
    rows = defaultdict(dict)
    meta = {}
    for f in files:
        for line in open(f):
            if line.startswith("{"):
                r = json.loads(line)
                rows[r["boundary"]][int(r["cells_per_diameter"])] = r["k_m_s"]
                meta.setdefault(r["boundary"], set()).add(r.get("device", "?"))
    models = {}
    k_common = fit(list(rows[common]), list(rows[common].values()))["k_inf"] if common else None
    if limit is not None:
        k_common = limit["k_m_s"]
    for b, byn in rows.items():
        if len(byn) >= 4:
            models[b] = fit(list(byn), list(byn.values()), k_inf=None if (b == common and limit is None) else k_common)
            models[b]["devices"] = sorted(meta[b])
            models[b]["k_inf_from"] = "limit" if limit else (common if (common and b != common) else b)
    for b, sp in packing_spread(spread_files).items():
        if b in models:
            models[b]["packing_spread"] = sp
    doc = {"about": "the default bed (scenes/default.toml's packing) at several resolutions, k(N) = k_inf + a N^-p "
                    "per fluid.solid_boundary[:interpolation]; written by tools/fit_convergence_model.py from "
                    "tools/converge_study.py runs (docs/accuracy.md)", "models": models}
    if limit is not None:
        doc["limit"] = limit
    with open(out, "w") as fh:
        json.dump(doc, fh, indent=1)
    for b, m in models.items():
        print(b, f"k_inf={m['k_inf']:.5g} a={m['a']:.4g} p={m['p']:.3f}", f"b={m.get('b', 0):.4g} q={m.get('q', 0):.3f}",
              m["levels"])


if __name__ == "__main__":
    main(sys.argv[1:])
