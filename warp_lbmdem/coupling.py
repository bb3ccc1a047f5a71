"""Coupling of grains and fluid: partially saturated cells (Noble & Torczynski 1998).

:class:`PsmLattice` keeps, for one fluid model, the compact list of cells that grains
cover (ε per particle per cell, up to ``PSM_SLOTS`` grains per cell), the grains'
kinematics in lattice units, and the momentum the solid term exchanged in the last fluid
step.  ``update`` re-voxelises (incrementally: only the previous list's cells are cleared),
``update_kinematics`` refreshes velocities only (grains that move less than a re-voxelise
threshold), ``hydrodynamic_forces`` reduces force and torque per grain on the device and
converts them to SI.
"""

import numpy as np
import warp as wp

from .errors import LbmDemError, SceneError
from .kernels import voxelize as vk
from .kernels.collide_stream import PSM_SLOTS
from .lbm import FluidModel, PsmCoupling

FULLY_COVERED = 1.0 - 1e-6  # ε above which a cell of a fixed grain becomes a bounce-back node
# the surface model of moving grains (scene key particles.surface; PsmLattice's surface)
MOVING_SURFACES = ("psm", "bounce_back")
CENTRE_RULE_MARGIN = 0.75  # cells listed beyond a surface with the centre rule (> √2/2, see PsmLattice)


def moving_surface_model_kw(surface):
    """The FluidModel settings a moving-grain surface needs beyond the PSM's: Ladd's staircase
    ("bounce_back") has moving bounce-back nodes and no partially saturated weight."""
    if surface not in MOVING_SURFACES:
        raise SceneError(f"particles.surface must be one of {MOVING_SURFACES}, got {surface!r}")
    return {"moving_solids": True, "psm_weighting": "none"} if surface == "bounce_back" else {}

__all__ = ["PsmLattice", "FixedSolidFraction", "moving_surface_model_kw"]

FORCE_CHUNK = 8  # entries summed per thread before an atomic (vk.hydrodynamic_force)

wp.set_module_options({"enable_backward": False}, vk)


