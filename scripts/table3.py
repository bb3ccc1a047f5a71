"""Print the README's Table 3 comparison from two run folders' results.json.

usage: python scripts/table3.py RUN_N039 RUN_N046 [RUN_N039 RUN_N046 ...]
(one pair of run folders per resolution; one row per run, and the ratio k(0.46)/k(0.39) per pair)
"""
import json
import sys
from pathlib import Path

EXPERIMENT = {0.39: 0.0037, 0.46: 0.0089}  # source study (0.39) and Fleshman & Rice 2014 (0.45)
SOURCE_LBM = {0.39: 0.0044, 0.46: 0.0079}  # the source study's LBM-DEM


def main(*folders):
    if not folders or len(folders) % 2:
        raise SystemExit("give the run folders in pairs: RUN_N039 RUN_N046 [RUN_N039 RUN_N046 ...]")
    rows = []
    for i, folder in enumerate(folders):
        d = json.loads((Path(folder) / "results.json").read_text())
        cpd = d["scene_resolved"]["domain"]["cells_per_diameter"]
        rows.append((0.39 if i % 2 == 0 else 0.46, d, cpd))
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
    for j in range(0, len(rows), 2):
        (_, d39, cpd), (_, d46, _) = rows[j], rows[j + 1]
        print(f"ratio k(0.46)/k(0.39) at {cpd} cells/d50 = {d46['k_m_s'] / d39['k_m_s']:.2f} (source study: 1.80)")


if __name__ == "__main__":
    main(*sys.argv[1:])
