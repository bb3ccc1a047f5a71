"""The fluid: D3Q19 lattice Boltzmann Model, State and Solver.

* :class:`FluidModel` holds what does not change in a run: the lattice shape, τ, the
  collision operator and precision policy, boundaries, solid flags, the body force.
* :class:`FluidState` holds the distributions (``f``, shape ``(19, cells)``, stored as the
  deviation ``f − w``) and the macroscopic ``rho``/``u`` of the last step that asked for
  them.  They are plain ``wp.array``s a user may read or write between steps.
* :class:`FluidSolver` advances ``state_in → state_out`` with one fused kernel launch per
  step (on the CPU, split in z-slabs over a thread pool: results are identical to one
  launch because every thread writes only its own cell).

All quantities here are lattice units; :mod:`warp_lbmdem.units` converts.
"""

import dataclasses
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .errors import SceneError, StabilityError
from .kernels import collide_stream, reduce
from .kernels.collide_stream import (PSM_SLOTS, ROW_PREFIX_SHIFT, StepConfig, build_link_mask, make_step_kernel,
                                      prime_bounce_slots, storage_scale)
from .kernels.lattice import CS2, E, OPP, Q, W
from .units import check_tau, omega_minus_from_lambda

__all__ = ["FluidModel", "FluidState", "FluidSolver", "FluidLayout", "PsmCoupling", "equilibrium", "U_MAX_GUARD"]

wp.set_module_options({"max_unroll": 32, "enable_backward": False}, collide_stream)
wp.set_module_options({"enable_backward": False}, reduce)

PRECISIONS = ("fp16", "fp32", "fp64")
STORAGES = ("lattice", "fluid")
COLLISIONS = ("bgk", "trt")
INTERPOLATION_RULES = ("none", "linear", "quadratic", "cli", "parabolic")
U_MAX_GUARD = 0.3 * math.sqrt(CS2)  # |u| in lattice units where the guard stops a run (Ma 0.3)

_E = np.array(E, dtype=np.float64)
_W = np.array(W, dtype=np.float64)
_NP = {"fp16": np.float16, "fp32": np.float32, "fp64": np.float64}