class PsmLattice:
    """Solid fraction and momentum exchange of grains on a fluid lattice.

    model : the FluidModel (must have ``psm=True``).
    n_particles : number of grains.
    dx, dt : lattice spacing (m) and time step (s), for the SI ↔ lattice conversion.
    origin : SI position of the lattice corner (cell (0,0,0) covers [origin, origin + dx]).
    subsamples : points per axis for ε in cells the sphere surface cuts (n³ in all).
    surface : with moving solids (``model.moving_solids``), which cells become moving bounce-back
        nodes: "psm", those wholly inside a grain (Σε ≥ FULLY_COVERED; the cells its surface cuts are
        partially saturated), or "bounce_back", those whose centre lies inside a grain (Ladd's staircase
        surface; the model's ``psm_weighting`` is then "none", and every cell within 0.75 of a surface
        gets an entry for its links' momentum).
    """

    def __init__(self, model: FluidModel, n_particles, dx, dt, origin=(0.0, 0.0, 0.0), subsamples=4,
                 max_radius_m=None, capacity=None, surface="psm"):
        if not model.psm:
            raise ValueError("PsmLattice needs a FluidModel built with psm=True")
        if not (1 <= int(subsamples) <= 16):
            raise SceneError(f"fluid.solid_subsamples must be in 1..16, got {subsamples}")
        self.model = model
        self.device = model.device
        self.n = int(n_particles)
        self.dx = float(dx)
        self.dt = float(dt)
        self.origin = wp.vec3(*[float(o) for o in origin])
        self.subsamples = int(subsamples)
        if surface not in MOVING_SURFACES:
            raise SceneError(f"particles.surface must be one of {MOVING_SURFACES}, got {surface!r}")
        if surface == "bounce_back" and not (model.moving_solids and model.psm_weighting == "none"):
            raise ValueError("surface='bounce_back' needs a FluidModel with moving_solids=True and psm_weighting='none'")
        self.surface = surface
        # cells listed beyond a grain's surface: the centre rule covers a cell whose centre is barely
        # inside, and its neighbours (link midpoints 0.5 to 0.71 from that centre) need entries
        self.margin = CENTRE_RULE_MARGIN if surface == "bounce_back" else 0.0
        nx, ny, nz = model.shape
        r = (max_radius_m / dx) if max_radius_m else 0.5 * min(nx, ny, nz)
        # voxelisation threads per grain: every cell a grain of radius ≤ r (and the margin) can touch
        self.span = vk.box_span(r + self.margin)
        self._max_radius_lu = float(r)
        if capacity is None:
            capacity = int(self.n * (2.0 * (r + self.margin) + 2.0) ** 3 * 0.75) + 64
            capacity = min(capacity, model.cell_count)
        self.capacity = int(capacity)
        d = self.device
        self.arrays = PsmCoupling(d, model.cell_count, self.capacity, self.n)
        if model.fixed_grains:  # the step of grains at rest may read ε per cell (StepConfig.fixed_grains)
            self.arrays.cell_eps = wp.zeros(model.cell_count, dtype=wp.float32, device=d)
        self.radius_lu = wp.zeros(max(self.n, 1), dtype=float, device=d)
        self.cell_count = wp.zeros(model.cell_count, dtype=wp.int32, device=d)
        self.entry_fill = wp.zeros(self.capacity, dtype=wp.int32, device=d)
        self.n_entries = wp.zeros(1, dtype=wp.int32, device=d)
        self.overflow = wp.zeros(3, dtype=wp.int32, device=d)  # [cells, slots, grains beyond max_radius]
        self.force_lu = wp.zeros(max(self.n, 1), dtype=wp.vec3, device=d)
        self.torque_lu = wp.zeros(max(self.n, 1), dtype=wp.vec3, device=d)
        self._host_voxelisations = 0  # counters: a frozen bed must stay at 1
        self._device_voxelisations = wp.zeros(1, dtype=wp.int32, device=d)  # ... inside graphs
        self.force_reductions = 0
        p = model.periodic
        self._dims = (nx, ny, nz, int(p[0]), int(p[1]), int(p[2]))

    # --- geometry -----------------------------------------------------------------------
    def _to_lattice(self, pos, vel, omega, radius):
        wp.launch(vk.particles_to_lattice, dim=self.n,
                  inputs=[pos, vel, omega, radius, self.origin, 1.0 / self.dx, self.dt],
                  outputs=[self.arrays.particle_pos, self.arrays.particle_vel, self.arrays.particle_omega,
                           self.radius_lu], device=self.device)
        nx, ny, nz, px, py, pz = self._dims
        wp.launch(vk.wrap_periodic_positions, dim=self.n, inputs=[nx, ny, nz, px, py, pz],
                  outputs=[self.arrays.particle_pos], device=self.device)

    def update(self, pos, vel, omega, radius, check=True):
        """Re-voxelise the grains (SI wp.arrays of vec3 / float). check: read the overflow flags back."""
        if self.n == 0:
            return
        a = self.arrays
        d = self.device
        self._to_lattice(pos, vel, omega, radius)
        wp.launch(vk.clear_entries, dim=self.capacity,
                  inputs=[self.n_entries, a.psm_cell, a.psm_index, self.cell_count, a.psm_particle, a.psm_eps,
                          self.entry_fill, a.psm_exchange], device=d)
        self.n_entries.zero_()
        if check:
            self.overflow.zero_()  # else the flags accumulate until check_overflow()
        nx, ny, nz, px, py, pz = self._dims
        box = (self.n, self.span**3)
        wp.launch(vk.mark_cells, dim=box, inputs=[a.particle_pos, self.radius_lu, nx, ny, nz, px, py, pz, self.span,
                                                  self.margin],
                  outputs=[self.cell_count, self.overflow], device=d)
        wp.launch(vk.assign_entries, dim=self.model.cell_count,
                  inputs=[self.cell_count, self.capacity], outputs=[self.n_entries, a.psm_index, a.psm_cell,
                                                                    self.overflow], device=d)
        wp.launch(vk.fill_entries, dim=box,
                  inputs=[a.particle_pos, self.radius_lu, nx, ny, nz, px, py, pz, self.subsamples, PSM_SLOTS, self.span,
                          a.psm_index, self.entry_fill, a.psm_particle, a.psm_eps, self.overflow], device=d)
        if self.model.moving_solids:
            wp.launch(vk.update_covered_flags, dim=self.capacity,
                      inputs=[self.n_entries, a.psm_cell, a.psm_index, a.psm_particle, a.psm_eps, float(FULLY_COVERED),
                              int(self.surface == "bounce_back"), a.particle_pos, self.radius_lu,
                              nx, ny, nz, px, py, pz], outputs=[self.model.flags], device=d)
            wp.launch(vk.release_stale_flags, dim=self.model.cell_count, inputs=[a.psm_index],
                      outputs=[self.model.flags], device=d)
            # the two lists of the split fluid step (placeholders, the other entries)
            a.grain_cells.fill_(-1)
            a.covered_cells.fill_(-1)
            a.list_counts.zero_()
            wp.launch(vk.split_entry_cells, dim=self.capacity,
                      inputs=[self.n_entries, a.psm_cell, self.model.flags],
                      outputs=[a.list_counts, a.grain_cells, a.covered_cells], device=d)
        if self.model.fixed_grains:  # the per-cell ε a frozen bed's step reads
            self._fill_solid_fraction(a.cell_eps)
            a.epoch += 1
        if wp.get_device(d).is_capturing:
            wp.launch(_count_event, dim=1, inputs=[self._device_voxelisations], device=d)
        else:
            self._host_voxelisations += 1
        if check:
            self.check_overflow()

    @property
    def voxelisations(self) -> int:
        """Re-voxelisations so far (one small read when graphs counted some on the device)."""
        return self._host_voxelisations + int(self._device_voxelisations.numpy()[0])

    def check_overflow(self):
        """Raise if a voxelisation since the last check overflowed the cell list or a cell's slots."""
        ov = self.overflow.numpy().copy()  # on the CPU numpy() is a view, which zero_() would clear
        self.overflow.zero_()
        if ov[0] > 0:
            raise LbmDemError(f"partially saturated cell list overflowed by {int(ov[0])} cells "
                              f"(capacity {self.capacity}); pass a larger capacity")
        if ov[2] > 0:
            raise LbmDemError(f"{int(ov[2])} grains are larger than the max_radius_m this lattice was built for "
                              f"({self._max_radius_lu * self.dx:.4g} m): pass the largest radius")
        if ov[1] > 0:
            raise LbmDemError(f"{int(ov[1])} cell slots overflowed: more than {PSM_SLOTS} grains share a cell "
                              f"(grains overlap too much for this resolution)")

    def update_kinematics(self, pos, vel, omega, radius):
        """Refresh the grains' lattice position/velocity without re-voxelising."""
        if self.n:
            self._to_lattice(pos, vel, omega, radius)

    # --- forces -------------------------------------------------------------------------
    def hydrodynamic_forces(self, force_out=None, torque_out=None, force_scale=1.0, torque_scale=1.0):
        """Reduce the last step's momentum exchange to a force and torque per grain (lattice units).

        With ``force_out``/``torque_out`` (SI arrays), the forces are also written there,
        multiplied by the scales (ρ Δx⁴/Δt² and ρ Δx⁵/Δt² for SI).
        """
        a = self.arrays
        self.force_lu.zero_()
        self.torque_lu.zero_()
        nx, ny, nz, px, py, pz = self._dims
        ch = FORCE_CHUNK
        wp.launch(vk.hydrodynamic_force, dim=(self.capacity + ch - 1) // ch,
                  inputs=[a.psm_cell, a.psm_particle, a.psm_exchange, a.particle_pos, nx, ny, nz, px, py, pz,
                          self.n_entries, ch], outputs=[self.force_lu, self.torque_lu], device=self.device)
        self.force_reductions += 1
        if force_out is not None:
            _scale_into(self.force_lu, force_scale, force_out)
        if torque_out is not None:
            _scale_into(self.torque_lu, torque_scale, torque_out)
        return self.force_lu, self.torque_lu

    # --- fields -------------------------------------------------------------------------
    def solid_fraction(self):
        """Total ε per cell as a numpy array (nz, ny, nx)."""
        nx, ny, nz = self.model.shape
        eps = wp.zeros(self.model.cell_count, dtype=float, device=self.device)
        self._fill_solid_fraction(eps)
        return eps.numpy().reshape(nz, ny, nx)

    def _fill_solid_fraction(self, eps):
        """eps[cell] = total ε (at most 1) of every cell, 0 outside the grains (device work only)."""
        a = self.arrays
        eps.zero_()
        wp.launch(vk.solid_fraction_field, dim=self.capacity,
                  inputs=[a.psm_cell, a.psm_particle, a.psm_eps, self.n_entries], outputs=[eps], device=self.device)

    def entries_used(self):
        return int(self.n_entries.numpy()[0])


