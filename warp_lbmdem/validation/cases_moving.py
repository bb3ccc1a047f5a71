"""Validation cases with moving grains (coupled scheduler): settling sphere, fluidisation onset.

Used by ``lbmdem validate`` (registered below) and by ``tests/test_coupled.py``.
"""

import math
from functools import lru_cache

from ..references import SETTLING_EXPERIMENTS
from ..scene import load_scene
from ..simulation import Simulation
from ..units import LatticeUnits
from . import case, row

__all__ = ["SETTLING_QUICK", "SETTLING_E4_QUICK", "SETTLING_OILS", "settling_steps", "run_settling", "fluidization_overrides", "run_fluidization", "quick_bed"]

# A mechanism box for tests (voxelisation, graphs, resume, stability guards), not a validation: ten
# Cate et al.'s (2002) E3 sphere and oil (d = 15 mm, ρ_s = 1120, ρ_f = 962, ν = 1.175e-4 m²/s,
# Re ≈ 11) in a 120 × 120 × 200 mm box at 6 cells per diameter, with the coupling the settling scene
# had before it reproduced E4 (B = ε, Ω^s with the particle's velocity), kept so that those tests
# keep their measured behaviour.
SETTLING_QUICK = ["domain.size_m=[0.12,0.12,0.2]", "domain.cells_per_diameter=6", "run.max_steps=1500",
                  "fluid.tau=0.56", "fluid.density_kg_m3=962", "fluid.kinematic_viscosity_m2_s=1.175e-4",
                  "fluid.psm_weighting=epsilon", "fluid.psm_omega=particle",
                  "particles.release_position_m=[0.06,0.06,0.16125]", "run.stop_height_m=0.03",
                  "run.check_interval=50"]

# the settling case: the scene (ten Cate et al.'s E4 in their box) at 6 cells/d (quick) or its 9
SETTLING_E4_QUICK = ["domain.cells_per_diameter=6", "run.max_steps=1500"]
# ten Cate et al.'s E1-E3 (Re 1.5, 4.1, 11.6): the scene (E4) with the experiment's oil, a τ that keeps
# Ma < 0.1 from 6 cells/d up (E4's 0.53 would take 2-40 times the steps), and the fall time the run
# needs (s) to come within a diameter of the floor, where their largest speed is read; E1's also covers
# its history's window (references.SETTLING_EXPERIMENTS)
SETTLING_OILS = {
    "E1": (["fluid.density_kg_m3=970", "fluid.dynamic_viscosity_pa_s=0.373", "fluid.tau=1.0"], 3.6),
    "E2": (["fluid.density_kg_m3=965", "fluid.dynamic_viscosity_pa_s=0.212", "fluid.tau=0.7"], 2.9),
    "E3": (["fluid.density_kg_m3=962", "fluid.dynamic_viscosity_pa_s=0.113", "fluid.tau=0.58"], 2.0),
}
# (the τ of each gives Ma ≈ 0.05 at 9 cells/d, as E4's 0.53 does.)  The case settling_sphere_re runs
# them at 6 cells/d with --quick, checked against the 10 % a coarse run gives (docs/accuracy.md), and
# at 12 cells/d in full, against the 3 % target
SETTLING_RE_QUICK_TOL = 0.10
SETTLING_RE_FULL_CPD = 12
# the time (s) E4's fall takes to pass its history's window (tools/ten_cate.py runs that long)
SETTLING_E4_FALL_S = 1.2


def settling_steps(overrides, t_s):
    """The fluid steps of the settling scene with ``overrides`` that cover ``t_s`` seconds (its time step
    from the lattice units, without building the run), and that time step."""
    sc = load_scene("settling_sphere", overrides=list(overrides))
    u = LatticeUnits.from_grain(2.0 * sc.particles.radius_m, sc.domain.cells_per_diameter,
                                nu=sc.fluid.kinematic_viscosity_m2_s, tau=sc.fluid.tau)
    return math.ceil(t_s / u.dt), u.dt
# tolerances: the targets against the experiment (largest speed 3 %, history 5 %); the drag
# law is a secondary check (it is not a measurement in this box: the correlation reads 13-20 % below
# ten Cate's measured speeds)
SETTLING_MAX_TOL = 0.03
SETTLING_HISTORY_TOL = 0.05
SETTLING_DRAG_LAW_TOL = 0.20
# the fluidisation onset against Terzaghi's i_c (a 5 % target)
FLUIDIZATION_ONSET_TOL = 0.05


