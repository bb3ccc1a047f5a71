"""The scheduler: a :class:`Simulation` builds only the stages a scene needs and runs them.

* permeability (grains frozen): packing → voxelise once → fluid steps with the solid term
  → permeability from the plane-averaged pressure and the discharge velocity.  No DEM step
  and no re-voxelisation (``counters`` proves it).
* sphere_array, poiseuille: fluid only (plus a fixed sphere for the array).
* packing: DEM only.
* settling_sphere, fluidization (grains move): voxelise → fluid step → hydrodynamic force
  and torque → n = ceil(Δt_LBM / Δt_DEM) DEM sub-steps with that force held → repeat.

The scheduler never parses TOML (it takes a :class:`~warp_lbmdem.scene.Scene`) and never
writes a file (``warp_lbmdem.run`` does); the user may run a callback or a kernel on the
live arrays (``sim.fluid_state.f``, ``sim.particles.position`` …) between ``step()`` calls.
"""

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .coupling import PsmLattice, moving_surface_model_kw
from .kernels import integrate as ki
from .kernels import voxelize as vk
from .errors import LbmDemError, SceneError, StabilityError
from .lbm import FluidModel, FluidSolver
from .references import (array_drag_coefficient, carman_kozeny_k, compare_settling_history, duct_k,  # noqa: F401
                         match_settling_experiment, settling_experiment, settling_reference,
                         terminal_velocity)  # (carman_kozeny_k: public here)
from .units import G, LatticeUnits, check_lattice_drive  # noqa: F401

__all__ = ["Simulation", "Results", "carman_kozeny_k"]

# a moving bed is re-voxelised once some grain has moved this many cells since the last
# voxelisation; in between only the grains' velocities (U_p + ω × r) are refreshed
REVOXELISE_CELLS = 0.05


class _StageClock:
    """Adds synchronised stage times to a dict (no-op without one)."""

    def __init__(self, device, timers):
        self.device = device
        self.timers = timers
        if timers is not None:
            wp.synchronize_device(device)
            self.t = time.perf_counter()

    def lap(self, name):
        if self.timers is None:
            return
        wp.synchronize_device(self.device)
        t = time.perf_counter()
        self.timers[name] = self.timers.get(name, 0.0) + (t - self.t)
        self.t = t


@dataclass
class Results:
    """What a run measured (SI).  ``as_dict`` gives the results.json payload."""

    scene: str
    kind: str
    device: str
    steps: int = 0
    converged: bool = False
    wall_time_s: float = 0.0
    porosity: float = float("nan")
    porosity_uncertainty: float = float("nan")
    k_m_s: float = float("nan")
    K_m2: float = float("nan")
    hydraulic_gradient: float = float("nan")
    discharge_velocity_m_s: float = float("nan")
    pressure_drop_pa: float = float("nan")
    reynolds: float = float("nan")
    mach: float = float("nan")
    d50_m: float = float("nan")
    carman_kozeny_k_m_s: float = float("nan")
    units: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def as_dict(self):
        d = dict(self.__dict__)
        return d


