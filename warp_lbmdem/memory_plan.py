"""Memory planned before it is allocated.

:func:`plan_memory` works out, from a scene (and its packing's box when a packing is given, else
the box the packing generator will make), the lattice shape of every resolution the run uses and
the bytes each stage will hold, **before** anything is built:

* fluid: the populations, two buffers (the step is ping-pong: ``Simulation.fluid_state`` and
  ``_spare``), 19 a cell at ``fluid.precision`` (fp16 2 B, fp32 4 B, fp64 8 B), every cell
  (``fluid.storage = "lattice"``) or only the fluid cells (``"fluid"``); and ρ, u of both
  states at the compute precision (fp64 8 B, else 4 B);
* lattice: the cell flags (1 B), the step's link mask (4 B a cell) or the fluid-storage layout;
* links: the interpolated bounce-back's tables (20 B a cut link and 4 B a column) and the cut-link
  list kept on the host (20 B a link); the cut links are estimated from the grains' surface,
  5.74 links per cell² of sphere surface (the D3Q19 links through a plane of random orientation);
* PSM: the partially saturated cells' coupling (12 B a cell, 96 B a listed cell, its capacity as
  ``coupling.PsmLattice`` sizes it), the grains' lattice kinematics;
* DEM: moving grains (about 1.1 kB a grain at the initial 24 neighbour slots) and the hash grid;
* packing: a generated packing's deposition (up to four DEM states alive during the porosity
  calibration), before the lattice exists;
* build: host memory that building the lattice needs for a moment (the equilibrium populations
  are computed in float64 on the host a block of z-layers at a time into their stored form: the
  stored populations once, ~200 MiB for the block; measured).

:meth:`MemoryPlan.check` refuses with :class:`~warp_lbmdem.errors.SceneError` a lattice whose cell
count exceeds what the kernels' int32 cell index addresses, and a run whose plan exceeds the
memory limit: ``run.memory_limit_gb``, else 90 % of the device's memory (CUDA:
``total_memory``; CPU: the physical RAM). The message names the scene key that drives the size
(``domain.cells_per_diameter``, ``domain.buffer_cells``, ``particles.count``, the packing file's
box or a stray grain, ``domain.size_m``, ``particles.solid_fraction``) and the estimate against the
limit. The unit conversion's derived numbers are checked here too
(:func:`warp_lbmdem.units.check_conversion`), before any lattice is sized from them.

Nothing here allocates a warp array; a packing file is read (numpy) when the scene names one.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError
from .references import mass_median_diameter
from .units import check_conversion

__all__ = ["MemoryPlan", "LevelPlan", "plan_memory", "check_box", "device_memory", "host_memory", "INDEX_LIMIT",
           "DEVICE_FRACTION"]

GiB = float(2**30)
#: most lattice cells the kernels address: the cell index is an int32 (kernels/collide_stream.py: cell = tid + cell0)
INDEX_LIMIT = 2**31 - 1
#: share of the device's memory a run may plan to use when run.memory_limit_gb is not set
DEVICE_FRACTION = 0.9
Q = 19
_STORE = {"fp16": 2, "fp32": 4, "fp64": 8}
LINKS_PER_AREA = (6.0 + 12.0 * math.sqrt(2.0)) / 4.0  # cut links per cell² of surface (5.74)
STATE_BUILD_CHUNK = 200 * 2**20  # host bytes FluidModel.state() needs for its float64 block of z-layers
# (FluidModel.state() builds f_eq a block at a time into the stored form: measured with tracemalloc at
# 128³ and 160³, per cell Q × the stored size, + the gathered columns and ρ, u with fluid storage)


def state_build_bytes(cells, S, fluid_cells=None, fluid_storage=False):
    """Host bytes that building a lattice's initial state needs for a moment (FluidModel.state)."""
    extra = Q * S * fluid_cells + 40.0 * cells if fluid_storage and fluid_cells is not None else 0.0
    return Q * S * cells + extra + STATE_BUILD_CHUNK


LINKS_BUILD_BYTES = 145  # host bytes a cell while solid_links.sphere_links runs
LINK_TABLE_BUILD = (16, 160)  # host bytes a cell and a link while solid_links.link_tables runs
NEIGHBOUR_SLOTS = 24  # dem.ParticleModel(max_neighbours=24)
PSM_SLOTS = 4  # kernels/collide_stream.PSM_SLOTS
PACKING_STATES = 4  # DEM states alive at once during pack()'s porosity calibration
DEFAULT_CELLS_PER_DIAMETER = 8  # SCHEMA default of domain.cells_per_diameter


def host_memory() -> int | None:
    """Physical RAM in bytes (os.sysconf, else /proc/meminfo), or None if unknown."""
    try:
        n = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        if n > 0:
            return int(n)
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def device_memory(device=None):
    """(bytes or None, alias, is_cuda) of a Warp device (a name, a Device, or None: the default one)."""
    import warp as wp

    d = wp.get_device(device)
    if d.is_cuda:
        return int(d.total_memory), d.alias, True
    return host_memory(), d.alias, False


def _gib(b) -> str:
    if not math.isfinite(b):
        return "∞"
    g = b / GiB
    return f"{g:.3g}" if g < 10 else f"{g:.0f}" if g < 1e6 else f"{g:.3g}"


def _size(b) -> str:
    """Bytes as text in a fitting binary unit: '340 KiB', '73.1 MiB', '1.25 GiB'."""
    if not math.isfinite(b):
        return "∞ GiB"
    for unit, scale in (("GiB", GiB), ("MiB", 2.0**20), ("KiB", 2.0**10)):
        if b >= scale:
            v = b / scale
            return f"{v:.3g} {unit}" if v < 1000 else f"{v:,.0f} {unit}"
    return f"{int(b)} B"


def _cells_text(n) -> str:
    if not math.isfinite(n):
        return "∞"
    return f"{int(n):,}" if n < 1e12 else f"{n:.3g}"


def _whole(x) -> float | int:
    """int(x) when finite (Python ints do not overflow), else inf."""
    return int(x) if math.isfinite(x) else math.inf


