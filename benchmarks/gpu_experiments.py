"""GPU probes that are not product benchmarks (docs/performance.md log): the fp16 kernel with
round-to-nearest instead of stochastic rounding (its ceiling without the dither; `perf` in the same
call gives the stochastic row); the frozen bed at 36 cells/d launched over the list of its fluid
cells (FluidSolver.compact_default = True; `perf` measures the default, the whole lattice).
One JSON row per variant on stdout and in $OUT/experiments.json."""
import dataclasses, json, os, sys
import warp as wp
wp.init()
from warp_lbmdem import lbm
from warp_lbmdem.bench import bench_coupled, bench_lbm

size = int(sys.argv[1]) if len(sys.argv) > 1 else 256
orig = lbm.FluidModel.step_config
rows = []
for prec, rounding in [(p.split(":")[0], p.split(":")[1]) for p in os.environ.get(
        "EXP_LBM", "fp16:nearest").split()]:  # e.g. EXP_LBM="fp32:stochastic fp16:stochastic fp16:nearest"
    lbm.FluidModel.step_config = lambda self, macro=False, r=rounding: dataclasses.replace(
        orig(self, macro), fp16_rounding=r)
    row = bench_lbm(size=size, steps=40, precision=prec, device="cuda:0")
    row["fp16_rounding"] = rounding
    rows.append(row)
    print(json.dumps({k: row.get(k) for k in ("precision", "fp16_rounding", "mlups", "fraction_of_copy_bandwidth",
                                              "kernel_registers", "copy_bandwidth_gb_s")}), flush=True)
lbm.FluidModel.step_config = orig
pk = "gpu_inputs/default_packing.npz"
lbm.FluidSolver.compact_default = True
row = bench_coupled(cells_per_diameter=36, device="cuda:0", packing=pk if os.path.exists(pk) else None,
                    bed="frozen", solid_boundary="psm")[0]
row["compact"] = True
rows.append(row)
print(json.dumps({k: row.get(k) for k in ("benchmark", "compact", "seconds_per_step", "fluid_fraction_of_empty_box",
                                          "empty_box_mlups", "kernel_registers")}), flush=True)
json.dump(rows, open(os.path.join(os.environ.get("OUT", "."), "experiments.json"), "w"), indent=1, default=float)