class Simulation:
    """Build and run a scene.

    scene : a validated Scene (``load_scene``).
    device : Warp device (default: Warp's current device).
    packing : a Packing to use instead of the scene's (tests, resumed runs).
    image : scene.kind = "image": a numpy array (segmented by image.solid_labels, axes image.axis_order)
        or a :class:`warp_lbmdem.image.ImageSample` instead of image.file.
    flow_axis : scene.kind = "image": run along this axis (0, 1, 2) instead of domain.flow_axis (the tensor's runs).
    comm : an MPI communicator of several ranks to split the lattice over (z-slabs,
        :mod:`warp_lbmdem.distributed`), "auto" (default: MPI.COMM_WORLD when the process was started
        as one of several ranks, e.g. ``mpiexec -n 2``) or None (one rank).  On N ranks every rank builds
        its block; the measurements are reduced over the ranks, so every rank holds the same results.
    """

    def __init__(self, scene, device=None, packing=None, log=None, initial_fields=None, image=None, flow_axis=None,
                 comm="auto"):
        self.scene = scene
        if comm == "auto":
            from .distributed import world

            comm = world()
        self.comm = comm if comm is not None and comm.Get_size() > 1 else None
        self.slab = None  # the rank's block (distributed.Slab) on several ranks
        self.device = wp.get_device(device)
        self.log = log or (lambda msg: None)
        self.step_count = 0
        self.dem_steps = 0
        self.history = {"step": [], "discharge_velocity_m_s": [], "pressure_drop_pa": [], "k_m_s": []}
        self.callbacks = []
        self.use_graphs = None  # None: graphs on CUDA; True/False to force (tests capture on the CPU)
        self._graphs = {}
        self._graph_error = None
        self.graph_replays = 0
        self.graph_captures = 0  # graphs captured (a benchmark checks none is captured while timed)
        self.packing = packing
        self.image = image
        self.flow_axis = flow_axis
        self.particles = None
        self.psm = None
        kind = scene.kind
        from .builders import BUILDERS, stages_for

        if kind not in BUILDERS:
            raise SceneError(f"scene.kind {kind!r} is not one of {sorted(BUILDERS)}")
        self.frozen = bool(scene.particles.frozen) if kind in ("permeability", "fluidization", "settling_sphere") \
            else True
        self.memory_plan = self._plan_memory()
        BUILDERS[kind](self)
        self.stages = stages_for(self)  # what one step runs: model only what the scene requires
        self.initial_fields_used = False
        if initial_fields is not None:
            self.start_from(initial_fields)

    # ------------------------------------------------------------------ resolution ladder
    def steady_fields(self):
        """This lattice's flow (after a step with macro fields) in a form another resolution of the same
        scene can start from (:meth:`start_from`): density deviation and velocity per unit of the
        lattice's driving density difference, on this lattice's cell centres."""
        m = self.fluid_model
        drive, drive_si = self._drive()
        rho, u, sf = self.gathered_fields()  # the whole lattice's (gathered on several ranks)
        rho, u = rho.astype(np.float64), u.astype(np.float64)
        periodic = tuple(m.periodic) if self.slab is None else tuple(self.global_periodic)
        return {"drho_per_drive": (rho - 1.0) / drive, "u_per_drive_m_s": u * self.units.velocity_scale / drive_si,
                "fluid": 1.0 - np.asarray(sf, dtype=np.float64), "origin": np.asarray(self.origin),
                "dx": float(self.units.dx), "periodic": periodic}

    def _drive(self):
        """The lattice's drive: (face density difference, its pressure difference in Pa), or for a
        body-force drive (the lattice force, the acceleration in m/s²).  Darcy flow scales with it."""
        m = self.fluid_model
        if m.bc_axis >= 0:
            d = float(m.rho_low - m.rho_high)
            return d, self.units.pressure_to_physical(d / 3.0)
        return float(np.linalg.norm(m.body_force)) or 1.0, float(getattr(self, "body_acc_si", 1.0)) or 1.0

    def start_from(self, fields):
        """Start the fluid from another resolution's steady flow (:meth:`steady_fields`), interpolated
        onto this lattice (trilinear, weighted by the fluid fraction) and set at equilibrium."""
        from .prolong import prolong_field

        m = self.fluid_model
        drive, drive_si = self._drive()
        origin = np.asarray(self.origin, dtype=np.float64).copy()
        if self.slab is not None:  # this rank's block (+ halos) of the lattice
            origin[2] += self.slab.offset * float(self.units.dx)
        args = dict(origin_coarse=fields["origin"], dx_coarse=fields["dx"], shape_fine=m.shape,
                    origin_fine=origin, dx_fine=float(self.units.dx), periodic=fields["periodic"],
                    weight=fields["fluid"])
        drho = prolong_field(fields["drho_per_drive"], **args) * drive
        u = prolong_field(fields["u_per_drive_m_s"], **args) * (drive_si / self.units.velocity_scale)
        solid = m.solid if m.solid is not None else np.zeros(drho.shape, dtype=bool)
        u = np.where(solid[..., None], 0.0, u)
        drho = np.where(solid, 0.0, drho)
        state = m.state(rho=1.0 + drho, u=u)
        self.fluid_state.copy_from(state)
        self.fluid_state.mark_modified()
        self.initial_fields_used = True

    # ------------------------------------------------------------------ building
    def _units(self, d_ref):
        f = self.scene.fluid
        return LatticeUnits.from_grain(d_ref, self.scene.domain.cells_per_diameter, nu=f.kinematic_viscosity_m2_s,
                                       tau=f.tau, rho=f.density_kg_m3)

    def _plan_memory(self):
        """The run's memory, planned before anything is allocated (warp_lbmdem.memory_plan), logged; a
        lattice beyond the int32 cell index or a plan beyond the memory limit (run.memory_limit_gb, else
        90 % of the device's) is refused with a SceneError naming the key that drives it."""
        from .memory_plan import plan_memory

        sc = self.scene
        if self.packing is None and sc.kind in ("permeability", "fluidization") and sc.particles.source == "file":
            self._get_packing()  # (numpy only) the plan needs the packing's box
        image_shape = image_porosity = None
        if sc.kind == "image":  # (numpy only) the lattice is the image's shape
            img = self._get_image()
            from .image import planned_orientation

            image_shape = planned_orientation(img.solid.shape, sc, self.flow_axis)
            image_porosity = img.porosity
        plan = plan_memory(sc, packing=self.packing, device=self.device, image_shape=image_shape,
                           image_porosity=image_porosity, ranks=self.comm.Get_size() if self.comm is not None else 1,
                           levels=[] if sc.kind == "packing" else [sc.domain.cells_per_diameter])
        self.log(plan.summary())
        plan.check()
        for note in plan.notes:  # a stray grain or an oversized box: the lattice is mostly empty
            self.log(f"memory plan: note: {note}")
            warnings.warn(f"memory plan: {note}", RuntimeWarning, stacklevel=3)
        return plan

    def _get_image(self):
        """The ImageSample of an image scene: the array passed to Simulation, else image.file."""
        from .image import ImageSample, image_from_params, load_image

        im = self.image
        if isinstance(im, ImageSample):
            return im
        p = self.scene.image
        if im is None:
            self.image = load_image(p)
        else:
            self.image = image_from_params(im, p)
        return self.image

    def _get_packing(self):
        if self.packing is None:
            self.packing = scene_packing(self.scene, log=self.log)
        return self.packing

    def _bed_height(self, pos, radii):
        """Bed surface above the floor: the mean top of the highest 10 % of grains."""
        top = np.sort(pos[:, 2] + radii)
        k = max(1, len(top) // 10)
        return float(np.mean(top[-k:]) - self.bed_bottom)

    def set_gradient(self, gradient):
        """Change the head difference (pressure faces) between fluid steps."""
        self._setup_pressure_drive(gradient)
        self.fluid_model.rho_low = self.rho_low
        self.fluid_model.rho_high = self.rho_high

    def _setup_pressure_drive(self, gradient):
        """Lattice densities at the two faces for a hydraulic gradient over the bed.

        Darcy flow is linear: when the physical head would need Δρ/ρ > 1 % on the lattice
        (weak compressibility biases k), the lattice runs at Δρ = 1 % and the result is
        reported with ``lattice_gradient_scale`` (k = V_d / i is unchanged in the Darcy regime).
        """
        sc = self.scene
        units = self.units
        nz = self.shape[2]
        drho = units.density_difference_for_gradient(gradient, nz - 2 * sc.domain.buffer_cells)
        self.gradient_scale = 1.0
        if drho > 0.01 and self.frozen:
            self.gradient_scale = 0.01 / drho
            drho = 0.01
        elif drho > 0.03:
            # moving grains feel the physical force: the lattice cannot be scaled
            raise SceneError(f"hydraulic gradient {gradient} needs a lattice density difference of {drho:.3g} "
                             f"(> 0.03, weakly compressible limit) at fluid.kinematic_viscosity_m2_s = {units.nu:g} "
                             f"and fluid.tau = {units.tau:g}; moving grains cannot use gradient scaling: raise the "
                             f"viscosity (the onset gradient i_c does not depend on it) or lower fluid.tau")
        check_lattice_drive(drho, sc.fluid.precision, "flow.gradient_steps" if sc.flow.gradient_steps else
                            "flow.hydraulic_gradient", gradient)
        sgn = 1.0 if sc.flow.direction == "forward" else -1.0
        self.rho_low = 1.0 + 0.5 * sgn * drho
        self.rho_high = 1.0 - 0.5 * sgn * drho
        self.hydraulic_gradient_target = gradient

    # fluid.storage = "auto" around frozen grains: "fluid" (only the fluid cells' populations stored)
    # where it measured faster, per device type (docs/performance.md, "Optimisations tried": on an H200
    # the default bed at 36 cells/d takes 0.35 ms a step against 0.64 ms with every cell stored; on
    # a 2-core CPU it is 10-17 % slower)
    fluid_storage_auto = {"cpu": "lattice", "cuda": "fluid"}

    def _storage(self):
        """FluidModel.storage for a lattice whose grains do not move (scene key fluid.storage)."""
        want = self.scene.fluid.storage
        if self.frozen and want == "auto":
            want = self.fluid_storage_auto["cuda" if self.device.is_cuda else "cpu"]
        return want if self.frozen else "lattice"

    def _sharp(self):
        """Grains that do not move with sharp solid nodes (fluid.solid_boundary "interpolated" or
        "bounce_back") instead of partially saturated cells."""
        return self.frozen and self.scene.fluid.solid_boundary != "psm"

    def _moving_solids(self):
        """Cells wholly inside moving grains as moving bounce-back nodes (particles.interior)."""
        return (not self.frozen) and self.scene.particles.interior == "bounce_back"

    def _init_fluid(self):
        m = self.fluid_model
        if self.slab is not None:
            from .distributed import DistributedFluidSolver

            self.fluid_solver = DistributedFluidSolver(m, self.slab, self.comm)
            self.log(f"rank {self.slab.rank} of {self.slab.size}: z-layers [{self.slab.z0}, {self.slab.z1}) of "
                     f"{self.shape[2]}, halo exchange through {self.fluid_solver.exchange.path} buffers")
            self._sync_halo_flags()
        else:
            self.fluid_solver = FluidSolver(m)
        self.fluid_state = m.state()
        self._spare = m.state()

    # ------------------------------------------------------------------ several MPI ranks
    def make_fluid_model(self, **kw):
        """The builders' FluidModel: the whole lattice on one rank; on several ranks (``comm``) this rank's
        block of z-layers with its halos (:class:`warp_lbmdem.distributed.Slab`), after refusing what does
        not run on several ranks."""
        if kw.get("moving_solids"):  # the moving grains' surface (Ladd's staircase: no partial weight)
            kw.update(moving_surface_model_kw(self.scene.particles.surface))
        if self.comm is None:
            return FluidModel(**kw)
        from .distributed import Slab

        sc = self.scene
        n = self.comm.Get_size()
        why = None
        periodic_z = bool(tuple(kw.get("periodic", (True, True, True)))[2])
        if kw.get("psm") and periodic_z:
            why = ("partially saturated cells (fluid.solid_boundary = 'psm', or moving grains) on a lattice periodic "
                   "along z (the sharp boundaries 'interpolated' and 'bounce_back' of frozen grains run on several ranks "
                   "there)")
        elif sc.fluid.solid_boundary == "interpolated" and sc.fluid.interpolation in ("quadratic", "parabolic") and \
                sc.kind in ("permeability", "sphere_array"):
            why = (f"fluid.interpolation = {sc.fluid.interpolation!r} (it reads two layers into the neighbour block; "
                   "'cli' (default) and 'linear' read one)")
        if why:
            raise SceneError(f"this run was started on {n} MPI ranks, but {why} runs on one rank only: run it without "
                             f"mpiexec (or -n 1)")
        periodic = tuple(kw.get("periodic", (True, True, True)))
        self.global_periodic = periodic
        self.slab = Slab(kw["shape"][2], n, self.comm.Get_rank(), periodic_z=periodic[2])
        return FluidModel(**self.slab.model_kwargs(kw))

    def local_layers(self, field):
        """This rank's layers (owned + halos) of a whole-lattice (nz, ...) field (the field itself on one rank)."""
        return field if self.slab is None else self.slab.local_slice(field)

    def _plane_profiles(self):
        """Per z-plane sums of the last macro step over the whole lattice (reduced over the ranks): pore
        weight, ρ·weight, ρ, the three flux components ρ u weight; and the largest |u|.  The measurements
        take their planes from these, so one rank and N ranks compute k by the same arithmetic."""
        rho = self.fluid_state.rho_numpy()
        vel = self.fluid_state.velocity_numpy()
        eps = self.solid_fraction if getattr(self, "solid_fraction", None) is not None else np.zeros_like(rho)
        fluid_w = 1.0 - eps
        nz = self.shape[2]
        a, b = (0, nz) if self.slab is None else self.slab.owned_local
        z0 = 0 if self.slab is None else self.slab.z0
        prof = {k: np.zeros(nz) for k in ("w", "rho_w", "rho")}
        prof["flux"] = np.zeros((nz, 3))
        for zl in range(a, b):
            z = z0 + zl - a
            w, r, v = fluid_w[zl], rho[zl], vel[zl]
            prof["w"][z] = np.sum(w)
            prof["rho_w"][z] = np.sum(r * w)
            prof["rho"][z] = np.sum(r)
            for c in range(3):
                prof["flux"][z, c] = np.sum(r * v[..., c] * w)
        own = vel[a:b]
        prof["u_max"] = np.array([float(np.max(np.linalg.norm(own, axis=-1))) if own.size else 0.0])
        if self.comm is not None:
            from .distributed import plane_sum_allreduce

            prof = plane_sum_allreduce(self.comm, prof)
        return prof

    def gathered_slice_y(self, j):
        """Velocity (lattice units, (nz, nx, 3)) and solid fraction ((nz, nx)) of the plane y = j over the whole
        lattice: on several ranks each rank's owned layers, gathered on every rank."""
        vel = self.fluid_state.velocity_numpy()[:, j, :, :]
        sf = getattr(self, "solid_fraction", None)
        eps = sf[:, j, :] if sf is not None else np.zeros(vel.shape[:2])
        if self.slab is None:
            return vel, eps
        a, b = self.slab.owned_local
        parts = self.comm.allgather((np.ascontiguousarray(vel[a:b]), np.ascontiguousarray(eps[a:b])))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def gathered_fields(self):
        """(ρ, u, solid fraction) of the whole lattice (nz, ny, nx[, 3]), gathered on every rank on several ranks."""
        rho = self.fluid_state.rho_numpy()
        vel = self.fluid_state.velocity_numpy()
        sf = np.asarray(self.solid_fraction if getattr(self, "solid_fraction", None) is not None
                        else np.zeros_like(rho), dtype=np.float64)
        if self.slab is None:
            return rho, vel, sf
        a, b = self.slab.owned_local
        parts = self.comm.allgather((rho[a:b], vel[a:b], sf[a:b]))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))

    def _init_grains(self, pos, radii, moving, box=None, walls=None):
        m = self.fluid_model
        d = self.device
        n = len(radii)
        self.grain_positions = np.asarray(pos, dtype=np.float64)
        self.grain_radii = np.asarray(radii, dtype=np.float64)
        self._warn_under_resolved()
        sharp = self._sharp() and not moving
        if sharp and self.slab is not None:
            self._init_block_links(n)
            self.moving = False
            return
        # (a sharp boundary's fluid model has no partially saturated cells: the grains' lattice
        # geometry is kept on a model of its own)
        geo = FluidModel(shape=m.shape, periodic=m.periodic, psm=True, fixed_grains=True, device=d) if sharp else m
        origin = np.asarray(self.origin, dtype=np.float64).copy()
        if self.slab is not None:  # this rank's block: its lattice corner (the grains voxelised in its coordinates)
            origin[2] += self.slab.offset * self.units.dx
        self.psm = PsmLattice(geo, n, self.units.dx, self.units.dt, origin=tuple(origin),
                              subsamples=self.scene.fluid.solid_subsamples, max_radius_m=float(np.max(radii)),
                              surface=self.scene.particles.surface if geo.moving_solids else "psm")
        self._pos = wp.array(self.grain_positions.astype(np.float32), dtype=wp.vec3, device=d)
        self._vel = wp.zeros(n, dtype=wp.vec3, device=d)
        self._omega = wp.zeros(n, dtype=wp.vec3, device=d)
        self._radius = wp.array(self.grain_radii.astype(np.float32), dtype=float, device=d)
        self.psm.update(self._pos, self._vel, self._omega, self._radius)
        self.solid_fraction = self.psm.solid_fraction()
        self.link_rules = None
        if sharp:
            # nodes inside a grain are solid; each link they cut gets its wall distance from the sphere
            from .solid_links import sphere_links

            links = sphere_links(m.shape, m.periodic, self.psm.arrays.particle_pos.numpy()[:n],
                                 self.psm.radius_lu.numpy()[:n], device=d)
            sb = self.scene.fluid.solid_boundary
            m.set_solid_links(links, self.scene.fluid.interpolation if sb == "interpolated" else "none")
            self.solid_links = links
            # what the measurements weigh as fluid: the fluid nodes
            self.solid_fraction = links.solid.astype(np.float32)
        elif not moving:
            # frozen grains: cells wholly inside them become bounce-back nodes, which the fused
            # kernel skips (the frozen-bed fast path) and which are stable
            from .coupling import FULLY_COVERED

            m.set_solid(self.solid_fraction >= FULLY_COVERED)
        self.moving = bool(moving)
        if moving:
            self._init_dem(box, walls)

    def _init_block_links(self, n):
        """Several ranks, frozen grains with a sharp boundary: the grains near this rank's block (+ halos),
        in the whole lattice's units (the one-rank conversion kernels), give the block's solid nodes and
        cut links (``sphere_links(block=...)``): bit for bit the whole lattice's there."""
        from .kernels.solid_links import LINK_REACH
        from .solid_links import sphere_links

        m, d, sl = self.fluid_model, self.device, self.slab
        pos = wp.array(self.grain_positions.astype(np.float32), dtype=wp.vec3, device=d)
        zeros = wp.zeros(max(n, 1), dtype=wp.vec3, device=d)
        rad = wp.array(self.grain_radii.astype(np.float32), dtype=float, device=d)
        pos_lu = wp.zeros(max(n, 1), dtype=wp.vec3, device=d)
        vel_lu, om_lu = wp.zeros_like(pos_lu), wp.zeros_like(pos_lu)
        rad_lu = wp.zeros(max(n, 1), dtype=float, device=d)
        wp.launch(vk.particles_to_lattice, dim=n, inputs=[pos, zeros, zeros, rad, wp.vec3(*[float(o) for o in self.origin]),
                                                          1.0 / self.units.dx, self.units.dt],
                  outputs=[pos_lu, vel_lu, om_lu, rad_lu], device=d)
        nx, ny, nz = self.shape
        gp = [int(bool(p)) for p in self.global_periodic]
        wp.launch(vk.wrap_periodic_positions, dim=n, inputs=[nx, ny, nz, *gp], outputs=[pos_lu], device=d)
        c, r = pos_lu.numpy()[:n], rad_lu.numpy()[:n]
        near = sl.grains_near(c, r, LINK_REACH + 1.0)
        links = sphere_links(self.shape, self.global_periodic, c[near], r[near], device=d, block=sl.block)
        sb = self.scene.fluid.solid_boundary
        m.set_solid_links(links, self.scene.fluid.interpolation if sb == "interpolated" else "none")
        self.solid_links = links
        self.solid_fraction = links.solid.astype(np.float32)
        self.grains_in_block = int(near.size)
        self.link_rules = None

    @property
    def has_grains(self) -> bool:
        """The scene has grains (drawn in the USD and the velocity slice; a grey image's fixed ε has none)."""
        return (self.psm is not None and self.psm.n > 0) or (
            self.slab is not None and getattr(self, "solid_links", None) is not None)

    def _warn_under_resolved(self, min_cells=3.0):
        """Warn when the smallest grain spans fewer than ``min_cells`` lattice cells.

        domain.cells_per_diameter applies to d50; in a wide grading the fine grains get
        cells_per_diameter × d_min / d50 cells, and below ~3 their solid fraction and drag are
        not resolved (the scene validator cannot see this: it does not know the packing)."""
        d_min = 2.0 * float(np.min(self.grain_radii))
        cells = d_min / self.units.dx
        if cells < min_cells:
            n_fine = int(np.sum(2.0 * self.grain_radii / self.units.dx < min_cells))
            warnings.warn(f"grains of d = {d_min * 1e3:.3g} mm are resolved by only {cells:.2f} cells per diameter "
                          f"(< {min_cells:g}; {n_fine} of {len(self.grain_radii)} grains) at "
                          f"domain.cells_per_diameter = {self.scene.domain.cells_per_diameter} of d50 = "
                          f"{self.d50 * 1e3:.3g} mm: their solid fraction and drag are under-resolved; raise "
                          f"domain.cells_per_diameter to at least "
                          f"{math.ceil(min_cells * self.d50 / d_min)}", RuntimeWarning, stacklevel=4)

    def _init_dem(self, box, walls):
        """DEM for moving grains, sub-cycled n = ceil(Δt_LBM / Δt_DEM) steps per fluid step.

        The lattice carries the excess (dynamic) pressure, so the grains feel their submerged
        weight, (1 − ρ_f/ρ_s) m g, plus the hydrodynamic force; buoyancy is not counted twice.
        """
        from .dem import Material, ParticleModel, DEMSolver, Wall

        sc = self.scene
        mt = sc.material
        rho_f = sc.fluid.density_kg_m3
        rho_s = mt.density_kg_m3
        g = sc.run.gravity_m_s2
        mat = Material(E=mt.youngs_modulus_pa * sc.particles.stiffness_scale, nu=mt.poisson_ratio, mu=mt.friction,
                       e=mt.restitution, mu_r=mt.rolling_friction, density=rho_s)
        lo, hi = box
        wall_list = []
        if walls == "box":
            for a in range(3):
                n_lo = [0.0, 0.0, 0.0]
                n_lo[a] = 1.0
                n_hi = [0.0, 0.0, 0.0]
                n_hi[a] = -1.0
                p_lo = [0.0, 0.0, 0.0]
                p_lo[a] = float(lo[a])
                p_hi = [0.0, 0.0, 0.0]
                p_hi[a] = float(hi[a])
                wall_list += [Wall(tuple(p_lo), tuple(n_lo)), Wall(tuple(p_hi), tuple(n_hi))]
        elif walls == "floor_ceiling":
            wall_list = [Wall((0.0, 0.0, float(lo[2])), (0.0, 0.0, 1.0)),
                         Wall((0.0, 0.0, float(hi[2])), (0.0, 0.0, -1.0))]
        periodic = tuple(self.fluid_model.periodic[:2]) + (False,)
        self.dem_model = ParticleModel(self.grain_radii, mat, walls=wall_list, box_lo=lo, box_hi=hi,
                                       periodic=periodic, gravity=(0.0, 0.0, -g * (1.0 - rho_f / rho_s)),
                                       device=self.device)
        self.dem_state = self.dem_model.state(self.grain_positions)
        self.virtual_mass = float(sc.particles.virtual_mass)
        if self.virtual_mass > 0.0:
            self.dem_model.set_virtual_mass(self.virtual_mass * rho_f * 4.0 / 3.0 * math.pi * self.grain_radii**3)
            self._v_start = wp.clone(self.dem_state.velocity)
            self._w_start = wp.clone(self.dem_state.angular_velocity)
        v_max = 0.5
        dt_lbm = self.units.dt
        dt_dem = self.dem_model.critical_time_step(v_max)
        n_sub = max(1, int(math.ceil(dt_lbm / dt_dem)))
        if sc.run.dem_substeps > 0:
            n_sub = int(sc.run.dem_substeps)  # DEMSolver rejects a sub-step above the stable limit
        if n_sub > sc.run.dem_substeps_max:
            raise StabilityError(f"the DEM needs {n_sub} sub-steps per fluid step (fluid dt {dt_lbm:.3g} s, DEM "
                                 f"stable dt {dt_dem:.3g} s), above run.dem_substeps_max = {sc.run.dem_substeps_max}; "
                                 f"lower particles.stiffness_scale or raise the limit")
        self.dem_substeps = n_sub
        self.dem_solver = DEMSolver(self.dem_model, dt=dt_lbm / n_sub, v_max=v_max)
        self._grain_radius_si = self.dem_model.radius
        self._pos_voxelised = wp.clone(self.dem_state.position)
        self._revoxelise = wp.zeros(1, dtype=wp.int32, device=self.device)

    # ------------------------------------------------------------------ stepping
    def step(self, macro=False, timers=None):
        """One fluid step (the frozen bed is not re-voxelised; DEM is not stepped).

        timers : optional dict; seconds per stage (voxelise, fluid, forces, dem) are added to it,
        with a device synchronisation around each stage (for benchmarks only).
        """
        if self.fluid_model is None:
            raise SceneError("a packing scene has no fluid step")
        self._step_work(macro, _StageClock(self.device, timers))
        self._step_books()
        for cb in self.callbacks:
            cb(self)
        if self.callbacks:
            self.fluid_state.mark_modified()  # a callback may write f: the next step refills the bounce slots

    def _step_work(self, macro, clock=None):
        """The device work of one step, with no host read: it can be captured in a graph. Runs the
        stages the scene asked for (``self.stages``, :func:`~warp_lbmdem.builders.stages_for`), in order."""
        for name in self.stages:
            getattr(self, f"_stage_{name}")(macro)
            if clock:
                clock.lap(name)

    def _stage_voxelise(self, macro):
        """Moving grains: a grain that moved REVOXELISE_CELLS since the last voxelisation gets new ε;
        else ε is kept and U_p and ω refreshed (decided on the device: a host read eagerly, a branch
        in a graph)."""
        st = self.dem_state
        box_lo, box_len, periodic = self.dem_model._box_args()
        self._revoxelise.zero_()
        wp.launch(vk.moved_beyond, dim=self.dem_model.count,
                  inputs=[st.position, self._pos_voxelised, box_len, periodic, REVOXELISE_CELLS * self.units.dx],
                  outputs=[self._revoxelise], device=self.device)
        if self.slab is not None:  # several ranks: one decision for all (the re-voxelisation exchanges halo flags)
            from mpi4py import MPI

            if self.comm.allreduce(int(self._revoxelise.numpy()[0]), op=MPI.MAX):
                self._revoxelise_grains()
            else:
                self._refresh_kinematics()
            return
        wp.capture_if(self._revoxelise, on_true=self._revoxelise_grains, on_false=self._refresh_kinematics)

    def _stage_fluid(self, macro):
        """The fused collide-and-stream step (with the solid term of the grains, if any)."""
        psm = self.psm.arrays if self.psm is not None else None
        self.fluid_solver.step(self.fluid_state, self._spare, macro=macro, psm=psm)
        self.fluid_state, self._spare = self._spare, self.fluid_state

    def _stage_forces(self, macro):
        """Hydrodynamic force and torque on each moving grain, into its external force."""
        st = self.dem_state
        u = self.units
        if self.slab is None:
            self.psm.hydrodynamic_forces(st.external_force, st.external_torque, u.force_scale, u.torque_scale)
            return
        # several ranks: each rank's cells give a part of every grain's force and torque; summed over the
        # ranks, every rank then takes the same DEM sub-steps with the whole force
        from mpi4py import MPI

        from .coupling import _scale_into

        f_lu, t_lu = self.psm.hydrodynamic_forces()
        for arr, out, scale in ((f_lu, st.external_force, u.force_scale), (t_lu, st.external_torque, u.torque_scale)):
            part = arr.numpy().astype(np.float64)
            total = np.empty_like(part)
            self.comm.Allreduce(part, total, op=MPI.SUM)
            arr.assign(total.astype(np.float32))
            _scale_into(arr, scale, out)

    def _stage_dem(self, macro):
        """n DEM sub-steps with the hydrodynamic force held; with virtual mass, this step's mean
        accelerations for the next step's virtual-mass terms."""
        st = self.dem_state
        if self.virtual_mass > 0.0:
            wp.copy(self._v_start, st.velocity)
            wp.copy(self._w_start, st.angular_velocity)
        for _ in range(self.dem_substeps):
            self.dem_solver.step(st)
        if self.virtual_mass > 0.0:
            wp.launch(ki.step_rates, dim=self.dem_model.count,
                      inputs=[st.velocity, st.angular_velocity, self._v_start, self._w_start, 1.0 / self.units.dt],
                      outputs=[st.virtual_accel, st.virtual_alpha], device=self.device)

    def _revoxelise_grains(self):
        st = self.dem_state
        self.psm.update(st.position, st.velocity, st.angular_velocity, self._grain_radius_si, check=False)
        wp.copy(self._pos_voxelised, st.position)
        self._sync_halo_flags()

    def _sync_halo_flags(self):
        """Several ranks, moving grains: the halo layers' solid flags from their owners (whether a cell is
        covered depends on its neighbours' entries, one layer beyond a block's halo)."""
        if self.slab is not None and self.fluid_model.moving_solids:
            self.fluid_solver.exchange.exchange_cell_layers(self.fluid_model.flags)

    def _refresh_kinematics(self):
        st = self.dem_state
        self.psm.update_kinematics(st.position, st.velocity, st.angular_velocity, self._grain_radius_si)

    def _step_books(self, n=1):
        """Host counters of n steps (the work may have run from a graph)."""
        self.step_count += n
        if getattr(self, "moving", False):
            self.dem_steps += n * self.dem_substeps

    # ------------------------------------------------------------------ CUDA graphs
    def graphs_active(self) -> bool:
        """Whole steps replay from graphs: on CUDA by default (``use_graphs = None``), never with
        per-step callbacks, and not after a capture failed."""
        use = self.device.is_cuda if self.use_graphs is None else bool(self.use_graphs)
        # (several MPI ranks: the halo exchange between the launches cannot be captured)
        return use and not self.callbacks and self._graph_error is None and self.fluid_model is not None \
            and self.slab is None

    def _graph_key(self, macro_last):
        key = [id(self.fluid_state), bool(macro_last), self.fluid_solver._scalars()]
        if getattr(self, "moving", False):
            c = self.dem_state.contacts
            key += [c.count.ptr, c.neighbours.ptr, c.xi.ptr, c.normal_force.ptr]
        return tuple(key)

    def _step_pair_from_graph(self, macro_last):
        """Two steps (the fluid buffers swap twice) replayed from a graph captured on first use.
        Returns False (and the caller steps eagerly) if capture is not possible here."""
        key = self._graph_key(macro_last)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._capture_pair(macro_last)
            if graph is None:
                return False
            try:
                wp.capture_launch(graph)  # the first launch instantiates the graph: it can fail here
            except Exception as exc:
                self._graph_failed(exc)
                return False
            self._graphs[key] = graph
        else:
            wp.capture_launch(graph)
        self._step_books(2)
        self.fluid_solver._steps += 2
        if getattr(self, "moving", False):
            st = self.dem_state
            st.time += 2 * self.dem_substeps * self.dem_solver.dt
            st.step_count += 2 * self.dem_substeps
            self.psm.force_reductions += 2
        self.graph_replays += 1
        return True

    def _capture_pair(self, macro_last):
        moving = getattr(self, "moving", False)
        fs = self.fluid_solver
        books = [fs._steps]
        buffers = (self.fluid_state, self._spare)  # a failed capture may stop after one swap
        fs.ensure_bounce_slots(self.fluid_state)  # eagerly: a graph replays only the steps
        if moving:
            st = self.dem_state
            self.dem_solver.prepare_capture(st)
            books += [st.time, st.step_count, self.psm.force_reductions]
        try:
            self.graph_captures += 1
            with wp.ScopedCapture(device=self.device) as cap:
                self._step_work(False)
                self._step_work(macro_last)
        except Exception as exc:  # e.g. a driver without conditional graph nodes
            self._graph_failed(exc)
            return None
        finally:
            fs._steps = books[0]
            self.fluid_state, self._spare = buffers
            if moving:
                st.time, st.step_count, self.psm.force_reductions = books[1:]
        return cap.graph

    def set_fluid_launch(self, block_dim=256, max_registers=0):
        """A probe: the fluid step kernels launched with ``block_dim`` threads a CUDA block and capped at
        ``max_registers`` registers a thread (FluidSolver.set_launch); the captured graphs are dropped."""
        self.fluid_solver.set_launch(block_dim, max_registers)
        self._graphs.clear()

    def _graph_failed(self, exc):
        self._graph_error = f"{type(exc).__name__}: {exc}"
        self._graphs.clear()
        warnings.warn(f"graph capture failed, stepping without graphs: {self._graph_error}", RuntimeWarning,
                      stacklevel=4)

    def advance(self, n):
        """n steps, the last with the macroscopic fields written; from graphs where active."""
        if n <= 0:
            return
        if not self.graphs_active() or n < 2:
            for s in range(n):
                self.step(macro=(s == n - 1))
            return
        if n % 2:
            self.step()
            n -= 1
        pairs = n // 2
        for p in range(pairs):
            if not self._step_pair_from_graph(macro_last=(p == pairs - 1)):
                left = 2 * (pairs - p)
                for s in range(left):
                    self.step(macro=(s == left - 1))
                return
    def check_particles(self):
        """A grain moving more than 0.1 cell per fluid step is an error unless the scene allows it.

        Also reads the flags that device-side decisions left since the last check (DEM list
        overflow, non-finite grains, partially-saturated-cell overflow)."""
        st = self.dem_state
        if self.dem_solver.check_device_flags(st):
            self._graphs.clear()  # the neighbour list grew: graphs hold the old arrays
        self.psm.check_overflow()
        pos = st.position.numpy()
        vel = st.velocity.numpy()
        if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(vel)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(pos) & np.isfinite(vel), axis=1))[0])
            raise StabilityError(f"grain {bad} has a non-finite position or velocity at fluid step {self.step_count}",
                                 step=self.step_count, particle=bad)
        self.grain_positions = pos.astype(np.float64)
        self.grain_velocities = vel.astype(np.float64)
        if self.slab is not None:
            # every rank steps every grain with the same summed forces: they must stay the same grains
            from mpi4py import MPI

            ref = self.comm.bcast(pos if self.comm.Get_rank() == 0 else None, root=0)
            dev = self.comm.allreduce(float(np.max(np.abs(pos.astype(np.float64) - ref))) if pos.size else 0.0,
                                      op=MPI.MAX)
            self.grain_divergence_m = max(getattr(self, "grain_divergence_m", 0.0), dev)
            if dev > 1e-3 * float(np.min(self.grain_radii)):
                raise LbmDemError(f"the ranks' grains differ by {dev:.3g} m at fluid step {self.step_count} (more than "
                                  f"1e-3 of the smallest radius): the DEM is not reproducible across ranks on "
                                  f"{self.device.alias}; run on one rank")
        speed = np.linalg.norm(vel, axis=1)
        cells = speed * self.units.dt / self.units.dx
        i = int(np.argmax(cells))
        if cells[i] > 0.1 and not self.scene.run.allow_fast_particles:
            raise StabilityError(f"grain {i} moves {cells[i]:.3g} cells per fluid step (speed {speed[i]:.3g} m/s, "
                                 f"fluid dt {self.units.dt:.3g} s, dx {self.units.dx:.3g} m), above 0.1; refine the time "
                                 f"step (lower tau) or set run.allow_fast_particles = true",
                                 step=self.step_count, particle=i)
        return float(cells[i])

    def measure(self):
        """Permeability figures of the current state (needs a step with macro=True just before)."""
        u = self.units
        if self.scene.kind == "settling_sphere":
            vel = self.dem_state.velocity.numpy()[0]
            ma = float(self._plane_profiles()["u_max"][0]) * math.sqrt(3.0)
            w = float(vel[2])
            return {"discharge_velocity_m_s": float("nan"), "pressure_drop_pa": float("nan"),
                    "hydraulic_gradient": float("nan"), "k_m_s": float("nan"), "mach": ma,
                    "settling_velocity_m_s": w, "height_m": float(self.dem_state.position.numpy()[0][2]),
                    "primary": w}
        prof = self._plane_profiles()
        nx, ny, nz = self.shape
        ma = float(prof["u_max"][0]) * math.sqrt(3.0)
        if self.planes is not None:
            z_a, z_b = self.planes

            # plane-averaged density of the pore fluid → pressure (p = ρ/3)
            def plane_rho(z):
                return float(prof["rho_w"][z] / max(prof["w"][z], 1e-30))

            if self.scene.kind == "image":
                # the slope of a line fitted to the pore pressure of every plane from z_a to z_b: two planes
                # alone cut a regular structure at phases whose mean pressures differ (± 15 % on a simple
                # cubic array 3 to 6 cells long); the fit over the span averages them out
                zs = np.arange(z_a, z_b + 1)
                slope = np.polyfit(zs.astype(np.float64), [plane_rho(z) for z in zs], 1)[0]
                drho = -slope * (z_b - z_a)
            else:
                drho = plane_rho(z_a) - plane_rho(z_b)
            dp = u.pressure_to_physical(drho / 3.0)
            dl = (z_b - z_a) * u.dx
            span = slice(z_a, z_b + 1)
            rho_m = float(np.sum(prof["rho"][span]) / ((z_b - z_a + 1) * nx * ny))
            vd_lu = float(np.mean(prof["flux"][span, 2] / (nx * ny))) / rho_m
            vd = u.velocity_to_physical(vd_lu)
            i = dp / (u.rho * G * dl)
            k = vd / i if i != 0 else float("nan")
            return {"discharge_velocity_m_s": vd, "pressure_drop_pa": dp, "hydraulic_gradient": i, "k_m_s": k,
                    "mach": ma}
        # body-force driven: superficial velocity over the whole box, i = g_body / g
        ax = 2 if self.scene.kind in ("sphere_array", "image") else self.scene.domain.flow_axis_index  # (an image is turned)
        n_cells = nx * ny * nz
        rho_m = float(np.sum(prof["rho"]) / n_cells)
        vd_lu = float(np.sum(prof["flux"][:, ax]) / n_cells) / rho_m
        vd = u.velocity_to_physical(vd_lu)
        i = self.body_acc_si / G
        k = vd / i
        return {"discharge_velocity_m_s": vd, "pressure_drop_pa": float("nan"), "hydraulic_gradient": i,
                "k_m_s": k, "mach": ma}

    def superficial_velocity(self):
        """Mean superficial velocity (m/s) between the measurement planes, as the 3 components of the image's
        original axes (x, y, z), at the lattice's drive (the tensor's columns); over the whole periodic
        lattice for a body-force drive."""
        prof = self._plane_profiles()
        nx, ny, nz = self.shape
        z_a, z_b = self.planes if self.planes is not None else (0, nz - 1)
        span = slice(z_a, z_b + 1)
        n = (z_b - z_a + 1) * nx * ny
        rho_m = float(np.sum(prof["rho"][span]) / n)
        lat = [float(np.sum(prof["flux"][span, c]) / n) / rho_m for c in range(3)]
        out = [0.0, 0.0, 0.0]
        for c, a in enumerate(self.lattice_axes):
            out[a] = self.units.velocity_to_physical(lat[c])
        return out

    def run(self, progress=None, max_steps=None, on_check=None):
        """Run to steady state (relative change of V_d per 1000 steps < run.convergence_tol) or max_steps.

        progress : callable(step, info dict) or a tqdm-like object with update()/set_postfix().
        on_check : callable(sim) after each measurement (checkpoints, USD frames).
        Returns :class:`Results`.
        """
        sc = self.scene
        t0 = time.perf_counter()
        if self.fluid_model is None:
            return self._results(time.perf_counter() - t0, converged=True)
        if sc.kind == "fluidization" and max_steps is None:
            return self._run_fluidization(progress, on_check, t0)
        if sc.kind == "image" and sc.image.tensor and max_steps is None:
            return self._run_tensor(progress, on_check, t0)
        rp = sc.run
        max_steps = rp.max_steps if max_steps is None else max_steps
        interval = rp.check_interval
        converged = False
        change = float("nan")
        while self.step_count < max_steps:
            n = min(interval, max_steps - self.step_count)
            if self.step_count == 0 or not self.graphs_active():
                for s in range(n):  # the first interval eagerly: modules load, lists are built
                    self.step(macro=(s == n - 1))
            else:
                self.advance(n)
            self.fluid_solver.check(self.fluid_state, step=self.step_count)
            if getattr(self, "moving", False):
                self.check_particles()
            m = self.measure()
            m.setdefault("primary", m["discharge_velocity_m_s"])
            h = self.history
            h["step"].append(self.step_count)
            for key, value in m.items():
                h.setdefault(key, []).append(float(value))
            if self._averaged():
                w = rp.average_checks
                for key in ("primary", "k_m_s"):
                    h.setdefault(f"{key}_mean", []).append(float(np.mean(h[key][-w:])))
            change = self._relative_change_per_1000()
            if progress is not None:
                if self.scene.kind == "settling_sphere":  # a transient: the speed and height, no k
                    info = {"w m/s": -m.get("settling_velocity_m_s", float("nan")), "z m": m.get("height_m", float("nan"))}
                else:
                    info = {"k": m["k_m_s"], "change/1000": change}
                if callable(progress):
                    progress(self.step_count, info)
                else:
                    progress.update(n)
                    progress.set_postfix({k: f"{v:.3g}" for k, v in info.items()})
            if on_check is not None:
                on_check(self)
            if self.stop_reached(change):
                converged = True
                break
        return self._results(time.perf_counter() - t0, converged=converged, change=change)

    def stop_reached(self, change):
        """Whether :meth:`run` stops at the current check (besides run.max_steps): the convergence test
        (relative change of the primary figure per 1000 steps below run.convergence_tol after
        run.min_steps), except for a settling sphere, a transient whose velocity plateaus mid-fall: it
        stops only when its centre is below run.stop_height_m (when set), else at run.max_steps."""
        rp = self.scene.run
        if self.scene.kind == "settling_sphere":
            h = self.history.get("height_m")
            return rp.stop_height_m is not None and bool(h) and h[-1] < rp.stop_height_m
        return self.step_count >= rp.min_steps and math.isfinite(change) and change < rp.convergence_tol

    def _run_fluidization(self, progress, on_check, t0):
        """Raise the upward head in the scene's steps; at each, run to steady state (or run.max_steps)
        and record the pressure drop over the bed, the bed height and the hydrodynamic lift."""
        sc = self.scene
        rho_f = sc.fluid.density_kg_m3
        rho_s = sc.material.density_kg_m3
        g = sc.run.gravity_m_s2
        vol = float(np.sum(4.0 / 3.0 * math.pi * self.grain_radii**3))
        weight = (rho_s - rho_f) * g * vol  # submerged weight of the bed (N)
        area = self.shape[0] * self.shape[1] * self.units.dx**2
        d50 = self.d50
        # a resumed run (run.py restores fluidization_resume from the checkpoint) skips the gradient
        # steps it had finished and continues the one it was in from that step's start
        resume = getattr(self, "fluidization_resume", None)
        self.fluidization_resume = None
        steps_table = list(resume["table"]) if resume else []
        converged_all = all(r["converged"] for r in steps_table)
        for idx, grad in enumerate(sc.flow.gradients):
            if resume and idx < resume["index"]:
                continue
            self.set_gradient(grad)
            start = int(resume["start"]) if resume and idx == resume["index"] else self.step_count
            # what a checkpoint taken during this gradient step must hold to resume it
            self.fluidization_progress = {"table": list(steps_table), "index": idx, "start": start}
            res = Simulation.run(self, progress=progress, max_steps=start + sc.run.max_steps, on_check=on_check)
            converged_all &= res.converged
            prof = self._plane_profiles()
            nxy = self.shape[0] * self.shape[1]
            # pressure drop over the whole column between the planes next to the two faces
            dp = self.units.pressure_to_physical((prof["rho"][1] / nxy - prof["rho"][-2] / nxy) / 3.0)
            lift = float(np.sum(self.dem_state.external_force.numpy()[:, 2]))
            pos = self.dem_state.position.numpy().astype(np.float64)
            height = self._bed_height(pos, self.grain_radii)
            steps_table.append({"gradient_set": grad, "pressure_drop_pa": dp,
                                "gradient_measured": dp / (rho_f * g * self.bed_height0),
                                "pressure_drop_over_weight": dp * area / weight, "lift_over_weight": lift / weight,
                                "bed_height_m": height, "expansion_d50": (height - self.bed_height0) / d50,
                                "steps": self.step_count - start, "converged": res.converged})
            self.log(f"i = {grad:.3g}: dP A / W' = {dp * area / weight:.3f}, bed height "
                     f"{height * 1e3:.3f} mm ({(height - self.bed_height0) / d50:+.2f} d50)")
        # Terzaghi's i_c with the porosity of the measured (central) region and with that of the
        # whole bed (floor to surface), which is what the column's force balance sees
        n_bed = 1.0 - vol / (area * self.bed_height0)
        i_c = (sc.material.specific_gravity - 1.0) * (1.0 - self.porosity)
        i_c_bed = (sc.material.specific_gravity - 1.0) * (1.0 - n_bed)
        heave = next((r["gradient_set"] for r in steps_table if r["expansion_d50"] > 0.25), float("nan"))
        # onset: the gradient across the bed at which the hydrodynamic lift on the grains (measured
        # through the coupling) carries their submerged weight.  While the bed has not expanded the
        # lift grows linearly with i (Darcy), so a line through the origin fitted to those steps gives
        # lift/W' = i / i_onset; once the bed is fluidised the lift stays ≈ W' and says nothing.  The
        # gradient is Terzaghi's: the head lost across the column (all of it in the bed: the fluid
        # layers above and below it carry plug flow) over the bed's height, "gradient_measured"; the
        # set gradient spreads the same head over the whole sample, fluid layers included (1.10 × the
        # bed's height in the quick bed), and would place the onset 9 % low.
        fixed = [r for r in steps_table if r["expansion_d50"] < 0.1]
        i_lift = float("nan")
        if fixed:
            num = sum(r["lift_over_weight"] * r["gradient_measured"] for r in fixed)
            den = sum(r["gradient_measured"] ** 2 for r in fixed)
            if num > 0:
                i_lift = den / num
        r = self._results(time.perf_counter() - t0, converged=converged_all)
        r.extra["fluidization"] = {
            "steps": steps_table, "critical_gradient_terzaghi": i_c, "bed_porosity": n_bed,
            "critical_gradient_terzaghi_bed": i_c_bed, "heave_gradient": heave, "onset_gradient": i_lift,
            "onset_error": i_lift / i_c_bed - 1.0 if math.isfinite(i_lift) else float("nan"),
            "onset_error_central_porosity": i_lift / i_c - 1.0 if math.isfinite(i_lift) else float("nan"),
            "submerged_weight_n": weight, "bed_height0_m": self.bed_height0}
        return r

    def _run_tensor(self, progress, on_check, t0):
        """image.tensor: this run (along domain.flow_axis), then one along each other axis on the image
        turned so that axis is the lattice's z (only this first run writes checkpoints and USD frames).
        Column j of k_tensor_m_s is the mean superficial velocity (3 components) of the run driven along
        j over that run's measured hydraulic gradient."""
        sc = self.scene
        first = Simulation.run(self, progress=progress, max_steps=sc.run.max_steps, on_check=on_check)
        k = np.zeros((3, 3))
        runs = {}

        def column(sim, res):
            j = sim.lattice_axes[2]
            u = sim.superficial_velocity()
            i = res.hydraulic_gradient
            k[:, j] = np.asarray(u) / i
            runs["xyz"[j]] = {"k_m_s": res.k_m_s, "steps": res.steps, "converged": res.converged,
                              "hydraulic_gradient": i, "superficial_velocity_m_s": list(u),
                              "connected_porosity": sim.image_info["connected_porosity"]}

        column(self, first)
        converged = first.converged
        for ax in range(3):
            if "xyz"[ax] in runs:
                continue
            self.log(f"image.tensor: the run along {'xyz'[ax]} ...")
            sub = Simulation(sc, device=self.device, log=self.log, image=self._get_image(), flow_axis=ax)
            res = Simulation.run(sub, max_steps=sc.run.max_steps)
            column(sub, res)
            converged &= res.converged
        r = self._results(time.perf_counter() - t0, converged=converged)
        nu = self.units.nu
        K = k * nu / G
        sym = 0.5 * (K + K.T)
        vals, vecs = np.linalg.eigh(sym)
        asym = {f"{'xyz'[a]}{'xyz'[b]}": float(abs(K[a, b] - K[b, a]) / K[a, a]) if K[a, a] > 0 else float("nan")
                for a, b in ((0, 1), (0, 2), (1, 2))}
        r.extra["k_tensor_m_s"] = k.tolist()
        r.extra["tensor"] = {
            "k_tensor_m_s": k.tolist(), "K_tensor_m2": K.tolist(),
            "symmetry_error": None if sc.image.mirror else asym,  # |K_ab − K_ba| / K_aa
            "drive": self.image_info["drive"],
            "principal_K_m2": vals.tolist(), "principal_k_m_s": (vals * G / nu).tolist(),
            "principal_directions": vecs.T.tolist(),  # row i: the direction of principal_K_m2[i]
            "anisotropy_ratio": float(vals[-1] / vals[0]) if vals[0] > 0 else float("inf"),
            "runs": runs,
            "note": "column j from the run driven along j; principal values and directions of the symmetrised "
                    "tensor (numpy eigh, ascending); only the run along domain.flow_axis is checkpointed"
                    + ("; image.mirror: each run's sample is mirrored along its own flow, so the off-diagonal terms "
                       "are zero by symmetry, not measured (symmetry_error null), each column is of a differently "
                       "mirrored medium, and the principal values are the diagonal, their directions the image axes"
                       if sc.image.mirror else ""),
        }
        return r

    def _averaged(self):
        """Moving grains in a permeability scene: k is the mean of the last run.average_checks checks."""
        return getattr(self, "moving", False) and self.scene.kind == "permeability"

    def _relative_change_per_1000(self):
        h = self.history
        steps = h["step"]
        vd = h["primary_mean"] if self._averaged() else h["primary"]
        if len(steps) < 2:
            return float("nan")
        # compare with the sample about 1000 steps back (or the oldest)
        j = len(steps) - 1
        i = j - 1
        while i > 0 and steps[j] - steps[i] < 1000:
            i -= 1
        span = max(steps[j] - steps[i], 1)
        return abs(vd[j] - vd[i]) / max(abs(vd[j]), 1e-30) * 1000.0 / span

    def _results(self, wall, converged, change=float("nan")):
        sc = self.scene
        r = Results(scene=sc.name, kind=sc.kind, device=self.device.alias, steps=self.step_count,
                    converged=converged, wall_time_s=wall, porosity=self.porosity,
                    porosity_uncertainty=self.porosity_uncertainty, d50_m=self.d50)
        if self.fluid_model is not None:
            m = self.measure()
            r.k_m_s = m["k_m_s"]
            r.K_m2 = m["k_m_s"] * self.units.nu / G
            r.hydraulic_gradient = m["hydraulic_gradient"]
            r.discharge_velocity_m_s = m["discharge_velocity_m_s"]
            r.pressure_drop_pa = m["pressure_drop_pa"]
            r.mach = m["mach"]
            h = self.history
            if self._averaged() and h.get("k_m_s"):
                # the mean over the last checks (the vibrating grains make one snapshot noisy)
                w = self.scene.run.average_checks
                ks = np.asarray(h["k_m_s"][-w:], dtype=float)
                r.k_m_s = float(np.mean(ks))
                r.K_m2 = r.k_m_s * self.units.nu / G
                r.discharge_velocity_m_s = float(np.mean(h["discharge_velocity_m_s"][-w:]))
                r.extra["k_checks_averaged"] = int(ks.size)
                r.extra["k_standard_error_m_s"] = float(np.std(ks, ddof=1) / math.sqrt(ks.size)) if ks.size > 1 \
                    else float("nan")
            # Reynolds number at the scene's physical gradient (Darcy: V_d scales with i)
            vd_phys = r.k_m_s * self.hydraulic_gradient_target if hasattr(self, "hydraulic_gradient_target") \
                else r.discharge_velocity_m_s
            r.reynolds = abs(vd_phys) * self.d50 / self.units.nu
            if r.reynolds > 1.0:
                warnings.warn(f"grain Reynolds number {r.reynolds:.3g} > 1: outside the Darcy regime", stacklevel=2)
            r.units = self.units.as_dict()
            r.extra["lattice_shape"] = list(self.shape)
            r.extra["lattice_gradient_scale"] = getattr(self, "gradient_scale", 1.0)
            r.extra["measurement_planes"] = list(self.planes) if self.planes else None
            r.extra["relative_change_per_1000_steps"] = change
        if self.slab is not None:
            fs = self.fluid_solver
            r.extra["mpi"] = {"ranks": self.slab.size, "split_axis": "z", "layers": [list(b) for b in zip(
                self.slab.bounds[:-1], self.slab.bounds[1:])], "halo_path": fs.exchange.path,
                "halo_bytes_per_step_rank0": int(self.comm.bcast(fs.exchange.bytes_per_step, root=0))}
            if getattr(self, "moving", False):
                r.extra["mpi"]["grain_divergence_max_m"] = float(getattr(self, "grain_divergence_m", 0.0))
        if sc.kind == "sphere_array":
            m = len(self.grain_radii)
            K = (array_drag_coefficient(r.k_m_s, self.array_cell_m, sc.particles.radius_m, m,
                                        sc.fluid.kinematic_viscosity_m2_s, sc.run.gravity_m_s2)
                 if r.k_m_s > 0 else float("nan"))
            r.extra["array"] = {"arrangement": sc.particles.arrangement, "spheres_per_cell": m,
                                "cell_m": self.array_cell_m, "solid_fraction": sc.particles.solid_fraction,
                                "drag_K": K}
        if sc.kind in ("permeability", "fluidization", "sphere_array", "poiseuille", "image"):
            from .convergence_model import discretisation_estimate_for

            r.extra["discretisation"] = discretisation_estimate_for(sc)
            if sc.kind == "poiseuille" and sc.domain.lateral == "walls" and r.k_m_s > 0:  # exact: the duct's flow
                w = [self.shape[a] * self.units.dx for a in sc.domain.lateral_axes]
                k_x = duct_k(w[0], w[1], nu=sc.fluid.kinematic_viscosity_m2_s)
                r.extra["exact_k_m_s"] = k_x
                r.extra["discretisation"] = {
                    "relative": r.k_m_s / k_x - 1.0,
                    "basis": f"measured against the exact flow in the {w[0] * 1e3:g} × {w[1] * 1e3:g} mm duct "
                             f"(Fourier series, k = {k_x:.5g} m/s)"}
        if sc.kind in ("permeability", "sphere_array") and self.frozen:
            r.extra["solid_boundary"] = sc.fluid.solid_boundary
            if self.fluid_model.interpolation != "none":
                r.extra["interpolation"] = self.fluid_model.interpolation
                if self.slab is None:
                    r.extra["cut_links"] = int(self.solid_links.count)
                    r.extra["link_rules"] = self.fluid_solver.link_rules
                else:  # the links of the cells each rank owns (a halo's are its neighbour's), summed
                    nx, ny, _ = self.fluid_model.shape
                    a, b = self.slab.owned_local
                    cells = self.solid_links.link_cell
                    own = int(np.count_nonzero((cells >= a * nx * ny) & (cells < b * nx * ny)))
                    r.extra["cut_links"] = int(self.comm.allreduce(own))
        if sc.kind == "settling_sphere":
            r.extra.update(self.settling_summary())
        if sc.kind == "image":
            r.extra["image"] = dict(self.image_info)
            r.extra["connected_porosity"] = self.image_info["connected_porosity"]
            r.extra["superficial_velocity_m_s"] = self.superficial_velocity()
        if sc.kind in ("permeability", "fluidization") and math.isfinite(self.porosity):
            r.carman_kozeny_k_m_s = carman_kozeny_k(self.d50, self.porosity, nu=sc.fluid.kinematic_viscosity_m2_s)
        r.counters = self.counters()
        r.history = {k: list(v) for k, v in self.history.items()}
        return r

    def settling_summary(self):
        """Terminal velocity (the plateau's mean speed, from the displacement) against a drag law with
        wall correction (a secondary check: the correlation is not a measurement in this box); where the
        run stopped (``stop``: "stop_height" or "max_steps"); and, when the scene reproduces a measured
        experiment (references.SETTLING_EXPERIMENTS), ``experiment``: the velocity history against it."""
        sc = self.scene
        h = self.history
        w = np.asarray(h.get("settling_velocity_m_s", []), dtype=float)
        out = {}
        if w.size == 0:
            return out
        stopped = sc.run.stop_height_m is not None and h["height_m"][-1] < sc.run.stop_height_m
        out["stop"] = "stop_height" if stopped else "max_steps"
        out["release_position_m"] = getattr(self, "release_position_m", None)
        plateau = terminal_velocity(h["step"], h["height_m"], w, self.units.dt)
        w_t = plateau["terminal_velocity_m_s"]
        out.update(plateau)
        ref = settling_reference(2.0 * sc.particles.radius_m, sc.material.density_kg_m3, sc.fluid.density_kg_m3,
                                 sc.fluid.kinematic_viscosity_m2_s, sc.run.gravity_m_s2,
                                 box_width_m=min(n * self.units.dx for n in self.shape[:2]))
        out["terminal_velocity_m_s"] = w_t
        out["terminal_reynolds"] = w_t * 2.0 * sc.particles.radius_m / sc.fluid.kinematic_viscosity_m2_s
        out.update(ref)
        out["terminal_velocity_error"] = w_t / ref["reference_velocity_m_s"] - 1.0
        release = out["release_position_m"]
        name = match_settling_experiment(2.0 * sc.particles.radius_m, sc.material.density_kg_m3, sc.fluid.density_kg_m3,
                                         sc.fluid.kinematic_viscosity_m2_s, tuple(sc.domain.size_m),
                                         release[2] if release is not None else None)
        if name is not None:  # the scene reproduces a measured experiment: its history is the primary reference
            cmp = compare_settling_history(np.asarray(h["step"], dtype=float) * self.units.dt, -w,
                                           settling_experiment(name),
                                           gap_m=np.asarray(h["height_m"], dtype=float) - sc.particles.radius_m)
            if cmp is not None:
                out["experiment"] = cmp
        return out

    def counters(self):
        return {
            "fluid_steps": self.step_count,
            "dem_steps": self.dem_steps,
            "voxelisations": self.psm.voxelisations if self.psm is not None else 0,
        }


