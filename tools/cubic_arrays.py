"""Simple, body- and face-centred sphere arrays against the dilute lattice-sum drag (docs/accuracy.md §2.2,
"Body- and face-centred arrays"): the scene sphere_array_sc with particles.arrangement, at a solid
fraction and resolution, K per sphere against 1/(1 − α φ^(1/3) + φ) (warp_lbmdem.references.dilute_array_drag).

usage: python tools/cubic_arrays.py ARRANGEMENT[,…] PHI CELLS[,…] [BOUNDARY] [key=value …] [--device D]
e.g.   python tools/cubic_arrays.py sc,bcc,fcc 0.027 8,12 interpolated
"""
import argparse
import time
import warnings

from warp_lbmdem.references import dilute_array_drag
from warp_lbmdem.simulation import Simulation
from warp_lbmdem.validation.cases_coupling import cubic_array_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("arrangements")
    ap.add_argument("phi", type=float)
    ap.add_argument("cells")
    ap.add_argument("boundary", nargs="?", default="interpolated")
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--device", default=None)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    for cpd in (int(c) for c in a.cells.split(",")):
        for arr in a.arrangements.split(","):
            extra = [f"fluid.solid_boundary='{a.boundary}'"] + list(a.overrides)
            t0 = time.perf_counter()
            sim = Simulation(cubic_array_scene(arr, a.phi, cpd, extra=extra), device=a.device)
            r = sim.run()
            K, ref = r.extra["array"]["drag_K"], dilute_array_drag(a.phi, arr)
            print(f"{arr} φ {a.phi} {cpd} cells/d {a.boundary} {' '.join(a.overrides)}: {sim.shape[0]}³, {r.steps} steps"
                  f"{'' if r.converged else ' (not converged)'}, K {K:.4f} against {ref:.4f} ({K / ref - 1:+.2%}), "
                  f"{time.perf_counter() - t0:.0f} s on {sim.device.alias}", flush=True)


if __name__ == "__main__":
    main()
