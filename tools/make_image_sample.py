"""Write the small synthetic segmented image of the packaged scene ``image_sample`` (scenes/image_sample.npy).

A few overlapping spheres in a 32 x 32 x 40 voxel box (z, y, x order), smoothed random noise added to
the distance field, thresholded: 1 = solid, 0 = pore. Deterministic (seeded); about 41 kB.

    python tools/make_image_sample.py [out.npy]
"""

import sys
from pathlib import Path

import numpy as np


def make_image_sample(shape=(40, 32, 32), n_spheres=40, radius=6.0, noise=0.8, seed=3):
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    z, y, x = np.meshgrid(np.arange(nz) + 0.5, np.arange(ny) + 0.5, np.arange(nx) + 0.5, indexing="ij")
    field = np.full(shape, np.inf)
    centres = rng.uniform((0, 0, 0), (nz, ny, nx), size=(n_spheres, 3))
    for cz, cy, cx in centres:
        dy = np.minimum(abs(y - cy), ny - abs(y - cy))  # periodic laterally
        dx = np.minimum(abs(x - cx), nx - abs(x - cx))
        field = np.minimum(field, np.sqrt((z - cz) ** 2 + dy**2 + dx**2) - radius)
    # noise: a white field smoothed by a few box passes (numpy only)
    n = rng.normal(size=shape)
    for _ in range(2):
        for a in range(3):
            n = (np.roll(n, 1, a) + n + np.roll(n, -1, a)) / 3.0
    n /= n.std()
    return (field + noise * n < 0.0).astype(np.uint8)


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "scenes" / "image_sample.npy"
    img = make_image_sample()
    np.save(out, img)
    print(f"{out}: shape {img.shape} (z, y, x), porosity {1.0 - img.mean():.3f}, {out.stat().st_size} bytes")
