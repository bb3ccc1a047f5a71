"""Scene files: TOML -> frozen dataclasses, validated in one place.

A scene is a TOML file with the sections ``[scene] [fluid] [domain] [material]
[particles] [flow] [run]``. Every key, its type, default, allowed range and meaning
lives in one table, :data:`SCHEMA`; loading, ``--set`` overrides, error messages
and the README's key reference (:func:`scene_reference_markdown`) all read it.

Physical inputs are SI, with the unit in the key name (``size_min_m``,
``kinematic_viscosity_m2_s``). Dimensionless lattice inputs (``tau``,
``cells_per_diameter``) carry no unit.

    >>> scene = load_scene("default", ["fluid.tau=0.9"])
    >>> scene.fluid.tau
    0.9

Errors are :class:`warp_lbmdem.errors.SceneError` and name the key path, the value
and what is allowed, e.g. ``fluid.tau must be > 0.5, got 0.5``.

This module has no warp and no file output: it reads TOML and checks values.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from .errors import SceneError

__all__ = [
    "SCHEMA",
    "SECTIONS",
    "KINDS",
    "ALTERNATIVES",
    "Field",
    "Scene",
    "SceneInfo",
    "FluidParams",
    "DomainParams",
    "MaterialParams",
    "ParticleParams",
    "FlowParams",
    "RunParams",
    "ImageParams",
    "load_scene",
    "scene_from_dict",
    "parse_set",
    "scene_to_dict",
    "scene_to_toml",
    "packaged_scene_path",
    "packaged_scene_names",
    "scene_reference_markdown",
    "WATER_DENSITY_KG_M3",
]

#: the widest grading a scene may give: particles.size_max_m / particles.size_min_m (1 µm clay to 1 m boulders)
MAX_GRADING_RATIO = 1e6

#: Reference density for the specific gravity: rho_s = G_s * WATER_DENSITY_KG_M3.
WATER_DENSITY_KG_M3 = 1000.0

KINDS = ("permeability", "packing", "sphere_array", "poiseuille", "settling_sphere", "fluidization", "image")
# sphere_array: spheres a periodic cube and their centres (fractions of the edge), and the touching solid fraction
ARRAY_SITES = {"sc": ((0.5, 0.5, 0.5),),
               "bcc": ((0.25, 0.25, 0.25), (0.75, 0.75, 0.75)),
               "fcc": ((0.25, 0.25, 0.25), (0.25, 0.75, 0.75), (0.75, 0.25, 0.75), (0.75, 0.75, 0.25))}
ARRAY_TOUCHING = {"sc": math.pi / 6.0, "bcc": math.sqrt(3.0) * math.pi / 8.0, "fcc": math.sqrt(2.0) * math.pi / 6.0}


def array_sites(particles) -> tuple:
    """The sphere centres of a sphere_array's periodic cube (fractions of its edge): the arrangement's,
    or particles.sites for arrangement = "sites"."""
    return tuple(particles.sites) if particles.arrangement == "sites" else ARRAY_SITES[particles.arrangement]


def touching_fraction(sites) -> float:
    """The solid fraction at which equal spheres at ``sites`` of a periodic unit cube first touch: N π d³/6
    with d the shortest distance between two centres (a site and its own periodic images included)."""
    c = [tuple(float(x) for x in p) for p in sites]
    dmin = 1.0  # a site's own images lie a whole edge away
    for i, a in enumerate(c):
        for b in c[i + 1:]:
            d = [(x - y) - round(x - y) for x, y in zip(a, b)]  # the nearest periodic image
            dmin = min(dmin, math.sqrt(sum(t * t for t in d)))
    return len(c) * math.pi * dmin**3 / 6.0

#: the axis orders an image array may have (the numpy array's axes, first to last)
AXIS_ORDERS = ("zyx", "xyz", "xzy", "yxz", "yzx", "zxy")

# ---------------------------------------------------------------------------
# The schema: one row per key
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One scene key: ``key`` is the dotted path, e.g. ``"fluid.tau"``.

    ``type`` is one of ``str, int, float, bool, enum, float_list, int_list, vec3``.
    ``check(value) -> str | None`` returns the violated requirement (for the message)
    or ``None``; ``allowed`` is the same requirement as table text.
    """

    key: str
    type: str
    default: Any
    description: str
    allowed: str = ""
    check: Callable[[Any], str | None] | None = None
    choices: tuple = ()

    @property
    def section(self) -> str:
        return self.key.split(".", 1)[0]

    @property
    def name(self) -> str:
        return self.key.split(".", 1)[1]


def _fmt(x) -> str:
    if isinstance(x, float) and abs(x) >= 1e6:
        return f"{x:g}"  # 1e+13, not 10000000000000.0
    return repr(x) if isinstance(x, str) else str(x)


def _range(gt=None, ge=None, lt=None, le=None, interval=False):
    """(check, allowed-text) for a numeric range.

    ``interval=True`` renders a two-sided range as ``in [a, b]`` (a plausibility window,
    reported whole); otherwise each bound is its own requirement and a message names the
    one that was violated (``must be > 0.5``), the table lists ``> 0.5 and ≤ 20``.
    """
    lo = (">", gt) if gt is not None else ((">=", ge) if ge is not None else None)
    hi = ("<", lt) if lt is not None else (("<=", le) if le is not None else None)
    sym = {">": ">", ">=": "≥", "<": "<", "<=": "≤"}

    def part(b):
        return f"{sym[b[0]]} {_fmt(b[1])}"

    if interval and lo and hi:
        text = "in " + ("(" if lo[0] == ">" else "[") + f"{_fmt(lo[1])}, {_fmt(hi[1])}" + (")" if hi[0] == "<" else "]")
    else:
        text = " and ".join(part(b) for b in (lo, hi) if b)

    def ok(b, v):
        op, bound = b
        return {">": v > bound, ">=": v >= bound, "<": v < bound, "<=": v <= bound}[op]

    def check(v):
        for b in (lo, hi):
            if b and not ok(b, v):
                return text if interval and lo and hi else part(b)
        return None

    return check, text


def _each(check):
    """Apply an element check to every element of a list value."""

    def run(values):
        for v in values:
            msg = check(v)
            if msg:
                return f"all {msg}"
        return None

    return run


def _num(key, type_, default, description, **rng):
    check, text = _range(**rng) if rng else (None, "any")
    if type_ in ("float_list", "int_list", "vec3") and check is not None:
        check = _each(check)
        text = f"each {text}"
    elif type_ == "vec3_list" and check is not None:
        point = check

        def check(points):
            for p in points:
                for x in p:
                    msg = point(x)
                    if msg:
                        return f"each coordinate {msg}"
            return None

        text = f"each coordinate {text}"
    return Field(key, type_, default, description, text, check)


def _enum(key, choices, description):
    return Field(key, "enum", choices[0], description, " | ".join(f'"{c}"' for c in choices), None, tuple(choices))


def _str(key, default, description):
    return Field(key, "str", default, description, "text")


def _bool(key, default, description):
    return Field(key, "bool", default, description, "true | false")


