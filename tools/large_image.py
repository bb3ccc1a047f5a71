"""A large synthetic image sample for the size records of docs/performance.md (a 256³ image
on the CPU, 512³ on a GPU): overlapping spheres of D voxels, periodic, porosity ~N, written as .npy with
a scene file beside it. Then, e.g.:

    python tools/large_image.py 256 /tmp/big            # /tmp/big/image_256.npy, /tmp/big/image_256.toml
    lbmdem run /tmp/big/image_256.toml --plan
    /usr/bin/time -v lbmdem run /tmp/big/image_256.toml --set run.max_steps=200 --out /tmp/big/run

usage: python tools/large_image.py N OUT_DIR [D] [POROSITY] [SEED]      (default D 16, porosity 0.40, seed 0)
"""
import sys
import time
from pathlib import Path

import numpy as np

from isotropic_tensor import periodic_spheres


def main():
    n, out = int(sys.argv[1]), Path(sys.argv[2])
    d = float(sys.argv[3]) if len(sys.argv) > 3 else 16.0
    por = float(sys.argv[4]) if len(sys.argv) > 4 else 0.40
    seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    img = periodic_spheres(n, d, por, seed)
    np.save(out / f"image_{n}.npy", img)
    (out / f"image_{n}.toml").write_text(
        f'# {n}³ voxels of overlapping spheres (d = {d:g} voxels, periodic), written by tools/large_image.py\n'
        f'[scene]\nname = "image_{n}"\nkind = "image"\n[fluid]\ntau = 1.0\n[domain]\nlateral = "periodic"\n'
        f'buffer_cells = 3\n[image]\nfile = "image_{n}.npy"\nvoxel_size_m = 1.0e-5\n'
        f'[run]\nmax_steps = 20000\nmin_steps = 1000\nconvergence_tol = 1.0e-4\ncheck_interval = 100\noutput_frames = 0\n')
    print(f"{out / f'image_{n}.npy'}: {n}³, porosity {1 - img.mean():.3f}, {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
