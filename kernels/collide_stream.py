"""The fused D3Q19 step: pull-stream, boundaries, collision (BGK/TRT), Guo forcing and
partially saturated cells (Noble & Torczynski), in one kernel that reads each population
once and writes it once.

Storage holds the deviation from the rest equilibrium, ``g_q = f_q - w_q`` (as FluidX3D
publishes), in the storage dtype — times 2^12 for fp16 (:func:`storage_scale`) —; arithmetic
runs in the compute dtype (fp64 for fp64 storage, fp32 otherwise).  Layout is structure of arrays ``f[q, cell]`` with
``cell = (z * ny + y) * nx + x``; the launch is one-dimensional, thread t taking cell
``cell0 + t`` (neighbouring threads touch neighbouring x: coalesced on a GPU; ``cell0``
offsets a slab so that the CPU can launch slabs from a thread pool) or, with ``compact``, the
t-th cell of a list of the fluid cells.  The kernel splits the cell index into (x, y, z) with
float reciprocals (:func:`div_small`): a 3-D launch would have Warp divide the thread index
by the launch dimensions with integer divisions, about a tenth of the fp16 kernel's
instructions, which bound it (docs/performance.md, "Optimisations tried").

A kernel is specialised at build time (``wp.static``) on a :class:`StepConfig`: the
branches a scene does not need (solid flags, pressure faces, forcing, PSM, macroscopic
output) are not compiled in, so the empty periodic box runs the minimal kernel.  Moving grains
split the step by cell (``StepConfig.moving_part``): a plain kernel with no grain code over the
lattice, and kernels over the compact list's placeholders and its other cells (the same
arithmetic per cell as the fused kernel, which stays selectable).

The kernel body is a sequence of named operators (``wp.func``, forced inline: still one fused
kernel), in the order :func:`make_step_kernel` lists and docs/kernel_operators.md describes:
pull and stream (``pull_stream``), boundaries (``zou_he_faces``, the cut links'
``interpolated_link``, ``moving_walls``), ``moments``, ``guo_velocity``, the collision
(``trt_collision`` / ``bgk_collision``, with Guo's ``guo_forcing_pair``), the PSM solid term
(``psm_term_at_rest`` / ``psm_term``) and ``store_populations``.

Boundaries
----------
* periodic axes wrap;
* a non-periodic axis that is not the flow axis ends in a half-way bounce-back wall;
* a solid flag (uint8 != 0) is a half-way bounce-back node; solid nodes are not updated;
* the two faces of ``bc_axis`` carry Zou-He (Hecht & Harting 2010) boundaries: the
  populations entering the domain are rebuilt from the known ones, a prescribed density
  (``pressure``) or a prescribed velocity (``velocity``, low face only), with the
  transverse momentum correction so that the tangential velocity is exactly the
  prescribed one (zero for a pressure face).
"""

from dataclasses import dataclass
from typing import Any
from functools import lru_cache

import numpy as np
import warp as wp

from .lattice import E, OPP, Q, W, vec19
from .voxelize import wrap_index, wrap_min_image

PSM_SLOTS = 4  # particles that may share one partially saturated cell

# odd multipliers that give each population its own dither from one 32-bit hash per cell: drawn
# at random (fixed), so no two are in a small-integer ratio (multiples of one constant would make
# the dithers of a cell correlate, e.g. 1/3 for factors 1 and 3, and triple the fp16 noise); as
# signed int32, which Warp's codegen takes without an overflowing literal
_DITHER_MULT = [int(m) - (1 << 32) if m >= (1 << 31) else int(m)
                for m in (np.random.default_rng(20261215).integers(0, 1 << 31, size=Q, dtype=np.int64) * 2 + 1)]
_DTYPES = {"fp16": wp.float16, "fp32": wp.float32, "fp64": wp.float64}

# fp16 storage holds 2^12 (f - w): the deviations of slow pores (|f - w| down to 1.5e-8) are
# normal fp16 numbers, not subnormals (below 6.1e-5 unscaled), and |f - w| may reach 16
FP16_SCALE_LOG2 = 12


def storage_scale(precision: str) -> float:
    """Stored value / (f - w) for a storage precision (host code reading or writing f uses it)."""
    return float(2.0**FP16_SCALE_LOG2) if precision == "fp16" else 1.0


# flags of cells covered by moving grains (StepConfig.moving_solid); 1 is a fixed bounce-back node
COVERED = 2  # a placeholder inside a grain (moving bounce-back node for its neighbours)
NEWLY_COVERED = 4  # covered since the last fluid step: the fluid content goes to the grain
NEWLY_UNCOVERED = 5  # uncovered since the last fluid step: the placeholder becomes fluid


@wp.func
def grain_velocity_at(pt: wp.vec3, p: int, pos: wp.array(dtype=wp.vec3), vel: wp.array(dtype=wp.vec3),
                      omega: wp.array(dtype=wp.vec3), nx: int, ny: int, nz: int, px: int, py: int,
                      pz: int) -> wp.vec3:
    """U_p + ω × r of grain p at the lattice point pt (minimum image on periodic axes)."""
    r = pt - pos[p]
    r = wp.vec3(wrap_min_image(r[0], nx, px), wrap_min_image(r[1], ny, py), wrap_min_image(r[2], nz, pz))
    return vel[p] + wp.cross(omega[p], r)


@wp.func
def claim_slot(psm_particle: wp.array2d(dtype=wp.int32), entry: int, p: int) -> int:
    """The slot of grain p in a cell's entry, taking a free one (ε stays 0) if it has none; -1 if full."""
    if p < 0:
        return -1
    free = int(-1)
    for k in range(psm_particle.shape[1]):
        q = psm_particle[entry, k]
        if q == p:
            return k
        if q < 0 and free < 0:
            free = k
    if free >= 0:
        psm_particle[entry, free] = p
    return free


@wp.func
def node_grain(psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32), node: int) -> int:
    """The grain that covers the bounce-back node ``node`` (its entry's slot 0); -1 if the node has
    no entry (a solid that is no grain)."""
    e = psm_index[node]
    if e < 0:
        return -1
    return psm_particle[e, 0]


@wp.func
def div_small(t: int, n: int, inv_n: float) -> int:
    """t // n for 0 <= t < 2^31, n > 0 and a quotient below 2^22, with inv_n = float32(1 / n): the
    float estimate is off by at most one (relative error ~2^-23), and one correction each way
    makes it exact — six instructions instead of an integer division by a runtime value."""
    q = int(float(t) * inv_n)
    r = t - q * n
    return q - wp.where(r < 0, 1, 0) + wp.where(r >= n, 1, 0)


@dataclass(frozen=True)
class StepConfig:
    """Everything the fused kernel is specialised on (hashable; one compiled kernel each)."""

    precision: str = "fp32"  # storage: fp16 | fp32 | fp64
    collision: str = "trt"  # bgk | trt
    periodic: tuple = (True, True, True)
    bc_axis: int = -1  # axis with Zou-He faces, -1 for none
    bc_low: str = "none"  # none | pressure | velocity
    bc_high: str = "none"  # none | pressure
    solid: bool = False  # read the solid flag field
    force: bool = False  # Guo body force
    psm: bool = False  # partially saturated cells
    # nt: B(eps, tau) of Noble & Torczynski; epsilon: B = eps; none: B = 0 (moving grains with a staircase
    # surface, particles.surface = "bounce_back": the listed cells are fluid or moving bounce-back nodes)
    psm_weighting: str = "nt"
    psm_omega: str = "particle"  # particle: f_-i^eq(rho, U_p); source: f_-i^eq(rho, u_f)
    macro: bool = False  # write rho and u of every cell
    moving_solid: bool = False  # flags 2/4/5 mark cells covered by moving grains (moving bounce-back nodes)
    # with moving_solid, which cells the kernel steps: "all" (one fused kernel over the lattice), or a
    # split: "plain" (the cells with no partially saturated entry, launched over the lattice and
    # returning at list cells; the PSM and moving-wall code compiled out) with either "grain" (every
    # entry of the compact list, thread t taking cell psm_cell[t], passed as ``active``) or the pair
    # "psm" (the entries that are not placeholders, from the list ``PsmCoupling.grain_cells``; the
    # placeholder code compiled out) and "covered" (the placeholders, flags 2 and 4, from
    # ``PsmCoupling.covered_cells``; only the placeholder code).  Every cell that needs grain code has
    # an entry: partially saturated cells, placeholders, newly uncovered cells (5), and every
    # neighbour of a placeholder (voxelize.update_covered_flags covers a cell only where its 18
    # neighbours have entries).  Per cell the arithmetic is the fused kernel's.
    moving_part: str = "all"
    fixed_grains: bool = False  # grains never move (U_p = 0, ε fixed): the PSM term needs no grain data
    exchange: bool = True  # write the momentum exchange per grain slot (hydrodynamic forces)
    mask: bool = False  # read a per-cell bit mask of bounce-back links instead of 18 neighbour flags
    compact: bool = False  # with mask (no macro): launch over a list of the fluid cells, not the lattice
    fp16_rounding: str = "stochastic"  # stochastic | nearest (biased: slow modes stagnate; a speed probe)
    max_registers: int = 0  # a probe: cap the registers per thread on CUDA (0: the compiler's choice)
    flat_index: bool = False  # 19 × cells < 2^31: address populations by one 32-bit index into f's flat view
    # with mask: a population that heads into a solid node is also stored in that node's slot of the
    # opposite direction, which is where the next step's pull reads the bounce-back from (cells
    # inside grains are never updated); the pull's addresses then do not wait on the mask
    bounce_slots: bool = False
    # with mask: f holds the fluid cells only, column r the r-th fluid cell in lattice order
    # (FluidLayout); thread r takes column r, and a pulled node's column comes from the per-row
    # fluid bitmask and word prefix counts (rank = prefix + popc), which also say that it is solid
    fluid_storage: bool = False
    # with mask: interpolated bounce-back on the cut links of grains at rest (Bouzidi, Firdaouss &
    # Lallemand 2001): "linear" (two populations a link) or "quadratic" (three); "none" is the
    # half-way bounce-back.  Each cut link (a fluid cell's pull from a solid node, in ascending q)
    # has its coefficients and sources in a compact list (warp_lbmdem.solid_links)
    interpolation: str = "none"
    # fp16 dither of a block of a lattice split over MPI ranks: the cell hash takes the global cell
    # index (the local one + seed[2], the block's first cell), so the rounding is one rank's
    global_hash: bool = False

    @property
    def storage_dtype(self):
        return _DTYPES[self.precision]

    @property
    def compute_dtype(self):
        return wp.float64 if self.precision == "fp64" else wp.float32


