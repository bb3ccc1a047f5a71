"""The permeability tensor of statistically isotropic images (the check that the
diagonal is equal within its sampling scatter and the off-diagonals vanish): overlapping spheres of D voxels at uniform random centres in a cube of L voxels,
periodic on every axis, run with image.tensor (flow along x, y and z) driven by a body force on the
periodic sample (flow.driver = "body_force", the default here) or by pressure faces with buffer layers
and periodic sides (DRIVER=pressure in the environment). Prints, per seed, the diagonal, the largest off-diagonal |K_ab| / mean(K_aa),
the symmetry error, and over all seeds the scatter of the diagonal entries (std / mean), which is
the sampling scatter the off-diagonals are compared with (docs/reference.md quotes the result).

usage: python tools/isotropic_tensor.py [L] [D] [POROSITY] [SEED ...]     (default 40 10 0.45 0 1 2)
"""
import math
import os
import sys
import time
import warnings

import numpy as np

from warp_lbmdem.scene import scene_from_dict
from warp_lbmdem.simulation import Simulation


def periodic_spheres(L, d, porosity, seed):
    """A periodic L³ image (uint8, 1 = solid) of overlapping spheres of diameter d voxels whose expected
    porosity is ``porosity`` (Boolean model: n = exp(−ρ V), ρ the centre density); each sphere marks
    only the voxels of its bounding box, wrapped."""
    rng = np.random.default_rng(seed)
    v = math.pi / 6.0 * d**3
    count = max(1, int(round(-math.log(porosity) * L**3 / v)))
    solid = np.zeros((L, L, L), dtype=bool)
    h = int(math.ceil(d / 2.0)) + 1
    off = np.arange(-h, h + 1)
    for c in rng.uniform(0, L, size=(count, 3)):
        idx = [(np.floor(c[a]).astype(int) + off) for a in range(3)]
        dz, dy, dx = [(idx[a] + 0.5 - c[a]) for a in range(3)]
        ball = dz[:, None, None] ** 2 + dy[None, :, None] ** 2 + dx[None, None, :] ** 2 < (d / 2.0) ** 2
        solid[np.ix_(idx[0] % L, idx[1] % L, idx[2] % L)] |= ball
    return solid.astype(np.uint8)


def main():
    a = [float(x) for x in sys.argv[1:]]
    L, d, n = (int(a[0]) if a else 40), (a[1] if len(a) > 1 else 10.0), (a[2] if len(a) > 2 else 0.45)
    seeds = [int(s) for s in a[3:]] or [0, 1, 2]
    warnings.simplefilter("ignore")
    diag, offs = [], []
    for seed in seeds:
        img = periodic_spheres(L, d, n, seed)
        sc = scene_from_dict({"scene": {"kind": "image"}, "image": {"voxel_size_m": 1e-5, "tensor": True},
                              "fluid": {"tau": 1.0}, "domain": {"buffer_cells": 3, "lateral": "periodic"},
                              "flow": {"driver": os.environ.get("DRIVER", "body_force")},
                              "run": {"max_steps": 30000, "min_steps": 1000, "convergence_tol": 1e-5,
                                      "check_interval": 200, "output_frames": 0}})
        t0 = time.perf_counter()
        sim = Simulation(sc, device="cpu", image=img)
        r = sim.run()
        K = np.asarray(r.extra["tensor"]["K_tensor_m2"])
        kd = np.diag(K)
        off = max(abs(K[i, j]) for i in range(3) for j in range(3) if i != j) / kd.mean()
        diag.extend(kd.tolist())
        offs.append(off)
        sym = max(r.extra["tensor"]["symmetry_error"].values())
        print(f"seed {seed}: porosity {1 - img.mean():.3f}, K_xx/yy/zz = {kd[0]:.4g} / {kd[1]:.4g} / {kd[2]:.4g} m², "
              f"largest |K_ab| / mean K_aa = {off:.2%}, symmetry error {sym:.2%}, converged {r.converged}, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    diag = np.asarray(diag)
    print(f"{L}³ voxels, d = {d:g}, {sc.flow.driver} drive: diagonal entries over {len(seeds)} seeds: mean {diag.mean():.4g} m², "
          f"scatter (std / mean) {diag.std(ddof=1) / diag.mean():.2%}; largest off-diagonal / diagonal "
          f"{max(offs):.2%} (mean {np.mean(offs):.2%})")


if __name__ == "__main__":
    main()