def run_settling(quick=True, device=None, precision=None, extra=(), experiment="E4"):
    """Run the settling scene (ten Cate et al. 2002, E4); returns (Simulation, Results).

    Primary reference: E4's measurements (``results.extra["experiment"]``): the largest speed (from
    the displacement, more than a diameter above the floor) within 3 % of their Table 2's u_max, the
    digitised history between 0.15 and 1.05 s within 5 % (mean and largest difference).  Secondary: the terminal velocity against Schiller–Naumann drag times the
    Di Felice (1996) wall factor (a tube correlation applied to the square box), within 20 %.
    The scene uses Noble–Torczynski's B(ε, τ) and Ω^s (``psm_omega = "source"``) with the virtual
    mass C_v = 1; measured on the CPU (docs/accuracy.md, "Moving grains against an experiment").

    ``experiment="E1"``, ``"E2"`` or ``"E3"``: the same sphere, box and release in that experiment's oil
    (``SETTLING_OILS``), at 9 cells/d (6 with ``quick``), run until it is within a diameter of the floor;
    compared with the experiment's u_max and its digitised records (references.SETTLING_EXPERIMENTS:
    E1 over 0.15-2.5 s, E2 0.15-1.7 s, E3 0.15-1.2 s; only E3's is held to a tolerance, in validate).
    """
    if experiment in SETTLING_OILS:
        oil, t_fall = SETTLING_OILS[experiment]
        ov = oil + ["run.output_frames=0"] + ["domain.cells_per_diameter=6"] * bool(quick) + list(extra)
    elif experiment == "E4":
        ov = list(SETTLING_E4_QUICK if quick else []) + list(extra)
    else:
        raise ValueError(f"experiment must be one of E1, E2, E3, E4, got {experiment!r}")
    if precision:
        ov.append(f"fluid.precision={precision}")
    if experiment in SETTLING_OILS:  # the steps that cover the fall, from the lattice's time step
        ov.append(f"run.max_steps={settling_steps(ov, t_fall)[0]}")
    sim = Simulation(load_scene("settling_sphere", overrides=ov), device=device)
    return sim, sim.run()


def fluidization_overrides(quick=True):
    if quick:
        return ["domain.cells_per_diameter=6", "domain.buffer_cells=8", "flow.gradient_steps=[0.5,0.8,1.3]",
                "run.max_steps=1000", "run.min_steps=1000", "run.output_frames=0"]
    return []


# the deposition parameter s the porosity search of quick_bed finds for a seed (deposition.pack's start_s, the
# scene key particles.deposition_s): one deposition instead of the search's 3-6, the same bed bit for bit
# (27 s against 150 s on a 2-core CPU); the porosity is re-measured and the search runs if it misses
QUICK_BED_DEPOSITION_S = {2: 0.3463276043474861}


@lru_cache(maxsize=4)
def quick_bed(seed=2, calibrate=False):
    """The deposited bed the quick fluidisation case uses (300 grains, n = 0.40, periodic sides).

    Packed once per process and seed (the callers only read it); from the known deposition parameter
    of the seed (QUICK_BED_DEPOSITION_S) unless ``calibrate`` (the whole porosity search)."""
    from ..deposition import pack

    start = None if calibrate else QUICK_BED_DEPOSITION_S.get(seed)
    return pack(target_porosity=0.40, n_particles=300, lateral="periodic", seed=seed, aspect=3.0, floor_margin=1.0,
                top_margin=1.5, start_s=start)


def run_fluidization(quick=True, device=None, precision=None, packing=None):
    """Upward flow raised in steps; returns (Simulation, Results) with results.extra['fluidization'].

    Onset: the gradient across the bed (the head lost over the column divided by the bed's height)
    at which the coupled lift on the (not yet expanded) bed reaches its submerged weight, against
    Terzaghi's i_c = (G_s − 1)(1 − n) with the porosity of the whole bed; tolerance 5 % (the
    target).  Measured on the CPU (quick, seed 2): −0.2 % (docs/accuracy.md).
    """
    ov = fluidization_overrides(quick)
    if precision:
        ov.append(f"fluid.precision={precision}")
    scene = load_scene("fluidization", overrides=ov)
    if packing is None and quick:
        packing = quick_bed()
    sim = Simulation(scene, device=device, packing=packing)
    return sim, sim.run()


@case("settling_sphere", "coupling", "sphere settling in a closed box vs ten Cate et al.'s measured E4 history",
      heavy=True)
def _settling_case(quick, device, precision):
    return _settling_rows("settling_sphere", *run_settling(quick, device, precision), device)


