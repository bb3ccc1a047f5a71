"""The settling sphere against ten Cate et al.'s (2002) measured experiments E1-E4 (Re 1.5, 4.1, 11.6,
32; warp_lbmdem.references.SETTLING_EXPERIMENTS): the scene settling_sphere (which reproduces E4: its
oil, sphere, box and release height; E1-E3 are the same in their oils, validation.cases_moving.
SETTLING_OILS) at a chosen resolution and τ, run towards the floor; prints the largest settling speed
against the experiment's u_max and, where a digitised history is at hand (all four), the comparison with
it, as docs/accuracy.md quotes them.

usage: python tools/ten_cate.py CELLS_PER_DIAMETER TAU [key=value ...] [--experiment E1|E2|E3|E4] [--device D]
e.g.   python tools/ten_cate.py 9 0.53 fluid.psm_weighting=epsilon
       python tools/ten_cate.py 9 1.0 --experiment E1
"""
import argparse
import time
import warnings

import numpy as np

from warp_lbmdem.references import release_velocity_bbo, settling_experiment
from warp_lbmdem.scene import load_scene
from warp_lbmdem.simulation import Simulation
from warp_lbmdem.validation.cases_moving import SETTLING_E4_FALL_S, SETTLING_OILS, settling_steps

# each experiment's oil (the scene's sphere, box and release are E4's, which all four share) and the
# fall time to run (s)
OIL = {"E4": ([], SETTLING_E4_FALL_S), **{k: ([o for o in v[0] if not o.startswith("fluid.tau=")], v[1]) for k, v in SETTLING_OILS.items()}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cells_per_diameter", type=int)
    ap.add_argument("tau", type=float)
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--experiment", choices=sorted(OIL), default="E4")
    ap.add_argument("--device", default=None)
    ap.add_argument("--save", default=None, help="write the run's history (t_s, velocity_m_s downward, height_m) to this .npz")
    a = ap.parse_args()
    exp = settling_experiment(f"ten_cate_2002_{a.experiment}")
    ov = [f"domain.cells_per_diameter={a.cells_per_diameter}", f"fluid.tau={a.tau}", "run.output_frames=0"]
    ov += OIL[a.experiment][0] + list(a.overrides)
    warnings.simplefilter("ignore")
    steps, dt = settling_steps(ov, OIL[a.experiment][1])
    t0 = time.perf_counter()
    sim = Simulation(load_scene("settling_sphere", overrides=ov + [f"run.max_steps={steps}"]), device=a.device)
    r = sim.run()
    e = r.extra.get("experiment")
    print(f"{a.experiment}, {a.cells_per_diameter} cells/d, tau {a.tau}, {' '.join(a.overrides) or 'scene defaults'}: "
          f"lattice {sim.shape}, dt {dt:.3g} s, {r.steps} steps, {time.perf_counter() - t0:.0f} s on {sim.device.alias}")
    if e is None:
        print(f"  not compared: the overrides leave {a.experiment}'s set-up, or the run stopped before the "
              f"sphere came within a diameter of the floor (or before the history's window ended)")
        return
    print(f"  largest settling speed ({e['max_velocity_rule']}): {100 * e['max_velocity_m_s']:.3f} cm/s, "
          f"experiment u_max {100 * e['experiment_max_velocity_m_s']:.3f} cm/s ({e['max_velocity_error']:+.2%})")
    if "history_mean_error" in e:
        print(f"  history {e['window_s'][0]:g}-{e['window_s'][1]:g} s (digitised, largest {100 * e['history_max_velocity_m_s']:.3f} "
              f"cm/s): mean (model / experiment - 1) {e['history_mean_error']:+.2%}, largest difference "
              f"{e['history_largest_difference']:.2%} of u_max")
    if "trajectory_speed_m_s" in e:
        print(f"  trajectory {e['window_s'][0]:g}-{e['window_s'][1]:g} s: mean speed {100 * e['trajectory_speed_m_s']:.3f} "
              f"cm/s, experiment {100 * e['experiment_trajectory_speed_m_s']:.3f} cm/s ({e['trajectory_speed_error']:+.2%}), "
              f"largest gap difference {e['trajectory_largest_difference_d']:.3f} d")
    t = np.asarray(r.history["step"]) * dt
    w = -np.asarray(r.history["settling_velocity_m_s"]) * 100.0
    if a.save:
        np.savez(a.save, t_s=t, velocity_m_s=w / 100.0, height_m=np.asarray(r.history["height_m"]))
    sc = sim.scene
    early = np.array([0.05, 0.1, 0.15, 0.2])
    bbo = release_velocity_bbo(early, 2.0 * sc.particles.radius_m, sc.material.density_kg_m3, sc.fluid.density_kg_m3,
                               sc.fluid.kinematic_viscosity_m2_s * sc.fluid.density_kg_m3)
    print("  the start of the fall (cm/s), against the Basset-Boussinesq-Oseen equation (unbounded fluid):")
    for tt, vb in zip(early, bbo):
        rec = f", experiment {100 * np.interp(tt, exp['t_s'], exp['velocity_m_s']):6.3f}" if "t_s" in exp else ""
        print(f"  t = {tt:.2f} s: {np.interp(tt, t, w):6.3f}, BBO {100 * vb:6.3f}{rec}")
    if "t_s" in exp:
        for tt in np.linspace(0.1, exp["window_s"][1], 7):
            print(f"  t = {tt:.2f} s: {np.interp(tt, t, w):6.2f} cm/s, experiment "
                  f"{100 * np.interp(tt, exp['t_s'], exp['velocity_m_s']):6.2f}")


if __name__ == "__main__":
    main()