# e_q + 1 of every direction in 2-bit fields, one word per axis (a direction picked at run time)
E_BITS = [sum((E[q][a] + 1) << (2 * q) for q in range(Q)) for a in range(3)]
# a fluid-storage row word (lbm.FluidLayout): 32 fluid bits, the count of fluid cells before them above
ROW_PREFIX_SHIFT = 32


@lru_cache(maxsize=None)
def make_step_kernel(cfg: StepConfig):
    """The fused step kernel of a configuration: one kernel, one read and one write of each
    population, composed of named operators (``wp.func``, forced inline), in the order it applies
    them (docs/kernel_operators.md):

    ``locate`` → ``solid_cell`` → [``moving_placeholder``] → ``neighbours`` →
    ``pull_stream`` (``pulled_node``, ``domain_edge``, ``pulled_index``, ``fluid_column``) or
    ``pull_stream_moving`` + ``moving_walls`` → [cut links: ``interpolated_link``] →
    [``zou_he_faces`` (``zou_he``)] → ``psm_weights`` (``psm_weight``) → ``moments`` →
    ``fluid_force`` → ``guo_velocity`` → [``write_macroscopic``] → ``relaxation_rates`` →
    ``trt_collision`` | ``bgk_collision`` (``equilibrium_parts``; [``guo_forcing_rest``,
    ``guo_forcing_pair``]) → [``psm_term_at_rest`` | ``psm_term`` (``feq_pair``, ``equilibrium``)] →
    ``store_populations`` (``stochastic_round``, the bounce slots).

    Everything the configuration does not need is left out at build time (``wp.static`` on the
    constants below, or an operator chosen here, as the collision is); a new boundary is one more
    operator on the pulled populations ``g`` between the pull and the moments, as ``zou_he_faces``
    is.  The operators are forced inline, and nvcc makes the same code of them as of the one body
    they replace (tools/kernel_sass.py; docs/kernel_operators.md): mind the order of statements
    around ``and`` / ``or`` (Warp branches on them) and of integer index sums, which steer it."""
    S = cfg.storage_dtype
    C = cfg.compute_dtype
    V19 = vec19(C)
    V3 = wp.types.vector(length=3, dtype=C)
    V4 = wp.types.vector(length=4, dtype=C)
    V2 = wp.types.vector(length=2, dtype=C)
    TRT = cfg.collision == "trt"
    PX, PY, PZ = (bool(p) for p in cfg.periodic)
    BCA = cfg.bc_axis
    BC_LOW = cfg.bc_low if BCA >= 0 else "none"
    BC_HIGH = cfg.bc_high if BCA >= 0 else "none"
    if cfg.moving_part not in ("all", "plain", "grain", "psm", "covered"):
        raise ValueError(f"moving_part must be 'all', 'plain', 'grain', 'psm' or 'covered', got {cfg.moving_part!r}")
    # the split moving-grain step (StepConfig.moving_part): PLAIN has no grain code at all; GRAIN runs
    # over the compact list (the entry is the thread's), PSM_LIST over its entries that are not
    # placeholders and COVERED_LIST over its placeholders (lists of cells: the entry from psm_index)
    PLAIN = cfg.moving_solid and cfg.psm and cfg.moving_part == "plain"
    GRAIN = cfg.moving_solid and cfg.psm and cfg.moving_part == "grain"
    PSM_LIST = cfg.moving_solid and cfg.psm and cfg.moving_part == "psm"
    COVERED_LIST = cfg.moving_solid and cfg.psm and cfg.moving_part == "covered"
    LIST = GRAIN or PSM_LIST or COVERED_LIST
    MOVING = cfg.moving_solid and cfg.psm and not PLAIN
    SOLID = cfg.solid or MOVING
    FORCE = cfg.force
    PSM = cfg.psm and not PLAIN
    NT = cfg.psm_weighting == "nt"
    NO_B = cfg.psm_weighting == "none"
    OMEGA_P = cfg.psm_omega == "particle"
    MACRO = cfg.macro
    FP16 = cfg.precision == "fp16"
    if cfg.fp16_rounding not in ("stochastic", "nearest"):
        raise ValueError(f"fp16_rounding must be 'stochastic' or 'nearest', got {cfg.fp16_rounding!r}")
    DITHER = FP16 and cfg.fp16_rounding == "stochastic"
    SCALE = storage_scale(cfg.precision)
    INV_SCALE = 1.0 / SCALE
    K = PSM_SLOTS
    FIXED = cfg.fixed_grains and PSM and not MOVING
    EXCHANGE = cfg.exchange or not FIXED
    # grains at rest with no forces read (a frozen bed): a cell needs only its total ε, one float of
    # a per-cell field, instead of its entry's four grain slots (eight loads behind a dependent one)
    CELL_EPS = FIXED and not EXCHANGE
    MASK = cfg.mask and SOLID and not MOVING
    FS = cfg.fluid_storage and MASK
    COMPACT = cfg.compact and MASK and not cfg.macro and not FS
    # fp16 without partially saturated cells works on the stored (scaled) populations: the moments
    # are unscaled once per cell and the equilibria scaled, so no population is multiplied on its
    # way in or out.  Elsewhere (PSM, moving grains) each population is unscaled on load.
    RAW = FP16 and not cfg.psm  # (the plain kernel of moving grains unscales on load, as the fused one)
    UNSCALE = FP16 and not RAW
    FLAT = cfg.flat_index
    BSLOT = cfg.bounce_slots and MASK and not FS
    if cfg.interpolation not in ("none", "linear", "quadratic", "cli", "parabolic"):
        raise ValueError("interpolation must be 'none', 'linear', 'quadratic', 'cli' or 'parabolic', "
                         f"got {cfg.interpolation!r}")
    IBB = cfg.interpolation != "none"
    if IBB and not (MASK and not PSM and not BSLOT and not COMPACT):
        raise ValueError("interpolated bounce-back needs fixed solid flags (mask), no partially saturated cells, "
                         "and neither bounce slots nor the compact launch")
    QUAD = cfg.interpolation in ("quadratic", "cli")  # three terms a link
    PARA = cfg.interpolation == "parabolic"  # six (warp_lbmdem.solid_links.PARABOLIC_TERMS)
    PERIODIC = (PX, PY, PZ)
    # axes that end in a bounce-back wall (non periodic, not the Zou-He axis)
    WALL = tuple((not PERIODIC[a]) and a != BCA for a in range(3))
    # transverse axes of the Zou-He axis
    TA = tuple(a for a in range(3) if a != BCA) if BCA >= 0 else (0, 1)

    def outside_bc(q: int):
        return BCA >= 0 and E[q][BCA] != 0

    def outside_wall(q: int):
        return any(WALL[a] and E[q][a] != 0 for a in range(3))

    # ============================================================== memory access
    # f[q, cell] of a contiguous (Q, n) array as one 32-bit flat index q·n + cell (19 n < 2^31): the
    # address is one multiply-add on the data pointer.  Warp's own 2-D index multiplies both
    # indices by the array's runtime strides in 64 bits and wraps negative indices, about a
    # fifth of the empty-box kernel's instructions (docs/performance.md, "Optimisations tried").
    @wp.func_native("return a.data[i];")
    def load_flat(a: wp.array2d(dtype=S), i: int) -> S:
        ...

    @wp.func_native("a.data[i] = v;")
    def store_flat(a: wp.array2d(dtype=S), i: int, v: S):
        ...

    @wp.func
    def store_pop(f: wp.array2d(dtype=S), q: int, cell: int, n_cells: int, v: S):
        """f[q, cell] = v, through the flat index where the lattice allows it."""
        if wp.static(FLAT):
            store_flat(f, q * n_cells + cell, v)
        else:
            f[q, cell] = v

    @wp.func
    def link_source(f: wp.array2d(dtype=S), s: int, q: int, qb: int, n_cols: int) -> C:
        """A source population of an interpolated link (unscaled where populations are): column s in
        direction opp(q) = qb for s >= 0, column ~s in direction q for s < 0."""
        row = wp.where(s >= 0, qb, q)
        col = wp.where(s >= 0, s, -1 - s)
        v = C(0.0)
        if wp.static(FLAT):
            v = C(load_flat(f, row * n_cols + col))
        else:
            v = C(f[row, col])
        if wp.static(UNSCALE):
            v = v * C(wp.static(INV_SCALE))
        return v

    @wp.func
    def toward(ex: int, ey: int, ez: int, off_m: wp.vec3i, off_p: wp.vec3i) -> int:
        """Flat offset of the node cell + e (e a lattice direction, constant after inlining)."""
        o = int(0)
        if ex == 1:
            o += off_p[0]
        if ex == -1:
            o += off_m[0]
        if ey == 1:
            o += off_p[1]
        if ey == -1:
            o += off_m[1]
        if ez == 1:
            o += off_p[2]
        if ez == -1:
            o += off_m[2]
        return o

    @wp.func
    def stored_moments(f: wp.array2d(dtype=S), cell: int) -> wp.types.vector(length=4, dtype=C):
        """(ρ − 1, j) of the populations stored at a cell (f − w, so Σ f is ρ − 1)."""
        d = C(0.0)
        jx = C(0.0)
        jy = C(0.0)
        jz = C(0.0)
        for q in range(Q):
            fq = C(f[q, cell])
            if wp.static(FP16):
                fq = fq * C(wp.static(INV_SCALE))
            d += fq
            jx += fq * C(wp.static(float(E[q][0])))
            jy += fq * C(wp.static(float(E[q][1])))
            jz += fq * C(wp.static(float(E[q][2])))
        return V4(d, jx, jy, jz)

    # ============================================================== equilibria
    @wp.func(inline=True)
    def equilibrium(w: C, drho: C, rho: C, eu: C, usq15: C) -> C:
        """Stored equilibrium f_eq − w of a direction of weight w (w · scale to store it scaled), e·u = eu."""
        return w * (drho + rho * (C(3.0) * eu + C(4.5) * eu * eu - usq15))

    @wp.func(inline=True)
    def equilibrium_parts(w: C, drho: C, rho: C, eu: C, usq15: C):
        """The symmetric and antisymmetric parts of the stored equilibria of a pair of opposite
        directions (TRT), e·u = eu for the first: f_eq − w = sym ± anti."""
        geq_s = w * (drho + rho * (C(4.5) * eu * eu - usq15))
        geq_a = w * rho * C(3.0) * eu
        return geq_s, geq_a

    @wp.func
    def feq_pair(w: C, drho: C, rho: C, eu: C, usq15: C) -> V2:
        """Stored equilibria (f_eq − w) of a pair of opposite directions, e·u = eu for the first."""
        sym = drho + rho * (C(4.5) * eu * eu - usq15)
        return V2(w * (sym + rho * C(3.0) * eu), w * (sym - rho * C(3.0) * eu))

    @wp.func
    def pick_slot(k: int, a: V3, b: V3, c: V3, d: V3) -> V3:
        """The vector of grain slot k (slots live in registers, not an indexable array)."""
        if k == 1:
            return b
        if k == 2:
            return c
        if k == 3:
            return d
        return a

    # ============================================================== the thread's cell
    @wp.func(inline=True)
    def locate(t: int, cell0: int, active: wp.array(dtype=wp.int32), f_in: wp.array2d(dtype=S), nx: int,
               nxy: int, n_cells: int, inv_nx: float, inv_nxy: float):
        """Thread t's cell (lattice index), its column of f, f's column count, and the cell's x, y, z."""
        cell = t + cell0
        if wp.static(COMPACT):
            # thread t takes the t-th fluid cell (ascending, so a warp's loads stay coalesced)
            # and no thread lands inside a grain
            cell = active[t]
        if wp.static(LIST):
            # item t + cell0 of a list of cells (cell0 offsetting a CPU slab of it); -1 past the list's
            # end (the launch covers its fixed capacity: graphs replay one launch size)
            cell = active[t + cell0]
        # this cell's column of f, and f's column count (fluid storage: the cell's rank among the
        # fluid cells, cell0 offsetting a CPU slab of ranks)
        me = cell
        n_cols = n_cells
        if wp.static(FS):
            me = t + cell0
            cell = active[me]
            n_cols = f_in.shape[1]
        z = div_small(cell, nxy, inv_nxy)
        rem = cell - z * nxy
        y = div_small(rem, nx, inv_nx)
        x = rem - y * nx
        return cell, me, n_cols, x, y, z

    @wp.func(inline=True)
    def solid_cell(cell: int, n_cells: int, flags: wp.array(dtype=wp.uint8), link_mask: wp.array(dtype=wp.uint32),
                   f_out: wp.array2d(dtype=S), rho_out: wp.array(dtype=C), u_out: wp.array(dtype=V3)):
        """The cell's link mask (bit 0: the cell is solid; bit q: the node it pulls direction q from
        is solid) and solid flag, and whether it is a solid cell, which the step does not update
        (its macroscopic fields read ρ = 1, u = 0)."""
        fl = wp.uint8(0)
        lm = wp.uint32(0)
        skip = False
        if wp.static(COMPACT):
            lm = link_mask[cell]
        if wp.static(MASK and not COMPACT and not FS):
            lm = link_mask[cell]
            skip = (lm & wp.uint32(1)) != wp.uint32(0)
        if wp.static(SOLID and not MASK):
            fl = flags[cell]
            skip = fl != wp.uint8(0)
            if wp.static(MOVING):
                skip = fl == wp.uint8(1)
        if wp.static(SOLID):
            if skip:
                if wp.static(MACRO):
                    rho_out[cell] = C(1.0)
                    u_out[cell] = V3()
        return lm, fl, skip

    @wp.func(inline=True)
    def moving_placeholder(cell: int, own_entry: int, fl: wp.uint8, x: int, y: int, z: int,
                           f_in: wp.array2d(dtype=S),
                           f_out: wp.array2d(dtype=S), flags: wp.array(dtype=wp.uint8),
                           psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32),
                           psm_exchange: wp.array2d(dtype=wp.vec3), particle_pos: wp.array(dtype=wp.vec3),
                           particle_vel: wp.array(dtype=wp.vec3), particle_omega: wp.array(dtype=wp.vec3),
                           nx: int, ny: int, nz: int, rho_out: wp.array(dtype=C), u_out: wp.array(dtype=V3)) -> bool:
        """A cell wholly inside a moving grain (flag 2, or 4 when newly covered): not fluid, and not
        stepped further (the caller returns).  Its populations are a placeholder at equilibrium with
        the grain's velocity, keeping the mass of the fluid it swallowed; the fluid beside it sees a
        moving bounce-back wall.  When it is newly covered the fluid's momentum in it goes to the grain."""
        covered = fl == wp.uint8(2) or fl == wp.uint8(4)
        if covered:
            e0 = own_entry
            if wp.static(not GRAIN):
                e0 = psm_index[cell]
            p0 = psm_particle[e0, 0]
            centre0 = wp.vec3(float(x) + 0.5, float(y) + 0.5, float(z) + 0.5)
            vp0 = grain_velocity_at(centre0, p0, particle_pos, particle_vel, particle_omega, nx, ny, nz,
                                    wp.static(int(PX)), wp.static(int(PY)), wp.static(int(PZ)))
            vq = V3(C(vp0[0]), C(vp0[1]), C(vp0[2]))
            own = stored_moments(f_in, cell)
            d0 = own[0]
            j0 = V3(own[1], own[2], own[3])
            r0 = C(1.0) + d0
            vsq = C(1.5) * wp.dot(vq, vq)
            for q in range(Q):
                eu0 = C(wp.static(float(E[q][0]))) * vq[0] + C(wp.static(float(E[q][1]))) * vq[1] + \
                    C(wp.static(float(E[q][2]))) * vq[2]
                f_out[q, cell] = S(equilibrium(C(wp.static(W[q] * SCALE)), d0, r0, eu0, vsq))
            for k in range(K):
                psm_exchange[e0, k] = wp.vec3()
            if fl == wp.uint8(4):
                psm_exchange[e0, 0] = wp.vec3(-float(j0[0]), -float(j0[1]), -float(j0[2]))
                flags[cell] = wp.uint8(2)
            if wp.static(MACRO):
                rho_out[cell] = r0
                u_out[cell] = vq
        return covered

    @wp.func(inline=True)
    def neighbours(x: int, y: int, z: int, nx: int, ny: int, nz: int, nxy: int):
        """The neighbour coordinates on the minus and plus side of each axis (wrapped on a periodic
        axis; -1 marks "outside" on a non-periodic one), and their flat offsets from the cell (a
        node outside a non-periodic axis gives a garbage offset that the pull's selects drop)."""
        xm = x - 1
        xp = x + 1
        ym = y - 1
        yp = y + 1
        zm = z - 1
        zp = z + 1
        if wp.static(PX):
            xm = wp.where(x == 0, nx - 1, xm)
            xp = wp.where(xp == nx, 0, xp)
        else:
            xp = wp.where(xp == nx, -1, xp)
        if wp.static(PY):
            ym = wp.where(y == 0, ny - 1, ym)
            yp = wp.where(yp == ny, 0, yp)
        else:
            yp = wp.where(yp == ny, -1, yp)
        if wp.static(PZ):
            zm = wp.where(z == 0, nz - 1, zm)
            zp = wp.where(zp == nz, 0, zp)
        else:
            zp = wp.where(zp == nz, -1, zp)
        nb_m = wp.vec3i(xm, ym, zm)
        nb_p = wp.vec3i(xp, yp, zp)
        off_m = wp.vec3i(xm - x, (ym - y) * nx, (zm - z) * nxy)
        off_p = wp.vec3i(xp - x, (yp - y) * nx, (zp - z) * nxy)
        return nb_m, nb_p, off_m, off_p

    # ============================================================== pull and stream
    @wp.func(inline=True)
    def pulled_node(ex: int, ey: int, ez: int, x: int, y: int, z: int, nb_m: wp.vec3i, nb_p: wp.vec3i):
        """The coordinates of the node x − e that the pull of direction e reads (e constant after
        inlining)."""
        sx = x
        sy = y
        sz = z
        if ex == 1:
            sx = nb_m[0]
        if ex == -1:
            sx = nb_p[0]
        if ey == 1:
            sy = nb_m[1]
        if ey == -1:
            sy = nb_p[1]
        if ez == 1:
            sz = nb_m[2]
        if ez == -1:
            sz = nb_p[2]
        return sx, sy, sz

    @wp.func(inline=True)
    def pulled_index(ex: int, ey: int, ez: int, cell: int, off_m: wp.vec3i, off_p: wp.vec3i) -> int:
        """The lattice index of the node cell − e that the pull of direction e reads (wraps included)."""
        node = cell
        if ex == 1:
            node = node + off_m[0]
        if ex == -1:
            node = node + off_p[0]
        if ey == 1:
            node = node + off_m[1]
        if ey == -1:
            node = node + off_p[1]
        if ez == 1:
            node = node + off_m[2]
        if ez == -1:
            node = node + off_p[2]
        return node

    @wp.func(inline=True)
    def domain_edge(ex: int, ey: int, ez: int, sx: int, sy: int, sz: int):
        """Whether the pull of direction e reads from outside the lattice: through a bounce-back wall
        of the domain (bounce), or through a Zou-He face (unknown: the face operator rebuilds it)."""
        unknown = False
        if wp.static(BCA == 0):
            unknown = ex != 0 and sx < 0
        if wp.static(BCA == 1):
            unknown = ey != 0 and sy < 0
        if wp.static(BCA == 2):
            unknown = ez != 0 and sz < 0
        bounce = False
        if wp.static(WALL[0]):
            bounce = bounce or (ex != 0 and sx < 0)
        if wp.static(WALL[1]):
            bounce = bounce or (ey != 0 and sy < 0)
        if wp.static(WALL[2]):
            bounce = bounce or (ez != 0 and sz < 0)
        return bounce, unknown

    @wp.func(inline=True)
    def fluid_column(row_words: wp.array(dtype=wp.uint64), words_per_row: int, ny: int, cx: int, cy: int, cz: int,
                     bounce: bool, unknown: bool):
        """Fluid storage: the column of f of the node (cx, cy, cz), its rank among the fluid cells (the
        fluid cells before its row's bitmask word, in the word's high half, plus the set bits below
        it), and whether the link bounces back (it does already, or the node is solid: a clear bit;
        not a Zou-He face's unknown).  One 8-byte load per pulled node: on the H200 this beats one
        word per pulled row (docs/performance.md, "Optimisations tried": 0.348 against 0.403 ms a step, default
        bed at 36 cells/d), whose ranks stay live."""
        word = row_words[(cz * ny + cy) * words_per_row + (cx >> 5)]
        mw = wp.uint32(word & wp.uint64(0xFFFFFFFF))
        bit = wp.uint32(1) << wp.uint32(cx & 31)
        back = bounce or ((mw & bit) == wp.uint32(0) and not unknown)
        col = wp.int32(word >> wp.uint64(wp.static(ROW_PREFIX_SHIFT))) + wp.bit_count(mw & (bit - wp.uint32(1)))
        return back, col

    @wp.func(inline=True)
    def pull_stream(f_in: wp.array2d(dtype=S), flags: wp.array(dtype=wp.uint8), row_words: wp.array(dtype=wp.uint64),
                    words_per_row: int, lm: wp.uint32, cell: int, me: int, n_cols: int, x: int, y: int, z: int,
                    nb_m: wp.vec3i, nb_p: wp.vec3i, off_m: wp.vec3i, off_p: wp.vec3i, nx: int, ny: int):
        """Pull-stream of fixed solids: g_q(x) = f_q(x − e_q), or the half-way bounce-back f_opp(q)(x)
        on a link into a wall of the domain or a solid node (link mask, solid flags or the fluid
        storage's bitmask); a Zou-He face's unknown populations read 0.  Also returns the momentum
        the bounces off grains gave the fluid (PSM), the last bounce-back node met (lattice index, -1
        if none: a grain that takes the momentum), and the cut links (bit q) for the interpolated
        bounce-back."""
        g = V19()
        mem = V3()
        solid_node = int(-1)
        cut_bits = int(0)
        for q in range(Q):
            sx, sy, sz = pulled_node(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), x, y, z, nb_m, nb_p)
            bounce, unknown = domain_edge(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), sx, sy, sz)
            solid_b = False  # a link to a solid node whose bounce-back sits in that node's slot (BSLOT)
            wall_b = bounce  # a link out through a bounce-back wall of the domain: no grain's momentum
            # the pulled node's lattice index (cell + offsets); the column of f it reads
            node = pulled_index(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), cell, off_m, off_p)
            nbr = node
            if wp.static(FS):
                nbr = me
            if wp.static(FS and q != 0):
                # outside a non-periodic axis (a wall, already a bounce, or a Zou-He face's unknown
                # population) the clamped coordinates give a word that is read and dropped
                cx = sx
                cy = sy
                cz = sz
                if wp.static(not PX and E[q][0] != 0):
                    cx = wp.max(sx, 0)
                if wp.static(not PY and E[q][1] != 0):
                    cy = wp.max(sy, 0)
                if wp.static(not PZ and E[q][2] != 0):
                    cz = wp.max(sz, 0)
                bounce, nbr = fluid_column(row_words, words_per_row, ny, cx, cy, cz, bounce, unknown)
            if wp.static(SOLID and q != 0 and not FS):
                if wp.static(MASK):
                    if wp.static(BSLOT):
                        solid_b = (lm & wp.uint32(wp.static(1 << q))) != wp.uint32(0)
                    else:
                        bounce = bounce or (lm & wp.uint32(wp.static(1 << q))) != wp.uint32(0)
                else:
                    if not bounce and not unknown:
                        bounce = flags[(sz * ny + sy) * nx + sx] != wp.uint8(0)
            # one load from a selected address, no branch: the thread's 19 loads do not wait on its
            # neighbour flags (a bounce reads the opposite population of this cell; an unknown Zou-He
            # population is rebuilt by the face operator, and reads this cell meanwhile).  (Kept in
            # line: as a wp.func of its own the load changes the code nvcc makes of the
            # fluid-storage CLI kernel, 96 -> 110 registers; docs/kernel_operators.md)
            v = C(0.0)
            if wp.static(FLAT):
                # one 32-bit index per load (a 2-D index costs two 64-bit products and adds)
                idx = wp.static(q) * n_cols + nbr
                if wp.static(outside_bc(q) or outside_wall(q) or (SOLID and q != 0 and not BSLOT)):
                    idx = wp.where(bounce or unknown, wp.static(OPP[q]) * n_cols + me, idx)
                v = C(load_flat(f_in, idx))
            else:
                row = wp.static(q)
                col = nbr
                if wp.static(outside_bc(q) or outside_wall(q) or (SOLID and q != 0 and not BSLOT)):
                    row = wp.where(bounce, wp.static(OPP[q]), wp.static(q))
                    col = wp.where(bounce or unknown, me, nbr)
                v = C(f_in[row, wp.max(col, 0)])
            if wp.static(UNSCALE):
                v = v * C(wp.static(INV_SCALE))
            if wp.static(outside_bc(q)):
                v = wp.where(unknown, C(0.0), v)
            if wp.static(IBB and q != 0):
                # a cut link (interpolated after the pull, so that the 19 loads do not wait on it)
                cut_bits = cut_bits | wp.where(bounce and not wall_b, wp.static(1 << q), 0)
            g[q] = v
            if wp.static(SOLID and PSM and q != 0):
                # link to a node wholly inside a grain: the bounce gives the fluid
                # 2 f e_q of momentum, which the grain must lose (momentum exchange); a bounce
                # off a wall of the domain is no grain's
                to_grain = (bounce and not wall_b) or solid_b
                fb = wp.where(to_grain, C(2.0) * (v + C(wp.static(W[q]))), C(0.0))
                mem = mem + V3(fb * C(wp.static(float(E[q][0]))), fb * C(wp.static(float(E[q][1]))),
                               fb * C(wp.static(float(E[q][2]))))
                if wp.static(EXCHANGE):
                    solid_node = wp.where(to_grain, node, solid_node)
        return g, mem, solid_node, cut_bits

    @wp.func(inline=True)
    def pull_stream_moving(f_in: wp.array2d(dtype=S), flags: wp.array(dtype=wp.uint8), cell: int, x: int, y: int,
                           z: int, nb_m: wp.vec3i, nb_p: wp.vec3i, nx: int, ny: int):
        """Pull-stream among moving grains, one load from a selected address as in ``pull_stream``.
        The pulled node's flag says fluid (0, 5), a fixed bounce-back node (1) or a node inside a
        moving grain (2, 4: a moving wall, whose velocity term ``moving_walls`` adds; bit q of the
        returned wall bits).  A bounce off a fixed solid node (1) or a wall of the domain is no
        grain's: its momentum goes to no grain (the grains' links are the moving walls)."""
        g = V19()
        wall_bits = int(0)
        for q in range(Q):
            sx, sy, sz = pulled_node(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), x, y, z, nb_m, nb_p)
            bounce, unknown = domain_edge(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), sx, sy, sz)
            src = (sz * ny + sy) * nx + sx
            if wp.static(q == 0):
                g[q] = C(f_in[0, cell]) * C(wp.static(INV_SCALE))
            else:
                fs = flags[wp.where(bounce or unknown, cell, src)]
                wall_q = not (bounce or unknown) and (fs == wp.uint8(2) or fs == wp.uint8(4))
                bounce = bounce or fs == wp.uint8(1)
                wall_bits = wall_bits | wp.where(wall_q, wp.static(1 << q), 0)
                back = bounce or wall_q
                v = C(f_in[wp.where(back, wp.static(OPP[q]), wp.static(q)),
                           wp.where(back or unknown, cell, src)]) * C(wp.static(INV_SCALE))
                v = wp.where(unknown, C(0.0), v)
                g[q] = v
        return g, wall_bits

    @wp.func(inline=True)
    def moving_walls(g: V19, wall_bits: int, cell: int, x: int, y: int, z: int, off_m: wp.vec3i, off_p: wp.vec3i,
                     psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32),
                     particle_pos: wp.array(dtype=wp.vec3), particle_vel: wp.array(dtype=wp.vec3),
                     particle_omega: wp.array(dtype=wp.vec3), nx: int, ny: int, nz: int):
        """The moving-wall (Ladd) term of the links into moving grains, and the grains' momenta.

        The wall velocity at the link's midpoint c - e_q / 2 is U + w x (c - e_q / 2 - X), and
        e_q.(w x e_q) = 0, so e_q.U_w is e_q.U_c with U_c the grain's velocity at this cell's centre
        c: one per grain.  2 (f - w) + 6 w e.U_w along e_q goes to that grain, without the ambient
        part 2 w e_q: it sums to zero over a grain's closed surface, but not where touching grains
        hide links from each other, where it would press them together with the lattice's ambient
        pressure rho0/3.  Returns g and up to three grains whose moving walls this cell's links hit
        (a fourth is counted with the third), with their link momenta."""
        out = g
        link_p0 = int(-1)
        link_p1 = int(-1)
        link_p2 = int(-1)
        link_m0 = V3()
        link_m1 = V3()
        link_m2 = V3()
        # which links hit the second or third grain
        wall_sel1 = int(0)
        wall_sel2 = int(0)
        if wall_bits != 0:
            # which grain covers each moving-wall link's node: a loop over the set bits (not
            # unrolled: 18 copies of the two dependent loads cost registers and spills)
            todo = wall_bits
            while todo != 0:
                low = todo & (-todo)
                todo = todo ^ low
                qw = int(wp.bit_count(wp.uint32(low - 1)))
                # e_q of the link from three 2-bit fields; the node is cell - e_q (wraps included)
                qs = wp.uint64(2 * qw)
                wx = int((wp.uint64(wp.static(E_BITS[0])) >> qs) & wp.uint64(3)) - 1
                wy = int((wp.uint64(wp.static(E_BITS[1])) >> qs) & wp.uint64(3)) - 1
                wz = int((wp.uint64(wp.static(E_BITS[2])) >> qs) & wp.uint64(3)) - 1
                node = cell + wp.where(wx == 1, off_m[0], wp.where(wx == -1, off_p[0], 0)) + \
                    wp.where(wy == 1, off_m[1], wp.where(wy == -1, off_p[1], 0)) + \
                    wp.where(wz == 1, off_m[2], wp.where(wz == -1, off_p[2], 0))
                pw = node_grain(psm_index, psm_particle, node)
                if link_p0 < 0 or link_p0 == pw:
                    link_p0 = pw
                elif link_p1 < 0 or link_p1 == pw:
                    link_p1 = pw
                    wall_sel1 = wall_sel1 | low
                else:
                    if link_p2 < 0:
                        link_p2 = pw
                    wall_sel2 = wall_sel2 | low
            centre_w = wp.vec3(float(x) + 0.5, float(y) + 0.5, float(z) + 0.5)
            uc0 = wp.vec3()
            uc1 = wp.vec3()
            uc2 = wp.vec3()
            if link_p0 >= 0:
                uc0 = grain_velocity_at(centre_w, link_p0, particle_pos, particle_vel, particle_omega, nx, ny,
                                        nz, wp.static(int(PX)), wp.static(int(PY)), wp.static(int(PZ)))
            if link_p1 >= 0:
                uc1 = grain_velocity_at(centre_w, link_p1, particle_pos, particle_vel, particle_omega, nx, ny,
                                        nz, wp.static(int(PX)), wp.static(int(PY)), wp.static(int(PZ)))
            if link_p2 >= 0:
                uc2 = grain_velocity_at(centre_w, link_p2, particle_pos, particle_vel, particle_omega, nx, ny,
                                        nz, wp.static(int(PX)), wp.static(int(PY)), wp.static(int(PZ)))
            # then over the links, branch-free (a write to g in a branch costs a copy of g), with
            # e_q's components as static signs (no products); mode 0 is the usual cell, whose
            # walls are all one grain's, mode 1 the cell beside two or three grains
            multi = (wall_sel1 | wall_sel2) != 0
            for mode in range(2):
                if multi == wp.static(mode == 1):
                    for q in range(1, Q):
                        hit = (wall_bits & wp.static(1 << q)) != 0
                        uw = uc0
                        in1 = False
                        in2 = False
                        if wp.static(mode == 1):
                            in1 = (wall_sel1 & wp.static(1 << q)) != 0
                            in2 = (wall_sel2 & wp.static(1 << q)) != 0
                            uw = wp.where(in1, uc1, wp.where(in2, uc2, uc0))
                        eu = C(0.0)
                        for a in range(3):
                            if wp.static(E[q][a] == 1):
                                eu = eu + C(uw[a])
                            if wp.static(E[q][a] == -1):
                                eu = eu - C(uw[a])
                        euw6 = wp.where(hit, C(wp.static(6.0 * W[q])) * eu, C(0.0))
                        fb = wp.where(hit, C(2.0) * out[q] + euw6, C(0.0))
                        out[q] = out[q] + euw6
                        f0 = fb
                        f1 = C(0.0)
                        f2 = C(0.0)
                        if wp.static(mode == 1):
                            f0 = wp.where(in1 or in2, C(0.0), fb)
                            f1 = wp.where(in1, fb, C(0.0))
                            f2 = wp.where(in2, fb, C(0.0))
                        for a in range(3):
                            if wp.static(E[q][a] == 1):
                                link_m0[a] = link_m0[a] + f0
                                if wp.static(mode == 1):
                                    link_m1[a] = link_m1[a] + f1
                                    link_m2[a] = link_m2[a] + f2
                            if wp.static(E[q][a] == -1):
                                link_m0[a] = link_m0[a] - f0
                                if wp.static(mode == 1):
                                    link_m1[a] = link_m1[a] - f1
                                    link_m2[a] = link_m2[a] - f2
        return out, link_p0, link_p1, link_p2, link_m0, link_m1, link_m2

    # ============================================================== boundary conditions
    @wp.func(inline=True)
    def interpolated_link(v0: C, li: int, q: int, qb: int, f_in: wp.array2d(dtype=S),
                          link_coef: wp.array2d(dtype=wp.float32), link_src: wp.array2d(dtype=wp.int32),
                          n_cols: int, me: int, force_q: C) -> C:
        """The interpolated bounce-back of one cut link (Bouzidi, Firdaouss & Lallemand; Ginzburg's CLI),
        link li of the compact list (warp_lbmdem.solid_links): g_q, the half-way bounce-back
        f*_opp(x) = v0, becomes the rule's a0 f*_opp(x) + a1 f*(s1) [+ a2 f*(s2)] (a source column
        >= 0 is read in direction opp(q) = qb, a negative one, ~column, in direction q).  The
        parabolic rule: a0 f*_qb(x) + a1 f*_qb(s1) + a2 f*_qb(s2) + b0 f*_q(x) + b1 f*_q(s1)
        + g force_q, force_q = 3 w_q (e_q·F), s1 = x_ff and s2 = x_fff (this cell's column me)."""
        v = C(link_coef[li, 0]) * v0 + C(link_coef[li, 1]) * link_source(f_in, link_src[li, 0], q, qb, n_cols)
        if wp.static(QUAD or PARA):
            v = v + C(link_coef[li, 2]) * link_source(f_in, link_src[li, 1], q, qb, n_cols)
        if wp.static(PARA):
            v = v + C(link_coef[li, 3]) * link_source(f_in, -1 - me, q, qb, n_cols)
            v = v + C(link_coef[li, 4]) * link_source(f_in, -1 - link_src[li, 0], q, qb, n_cols)
            if wp.static(FORCE):
                v = v + C(link_coef[li, 5]) * force_q
        return v

    @wp.func
    def zou_he(g: V19, sgn: int, rho_bc: C, u_bc: V3, velocity_bc: int) -> V19:
        """The Zou-He face (Hecht & Harting 2010): the populations entering through a face of the
        bc axis rebuilt from the known ones and a prescribed density or velocity, with the
        transverse momentum correction.  sgn = +1 on the low face (inward normal +a), -1 on the high."""
        one = C(1.0)
        s0 = C(0.0)
        s_out = C(0.0)
        st0 = C(0.0)
        st1 = C(0.0)
        for q in range(Q):
            if wp.static(E[q][max(BCA, 0)] == 0):
                s0 += g[q] + C(wp.static(W[q]))
                st0 += g[q] * C(wp.static(float(E[q][TA[0]])))
                st1 += g[q] * C(wp.static(float(E[q][TA[1]])))
        for q in range(Q):
            if wp.static(E[q][max(BCA, 0)] == 1):
                if sgn < 0:
                    s_out += g[q] + C(wp.static(W[q]))
            if wp.static(E[q][max(BCA, 0)] == -1):
                if sgn > 0:
                    s_out += g[q] + C(wp.static(W[q]))
        rho = rho_bc
        un = C(0.0)  # velocity along +axis
        ut0 = C(0.0)
        ut1 = C(0.0)
        if velocity_bc != 0:
            un = u_bc[wp.static(max(BCA, 0))]
            ut0 = u_bc[wp.static(TA[0])]
            ut1 = u_bc[wp.static(TA[1])]
            rho = (s0 + C(2.0) * s_out) / (one - C(float(sgn)) * un)
        else:
            un = C(float(sgn)) * (rho - s0 - C(2.0) * s_out) / rho
        out = g
        for q in range(Q):
            if wp.static(E[q][max(BCA, 0)] != 0):
                if wp.static(E[q][max(BCA, 0)]) == sgn:
                    et0 = C(wp.static(float(E[q][TA[0]])))
                    et1 = C(wp.static(float(E[q][TA[1]])))
                    eu = C(wp.static(float(E[q][max(BCA, 0)]))) * un + et0 * ut0 + et1 * ut1
                    out[q] = (
                        g[wp.static(OPP[q])]
                        + C(wp.static(6.0 * W[q])) * rho * eu
                        - C(0.5) * (et0 * st0 + et1 * st1)
                        + rho * (et0 * ut0 + et1 * ut1) / C(3.0)
                    )
        return out

    @wp.func(inline=True)
    def zou_he_faces(g: V19, x: int, y: int, z: int, nx: int, ny: int, nz: int, rho_low: C, rho_high: C,
                     u_low: V3) -> V19:
        """The Zou-He faces of the bc axis: the low face (pressure or velocity) at index 0, the high
        face (pressure) at the last index; only the faces' cells pay for it (fp16 on stored
        populations: unscaled and rescaled there)."""
        out = g
        if wp.static(BC_LOW != "none"):
            c = x
            if wp.static(BCA == 1):
                c = y
            if wp.static(BCA == 2):
                c = z
            if c == 0:
                if wp.static(RAW):  # the face's cells only
                    out = zou_he(out * C(wp.static(INV_SCALE)), 1, rho_low, u_low,
                                 wp.static(1 if BC_LOW == "velocity" else 0)) * C(wp.static(SCALE))
                else:
                    out = zou_he(out, 1, rho_low, u_low, wp.static(1 if BC_LOW == "velocity" else 0))
        if wp.static(BC_HIGH != "none"):
            c = x
            nmax = nx
            if wp.static(BCA == 1):
                c = y
                nmax = ny
            if wp.static(BCA == 2):
                c = z
                nmax = nz
            if c == nmax - 1:
                if wp.static(RAW):
                    out = zou_he(out * C(wp.static(INV_SCALE)), -1, rho_high, u_low, 0) * C(wp.static(SCALE))
                else:
                    out = zou_he(out, -1, rho_high, u_low, 0)
        return out

    # ============================================================== partially saturated cells: weights
    @wp.func(inline=True)
    def psm_weight(eps_total: C, tau: C) -> C:
        """The solid weight B of a cell of solid fraction ε: Noble & Torczynski's
        B = ε(τ − ½)/((1 − ε) + (τ − ½)), or B = ε (psm_weighting = "epsilon"), or 0 ("none")."""
        b = eps_total
        if wp.static(NO_B):
            b = C(0.0)
        if wp.static(NT):
            tm = tau - C(0.5)
            b = eps_total * tm / ((C(1.0) - eps_total) + tm)
        return b

    @wp.func(inline=True)
    def psm_weights(cell: int, me: int, own_entry: int, x: int, y: int, z: int, tau: C,
                    cell_eps: wp.array(dtype=wp.float32),
                    psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32),
                    psm_eps: wp.array2d(dtype=wp.float32), particle_pos: wp.array(dtype=wp.vec3),
                    particle_vel: wp.array(dtype=wp.vec3), particle_omega: wp.array(dtype=wp.vec3),
                    nx: int, ny: int, nz: int):
        """A partially saturated cell's total weight B, its entry in the compact list (-1: none; 0 with
        a per-cell ε), B's share per grain slot, the first occupied slot (it takes the bounce-back
        links' momentum where no slot has ε > 0: a cell beside a bounce-back node that the
        sub-sampling found empty), and the slots' grain velocities at the cell centre."""
        b_total = C(0.0)
        entry = int(-1)
        b_slot = V4()
        first_slot = int(-1)
        up_slot0 = V3()
        up_slot1 = V3()
        up_slot2 = V3()
        up_slot3 = V3()
        if wp.static(CELL_EPS):
            eps_total = wp.min(C(cell_eps[me]), C(1.0))  # (fluid storage: ε per column)
            if eps_total > C(0.0):
                entry = 0  # marks a partially saturated cell (no slot is read or written)
                b_total = psm_weight(eps_total, tau)
        if wp.static(PSM and not CELL_EPS):
            entry = own_entry
            if wp.static(not GRAIN):
                entry = psm_index[cell]
            if entry >= 0:
                eps_total = C(0.0)
                for k in range(K):
                    if psm_particle[entry, k] >= 0:
                        eps_total += C(psm_eps[entry, k])
                eps_total = wp.min(eps_total, C(1.0))
                b_total = psm_weight(eps_total, tau)
                centre = wp.vec3(float(x) + 0.5, float(y) + 0.5, float(z) + 0.5)
                for k in range(K):
                    p = psm_particle[entry, k]
                    if p >= 0 and first_slot < 0:
                        first_slot = k
                    if p >= 0 and eps_total > C(0.0):
                        b_slot[k] = b_total * C(psm_eps[entry, k]) / eps_total
                        if wp.static(not FIXED):
                            r = centre - particle_pos[p]
                            # minimum image on periodic axes (the voxeliser's rule)
                            r = wp.vec3(wrap_min_image(r[0], nx, wp.static(int(PX))),
                                        wrap_min_image(r[1], ny, wp.static(int(PY))),
                                        wrap_min_image(r[2], nz, wp.static(int(PZ))))
                            vp = particle_vel[p] + wp.cross(particle_omega[p], r)
                            vpc = V3(C(vp[0]), C(vp[1]), C(vp[2]))
                            if k == 0:
                                up_slot0 = vpc
                            if k == 1:
                                up_slot1 = vpc
                            if k == 2:
                                up_slot2 = vpc
                            if k == 3:
                                up_slot3 = vpc
        return b_total, entry, b_slot, first_slot, up_slot0, up_slot1, up_slot2, up_slot3

    # ============================================================== moments
    @wp.func(inline=True)
    def moments(g: V19):
        """ρ − 1 and j of the pulled populations (unscaled), with ρ − 1 and ρ of the equilibria as
        stored (drho_eq, rho_eq: scaled in RAW mode)."""
        drho = C(0.0)
        jx = C(0.0)
        jy = C(0.0)
        jz = C(0.0)
        for q in range(Q):
            drho += g[q]
            if wp.static(E[q][0] != 0):
                jx += C(wp.static(float(E[q][0]))) * g[q]
            if wp.static(E[q][1] != 0):
                jy += C(wp.static(float(E[q][1]))) * g[q]
            if wp.static(E[q][2] != 0):
                jz += C(wp.static(float(E[q][2]))) * g[q]
        drho_eq = drho
        if wp.static(RAW):
            drho = drho * C(wp.static(INV_SCALE))
            jx = jx * C(wp.static(INV_SCALE))
            jy = jy * C(wp.static(INV_SCALE))
            jz = jz * C(wp.static(INV_SCALE))
        rho = C(1.0) + drho
        rho_eq = rho
        if wp.static(RAW):
            rho_eq = rho * C(wp.static(SCALE))
        return drho, jx, jy, jz, rho, drho_eq, rho_eq

    @wp.func(inline=True)
    def fluid_force(body_force: V3, b_total: C) -> V3:
        """The body force density on the cell's fluid (its fluid fraction 1 − B of it; zero without forcing)."""
        fvec = V3()
        if wp.static(FORCE):
            fvec = body_force * (C(1.0) - b_total)
        return fvec

    @wp.func(inline=True)
    def guo_velocity(rho: C, jx: C, jy: C, jz: C, fvec: V3):
        """The fluid velocity u = (j + F/2)/ρ (Guo's half-force shift), 1.5 u² and u·F."""
        inv_rho = C(1.0) / rho
        ux = (jx + C(0.5) * fvec[0]) * inv_rho
        uy = (jy + C(0.5) * fvec[1]) * inv_rho
        uz = (jz + C(0.5) * fvec[2]) * inv_rho
        usq15 = C(1.5) * (ux * ux + uy * uy + uz * uz)
        uf = ux * fvec[0] + uy * fvec[1] + uz * fvec[2]
        return ux, uy, uz, usq15, uf

    @wp.func(inline=True)
    def write_macroscopic(rho_out: wp.array(dtype=C), u_out: wp.array(dtype=V3), cell: int, rho: C, ux: C, uy: C,
                          uz: C):
        """ρ and u of the cell (a step with macroscopic output)."""
        rho_out[cell] = rho
        u_out[cell] = V3(ux, uy, uz)

    # ============================================================== collision and forcing (Guo)
    @wp.func(inline=True)
    def relaxation_rates(omega_plus: C, omega_minus: C, b_total: C):
        """The rates of the symmetric and antisymmetric modes, ω± (1 − B) (BGK: ω⁻ = ω⁺), and the
        Guo source factors 1 − ω±/2 (times the fp16 scale in RAW mode)."""
        om_p = omega_plus * (C(1.0) - b_total)
        om_m = omega_minus * (C(1.0) - b_total)
        if wp.static(not TRT):
            om_m = om_p
        src_p = (C(1.0) - C(0.5) * omega_plus) * C(wp.static(SCALE if RAW else 1.0))
        src_m = (C(1.0) - C(0.5) * omega_minus) * C(wp.static(SCALE if RAW else 1.0))
        if wp.static(not TRT):
            src_m = src_p
        return om_p, om_m, src_p, src_m

    @wp.func(inline=True)
    def guo_forcing_rest(uf: C, src_p: C) -> C:
        """Guo's forcing term of the rest population, (1 − ω⁺/2) w_0 (−3 u·F)."""
        return src_p * C(wp.static(W[0])) * (C(-3.0) * uf)

    @wp.func(inline=True)
    def guo_forcing_pair(ex: C, ey: C, ez: C, w: C, eu: C, fvec: V3, uf: C, src_p: C, src_m: C):
        """Guo's forcing term w_q (3 (e − u) + 9 (e·u) e)·F of a pair of opposite directions (e, weight w,
        e·u = eu for the first), split into its symmetric part (times 1 − ω⁺/2) and antisymmetric part
        (times 1 − ω⁻/2): the pair takes sym ± anti."""
        ef = ex * fvec[0] + ey * fvec[1] + ez * fvec[2]
        s_sym = src_p * w * (C(9.0) * eu * ef - C(3.0) * uf)
        s_anti = src_m * w * C(3.0) * ef
        return s_sym, s_anti

    @wp.func(inline=True)
    def trt_collision(g: V19, drho_eq: C, rho_eq: C, ux: C, uy: C, uz: C, usq15: C, om_p: C, om_m: C, fvec: V3,
                      uf: C, src_p: C, src_m: C) -> V19:
        """The TRT collision (Ginzburg): each pair of opposite directions relaxes its symmetric part
        at om_p and its antisymmetric part at om_m toward the equilibrium's (the rest population
        at om_p); with a body force, Guo's forcing term added to each pair as it is collided
        (``guo_forcing_rest``, ``guo_forcing_pair``)."""
        out = V19()
        geq0 = C(wp.static(W[0])) * (drho_eq - rho_eq * usq15)
        out[0] = g[0] - om_p * (g[0] - geq0)
        if wp.static(FORCE):
            out[0] = out[0] + guo_forcing_rest(uf, src_p)
        for q in range(1, Q):
            if wp.static(q % 2 == 1):
                qb = wp.static(OPP[q])
                ex = C(wp.static(float(E[q][0])))
                ey = C(wp.static(float(E[q][1])))
                ez = C(wp.static(float(E[q][2])))
                w = C(wp.static(W[q]))
                eu = ex * ux + ey * uy + ez * uz
                geq_s, geq_a = equilibrium_parts(w, drho_eq, rho_eq, eu, usq15)
                gp = C(0.5) * (g[q] + g[qb])
                gm = C(0.5) * (g[q] - g[qb])
                dp = om_p * (gp - geq_s)
                dm = om_m * (gm - geq_a)
                out[q] = g[q] - dp - dm
                out[qb] = g[qb] - dp + dm
                if wp.static(FORCE):
                    s_sym, s_anti = guo_forcing_pair(ex, ey, ez, w, eu, fvec, uf, src_p, src_m)
                    out[q] = out[q] + s_sym + s_anti
                    out[qb] = out[qb] + s_sym - s_anti
        return out

    @wp.func(inline=True)
    def bgk_collision(g: V19, drho_eq: C, rho_eq: C, ux: C, uy: C, uz: C, usq15: C, om_p: C, om_m: C, fvec: V3,
                      uf: C, src_p: C, src_m: C) -> V19:
        """The BGK collision: the TRT with one rate for both parts (om_m is not read), the same arithmetic."""
        return trt_collision(g, drho_eq, rho_eq, ux, uy, uz, usq15, om_p, om_p, fvec, uf, src_p, src_m)

    collide = trt_collision if TRT else bgk_collision

    # ============================================================== partially saturated cells: the solid term
    @wp.func(inline=True)
    def psm_term_at_rest(f: V19, g: V19, entry: int, b_total: C, b_slot: V4, first_slot: int, drho: C, rho: C,
                         ux: C, uy: C, uz: C, usq15: C, jx: C, jy: C, jz: C, mem: V3, solid_node: int,
                         psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32),
                         psm_exchange: wp.array2d(dtype=wp.vec3)) -> V19:
        """The PSM solid term of grains at rest (U_p = 0; Noble & Torczynski): every slot's Omega^s is
        the same, so the cell takes B Omega^s once and the slots share the exchanged momentum by their ε
            Omega_q = g_qb - g_q + geq_q(0) - geq_qb(U_f or 0)
        A cell wholly inside grains is set to the equilibrium at rest, the momentum -j to the grains."""
        out = f
        slot0 = first_slot
        if entry >= 0:
            ms = V3()
            if wp.static(not OMEGA_P):
                out[0] = out[0] + b_total * C(wp.static(W[0])) * rho * usq15
            for q in range(1, Q):
                if wp.static(q % 2 == 1):
                    qb = wp.static(OPP[q])
                    ex = C(wp.static(float(E[q][0])))
                    ey = C(wp.static(float(E[q][1])))
                    ez = C(wp.static(float(E[q][2])))
                    w = C(wp.static(W[q]))
                    om_q = g[qb] - g[q]
                    om_qb = g[q] - g[qb]
                    if wp.static(not OMEGA_P):
                        eq_o = feq_pair(w, drho, rho, ex * ux + ey * uy + ez * uz, usq15)
                        om_q = om_q + w * drho - eq_o[1]
                        om_qb = om_qb + w * drho - eq_o[0]
                    out[q] = out[q] + b_total * om_q
                    out[qb] = out[qb] + b_total * om_qb
                    d = b_total * (om_q - om_qb)
                    ms = ms + V3(d * ex, d * ey, d * ez)
            full = b_total >= C(1.0)
            if full:
                # wholly inside grains at rest: equilibrium at rest, the momentum -j to the grains
                for q in range(Q):
                    out[q] = C(wp.static(W[q])) * drho
                ms = -V3(jx, jy, jz)
            if wp.static(EXCHANGE):
                if slot0 < 0 and solid_node >= 0:
                    # no slot has ε > 0 (the sub-sampling found the cell empty) but a link hits
                    # a grain's bounce-back node: that grain takes a slot (ε 0) for the momentum
                    slot0 = claim_slot(psm_particle, entry, node_grain(psm_index, psm_particle, solid_node))
                for k in range(K):
                    share = wp.where(k == slot0, C(1.0), C(0.0))
                    if b_total > C(0.0):
                        share = b_slot[k] / b_total
                    xch = (ms + mem) * share
                    psm_exchange[entry, k] = wp.vec3(float(xch[0]), float(xch[1]), float(xch[2]))
        return out

    @wp.func(inline=True)
    def psm_term(f: V19, g: V19, entry: int, b_total: C, b_slot: V4, first_slot: int, up_slot0: V3, up_slot1: V3,
                 up_slot2: V3, up_slot3: V3, drho: C, rho: C, ux: C, uy: C, uz: C, usq15: C, jx: C, jy: C, jz: C,
                 mem: V3, solid_node: int, link_p0: int, link_p1: int, link_p2: int, link_m0: V3, link_m1: V3,
                 link_m2: V3, f_in: wp.array2d(dtype=S), flags: wp.array(dtype=wp.uint8), cell: int, fl: wp.uint8,
                 psm_index: wp.array(dtype=wp.int32), psm_particle: wp.array2d(dtype=wp.int32),
                 psm_eps: wp.array2d(dtype=wp.float32), psm_exchange: wp.array2d(dtype=wp.vec3)) -> V19:
        """The PSM solid term of moving grains (Noble & Torczynski), per grain slot k:
            Omega_q   = g_qb - g_q + geq_q(U_p) - geq_qb(U_f or U_p)
        added with weight B_k, and the momentum it gives the fluid (with the links' momentum) written
        to the slot; a cell wholly inside grains is set to the equilibrium at the grains' B-weighted
        velocity."""
        out = f
        slot0 = first_slot
        if entry >= 0:
            s0 = int(-1)
            s1 = int(-1)
            s2 = int(-1)
            sr = int(-1)
            jr = V3()
            if wp.static(SOLID and not MOVING):
                if slot0 < 0 and solid_node >= 0:  # (as for grains at rest)
                    slot0 = claim_slot(psm_particle, entry, node_grain(psm_index, psm_particle, solid_node))
            if wp.static(MOVING):
                # the moving walls' link momenta go to their grains' slots (a grain with no
                # slot here gets one, ε = 0: it only carries the exchange)
                s0 = claim_slot(psm_particle, entry, link_p0)
                s1 = claim_slot(psm_particle, entry, link_p1)
                s2 = claim_slot(psm_particle, entry, link_p2)
                if fl == wp.uint8(5):
                    # the placeholder's content becomes fluid: the grain gives up its momentum
                    own = stored_moments(f_in, cell)
                    jr = V3(own[1], own[2], own[3])
                    big = float(-1.0)
                    for k in range(K):
                        if psm_particle[entry, k] >= 0 and psm_eps[entry, k] > big:
                            big = psm_eps[entry, k]
                            sr = k
                    if sr < 0:  # no grain's ε here (it moved on): the grain of this cell's moving-wall links
                        sr = s0
                    flags[cell] = wp.uint8(0)
            for k in range(K):
                bk = b_slot[k]
                mx = C(0.0)
                my = C(0.0)
                mz = C(0.0)
                if bk > C(0.0):
                    upk = pick_slot(k, up_slot0, up_slot1, up_slot2, up_slot3)
                    upsq15 = C(1.5) * wp.dot(upk, upk)
                    if wp.static(not OMEGA_P):
                        # rest population: Omega_0 = f0eq(U_p) - f0eq(U_f) (zero in the U_p variant);
                        # without it the "source" variant leaks mass at ~B w0 1.5 (U_p² - U_f²) per step
                        out[0] = out[0] + bk * C(wp.static(W[0])) * rho * (usq15 - upsq15)
                    for q in range(1, Q):
                        if wp.static(q % 2 == 1):
                            qb = wp.static(OPP[q])
                            ex = C(wp.static(float(E[q][0])))
                            ey = C(wp.static(float(E[q][1])))
                            ez = C(wp.static(float(E[q][2])))
                            w = C(wp.static(W[q]))
                            # Omega_q   = g_qb - g_q + geq_q(U_p) - geq_qb(U_f or U_p)
                            # Omega_qb  = g_q - g_qb + geq_qb(U_p) - geq_q(U_f or U_p)
                            eq_p = feq_pair(w, drho, rho, ex * upk[0] + ey * upk[1] + ez * upk[2], upsq15)
                            eq_o = eq_p
                            if wp.static(not OMEGA_P):
                                eq_o = feq_pair(w, drho, rho, ex * ux + ey * uy + ez * uz, usq15)
                            om_q = g[qb] - g[q] + eq_p[0] - eq_o[1]
                            om_qb = g[q] - g[qb] + eq_p[1] - eq_o[0]
                            out[q] = out[q] + bk * om_q
                            out[qb] = out[qb] + bk * om_qb
                            d = bk * (om_q - om_qb)  # momentum along e_q given to the fluid
                            mx += d * ex
                            my += d * ey
                            mz += d * ez
                sh = wp.where(k == slot0, C(1.0), C(0.0))
                if b_total > C(0.0):
                    sh = bk / b_total
                if wp.static(not MOVING):  # (moving grains: their links are the moving walls)
                    mx += mem[0] * sh
                    my += mem[1] * sh
                    mz += mem[2] * sh
                if wp.static(MOVING):
                    if k == s0:
                        mx += link_m0[0]
                        my += link_m0[1]
                        mz += link_m0[2]
                    if k == s1:
                        mx += link_m1[0]
                        my += link_m1[1]
                        mz += link_m1[2]
                    if k == s2:
                        mx += link_m2[0]
                        my += link_m2[1]
                        mz += link_m2[2]
                    if k == sr:
                        mx += jr[0]
                        my += jr[1]
                        mz += jr[2]
                psm_exchange[entry, k] = wp.vec3(float(mx), float(my), float(mz))
            if b_total >= C(1.0):
                # a cell wholly inside grains: the undamped swap of the Omega term lets the
                # fictitious interior fluid drift (seen: rho 0.78 inside a grain of a packed
                # bed at 9 cells/d), so set it to equilibrium at the grains' B-weighted velocity;
                # the momentum that takes, rho U_p - j, goes to the grains by their B share
                ubar = up_slot0 * b_slot[0] + up_slot1 * b_slot[1] + up_slot2 * b_slot[2] + up_slot3 * b_slot[3]
                ubar = ubar / b_total
                ubsq15 = C(1.5) * wp.dot(ubar, ubar)
                for q in range(Q):
                    eub = C(wp.static(float(E[q][0]))) * ubar[0] + C(wp.static(float(E[q][1]))) * ubar[1] + \
                        C(wp.static(float(E[q][2]))) * ubar[2]
                    out[q] = equilibrium(C(wp.static(W[q])), drho, rho, eub, ubsq15)
                dmom = ubar * rho - V3(jx, jy, jz)
                for k in range(K):
                    share = b_slot[k] / b_total
                    # the reset's momentum plus what the links gave the pulled populations
                    xch = (dmom + mem) * share
                    if wp.static(MOVING):
                        if k == s0:
                            xch = xch + link_m0
                        if k == s1:
                            xch = xch + link_m1
                        if k == s2:
                            xch = xch + link_m2
                        if k == sr:
                            xch = xch + jr
                    psm_exchange[entry, k] = wp.vec3(float(xch[0]), float(xch[1]), float(xch[2]))
        return out

    # ============================================================== store
    @wp.func(inline=True)
    def stochastic_round(v: float, h: wp.uint32, mult: int) -> S:
        """fp16 stochastic rounding of v (fp32, as stored: scaled): a uniform integer in [0, 2^13)
        (the top 13 bits of the cell's hash h times the population's odd constant mult) added to
        the fp32 bits, then the 13 bits below fp16's mantissa cleared."""
        hq = h * wp.uint32(wp.int32(mult))
        b = (wp.cast(v, wp.int32) + wp.int32(hq >> wp.uint32(19))) & wp.int32(-8192)
        return S(wp.cast(b, wp.float32))

    @wp.func(inline=True)
    def store_populations(f_out: wp.array2d(dtype=S), out: V19, seed: wp.array(dtype=wp.int32), cell: int, me: int,
                          n_cols: int, n_cells: int, lm: wp.uint32, off_m: wp.vec3i, off_p: wp.vec3i):
        """The cell's 19 post-collision populations to its column of f_out, in the storage dtype
        (fp16: stochastically rounded), and with bounce slots each one that heads into a solid node
        also to that node's slot."""
        if wp.static(DITHER):
            # stochastic rounding: round-to-nearest of the stored value would freeze slow modes whose
            # change per step is below an fp16 ulp (a Poiseuille profile stays ~4 % off at tau = 0.8).
            # Adding the uniform integer rounds |v| up with probability (its distance to the fp16
            # below) / ulp: unbiased, exact for normal fp16 values (with the 2^12 scale, all
            # |f - w| > 1.5e-8).  One hashed 32-bit number per cell; population q takes the top 13
            # bits of it times an odd constant (a bijection, so each is uniform).  Four operations per
            # population (docs/performance.md, "Optimisations tried": fp16 storage is bound by
            # instruction issue)
            hc = cell
            if wp.static(cfg.global_hash):
                hc = cell + seed[2]
            h = wp.uint32(wp.randi(wp.rand_init(seed[1], hc)))
        for q in range(Q):
            if wp.static(DITHER):
                v = float(out[q])
                if wp.static(not RAW):
                    v = v * float(wp.static(SCALE))
                sv = stochastic_round(v, h, wp.static(_DITHER_MULT[q]))
            else:
                sv = S(out[q] * C(wp.static(SCALE if (FP16 and not RAW) else 1.0)))
            store_pop(f_out, q, me, n_cols, sv)
            if wp.static(BSLOT and q != 0):
                # population q heads into the solid node cell + e_q: the next step's pull of
                # direction opp(q) there reads it back (halfway bounce-back, no mask before the loads)
                if (lm & wp.uint32(wp.static(1 << OPP[q]))) != wp.uint32(0):
                    to = toward(wp.static(E[q][0]), wp.static(E[q][1]), wp.static(E[q][2]), off_m, off_p)
                    store_pop(f_out, wp.static(OPP[q]), cell + to, n_cells, sv)

    # ============================================================== the fused step
    @wp.kernel(enable_backward=False, module="unique", module_options={"max_unroll": 32, "enable_backward": False},
               cuda_max_registers=cfg.max_registers or None)
    def stream_collide(
        f_in: wp.array2d(dtype=S),
        flags: wp.array(dtype=wp.uint8),
        psm_index: wp.array(dtype=wp.int32),
        psm_particle: wp.array2d(dtype=wp.int32),
        psm_eps: wp.array2d(dtype=wp.float32),
        particle_pos: wp.array(dtype=wp.vec3),
        particle_vel: wp.array(dtype=wp.vec3),
        particle_omega: wp.array(dtype=wp.vec3),
        nx: int,
        ny: int,
        nz: int,
        cell0: int,
        omega_plus: C,
        omega_minus: C,
        tau: C,
        body_force: V3,
        rho_low: C,
        rho_high: C,
        u_low: V3,
        seed: wp.array(dtype=wp.int32),
        f_out: wp.array2d(dtype=S),
        rho_out: wp.array(dtype=C),
        u_out: wp.array(dtype=V3),
        psm_exchange: wp.array2d(dtype=wp.vec3),
        link_mask: wp.array(dtype=wp.uint32),
        active: wp.array(dtype=wp.int32),
        inv_nx: float,
        inv_nxy: float,
        cell_eps: wp.array(dtype=wp.float32),
        row_words: wp.array(dtype=wp.uint64),
        words_per_row: int,
        link_base: wp.array(dtype=wp.int32),
        link_coef: wp.array2d(dtype=wp.float32),
        link_src: wp.array2d(dtype=wp.int32),
    ):
        nxy = nx * ny
        n_cells = nxy * nz
        cell, me, n_cols, x, y, z = locate(wp.tid(), cell0, active, f_in, nx, nxy, n_cells, inv_nx, inv_nxy)
        own_entry = int(-1)  # the cell's entry of the compact list where the launch says it (GRAIN)
        if wp.static(LIST):
            if cell < 0:
                return
        if wp.static(GRAIN):
            own_entry = wp.tid() + cell0
        if wp.static(PLAIN):
            # a cell of the compact list is the grain kernel's
            if psm_index[cell] >= 0:
                return
        lm, fl, skip = solid_cell(cell, n_cells, flags, link_mask, f_out, rho_out, u_out)
        if skip:
            return
        if wp.static(MOVING and not PSM_LIST):  # (no cell of the PSM_LIST is a placeholder)
            if moving_placeholder(cell, own_entry, fl, x, y, z, f_in, f_out, flags, psm_index, psm_particle,
                                  psm_exchange, particle_pos, particle_vel, particle_omega, nx, ny, nz, rho_out,
                                  u_out):
                return
        if wp.static(COVERED_LIST):  # (every cell of it is)
            return
        nb_m, nb_p, off_m, off_p = neighbours(x, y, z, nx, ny, nz, nxy)

        # pull and stream, with the boundaries of links (bounce-back, moving walls, cut links)
        mem = V3()  # momentum the bounces off grains gave the fluid (PSM)
        solid_node = int(-1)  # (with forces) a bounce-back node this cell's links hit, lattice index
        cut_bits = int(0)  # the cut links of the interpolated bounce-back
        link_p0 = int(-1)  # up to three grains whose moving walls this cell's links hit, their momenta
        link_p1 = int(-1)
        link_p2 = int(-1)
        link_m0 = V3()
        link_m1 = V3()
        link_m2 = V3()
        if wp.static(MOVING):
            g, wall_bits = pull_stream_moving(f_in, flags, cell, x, y, z, nb_m, nb_p, nx, ny)
            g, link_p0, link_p1, link_p2, link_m0, link_m1, link_m2 = moving_walls(
                g, wall_bits, cell, x, y, z, off_m, off_p, psm_index, psm_particle, particle_pos, particle_vel,
                particle_omega, nx, ny, nz)
        else:
            g, mem, solid_node, cut_bits = pull_stream(f_in, flags, row_words, words_per_row, lm, cell, me, n_cols,
                                                       x, y, z, nb_m, nb_p, off_m, off_p, nx, ny)
        if wp.static(IBB):
            if cut_bits != 0:
                li = link_base[me]
                dm_links = C(0.0)
                for q in range(1, Q):
                    if (cut_bits & wp.static(1 << q)) != 0:
                        v0 = g[q]
                        force_q = C(0.0)  # 3 w_q (e_q·F) (the parabolic rule's force term)
                        if wp.static(PARA and FORCE):
                            for a in range(3):
                                if wp.static(E[q][a] == 1):
                                    force_q = force_q + C(body_force[a])
                                if wp.static(E[q][a] == -1):
                                    force_q = force_q - C(body_force[a])
                            force_q = force_q * C(wp.static(3.0 * W[q] * (SCALE if RAW else 1.0)))
                        v = interpolated_link(v0, li, wp.static(q), wp.static(OPP[q]), f_in, link_coef, link_src,
                                              n_cols, me, force_q)
                        g[q] = v
                        dm_links = dm_links + (v0 - v)
                        li += 1
                # the mass an interpolated link does not return (f*_opp(x) − f_q(x)) goes to the rest
                # population: the step conserves mass as the half-way bounce-back does
                g[0] = g[0] + dm_links
        # boundaries of faces
        if wp.static(BC_LOW != "none" or BC_HIGH != "none"):
            g = zou_he_faces(g, x, y, z, nx, ny, nz, rho_low, rho_high, u_low)

        # partially saturated cell: total weight B and its share per grain slot
        b_total, entry, b_slot, first_slot, up_slot0, up_slot1, up_slot2, up_slot3 = psm_weights(
            cell, me, own_entry, x, y, z, tau, cell_eps, psm_index, psm_particle, psm_eps, particle_pos, particle_vel,
            particle_omega, nx, ny, nz)

        # moments, velocity and the macroscopic output
        drho, jx, jy, jz, rho, drho_eq, rho_eq = moments(g)
        fvec = fluid_force(body_force, b_total)
        ux, uy, uz, usq15, uf = guo_velocity(rho, jx, jy, jz, fvec)
        if wp.static(MACRO):
            write_macroscopic(rho_out, u_out, cell, rho, ux, uy, uz)

        # collision, forcing, solid term
        om_p, om_m, src_p, src_m = relaxation_rates(omega_plus, omega_minus, b_total)
        out = collide(g, drho_eq, rho_eq, ux, uy, uz, usq15, om_p, om_m, fvec, uf, src_p, src_m)
        if wp.static(FIXED):
            out = psm_term_at_rest(out, g, entry, b_total, b_slot, first_slot, drho, rho, ux, uy, uz, usq15, jx, jy,
                                   jz, mem, solid_node, psm_index, psm_particle, psm_exchange)
        if wp.static(PSM and not FIXED):
            out = psm_term(out, g, entry, b_total, b_slot, first_slot, up_slot0, up_slot1, up_slot2, up_slot3, drho,
                           rho, ux, uy, uz, usq15, jx, jy, jz, mem, solid_node, link_p0, link_p1, link_p2, link_m0,
                           link_m1, link_m2, f_in, flags, cell, fl, psm_index, psm_particle, psm_eps, psm_exchange)

        store_populations(f_out, out, seed, cell, me, n_cols, n_cells, lm, off_m, off_p)

    return stream_collide