_FIELDS = [
    # [scene]
    _str("scene.name", None, "Run name (default: the scene file's stem)."),
    _enum("scene.kind", KINDS, "What the scene computes; selects which solver stages run."),
    _str("scene.description", "", "Free text, copied into results.json."),
    # [fluid]
    _num("fluid.density_kg_m3", "float", 1000.0, "Fluid density ρ_f (kg/m³).", gt=0),
    _num("fluid.kinematic_viscosity_m2_s", "float", 1e-6, "Fluid kinematic viscosity ν (m²/s).", gt=0),
    _num("fluid.dynamic_viscosity_pa_s", "float", None, "Fluid dynamic viscosity μ (Pa·s), instead of fluid.kinematic_viscosity_m2_s: ν = μ / fluid.density_kg_m3 (the resolved scene keeps ν only). Both given: they must agree within 1e-9 (relative); an override of one replaces the other from the scene file.", gt=0),
    _num("fluid.tau", "float", 0.8, "LBM relaxation time τ (lattice units); with Δx it sets Δt = (τ−½)Δx²/(3ν).", gt=0.5, le=20),
    _enum("fluid.collision", ("trt", "bgk"), "Collision operator: TRT (τ-independent walls) or BGK (the source study's)."),
    _num("fluid.magic_lambda", "float", 0.1875, "TRT magic parameter Λ = (1/ω⁺−½)(1/ω⁻−½); 3/16 puts bounce-back walls half-way. Bounded to (0, 1], the range TRT is used in (1/12 advection, 1/6 diffusion, 3/16 half-way walls, 1/4 the most stable): a larger Λ slows the relaxation of the odd moments, τ⁻ = ½ + Λ/(τ − ½), and moves the bounce-back walls off half-way, so that k moves with Λ.", gt=0, le=1),
    _enum("fluid.precision", ("fp32", "fp64", "fp16"), "Storage/compute precision policy: fp32/fp32, fp64/fp64, or fp16 storage with fp32 arithmetic."),
    _enum("fluid.psm_weighting", ("nt", "epsilon"), "PSM weighting B: Noble–Torczynski formula B = ε(τ−½)/((1−ε)+(τ−½)), or B = ε."),
    _enum("fluid.psm_omega", ("particle", "source"), "PSM solid collision Ω^s uses f_−i^eq(U_f) (\"source\", Noble–Torczynski) or f_−i^eq(U_p) (\"particle\")."),
    _num("fluid.solid_subsamples", "int", 4, "Sub-samples per cell edge when computing the solid fraction ε of a cell.", ge=1, le=16),
    _enum("fluid.solid_boundary", ("interpolated", "psm", "bounce_back"), "How grains that do not move meet the fluid: \"interpolated\" (nodes inside a grain solid; on every link cut by a sphere, an interpolated bounce-back, fluid.interpolation, with the wall distance from the sphere), \"psm\" (partially saturated cells, Noble & Torczynski; moving grains choose theirs with particles.surface) or \"bounce_back\" (the same solid nodes, half-way bounce-back: a staircase). docs/accuracy.md compares them."),
    _enum("fluid.interpolation", ("cli", "linear", "quadratic", "parabolic"), "Interpolated bounce-back rule of fluid.solid_boundary = \"interpolated\": \"cli\", the central linear interpolation of Ginzburg & d'Humières (2003), whose steady flow with TRT does not depend on τ; \"parabolic\", a five-population rule with a force term that puts the wall exactly at the sphere for every parabolic flow, Λ and τ (also τ-independent; measured stable for τ ≥ 0.7 at Λ = 3/16 or 1/12 and for every τ at Λ = 1/4: docs/accuracy.md); or Bouzidi, Firdaouss & Lallemand's (2001) \"linear\" or \"quadratic\" rules (their k moves with τ)."),
    _enum("fluid.storage", ("auto", "lattice", "fluid"), "Where the populations live around grains that do not move: every lattice cell, or only the fluid cells (\"fluid\": the cells wholly inside grains take no memory; same results bit for bit). \"auto\" picks the faster for the device (docs/performance.md)."),
    # [domain]
    _num("domain.cells_per_diameter", "int", 8, "Lattice cells across the reference diameter (d50 of the grains; the sphere diameter 2·radius_m for sphere_array/settling_sphere; the narrowest lateral width of size_m for poiseuille). Not used by scene.kind = \"image\": Δx = image.voxel_size_m (× image.voxels_per_cell / image.cells_per_voxel).", ge=4, le=64),
    _enum("domain.flow_axis", ("z", "x", "y"), "Axis of the mean flow (and of the bed height). Gravity acts along −z."),
    _enum("domain.lateral", ("periodic", "walls"), "Boundaries on the two axes normal to the flow: periodic (bulk soil) or bounce-back walls (a permeameter / duct / closed box)."),
    _num("domain.buffer_cells", "int", 4, "Fluid-only cells before and after the bed along the flow axis.", ge=0),
    _num("domain.size_m", "vec3", None, "Domain size [lx, ly, lz] (m) for scenes without a packing (poiseuille, settling_sphere, sphere_array).", gt=0),
    # [material]
    _num("material.youngs_modulus_pa", "float", 6.1e8, "Grain Young's modulus E (Pa); at most 1e13 Pa, above every solid (diamond ~1.2e12 Pa).", gt=0, le=1e13),
    _num("material.poisson_ratio", "float", 0.4, "Grain Poisson's ratio ν.", gt=-1, lt=0.5, interval=True),
    _num("material.friction", "float", 0.5, "Coulomb friction coefficient μ (grain–grain and grain–wall).", ge=0),
    _num("material.restitution", "float", 0.3, "Coefficient of restitution e (sets the contact damping).", gt=0, le=1, interval=True),
    _num("material.specific_gravity", "float", 2.65, "Grain specific gravity G_s; ρ_s = G_s · 1000 kg/m³.", gt=1),
    _num("material.density_kg_m3", "float", None, "Grain density ρ_s (kg/m³), instead of material.specific_gravity: G_s = ρ_s / 1000 kg/m³ (the resolved scene keeps G_s only). Both given: they must agree within 1e-9 (relative); an override of one replaces the other from the scene file.", gt=WATER_DENSITY_KG_M3),
    _num("material.rolling_friction", "float", 0.0, "Rolling-resistance coefficient μ_r (constant directional torque); 0 = off.", ge=0),
    # [particles]
    _enum("particles.source", ("generate", "file"), "Generate the packing by DEM, or read positions and radii from an .npz file."),
    _str("particles.file", None, "Packing file (.npz with 'positions' (N,3) m and 'radii' (N,) m); required when source = \"file\". Relative paths are relative to the scene file."),
    _num("particles.count", "int", 300, "Number of grains to generate (the bed must leave 2 d_max between its floor and top margins for the measurement: with the default sand at porosity 0.40, at least 233 grains; a smaller count is refused before any DEM step with the count needed).", ge=1),
    _num("particles.size_min_m", "float", 0.5e-3, "Smallest grain diameter (m), at most 10 m.", gt=0, le=10),
    _num("particles.size_max_m", "float", 1.0e-3, "Largest grain diameter (m); must be > size_min_m, at most 10 m.", gt=0, le=10),
    _num("particles.sieve_sizes_m", "float_list", None, "Optional grading curve: sieve openings (m), increasing, each in (size_min_m, size_max_m]. Class k holds the grains between the previous opening (size_min_m for k = 0) and sieve_sizes_m[k].", gt=0),
    _num("particles.sieve_mass_fractions", "float_list", None, "Mass fraction of each sieve class (same length as sieve_sizes_m, sum 1 within 1e-6). Without a curve, diameters are uniform by mass in [size_min_m, size_max_m].", ge=0),
    _num("particles.porosity", "float", 0.40, "Target porosity n of the packing.", ge=0.2, le=0.7, interval=True),
    _bool("particles.frozen", True, "Grains held fixed during the flow (permeability below the critical gradient: DEM and re-voxelisation skipped)."),
    _enum("particles.interior", ("bounce_back", "equilibrium"), "Cells wholly inside a moving grain: moving bounce-back nodes (Ladd's link momentum with the grain's velocity; a frozen bed's grains are fixed bounce-back nodes either way), or partially saturated cells reset to equilibrium at the grain's velocity every step (the earlier model: fluid mass diffuses through the grains)."),
    _enum("particles.surface", ("psm", "bounce_back"), "The surface of moving grains (particles.frozen = false; frozen grains take fluid.solid_boundary): \"psm\", partially saturated cells where the surface cuts a cell (Noble & Torczynski, fluid.psm_weighting and fluid.psm_omega) around moving bounce-back interiors, the force summed from both; or \"bounce_back\", Ladd's staircase: a cell whose centre lies inside a grain is a moving bounce-back node, every other cell fluid, and the force is the momentum exchanged at the link midpoints (with the fluid a moving grain covers or uncovers). Needs particles.interior = \"bounce_back\"; fluid.psm_weighting and fluid.psm_omega are then not used. docs/accuracy.md compares them."),
    _num("particles.virtual_mass", "float", 1.0, "Virtual-mass coefficient C_v of moving grains (Schwarz, Kempe & Fröhlich 2015): (m + C_v ρ_f V) ΔU = F Δt + C_v ρ_f V ΔU_prev each fluid step. It stabilises the explicit coupling, which oscillates and blows up for light or coarsely resolved grains (ρ_s/ρ_f below about 1 + 10/a, a the radius in cells: sand at 6 cells/d is there), and leaves steady states unchanged; 0 = the plain explicit update. Ladd's staircase (particles.surface = \"bounce_back\") needs more near τ = ½: ten Cate's E4 at 6 cells/d (τ 0.53) blew up with C_v = 1 and ran with 2.", ge=0, le=4),
    _bool("particles.rotation", True, "Integrate grain rotation."),
    _num("particles.seed", "int", 0, "Random seed of the packing generator.", ge=0),
    _num("particles.seeds", "int_list", None, "Several packings of the same grading (one per seed, each run as particles.seed would be, with the ladder if run.resolutions is set): the run reports the mean k over the samples and a band of its sampling part (the 95 % t-interval of the mean) and its grid part. Needs particles.source = \"generate\" and frozen grains; an override of particles.seed, source, file, frozen or scene.kind (one bed) drops the scene file's seeds unless it sets them too.", ge=0),
    _num("particles.seeds_deposition_s", "float_list", None, "With particles.seeds: the porosity calibration (particles.deposition_s) of each seed's packing, one per seed in the same order (each sample's packing.npz holds it in parameters.deposition_s): every packing is then one deposition instead of a search.", ge=0, le=1),
    _num("particles.deposition_s", "float", None, "Where the porosity calibration of a generated packing starts: the deposition parameter s (0 frictionless, the densest bed; 1 the loosest) that an earlier calibration of the same grains found (a run folder's packing.npz holds it in parameters.deposition_s). One deposition when it still gives particles.porosity within 0.005; else the usual search. Without it the search takes 3 to 6 depositions.", ge=0, le=1),
    _num("particles.stiffness_scale", "float", 1.0, "DEM reduced-stiffness factor applied to E (larger DEM step, softer grains).", gt=0, le=1, interval=True),
    _num("particles.radius_m", "float", None, "Sphere radius (m) for single-sphere scenes (sphere_array, settling_sphere).", gt=0),
    _num("particles.release_position_m", "vec3", None, "settling_sphere: the sphere's centre [x, y, z] (m) at release, at least a radius inside domain.size_m on every axis. Default: on the box's axis, 2.5 radii + a tenth of the height below the lid.", ge=0),
    _num("particles.solid_fraction", "float", None, "Solid fraction φ of the sphere array (touching: π/6 = 0.5236 simple cubic, √3π/8 = 0.6802 body-centred, √2π/6 = 0.7405 face-centred).", gt=0, le=0.7405, interval=True),
    _enum("particles.arrangement", ("sc", "bcc", "fcc", "sites"), "sphere_array: the cubic array, simple (\"sc\", one sphere a periodic cube), body-centred (\"bcc\", two) or face-centred (\"fcc\", four), or any arrangement of equal spheres given by particles.sites (\"sites\"); the cube's edge follows from particles.solid_fraction, particles.radius_m and the number of spheres."),
    _num("particles.sites", "vec3_list", None, "sphere_array with particles.arrangement = \"sites\": the centres of the equal spheres of one periodic cube, as fractions [fx, fy, fz] of its edge, each in [0, 1); e.g. [[0.25, 0.25, 0.25], [0.75, 0.75, 0.75]] is the body-centred array. The spheres may not overlap (particles.solid_fraction at most the fraction at which the nearest two touch).", ge=0, lt=1),
    # [flow]
    _enum("flow.driver", ("auto", "pressure", "body_force"), "How the flow is driven: \"pressure\" (inlet/outlet head difference; permeability, fluidization) or \"body_force\" (a body force equal to the gradient on a periodic sample; sphere_array, poiseuille, and image: the sample periodic along every axis, no buffers, image.mirror for a sample whose faces do not match). \"auto\" takes the scene kind's driver; a driver the kind does not implement is refused. A settling_sphere has no imposed flow."),
    _num("flow.hydraulic_gradient", "float", 0.1, "Hydraulic gradient i = ΔP/(ρ_f g L) (dimensionless).", gt=0, le=50),
    _num("flow.gradient_steps", "float_list", None, "Fluidization: hydraulic gradients applied one after the other (each run to steady state).", gt=0, le=50),
    _enum("flow.direction", ("forward", "backward"), "Flow towards +flow_axis (forward) or −flow_axis (backward); with flow_axis = z, forward is upward."),
    # [run]
    _enum("run.sample_resolutions", ("each", "first", "model"), "With particles.seeds: \"each\" runs the ladder of run.resolutions on every packing; \"first\" runs it on the first seed's packing only and every other packing at the ladder's coarsest level, each taken to the grid limit by the first packing's ratio of extrapolated to coarsest-level k (the grid's relative error is a property of the sand's geometry, not of one packing): the same sampling error for a fraction of the cost; \"model\" runs every packing at domain.cells_per_diameter only (no run.resolutions), each taken to the grid limit by the default bed's measured convergence of the boundary model (warp_lbmdem/data/convergence_default_bed.json, within its measured levels), the grid part of the band that correction's uncertainty (the limit's range, the model's residual and the error's measured spread between packings, about 95 %); only for the sand the model is measured on (the default scene's grading shape and porosity)."),
    _num("run.resolutions", "int_list", None, "Resolution ladder of `lbmdem run` (permeability of frozen grains, sphere_array, image): cells per diameter of each level (4..64; for scene.kind = \"image\" image.cells_per_voxel of each level, 1..8), run coarse to fine on the same packing (each level starts from the coarser level's steady field); results.json then reports every level's k, the observed order, the Richardson-extrapolated k and the Grid Convergence Index of the finest level. Without it (or with --single, or from Python's Simulation) one level runs at domain.cells_per_diameter.", ge=1, le=64),
    _num("run.max_steps", "int", 20000, "Maximum fluid steps (per gradient step in fluidization).", ge=1),
    _num("run.min_steps", "int", 500, "Fluid steps before convergence may stop the run.", ge=0),
    _num("run.convergence_tol", "float", 1e-4, "Steady when the relative change of V_d per 1000 steps is below this.", gt=0),
    _num("run.check_interval", "int", 100, "Steps between convergence / stability checks.", ge=1),
    _num("run.average_checks", "int", 10, "Moving grains: checks averaged for the reported k and its convergence (the grains' contact vibration makes one snapshot of V_d noisy). A frozen bed reports its last check.", ge=1),
    _num("run.checkpoint_interval", "int", 0, "Steps between checkpoints (0 = off).", ge=0),
    _num("run.output_frames", "int", 20, "Time samples written to the USD scene.", ge=0, le=10000),
    _num("run.dem_substeps_max", "int", 10000, "Most DEM sub-steps allowed per fluid step (more is an error).", ge=1),
    _num("run.dem_substeps", "int", 0, "DEM sub-steps per fluid step; 0 = ceil(Δt_LBM / stable Δt_DEM). Fewer than "
         "the stable count is an error naming both time steps.", ge=0),
    _bool("run.allow_fast_particles", False, "Allow grain speeds above the lattice Mach limit instead of failing."),
    _num("run.stop_height_m", "float", None, "settling_sphere: stop when the sphere's centre is below this height (m) above the floor. A settling run never stops by the convergence test (its velocity plateaus mid-fall): it stops here or at run.max_steps.", gt=0),
    _num("run.gravity_m_s2", "float", 9.81, "Gravitational acceleration g (m/s²), acting along −z. It must be > 0: the hydraulic gradient's head ΔP = i ρ_f g L, a settling sphere's weight and a deposition all need it; at most 1e4 m/s² (a geotechnical centrifuge's few hundred g).", gt=0, le=1e4),
    _num("run.memory_limit_gb", "float", None, "Most memory (GiB, 2³⁰ bytes) the run may plan to use on its device "
         "(`lbmdem run --plan` prints the plan; `--memory-limit-gb` sets it from the command line). Unset: 90 % of "
         "the device's memory (a GPU's, or the CPU's physical RAM). A scene whose lattice, DEM or packing stage "
         "needs more is refused before anything is allocated.", gt=0),
    # [image]
    _str("image.file", None, "Segmented 3-D image whose voxels are the solid of scene.kind = \"image\" (one lattice cell a voxel unless image.cells_per_voxel or image.voxels_per_cell say otherwise): a file, or a folder of 2-D TIFF slices (one a z slice, in natural name order). Relative paths are relative to the scene file. From Python, Simulation(scene, image=array) takes a numpy array instead."),
    _enum("image.format", ("auto", "npy", "npz", "raw", "tiff"), "Image file format: \"auto\" from the extension (.npy, .npz, .raw/.bin, .tif/.tiff); \"raw\" is headerless C-order voxels (image.shape, image.dtype, image.byte_order); \"tiff\" (a multi-page file or a folder of slices) needs the tifffile package (the [tiff] extra)."),
    _str("image.npz_key", None, "Array of an .npz image file (default: its only array)."),
    _num("image.shape", "int_list", None, "Raw image: the array's 3 axis lengths in image.axis_order (C order: the last varies fastest); the file must hold exactly their product × the dtype's size bytes.", ge=1),
    _enum("image.dtype", ("uint8", "uint16", "int16", "int32", "uint32", "float32", "float64"), "Raw image: the voxel type."),
    _enum("image.byte_order", ("little", "big"), "Raw image: byte order of multi-byte voxels."),
    _num("image.voxel_size_m", "float", None, "Voxel edge (m); the lattice Δx is image.voxel_size_m × image.voxels_per_cell / image.cells_per_voxel (domain.cells_per_diameter is not used for images).", gt=0),
    _num("image.cells_per_voxel", "int", 1, "Refine the lattice: each voxel becomes n × n × n cells (Δx = voxel / n; the geometry stays the voxels' staircase, the buffers keep their length in metres: domain.buffer_cells × n cells). With run.resolutions the ladder's levels are cells per voxel (e.g. [1, 2, 3]) and it extrapolates to the voxel geometry's grid-converged k.", ge=1, le=8),
    _num("image.voxels_per_cell", "int", 1, "Coarsen the lattice: each cell is a block of n × n × n voxels, solid where at least half of them are solid (the sample cropped to a multiple of n voxels on every axis, the crop reported). Not with image.cells_per_voxel > 1.", ge=1, le=16),
    _num("image.solid_labels", "int_list", (1,), "Voxel values that are solid (a bool image: true is label 1); every other value is pore."),
    _bool("image.grey", False, "Read the voxels as grey levels (a partial-volume image) instead of labels: each voxel's solid fraction ε = (value − pore) / (solid − pore) with image.grey_range = [pore, solid], clipped to 0..1, drives a partially saturated cell (Noble & Torczynski's B(ε, τ), fluid.psm_weighting); cells with ε = 1 are bounce-back nodes; the percolation check counts every cell with ε < 1 as pore; image.solid_labels is not used. image.voxels_per_cell then averages ε over each block."),
    _num("image.grey_range", "float_list", None, "image.grey = true: the grey values [pore, solid] of a voxel wholly pore (ε = 0) and wholly solid (ε = 1), e.g. [0, 255]."),
    _enum("image.axis_order", AXIS_ORDERS, "What the image array's axes are, first to last (\"zyx\": image[z, y, x], the numpy convention of a stack of z slices)."),
    _bool("image.tensor", False, "Image samples: also run the flow along the two other axes and report the permeability tensor k_tensor_m_s (column j from the run driven along j), its symmetry, principal values and directions, and the anisotropy ratio in results.json (extra.tensor)."),
    _bool("image.mirror", False, "flow.driver = \"body_force\" (a periodic sample): append the sample's mirror image along the flow axis, so that its two faces match across the periodic boundary (for an image that is not itself periodic along the flow, e.g. a cut from a micro-CT scan). The lattice is twice as long; the mirror symmetry makes the flow-axis off-diagonals of the tensor zero, so they are not measured."),
]

