"""Make a scene's packing (as `lbmdem run` would: deposited on the CPU) and save it as an .npz.

usage: python tools/make_packing.py SCENE OUT.npz
The GPU benchmarks read such files (benchmarks/README.md: gpu_inputs/default_packing.npz, and
gpu_inputs/packing_n039.npz, packing_n046.npz for Table 3), so a finer lattice reruns the CPU runs' grains
without a packing run on the GPU.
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
