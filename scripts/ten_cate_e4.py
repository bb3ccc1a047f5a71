"""The settling sphere against ten Cate et al.'s (2002) experiment E4 (warp_lbmdem/data/ten_cate_2002_E4.csv):
the scene settling_sphere with E4's oil (ρ_f = 960 kg/m³, μ = 0.058 Pa s) and release height (127.5 mm),
run to the floor; prints the maximum settling velocity against the experiment's and the velocity history
between 0.15 and 1.05 s (before the floor), as docs/accuracy.md quotes them.

usage: python scripts/ten_cate_e4.py CELLS_PER_DIAMETER TAU [key=value ...] [--device D]
e.g.   python scripts/ten_cate_e4.py 9 0.53 fluid.psm_weighting=nt
"""
import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation

DATA = Path(__file__).resolve().parents[1] / "warp_lbmdem" / "data" / "ten_cate_2002_E4.csv"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cells_per_diameter", type=int)
    ap.add_argument("tau", type=float)
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--device", default=None)
    a = ap.parse_args()
    exp = np.loadtxt(DATA, delimiter=",", comments="#", skiprows=8)
    te, ve = exp[:, 0], -exp[:, 1]  # downward positive, cm/s
    ov = [f"domain.cells_per_diameter={a.cells_per_diameter}", f"fluid.tau={a.tau}", "fluid.density_kg_m3=960",
          "fluid.dynamic_viscosity_pa_s=0.058", "particles.release_position_m=[0.05,0.05,0.1275]",
          "run.check_interval=10", "run.output_frames=0", "run.stop_height_m=0.0095"] + list(a.overrides)
    warnings.simplefilter("ignore")
    dt = Simulation(load_scene("settling_sphere", overrides=ov + ["run.max_steps=1"]), device=a.device).units.dt
    t0 = time.perf_counter()
    sim = Simulation(load_scene("settling_sphere", overrides=ov + [f"run.max_steps={int(1.2 / dt)}"]), device=a.device)
    r = sim.run()
    t = np.asarray(r.history["step"]) * dt
    w = -np.asarray(r.history["settling_velocity_m_s"]) * 100.0
    before = t < 1.05
    sel = (te > 0.15) & (te < 1.05)
    wi = np.interp(te[sel], t, w)
    print(f"{a.cells_per_diameter} cells/d, tau {a.tau}, {' '.join(a.overrides) or 'scene defaults'}: lattice {sim.shape}, "
          f"dt {dt:.3g} s, {r.steps} steps, {time.perf_counter() - t0:.0f} s on {sim.device.alias}")
    vmax = float(w[before].max())
    print(f"  max settling velocity before the floor: {vmax:.3f} cm/s, experiment {ve[te < 1.05].max():.3f} cm/s "
          f"({vmax / ve[te < 1.05].max() - 1:+.2%})")
    print(f"  history 0.15-1.05 s: mean (model / experiment - 1) {np.mean(wi / ve[sel] - 1):+.2%}, largest difference "
          f"{np.max(np.abs(wi - ve[sel])) / ve.max():.2%} of the experiment's maximum")
    for tt in (0.1, 0.2, 0.3, 0.5, 0.8, 1.0):
        print(f"    t = {tt:.1f} s: {np.interp(tt, t, w):6.2f} cm/s, experiment {np.interp(tt, te, ve):6.2f}")


if __name__ == "__main__":
    main()