#: key path -> Field, in documentation order.
SCHEMA: dict[str, Field] = {f.key: f for f in _FIELDS}

#: keys that are another way to give a stored key: resolved into it by the validation (the
#: dataclass's property of the same name gives the value back), never stored or written out
ALTERNATIVES: dict[str, str] = {
    "fluid.dynamic_viscosity_pa_s": "fluid.kinematic_viscosity_m2_s",
    "material.density_kg_m3": "material.specific_gravity",
}

#: section -> the stored key names (the dataclass fields), in documentation order.
SECTIONS: dict[str, tuple[str, ...]] = {}
for _f in _FIELDS:
    SECTIONS.setdefault(_f.section, ())
    if _f.key not in ALTERNATIVES:
        SECTIONS[_f.section] += (_f.name,)
del _f


# ---------------------------------------------------------------------------
# The frozen dataclasses (attribute path == key path: scene.fluid.tau <-> fluid.tau)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneInfo:
    name: str
    kind: str
    description: str


@dataclass(frozen=True)
class FluidParams:
    density_kg_m3: float
    kinematic_viscosity_m2_s: float
    tau: float
    collision: str
    magic_lambda: float
    precision: str
    psm_weighting: str
    psm_omega: str
    solid_subsamples: int
    solid_boundary: str
    interpolation: str
    storage: str

    @property
    def dynamic_viscosity_pa_s(self) -> float:
        return self.density_kg_m3 * self.kinematic_viscosity_m2_s