class FixedSolidFraction:
    """Partially saturated cells of a solid fraction fixed per cell, with no grains behind it (a grey-level
    image, ``image.grey``): the step reads ε of every cell (``StepConfig.fixed_grains`` without the
    exchange, one float a cell) and no force is reduced.  The same interface as :class:`PsmLattice` for
    what a frozen run asks of it.

    eps_zyx : (nz, ny, nx) float solid fraction of the model's lattice (this rank's block with its halos)."""

    def __init__(self, model: FluidModel, eps_zyx):
        if not (model.psm and model.fixed_grains and not model.psm_exchange):
            raise ValueError("FixedSolidFraction needs a FluidModel with psm=True, fixed_grains=True and "
                             "psm_exchange=False")
        eps = np.clip(np.asarray(eps_zyx, dtype=np.float32), 0.0, 1.0)
        nx, ny, nz = model.shape
        if eps.shape != (nz, ny, nx):
            raise ValueError(f"solid fraction of shape {eps.shape} for a lattice of (nz, ny, nx) = {(nz, ny, nx)}")
        self.model = model
        self.device = model.device
        self.n = 0
        self.arrays = PsmCoupling(self.device, model.cell_count, 0, 0)
        self.arrays.cell_eps = wp.array(eps.reshape(-1), dtype=wp.float32, device=self.device)
        self.arrays.epoch = 1
        self._eps = eps
        self.voxelisations = 0
        self.force_reductions = 0

    def solid_fraction(self):
        """ε per cell as a numpy array (nz, ny, nx)."""
        return self._eps.copy()

    def entries_used(self):
        """The partially saturated cells: 0 < ε < 1."""
        return int(np.count_nonzero((self._eps > 0.0) & (self._eps < FULLY_COVERED)))

    def check_overflow(self):
        """(No list to overflow.)"""


@wp.kernel(enable_backward=False)
def _count_event(counter: wp.array(dtype=wp.int32)):
    counter[0] = counter[0] + 1


@wp.kernel(enable_backward=False)
def _scale_kernel(src: wp.array(dtype=wp.vec3), s: float, dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[i] * s


def _scale_into(src, s, dst):
    wp.launch(_scale_kernel, dim=dst.shape[0], inputs=[src, float(s)], outputs=[dst], device=dst.device)