def scene_packing(scene, log=None):
    """The packing a scene asks for: read from ``particles.file``, or deposited by DEM from its size classes.

    A generated bed is always deposited by the CPU's DEM, whatever device the run uses: the CPU adds the
    contact forces in a fixed order, so a scene and its seed give the same grains, bit for bit, on every
    device (a GPU adds them in no fixed order, and the deposition's chaos makes that another bed).  On
    several MPI ranks rank 0 makes it and sends it to the others."""
    from .distributed import world

    comm = world()
    if comm is None:
        return _scene_packing(scene, log)
    pk, err = None, None
    if comm.Get_rank() == 0:
        try:
            pk = _scene_packing(scene, log)
        except SceneError as e:
            err = str(e)
    pk, err = comm.bcast((pk, err), root=0)
    if err is not None:
        raise SceneError(err)
    return pk


_BED_SHAPE = {"aspect": 3.0, "floor_margin": 1.0, "top_margin": 1.5}


def check_packable(scene, seed=None):
    """The packing a scene generates must leave its central region 2 d_max deep (what pack() checks on the
    deposited bed), else a SceneError with the grain count needed: checked before any DEM step (and by
    ``lbmdem run --plan``). Returns the size distribution."""
    from .deposition import SizeDistribution, bed_depth_estimate, min_packable_count

    p = scene.particles
    seed = p.seed if seed is None else seed
    classes = p.size_classes()
    if len(classes) == 1:
        dist = SizeDistribution.uniform(classes[0][0], classes[0][1])
    else:
        sizes = [c[1] for c in classes]
        passing = np.cumsum([c[2] for c in classes]) * 100.0
        dist = SizeDistribution.from_sieve([classes[0][0]] + sizes, [0.0] + list(passing))
    shape = _BED_SHAPE
    # packable? the bed's central region (where the porosity and k are measured) must be 2 d_max deep
    # (pack() checks it on the deposited bed): refused here before any DEM step
    _, depth, region = bed_depth_estimate(p.count, dist, p.porosity, seed=seed, **shape)
    if region < 2.0:
        need = min_packable_count(dist, p.porosity, 2.0, seed=seed, **shape)
        raise SceneError(f"particles.count = {p.count} makes a bed about {depth / dist.d_max:.2g} d_max deep, which "
                         f"leaves {max(region, 0.0):.2g} d_max between the floor and top margins "
                         f"({shape['floor_margin']:g} + {shape['top_margin']:g} d_max) for the measurement; it needs "
                         f"2 d_max: set particles.count ≥ {need} (particles.size_max_m = {dist.d_max:g} m)")
    return dist


def _scene_packing(scene, log=None):
    from .deposition import pack
    from .packing import Packing

    log = log or (lambda msg: None)
    p = scene.particles
    if p.source == "file":
        return Packing.load(p.file, log=log)
    dist = check_packable(scene)
    shape = _BED_SHAPE
    log(f"packing {p.count} grains to porosity {p.porosity} (DEM on the cpu) ...")
    return pack(target_porosity=p.porosity, n_particles=p.count, distribution=dist, lateral=scene.domain.lateral,
                seed=p.seed, device="cpu", log=log, start_s=p.deposition_s, **shape)
