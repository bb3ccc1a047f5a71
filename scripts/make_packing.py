"""Make a scene's packing (as `lbmdem run` would: deposited on the CPU) and save it as an .npz.

usage: python scripts/make_packing.py SCENE OUT.npz
Used for the GPU session's Table 3 runs (gpu_inputs/packing_n039.npz, packing_n046.npz), which
then rerun the 8 cells/d CPU runs' grains at finer lattices.
"""
import sys
import time

from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import scene_packing


def main(name, out):
    t0 = time.perf_counter()
    pk = scene_packing(load_scene(name), log=print)
    pk.save(out)
    print(f"{name}: {pk.count} grains, saved {out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main(*sys.argv[1:3])
