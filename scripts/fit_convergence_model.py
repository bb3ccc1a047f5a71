"""Fit k(N) = k_inf + a N^-p per boundary model to resolution studies (scripts/converge_study.py's JSON
lines) and write warp_lbmdem/data/convergence_default_bed.json, which single-level runs use for their
discretisation estimate (warp_lbmdem.convergence.discretisation_estimate_for).

usage: python scripts/fit_convergence_model.py OUT.json [--k-inf-from BOUNDARY] STUDY.jsonl [...]

k_inf is the Richardson extrapolation of the three finest levels (observed order; the expected order 2
when the three do not converge monotonically); with --k-inf-from every model takes that boundary's
k_inf (the bed's grid-converged k does not depend on the boundary model: a model measured at coarse
levels only gets the limit the finest study measured).  a and p are then fitted by least squares to
log(k − k_inf) against log N over the levels with k − k_inf of one sign.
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
    d = k - k_inf
    use = np.sign(d) == np.sign(d[0])
    slope, icept = np.polyfit(np.log(n[use]), np.log(np.abs(d[use])), 1)
    return {"k_inf": float(k_inf), "a": float(np.sign(d[0]) * np.exp(icept)), "p": float(-slope),
            "levels": [int(x) for x in n], "k": [float(x) for x in k], "finest_three": st["levels"],
            "observed_order_finest": st["p_observed"], "warnings": st["warnings"]}


def main(argv):
    out, files = argv[0], argv[1:]
    common = None
    if files and files[0] == "--k-inf-from":
        common, files = files[1], files[2:]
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
    for b, byn in rows.items():
        if len(byn) >= 4:
            models[b] = fit(list(byn), list(byn.values()), k_inf=None if b == common else k_common)
            models[b]["devices"] = sorted(meta[b])
            models[b]["k_inf_from"] = common if (common and b != common) else b
    doc = {"about": "the default bed (scenes/default.toml's packing) at several resolutions, k(N) = k_inf + a N^-p "
                    "per fluid.solid_boundary[:interpolation]; written by scripts/fit_convergence_model.py from "
                    "scripts/converge_study.py runs (docs/accuracy.md)", "models": models}
    with open(out, "w") as fh:
        json.dump(doc, fh, indent=1)
    for b, m in models.items():
        print(b, f"k_inf={m['k_inf']:.5g} a={m['a']:.4g} p={m['p']:.3f}", m["levels"])


if __name__ == "__main__":
    main(sys.argv[1:])
