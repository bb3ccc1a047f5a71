"""Validation cases with moving grains (coupled scheduler): settling sphere, fluidisation onset.

Used by ``lbmdem validate`` (registered below) and by ``tests/test_coupled.py``.
"""

from functools import lru_cache

from ..scene import load_scene
from ..simulation import Simulation
from . import case, row

__all__ = ["SETTLING_QUICK", "run_settling", "fluidization_overrides", "run_fluidization", "quick_bed"]

# ten Cate et al. (2002) E3 sphere and oil (d = 15 mm, ρ_s = 1120, ρ_f = 962, ν = 1.175e-4 m²/s,
# Re ≈ 11); quick: a 120 × 120 × 200 mm box at 6 cells per diameter; full: the scene (ten Cate's
# 100 × 100 × 160 mm box at 9 cells per diameter)
SETTLING_QUICK = ["domain.size_m=[0.12,0.12,0.2]", "domain.cells_per_diameter=6", "run.max_steps=1500",
                  "fluid.tau=0.56"]

# tolerance budget of the settling case (see run_settling)
SETTLING_TOLERANCE = 0.10


def run_settling(quick=True, device=None, precision=None, extra=()):
    """Run the settling sphere; returns (Simulation, Results).

    The terminal velocity (the plateau's displacement over its duration, ``terminal_velocity``)
    is compared with Schiller–Naumann drag times the Di Felice (1996) wall factor.  Tolerance
    10 %: the drag law is within ~5 % of the standard drag curve; the wall factor is a tube
    correlation applied to a square box through the area-equivalent diameter (~5 % in ten Cate's
    box, D/d = 6.7).  The scene uses B = ε (Noble–Torczynski's B(ε, τ) at τ = 0.56 leaves the
    partly covered cells nearly fluid: +11.9 % quick, +12.9 % full) with the virtual mass C_v = 1,
    without which B = ε oscillates for this light sphere (ρ_s/ρ_f = 1.16).  Measured on the CPU:
    −0.3 % (quick, 6 cells/d), +2.3 % (ten Cate's box, 9 cells/d) (docs/accuracy.md, "Moving
    grains: the virtual mass").
    """
    ov = list(SETTLING_QUICK if quick else []) + list(extra)
    if precision:
        ov.append(f"fluid.precision={precision}")
    sim = Simulation(load_scene("settling_sphere", overrides=ov), device=device)
    return sim, sim.run()


def fluidization_overrides(quick=True):
    if quick:
        return ["domain.cells_per_diameter=6", "domain.buffer_cells=8", "flow.gradient_steps=[0.5,0.8,1.3]",
                "run.max_steps=1000", "run.min_steps=1000", "run.output_frames=0"]
    return []


@lru_cache(maxsize=4)
def quick_bed(seed=2):
    """The deposited bed the quick fluidisation case uses (300 grains, n = 0.40, periodic sides).

    Packed once per process and seed (the callers only read it)."""
    from ..packing import pack

    return pack(target_porosity=0.40, n_particles=300, lateral="periodic", seed=seed, aspect=3.0, floor_margin=1.0,
                top_margin=1.5)


def run_fluidization(quick=True, device=None, precision=None, packing=None):
    """Upward flow raised in steps; returns (Simulation, Results) with results.extra['fluidization'].

    Onset: the gradient at which the coupled lift on the (not yet expanded) bed reaches its
    submerged weight, against Terzaghi's i_c = (G_s − 1)(1 − n) with the porosity of the whole
    bed; tolerance 15 % (the issue's).  Measured on the CPU (quick): −8.4 %.
    """
    ov = fluidization_overrides(quick)
    if precision:
        ov.append(f"fluid.precision={precision}")
    scene = load_scene("fluidization", overrides=ov)
    if packing is None and quick:
        packing = quick_bed()
    sim = Simulation(scene, device=device, packing=packing)
    return sim, sim.run()


@case("settling_sphere", "coupling", "terminal velocity of a settling sphere vs drag law × wall factor", heavy=True)
def _settling_case(quick, device, precision):
    sim, res = run_settling(quick, device, precision)
    ex = res.extra
    settings = f"{sim.scene.domain.cells_per_diameter} cells/d, box {sim.shape}, Re {ex['terminal_reynolds']:.3g}"
    return [row("settling_sphere", "terminal velocity (m/s)", ex["terminal_velocity_m_s"],
                ex["reference_velocity_m_s"], ex["reference_source"], SETTLING_TOLERANCE, device=device,
                settings=settings)]


@case("fluidization_onset", "coupling", "upward seepage: onset gradient vs Terzaghi i_c", heavy=True)
def _fluidization_case(quick, device, precision):
    sim, res = run_fluidization(quick, device, precision)
    fl = res.extra["fluidization"]
    top = fl["steps"][-1]
    rows = [row("fluidization_onset", "gradient where the coupled lift carries the submerged weight",
                fl["onset_gradient"], fl["critical_gradient_terzaghi_bed"],
                f"Terzaghi i_c = (G_s - 1)(1 - n), n = {fl['bed_porosity']:.3f} (whole bed)", 0.15, device=device,
                settings=f"{sim.scene.domain.cells_per_diameter} cells/d, gradients "
                         f"{[s['gradient_set'] for s in fl['steps']]}"),
            row("fluidization_heave", f"bed expansion at i = {top['gradient_set']} (d50)", top["expansion_d50"],
                0.5, "heaves above i_c: expansion > 0.5 d50", 0.0, lower_bound=True, device=device)]
    return rows