def equilibrium(rho, u):
    """f_eq for every direction: rho (...), u (..., 3) → (19, ...) float64 (not shifted)."""
    rho = np.asarray(rho, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    eu = np.einsum("qa,...a->q...", _E, u)
    usq = np.sum(u * u, axis=-1)
    w = _W.reshape((Q,) + (1,) * rho.ndim)
    return w * rho * (1.0 + 3.0 * eu + 4.5 * eu * eu - 1.5 * usq)


def _compute_dtype(precision):
    return wp.float64 if precision == "fp64" else wp.float32


class FluidLayout:
    """Where the fluid cells' populations live with ``FluidModel(storage="fluid")``.

    Column r of f holds the r-th fluid (not solid) cell in lattice order, ``cells[r]`` its lattice
    index, so the solid cells of a frozen bed take no memory and share no memory sector with a
    fluid cell.  The step finds a pulled node's column from one 64-bit word per 32 cells of an
    x-row (rows = ny·nz, ``words`` = ceil(nx / 32) words a row) in ``row_words``: the low half
    ``mask`` has bit x % 32 of word x // 32 set where the cell is fluid, the high half ``prefix``
    (from bit ``ROW_PREFIX_SHIFT``) counts the fluid cells of the lattice before that word:
    column = prefix + popc(mask & (bit − 1)); a clear bit is a solid node.  8 bytes per 32 cells
    (3.4 MB at 36 cells/d: cache resident on a GPU); one load per pulled node.
    """

    def __init__(self, solid, device):
        solid = np.asarray(solid, dtype=bool)
        nz, ny, nx = solid.shape
        fluid = ~solid.reshape(nz * ny, nx)
        self.cells_numpy = np.flatnonzero(fluid.reshape(-1)).astype(np.int32)
        self.count = int(len(self.cells_numpy))
        self.cell_count = int(solid.size)
        self.words = (nx + 31) // 32
        padded = np.zeros((nz * ny, self.words * 32), dtype=bool)
        padded[:, :nx] = fluid
        self.mask_numpy = np.packbits(padded, axis=1, bitorder="little").view("<u4").reshape(-1)
        counts = padded.reshape(nz * ny * self.words, 32).sum(axis=1)
        prefix = np.zeros(len(counts), dtype=np.int64)
        np.cumsum(counts[:-1], out=prefix[1:])
        limit = min(2**31, 2**(64 - ROW_PREFIX_SHIFT))  # the column is an int32
        if self.count >= limit:
            raise SceneError(f"storage='fluid' indexes at most {limit - 1} fluid cells, got {self.count}")
        self.cells = wp.array(self.cells_numpy if self.count else np.zeros(1, np.int32), dtype=wp.int32,
                              device=device)
        self.row_words = wp.array(self.mask_numpy.astype(np.uint64) | (prefix.astype(np.uint64) << np.uint64(ROW_PREFIX_SHIFT)),
                                  dtype=wp.uint64, device=device)

    @property
    def columns(self) -> int:
        """Columns of f (at least 1, so that a lattice with no fluid cell still has arrays)."""
        return max(self.count, 1)

    def gather(self, dense):
        """(..., cells) lattice-ordered values → (..., columns) of the fluid cells."""
        dense = np.asarray(dense)
        out = dense[..., self.cells_numpy]
        if self.count == 0:
            out = np.zeros(dense.shape[:-1] + (1,), dtype=dense.dtype)
        return out

    def scatter(self, compact, fill=0):
        """(..., columns) of the fluid cells → (..., cells) lattice order, ``fill`` at solid cells."""
        compact = np.asarray(compact)
        out = np.full(compact.shape[:-1] + (self.cell_count,), fill, dtype=compact.dtype)
        out[..., self.cells_numpy] = compact[..., :self.count]
        return out


@dataclass
class FluidModel:
    """What does not change during a fluid run (lattice units).

    shape : (nx, ny, nz) cells.
    periodic : per axis.  A non-periodic axis other than ``bc_axis`` ends in bounce-back walls.
    bc_axis : axis (0, 1, 2) whose two faces carry Zou-He boundaries, or -1.
    bc_low : "pressure" | "velocity" | "none" on the face at index 0 of bc_axis.
    bc_high : "pressure" | "none" on the last face.
    rho_low, rho_high : prescribed lattice densities of pressure faces (p = ρ/3).
    u_low : prescribed velocity of a velocity face.
    body_force : Guo body force density (lattice units; acceleration since ρ ≈ 1).
    solid : bool array (nz, ny, nx) of bounce-back nodes, or None.
    """

    shape: tuple
    tau: float = 0.8
    collision: str = "trt"
    magic_lambda: float = 3.0 / 16.0
    precision: str = "fp32"
    periodic: tuple = (True, True, True)
    bc_axis: int = -1
    bc_low: str = "none"
    bc_high: str = "none"
    rho_low: float = 1.0
    rho_high: float = 1.0
    u_low: tuple = (0.0, 0.0, 0.0)
    body_force: tuple = (0.0, 0.0, 0.0)
    solid: np.ndarray = None
    psm: bool = False
    psm_weighting: str = "nt"
    psm_omega: str = "particle"  # f_-i^eq(U_p): Zick-Homsy within 3 % at 16 cells/d; "source" is -4..-10 %
    moving_solids: bool = False  # cells wholly inside moving grains become moving bounce-back nodes
    fixed_grains: bool = False  # the partially saturated cells' grains never move (U_p = 0): a lighter kernel
    psm_exchange: bool = True  # write the momentum exchange (False: no hydrodynamic forces are read)
    # "fluid": f holds only the fluid cells of fixed solid flags (FluidLayout; a frozen bed)
    storage: str = "lattice"
    # interpolated bounce-back on the cut links of fixed solids ("linear" | "quadratic"; "none": half-way),
    # with the links' wall distances in ``solid_links`` (warp_lbmdem.solid_links.SolidLinks; set_solid_links)
    interpolation: str = "none"
    solid_links: object = None
    device: object = None
    flags: wp.array = field(init=False, repr=False)

    def __post_init__(self):
        self.shape = tuple(int(n) for n in self.shape)
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise SceneError(f"fluid shape must be three positive cell counts, got {self.shape}")
        self.tau = check_tau(self.tau)
        if self.collision not in COLLISIONS:
            raise SceneError(f"collision must be one of {COLLISIONS}, got {self.collision!r}")
        if self.precision not in PRECISIONS:
            raise SceneError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.psm_weighting not in ("nt", "epsilon", "none"):
            raise SceneError(f"psm_weighting must be 'nt', 'epsilon' or 'none', got {self.psm_weighting!r}")
        if self.psm_weighting == "none" and not self.moving_solids:
            raise SceneError("psm_weighting='none' (no partially saturated cells) is the staircase surface of moving "
                             "grains: it needs moving_solids=True")
        if self.psm_omega not in ("source", "particle"):
            raise SceneError(f"psm_omega must be 'source' or 'particle', got {self.psm_omega!r}")
        if self.storage not in STORAGES:
            raise SceneError(f"storage must be one of {STORAGES}, got {self.storage!r}")
        if self.storage == "fluid" and self.moving_solids:
            raise SceneError("storage='fluid' needs fixed solid flags; moving_solids change them every step")
        if self.interpolation not in INTERPOLATION_RULES:
            raise SceneError(f"interpolation must be one of {INTERPOLATION_RULES}, got {self.interpolation!r}")
        if self.interpolation != "none" and (self.psm or self.moving_solids):
            raise SceneError("interpolated bounce-back is for fixed solid nodes without partially saturated cells")
        self._layout = None
        self.periodic = tuple(bool(p) for p in self.periodic)
        if self.bc_axis not in (-1, 0, 1, 2):
            raise SceneError(f"bc_axis must be -1, 0, 1 or 2, got {self.bc_axis!r}")
        if self.bc_axis >= 0:
            if self.periodic[self.bc_axis]:
                raise SceneError(f"axis {self.bc_axis} carries inlet/outlet faces and cannot be periodic")
            if self.bc_low not in ("pressure", "velocity", "none") or self.bc_high not in ("pressure", "none"):
                raise SceneError(f"bc_low must be pressure|velocity|none and bc_high pressure|none, got "
                                 f"{self.bc_low!r}, {self.bc_high!r}")
        for name in ("rho_low", "rho_high"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SceneError(f"{name} must be a positive lattice density, got {v!r}")
        speed = float(np.linalg.norm(self.u_low))
        if speed / math.sqrt(CS2) >= 0.1:
            raise StabilityError(f"inlet velocity {speed:.4g} (lattice) is Ma {speed / math.sqrt(CS2):.3g}, must be < 0.1")
        self.device = wp.get_device(self.device)
        nx, ny, nz = self.shape
        if self.moving_solids and not self.psm:
            raise SceneError("moving_solids needs psm=True (the grains' cells come from the partially saturated list)")
        if self.moving_solids and self.solid is not None:
            raise SceneError("moving_solids and fixed solid flags cannot be combined")
        if self.moving_solids:
            self.flags = wp.zeros(nx * ny * nz, dtype=wp.uint8, device=self.device)  # set by the voxeliser
        elif self.solid is not None:
            solid = np.asarray(self.solid, dtype=bool)
            if solid.shape != (nz, ny, nx):
                raise SceneError(f"solid flags must have shape (nz, ny, nx) = {(nz, ny, nx)}, got {solid.shape}")
            self.solid = solid
            self.flags = wp.array(solid.reshape(-1).astype(np.uint8), dtype=wp.uint8, device=self.device)
        else:
            self.flags = wp.zeros(1, dtype=wp.uint8, device=self.device)

    def set_solid(self, solid):
        """Replace the solid flag field (before a FluidSolver is built for this model)."""
        nx, ny, nz = self.shape
        solid = np.asarray(solid, dtype=bool)
        if solid.shape != (nz, ny, nx):
            raise SceneError(f"solid flags must have shape (nz, ny, nx) = {(nz, ny, nx)}, got {solid.shape}")
        self.solid = solid
        self.flags = wp.array(solid.reshape(-1).astype(np.uint8), dtype=wp.uint8, device=self.device)
        self._layout = None

    def set_solid_links(self, links, interpolation=None):
        """Solid nodes and cut links of spheres (``solid_links.sphere_links``), with the interpolation
        rule ("linear" | "quadratic"; None keeps the model's; "none" the half-way bounce-back)."""
        if interpolation is not None:
            self.interpolation = interpolation
        if self.interpolation not in INTERPOLATION_RULES:
            raise SceneError(f"interpolation must be one of {INTERPOLATION_RULES}, got {self.interpolation!r}")
        self.set_solid(links.solid)
        self.solid_links = links

    @property
    def fluid_storage(self) -> bool:
        return self.storage == "fluid"

    @property
    def layout(self) -> FluidLayout:
        """The fluid-cells-only layout of f (``storage="fluid"``), built from the solid flags."""
        if not self.fluid_storage:
            raise SceneError("this fluid model stores every lattice cell (storage='lattice'): it has no FluidLayout")
        if self.solid is None:
            raise SceneError("storage='fluid' needs the fixed solid flags (solid= or set_solid) before a state "
                             "or solver is built")
        if self._layout is None:
            self._layout = FluidLayout(self.solid, self.device)
        return self._layout

    @property
    def columns(self) -> int:
        """Columns of a state's f: every cell, or the fluid cells with storage='fluid'."""
        return self.layout.columns if self.fluid_storage else self.cell_count

    @property
    def cell_count(self):
        nx, ny, nz = self.shape
        return nx * ny * nz

    @property
    def omega_plus(self):
        return 1.0 / self.tau

    @property
    def omega_minus(self):
        if self.collision == "bgk":
            return 1.0 / self.tau
        return omega_minus_from_lambda(self.tau, self.magic_lambda)

    @property
    def storage_scale(self) -> float:
        """Stored population / (f - w): 2^12 for fp16 (kernels.collide_stream.FP16_SCALE_LOG2), else 1."""
        return storage_scale(self.precision)

    @property
    def storage_dtype(self):
        return {"fp16": wp.float16, "fp32": wp.float32, "fp64": wp.float64}[self.precision]

    @property
    def compute_dtype(self):
        return _compute_dtype(self.precision)

    @property
    def bytes_per_cell_update(self):
        """Fewest bytes a step moves per cell: 19 populations read and 19 written."""
        return 2 * Q * np.dtype(_NP[self.precision]).itemsize

    def step_config(self, macro=False):
        mask = self.solid is not None and not self.moving_solids
        if self.fluid_storage and not mask:
            raise SceneError("storage='fluid' needs fixed solid flags (solid= or set_solid)")
        return StepConfig(
            precision=self.precision,
            collision=self.collision,
            periodic=self.periodic,
            bc_axis=self.bc_axis,
            bc_low=self.bc_low if self.bc_axis >= 0 else "none",
            bc_high=self.bc_high if self.bc_axis >= 0 else "none",
            solid=self.solid is not None,
            force=any(abs(b) > 0.0 for b in self.body_force),
            psm=self.psm,
            psm_weighting=self.psm_weighting,
            psm_omega=self.psm_omega,
            macro=macro,
            moving_solid=self.moving_solids,
            fixed_grains=bool(self.fixed_grains) and self.psm and not self.moving_solids,
            exchange=bool(self.psm_exchange),
            mask=mask,
            flat_index=Q * self.cell_count < 2**31,  # FluidState.f is a contiguous (Q, n) array
            fluid_storage=self.fluid_storage,
            interpolation=self.interpolation if mask else "none",
        )

    def state(self, rho=1.0, u=(0.0, 0.0, 0.0)):
        """A new state at equilibrium with density rho and velocity u (scalars or (nz,ny,nx[,3]) arrays)."""
        nx, ny, nz = self.shape
        if np.ndim(rho) == 0 and np.shape(u) == (3,):
            return self._uniform_state(float(rho), np.asarray(u, dtype=np.float64))
        rho_a = np.broadcast_to(np.asarray(rho, dtype=np.float64), (nz, ny, nx))
        u_a = np.broadcast_to(np.asarray(u, dtype=np.float64), (nz, ny, nx, 3))
        # f_eq in float64 a block of z-layers at a time (~2^18 cells), straight into the stored form:
        # the host holds the stored populations once, not the float64 equilibrium's temporaries of
        # the whole lattice (memory_plan.state_build_bytes)
        stored = np.empty((Q, nz * ny * nx), dtype=_NP[self.precision])
        layer = ny * nx
        step = max(1, (1 << 18) // max(layer, 1))
        for z0 in range(0, nz, step):
            z1 = min(nz, z0 + step)
            g = equilibrium(rho_a[z0:z1], u_a[z0:z1]) - _W.reshape(Q, 1, 1, 1)
            stored[:, z0 * layer:z1 * layer] = (g.reshape(Q, -1) * self.storage_scale).astype(_NP[self.precision])
        st = FluidState(self)
        st.set_f_lattice(stored)
        del stored
        rho_c, u_c = rho_a.reshape(-1), u_a.reshape(-1, 3)
        if self.fluid_storage:
            # the solid cells hold no populations and no step writes their fields: they read as
            # a step over the whole lattice writes them (ρ = 1, u = 0)
            solid = self.solid.reshape(-1)
            rho_c, u_c = np.where(solid, 1.0, rho_c), np.where(solid[:, None], 0.0, u_c)
        st.rho.assign(wp.array(rho_c, dtype=self.compute_dtype, device=self.device))
        st.u.assign(wp.array(u_c, dtype=st.u.dtype, device=self.device))
        return st


    def _uniform_state(self, rho, u):
        """state() of one density and velocity everywhere: the 19 stored values of one cell (the same float64
        arithmetic and rounding as the lattice-wide build) filled on the device, with no host copy of the
        lattice (a 512³ image's build took minutes on the host)."""
        g = (equilibrium(np.array([rho]), u.reshape(1, 3)) - _W.reshape(Q, 1)).reshape(Q)
        vals = (g * self.storage_scale).astype(_NP[self.precision])
        st = FluidState(self)
        for q in range(Q):
            st.f[q].fill_(vals[q].item())
        C = _NP[self.precision if self.precision == "fp64" else "fp32"]
        solid_fields = self.fluid_storage and (rho != 1.0 or np.any(u != 0.0))
        if not solid_fields:
            st.rho.fill_(C(rho).item())
            st.u.fill_(tuple(C(x).item() for x in u))
        else:  # the solid cells read ρ = 1, u = 0 (as a step over the whole lattice writes them)
            solid = self.solid.reshape(-1)
            st.rho.assign(wp.array(np.where(solid, 1.0, rho), dtype=self.compute_dtype, device=self.device))
            st.u.assign(wp.array(np.where(solid[:, None], 0.0, np.broadcast_to(u, (solid.size, 3))),
                                 dtype=st.u.dtype, device=self.device))
        return st


#: the CUDA block sizes the step kernels' launch probe takes (FluidSolver.set_launch)
BLOCK_DIMS = (32, 64, 96, 128, 192, 256, 384, 512, 1024)


def _step_seed(step: int) -> int:
    """The fp16 dither seed of a step (the same formula as ``reduce.advance_seed``)."""
    return int(step) * 2654435761 % 2147483647


class FluidState:
    """Distributions and macroscopic fields; plain warp arrays.

    With ``FluidSolver(bounce_slots=True)``, the cells inside fixed solids hold, in f, the
    populations their fluid neighbours send into them (the bounce-back the next step reads).  A state
    that a step wrote has them; code that writes ``f`` of fluid cells directly between steps
    calls :meth:`mark_modified`, and the next step refills them first.
    """

    def __init__(self, model: FluidModel):
        self.model = model
        self._bounce_token = None  # the solver whose step wrote this state's bounce slots
        n = model.cell_count
        C = model.compute_dtype
        # (Q, cells), or (Q, fluid cells) with storage="fluid" (FluidModel.layout gives the columns)
        self.f = wp.zeros((Q, model.columns), dtype=model.storage_dtype, device=model.device)
        self.rho = wp.ones(n, dtype=C, device=model.device)
        self.u = wp.zeros(n, dtype=wp.types.vector(3, C), device=model.device)

    def rho_numpy(self):
        nx, ny, nz = self.model.shape
        return self.rho.numpy().reshape(nz, ny, nx)

    def velocity_numpy(self):
        nx, ny, nz = self.model.shape
        return self.u.numpy().reshape(nz, ny, nx, 3)

    def f_numpy(self):
        """Full populations f (not shifted), float64, shape (19, nz, ny, nx); with storage="fluid"
        the solid cells (which hold no populations) read as the rest equilibrium w."""
        nx, ny, nz = self.model.shape
        g = self.f_lattice().astype(np.float64) / self.model.storage_scale
        return g.reshape(Q, nz, ny, nx) + _W.reshape(Q, 1, 1, 1)

    def f_lattice(self):
        """f as stored (f − w, × 2^12 for fp16), shape (19, cells) in lattice order, whatever the
        storage (solid cells of storage="fluid" read 0): the form checkpoints hold."""
        f = self.f.numpy()
        return self.model.layout.scatter(f) if self.model.fluid_storage else f

    def set_f_lattice(self, values):
        """Write f from the stored form of :meth:`f_lattice` ((19, cells), storage dtype or cast)."""
        m = self.model
        values = np.asarray(values).reshape(Q, m.cell_count)
        if m.fluid_storage:
            values = m.layout.gather(values)
        self.f.assign(wp.array(np.ascontiguousarray(values).astype(_NP[m.precision], copy=False),
                               dtype=m.storage_dtype, device=m.device))
        self.mark_modified()

    def mark_modified(self):
        """f was written from outside a step: the next step refills the bounce slots first."""
        self._bounce_token = None

    def copy_from(self, other):
        self._bounce_token = other._bounce_token
        wp.copy(self.f, other.f)
        wp.copy(self.rho, other.rho)
        wp.copy(self.u, other.u)


class PsmCoupling:
    """Arrays the fused kernel reads for partially saturated cells (filled by the coupling).

    psm_index[cell] : entry of the cell in the compact list, or -1;
    psm_particle[entry, k], psm_eps[entry, k] : up to PSM_SLOTS particles and their ε;
    particle_pos/vel/omega : particle kinematics in lattice units;
    psm_exchange[entry, k] : momentum the solid term gave the fluid this step;
    grain_cells, covered_cells : moving grains, the list's cells that are not placeholders and those
    that are (the split step's two grain kernels).
    """

    def __init__(self, device, n_cells, n_entries, n_particles):
        self.psm_index = wp.full(n_cells, -1, dtype=wp.int32, device=device)
        self.psm_particle = wp.full((max(n_entries, 1), PSM_SLOTS), -1, dtype=wp.int32, device=device)
        self.psm_eps = wp.zeros((max(n_entries, 1), PSM_SLOTS), dtype=wp.float32, device=device)
        self.psm_cell = wp.full(max(n_entries, 1), -1, dtype=wp.int32, device=device)
        self.psm_exchange = wp.zeros((max(n_entries, 1), PSM_SLOTS), dtype=wp.vec3, device=device)
        # moving grains (FluidModel.moving_solids), for the split step: the cells of the entries that are
        # not placeholders and those that are, each list -1 past its end (filled by PsmLattice.update)
        self.grain_cells = wp.full(max(n_entries, 1), -1, dtype=wp.int32, device=device)
        self.covered_cells = wp.full(max(n_entries, 1), -1, dtype=wp.int32, device=device)
        self.list_counts = wp.zeros(2, dtype=wp.int32, device=device)
        self.particle_pos = wp.zeros(max(n_particles, 1), dtype=wp.vec3, device=device)
        self.particle_vel = wp.zeros(max(n_particles, 1), dtype=wp.vec3, device=device)
        self.particle_omega = wp.zeros(max(n_particles, 1), dtype=wp.vec3, device=device)
        # total ε per cell, for grains at rest (FluidModel.fixed_grains); filled by the coupling,
        # which advances ``epoch`` each time it does (a fluid-storage solver then gathers it again)
        self.cell_eps = wp.zeros(1, dtype=wp.float32, device=device)
        self.epoch = 0


class FluidSolver:
    """Advances a :class:`FluidState` one step with the fused stream-collide kernel.

    threads : CPU thread-pool size for slab launches (default: one per core; 1 = single launch).
    compact : with fixed solids (a frozen bed), launch the steps that write no macroscopic fields
        over a list of the fluid cells instead of the whole lattice, so no warp carries threads
        of cells inside grains; default (None): ``FluidSolver.compact_default`` on CUDA, off on
        the CPU (whose slab threads skip solid cells cheaply).
    moving_split : moving grains (``FluidModel.moving_solids``): step the cells with no partially
        saturated entry with a lean kernel (no grain code) over the lattice and the compact list's
        cells with grain kernels (``StepConfig.moving_part``), instead of one fused kernel; the same
        arithmetic per cell (bit-identical populations).  "lists" (or True): two grain kernels, one
        over the placeholders and one over the other entries (``PsmCoupling.covered_cells``,
        ``grain_cells``); "grain": one grain kernel over the whole list; False or "off": the fused
        kernel (the default).  Default (None): ``FluidSolver.moving_split_default``, or the environment variable
        ``LBMDEM_MOVING_SPLIT`` (``off`` or 0, ``grain``, ``lists``).  A block of a split lattice
        (``owned``) runs fused.
    owned : (z_lo, z_hi), the z-layers a step updates (default: all).  A block of a lattice split
        over MPI ranks (:mod:`warp_lbmdem.distributed`) updates its own layers and reads the halo
        layers around them, which the exchange fills; :meth:`launch_region` then runs a part of a
        step (the layers next to a neighbour first, the interior while the messages travel).
    """

    # off: the frozen default bed at 36 cells/d steps slower over the list than over the lattice
    # (H200 0.840 against 0.807 ms; H100 0.994 against 0.774 ms; docs/performance.md, "Optimisations tried")
    compact_default = False
    # off: storing the bounce-back in the solid nodes' slots (so that the pull's loads need not wait
    # for the link mask) made the frozen bed's kernel slower on an H100, 1.000 against 0.774 ms
    # (docs/performance.md, "Optimisations tried"); kept as an option, bit-identical to the pull
    bounce_slots_default = False
    # moving grains step in one fused kernel: the split into three kernels (a lean one over the cells with
    # no partially saturated entry, one over the placeholders, one over the other entries) is bit-identical
    # but measured slower on an H100 and on the CPU (docs/performance.md); kept as an option ("lists", "grain")
    moving_split_default = "off"

    def __init__(self, model: FluidModel, threads=None, compact=None, bounce_slots=None, owned=None,
                 hash_offset=None, moving_split=None):
        self.model = model
        nz_all = model.shape[2]
        self.owned = (0, nz_all) if owned is None else (int(owned[0]), int(owned[1]))
        if not 0 <= self.owned[0] < self.owned[1] <= nz_all:
            raise SceneError(f"owned layers {self.owned} must lie inside the lattice's {nz_all} z-layers")
        self.device = model.device
        mask = model.step_config().mask
        fluid_storage = model.fluid_storage
        if compact is None:
            compact = self.compact_default and self.device.is_cuda
        sharp = model.interpolation != "none"  # (the interpolated links read the lattice's own pull)
        self.compact = bool(compact) and mask and not fluid_storage and not sharp
        self.bounce_slots = bool(self.bounce_slots_default if bounce_slots is None else bounce_slots) and mask \
            and not fluid_storage and not sharp
        self._token = object()  # marks the states whose bounce slots this solver's steps wrote
        # hash_offset: the global index of local cell 0 (a block of a split lattice: its fp16 dither is
        # the whole lattice's); None: one rank's kernel
        self._hash_offset = hash_offset
        if moving_split is None:
            moving_split = os.environ.get("LBMDEM_MOVING_SPLIT", self.moving_split_default)
        mode = {True: "lists", False: "off", "1": "lists", "0": "off"}.get(moving_split, moving_split)
        if mode not in ("off", "grain", "lists"):
            raise SceneError(f"moving_split must be off, grain or lists (LBMDEM_MOVING_SPLIT), got {moving_split!r}")
        self.moving_split = mode != "off" and model.moving_solids and self.owned == (0, nz_all)
        self.moving_split_mode = mode if self.moving_split else "off"
        grain_parts = {"grain": ("grain",), "lists": ("psm", "covered")}.get(self.moving_split_mode, ())
        part = "plain" if self.moving_split else "all"
        # (split: the plain kernel; _grain_kernels holds the kernels of the compact list's cells)
        self._part = part
        self.block_dim = 256  # threads per CUDA block of the step kernels (set_launch)
        self.max_registers = 0  # registers per thread the step kernels are capped at (0: the compiler's choice)
        self._kernels = self._step_kernels()
        # the grain kernels of the split: {macro: [(part, kernel), ...]}
        self._grain_kernels = {m: [(part, make_step_kernel(dataclasses.replace(
            model.step_config(macro=m), global_hash=hash_offset is not None, moving_part=part)))
            for part in grain_parts] for m in (False, True)} if grain_parts else {}
        C = model.compute_dtype
        self._V3 = wp.types.vector(3, C)
        d = self.device
        self._dummy_rho = wp.zeros(1, dtype=C, device=d)
        self._dummy_u = wp.zeros(1, dtype=self._V3, device=d)
        self._no_psm = PsmCoupling(d, 1, 1, 1)
        self._bad = wp.zeros(1, dtype=wp.int32, device=d)
        self._umax = wp.zeros(1, dtype=wp.float32, device=d)
        self._totals = wp.zeros(4, dtype=wp.float64, device=d)
        nz = model.shape[2]
        if threads is None:
            threads = os.cpu_count() or 1
        self.threads = max(1, min(int(threads), nz)) if self.device.is_cpu else 1
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._recorded = {}
        # [step, seed of that step's stochastic rounding, the block's first global cell]: advanced on the device after each fp16
        # step, so a captured graph draws fresh dither every replay
        self._seed = wp.zeros(3, dtype=wp.int32, device=d)
        if hash_offset is not None:
            self._seed.assign(np.array([0, 0, int(hash_offset)], dtype=np.int32))
        self._link_mask = wp.zeros(1, dtype=wp.uint32, device=d)
        self._active = wp.zeros(1, dtype=wp.int32, device=d)
        self._row_words = wp.zeros(1, dtype=wp.uint64, device=d)
        self._words_per_row = 0
        self._eps_columns = {}  # fluid storage: id(psm) -> [epoch, ε per column]
        if fluid_storage:
            # no link mask: the layout's row tables say which pulled nodes are solid
            lay = model.layout
            self._active = lay.cells
            self._n_active = lay.count
            self._row_words, self._words_per_row = lay.row_words, lay.words
        elif mask:
            nx, ny, nz = model.shape
            p = model.periodic
            offsets = wp.array([wp.vec3i(*[-e for e in E[q]]) for q in range(Q)], dtype=wp.vec3i, device=d)
            self._mask_args = [nx, ny, nz, int(p[0]), int(p[1]), int(p[2]), offsets]  # the lattice's pull sources
            self._opp = wp.array(np.asarray(OPP, dtype=np.int32), dtype=wp.int32, device=d)
            self._link_mask = wp.zeros(model.cell_count, dtype=wp.uint32, device=d)
            wp.launch(build_link_mask, dim=(nz, ny, nx), inputs=[model.flags, *self._mask_args],
                      outputs=[self._link_mask], device=d)
            if self.compact:
                fluid = np.flatnonzero((self._link_mask.numpy() & 1) == 0).astype(np.int32)
                self._active = wp.array(fluid if len(fluid) else np.zeros(1, np.int32), dtype=wp.int32, device=d)
                self._n_active = len(fluid)
        self._link_base = wp.zeros(1, dtype=wp.int32, device=d)
        from .solid_links import link_coef_columns

        self._link_coef = wp.zeros((1, link_coef_columns(model.interpolation)), dtype=wp.float32, device=d)
        self._link_src = wp.zeros((1, 2), dtype=wp.int32, device=d)
        self.link_rules = None
        if model.interpolation != "none" and mask:
            self._build_link_tables()
        self._advance = None
        self._steps = 0

    def _build_link_tables(self):
        """The interpolated bounce-back's compact link list (warp_lbmdem.solid_links.link_tables)."""
        from .solid_links import link_tables

        m = self.model
        links = m.solid_links
        if links is None or links.solid.shape != m.solid.shape or not np.array_equal(links.solid, m.solid):
            raise SceneError("interpolation needs the model's cut links (FluidModel.set_solid_links) for its solid nodes")
        columns = None
        if m.fluid_storage:
            lay = m.layout
            columns = np.full(m.cell_count, -1, dtype=np.int64)
            columns[lay.cells_numpy] = np.arange(lay.count)
        base, coef, src, self.link_rules = link_tables(links, m.shape, m.periodic, m.interpolation, columns,
                                                       lambda_minus=1.0 / m.omega_minus - 0.5)
        d = self.device
        self._link_base = wp.array(base, dtype=wp.int32, device=d)
        if len(coef):
            self._link_coef = wp.array(coef, dtype=wp.float32, device=d)
            self._link_src = wp.array(src, dtype=wp.int32, device=d)

    @property
    def link_bytes(self) -> int:
        """Bytes of the interpolated bounce-back's link tables (0 without)."""
        if self.link_rules is None:
            return 0
        from .solid_links import link_table_bytes

        n = int(sum(self.link_rules.values()))
        return int(self._link_base.shape[0]) * 4 + n * link_table_bytes(self.model.interpolation)

    @property
    def steps_done(self) -> int:
        return self._steps

    @steps_done.setter
    def steps_done(self, value):
        """Set the step counter (a resumed run), and with it the fp16 dither seed."""
        self._steps = int(value)
        self._seed.assign(wp.array(np.array([self._steps, _step_seed(self._steps), self._hash_offset or 0],
                                            dtype=np.int32), dtype=wp.int32, device="cpu"))

    def _inputs(self, state_in, state_out, macro, psm, cell0, active=None):
        m = self.model
        C = m.compute_dtype
        nx, ny, nz = m.shape
        p = psm if psm is not None else self._no_psm
        return [
            state_in.f,
            m.flags,
            p.psm_index,
            p.psm_particle,
            p.psm_eps,
            p.particle_pos,
            p.particle_vel,
            p.particle_omega,
            nx,
            ny,
            nz,
            cell0,
            C(m.omega_plus),
            C(m.omega_minus),
            C(m.tau),
            self._V3(*[float(b) for b in m.body_force]),
            C(m.rho_low),
            C(m.rho_high),
            self._V3(*[float(v) for v in m.u_low]),
            self._seed,
            state_out.f,
            state_out.rho if macro else self._dummy_rho,
            state_out.u if macro else self._dummy_u,
            p.psm_exchange,
            self._link_mask,
            self._active if active is None else active,
            float(np.float32(1.0 / nx)),
            float(np.float32(1.0 / (nx * ny))),
            self._cell_eps(p),
            self._row_words,
            self._words_per_row,
            self._link_base,
            self._link_coef,
            self._link_src,
        ]

    def _cell_eps(self, psm):
        """The per-cell ε the step reads: the coupling's lattice field, or with storage="fluid" its
        values at the fluid cells, one per column (gathered again when the coupling refilled it)."""
        if not self.model.fluid_storage or psm.cell_eps.shape[0] != self.model.cell_count:
            return psm.cell_eps
        entry = self._eps_columns.get(id(psm))
        if entry is None:
            entry = [None, wp.zeros(self.model.columns, dtype=wp.float32, device=self.device), psm]
            self._eps_columns[id(psm)] = entry
        if entry[0] != psm.epoch:
            lay = self.model.layout
            if lay.count:
                wp.launch(reduce.gather_float, dim=lay.count, inputs=[psm.cell_eps, lay.cells], outputs=[entry[1]],
                          device=self.device)
            entry[0] = psm.epoch
        return entry[1]

    # indices of the kernel's scalar parameters that may change between steps (see _inputs)
    _SCALARS = slice(12, 19)

    def _scalars(self):
        m = self.model
        return (float(m.omega_plus), float(m.omega_minus), float(m.tau), tuple(float(b) for b in m.body_force),
                float(m.rho_low), float(m.rho_high), tuple(float(v) for v in m.u_low))

    def _as_params(self, scalars):
        C = self.model.compute_dtype
        return [self._V3(*v) if isinstance(v, tuple) else C(v) for v in scalars]

    def _layer_start(self, z):
        """The first thread index (lattice cell, or fluid-storage column) of z-layer ``z``."""
        nx, ny, _ = self.model.shape
        if self.model.fluid_storage:
            return int(np.searchsorted(self.model.layout.cells_numpy, z * nx * ny))
        return z * nx * ny

    def _region_ranges(self, region):
        """(first thread, count) of each launch of a step over the owned layers (``region`` None) or
        over the given z-ranges ((z_a, z_b), ...): equal parts for the slab threads."""
        spans = [self.owned] if region is None else list(region)
        ranges = []
        for za, zb in spans:
            a, b = self._layer_start(za), self._layer_start(zb)
            parts = self.threads if (zb - za) > 1 or len(spans) == 1 else 1
            bounds = np.linspace(a, b, parts + 1).astype(int)
            ranges += [(int(s), int(e - s)) for s, e in zip(bounds[:-1], bounds[1:]) if e > s]
        return ranges

    def _launches(self, state_in, state_out, macro, psm, region=None):
        """Recorded launches (one per slab) for this buffer pair, built once and reused.

        Re-packing 24 kernel arguments costs ~170 µs a launch on the CPU; a recorded launch
        ~30 µs.  The scalars that a user may change between steps (τ, force, face densities)
        are compared and re-set when they changed.
        """
        m = self.model
        if self.moving_split and region is not None:
            raise ValueError("the split moving-grain step (moving_split) runs whole steps: build the solver "
                             "with moving_split=False to launch regions")
        key = (id(state_in.f), id(state_out.f), id(state_out.rho), id(state_out.u), bool(macro), id(psm),
               id(m.flags), region)
        entry = self._recorded.get(key)
        scalars = self._scalars()
        if entry is None:
            kernel = self._kernels[bool(macro)]
            nx, ny, nz = m.shape
            if region is not None or self.owned != (0, nz):
                # a block of a split lattice: its own layers (or a part of them), in slabs
                ranges = self._region_ranges(region)
            elif m.fluid_storage:
                # thread r: column r (the r-th fluid cell); on the CPU, equal slabs of columns
                bounds = np.linspace(0, self._n_active, self.threads + 1).astype(int)
                ranges = [(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
            elif self.compact and not macro:
                # one launch over the fluid cells (thread t: the t-th of the list)
                ranges = [(0, self._n_active)] if self._n_active else []
            else:
                # one launch per slab z in [a, b): cells a·nx·ny + t
                bounds = np.linspace(0, nz, self.threads + 1).astype(int) * (nx * ny)
                ranges = [(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
            launches = [wp.launch(kernel, dim=n, inputs=self._inputs(state_in, state_out, macro, psm, cell0),
                                  device=self.device, record_cmd=True, block_dim=self.block_dim) for cell0, n in ranges]
            if self.moving_split:
                # the grain kernels over their lists' fixed capacity (threads past a list's end return);
                # each writes its list's cells, the plain kernel the others, so the launches run in any
                # order (or at once).  On the CPU in 4 parts per slab thread, first in the pool's queue:
                # a list fills the front of its capacity, and the pool balances the parts
                cells = {"grain": psm.psm_cell, "psm": psm.grain_cells, "covered": psm.covered_cells}
                parts = 4 * self.threads if self.threads > 1 else 1
                grain_launches = []
                for part, grain_kernel in self._grain_kernels[bool(macro)]:
                    cap = int(cells[part].shape[0])
                    bounds = np.linspace(0, cap, parts + 1).astype(int)
                    grain_launches += [wp.launch(grain_kernel, dim=int(b - a),
                                                 inputs=self._inputs(state_in, state_out, macro, psm, int(a),
                                                                     cells[part]),
                                                 device=self.device, record_cmd=True)
                                       for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
                launches = grain_launches + launches
            entry = [launches, scalars, (state_in, state_out, psm)]  # keep the arrays alive with the key
            self._recorded[key] = entry
        elif entry[1] != scalars:
            for launch in entry[0]:
                for i, v in zip(range(self._SCALARS.start, self._SCALARS.stop), self._as_params(scalars)):
                    launch.set_param_at_index(i, v)
            entry[1] = scalars
        return entry[0]

    def _step_kernels(self):
        m_ = self.model
        return {m: make_step_kernel(dataclasses.replace(m_.step_config(macro=m), compact=self.compact and not m,
                                                        bounce_slots=self.bounce_slots,
                                                        global_hash=self._hash_offset is not None,
                                                        moving_part=self._part, max_registers=self.max_registers))
                for m in (False, True)}

    def set_launch(self, block_dim=256, max_registers=0):
        """A probe of the step kernels' launch on CUDA: ``block_dim`` threads a block and at most
        ``max_registers`` registers a thread (0: the compiler's choice), which together set how many
        warps an SM holds.  The kernels are rebuilt and the recorded launches dropped (a Simulation's
        graphs must be dropped too: ``Simulation.set_fluid_launch``)."""
        if int(block_dim) not in BLOCK_DIMS:
            raise ValueError(f"block_dim must be a multiple of 32 in 32..1024 that the probe knows, got {block_dim}")
        if not (int(max_registers) == 0 or 32 <= int(max_registers) <= 255):
            raise ValueError(f"max_registers must be 0 (the compiler's choice) or 32..255, got {max_registers}")
        self.block_dim, self.max_registers = int(block_dim), int(max_registers)
        self._kernels = self._step_kernels()
        self._recorded.clear()

    def step(self, state_in: FluidState, state_out: FluidState, macro=False, psm: PsmCoupling = None):
        """One fused step; with macro=True state_out.rho/u hold this step's fields."""
        m = self.model
        if m.psm and psm is None:
            raise ValueError("this fluid model has partially saturated cells: pass psm=")
        self.ensure_bounce_slots(state_in)
        self.launch_region(state_in, state_out, macro, psm)
        self.finish_step(state_out)

    def launch_region(self, state_in: FluidState, state_out: FluidState, macro=False, psm: PsmCoupling = None,
                      region=None, wait=True):
        """The launches of one step over the owned layers (``region`` None) or the z-ranges given, without
        the step's books (:meth:`finish_step` ends the step).  wait=False: on the CPU's slab threads,
        return the futures (the caller waits on them, e.g. while MPI messages travel)."""
        m = self.model
        if m.psm and psm is None:
            raise ValueError("this fluid model has partially saturated cells: pass psm=")
        p = psm if psm is not None else self._no_psm
        launches = self._launches(state_in, state_out, macro, p, None if region is None else tuple(region))
        if m.fluid_storage:
            self._cell_eps(p)  # re-gathered if the coupling refilled ε since the launches were recorded
        if self._pool is None or (len(launches) == 1 and wait) or self.device.is_capturing:
            for launch in launches:  # a capture records the launches of its own thread only
                launch.launch()
            return []
        futures = [self._pool.submit(launch.launch) for launch in launches]
        if not wait:
            return futures
        for fu in futures:
            fu.result()
        return []

    def finish_step(self, state_out: FluidState):
        """The books of a step whose launches ran (the fp16 dither seed, the step counter)."""
        m = self.model
        if m.precision == "fp16":
            if self._advance is None:
                self._advance = wp.launch(reduce.advance_seed, dim=1, inputs=[self._seed], device=self.device,
                                          record_cmd=True)
            self._advance.launch()
        self._steps += 1
        state_out._bounce_token = self._token if self.bounce_slots else None

    def ensure_bounce_slots(self, state: FluidState):
        """Prime ``state``'s bounce slots unless a step of this solver wrote them (call it before a
        graph capture, so the graph does not hold the priming)."""
        if self.bounce_slots and state._bounce_token is not self._token:
            self.prime_bounce_slots(state)

    def prime_bounce_slots(self, state: FluidState):
        """Write the bounce-back populations of ``state``'s fluid cells into the slots of the solid
        nodes they head into (``bounce_slots``), as a step would have; in place."""
        nx, ny, nz = self.model.shape
        wp.launch(prime_bounce_slots, dim=(nz, ny, nx), inputs=[state.f, self._link_mask, *self._mask_args, self._opp],
                  device=self.device)
        state._bounce_token = self._token

    def check(self, state: FluidState, step=None, u_max=U_MAX_GUARD):
        """Raise StabilityError if ρ or u of ``state`` (its last macro step) is non-finite or |u| > u_max.

        Returns the largest |u| found.  One small device→host copy.
        """
        self._bad.fill_(2**31 - 1)
        self._umax.zero_()
        wp.launch(reduce.stability_check, dim=self.model.cell_count,
                  inputs=[state.rho, state.u, float(u_max), self._bad, self._umax], device=self.device)
        bad = int(self._bad.numpy()[0])
        umax = float(self._umax.numpy()[0])
        if bad != 2**31 - 1:
            nx, ny, nz = self.model.shape
            # report the worst cell (largest |u|, non-finite first), nearer the origin of a blow-up
            # than the lowest-index bad cell the reduction found
            speeds = np.linalg.norm(state.u.numpy().reshape(-1, 3), axis=1)
            rhos = state.rho.numpy().reshape(-1)
            worst = np.where(np.isfinite(speeds) & np.isfinite(rhos) & (rhos > 0), speeds, np.inf)
            bad = int(np.argmax(worst))
            cell = (bad % nx, (bad // nx) % ny, bad // (nx * ny))
            r = float(state.rho.numpy()[bad])
            v = state.u.numpy()[bad]
            speed = float(np.linalg.norm(v))
            what = "non-finite" if not (math.isfinite(r) and math.isfinite(speed)) else (
                f"|u| = {speed:.3g} > {u_max:.3g} (Ma {speed / math.sqrt(CS2):.2f})" if speed > u_max else
                f"density {r:.3g} <= 0")
            raise StabilityError(f"fluid blew up at step {step}: {what} at cell (x, y, z) = {cell} "
                                 f"(rho = {r:.4g}, u = {np.round(v, 5).tolist()}); "
                                 f"lower the driving force or raise tau / resolution",
                                 step=step, cell=cell)
        return umax

    def totals(self, state: FluidState, placeholders: bool = False):
        """(mass, momentum vec) of the fluid cells, summed in float64 on the device.

        placeholders: also the cells inside moving grains (``moving_solids``), whose mass is
        the fluid they swallowed (fluid plus placeholders conserve mass)."""
        m = self.model
        self._totals.zero_()
        use = 0
        if m.solid is not None or m.moving_solids:
            use = 2 if (placeholders and m.moving_solids) else 1
        n = m.cell_count
        if m.fluid_storage:  # every column is a fluid cell
            n, use = m.layout.count, 0
        if n:
            wp.launch(reduce.total_mass_momentum, dim=n,
                      inputs=[state.f, m.flags, use, wp.float64(1.0 / m.storage_scale), self._totals],
                      device=self.device)
        t = self._totals.numpy()
        return float(t[0]), t[1:4].copy()

    def run(self, state_a: FluidState, state_b: FluidState, steps, check_interval=100, psm=None):
        """Advance ``steps`` steps swapping the two buffers; returns the state holding the result.

        The last step writes macroscopic fields; every ``check_interval`` steps the guard runs.
        """
        for s in range(steps):
            last = s == steps - 1
            check = check_interval > 0 and ((s + 1) % check_interval == 0)
            self.step(state_a, state_b, macro=last or check, psm=psm)
            state_a, state_b = state_b, state_a
            if check or last:
                self.check(state_a, step=self.steps_done)
        return state_a

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
