"""Print the README's Table 3 comparison from two run folders' results.json.

usage: python tools/table3.py RUN_FOLDER...
(runs of permeability_n039 / permeability_n046 at any resolutions: one row per run, and the ratio
k(0.46)/k(0.39) at each resolution that has both)
"""
import json
import sys
from pathlib import Path

EXPERIMENT = {0.39: 0.0037, 0.46: 0.0089}  # source study (0.39) and Fleshman & Rice 2014 (0.45)
SOURCE_LBM = {0.39: 0.0044, 0.46: 0.0079}  # the source study's LBM-DEM


def main(*folders):
    if not folders:
        raise SystemExit("give the run folders of permeability_n039 / permeability_n046 runs")
    rows = []
    for folder in folders:
        d = json.loads((Path(folder) / "results.json").read_text())
        sr = d["scene_resolved"]
        target = round(sr["particles"]["porosity"], 2)
        if target not in EXPERIMENT:
            raise SystemExit(f"{folder}: particles.porosity = {target}, not a Table 3 case (0.39 or 0.46)")
        rows.append((target, d, sr["domain"]["cells_per_diameter"]))
    print("| target n | measured n | cells per d50 | lattice | k measured (m/s) | vs experiment | vs source LBM-DEM "
          "| Carman–Kozeny (m/s) | Re | steps | device |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for target, d, cpd in rows:
        k = d["k_m_s"]
        print(f"| {target} | {d['porosity']:.3f} ± {d['porosity_uncertainty']:.3f} | {cpd} | "
              f"{'×'.join(str(v) for v in d['extra']['lattice_shape'])} | {k:.4f} | "
              f"{100 * (k / EXPERIMENT[target] - 1):+.0f} % ({EXPERIMENT[target]}) | "
              f"{100 * (k / SOURCE_LBM[target] - 1):+.0f} % ({SOURCE_LBM[target]}) | {d['carman_kozeny_k_m_s']:.4f} | "
              f"{d['reynolds']:.2f} | {d['steps']} | {d['device_name']} |")
    print()
    k = {(t, cpd): d["k_m_s"] for t, d, cpd in rows}
    for cpd in sorted({c for _, c in k}):
        if (0.39, cpd) in k and (0.46, cpd) in k:
            print(f"ratio k(0.46)/k(0.39) at {cpd} cells/d50 = {k[0.46, cpd] / k[0.39, cpd]:.2f} (source study: 1.80)")
    # resolution: with three resolutions of one case, the observed order p of k = k_inf + a N^-p; with two,
    # the Richardson estimate of k_inf for that order (or the default bed's 1.75, docs/accuracy.md §2.4)
    orders = {t: observed_order([(c, v) for (tt, c), v in sorted(k.items()) if tt == t][-3:])
              for t in EXPERIMENT if sum(tt == t for tt, _ in k) >= 3}
    p_all = next(iter(orders.values()), None)
    for t, p in orders.items():
        print(f"n = {t}: observed order of convergence p = {p:.2f} (from the three finest runs)")
    for t in EXPERIMENT:
        pts = [(c, v) for (tt, c), v in sorted(k.items()) if tt == t]
        if len(pts) >= 2:
            p = orders.get(t, p_all or 1.75)
            (n1, k1), (n2, k2) = pts[-2:]
            kinf = k2 + (k2 - k1) / ((n2 / n1) ** p - 1.0)
            print(f"n = {t}: Richardson k(inf) from {n1} and {n2} cells/d50 with p = {p:.2f}: {kinf:.4f} m/s "
                  f"(experiment {EXPERIMENT[t]}, source LBM-DEM {SOURCE_LBM[t]})")


def observed_order(pts):
    """p of k = k_inf + a N^-p through three points (N, k), by bisection on the ratio of differences."""
    (n1, k1), (n2, k2), (n3, k3) = pts
    r = (k1 - k2) / (k2 - k3)

    def g(p):
        return (n1 ** -p - n2 ** -p) / (n2 ** -p - n3 ** -p) - r

    lo, hi = 0.05, 8.0
    if g(lo) * g(hi) > 0:
        return float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if g(lo) * g(mid) <= 0 else (mid, hi)
    return 0.5 * (lo + hi)


if __name__ == "__main__":
    main(*sys.argv[1:])