# ----------------------------------------------------------------------------- what the lattice is cut from
@dataclass
class Geometry:
    """The grains and box a scene's lattice is built around (SI)."""

    d_ref: float  # the length cells_per_diameter spans
    length_key: str  # the scene key (or file) that sets d_ref, for the unit check's message
    n_grains: int = 0
    r_max: float = 0.0
    r_min: float = 0.0
    solid_volume: float = 0.0
    surface: float = 0.0  # Σ 4π r²
    lateral: tuple = (0.0, 0.0)  # bed: the packing box's x, y sides
    z_extent: float = 0.0  # bed: bottom of the lowest grain to top of the highest
    source: str = "scene"  # "generate" (box estimated), "file", "scene"
    file: str | None = None
    stray: str | None = None  # a grain far from the others, when there is one
    notes: list = field(default_factory=list)
    image_shape: tuple | None = None  # image: the sample's (nz, ny, nx) with the flow along z
    image_porosity: float | None = None


def _grading_moments(p):
    """(E[d²], E[d³]) of pack()'s number distribution of diameters, in units of the largest diameter
    (mass uniform in d within each class: number density ∝ d⁻³ there)."""
    w, e2, e3 = [], [], []
    u = p.size_max_m  # (no overflow for any finite sizes)
    for a, b, f in p.size_classes():
        a, b = a / u, b / u
        npm = 0.5 * (a**-2 - b**-2) / (b - a)  # grains per unit mass fraction (SizeDistribution.sample)
        w.append(f * npm)
        e3.append(1.0 / npm)  # E[d³] in the class: (b − a) / ∫ d⁻³
        e2.append(math.log(b / a) / (0.5 * (a**-2 - b**-2)))
    tot = sum(w)
    return sum(wi * x for wi, x in zip(w, e2)) / tot, sum(wi * x for wi, x in zip(w, e3)) / tot


def _generated_box(scene, n):
    """(lateral side L, deposited bed height, solid volume, grain surface) of pack(aspect=3) for n grains
    (as scene_packing calls it); worked out in units of the largest diameter."""
    p = scene.particles
    e2, e3 = _grading_moments(p)
    u = p.size_max_m
    v = n * math.pi / 6.0 * e3  # solid volume / u³
    L = max(4.0, (v / (1.0 - p.porosity) / 3.0) ** (1.0 / 3.0))
    h = v / ((1.0 - p.porosity) * L * L) + 0.5
    return L * u, h * u, v * u * u * u, n * math.pi * e2 * u * u  # (products: inf, never an OverflowError)


