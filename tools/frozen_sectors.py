"""DRAM sectors the frozen bed's step touches, counted on the CPU from the real lattice (docs/
performance.md, "Bytes per cell of a bed"): every population of a fluid cell is read once and written once per step;
the memory system moves whole 32-byte sectors, so a run of fluid cells along x that does not fill
its sectors drags the solid cells' bytes beside it along.  Counts, per step and storage precision:
  useful  19 × fluid cells × bytes per population, read and written;
  L2 ideal: distinct sectors holding fluid cells' populations (an L2 that keeps every sector a
  warp shares with its neighbour until that neighbour has read it);
  per warp: the sectors each warp's 19 loads and 19 stores touch, summed (no reuse between warps),
  for the launch over the fluid-cell list (32 consecutive fluid cells a warp) and over the lattice
  (32 consecutive cells a warp, the solid ones idle);
  compacted storage (the layout fluid.storage = "fluid" implements with its own column lookup): only the fluid cells' populations
  stored, in lattice order (a fluid cell's column is its rank among the fluid cells), one thread
  per fluid cell.
usage: python tools/frozen_sectors.py [cells_per_diameter]"""
import os, sys, time
import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
from warp_lbmdem.kernels.lattice import E, OPP, Q
from warp_lbmdem.packing import Packing
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

cpd = int(sys.argv[1]) if len(sys.argv) > 1 else 36
pk = "gpu_inputs/default_packing.npz"
t0 = time.time()
sim = Simulation(load_scene("default", overrides=[f"domain.cells_per_diameter={cpd}"]), device="cpu",
                 packing=Packing.load(pk) if os.path.exists(pk) else None)
m = sim.fluid_model
nx, ny, nz = m.shape
n = nx * ny * nz
solid = np.asarray(m.solid, dtype=bool).reshape(-1)
fluid = np.flatnonzero(~solid)
per = {"fp32": 4, "fp16": 2}
print(f"lattice {m.shape}, {n} cells, {len(fluid)} fluid ({len(fluid) / n:.3f}); built in {time.time() - t0:.0f} s")
z, rem = np.divmod(fluid, nx * ny)
y, x = np.divmod(rem, nx)
pull, slots, bounce_store = [], [], []
for q in range(Q):
    ex, ey, ez = E[q]
    sx, sy, sz = (x - ex) % nx, (y - ey) % ny, z - ez  # periodic x, y; z ends in the pressure faces
    inside = (sz >= 0) & (sz < nz)
    src = (np.clip(sz, 0, nz - 1) * ny + sy) * nx + sx
    bounce = inside & solid[src]
    # the pulled address: the neighbour's population q, or this cell's opposite one (bounce)
    pull.append((np.where(bounce, OPP[q], q), np.where(bounce | ~inside, fluid, src)))
    # bounce slots (the solver's bounce_slots option): always the neighbour's population q (a solid neighbour's slot holds
    # the bounce-back), and population opp(q) also stored into the solid node it heads into
    slots.append((np.full(len(fluid), q), np.where(inside, src, fluid)))
    bounce_store.append((bounce, np.full(len(fluid), OPP[q]), src))  # (cells storing, row, column)


def warp_sectors(warp, rows_cols, cps):
    total = 0
    for row, col in rows_cols:
        key = (warp.astype(np.int64) * 2 * Q + row) * (n // cps + 1) + col // cps
        total += len(np.unique(key))
    return total


rank = np.full(n, -1, dtype=np.int64)
rank[fluid] = np.arange(len(fluid))
compacted = [(row, rank[col]) for row, col in pull]  # the pulled addresses in fluid-only storage

for prec, b in per.items():
    cps = 32 // b  # cells per sector
    useful = 2 * Q * len(fluid) * b
    ideal = 2 * Q * len(np.unique(fluid // cps)) * 32
    line = f"{prec}: useful {useful / 1e9:.3f} GB, L2-ideal sectors {ideal / 1e9:.3f} GB ({ideal / useful:.2f}x)"
    for launch, warp in (("list", np.arange(len(fluid)) // 32), ("lattice", fluid // 32)):
        own = [(np.full(len(fluid), q), fluid) for q in range(Q)]
        stores = warp_sectors(warp, own, cps)
        per_warp = (warp_sectors(warp, pull, cps) + stores) * 32
        line += f"\n  {launch} launch, pulled bounce: per-warp sectors {per_warp / 1e9:.3f} GB ({per_warp / useful:.2f}x)"
        extra = sum(int(m.sum()) for m, _, _ in bounce_store)
        bs = warp_sectors(warp, slots, cps) + stores
        for m_, row, col in bounce_store:
            key = (warp[m_].astype(np.int64) * 2 * Q + row[m_]) * (n // cps + 1) + col[m_] // cps
            bs += len(np.unique(key))
        line += (f"; bounce slots: {bs * 32 / 1e9:.3f} GB ({bs * 32 / useful:.2f}x, {extra / 1e6:.2f} M bounce "
                 f"stores)")
    # a fluid cell's column is its rank among the fluid cells (a pull's column is always a fluid cell)
    warp = np.arange(len(fluid)) // 32
    own = [(np.full(len(fluid), q), np.arange(len(fluid))) for q in range(Q)]
    cs = (warp_sectors(warp, compacted, cps) + warp_sectors(warp, own, cps)) * 32
    line += f"\n  compacted storage (fluid cells only), pulled bounce: per-warp sectors {cs / 1e9:.3f} GB ({cs / useful:.2f}x)"
    print(line + " per step")
