"""The GPU size record: a 512³ image sample (tools/large_image.py's sample: overlapping spheres of 16 voxels,
periodic, porosity ~0.40) on one GPU, through the Python API (no USD or PNG needed): set-up time, the
device memory actually held (peak of nvidia-smi's memory.used, sampled every 0.2 s), the fluid step's
time and a run to steady state within a wall budget; one JSON line to stdout.

usage: python benchmarks/gpu_image512.py [N] [--device cuda:0] [--budget-s S] [--tol T]
"""
import argparse
import json
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from isotropic_tensor import periodic_spheres  # noqa: E402


def gpu_mem_sampler(stop, peak):
    while not stop.is_set():
        try:
            out = subprocess.run(["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits"],
                                 capture_output=True, text=True, timeout=5).stdout.split()
            peak[0] = max(peak[0], float(out[0]))
        except Exception:
            pass
        stop.wait(0.2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("n", nargs="?", type=int, default=512)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--budget-s", type=float, default=240.0)
    ap.add_argument("--tol", type=float, default=1e-4)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from warp_lbmdem.scene import scene_from_dict
    from warp_lbmdem.simulation import Simulation

    stop, peak = threading.Event(), [0.0]
    th = threading.Thread(target=gpu_mem_sampler, args=(stop, peak), daemon=True)
    th.start()
    t0 = time.perf_counter()
    img = periodic_spheres(a.n, 16.0, 0.40, 0)
    t_img = time.perf_counter() - t0
    sc = scene_from_dict({"scene": {"kind": "image", "name": f"image_{a.n}"}, "fluid": {"tau": 1.0},
                          "domain": {"buffer_cells": 3, "lateral": "periodic"},
                          "image": {"voxel_size_m": 1e-5},
                          "run": {"max_steps": 200000, "min_steps": 1000, "convergence_tol": a.tol,
                                  "check_interval": 100, "output_frames": 0}})
    t1 = time.perf_counter()
    sim = Simulation(sc, device=a.device, image=img)
    import warp as wp
    wp.synchronize_device(a.device)
    t_setup = time.perf_counter() - t1
    sim.advance(100)  # modules loaded, lists built
    wp.synchronize_device(a.device)
    t2 = time.perf_counter()
    sim.advance(200)
    wp.synchronize_device(a.device)
    step_s = (time.perf_counter() - t2) / 200
    cells = int(np.prod(sim.shape))
    # to steady state within the budget
    t3 = time.perf_counter()
    max_steps = 300 + int(max(0.0, a.budget_s) / max(step_s, 1e-6))
    r = sim.run(max_steps=max_steps)
    t_run = time.perf_counter() - t3
    stop.set()
    th.join(1.0)
    res = {"n": a.n, "device": wp.get_device(a.device).name, "shape": list(sim.shape), "cells": cells,
           "porosity": float(1 - img.mean()), "image_s": round(t_img, 1), "setup_s": round(t_setup, 1),
           "step_ms": round(1e3 * step_s, 2), "mlups": round(cells / step_s / 1e6, 0),
           "peak_gpu_mem_mib": peak[0], "steps": r.steps, "converged": bool(r.converged),
           "run_s": round(t_run, 1), "k_m_s": r.k_m_s if hasattr(r, "k_m_s") else r.as_dict().get("k_m_s")}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
