"""The frozen bed's fluid steps with fluid.storage = "lattice" and "fluid" on one device:
the fluid cells' populations and the macroscopic fields after the same steps (replayed from CUDA
graphs where the device has them), compared bit for bit.  One JSON line on stdout.
usage: python benchmarks/gpu_fluid_storage.py [device] [cells_per_diameter] [steps] [precisions, e.g. fp32,fp16]"""
import json, os, sys
import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()
from warp_lbmdem.packing import Packing
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

dev = wp.get_device(sys.argv[1] if len(sys.argv) > 1 else None)
cpd = int(sys.argv[2]) if len(sys.argv) > 2 else 12
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 40
precisions = (sys.argv[4] if len(sys.argv) > 4 else "fp32,fp16").split(",")
pk = "gpu_inputs/default_packing.npz"
packing = Packing.load(pk) if os.path.exists(pk) else None
out = {}
for storage in ("lattice", "fluid"):
    for precision in precisions:
        sim = Simulation(load_scene("default", overrides=[f"domain.cells_per_diameter={cpd}",
                                                          f"fluid.storage={storage}", f"fluid.precision={precision}"]),
                         device=dev, packing=packing)
        packing = sim.packing
        for i in range(steps):
            sim.step(macro=(i == steps - 1))
        wp.synchronize_device(dev)
        fluid = ~sim.fluid_model.solid.reshape(-1)
        out[storage, precision] = (sim.fluid_state.f_lattice()[:, fluid], sim.fluid_state.rho.numpy(),
                                   sim.fluid_state.u.numpy(), sim.graph_replays)
row = {"script": "gpu_fluid_storage", "device": dev.alias, "device_name": dev.name, "cells_per_diameter": cpd,
       "steps": steps}
for precision in precisions:
    a, b = out["lattice", precision], out["fluid", precision]
    row[precision] = {"f_equal": bool(np.array_equal(a[0], b[0])), "rho_equal": bool(np.array_equal(a[1], b[1])),
                      "u_equal": bool(np.array_equal(a[2], b[2])),
                      "f_max_abs_diff": float(np.max(np.abs(a[0].astype(np.float64) - b[0].astype(np.float64)))),
                      "f_max_abs": float(np.max(np.abs(a[0].astype(np.float64)))), "graph_replays": [a[3], b[3]]}
print(json.dumps(row))