@wp.func
def pull_source(x: int, y: int, z: int, o: wp.vec3i, nx: int, ny: int, nz: int, px: int, py: int, pz: int) -> int:
    """Cell index of the node (x, y, z) + o that a pull reads from, wrapped on periodic axes; -1 if
    it lies outside a non-periodic axis."""
    sx = wrap_index(x + o[0], nx, px)
    sy = wrap_index(y + o[1], ny, py)
    sz = wrap_index(z + o[2], nz, pz)
    if sx < 0 or sy < 0 or sz < 0:
        return -1
    return (sz * ny + sy) * nx + sx


@wp.kernel(enable_backward=False)
def build_link_mask(flags: wp.array(dtype=wp.uint8), nx: int, ny: int, nz: int, px: int, py: int, pz: int,
                    src_offsets: wp.array(dtype=wp.vec3i), link_mask: wp.array(dtype=wp.uint32)):
    """Bit 0: the cell is solid; bit q (1..18): the node the pull reads direction q from
    (x + src_offsets[q]) is solid.  Links leaving a non-periodic axis stay 0 (the kernel's
    coordinates handle walls and Zou-He faces)."""
    z, y, x = wp.tid()
    cell = (z * ny + y) * nx + x
    m = wp.uint32(0)
    if flags[cell] != wp.uint8(0):
        m = wp.uint32(1)
    for q in range(1, src_offsets.shape[0]):
        src = pull_source(x, y, z, src_offsets[q], nx, ny, nz, px, py, pz)
        if src >= 0:
            if flags[src] != wp.uint8(0):
                m = m | (wp.uint32(1) << wp.uint32(q))
    link_mask[cell] = m


@wp.kernel(enable_backward=False)
def prime_bounce_slots(f: wp.array2d(dtype=Any), link_mask: wp.array(dtype=wp.uint32), nx: int, ny: int, nz: int,
                       px: int, py: int, pz: int, src_offsets: wp.array(dtype=wp.vec3i), opp: wp.array(dtype=wp.int32)):
    """Fill the bounce slots of a state that no step wrote (``StepConfig.bounce_slots``): for every
    fluid cell c and solid link q (the node s = c - e_q it pulls q from is solid),
    f[q, s] = f[opp(q), c], the bounce-back the step's pull reads at s.  In place: it reads fluid
    cells' populations and writes solid cells' slots, each slot by one cell."""
    z, y, x = wp.tid()
    cell = (z * ny + y) * nx + x
    m = link_mask[cell]
    if (m & wp.uint32(1)) != wp.uint32(0):
        return
    for q in range(1, src_offsets.shape[0]):
        if (m & (wp.uint32(1) << wp.uint32(q))) != wp.uint32(0):
            f[q, pull_source(x, y, z, src_offsets[q], nx, ny, nz, px, py, pz)] = f[opp[q], cell]
