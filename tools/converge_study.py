"""One packing at several resolutions and boundary models: k per level, as JSON lines (the data behind
docs/accuracy.md's resolution studies and warp_lbmdem/data/convergence_default_bed.json).

usage: python tools/converge_study.py SCENE PACKING.npz BOUNDARIES CELLS [--tol T] [--device D]
       [--out FILE] [--max-steps N] [--budget-s S] [--set KEY=VALUE ...]

BOUNDARIES: comma list of fluid.solid_boundary values, "interpolated" optionally with ":RULE"
(interpolated:cli, interpolated:linear, psm, bounce_back).  CELLS: comma list of cells per d50.
PACKING.npz: a packing file (tools/make_packing.py); when it does not exist, the scene's packing is
made (on the CPU, as every generated bed) and saved there first.  Runs stop early when --budget-s is spent (each line is
written as soon as its run ends).
"""

import argparse
import json
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import warp as wp  # noqa: E402

from warp_lbmdem.packing import Packing  # noqa: E402
from warp_lbmdem.scene import load_scene, parse_set  # noqa: E402
from warp_lbmdem.simulation import Simulation, scene_packing  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("packing")
    ap.add_argument("boundaries")
    ap.add_argument("cells")
    ap.add_argument("--tol", type=float, default=2e-4)
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--max-steps", type=int, default=60000)
    ap.add_argument("--budget-s", type=float, default=1e9)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a further scene override for every run (e.g. fluid.precision=fp64); repeatable")
    a = ap.parse_args(argv)
    extra = parse_set(a.set)  # (parsed once, before any run)
    warnings.simplefilter("ignore")
    wp.config.quiet = True
    t_start = time.perf_counter()
    if os.path.exists(a.packing):
        pk = Packing.load(a.packing)
    else:
        pk = scene_packing(load_scene(a.scene))
        pk.save(a.packing)
    out = open(a.out, "a") if a.out else sys.stdout
    for b in a.boundaries.split(","):
        sb, _, rule = b.partition(":")
        for n in (int(c) for c in a.cells.split(",")):
            if time.perf_counter() - t_start > a.budget_s:
                print(f"budget spent: skipped {b} at {n} cells/d", file=sys.stderr, flush=True)
                continue
            ov = {"domain.cells_per_diameter": n, "fluid.solid_boundary": sb, "run.max_steps": a.max_steps,
                  "run.convergence_tol": a.tol, "particles.source": "file", "particles.file": os.path.abspath(a.packing)}
            if rule:
                ov["fluid.interpolation"] = rule
            ov.update(extra)
            sc = load_scene(a.scene, overrides=ov)
            t = time.perf_counter()
            sim = Simulation(sc, device=a.device, packing=pk)
            r = sim.run()
            row = {"scene": a.scene, "boundary": b, "cells_per_diameter": n, "k_m_s": r.k_m_s, "steps": r.steps,
                   "converged": r.converged, "wall_s": round(time.perf_counter() - t, 2), "lattice": list(sim.shape),
                   "porosity": r.porosity, "seed": pk.parameters.get("seed"), "tol": a.tol, "device": sim.device.name, "storage": sim.fluid_model.storage,
                   "precision": sc.get("fluid.precision"), "set": a.set}
            print(json.dumps(row), file=out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