def _bed_geometry(scene, packing, count=None):
    p = scene.particles
    if packing is None:
        n = int(p.count if count is None else count)
        L, h, v, s = _generated_box(scene, n)
        return Geometry(d_ref=p.d50_m, length_key="particles.size_min_m / size_max_m (d50)", n_grains=n,
                        r_max=0.5 * p.size_max_m, r_min=0.5 * p.size_min_m, solid_volume=v, surface=s,
                        lateral=(L, L), z_extent=h, source="generate")
    x = np.asarray(packing.positions, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(packing.radii, dtype=np.float64).reshape(-1)
    lo = np.asarray(packing.box_lo, dtype=np.float64)
    hi = np.asarray(packing.box_hi, dtype=np.float64)
    name = f"packing file '{p.file}'" if p.source == "file" and p.file else "the packing"
    with np.errstate(over="ignore", invalid="ignore"):
        bottom = float(np.min(x[:, 2] - r))
        top = float(np.max(x[:, 2] + r))
        g = Geometry(d_ref=mass_median_diameter(2.0 * r), length_key=f"{name}'s radii (d50)", n_grains=len(r),
                     r_max=float(np.max(r)), r_min=float(np.min(r)),
                     solid_volume=float(np.sum(4.0 / 3.0 * math.pi * r**3)),
                     surface=float(np.sum(4.0 * math.pi * r**2)), lateral=(float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                     z_extent=top - bottom, source="file" if p.source == "file" else "packing", file=p.file)
    # a grain far above or below the others stretches the lattice along z
    if len(r) >= 4:
        zc = x[:, 2]
        q_lo, q_hi = np.percentile(zc, [2.0, 98.0])
        core = (q_hi - q_lo) + 4.0 * g.r_max
        if g.z_extent > 4.0 * core and g.z_extent > 40.0 * g.r_max:
            med = float(np.median(zc))
            i = int(np.argmax(np.abs(zc - med)))
            others = np.delete(zc, i)
            gap = float(abs(zc[i] - (others.max() if zc[i] > med else others.min())))
            g.stray = (f"grain {i} at z = {zc[i]:.4g} m lies {gap:.4g} m from the rest of the bed (which spans "
                       f"{core:.3g} m): the lattice spans {g.z_extent:.4g} m along z for it")
    return g


# ----------------------------------------------------------------------------- one lattice
@dataclass
class LevelPlan:
    """The lattice of one resolution and the bytes it holds."""

    cells_per_diameter: int
    shape: tuple
    dx: float
    cells: float
    parts: dict  # device bytes by part
    host: int = 0  # host (numpy) bytes held while it runs (on the CPU the same memory)
    build: int = 0  # host bytes needed for a moment while it is built
    fluid_cells: float = 0.0
    links: float = 0.0
    buffer_cells_z: int = 0  # cells along the flow axis that domain.buffer_cells adds

    @property
    def device_bytes(self) -> float:
        return float(sum(self.parts.values()))

    def peak(self, cpu: bool) -> float:
        """What the level needs at its peak: on the CPU device and host memory are one."""
        return self.device_bytes + self.host + self.build if cpu else self.device_bytes


def _config(scene, cuda):
    """How Simulation builds the fluid around the scene's grains (mirrors its _sharp, _storage, ...)."""
    kind = scene.kind
    f = scene.fluid
    grains = kind != "poiseuille"
    frozen = bool(scene.particles.frozen) if kind in ("permeability", "fluidization", "settling_sphere") else True
    sharp = grains and frozen and f.solid_boundary != "psm"
    storage = "lattice"
    if frozen and grains:
        storage = f.storage if f.storage != "auto" else ("fluid" if cuda else "lattice")
    if kind == "settling_sphere" or kind == "poiseuille":
        storage = "lattice"
    moving = grains and not frozen
    from .coupling import CENTRE_RULE_MARGIN

    return {
        "grains": grains, "frozen": frozen, "sharp": sharp, "moving": moving,
        "moving_solids": moving and scene.particles.interior == "bounce_back",
        # Ladd's staircase surface of moving grains lists a shell of cells beyond each surface
        "margin": CENTRE_RULE_MARGIN if moving and scene.particles.surface == "bounce_back" else 0.0,
        "psm_fixed": grains and (sharp or frozen),  # the PsmLattice's model has fixed_grains (cell ε)
        "storage": storage if grains else "lattice",
        "interpolation": f.interpolation if sharp and f.solid_boundary == "interpolated" else "none",
    }


def _dem_bytes(n, walls, grid_dims, neighbours=NEIGHBOUR_SLOTS, states=1):
    """Bytes of a DEM model and ``states`` states of n grains (dem.ParticleModel / ParticleState)."""
    model = n * (24 + 12)  # radius, mass, inertia, virtual mass/inertia, fixed; host float32 copies
    contacts = 16 + 20 * neighbours + 16 * max(walls, 1) + 4 + 16 * neighbours  # list + the rebuild's next buffers
    state = n * (128 + contacts)
    cells = 1
    for d in grid_dims:
        cells *= d
    grid = 8 * cells + 16 * n
    return model + states * state + 12 * n + grid


def _grid_dims(extent, query_radius):
    return [int(min(128, max(1, math.ceil(e / query_radius)))) if math.isfinite(e) and query_radius > 0 else 128
            for e in extent]


def _level(scene, geo, cpd, cuda) -> LevelPlan:
    kind = scene.kind
    f = scene.fluid
    d_ref = geo.d_ref
    dx = d_ref / cpd
    check_conversion(dx, nu=f.kinematic_viscosity_m2_s, tau=f.tau, rho=f.density_kg_m3,
                     length_key=geo.length_key, cells_per_diameter=cpd)
    buf_z = 0
    with np.errstate(over="ignore", invalid="ignore"):
        if kind in ("permeability", "fluidization"):
            lx, ly = geo.lateral
            nx = max(4, _whole(round(lx / dx)) if math.isfinite(lx / dx) else math.inf)
            dx = lx / nx if math.isfinite(nx) else dx
            ny = max(4, _whole(round(ly / dx)) if math.isfinite(ly / dx) else math.inf)
            buf_z = 2 * scene.domain.buffer_cells
            nz = _whole(math.ceil(geo.z_extent / dx)) if math.isfinite(geo.z_extent / dx) else math.inf
            nz = nz + buf_z
            shape = (nx, ny, nz)
        elif kind == "sphere_array":
            phi = scene.particles.solid_fraction
            side = 2.0 * scene.particles.radius_m / (6.0 * phi / math.pi) ** (1.0 / 3.0)
            n = _whole(round(side / dx)) if math.isfinite(side / dx) else math.inf
            dx = side / n if math.isfinite(n) and n > 0 else dx
            shape = (n, n, n)
        elif kind == "poiseuille":
            size = scene.domain.size_m
            shape = [max(1, _whole(round(s / dx)) if math.isfinite(s / dx) else math.inf) for s in size]
            if scene.flow.driver == "body_force":
                shape[scene.domain.flow_axis_index] = 1
            shape = tuple(shape)
        elif kind == "settling_sphere":
            shape = tuple(max(4, _whole(round(s / dx)) if math.isfinite(s / dx) else math.inf)
                          for s in scene.domain.size_m)
        elif kind == "image":  # one cell a voxel (image.cells_per_voxel / voxels_per_cell), the flow along z
            c, v = scene.image.cells_per_voxel, scene.image.voxels_per_cell
            nz, ny, nx = (n // v * c for n in geo.image_shape)
            nz = 2 * nz if scene.image.mirror else nz
            buf_z = 2 * scene.domain.buffer_cells * c if scene.flow.driver == "pressure" else 0
            dx = scene.image.voxel_size_m * v / c
            shape = (nx, ny, nz + buf_z)
        else:  # pragma: no cover (packing has no lattice)
            raise AssertionError(kind)
    cells = 1
    for n in shape:
        cells = cells * n
    if cells > 1e300:  # (a Python int past float's range: as infinite, so that every test below holds)
        cells = math.inf
    if not math.isfinite(cells) or cells > INDEX_LIMIT:
        return LevelPlan(cpd, shape, dx, cells, {"fluid": math.inf}, buffer_cells_z=buf_z)
    return _level_bytes(scene, geo, cpd, cuda, shape, dx, cells, buf_z)


def _image_level_bytes(scene, geo, cpd, cuda, shape, dx, cells, buf_z) -> LevelPlan:
    """An image: fixed bounce-back voxels (flags, the link mask or the fluid-storage layout), no grains; a
    grey image also ε per cell (partially saturated cells)."""
    f = scene.fluid
    S = _STORE[f.precision]
    C = 8 if f.precision == "fp64" else 4
    nx, ny, nz = shape
    storage = f.storage if f.storage != "auto" else ("fluid" if cuda else "lattice")
    fluid_cells = cells * geo.image_porosity if geo.image_porosity is not None else cells
    columns = max(fluid_cells, 1.0) if storage == "fluid" else cells
    parts = {"fluid": 2.0 * Q * columns * S + 2.0 * cells * 4 * C}
    if storage == "fluid":
        parts["lattice"] = cells + 4.0 * fluid_cells + 8.0 * math.ceil(nx / 32) * ny * nz
    else:
        parts["lattice"] = cells + 4.0 * cells
    # host: the image (bool + its segmentation), the solid flags, Simulation.solid_fraction (float32)
    host = 2.0 * cells + 4.0 * cells + (4.0 * fluid_cells + cells / 8.0 if storage == "fluid" else 0.0)
    if scene.image.grey:  # ε per cell on the device (and gathered per column), the grey image's fraction
        parts["PSM"] = 4.0 * cells + (4.0 * columns if storage == "fluid" else 0.0)
        host += 8.0 * cells
    return LevelPlan(cpd, shape, dx, cells, {k: int(v) for k, v in parts.items()}, host=int(host),
                     build=int(state_build_bytes(cells, S, fluid_cells, storage == "fluid")), fluid_cells=fluid_cells,
                     buffer_cells_z=buf_z)


def _level_bytes(scene, geo, cpd, cuda, shape, dx, cells, buf_z) -> LevelPlan:
    if scene.kind == "image":
        return _image_level_bytes(scene, geo, cpd, cuda, shape, dx, cells, buf_z)
    c = _config(scene, cuda)
    f = scene.fluid
    S = _STORE[f.precision]
    C = 8 if f.precision == "fp64" else 4
    nx, ny, nz = shape
    n = geo.n_grains if c["grains"] else 0
    if scene.kind in ("sphere_array", "settling_sphere"):
        n = 1
        a = scene.particles.radius_m
        vol, surf, r_max = 4.0 / 3.0 * math.pi * a**3, 4.0 * math.pi * a**2, a
    else:
        vol, surf, r_max = geo.solid_volume, geo.surface, geo.r_max
    solid_frac = min(1.0, vol / (cells * dx**3)) if n else 0.0
    if n and not c["sharp"] and surf > 0:
        # partially saturated cells: only the cells wholly inside a grain are solid nodes, those whose centre
        # lies deeper than half a cell diagonal (√3/2 Δx): the grains shrunk by it (Sauter radius 3V/S)
        r32 = 3.0 * vol / surf
        solid_frac *= max(0.0, 1.0 - 0.5 * math.sqrt(3.0) * dx / r32) ** 3
    fluid_cells = cells * (1.0 - solid_frac)
    links = LINKS_PER_AREA * surf / dx**2 if c["sharp"] else 0.0
    fluid_storage = c["storage"] == "fluid"
    columns = max(fluid_cells, 1.0) if fluid_storage else cells
    parts = {"fluid": 2.0 * Q * columns * S + 2.0 * cells * 4 * C}
    host = 0.0
    lat = 0.0
    mask = n > 0 and not c["moving_solids"] and c["frozen"]  # fixed solid flags: FluidSolver's link mask
    if (n and c["frozen"]) or c["moving_solids"]:
        lat += cells  # flags (uint8)
        host += cells  # FluidModel.solid (bool)
    if mask:
        if fluid_storage:
            lat += 4.0 * fluid_cells + 8.0 * math.ceil(nx / 32) * ny * nz  # FluidLayout.cells, row_words
            host += 4.0 * fluid_cells + cells / 8.0
        else:
            lat += 4.0 * cells  # FluidSolver._link_mask
    parts["lattice"] = lat
    if c["interpolation"] != "none":
        from .solid_links import link_table_bytes  # (link_coef and link_src a link)

        parts["links"] = 4.0 * columns + link_table_bytes(c["interpolation"]) * links  # + link_base
    if c["sharp"]:
        host += 5.0 * cells + 20.0 * links  # SolidLinks: solid, link_mask; link_cell, link_dir, q_wall
    if n:
        r_lu = r_max / dx
        span = 2.0 * (r_lu + c.get("margin", 0.0)) + 2.0
        capacity = int(min(n * span * span * span * 0.75 + 64, cells))
        # per listed cell: the slots' grain and ε, their exchange, the cell and the entry fill; the split step's
        # two lists of the entries (placeholders, the others), 4 B each
        psm = cells * (8 + (4 if c["psm_fixed"] else 0)) + capacity * (8 * PSM_SLOTS + 12 * PSM_SLOTS + 8 + 8)
        psm += n * (64 + 40)  # lattice kinematics, radius, force, torque; Simulation's SI grain arrays
        if fluid_storage and not c["sharp"]:
            psm += 4.0 * columns  # the ε gathered per column
        host += 4.0 * cells  # Simulation.solid_fraction
        parts["PSM"] = psm
    if c["moving"]:
        box = (nx * dx, ny * dx, nz * dx)
        qr = 2.0 * r_max + 0.2 * (geo.r_min if scene.kind in ("permeability", "fluidization") else r_max)
        walls = 6 if scene.kind == "settling_sphere" else 2
        parts["DEM"] = _dem_bytes(n, walls, _grid_dims(box, qr)) + n * (24 + 12 + 4)  # + virtual mass, voxelised
    build = state_build_bytes(cells, S, fluid_cells, fluid_storage)
    if c["sharp"]:
        build = max(build, LINKS_BUILD_BYTES * cells, LINK_TABLE_BUILD[0] * cells + LINK_TABLE_BUILD[1] * links)
    return LevelPlan(cpd, shape, dx, cells, {k: int(v) for k, v in parts.items()}, host=int(host), build=int(build),
                     fluid_cells=fluid_cells, links=links, buffer_cells_z=buf_z)


def _packing_bytes(scene, count=None) -> int:
    """Bytes of pack()'s deposition of the scene's generated grains (before any lattice exists)."""
    p = scene.particles
    n = int(p.count if count is None else count)
    L, h, _, _ = _generated_box(scene, n)
    d_max = p.size_max_m
    pitch = 1.05 * d_max
    per_layer = max(1, int(L // pitch)) ** 2
    h0 = math.ceil(n / per_layer) * pitch + 2.0 * d_max
    qr = d_max + 0.1 * p.size_min_m
    walls = 1 if scene.domain.lateral == "periodic" else 5
    numpy_side = n * (24 + 24 + 8 + 3 * 24)  # diameters, x0, v0, measured positions
    return int(_dem_bytes(n, walls, _grid_dims((L, L, h0), qr), states=PACKING_STATES) + numpy_side)


# ----------------------------------------------------------------------------- the plan
@dataclass
class MemoryPlan:
    """Memory of a scene's run, planned before anything is allocated (:func:`plan_memory`)."""

    scene: object
    device: str
    cuda: bool
    levels: list
    packing_bytes: int
    geometry: Geometry | None
    limit_bytes: float | None
    limit_text: str
    host_limit_bytes: float | None
    estimated: bool  # the packing box is an estimate (the packing is generated later)
    notes: list = field(default_factory=list)
    packing: object = field(default=None, repr=False)  # the Packing planned on (re-planning a variant)
    device_total: float | None = None  # the device's memory (bytes), None if unknown
    ranks: int = 1  # MPI ranks: the levels are one rank's largest block

    # --- totals ---------------------------------------------------------------------
    @property
    def peak_level(self) -> LevelPlan | None:
        return max(self.levels, key=lambda lv: lv.peak(not self.cuda)) if self.levels else None

    @property
    def peak_bytes(self) -> float:
        """Most bytes on the device at once: the packing stage or the largest lattice."""
        lv = self.peak_level
        run = lv.peak(not self.cuda) if lv else 0.0
        return max(run, float(self.packing_bytes))

    @property
    def host_peak_bytes(self) -> float:
        """CUDA: host bytes at once (the lattice's numpy arrays and what building it needs)."""
        lv = self.peak_level
        return float(lv.host + lv.build) if lv else 0.0

    # --- text -----------------------------------------------------------------------
    def summary(self) -> str:
        """One line for the run log."""
        lv = self.peak_level
        parts = []
        if lv is not None:
            parts = [f"{k} {_size(v)}" for k, v in lv.parts.items() if v]
            if lv.host + lv.build:
                parts.append(f"host arrays {_size(lv.host)}, building +{_size(lv.build)}")
        if self.packing_bytes:
            parts.append(f"packing stage {_size(self.packing_bytes)}")
        if lv is not None:
            shape = f"lattice {' x '.join(_cells_text(n) for n in lv.shape)} = {_cells_text(lv.cells)} cells"
            if len(self.levels) > 1:
                shape += f" at the finest level ({lv.cells_per_diameter} cells/d)"
        else:
            shape = "no lattice"
        limit = f" of {_size(self.limit_bytes)} allowed" if self.limit_bytes else ""
        est = " (packing box estimated)" if self.estimated and lv is not None else ""
        where = " at its peak" if not self.cuda else ""
        host = f"; host {_size(self.host_peak_bytes)} at its peak" if self.cuda and lv is not None else ""
        return (f"memory plan: {shape}, ~{_size(self.peak_bytes)}{where} on {self.device} "
                f"({'; '.join(parts)}){limit}{host}{est}")

    def report(self) -> str:
        """The plan as lines (``lbmdem run --plan``)."""
        sc = self.scene
        lines = [f"plan of scene {sc.name} ({sc.kind}) on {self.device}"]
        if self.ranks > 1:
            lines[0] += (f", per rank of {self.ranks} MPI ranks (the lattice split in z-slabs: the largest block and its "
                         f"two halo layers; the grains and the packing stage whole on every rank)")
        g = self.geometry
        if g is not None and g.n_grains and sc.kind in ("permeability", "fluidization", "packing"):
            where = {"generate": "generated (box estimated from the grading and porosity)",
                     "file": f"from {g.file}", "packing": "given"}[g.source]
            lines.append(f"  grains: {g.n_grains:,} {where}; d50 = {g.d_ref * 1e3:.4g} mm, box "
                         f"{g.lateral[0] * 1e3:.4g} x {g.lateral[1] * 1e3:.4g} mm, bed {g.z_extent * 1e3:.4g} mm tall")
        if self.packing_bytes:
            lines.append(f"  packing stage (DEM deposition): ~{_size(self.packing_bytes)}")
        rp = sc.run
        for lv in self.levels:
            parts = ", ".join(f"{k} {_size(v)}" for k, v in lv.parts.items() if v)
            host = f"; host arrays {_size(lv.host)}, building +{_size(lv.build)}" if lv.host + lv.build else ""
            name = f"level {lv.cells_per_diameter} cells/d"
            if sc.kind == "image":
                c, v = sc.image.cells_per_voxel, sc.image.voxels_per_cell
                name = ("image (one cell a voxel)" if c == v == 1 else f"image ({c}³ cells a voxel)" if c > 1
                        else f"image (a cell {v}³ voxels)")
            lines.append(f"  {name}: lattice "
                         f"{' x '.join(_cells_text(n) for n in lv.shape)} = {_cells_text(lv.cells)} cells "
                         f"(Δx = {lv.dx * 1e6:.4g} µm, Δt = {self._dt(lv):.3g} s), ~{_size(lv.peak(not self.cuda))} "
                         f"({parts}{host})")
            if math.isfinite(lv.cells) and lv.links:
                lines.append(f"    ~{lv.links:,.0f} cut links, ~{lv.fluid_cells:,.0f} fluid cells")
        if self.levels:
            n_grad = len(sc.flow.gradients) if sc.kind == "fluidization" else 1
            each = f" per gradient step ({n_grad} steps)" if n_grad > 1 else ""
            per = " per level" if len(self.levels) > 1 else ""
            t = rp.max_steps * self._dt(self.levels[-1]) * n_grad
            lines.append(f"  steps: at most {rp.max_steps:,} fluid steps{each}{per} (at least {rp.min_steps:,}; "
                         f"checks every {rp.check_interval}): up to {t:.3g} s of flow at the finest level")
        lines.append(f"  peak: ~{_size(self.peak_bytes)} of {_size(self.limit_bytes) if self.limit_bytes else '?'} "
                     f"allowed ({self.limit_text})")
        if self.cuda and self.levels:
            lines.append(f"  host: ~{_size(self.host_peak_bytes)} at its peak (of "
                         f"{_size(self.host_limit_bytes) if self.host_limit_bytes else '?'})")
        for note in self.notes:
            lines.append(f"  note: {note}")
        return "\n".join(lines)

    def _dt(self, lv):
        f = self.scene.fluid
        return (f.tau - 0.5) / 3.0 * lv.dx**2 / f.kinematic_viscosity_m2_s

    # --- refusal --------------------------------------------------------------------
    def check(self):
        """Raise SceneError for a lattice beyond the int32 index or a plan beyond the memory limit."""
        for lv in self.levels:
            if not math.isfinite(lv.cells) or lv.cells > INDEX_LIMIT:
                raise SceneError(
                    f"the lattice {' x '.join(_cells_text(n) for n in lv.shape)} = {_cells_text(lv.cells)} cells at "
                    f"domain.cells_per_diameter = {lv.cells_per_diameter} exceeds the {INDEX_LIMIT:,} cells "
                    f"(2**31 - 1) that the kernels' int32 cell index addresses; {self._drivers(lv)}")
        need = self.peak_bytes
        if self.limit_bytes is not None and need > self.limit_bytes:
            stage = "its packing stage" if self.packing_bytes >= 0.999 * need else "the run"
            raise SceneError(
                f"memory plan: {stage} needs ~{_gib(need)} GiB on {self.device}, above the limit of "
                f"{_gib(self.limit_bytes)} GiB ({self.limit_text}); {self._drivers(self.peak_level)}")
        if self.cuda and self.host_limit_bytes is not None and self.host_peak_bytes > self.host_limit_bytes:
            raise SceneError(
                f"memory plan: building the lattice needs ~{_gib(self.host_peak_bytes)} GiB of host memory, above "
                f"{_gib(self.host_limit_bytes)} GiB ({DEVICE_FRACTION:.0%} of the host's RAM); "
                f"{self._drivers(self.peak_level)}")

    def _fits(self, scene, cpd):
        """Whether ``scene`` (a variant of this plan's) fits the index and the limit at ``cpd`` cells/d."""
        try:
            p = plan_memory(scene, packing=self.packing, device_info=(self.device_total, self.device, self.cuda),
                            levels=[] if scene.kind == "packing" else [cpd])
        except SceneError:
            return False
        if any((not math.isfinite(x.cells)) or x.cells > INDEX_LIMIT for x in p.levels):
            return False
        if self.cuda and self.host_limit_bytes is not None and p.host_peak_bytes > self.host_limit_bytes:
            return False
        return self.limit_bytes is None or p.peak_bytes <= self.limit_bytes

    def _largest(self, ok, lo, hi, rel=0.0):
        """Largest integer v in [lo, hi] with ok(v) (ok is monotone: true below some value), or None."""
        if hi < lo or not ok(lo):
            return None
        if ok(hi):
            return hi
        while hi - lo > max(1, int(lo * rel)):
            m = (lo + hi) // 2
            if ok(m):
                lo = m
            else:
                hi = m
        return lo

    def _variant(self, key, value):
        try:
            return self.scene.with_overrides({key: value})
        except SceneError:
            return None

    def _drivers(self, lv) -> str:
        """Which scene keys make the plan this large, the one to change first leading, with what would fit."""
        sc = self.scene
        g = self.geometry
        kind = sc.kind
        cpd = lv.cells_per_diameter if lv is not None else sc.domain.cells_per_diameter
        out = []
        unfit = set()  # suggestions with no value in their allowed range that would fit
        cpd_text = None
        if kind == "image":
            buf_text = self._buffer_text(lv, set())
            crop = (f"crop the image (image.file, {' x '.join(str(n) for n in g.image_shape)} voxels with the flow "
                    f"along z: one lattice cell a voxel, domain.cells_per_diameter does not apply)")
            return "; or ".join([t for t in (buf_text, crop) if t])
        if kind != "packing":
            fit = self._largest(lambda v: self._fits(sc, v), 4, cpd - 1)
            cpd_text = (f"lower domain.cells_per_diameter = {cpd} (the lattice's cells grow as its cube; allowed 4..64"
                        + (f", at most {fit} fits here)" if fit else ", and even 4 does not fit here)"))
            if not fit:
                unfit.add(cpd_text)
        dem = lv.parts.get("DEM", 0) if lv is not None else 0
        run_bytes = lv.peak(not self.cuda) if lv is not None and math.isfinite(lv.cells) else math.inf
        packing_first = self.packing_bytes >= self.peak_bytes
        grains_first = packing_first or bool(dem and dem >= 0.5 * run_bytes)
        if kind == "packing" or (g is not None and g.source == "generate" and kind != "sphere_array"
                                 and kind in ("permeability", "fluidization")):
            n = sc.particles.count

            def ok(m):
                v = self._variant("particles.count", int(m))
                return v is not None and self._fits(v, cpd)

            n_fit = self._largest(ok, 1, n - 1, rel=0.01)
            count_text = (f"lower particles.count = {n:,} (grains; allowed ≥ 1"
                          + (f", at most ~{n_fit:,} fit" + (f" at {cpd} cells/d" if kind != "packing" else "") + ")"
                             if n_fit else ")"))
            if packing_first:
                count_text += " — the packing's DEM deposition is what does not fit"
            if not n_fit:
                unfit.add(count_text)
            if kind == "packing":
                return count_text
            buf_text = self._buffer_text(lv, unfit)
            if grains_first:
                out += [count_text, cpd_text]
            elif buf_text:
                out += [buf_text, cpd_text, count_text]
            elif cpd > DEFAULT_CELLS_PER_DIAMETER:
                out += [cpd_text, count_text]
            else:
                out += [count_text, cpd_text]
        elif kind in ("permeability", "fluidization") and g is not None:
            what = f"the packing file '{g.file}'" if g.source == "file" else "the packing"
            box = (f"the box of {what} ({g.n_grains:,} grains of d50 = {g.d_ref:.4g} m in {g.lateral[0]:.4g} x "
                   f"{g.lateral[1]:.4g} m, the bed {g.z_extent:.4g} m tall) sets the lattice, at Δx = d50 / "
                   f"domain.cells_per_diameter = {lv.dx:.4g} m")
            if g.stray:
                box += f"; its {g.stray}: remove that grain (particles.file)"
            elif grains_first:
                box += f": its {g.n_grains:,} grains' DEM is what does not fit, use fewer grains (particles.file)"
            else:
                box += ": store a smaller bed (particles.file)"
            buf_text = self._buffer_text(lv, unfit)
            wide = max(g.lateral) > 200 * g.d_ref or g.z_extent > 400 * g.d_ref
            if buf_text and not g.stray:
                out += [buf_text, cpd_text, box]
            elif g.stray or grains_first or wide or cpd <= DEFAULT_CELLS_PER_DIAMETER:
                out += [box, cpd_text]
            else:
                out += [cpd_text, box]
        elif kind == "sphere_array":
            phi = sc.particles.solid_fraction
            sf = (f"raise particles.solid_fraction = {phi:g} (the periodic cube's side is 2a (π/(6φ))^(1/3) = "
                  f"{(math.pi / (6 * phi)) ** (1 / 3):.3g} sphere diameters; allowed in (0, 0.5236])")
            out += [sf, cpd_text] if phi < 0.01 else [cpd_text, sf]
        elif kind in ("poiseuille", "settling_sphere"):
            size = sc.domain.size_m
            ref = sc.reference_diameter_m
            what = "duct width" if kind == "poiseuille" else "sphere diameter (2 particles.radius_m)"
            st = (f"shrink domain.size_m = {list(size)} m (its longest side is {max(size) / ref:.3g} times the {what})")
            out += [st, cpd_text] if max(size) > 100 * ref else [cpd_text, st]
        # the first is what to change; the others only where a value of theirs would fit
        keep = out[:1] + [t for t in out[1:] if t not in unfit]
        return "; or ".join(keep) if keep else cpd_text

    def _buffer_text(self, lv, unfit):
        """The buffer's share of the lattice along the flow axis, when it is most of it."""
        if lv is None or not lv.buffer_cells_z or not math.isfinite(lv.shape[2]):
            return None
        nz = lv.shape[2]
        if lv.buffer_cells_z < 0.5 * nz:
            return None
        buf = self.scene.domain.buffer_cells
        cpd = lv.cells_per_diameter

        def ok(b):
            v = self._variant("domain.buffer_cells", int(b))
            return v is not None and self._fits(v, cpd)

        fit = self._largest(ok, 0, buf - 1)
        text = (f"lower domain.buffer_cells = {buf:,} (fluid cells before and after the bed: they make "
                f"{lv.buffer_cells_z:,} of the lattice's {_cells_text(nz)} cells along the flow axis, the bed "
                f"{nz - lv.buffer_cells_z:,}; allowed ≥ 0"
                + (f", at most {fit:,} fits here)" if fit is not None else ")"))
        if fit is None:
            unfit.add(text)
        return text


def _rank_level(lv: LevelPlan, ranks: int, n_grains: int, precision: str, sharp: bool) -> LevelPlan:
    """The largest block of a level split over ``ranks`` MPI ranks in z-slabs (warp_lbmdem.distributed): the
    lattice-proportional parts of the whole lattice's plan for its layers and two halo layers, the grains'
    arrays whole on every rank, the halo buffers (five populations of a layer each way, both faces)."""
    nx, ny, nz = lv.shape
    block = -(-int(nz) // ranks) + 2
    f = min(1.0, block / float(nz))
    # the lattice's parts for the block; partially saturated cells (moving grains, PSM) and the DEM kept whole:
    # every rank voxelises and steps every grain (an upper bound for the cell-proportional part of PSM)
    # (frozen grains with sharp nodes build no partially saturated cells on several ranks)
    parts = {k: (v if k in ("PSM", "DEM") else v * f) for k, v in lv.parts.items() if not (sharp and k == "PSM")}
    item = {"fp16": 2, "fp32": 4, "fp64": 8}[precision]
    parts["halo"] = 2 * 2 * 5 * nx * ny * item
    if n_grains:
        parts["grains"] = n_grains * 104
    return LevelPlan(lv.cells_per_diameter, (nx, ny, block), lv.dx, lv.cells * f, {k: int(v) for k, v in parts.items()},
                     host=int(lv.host * f), build=int(lv.build * f), fluid_cells=lv.fluid_cells * f,
                     links=lv.links * f, buffer_cells_z=lv.buffer_cells_z)


def check_box(shape, precision="fp32", device=None, what="bench lbm --size", ranks=1):
    """An empty periodic box of ``shape`` (nx, ny, nz) cells as `lbmdem bench lbm` builds it (two lattice
    states and the flags on the device, the start's velocity field and one state's stored populations on
    the host), checked against the int32 cell index and 90 % of the device's memory (and of the host's on
    CUDA) before anything is allocated; SceneError naming ``what`` otherwise. Returns the bytes planned."""
    cells = math.prod(int(n) for n in shape)
    if cells > INDEX_LIMIT:
        raise SceneError(f"{what}: the box {' x '.join(str(int(n)) for n in shape)} = {cells:,} cells exceeds the "
                         f"{INDEX_LIMIT:,} cells (2**31 - 1) that the kernels' int32 cell index addresses; use at "
                         f"most {int(INDEX_LIMIT ** (1 / 3))} cells a side")
    S = _STORE[precision]
    C = 8 if precision == "fp64" else 4
    dev_b = cells / max(int(ranks), 1) * (2 * (Q * S + 4 * C) + 1)
    host_b = cells / max(int(ranks), 1) * (24 + Q * S) + STATE_BUILD_CHUNK
    short = _short_of_memory(dev_b, host_b, device)
    if short is not None:
        need, have, where = short
        side = int(round(shape[0] * (DEVICE_FRACTION * have / need) ** (1 / 3)))
        raise SceneError(f"{what}: the box {' x '.join(str(int(n)) for n in shape)} = {cells:,} cells needs "
                         f"~{_gib(need)} GiB on {where}, above {DEVICE_FRACTION:.0%} of its {_gib(have)} GiB; "
                         f"about {side} cells a side fit")
    return dev_b + host_b


def _short_of_memory(dev_b, host_b, device):
    """(bytes needed, bytes there, where) of the first memory that ``dev_b`` device bytes and ``host_b`` host
    bytes overfill (beyond DEVICE_FRACTION; on the CPU both are the host's), or None when both fit."""
    total, alias, cuda = device_memory(device)
    checks = [(dev_b + (0 if cuda else host_b), total, alias)]
    if cuda:
        checks.append((host_b, host_memory(), "the host"))
    for need, have, where in checks:
        if have and need > DEVICE_FRACTION * have:
            return need, have, where
    return None


def check_dem(n, device=None, what="bench dem --particles"):
    """A DEM bed of ``n`` grains as `lbmdem bench dem` builds it (one model and state on the device, the
    host arrays it is built from), checked against 90 % of the device's memory (and of the host's on
    CUDA) before anything is allocated; SceneError naming ``what`` otherwise. Returns the bytes planned."""
    n = int(n)
    dev_b = _dem_bytes(n, 0, (128, 128, 128))
    host_b = n * (3 * 8 * 4 + 8)  # positions, velocities and their float64 build copies, radii
    short = _short_of_memory(dev_b, host_b, device)
    if short is not None:
        need, have, where = short
        raise SceneError(f"{what}: {n:,} grains need ~{_gib(need)} GiB on {where}, above {DEVICE_FRACTION:.0%} "
                         f"of its {_gib(have)} GiB; about {int(n * DEVICE_FRACTION * have / need):,} grains fit")
    return dev_b + host_b


def _limit(scene, total, alias, cuda):
    """(bytes or None, text): the memory a run may plan to use, and where the figure comes from."""
    user = scene.run.memory_limit_gb
    if user is not None:
        return user * GiB, f"run.memory_limit_gb = {user:g}"
    if total:
        return DEVICE_FRACTION * total, (f"{DEVICE_FRACTION:.0%} of {alias}'s {_gib(total)} GiB"
                                         f"{'' if cuda else ' of physical memory'}; set run.memory_limit_gb to "
                                         f"change it")
    return None, "device memory unknown; set run.memory_limit_gb for a limit"


def _check_image_read(scene, total, alias, cuda):
    """The image file's voxels (from its header: nothing read) and their segmentation must fit the host's
    share of the limit before the file is read: an image of more voxels than memory is refused here
    rather than by a MemoryError half-way through reading it."""
    from .image import image_file_header

    shape, dtype = image_file_header(scene.image)
    voxels = math.prod(int(n) for n in shape)
    item = dtype.itemsize if dtype is not None else 1
    need = voxels * (item + 1 + (8 if scene.image.grey else 0))  # the array, the solid mask (a grey image: ε)
    host = host_memory() if cuda else None
    limit, text = _limit(scene, None if cuda else total, alias, False)
    if cuda:
        limit, text = ((DEVICE_FRACTION * host, f"{DEVICE_FRACTION:.0%} of the host's RAM") if host else
                       (None, ""))
    if limit is not None and need > limit:
        raise SceneError(f"memory plan: reading image.file '{scene.image.file}' ({' x '.join(str(n) for n in shape)} "
                         f"= {voxels:,} voxels{f' of {dtype}' if dtype is not None else ''}) needs ~{_gib(need)} GiB, "
                         f"above the limit of {_gib(limit)} GiB ({text}); crop the image")


def plan_memory(scene, packing=None, device=None, levels=None, device_info=None, image_shape=None,
                image_porosity=None, ranks=1) -> MemoryPlan:
    """Plan a scene's memory before anything is allocated.

    packing : the Packing the run will use (its box and grains), or None: a packing file named by the
        scene is read (numpy only); a generated packing's box is estimated from the grading, the
        porosity and particles.count as :func:`warp_lbmdem.deposition.pack` will make it.
    device : the Warp device (name or Device) whose memory bounds the run.
    levels : cells per diameter to plan (default: run.resolutions, else domain.cells_per_diameter).
    device_info : (total bytes or None, alias, is_cuda) instead of asking Warp (tests, re-planning).
    image_shape : scene.kind = "image": the sample's (nz, ny, nx) turned so that the flow runs along z
        (default: read from image.file, turned by domain.flow_axis); image_porosity its pore fraction.
    ranks : MPI ranks the lattice is split over (z-slabs): the plan is one rank's, its largest block (each
        rank holds the packing stage and the grains whole).
    """
    kind = scene.kind
    total, alias, cuda = device_info if device_info is not None else device_memory(device)
    if levels is None:
        levels = list(scene.run.resolutions) if scene.run.resolutions else [scene.domain.cells_per_diameter]
    geo = None
    estimated = False
    p = scene.particles
    if kind in ("permeability", "fluidization"):
        if packing is None and p.source == "file":
            from .packing import Packing

            packing = Packing.load(p.file)
        estimated = packing is None
        geo = _bed_geometry(scene, packing)
    elif kind in ("sphere_array", "settling_sphere"):
        geo = Geometry(d_ref=2.0 * p.radius_m, length_key="the sphere diameter 2·particles.radius_m", n_grains=1,
                       r_max=p.radius_m, r_min=p.radius_m)
    elif kind == "poiseuille":
        geo = Geometry(d_ref=scene.reference_diameter_m, length_key="domain.size_m (the duct's narrowest width)")
    elif kind == "packing":
        geo = _bed_geometry(scene, None)
        levels = []
    elif kind == "image":
        levels = levels[:1]  # one lattice: the image's, or a ladder's finest (image.cells_per_voxel)
        if scene.run.resolutions:
            scene = scene.with_overrides({"image.cells_per_voxel": max(scene.run.resolutions),
                                          "run.resolutions": None})
        if scene.image.voxel_size_m is None:
            raise SceneError("image.voxel_size_m is required when scene.kind = 'image'")
        if image_shape is None:
            from .image import load_image, planned_orientation

            if scene.image.file is not None:
                _check_image_read(scene, total, alias, cuda)
            img = load_image(scene.image)  # (numpy) the voxels: the shape and the pore fraction
            image_shape = planned_orientation(img.solid.shape, scene)
            image_porosity = img.porosity
        n_s = int(image_shape[0]) // scene.image.voxels_per_cell  # (in cells of the unrefined lattice)
        buf = scene.domain.buffer_cells if scene.flow.driver == "pressure" else 0
        fluid = None if image_porosity is None else (image_porosity * n_s + 2 * buf) / (n_s + 2 * buf)
        geo = Geometry(d_ref=scene.reference_diameter_m, length_key="image.voxel_size_m",
                       image_shape=tuple(int(n) for n in image_shape), image_porosity=fluid)
    packing_bytes = 0
    if kind in ("permeability", "fluidization", "packing") and p.source == "generate" and packing is None:
        packing_bytes = _packing_bytes(scene)
    if isinstance(ranks, bool) or not isinstance(ranks, int) or ranks < 1:
        raise SceneError(f"--ranks must be a whole number of MPI ranks ≥ 1, got {ranks!r}")
    plans = [_level(scene, geo, int(c), cuda) for c in levels]
    for lv in plans if ranks > 1 else ():
        nz = lv.shape[2]
        if math.isfinite(nz) and ranks > int(nz) // 2:
            raise SceneError(f"--ranks {ranks}: the lattice's {int(nz)} z-layers at {lv.cells_per_diameter} cells/d "
                             f"split into blocks of fewer than 2 layers (a block needs 2: its two faces exchange with "
                             f"the neighbours); use at most {max(int(nz) // 2, 1)} ranks")
    if ranks > 1:
        n_g = geo.n_grains if geo is not None else 0
        sharp = kind in ("permeability", "fluidization", "sphere_array", "settling_sphere") and \
            _config(scene, cuda)["sharp"]
        plans = [_rank_level(lv, int(ranks), n_g, scene.fluid.precision, sharp) for lv in plans]
    limit, text = _limit(scene, total, alias, cuda)
    host_total = host_memory() if cuda else None
    plan = MemoryPlan(scene=scene, device=alias, cuda=cuda, levels=plans, packing_bytes=packing_bytes, geometry=geo,
                      limit_bytes=limit, limit_text=text,
                      host_limit_bytes=DEVICE_FRACTION * host_total if host_total else None, estimated=estimated,
                      packing=packing, device_total=total, ranks=int(ranks))
    if geo is not None and geo.stray:
        plan.notes.append(f"the packing's {geo.stray}")
    for lv in plans:
        if math.isfinite(lv.cells) and geo is not None and geo.solid_volume and kind in ("permeability",
                                                                                          "fluidization"):
            frac = geo.solid_volume / (lv.cells * lv.dx**3)
            if frac < 0.02:
                plan.notes.append(f"the grains fill only {100 * frac:.2g} % of the {lv.cells_per_diameter} cells/d "
                                  f"lattice's volume (a packed bed ~60 %): a stray grain or an oversized box?")
                break
    return plan