@case("settling_sphere_re", "coupling", "the same sphere in ten Cate et al.'s other oils (E1-E3, Re 1.5-11.6) vs "
      "their measured largest speeds (and E3's velocity history)", heavy=True)
def _settling_re_case(quick, device, precision):
    rows = []
    for ex in SETTLING_OILS:
        sim, res = run_settling(quick, device, precision, experiment=ex,
                                extra=[] if quick else [f"domain.cells_per_diameter={SETTLING_RE_FULL_CPD}"])
        e = res.extra.get("experiment")
        if e is None:
            raise RuntimeError(f"the {ex} run did not come within a diameter of the floor ({res.steps} steps)")
        settings = (f"{sim.scene.domain.cells_per_diameter} cells/d, tau {sim.scene.fluid.tau:g}, box {sim.shape}, "
                    f"Re {res.extra['terminal_reynolds']:.3g}")
        name = f"settling_sphere_{ex}"
        rows.append(row(name, f"largest settling speed ({e['max_velocity_rule']}) (m/s)",
                        e["max_velocity_m_s"], e["experiment_max_velocity_m_s"], e["experiment_source"],
                        SETTLING_RE_QUICK_TOL if quick else SETTLING_MAX_TOL, device=device, settings=settings))
        if SETTLING_EXPERIMENTS[e["experiment"]].get("history_checked"):  # (E3: its record agrees with its u_max)
            rows += _history_rows(name, e, SETTLING_RE_QUICK_TOL if quick else SETTLING_HISTORY_TOL, device, settings)
    return rows


def _history_rows(name, e, tol, device, settings):
    """The velocity-history rows of a run compared with a measured record (a failed row where the run
    reached the floor before the record's window ended)."""
    src = e["experiment_source"]
    window = f"{e['window_s'][0]:g}-{e['window_s'][1]:g} s"
    if not e.get("history_covered", True):
        return [row(name, f"velocity history {window}: covered by the run", 0.0, 1.0, src, 0.0,
                    absolute=True, device=device, settings=settings,
                    note=f"the run reached the floor before {e['window_s'][1]:g} s")]
    return [row(name, f"velocity history {window}: mean of model / experiment - 1",
                e["history_mean_error"], 0.0, src, tol, absolute=True, device=device, settings=settings),
            row(name, f"velocity history {window}: largest difference / measured u_max",
                e["history_largest_difference"], 0.0, src, tol, absolute=True, device=device, settings=settings)]


def _settling_rows(name, sim, res, device):
    ex = res.extra
    e = ex.get("experiment")
    settings = f"{sim.scene.domain.cells_per_diameter} cells/d, box {sim.shape}, Re {ex['terminal_reynolds']:.3g}"
    if e is None:
        raise RuntimeError("the settling run never came within a diameter of the floor (it stopped after "
                           f"{res.steps} steps), or the scene reproduces no measured experiment")
    src = e["experiment_source"]
    rows = [row(name, f"largest settling speed ({e['max_velocity_rule']}) (m/s)", e["max_velocity_m_s"],
                e["experiment_max_velocity_m_s"], src, SETTLING_MAX_TOL, device=device, settings=settings)]
    rows += _history_rows(name, e, SETTLING_HISTORY_TOL, device, settings)
    rows.append(row(name, "terminal velocity (m/s)",
                    ex["terminal_velocity_m_s"], ex["reference_velocity_m_s"], ex["reference_source"],
                    SETTLING_DRAG_LAW_TOL, device=device, settings=settings,
                    note="secondary check: a drag correlation, not a measurement in this box"))
    return rows


@case("fluidization_onset", "coupling", "upward seepage: onset gradient vs Terzaghi i_c", heavy=True)
def _fluidization_case(quick, device, precision):
    sim, res = run_fluidization(quick, device, precision)
    fl = res.extra["fluidization"]
    top = fl["steps"][-1]
    rows = [row("fluidization_onset", "gradient across the bed where the coupled lift carries the submerged weight",
                fl["onset_gradient"], fl["critical_gradient_terzaghi_bed"],
                f"Terzaghi i_c = (G_s - 1)(1 - n), n = {fl['bed_porosity']:.3f} (whole bed)", FLUIDIZATION_ONSET_TOL,
                device=device,
                settings=f"{sim.scene.domain.cells_per_diameter} cells/d, gradients "
                         f"{[s['gradient_set'] for s in fl['steps']]}"),
            row("fluidization_heave", f"bed expansion at i = {top['gradient_set']} (d50)", top["expansion_d50"],
                0.5, "heaves above i_c: expansion > 0.5 d50", 0.0, lower_bound=True, device=device)]
    return rows