@dataclass(frozen=True)
class DomainParams:
    cells_per_diameter: int
    flow_axis: str
    lateral: str
    buffer_cells: int
    size_m: tuple[float, float, float] | None

    @property
    def flow_axis_index(self) -> int:
        return "xyz".index(self.flow_axis)

    @property
    def lateral_axes(self) -> tuple[int, int]:
        return tuple(a for a in range(3) if a != self.flow_axis_index)


@dataclass(frozen=True)
class MaterialParams:
    youngs_modulus_pa: float
    poisson_ratio: float
    friction: float
    restitution: float
    specific_gravity: float
    rolling_friction: float

    @property
    def density_kg_m3(self) -> float:
        """Grain density ρ_s = G_s · 1000 kg/m³."""
        return self.specific_gravity * WATER_DENSITY_KG_M3


@dataclass(frozen=True)
class ParticleParams:
    source: str
    file: str | None
    count: int
    size_min_m: float
    size_max_m: float
    sieve_sizes_m: tuple[float, ...] | None
    sieve_mass_fractions: tuple[float, ...] | None
    porosity: float
    frozen: bool
    interior: str
    surface: str
    virtual_mass: float
    rotation: bool
    seed: int
    seeds: tuple | None
    seeds_deposition_s: tuple | None
    deposition_s: float | None
    stiffness_scale: float
    radius_m: float | None
    release_position_m: tuple[float, float, float] | None
    solid_fraction: float | None
    arrangement: str
    sites: tuple | None

    def size_classes(self) -> list[tuple[float, float, float]]:
        """Grading as ``[(d_lo_m, d_hi_m, mass_fraction), ...]`` (one class without a sieve curve)."""
        if not self.sieve_sizes_m:
            return [(self.size_min_m, self.size_max_m, 1.0)]
        edges = (self.size_min_m,) + tuple(self.sieve_sizes_m)
        return [(edges[k], edges[k + 1], self.sieve_mass_fractions[k]) for k in range(len(self.sieve_sizes_m))]

    @property
    def d50_m(self) -> float:
        """Mass-median diameter: 50 % passing, linear within each size class."""
        passing = 0.0
        for lo, hi, frac in self.size_classes():
            if frac > 0 and passing + frac >= 0.5:
                return lo + (hi - lo) * (0.5 - passing) / frac
            passing += frac
        return self.size_max_m


@dataclass(frozen=True)
class FlowParams:
    driver: str
    hydraulic_gradient: float
    gradient_steps: tuple[float, ...] | None
    direction: str

    @property
    def sign(self) -> int:
        """+1 for flow towards +flow_axis, −1 towards −flow_axis."""
        return 1 if self.direction == "forward" else -1

    @property
    def gradients(self) -> tuple[float, ...]:
        """The gradients to run: gradient_steps if given, else (hydraulic_gradient,)."""
        return tuple(self.gradient_steps) if self.gradient_steps else (self.hydraulic_gradient,)


@dataclass(frozen=True)
class RunParams:
    sample_resolutions: str
    resolutions: tuple | None
    max_steps: int
    min_steps: int
    convergence_tol: float
    check_interval: int
    average_checks: int
    checkpoint_interval: int
    output_frames: int
    dem_substeps_max: int
    dem_substeps: int
    allow_fast_particles: bool
    stop_height_m: float | None
    gravity_m_s2: float
    memory_limit_gb: float | None


@dataclass(frozen=True)
class ImageParams:
    file: str | None
    format: str
    npz_key: str | None
    shape: tuple | None
    dtype: str
    byte_order: str
    voxel_size_m: float | None
    cells_per_voxel: int
    voxels_per_cell: int
    solid_labels: tuple
    grey: bool
    grey_range: tuple | None
    axis_order: str
    tensor: bool
    mirror: bool


@dataclass(frozen=True)
class Scene:
    """A validated scene. ``scene.<section>.<key>`` mirrors the TOML ``[section] key``."""

    scene: SceneInfo
    fluid: FluidParams
    domain: DomainParams
    material: MaterialParams
    particles: ParticleParams
    flow: FlowParams
    run: RunParams
    image: ImageParams
    #: where the scene came from (file path, or "<dict>"); not part of the scene's value
    source: str | None = field(default=None, compare=False)

    @property
    def name(self) -> str:
        return self.scene.name

    @property
    def kind(self) -> str:
        return self.scene.kind

    def get(self, key: str) -> Any:
        """Value at a dotted key path, e.g. ``scene.get("fluid.tau")``."""
        if key not in SCHEMA:
            raise SceneError(_unknown_key_message(key))
        section, name = key.split(".", 1)
        return getattr(getattr(self, section), name)

    @property
    def reference_diameter_m(self) -> float:
        """The length that ``domain.cells_per_diameter`` cells span (see that key)."""
        k = self.kind
        if k in ("sphere_array", "settling_sphere"):
            return 2.0 * self.particles.radius_m
        if k == "poiseuille":
            s = self.domain.size_m
            return min(s[a] for a in self.domain.lateral_axes)
        if k == "image":  # cells_per_diameter lattice cells (a cell: voxels_per_cell / cells_per_voxel voxels)
            return ((self.image.voxel_size_m or math.nan) * self.image.voxels_per_cell / self.image.cells_per_voxel
                    * self.domain.cells_per_diameter)
        return self.particles.d50_m

    @property
    def cell_size_m(self) -> float:
        """Lattice spacing Δx = reference_diameter_m / cells_per_diameter."""
        return self.reference_diameter_m / self.domain.cells_per_diameter

    @property
    def critical_gradient(self) -> float:
        """Terzaghi's i_c = (G_s − 1)(1 − n) for the target porosity."""
        return (self.material.specific_gravity - 1.0) * (1.0 - self.particles.porosity)

    def with_overrides(self, overrides) -> "Scene":
        """A new, re-validated scene with ``overrides`` (dict or ``["key=value", ...]``) applied."""
        return scene_from_dict(scene_to_dict(self), overrides, source=self.source)


_SECTION_CLASSES = {
    "scene": SceneInfo,
    "fluid": FluidParams,
    "domain": DomainParams,
    "material": MaterialParams,
    "particles": ParticleParams,
    "flow": FlowParams,
    "run": RunParams,
    "image": ImageParams,
}

# The dataclasses and the schema must list the same keys, in the same order.
for _sec, _cls in _SECTION_CLASSES.items():
    assert tuple(f.name for f in dataclasses.fields(_cls)) == SECTIONS[_sec], _sec
assert tuple(_SECTION_CLASSES) == tuple(SECTIONS)
del _sec, _cls


# ---------------------------------------------------------------------------
# Locating scene files
# ---------------------------------------------------------------------------


def packaged_scene_names() -> list[str]:
    """Names of the scenes shipped in ``warp_lbmdem.scenes`` (without ``.toml``)."""
    root = importlib.resources.files("warp_lbmdem.scenes")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def packaged_scene_path(name: str | os.PathLike) -> Path:
    """Path of a scene: a bare name (no ``.toml``, no folder) is a packaged scene, anything else a file path."""
    text = os.fspath(name)
    if text.endswith(".toml") or os.sep in text or "/" in text:
        return Path(text)
    res = importlib.resources.files("warp_lbmdem.scenes") / f"{text}.toml"
    if not res.is_file():
        names = ", ".join(packaged_scene_names())
        raise SceneError(f"unknown scene '{text}' (packaged scenes: {names}; or give a path to a .toml file)")
    return Path(str(res))


# ---------------------------------------------------------------------------
# Overrides
# ---------------------------------------------------------------------------


