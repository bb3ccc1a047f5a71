"""The fluid solver on cuda:0: Poiseuille, duct and sphere-array checks against their analytic values, then
`bench_lbm` at each size given (default 256³) for fp32 TRT/BGK, fp16 and fp64; JSON in $OUT/gpu_lbm.json.

usage: python benchmarks/gpu_lbm.py [SIZE ...]"""
import json, os, sys, time
import numpy as np
import warp as wp
wp.init()
from warp_lbmdem.validation import flows
from warp_lbmdem.bench import bench_lbm, copy_bandwidth

out = os.environ.get("OUT", ".")
res = {"device": wp.get_device("cuda:0").name}  # the driver: nvidia-smi in benchmarks/run.sh info
t = time.time()
checks = {}
checks["poiseuille_trt_fp32"] = flows.poiseuille_plane(height=16, device="cuda:0")["l2"]
checks["poiseuille_trt_fp16"] = flows.poiseuille_plane(height=16, precision="fp16", tol=1e-3, device="cuda:0")["l2"]
checks["poiseuille_pressure"] = flows.poiseuille_plane(height=16, driver="pressure", device="cuda:0")["l2"]
checks["duct16"] = flows.square_duct(width=16, tau=1.0, device="cuda:0")["l2"]
ks = [flows.sc_array_bounce_back(n=12, tau=tt, precision="fp64", tol=1e-9, device="cuda:0")["permeability"] for tt in (0.6, 1.0, 2.0)]
checks["sc_trt_tau_spread"] = (max(ks) - min(ks)) / np.mean(ks)
checks["seconds"] = time.time() - t
res["checks"] = checks
print(json.dumps(checks, indent=1), flush=True)
rows = []
for size in [int(s) for s in sys.argv[1:]] or [256]:
    for prec in ("fp32", "fp16", "fp64"):
        for coll in ("trt", "bgk") if prec == "fp32" else ("trt",):
            r = bench_lbm(size=size, steps=40, collision=coll, precision=prec, device="cuda:0")
            rows.append(r)
            print(f"{size}^3 {coll} {prec}: {r['mlups']:.0f} MLUPS, {r['achieved_gb_s']:.0f} GB/s, "
                  f"{100*r['fraction_of_copy_bandwidth']:.1f}% of copy {r['copy_bandwidth_gb_s']:.0f} GB/s", flush=True)
res["bench"] = rows
json.dump(res, open(os.path.join(out, "gpu_lbm.json"), "w"), indent=1, default=float)