def _parse_literal(text: str):
    """A ``--set`` value: a TOML literal if it is one, else a number, else the plain string."""
    s = text.strip()
    try:
        return tomllib.loads(f"v = {s}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    except RecursionError:
        raise SceneError(f"--set value {s[:40]}… is nested too deeply (a scene's deepest value is a list of "
                         f"[x, y, z] lists)") from None
    try:
        return float(s)  # TOML rejects '.5', '5.', '+.5e-3'
    except ValueError:
        pass
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    return s


def parse_set(items) -> dict[str, Any]:
    """``["fluid.tau=0.8", "particles.frozen=false"]`` -> ``{"fluid.tau": 0.8, "particles.frozen": False}``.

    Values are TOML literals (``0.8``, ``true``, ``[1e-3, 2e-3]``, ``"text"``); anything
    else is taken as a plain string. Keys are checked later, by :func:`load_scene`.
    """
    out: dict[str, Any] = {}
    for item in items or ():
        if not isinstance(item, str) or "=" not in item:
            raise SceneError(f"--set expects KEY=VALUE (e.g. fluid.tau=0.8), got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise SceneError(f"--set expects KEY=VALUE (e.g. fluid.tau=0.8), got {item!r}")
        out[key] = _parse_literal(value)
    return out


def _flatten_overrides(overrides) -> dict[str, Any]:
    if overrides is None:
        return {}
    if isinstance(overrides, (list, tuple)):
        return parse_set(overrides)
    if not isinstance(overrides, Mapping):
        raise SceneError(f"overrides must be a dict or a list of 'key=value' strings, got {type(overrides).__name__}")
    flat: dict[str, Any] = {}
    for k, v in overrides.items():
        if isinstance(v, Mapping) and "." not in str(k):  # nested {"fluid": {"tau": 0.8}}
            for k2, v2 in v.items():
                flat[f"{k}.{k2}"] = v2
        else:
            flat[str(k)] = v
    return flat


# ---------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------


def _unknown_key_message(key: str) -> str:
    if key in REMOVED_KEYS:
        return f"key '{key}' is no longer accepted: {REMOVED_KEYS[key]}"
    if key in SECTIONS:
        example = next(iter(SECTIONS[key]), "")
        return f"'{key}' is a section, not a key: give a key inside it, e.g. '{key}.{example}'"
    section = key.split(".", 1)[0]
    if "." not in key or section not in SECTIONS:
        close = difflib.get_close_matches(key, list(SECTIONS) + list(SCHEMA), n=1)
        hint = f" Did you mean '{close[0]}'?" if close else ""
        what = "section" if "." not in key else "key"
        return f"unknown {what} '{key}' (allowed sections: {', '.join(SECTIONS)}).{hint}"
    allowed = [k for k in SCHEMA if k.split(".", 1)[0] == section]
    close = difflib.get_close_matches(key, allowed, n=1)
    hint = f" Did you mean '{close[0]}'?" if close else ""
    return f"unknown key '{key}' (allowed: {', '.join(allowed)}).{hint}"


def _short_repr(value) -> str:
    """repr of a value for a message: nesting and length bounded (a value nested thousands deep prints)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxstring, r.maxother = 4, 8, 80, 80
    return r.repr(value)


def _type_error(f: Field, what: str, value) -> SceneError:
    return SceneError(f"{f.key} must be {what}, got {_short_repr(value)}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coerce(f: Field, value):
    """Type-check and normalise one value (int -> float for float keys, list -> tuple)."""
    t = f.type
    if t == "str":
        if not isinstance(value, str):
            raise _type_error(f, "a string", value)
        return value
    if t == "enum":
        if not isinstance(value, str) or value not in f.choices:
            raise SceneError(f"{f.key} must be one of {', '.join(repr(c) for c in f.choices)}, got {_short_repr(value)}")
        return value
    if t == "bool":
        if not isinstance(value, bool):
            raise _type_error(f, "a boolean (true or false)", value)
        return value
    if t == "int":
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise _type_error(f, "an integer", value)
        return value
    if t == "float":
        if not _is_number(value):
            raise _type_error(f, "a number", value)
        value = float(value)
        if not math.isfinite(value):
            raise _type_error(f, "a finite number", value)
        return value
    if t == "int_list":
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise _type_error(f, "a non-empty list of integers", value)
        out = []
        for v in value:
            if isinstance(v, float) and math.isfinite(v) and v.is_integer():
                v = int(v)
            if not isinstance(v, int) or isinstance(v, bool):
                raise _type_error(f, "a list of integers", value)
            out.append(v)
        return tuple(out)
    if t == "vec3_list":
        what = "a non-empty list of [x, y, z] lists of numbers"
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise _type_error(f, what, value)
        out = []
        for p in value:
            if not isinstance(p, (list, tuple)) or len(p) != 3 or not all(_is_number(v) for v in p):
                raise _type_error(f, what, value)
            q = tuple(float(v) for v in p)
            if not all(math.isfinite(v) for v in q):
                raise _type_error(f, "a list of [x, y, z] lists of finite numbers", value)
            out.append(q)
        return tuple(out)
    if t in ("float_list", "vec3"):
        what = "a list of 3 numbers [x, y, z]" if t == "vec3" else "a list of numbers"
        if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
            raise _type_error(f, what, value)
        if t == "vec3" and len(value) != 3:
            raise _type_error(f, what, value)
        if t == "float_list" and len(value) == 0:
            raise _type_error(f, "a non-empty list of numbers", value)
        out = tuple(float(v) for v in value)
        if not all(math.isfinite(v) for v in out):
            raise _type_error(f, "a list of finite numbers", value)
        return out
    raise AssertionError(t)  # pragma: no cover


def _validate_value(f: Field, value):
    value = _coerce(f, value)
    if f.check is not None:
        msg = f.check(value)
        if msg:
            got = list(value) if isinstance(value, tuple) else value
            raise SceneError(f"{f.key} must be {msg}, got {got!r}")
    return value


# the drivers each scene kind implements (the first is what flow.driver = "auto" resolves to)
KIND_DRIVERS = {"permeability": ("pressure",), "fluidization": ("pressure",), "sphere_array": ("body_force",),
                "poiseuille": ("body_force",), "settling_sphere": (), "packing": (), "image": ("pressure", "body_force")}

# keys an earlier version had, with what replaces them (an unknown-key message says so)
REMOVED_KEYS = {
    "flow.velocity_m_s": "a velocity inlet is not implemented: the flow is driven by flow.hydraulic_gradient "
                         "(flow.driver = 'pressure' or 'body_force')",
}


def _resolve_alternatives(v: dict[str, Any], explicit) -> None:
    """fluid.dynamic_viscosity_pa_s -> fluid.kinematic_viscosity_m2_s, material.density_kg_m3 ->
    material.specific_gravity; both of a pair given must agree within 1e-9 (relative)."""
    rho_f = v["fluid.density_kg_m3"]
    convert = {"fluid.dynamic_viscosity_pa_s": (lambda mu: mu / rho_f, lambda nu: nu * rho_f),
               "material.density_kg_m3": (lambda rho: rho / WATER_DENSITY_KG_M3, lambda g: g * WATER_DENSITY_KG_M3)}
    for alt, target in ALTERNATIVES.items():
        value = v[alt]
        if value is None:
            continue
        to_target, from_target = convert[alt]
        if target in explicit:
            implied = from_target(v[target])
            if abs(implied - value) > 1e-9 * abs(value):
                raise SceneError(f"{alt} = {value!r} and {target} = {v[target]!r} disagree ({target} gives "
                                 f"{alt} = {implied!r}): give one of them")
        else:
            v[target] = to_target(value)
            msg = SCHEMA[target].check(v[target])
            if msg:
                raise SceneError(f"{alt} = {value!r} gives {target} = {v[target]!r}, which must be {msg}")
        v[alt] = None


#: a scene's plan of several packings of its generated bed (particles.seeds and what goes with it) ...
SAMPLING_KEYS = ("particles.seeds", "particles.seeds_deposition_s", "run.sample_resolutions")
#: ... which an override of one of these keys (one packing: its seed, a file, moving grains, another kind)
#: takes away, unless the same overrides also set the plan
ONE_BED_KEYS = ("particles.seed", "particles.source", "particles.file", "particles.frozen", "scene.kind")


def _cross_check(v: dict[str, Any], base_dir: Path | None, explicit=frozenset()) -> None:
    """Rules that involve more than one key. ``explicit``: the keys the scene (file or overrides) set,
    for the rules about a key that was set rather than defaulted."""
    _resolve_alternatives(v, explicit)
    kind = v["scene.kind"]
    p_min, p_max = v["particles.size_min_m"], v["particles.size_max_m"]
    if not p_min < p_max:
        raise SceneError(f"particles.size_max_m must be > particles.size_min_m ({p_min}), got {p_max}")
    if p_max > MAX_GRADING_RATIO * p_min:  # (clay to boulders; a wider grading's moments overflow)
        raise SceneError(f"particles.size_max_m / particles.size_min_m must be ≤ {MAX_GRADING_RATIO:g} (a grading "
                         f"from clay to boulders), got {p_max!r} / {p_min!r} = {p_max / p_min:.3g}")

    sizes, fracs = v["particles.sieve_sizes_m"], v["particles.sieve_mass_fractions"]
    if (sizes is None) != (fracs is None):
        have, need = ("sieve_sizes_m", "sieve_mass_fractions") if sizes is not None else ("sieve_mass_fractions", "sieve_sizes_m")
        raise SceneError(f"particles.{have} needs particles.{need} (both or neither)")
    if sizes is not None:
        if len(sizes) != len(fracs):
            raise SceneError(
                f"particles.sieve_mass_fractions must have the same length as particles.sieve_sizes_m "
                f"({len(sizes)}), got {len(fracs)} values"
            )
        if any(b <= a for a, b in zip(sizes, sizes[1:])):
            raise SceneError(f"particles.sieve_sizes_m must be strictly increasing, got {list(sizes)}")
        if sizes[0] <= p_min or sizes[-1] > p_max:
            raise SceneError(
                f"particles.sieve_sizes_m must lie in (size_min_m, size_max_m] = ({p_min}, {p_max}], got {list(sizes)}"
            )
        total = sum(fracs)
        if abs(total - 1.0) > 1e-6:
            raise SceneError(f"particles.sieve_mass_fractions must sum to 1 (within 1e-6), got sum {total!r}")

    if v["particles.source"] == "file":
        path = v["particles.file"]
        if not path:
            raise SceneError('particles.file is required when particles.source = "file"')
        p = Path(path)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not os.path.lexists(p):
            raise SceneError(f"particles.file: cannot read packing file '{path}': no such file ({p})")
        from .files import MAX_PACKING_BYTES, check_regular_file

        check_regular_file(p, "particles.file", MAX_PACKING_BYTES)  # not a FIFO, a device or a folder
        v["particles.file"] = str(p.resolve())

    if v["run.min_steps"] > v["run.max_steps"]:
        raise SceneError(f"run.min_steps must be ≤ run.max_steps ({v['run.max_steps']}), got {v['run.min_steps']}")

    res = v["run.resolutions"]
    if res is not None:
        lo, hi, what = (1, 8, "cells-per-voxel") if kind == "image" else (4, 64, "cells-per-diameter")
        if len(res) < 2 or any(b <= a for a, b in zip(res, res[1:])) or min(res) < lo or max(res) > hi:
            raise SceneError(f"run.resolutions must be two or more increasing {what} values, each in {lo}..{hi}"
                             f"{' (scene.kind = image: image.cells_per_voxel of each level)' if kind == 'image' else ''}"
                             f", got {list(res)}")
        if kind == "image" and v["image.voxels_per_cell"] > 1:
            raise SceneError("run.resolutions refines an image (cells per voxel): it needs image.voxels_per_cell = 1")
        if kind == "image" and v["image.tensor"]:
            raise SceneError("run.resolutions with image.tensor is not implemented: run the ladder along one axis, "
                             "or the tensor at one resolution (lbmdem run --single)")

    seeds = v["particles.seeds"]
    sd = v["particles.seeds_deposition_s"]
    if sd is not None and (seeds is None or len(sd) != len(seeds)):
        raise SceneError(f"particles.seeds_deposition_s must hold one value in [0, 1] for each of particles.seeds "
                         f"({'none set' if seeds is None else len(seeds)}), got {list(sd)}")
    if v["run.sample_resolutions"] != "each" and seeds is None:
        raise SceneError(f'run.sample_resolutions = "{v["run.sample_resolutions"]}" needs particles.seeds ('
                         + ("it runs the ladder of run.resolutions on the first of several packings only)"
                            if v["run.sample_resolutions"] == "first" else
                            "it takes each of several packings to the grid limit by the measured convergence model)"))
    if v["run.sample_resolutions"] == "model" and seeds is not None:
        if res is not None:
            raise SceneError('run.sample_resolutions = "model" runs each packing at domain.cells_per_diameter only: '
                             f"unset run.resolutions (got {list(res)}), or use \"first\" / \"each\" for a ladder")

    if seeds is not None:
        if len(seeds) < 2 or len(set(seeds)) != len(seeds):
            raise SceneError(f"particles.seeds must be two or more different seeds (integers ≥ 0), got {list(seeds)}")
        if v["particles.source"] != "generate" or kind != "permeability" or not v["particles.frozen"]:
            raise SceneError("particles.seeds packs several samples: it needs scene.kind = 'permeability', "
                             "particles.source = 'generate' and particles.frozen = true")

    if v["fluid.storage"] == "fluid":
        fixed = kind in ("sphere_array", "image") or (kind in ("permeability", "fluidization") and v["particles.frozen"])
        if not fixed:
            raise SceneError(f"fluid.storage = 'fluid' stores the fluid cells around grains that do not move: it "
                             f"needs scene.kind 'permeability' or 'fluidization' with particles.frozen = true, or "
                             f"'sphere_array'; got scene.kind = '{kind}', particles.frozen = {v['particles.frozen']}")

    if v["particles.sites"] is not None and kind != "sphere_array":
        raise SceneError(f"particles.sites is used only by scene.kind = 'sphere_array', got scene.kind = '{kind}': "
                         f"leave it unset")
    if v["particles.arrangement"] != "sc" and kind != "sphere_array":
        raise SceneError(f"particles.arrangement is used only by scene.kind = 'sphere_array', got scene.kind = "
                         f"'{kind}': leave it unset")

    if v["particles.surface"] != "psm":
        moving = kind in ("permeability", "fluidization", "settling_sphere") and not v["particles.frozen"]
        if not moving:
            raise SceneError(f"particles.surface = {v['particles.surface']!r} is the surface of moving grains: it needs "
                             f"scene.kind 'permeability', 'fluidization' or 'settling_sphere' with particles.frozen = "
                             f"false (got scene.kind = '{kind}', particles.frozen = {v['particles.frozen']}); grains "
                             f"that do not move take fluid.solid_boundary")
        if v["particles.interior"] != "bounce_back":
            raise SceneError(f"particles.surface = {v['particles.surface']!r} makes every cell whose centre lies inside "
                             f"a grain a moving bounce-back node: it needs particles.interior = 'bounce_back', got "
                             f"{v['particles.interior']!r}")

    if v["domain.size_m"] is not None and kind not in ("poiseuille", "settling_sphere"):
        raise SceneError(f"domain.size_m is used only by scene.kind 'poiseuille' and 'settling_sphere' (the box of a "
                         f"scene without a packing), got scene.kind = '{kind}' (its box follows from "
                         f"{'the image' if kind == 'image' else 'the spheres' if kind == 'sphere_array' else 'the packing'}"
                         f"): leave it unset")
    if v["flow.gradient_steps"] is not None and kind != "fluidization":
        raise SceneError(f"flow.gradient_steps is used only by scene.kind = 'fluidization' (the gradients applied one "
                         f"after the other), got scene.kind = '{kind}': set flow.hydraulic_gradient instead")
    for key in ("particles.release_position_m", "run.stop_height_m"):
        if v[key] is not None and kind != "settling_sphere":
            raise SceneError(f"{key} is used only by scene.kind = 'settling_sphere', got scene.kind = '{kind}': "
                             f"leave it unset")

    drivers = KIND_DRIVERS[kind]
    if v["flow.driver"] == "auto":
        v["flow.driver"] = drivers[0] if drivers else "auto"
    elif v["flow.driver"] not in drivers:
        what = (f"the drivers it implements: {', '.join(repr(d) for d in drivers)} (or 'auto')" if drivers
                else "it has no imposed flow: leave flow.driver unset ('auto')")
        raise SceneError(f"flow.driver = {v['flow.driver']!r} is not implemented for scene.kind = '{kind}': use {what}")

    if v["image.tensor"] and kind != "image":
        raise SceneError(f"image.tensor runs an image sample along x, y and z: it needs scene.kind = 'image', "
                         f"got '{kind}'")
    for key in ("image.cells_per_voxel", "image.voxels_per_cell"):
        if v[key] != 1 and kind != "image":
            raise SceneError(f"{key} resamples an image sample: it needs scene.kind = 'image', got '{kind}': leave "
                             f"it unset")
    if v["image.grey"] or v["image.grey_range"] is not None:
        if kind != "image":
            raise SceneError(f"image.grey and image.grey_range read an image sample's grey levels: they need "
                             f"scene.kind = 'image', got '{kind}': leave them unset")
        g = v["image.grey_range"]
        if not v["image.grey"]:
            raise SceneError("image.grey_range is used only with image.grey = true: set image.grey = true or leave "
                             "image.grey_range unset")
        if g is None or len(g) != 2 or not all(math.isfinite(x) for x in g) or g[0] == g[1]:
            raise SceneError(f"image.grey_range must be two different finite grey values [pore, solid] when "
                             f"image.grey = true, got {None if g is None else list(g)}")
        if tuple(v["image.solid_labels"]) != (1,):  # (a resolved scene names the default again: it is allowed)
            raise SceneError("image.solid_labels is not used with image.grey = true (the grey levels give each "
                             "voxel's solid fraction through image.grey_range): leave it unset")
    if v["image.mirror"] and not (kind == "image" and v["flow.driver"] == "body_force"):
        raise SceneError("image.mirror makes an image sample periodic along its flow axis: it needs scene.kind = "
                         "'image' with flow.driver = 'body_force' (the pressure faces need no mirror): leave it unset "
                         "or set flow.driver = 'body_force'")
    if v["image.cells_per_voxel"] > 1 and v["image.voxels_per_cell"] > 1:
        raise SceneError(f"image.cells_per_voxel = {v['image.cells_per_voxel']} and image.voxels_per_cell = "
                         f"{v['image.voxels_per_cell']}: refine or coarsen, not both (set one of them to 1)")

    def need(key, why):
        if v[key] is None:
            raise SceneError(f"{key} is required when scene.kind = '{kind}' ({why})")

    if kind == "sphere_array":
        need("particles.solid_fraction", "solid fraction of the sphere array")
        need("particles.radius_m", "sphere radius")
        arr = v["particles.arrangement"]
        if (arr == "sites") != (v["particles.sites"] is not None):
            raise SceneError("particles.sites (the sphere centres of the periodic cube) goes with particles.arrangement "
                             f"= 'sites': got particles.arrangement = {arr!r} and particles.sites "
                             f"{'set' if v['particles.sites'] is not None else 'unset'}")
        if arr == "sites":
            touching = touching_fraction(v["particles.sites"])
            what = f"the {len(v['particles.sites'])} particles.sites"
        else:
            touching = ARRAY_TOUCHING[arr]
            what = f"particles.arrangement = {arr!r}"
        if v["particles.solid_fraction"] > touching * (1.0 + 1e-12):
            raise SceneError(f"particles.solid_fraction = {v['particles.solid_fraction']} is above the touching "
                             f"spheres' {touching:.4f} of {what}: allowed (0, {touching:.4f}]")
        if v["domain.lateral"] != "periodic":
            raise SceneError(f"domain.lateral must be 'periodic' when scene.kind = 'sphere_array', got {v['domain.lateral']!r}")
    elif kind == "settling_sphere":
        need("particles.radius_m", "sphere radius")
        need("domain.size_m", "box size [lx, ly, lz]")
        r, size = v["particles.radius_m"], v["domain.size_m"]
        if 2 * r >= min(size):
            raise SceneError(f"particles.radius_m must be < half the smallest box side ({min(size) / 2}), got {r}")
        x0 = v["particles.release_position_m"]
        if x0 is not None:
            bad = [f"{'xyz'[a]} = {x0[a]!r} not in [{r!r}, {size[a] - r!r}]" for a in range(3)
                   if not r <= x0[a] <= size[a] - r]
            if bad:
                raise SceneError(f"particles.release_position_m must put the sphere (radius {r!r} m) inside the box "
                                 f"domain.size_m = {list(size)} by at least a radius on every axis: "
                                 f"{'; '.join(bad)}")
        # the settling box is closed (walls on every face) and holds one generated sphere
        if v["domain.lateral"] != "walls":
            if "domain.lateral" in explicit:
                raise SceneError(f"domain.lateral = {v['domain.lateral']!r} is not implemented for scene.kind = "
                                 f"'settling_sphere': its box has walls on every face (set 'walls' or leave it unset)")
            v["domain.lateral"] = "walls"
        if v["particles.source"] != "generate":
            raise SceneError(f"particles.source = {v['particles.source']!r} is not used by scene.kind = "
                             f"'settling_sphere' (one sphere of particles.radius_m at particles.release_position_m): "
                             f"leave it unset")
    elif kind == "poiseuille":
        need("domain.size_m", "channel size [lx, ly, lz]")
        # the duct has walls on its two lateral axes whatever domain.lateral says: an explicit other value is
        # refused (it would be shown as applied), the default resolved to what the run does
        if v["domain.lateral"] != "walls":
            if "domain.lateral" in explicit:
                raise SceneError(f"domain.lateral = {v['domain.lateral']!r} is not implemented for scene.kind = "
                                 f"'poiseuille': its duct has walls on the two lateral axes (set 'walls' or leave "
                                 f"it unset)")
            v["domain.lateral"] = "walls"
    elif kind == "image":
        _check_image(v)
    elif kind == "fluidization":
        if v["domain.flow_axis"] != "z" or v["flow.direction"] != "forward":
            raise SceneError(
                "scene.kind = 'fluidization' needs upward flow against gravity: domain.flow_axis = 'z' and "
                f"flow.direction = 'forward', got flow_axis {v['domain.flow_axis']!r}, direction {v['flow.direction']!r}"
            )


def _check_image(v: dict[str, Any]) -> None:
    """scene.kind = "image": the voxel size, the file (exists; a raw file's size against image.shape ×
    image.dtype; tiff only with tifffile). What needs the voxels (3 axes, pore voxels, percolation along
    the flow axis) is checked when the image is read (warp_lbmdem.image), before anything is allocated."""
    if v["image.voxel_size_m"] is None:
        raise SceneError("image.voxel_size_m is required when scene.kind = 'image' (the voxel edge, m: one "
                         "lattice cell a voxel unless image.cells_per_voxel or image.voxels_per_cell say otherwise)")
    fmt = v["image.format"]
    path = v["image.file"]
    if path is None:
        return  # from Python: Simulation(scene, image=array); a run without either is refused when built
    from .image import resolve_format, tifffile_available

    p = Path(path)
    fmt = resolve_format(p, fmt)  # (a folder: TIFF slices)
    if p.is_dir() and fmt != "tiff":
        raise SceneError(f"image.file '{path}' is a folder: a folder is read as TIFF slices (image.format = "
                         f"'tiff'), got image.format = {fmt!r}")
    if not (p.is_file() or p.is_dir()):
        if not os.path.lexists(p):
            raise SceneError(f"image.file: cannot read image file '{path}': no such file ({p})")
        from .files import check_regular_file

        check_regular_file(p, "image.file")  # a FIFO, a device: refused (its message names which)
    v["image.file"] = str(p.resolve())
    if fmt == "tiff" and not tifffile_available():
        raise SceneError(f"image.file '{path}' is a TIFF image: reading it needs the tifffile package "
                         f"(pip install tifffile, or the [tiff] extra), or save it as .npy")
    if fmt == "raw":
        shape = v["image.shape"]
        if shape is None or len(shape) != 3:
            raise SceneError(f"image.shape is required for a raw image.file '{path}': its 3 axis lengths in "
                             f"image.axis_order, got {None if shape is None else list(shape)}")
        size = 1
        for n in shape:
            size *= n
        item = {"uint8": 1, "uint16": 2, "int16": 2, "int32": 4, "uint32": 4, "float32": 4, "float64": 8}
        need = size * item[v["image.dtype"]]
        have = p.stat().st_size
        if have != need:
            raise SceneError(f"image.shape = {list(shape)} with image.dtype = {v['image.dtype']!r} needs {need:,} "
                             f"bytes, but the raw image.file '{path}' has {have:,} bytes")


def _build(values: dict[str, Any], source: str | None) -> Scene:
    sections = {}
    for sec, cls in _SECTION_CLASSES.items():
        sections[sec] = cls(**{n: values[f"{sec}.{n}"] for n in SECTIONS[sec]})
    return Scene(**sections, source=source)


#: the scene file's table of values for a run on a CUDA device (the plan a GPU affords: finer levels, more
#: packings); it holds sections and keys as the file does, and replaces those keys there before overrides
DEVICE_TABLE = "cuda"


def check_model_plan(scene):
    """``run.sample_resolutions = "model"`` with particles.seeds: the measured model applies to this scene's
    boundary, level and sand, else a SceneError saying why and what runs instead.  Checked when the plan runs
    (``lbmdem run``, ``--plan``), before any packing is made, not when a scene is loaded: a Simulation of one
    of its beds does not use the plan.  Returns the model correction (convergence_model.model_correction)."""
    from .convergence_model import model_correction

    f, n = scene.fluid, scene.domain.cells_per_diameter
    instead = ('set run.sample_resolutions = "first" with run.resolutions (a ladder on the first packing measures '
               "this sand's own convergence), or run one packing with --single")
    mc = model_correction(f.solid_boundary, f.interpolation, n)
    if "error" in mc:
        raise SceneError(f'run.sample_resolutions = "model": {mc["error"]}; {instead}')
    v = {k: scene.get(k) for k in ("particles.size_min_m", "particles.size_max_m", "particles.sieve_sizes_m",
                                   "particles.porosity", "domain.lateral")}
    other = _not_the_calibrated_sand(v)
    if other:
        raise SceneError('run.sample_resolutions = "model" corrects each packing by the convergence measured on '
                         f"the default scene's sand, and this sand differs ({other}): its error is not that one's; "
                         + instead)
    return mc


def _not_the_calibrated_sand(v) -> str:
    """How a scene's sand differs from the default scene's, on which the convergence model is measured: the
    grading's shape (size_max / size_min, no sieve curve), the target porosity (within 0.005) and periodic
    sides; "" when it is that sand (any grain count, size scale or material)."""
    ref = tomllib.loads(packaged_scene_path("default").read_text())
    rp, rd = ref.get("particles", {}), ref.get("domain", {})
    out = []
    ratio, ref_ratio = v["particles.size_max_m"] / v["particles.size_min_m"], rp["size_max_m"] / rp["size_min_m"]
    if abs(ratio / ref_ratio - 1.0) > 1e-9:
        out.append(f"particles.size_max_m / size_min_m = {ratio:.4g}, the default's {ref_ratio:.4g}")
    if v["particles.sieve_sizes_m"] is not None:
        out.append("a sieve curve (particles.sieve_sizes_m), the default's one size class")
    if abs(v["particles.porosity"] - rp["porosity"]) > 0.005:
        out.append(f"particles.porosity = {v['particles.porosity']:g}, the default's {rp['porosity']:g}")
    if v["domain.lateral"] != rd.get("lateral", "periodic"):
        out.append(f"domain.lateral = {v['domain.lateral']!r}, the default's {rd.get('lateral')!r}")
    return "; ".join(out)


def _device_table(data: Mapping) -> dict[str, Any]:
    """The scene file's ``[cuda]`` table as flat keys, each checked against the schema."""
    body = data.get(DEVICE_TABLE)
    if body is None:
        return {}
    if not isinstance(body, Mapping):
        raise SceneError(f"[{DEVICE_TABLE}] must be a table of sections, got {_short_repr(body)}")
    out = {}
    for sec, keys in body.items():
        if sec not in SECTIONS or not isinstance(keys, Mapping):
            raise SceneError(f"[{DEVICE_TABLE}] holds sections of keys ([{DEVICE_TABLE}.fluid] ...), got "
                             f"{_short_repr(sec)} = {_short_repr(keys)}" if sec in SECTIONS else
                             _unknown_key_message(str(sec)) + f" (in [{DEVICE_TABLE}])")
        for name, value in keys.items():
            key = f"{sec}.{name}"
            if key not in SCHEMA:
                raise SceneError(_unknown_key_message(key) + f" (in [{DEVICE_TABLE}])")
            out[key] = value
    return out


def is_cuda_device(device) -> bool:
    """Whether a Warp device name (``"cuda:0"``, ``"cpu"``, or ``"default"`` for Warp's default device)
    is a CUDA device."""
    name = str(device)
    if name.startswith("cuda"):
        return True
    if name == "cpu":
        return False
    import warp as wp

    return bool(wp.get_device(None if name == "default" else name).is_cuda)


def scene_from_dict(data: Mapping, overrides=None, *, source: str | None = None, base_dir=None, default_name="scene",
                    cuda: bool = False) -> Scene:
    """Validate a nested dict (as TOML gives it) plus overrides into a :class:`Scene`.

    ``base_dir`` resolves a relative ``particles.file`` from the data (overrides resolve
    against the current directory).  ``cuda``: the run is on a CUDA device, so the data's ``[cuda]``
    table (if any) replaces the keys it names (overrides still win); its keys are checked either way.
    """
    if not isinstance(data, Mapping):
        raise SceneError(f"a scene must be a table of sections, got {type(data).__name__}")
    device_keys = _device_table(data)
    flat: dict[str, Any] = {}
    for sec, body in data.items():
        if sec == DEVICE_TABLE:
            continue
        if sec not in SECTIONS:
            raise SceneError(_unknown_key_message(str(sec)))
        if not isinstance(body, Mapping):
            raise SceneError(f"[{sec}] must be a table of keys, got {_short_repr(body)}")
        for name, value in body.items():
            key = f"{sec}.{name}"
            if key not in SCHEMA:
                raise SceneError(_unknown_key_message(key))
            if value is not None:  # None (from scene_to_dict / JSON) = not set
                flat[key] = value
    if cuda:
        partners0 = {**ALTERNATIVES, **{t: a for a, t in ALTERNATIVES.items()}}
        for key, value in device_keys.items():
            if key in partners0 and partners0[key] not in device_keys:
                flat.pop(partners0[key], None)
            flat[key] = value
        if device_keys.get("run.sample_resolutions") == "model" and "run.resolutions" not in device_keys:
            flat.pop("run.resolutions", None)  # (each packing at its one level: the file's ladder goes)

    base = Path(base_dir) if base_dir is not None else None
    for fkey in ("particles.file", "image.file"):
        if base is not None and isinstance(flat.get(fkey), str):
            p = Path(flat[fkey])
            if not p.is_absolute():
                flat[fkey] = str(base / p)

    where = f" (in scene file '{source}')" if source and source != "<dict>" else ""
    overridden = set()
    over = _flatten_overrides(overrides)
    partners = {**ALTERNATIVES, **{t: a for a, t in ALTERNATIVES.items()}}
    for key, value in over.items():
        if key not in SCHEMA:
            raise SceneError(_unknown_key_message(key) + " (from an override)")
        overridden.add(key)
        if key in partners and partners[key] not in over:
            flat.pop(partners[key], None)  # an override of one way to give a value replaces the other
        if value is None:
            flat.pop(key, None)  # back to the default
        else:
            flat[key] = value

    # an override that makes the scene one bed (its seed, a packing file, moving grains, another kind) takes
    # the scene file's sampling plan away with it, as an override of one way to give a value replaces the other
    if overridden & set(ONE_BED_KEYS) and not overridden & set(SAMPLING_KEYS):
        for key in SAMPLING_KEYS:
            flat.pop(key, None)
    if over.get("run.sample_resolutions") == "model" and "run.resolutions" not in overridden:
        flat.pop("run.resolutions", None)  # (each packing at its one level: the file's ladder goes)
    if over.get("run.resolutions") is not None and flat.get("run.sample_resolutions") == "model" \
            and "run.sample_resolutions" not in overridden:
        flat["run.sample_resolutions"] = "first"  # (a ladder asked for: it runs on the first packing)
    if "particles.seeds" in overridden and "particles.seeds_deposition_s" not in overridden:
        flat.pop("particles.seeds_deposition_s", None)  # (the scene file's calibrations are its own seeds')
    if "particles.seeds" in overridden and "particles.seeds" not in flat and "run.sample_resolutions" not in overridden:
        flat.pop("run.sample_resolutions", None)  # (no seeds left: no plan of several packings)

    values: dict[str, Any] = {}
    for key, f in SCHEMA.items():
        if key in flat:
            try:
                values[key] = _validate_value(f, flat[key])
            except SceneError as e:
                raise SceneError(f"{e}{' (from an override)' if key in overridden else where}") from None
        else:
            values[key] = f.default
    if values["scene.name"] is None:
        values["scene.name"] = default_name
    try:
        _cross_check(values, None, explicit=frozenset(flat))
    except SceneError as e:
        raise SceneError(f"{e}{where}{' with overrides' if overridden and where else ''}") from None
    return _build(values, source)


def load_scene(path_or_name, overrides: dict | list[str] | None = None, device=None) -> Scene:
    """Load and validate a scene: a packaged name (``"default"``) or a path to a ``.toml`` file.

    ``overrides`` is ``{"fluid.tau": 0.9}`` (or nested ``{"fluid": {"tau": 0.9}}``) or
    ``["fluid.tau=0.9", ...]`` as given to ``--set``; overrides are validated like the file.
    ``device``: the Warp device the scene will run on (a name, or None for Warp's default device); on
    a CUDA device the file's ``[cuda]`` table applies.  Left out, the scene is the file's own.
    """
    if isinstance(path_or_name, Scene):
        return path_or_name.with_overrides(overrides)
    path = packaged_scene_path(path_or_name)
    from .files import MAX_SCENE_BYTES, read_text_file

    text = read_text_file(path, "scene file", MAX_SCENE_BYTES)  # a regular file of bounded size
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"cannot parse scene file '{path}': {e}") from e
    except RecursionError:
        raise SceneError(f"cannot parse scene file '{path}': its values are nested too deeply (arrays or tables "
                         f"within each other hundreds of levels deep; a scene's deepest value is a list of "
                         f"[x, y, z] lists)") from None
    try:
        return scene_from_dict(data, overrides, source=str(path), base_dir=path.parent, default_name=path.stem,
                               cuda=device is not None and is_cuda_device(device))
    except SceneError as e:
        msg = str(e)
        if "(in scene file" not in msg and "(from an override)" not in msg:
            msg += f" (in scene file '{path}')"
        raise SceneError(msg) from None


# ---------------------------------------------------------------------------
# Writing out
# ---------------------------------------------------------------------------


def scene_to_dict(scene: Scene) -> dict[str, dict[str, Any]]:
    """The resolved scene as a nested, JSON-able dict (tuples -> lists, unset optionals -> None)."""
    out: dict[str, dict[str, Any]] = {}
    for sec, names in SECTIONS.items():
        obj = getattr(scene, sec)
        out[sec] = {}
        for n in names:
            v = getattr(obj, n)
            out[sec][n] = list(v) if isinstance(v, tuple) else v
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)  # pragma: no cover


def scene_to_toml(scene: Scene) -> str:
    """The resolved scene as TOML text (every key, unset optionals omitted); loads back to an equal Scene."""
    lines = [f"# resolved scene '{scene.name}' (every key as used by the run)"]
    for sec, body in scene_to_dict(scene).items():
        lines.append(f"\n[{sec}]")
        for n, v in body.items():
            if v is not None:
                lines.append(f"{n} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def scene_reference_markdown() -> str:
    """The key table (key, type, default, allowed, description) as Markdown, for the README."""
    type_names = {"str": "string", "int": "integer", "float": "float", "bool": "bool", "enum": "choice",
                  "float_list": "list of floats", "int_list": "list of integers", "vec3": "[x, y, z] floats",
                  "vec3_list": "list of [x, y, z] floats"}
    rows = ["| key | type | default | allowed | description |", "|---|---|---|---|---|"]
    for f in SCHEMA.values():
        if f.default is None:
            default = "—"
        elif f.type == "enum" or f.type == "str":
            default = f'`"{f.default}"`'
        else:
            default = f"`{_toml_value(f.default)}`"
        allowed = f.allowed.replace("|", "\\|")
        desc = f.description.replace("|", "\\|")
        rows.append(f"| `{f.key}` | {type_names[f.type]} | {default} | {allowed} | {desc} |")
    notes = [
        "",
        "Cross-field rules: `particles.size_min_m < particles.size_max_m` and their ratio at most 1e6; the sieve lists come together, "
        "have the same length, increase, lie in (size_min_m, size_max_m] and the fractions sum to 1; "
        '`particles.source = "file"` needs `particles.file`; `flow.driver` must be one the scene kind implements (permeability and fluidization: `"pressure"`; sphere_array and poiseuille: `"body_force"`; image: `"pressure"` or `"body_force"`; `"auto"` picks the first); `image.mirror` needs an image with `flow.driver = "body_force"`; '
        "`run.min_steps ≤ run.max_steps`; `sphere_array` needs `particles.solid_fraction`, `particles.radius_m` and "
        "periodic lateral boundaries; `settling_sphere` needs `particles.radius_m` and `domain.size_m`; `poiseuille` "
        "needs `domain.size_m`; `image` needs `image.voxel_size_m` and `image.file` (an existing file; a raw one exactly "
        "`image.shape` × `image.dtype` bytes; from Python an array instead), and `image.tensor` needs `scene.kind = \"image\"`; `fluidization` needs `domain.flow_axis = \"z\"` and `flow.direction = \"forward\"` (upward); "
        "`fluid.dynamic_viscosity_pa_s` and `material.density_kg_m3` are other ways to give `fluid.kinematic_viscosity_m2_s` "
        "and `material.specific_gravity` (both of a pair must agree within 1e-9; the resolved scene keeps the latter); "
        "`particles.release_position_m` and `run.stop_height_m` are for `settling_sphere` only, whose box has walls on every "
        "face (an explicit `domain.lateral = \"periodic\"` or `particles.source = \"file\"` is refused); `poiseuille`'s duct has "
        "walls on its lateral axes (an explicit `domain.lateral = \"periodic\"` is refused, unset it resolves to "
        "`\"walls\"`); `domain.size_m` is for `poiseuille` and `settling_sphere` only, `flow.gradient_steps` for "
        "`fluidization` only (a kind that ignores a key refuses it rather than show it as applied).",
    ]
    return "\n".join(rows + notes) + "\n"
