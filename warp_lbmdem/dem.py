"""DEM particle solver: Model / State / Solver for spheres with Hertz-Mindlin contacts.

* :class:`Material`, :class:`Wall` -- frozen inputs, validated (SceneError names key, value, range).
* :class:`ParticleModel` -- what does not change during a run: radii, masses, inertia,
  material constants, walls, box and periodic axes, gravity, neighbour skin.
* :class:`ParticleState` -- what does: positions, velocities, angular velocities,
  orientations, contact force/torque accumulators, ``external_force`` /
  ``external_torque`` (written by the coupling, read by the solver, never cleared by it),
  wall positions and the contact history (:class:`ContactState`).
* :class:`DEMSolver` -- ``step(state_in, state_out=None, dt=None)``.

Contact law and integration: see ``warp_lbmdem.kernels.contacts`` /
``warp_lbmdem.kernels.integrate`` and docs/dem.md.  Float32 everywhere, SI units.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import warp as wp

from warp_lbmdem.errors import LbmDemError, SceneError, StabilityError
from warp_lbmdem.kernels import contacts as kc
from warp_lbmdem.kernels import integrate as ki

__all__ = [
    "Material",
    "Wall",
    "ParticleModel",
    "ParticleState",
    "ContactState",
    "DEMSolver",
    "rayleigh_time_step",
    "hertz_contact_time",
    "restitution_beta",
    "liggghts_beta",
    "calibrated_beta",
    "hertz_rebound_ratio",
    "effective_moduli",
    "default_v_max",
]


#: Default fraction of min(Rayleigh time, Hertz contact time) used as the stable DEM step.
DT_SAFETY = 0.2


def _check_range(key, value, lo=None, hi=None, lo_open=False, hi_open=False):
    ok = math.isfinite(value) or (hi is None and value == math.inf)
    if lo is not None:
        ok = ok and (value > lo if lo_open else value >= lo)
    if hi is not None:
        ok = ok and (value < hi if hi_open else value <= hi)
    if not ok:
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        rng = f"{'(' if lo_open or lo is None else '['}{lo_s}, {hi_s}{')' if hi_open or hi is None else ']'}"
        raise SceneError(f"{key} must be in {rng}, got {value!r}")


@dataclass(frozen=True)
class Material:
    """Grain material. Defaults: the source study's Table 2 sand."""

    E: float = 6.1e8  # Young's modulus, Pa (math.inf: rigid, walls only)
    nu: float = 0.4  # Poisson's ratio, (-1, 0.5)
    mu: float = 0.5  # sliding friction coefficient
    e: float = 0.3  # coefficient of restitution, (0, 1]
    mu_r: float = 0.0  # rolling resistance coefficient (0: off)
    density: float = 2650.0  # kg/m^3

    def __post_init__(self):
        _check_range("material.E", float(self.E), 0.0, None, lo_open=True)
        _check_range("material.nu", float(self.nu), -1.0, 0.5, lo_open=True, hi_open=True)
        _check_range("material.mu", float(self.mu), 0.0, None)
        _check_range("material.e", float(self.e), 0.0, 1.0, lo_open=True)
        _check_range("material.mu_r", float(self.mu_r), 0.0, None)
        _check_range("material.density", float(self.density), 0.0, None, lo_open=True)

    @property
    def G(self) -> float:
        return self.E / (2.0 * (1.0 + self.nu))


def liggghts_beta(e: float) -> float:
    """beta = ln e / sqrt(ln^2 e + pi^2) (0 for e = 1): the SPEC / LIGGGHTS formula."""
    if e >= 1.0:
        return 0.0
    le = math.log(e)
    return le / math.sqrt(le * le + math.pi**2)


def hertz_rebound_ratio(beta, n_steps: int = 6000, t_end: float = 12.0):
    """Rebound ratio of the damped Hertz contact of SPEC section 2 as a function of beta.

    The law m x'' = -(4/3) E* sqrt(R*) x^1.5 - 2 sqrt(5/6) beta sqrt(S_n m*) x' (force clamped
    >= 0) is scale free, so the ratio depends on beta only; it is integrated (RK4, vectorised
    over beta) in units m* = 1, (4/3) E* sqrt(R*) = 1, impact speed 1."""
    bp = -np.atleast_1d(np.asarray(beta, dtype=np.float64))
    c = 2.0 * math.sqrt(5.0 / 6.0) * bp * math.sqrt(1.5)
    x = np.zeros_like(bp)
    v = np.ones_like(bp)  # approach speed
    out = np.full_like(bp, np.nan)
    done = np.zeros(bp.shape, bool)
    h = t_end / n_steps

    def acc(x, v):
        xp = np.maximum(x, 0.0)
        f = xp**1.5 + c * np.sqrt(np.sqrt(xp)) * v
        return -np.maximum(f, 0.0), f

    for k in range(n_steps):
        a1, _ = acc(x, v)
        a2, _ = acc(x + 0.5 * h * v, v + 0.5 * h * a1)
        a3, _ = acc(x + 0.5 * h * (v + 0.5 * h * a1), v + 0.5 * h * a2)
        a4, _ = acc(x + h * (v + 0.5 * h * a2), v + h * a3)
        xn = x + h * v + h * h / 6.0 * (a1 + a2 + a3)
        vn = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        _, f = acc(xn, vn)
        newly = (~done) & (k > 0) & ((f <= 0.0) | (xn <= 0.0)) & (vn < 0.0)
        out[newly] = -vn[newly]
        done |= newly
        x, v = xn, vn
        if done.all():
            break
    return out


@functools.lru_cache(maxsize=64)
def calibrated_beta(e: float) -> float:
    """The beta for which the damped Hertz law of SPEC section 2 rebounds at exactly ratio e.

    With beta from the closed formula (:func:`liggghts_beta`, derived for a linear spring)
    the Hertz contact rebounds faster than e (e = 0.1 gives 0.25, 0.3 gives 0.40, 0.5 gives
    0.55), and no beta of that formula gets below 0.17 because the force is never attractive.
    This inverts :func:`hertz_rebound_ratio` instead (pure function, cached)."""
    if e >= 1.0:
        return 0.0
    lo, hi = 0.0, 8.0
    for _ in range(2):
        bs = np.linspace(lo, hi, 201)
        r = hertz_rebound_ratio(-bs)
        if not (r[-1] <= e):
            raise SceneError(f"material.e = {e!r} is below the smallest reachable rebound ratio {r[-1]:.3g}")
        k = int(np.searchsorted(-r, -e))  # r decreases with bs
        lo, hi = bs[max(k - 1, 0)], bs[min(k, len(bs) - 1)]
    bs = np.linspace(lo, hi, 41)
    r = hertz_rebound_ratio(-bs)
    return -float(np.interp(e, r[::-1], bs[::-1]))


def restitution_beta(e: float, damping: str = "calibrated") -> float:
    """beta for restitution e: ``"calibrated"`` (rebound ratio = e, default) or ``"liggghts"``
    (the closed formula beta = ln e / sqrt(ln^2 e + pi^2))."""
    if damping == "liggghts":
        return liggghts_beta(e)
    if damping == "calibrated":
        return calibrated_beta(float(e))
    raise SceneError(f"dem.damping must be 'calibrated' or 'liggghts', got {damping!r}")


def effective_moduli(a: Material, b: Material) -> tuple[float, float]:
    """(E*, G*) of a pair: 1/E* = sum (1-nu^2)/E, 1/G* = sum 2(2-nu)(1+nu)/E."""
    inv_e = (1.0 - a.nu**2) / a.E + (1.0 - b.nu**2) / b.E
    inv_g = 2.0 * (2.0 - a.nu) * (1.0 + a.nu) / a.E + 2.0 * (2.0 - b.nu) * (1.0 + b.nu) / b.E
    return 1.0 / inv_e, 1.0 / inv_g


def rayleigh_time_step(r_min: float, material: Material) -> float:
    """Delta t_R = pi R_min sqrt(rho/G) / (0.1631 nu + 0.8766)."""
    return math.pi * r_min * math.sqrt(material.density / material.G) / (0.1631 * material.nu + 0.8766)


def hertz_contact_time(m_eff: float, r_eff: float, e_star: float, v_max: float) -> float:
    """t_c = 2.87 (m*^2 / (R* E*^2 v_max))^(1/5)."""
    return 2.87 * (m_eff**2 / (r_eff * e_star**2 * v_max)) ** 0.2


@dataclass(frozen=True)
class Wall:
    """Infinite plane through ``point`` with unit ``normal`` pointing into the domain.

    ``velocity`` moves it (a piston). Its contact with a grain:

    * ``rigid=True``: the wall does not deform (E_wall = inf, so E* = E / (1 - nu^2) of the grain),
      and its restitution ``e`` and friction ``mu`` are the grain's unless given here: a sphere
      dropped on it rebounds with the grain's e. This is the wall to use for a container.
    * ``material`` (a :class:`Material`): the wall's own stiffness, e, mu and mu_r (``e``/``mu``
      given here win). ``Material(E=math.inf)`` makes it rigid too; because a Material carries
      e = 0.3 and mu = 0.5 by default, a rigid wall material whose e or mu differ from the grain's
      (and are not given here) is warned about when the model is built: use ``rigid=True``.
    * neither (the default, kept for the existing packings and scenes): a wall of the grain's own
      material, as soft as the grain (E* = E / (2 (1 - nu^2))), with the grain's e and mu.

    ``rigid=True`` with a material of finite E is refused (a contradiction)."""

    point: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 0.0, 1.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    material: Material | None = None
    rigid: bool = False
    e: float | None = None
    mu: float | None = None

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-12:
            raise SceneError(f"wall.normal must be a non-zero 3-vector, got {self.normal!r}")
        object.__setattr__(self, "normal", tuple(float(c) for c in n / np.linalg.norm(n)))
        for key in ("point", "velocity"):
            v = np.asarray(getattr(self, key), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise SceneError(f"wall.{key} must be a finite 3-vector, got {getattr(self, key)!r}")
            object.__setattr__(self, key, tuple(float(c) for c in v))
        if self.material is not None and not isinstance(self.material, Material):
            raise SceneError(f"wall.material must be a Material, got {type(self.material).__name__}")
        if not isinstance(self.rigid, (bool, np.bool_)):
            raise SceneError(f"wall.rigid must be true or false, got {self.rigid!r}")
        if self.rigid and self.material is not None and math.isfinite(self.material.E):
            raise SceneError(f"wall.rigid = True contradicts its material's finite E = {self.material.E:g} Pa: "
                             f"give one (rigid=True, or a material)")
        if self.e is not None:
            _check_range("wall.e", float(self.e), 0.0, 1.0, lo_open=True)
        if self.mu is not None:
            _check_range("wall.mu", float(self.mu), 0.0, None)

    def contact_material(self, grain: Material, own: bool = True) -> Material:
        """The material this wall presents to ``grain``: its stiffness, e, mu and mu_r as the contact
        law uses them (E* and G* from the pair, beta from e, mu, mu_r from this). ``own=False``: the
        grain's e, mu and mu_r (``ParticleModel.set_material(walls_too=False)``), the wall's stiffness."""
        if self.material is not None:
            base = self.material
        elif self.rigid:
            base = replace(grain, E=math.inf)
        else:
            base = grain
        if not own:
            return replace(base, e=grain.e, mu=grain.mu, mu_r=grain.mu_r)
        return replace(base, e=base.e if self.e is None else float(self.e),
                       mu=base.mu if self.mu is None else float(self.mu))


def _vec3(v):
    return wp.vec3(float(v[0]), float(v[1]), float(v[2]))


class ParticleModel:
    """Static description of a set of spheres (one grain material) and their container.

    Args:
        radius: array of radii (m), > 0.
        material: grain :class:`Material`.
        walls: sequence of :class:`Wall`.
        box_lo, box_hi: box corners (m); needed on periodic axes, used to size the grid.
        periodic: three bools; positions on a periodic axis are wrapped into the box.
        gravity: (m/s^2).
        skin: Verlet skin (m); the list is rebuilt when a particle moved > skin/2.
            Default 0.2 R_min.
        max_neighbours: initial slots per particle in the half neighbour list (grows
            with a warning when exceeded).
        dt_safety: stable step = dt_safety * min(Rayleigh, Hertz contact time).
        fixed: per-particle flags; a fixed particle keeps its velocity (0: frozen).
        damping: how beta follows from e: "calibrated" (the measured rebound ratio of a
            Hertz impact equals e; default) or "liggghts" (closed formula, rebounds above e).
        device: warp device (None: current).
    """

    def __init__(
        self,
        radius,
        material: Material | None = None,
        walls=(),
        box_lo=None,
        box_hi=None,
        periodic=(False, False, False),
        gravity=(0.0, 0.0, -9.81),
        skin: float | None = None,
        max_neighbours: int = 24,
        dt_safety: float = DT_SAFETY,
        fixed=None,
        damping: str = "calibrated",
        device=None,
    ):
        self.device = wp.get_device(device)
        r = np.asarray(radius, dtype=np.float64).reshape(-1)
        if r.size == 0:
            raise SceneError("particles.radius must hold at least one particle, got an empty array")
        bad = np.flatnonzero(~(np.isfinite(r) & (r > 0.0)))
        if bad.size:
            raise SceneError(
                f"particles.radius must be > 0 and finite, got {r[bad[0]]!r} for particle {int(bad[0])}"
            )
        self.material = material if material is not None else Material()
        if not isinstance(self.material, Material):
            raise SceneError(f"particles.material must be a Material, got {type(self.material).__name__}")
        self.walls = tuple(walls)
        for k, w in enumerate(self.walls):
            if not isinstance(w, Wall):
                raise SceneError(f"walls must be Wall objects, got {type(w).__name__}")
            if w.material is not None and math.isinf(w.material.E):
                g = self.material
                taken = [f"{name} = {getattr(w.material, attr):g} (the grain's {getattr(g, attr):g})"
                         for name, attr, given in (("e", "e", w.e), ("mu", "mu", w.mu))
                         if given is None and getattr(w.material, attr) != getattr(g, attr)]
                if taken:
                    warnings.warn(f"wall {k} is rigid by its Material(E=inf), whose {' and '.join(taken)} the "
                                  f"contact takes: Wall(..., rigid=True) takes the grain's e and mu; give "
                                  f"Wall(e=..., mu=...) to set them", RuntimeWarning, stacklevel=2)
        self.periodic = tuple(bool(p) for p in periodic)
        if len(self.periodic) != 3:
            raise SceneError(f"periodic must have 3 entries, got {periodic!r}")
        if box_lo is None or box_hi is None:
            if any(self.periodic):
                raise SceneError("box_lo and box_hi are required when an axis is periodic")
            self.box_lo = self.box_hi = None
        else:
            self.box_lo = np.asarray(box_lo, dtype=np.float64).reshape(3)
            self.box_hi = np.asarray(box_hi, dtype=np.float64).reshape(3)
            if not np.all(self.box_hi > self.box_lo):
                raise SceneError(f"box_hi must exceed box_lo on every axis, got {box_lo!r}, {box_hi!r}")
        self.gravity = np.asarray(gravity, dtype=np.float64).reshape(3)
        _check_range("dt_safety", float(dt_safety), 0.0, 1.0, lo_open=True)
        self.dt_safety = float(dt_safety)
        restitution_beta(0.5, damping)  # validates the name
        self.damping = damping

        self.count = int(r.size)
        self.radius_np = r.astype(np.float32)
        self.mass_np = (self.material.density * 4.0 / 3.0 * np.pi * r**3).astype(np.float32)
        self.inertia_np = (0.4 * self.mass_np.astype(np.float64) * r**2).astype(np.float32)
        self.r_min = float(r.min())
        self.r_max = float(r.max())
        self.skin = float(0.2 * self.r_min if skin is None else skin)
        _check_range("dem.skin", self.skin, 0.0, None)
        if max_neighbours < 1:
            raise SceneError(f"dem.max_neighbours must be >= 1, got {max_neighbours}")
        self.max_neighbours = int(max_neighbours)
        self.query_radius = 2.0 * self.r_max + self.skin
        if any(self.periodic):
            box_len = self.box_hi - self.box_lo
            for a in range(3):
                if self.periodic[a] and box_len[a] <= 2.0 * self.query_radius:
                    raise SceneError(
                        f"box length on periodic axis {'xyz'[a]} must exceed 2 (2 R_max + skin) = "
                        f"{2 * self.query_radius:.4g} m, got {box_len[a]:.4g} m"
                    )

        d = self.device
        self.radius = wp.array(self.radius_np, dtype=float, device=d)
        self.mass = wp.array(self.mass_np, dtype=float, device=d)
        self.inertia = wp.array(self.inertia_np, dtype=float, device=d)
        # virtual mass / inertia (set_virtual_mass): zero unless a fluid coupling stabilises light grains
        self.virtual_mass = wp.zeros(self.count, dtype=float, device=d)
        self.virtual_inertia = wp.zeros(self.count, dtype=float, device=d)
        fixed_np = np.zeros(self.count, np.int32) if fixed is None else np.asarray(fixed, np.int32).reshape(-1)
        if fixed_np.size != self.count:
            raise SceneError(f"fixed must have one entry per particle ({self.count}), got {fixed_np.size}")
        self.fixed = wp.array(fixed_np, dtype=wp.int32, device=d)

        n_walls = len(self.walls)
        self.wall_normals = wp.array(
            np.array([w.normal for w in self.walls], np.float32).reshape(n_walls, 3), dtype=wp.vec3, device=d
        )
        self.wall_velocities = wp.array(
            np.array([w.velocity for w in self.walls], np.float32).reshape(n_walls, 3), dtype=wp.vec3, device=d
        )
        self.wall_points_initial = np.array([w.point for w in self.walls], np.float32).reshape(n_walls, 3)
        self.set_material(self.material)

    def set_virtual_mass(self, virtual_mass_np):
        """Per-grain virtual mass m_v (kg) of the coupled update (m + m_v) dU = F dt + m_v a_prev dt
        (Schwarz, Kempe & Froehlich 2015); the virtual inertia is m_v / m of the grain's inertia."""
        mv = np.asarray(virtual_mass_np, np.float64).reshape(-1)
        if mv.size != self.count or np.any(mv < 0.0) or not np.all(np.isfinite(mv)):
            raise SceneError(f"virtual mass needs {self.count} finite values >= 0, got {mv.size}")
        self.virtual_mass.assign(mv.astype(np.float32))
        self.virtual_inertia.assign((mv / self.mass_np * self.inertia_np).astype(np.float32))

    # -- materials -----------------------------------------------------------------
    def set_material(self, material: Material, walls_too: bool = True):
        """Change the grain material (e.g. restore real friction after packing).

        Walls without their own material follow it. Returns the previous material."""
        old = self.material
        self.material = material
        self.material_version = getattr(self, "material_version", 0) + 1  # graphs hold the old parameters
        e_star, g_star = effective_moduli(material, material)
        p = kc.ContactParams()
        p.e_star = e_star
        p.g_star = g_star
        p.beta = restitution_beta(material.e, self.damping)
        p.mu = material.mu
        p.mu_r = material.mu_r
        self.params = p
        self._pair_moduli = (e_star, g_star)
        wall_params = []
        self._wall_moduli = []
        for w in self.walls:
            wm = w.contact_material(material, own=walls_too)
            we, wg = effective_moduli(material, wm)
            q = kc.ContactParams()
            q.e_star = we
            q.g_star = wg
            q.beta = restitution_beta(wm.e, self.damping)
            q.mu = wm.mu
            q.mu_r = wm.mu_r
            wall_params.append(q)
            self._wall_moduli.append((we, wg))
        self.wall_params = wp.array(wall_params, dtype=kc.ContactParams, device=self.device)
        return old

    # -- time step -----------------------------------------------------------------
    def rayleigh_time_step(self) -> float:
        return rayleigh_time_step(self.r_min, self.material)

    def hertz_contact_time(self, v_max: float) -> float:
        """Shortest Hertz contact time at impact speed v_max over the smallest pair and the
        smallest particle on each wall."""
        r = self.r_min
        m = self.material.density * 4.0 / 3.0 * math.pi * r**3
        t = hertz_contact_time(0.5 * m, 0.5 * r, self._pair_moduli[0], v_max)
        for we, _ in self._wall_moduli:
            t = min(t, hertz_contact_time(m, r, we, v_max))
        return t

    def critical_time_step(self, v_max: float = 1.0) -> float:
        """Stable DEM step: dt_safety * min(Rayleigh step, Hertz contact time at v_max)."""
        _check_range("v_max", float(v_max), 0.0, None, lo_open=True)
        return self.dt_safety * min(self.rayleigh_time_step(), self.hertz_contact_time(v_max))

    # -- states --------------------------------------------------------------------
    @property
    def box_len(self):
        if self.box_lo is None:
            return np.ones(3)
        return self.box_hi - self.box_lo

    def _box_args(self):
        lo = np.zeros(3) if self.box_lo is None else self.box_lo
        return _vec3(lo), _vec3(self.box_len), wp.vec3i(*[int(p) for p in self.periodic])

    def state(self, positions, velocities=None, angular_velocities=None, overlap_tolerance: float = 0.05):
        """A new :class:`ParticleState`. Initial overlaps above ``overlap_tolerance`` (relative to
        the smaller radius of the pair) are a SceneError; so is a centre outside a wall."""
        x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if x.shape[0] != self.count:
            raise SceneError(f"particles.positions must have {self.count} rows, got {x.shape[0]}")
        if not np.all(np.isfinite(x)):
            raise SceneError("particles.positions must be finite")
        if self.box_lo is not None:
            for a in range(3):
                if self.periodic[a]:
                    x[:, a] = self.box_lo[a] + np.mod(x[:, a] - self.box_lo[a], self.box_len[a])
        for k, w in enumerate(self.walls):
            h = (x - np.asarray(w.point)) @ np.asarray(w.normal)
            rel = (self.radius_np - h) / self.radius_np
            worst = int(np.argmax(rel))
            if rel[worst] > overlap_tolerance:
                raise SceneError(
                    f"particles.positions: particle {worst} overlaps wall {k} by {rel[worst]:.3g} R "
                    f"(allowed <= {overlap_tolerance:g} R)"
                )
        st = ParticleState(self, x, velocities, angular_velocities)
        worst, i, j = _worst_overlap(self, st)
        if worst > overlap_tolerance:
            raise SceneError(
                f"particles.positions: particles {i} and {j} overlap by {worst:.3g} of the smaller radius "
                f"(allowed <= {overlap_tolerance:g})"
            )
        return st


class ContactState:
    """Neighbour list + contact history (half list; slot k of particle i: partner and xi)."""

    # the arrays copy() carries (list and history), and those the last step's normal forces add
    HISTORY = ("count", "neighbours", "xi", "positions_at_build", "wall_xi")
    ARRAYS = HISTORY + ("normal_force", "wall_normal_force")

    def __init__(self, n: int, n_walls: int, capacity: int, device):
        self.device = device
        self.capacity = capacity
        self.count = wp.zeros(n, dtype=wp.int32, device=device)
        self.neighbours = wp.zeros((n, capacity), dtype=wp.int32, device=device)
        self.xi = wp.zeros((n, capacity), dtype=wp.vec3, device=device)
        self.positions_at_build = wp.zeros(n, dtype=wp.vec3, device=device)
        self.wall_xi = wp.zeros((n, max(n_walls, 1)), dtype=wp.vec3, device=device)
        self.normal_force = wp.zeros((n, capacity), dtype=float, device=device)
        self.wall_normal_force = wp.zeros((n, max(n_walls, 1)), dtype=float, device=device)
        self.needs_rebuild = True
        self.host_builds = 0  # rebuilds made by the host-driven path
        self.device_builds = wp.zeros(1, dtype=wp.int32, device=device)  # ... and inside graphs / capture_if
        self.overflow = wp.zeros(2, dtype=wp.int32, device=device)  # device-side rebuilds: [pairs lost, max needed]
        self._next = None

    @property
    def builds(self) -> int:
        """Neighbour-list rebuilds so far (one small read when the device counted some)."""
        return self.host_builds + int(self.device_builds.numpy()[0])

    def next_buffers(self):
        """Pre-allocated (count, neighbours, xi) a device-side rebuild writes into before copying back."""
        if self._next is None or self._next[1].shape[1] != self.capacity:
            self._next = self.allocate_next(self.capacity)
        return self._next

    def allocate_next(self, capacity):
        n = self.count.shape[0]
        return (
            wp.zeros(n, dtype=wp.int32, device=self.device),
            wp.zeros((n, capacity), dtype=wp.int32, device=self.device),
            wp.zeros((n, capacity), dtype=wp.vec3, device=self.device),
        )

    def copy(self) -> "ContactState":
        n, cap = self.neighbours.shape
        c = ContactState(n, self.wall_xi.shape[1], cap, self.device)
        for name in self.HISTORY:
            wp.copy(getattr(c, name), getattr(self, name))
        c.needs_rebuild = self.needs_rebuild
        return c

    def pairs(self):
        """(i, j, xi) of every stored neighbour slot, as numpy arrays (for inspection/tests)."""
        cnt = self.count.numpy()
        nb = self.neighbours.numpy()
        xi = self.xi.numpy()
        ii, kk = np.nonzero(np.arange(nb.shape[1])[None, :] < cnt[:, None])
        return ii, nb[ii, kk], xi[ii, kk]


class ParticleState:
    """Time-varying particle data (wp.arrays, float32, SI)."""

    # every per-particle array (copy() clones them; a run's checkpoint saves them)
    ARRAYS = ("position", "velocity", "angular_velocity", "orientation", "force", "torque", "external_force",
              "external_torque", "virtual_accel", "virtual_alpha", "wall_point", "wall_force", "contact_count",
              "contact_number")

    def __init__(self, model: ParticleModel, positions, velocities=None, angular_velocities=None):
        n = model.count
        d = model.device
        self.model = model
        z = np.zeros((n, 3), np.float32)
        self.position = wp.array(np.asarray(positions, np.float32).reshape(n, 3), dtype=wp.vec3, device=d)
        self.velocity = wp.array(z if velocities is None else np.asarray(velocities, np.float32).reshape(n, 3), dtype=wp.vec3, device=d)
        self.angular_velocity = wp.array(
            z if angular_velocities is None else np.asarray(angular_velocities, np.float32).reshape(n, 3),
            dtype=wp.vec3,
            device=d,
        )
        q = np.zeros((n, 4), np.float32)
        q[:, 3] = 1.0
        self.orientation = wp.array(q, dtype=wp.quat, device=d)
        self.force = wp.zeros(n, dtype=wp.vec3, device=d)  # contact force of the last step
        self.torque = wp.zeros(n, dtype=wp.vec3, device=d)
        self.external_force = wp.zeros(n, dtype=wp.vec3, device=d)  # written by the coupling
        self.external_torque = wp.zeros(n, dtype=wp.vec3, device=d)
        self.virtual_accel = wp.zeros(n, dtype=wp.vec3, device=d)  # last fluid step's mean accelerations
        self.virtual_alpha = wp.zeros(n, dtype=wp.vec3, device=d)  # (coupling with virtual mass only)
        self.wall_point = wp.array(model.wall_points_initial, dtype=wp.vec3, device=d)
        self.wall_force = wp.zeros(max(len(model.walls), 1), dtype=wp.vec3, device=d)  # force on each wall
        self.contact_count = wp.zeros(2, dtype=wp.int32, device=d)  # [pair contacts, wall contacts]
        self.contact_number = wp.zeros(n, dtype=wp.int32, device=d)  # contacts of each particle
        self.contacts = ContactState(n, len(model.walls), model.max_neighbours, d)
        self.time = 0.0
        self.step_count = 0

    def copy(self) -> "ParticleState":
        s = ParticleState.__new__(ParticleState)
        s.model = self.model
        for name in self.ARRAYS:
            setattr(s, name, wp.clone(getattr(self, name)))
        s.contacts = self.contacts.copy()
        s.time = self.time
        s.step_count = self.step_count
        return s

    def kinetic_energy(self) -> float:
        m = self.model
        v = self.velocity.numpy().astype(np.float64)
        w = self.angular_velocity.numpy().astype(np.float64)
        return float(0.5 * np.sum(m.mass_np * np.sum(v * v, 1)) + 0.5 * np.sum(m.inertia_np * np.sum(w * w, 1)))


def _make_grid(model: ParticleModel, positions_np=None):
    cell = model.query_radius
    if model.box_lo is not None:
        extent = model.box_len
    elif positions_np is not None:
        extent = np.ptp(positions_np, axis=0) + cell
    else:
        extent = np.full(3, 64 * cell)
    dims = [int(min(128, max(1, math.ceil(e / cell)))) for e in extent]
    return wp.HashGrid(dims[0], dims[1], dims[2], device=model.device)


def _rebuild(model: ParticleModel, grid, st: ParticleState):
    """Rebuild st.contacts' neighbour list from st.position, carrying history by partner id.

    Host-driven: the overflow count is read back and the capacity grown until every pair
    fits.  While the capacity is unchanged the list keeps its arrays (graphs stay valid)."""
    c = st.contacts
    box_lo, box_len, periodic = model._box_args()
    overflow = wp.zeros(2, dtype=wp.int32, device=model.device)
    grid.build(st.position, model.query_radius)
    capacity = c.capacity
    while True:
        cnt, nb, xi = c.next_buffers() if capacity == c.capacity else c.allocate_next(capacity)
        overflow.zero_()
        wp.launch(
            kc.rebuild_neighbour_list,
            dim=model.count,
            inputs=[grid.id, st.position, model.radius, model.query_radius, model.skin, box_lo, box_len, periodic,
                    c.count, c.neighbours, c.xi, capacity],
            outputs=[cnt, nb, xi, c.positions_at_build, overflow],
            device=model.device,
        )
        ov = overflow.numpy()
        if ov[0] == 0:
            break
        new_capacity = int(ov[1]) + 8
        warnings.warn(
            f"DEM neighbour list overflow: {int(ov[0])} pairs did not fit in {capacity} slots per particle; "
            f"growing to {new_capacity} (contact history kept)",
            RuntimeWarning,
            stacklevel=3,
        )
        capacity = new_capacity
    if capacity != c.capacity:
        c.normal_force = wp.zeros((model.count, capacity), dtype=float, device=model.device)
        c.count, c.neighbours, c.xi = cnt, nb, xi
        c.capacity = capacity
        c._next = None
    else:
        wp.copy(c.count, cnt)
        wp.copy(c.neighbours, nb)
        wp.copy(c.xi, xi)
    c.needs_rebuild = False
    c.host_builds += 1


def _rebuild_on_device(model: ParticleModel, grid, st: ParticleState):
    """Rebuild into fixed-capacity buffers with no host read, so it can sit in a CUDA graph
    (inside ``wp.capture_if``).  Pairs beyond the capacity are counted in ``contacts.overflow``;
    :meth:`DEMSolver.check_device_flags` reads that back at the periodic check.  The hash grid
    must be built already: its radix sort cannot be captured inside a conditional node (seen
    on an H100: "invalid device ordinal" in radix_sort_temp_size, then no graph exec)."""
    c = st.contacts
    box_lo, box_len, periodic = model._box_args()
    cnt, nb, xi = c.next_buffers()
    wp.launch(
        kc.rebuild_neighbour_list,
        dim=model.count,
        inputs=[grid.id, st.position, model.radius, model.query_radius, model.skin, box_lo, box_len, periodic,
                c.count, c.neighbours, c.xi, c.capacity],
        outputs=[cnt, nb, xi, c.positions_at_build, c.overflow],
        device=model.device,
    )
    wp.copy(c.count, cnt)
    wp.copy(c.neighbours, nb)
    wp.copy(c.xi, xi)
    wp.launch(kc.count_event, dim=1, inputs=[c.device_builds], device=model.device)


def _worst_overlap(model: ParticleModel, st: ParticleState):
    grid = _make_grid(model, st.position.numpy())
    _rebuild(model, grid, st)
    box_lo, box_len, periodic = model._box_args()
    worst = wp.zeros(model.count, dtype=float, device=model.device)
    partner = wp.zeros(model.count, dtype=wp.int32, device=model.device)
    c = st.contacts
    wp.launch(kc.max_overlap, dim=model.count, inputs=[st.position, model.radius, c.count, c.neighbours, box_len, periodic],
              outputs=[worst, partner], device=model.device)
    w = worst.numpy()
    i = int(np.argmax(w))
    return float(w[i]), i, int(partner.numpy()[i])


#: the smallest default v_max of DEMSolver (m/s): its earlier fixed default
V_MAX_FLOOR = 1.0


def default_v_max(model: "ParticleModel", state=None) -> float:
    """The impact speed DEMSolver sizes its step for when not told (m/s): the largest of
    :data:`V_MAX_FLOOR`, the free-fall speed sqrt(2 |g| H) over the model's box height H along
    gravity (a grain dropped from the top of the box onto its floor), and 1.5 x the fastest grain of
    ``state``. A faster grain later is caught by :meth:`DEMSolver.check_velocity`."""
    v = V_MAX_FLOOR
    g = float(np.linalg.norm(model.gravity))
    if model.box_lo is not None and g > 0.0:
        ghat = model.gravity / g
        h = float(abs(np.dot(model.box_hi - model.box_lo, ghat)))
        v = max(v, math.sqrt(2.0 * g * h))
    if state is not None:
        vel = state.velocity.numpy()
        if vel.size:
            v = max(v, 1.5 * float(np.max(np.linalg.norm(vel, axis=1))))
    return v


class DEMSolver:
    """Advances a :class:`ParticleState` by one DEM step.

    Args:
        model: the :class:`ParticleModel`.
        dt: default step (s); None: ``model.critical_time_step(v_max)``.
        v_max: the largest impact speed expected (m/s), used for the Hertz contact time. None
            (default): :func:`default_v_max` of the model and ``state`` — the largest of 1 m/s,
            the free-fall speed sqrt(2 |g| H) over the box height H along gravity (when the model
            has a box) and 1.5 x the fastest grain of ``state`` (when given).
        state: the :class:`ParticleState` to be stepped (only read for the default v_max).

    Every step: (1) displacement check against the last neighbour build (one int flag
    read back), rebuild if a particle moved more than skin/2; (2) contact forces
    (particles, walls) into ``state_out.force``/``torque``; (3) symplectic Euler with
    gravity and ``state_in.external_force``/``external_torque``.
    """

    def __init__(self, model: ParticleModel, dt: float | None = None, v_max: float | None = None, state=None):
        self.model = model
        self.v_max = default_v_max(model, state) if v_max is None else float(v_max)
        self.dt_limit = model.critical_time_step(self.v_max)
        self.dt = self.dt_limit if dt is None else float(dt)
        self._check_dt(self.dt)
        self.grid = _make_grid(model)
        self._flags = wp.zeros(2, dtype=wp.int32, device=model.device)
        self.rebuild_every_step = False  # force a rebuild each step (testing)
        self._torque_scratch = None
        self._graphs = {}  # advance(): key -> (captured chunk of steps, its state)
        self._graph_broken = False

    def _check_dt(self, dt):
        m = self.model
        if not (dt > 0.0 and math.isfinite(dt)):
            raise SceneError(f"dem.dt must be > 0, got {dt!r}")
        limit = m.critical_time_step(self.v_max)
        if dt > limit * (1.0 + 1e-9):
            raise StabilityError(
                f"DEM time step {dt:.4g} s exceeds the stable limit {limit:.4g} s = {m.dt_safety:g} x min("
                f"Rayleigh {m.rayleigh_time_step():.4g} s, Hertz contact time {m.hertz_contact_time(self.v_max):.4g} s"
                f" at v_max = {self.v_max:g} m/s)"
            )

    def check_velocity(self, state: ParticleState) -> float:
        """Max particle speed; StabilityError if it exceeds the v_max the step was sized for."""
        vmax = float(np.max(np.linalg.norm(state.velocity.numpy(), axis=1)))
        if vmax > self.v_max:
            self._check_dt_for(vmax, state)
        return vmax

    def _check_dt_for(self, vmax, state):
        m = self.model
        limit = m.critical_time_step(vmax)
        if self.dt > limit:
            raise StabilityError(
                f"particle speed {vmax:.3g} m/s: DEM step {self.dt:.4g} s exceeds {limit:.4g} s "
                f"(Rayleigh {m.rayleigh_time_step():.4g} s, Hertz {m.hertz_contact_time(vmax):.4g} s)",
                step=state.step_count,
            )

    def _scratch_torque(self, n):
        if self._torque_scratch is None or self._torque_scratch.shape[0] != n:
            self._torque_scratch = wp.zeros(n, dtype=wp.vec3, device=self.model.device)
        return self._torque_scratch

    def update_neighbours(self, state: ParticleState) -> bool | None:
        """Rebuild the neighbour list if needed; returns True if it was rebuilt.

        During a graph capture the decision stays on the device (``wp.capture_if`` on the
        displacement flag, fixed-capacity rebuild) and None is returned; the flags it leaves
        are read by :meth:`check_device_flags` at the periodic check."""
        m = self.model
        c = state.contacts
        box_lo, box_len, periodic = m._box_args()
        if wp.get_device(m.device).is_capturing:
            if c.needs_rebuild or self.rebuild_every_step:
                raise LbmDemError("a DEM state whose neighbour list is stale cannot be stepped inside a graph "
                                  "capture: step it once outside the capture first")
            self._flags[0:1].zero_()  # [1] (non-finite particle) accumulates until check_device_flags
            wp.launch(kc.displacement_check, dim=m.count,
                      inputs=[state.position, c.positions_at_build, 0.5 * m.skin, box_len, periodic],
                      outputs=[self._flags], device=m.device)
            # the grid is rebuilt every step in a graph (one sort; cheap next to the contacts)
            self.grid.build(state.position, m.query_radius)
            wp.capture_if(self._flags, on_true=_rebuild_on_device, model=m, grid=self.grid, st=state)
            return None
        if not (c.needs_rebuild or self.rebuild_every_step):
            self._flags.zero_()
            wp.launch(kc.displacement_check, dim=m.count,
                      inputs=[state.position, c.positions_at_build, 0.5 * m.skin, box_len, periodic],
                      outputs=[self._flags], device=m.device)
            flags = self._flags.numpy()
            if flags[1] > 0:
                raise StabilityError(
                    f"non-finite position for particle {int(flags[1]) - 1} at step {state.step_count}",
                    step=state.step_count, particle=int(flags[1]) - 1,
                )
            if flags[0] == 0:
                return False
        _rebuild(m, self.grid, state)
        return True

    def prepare_capture(self, state: ParticleState):
        """Make ``state`` ready to be stepped inside a graph capture: a fresh neighbour list,
        the grid's sort buffers reserved, the scratch arrays allocated."""
        m = self.model
        if state.contacts.needs_rebuild:
            _rebuild(m, self.grid, state)
        self.grid.reserve(m.count)
        state.contacts.next_buffers()
        self._scratch_torque(m.count)

    def check_device_flags(self, state: ParticleState) -> bool:
        """After graph replays: raise on a non-finite particle; on a neighbour-list overflow,
        warn, grow the list (a host rebuild) and return True (graphs holding the old list
        must be captured again).  One small read."""
        flags = self._flags.numpy()
        if flags[1] > 0:
            raise StabilityError(f"non-finite position for particle {int(flags[1]) - 1} by step {state.step_count}",
                                 step=state.step_count, particle=int(flags[1]) - 1)
        c = state.contacts
        ov = c.overflow.numpy()
        if ov[0] == 0:
            return False
        warnings.warn(f"DEM neighbour list overflowed inside a graph: {int(ov[0])} pair slots were missing "
                      f"(capacity {c.capacity}, up to {int(ov[1])} needed) since the last check; growing the list",
                      RuntimeWarning, stacklevel=2)
        c.overflow.zero_()
        _rebuild(self.model, self.grid, state)
        return True

    def step(self, state_in: ParticleState, state_out: ParticleState | None = None, dt: float | None = None,
             timers: dict | None = None) -> ParticleState:
        """One step state_in -> state_out (in place when state_out is None or state_in).

        Out of place, the contact history moves to state_out (the two ContactStates are
        swapped), so ping-ponging two states works."""
        m = self.model
        if dt is None:
            dt = self.dt
        elif dt != self.dt:
            self._check_dt(dt)
        if state_out is None:
            state_out = state_in
        d = m.device

        def tick():
            if timers is not None:
                wp.synchronize_device(d)
                return time.perf_counter()
            return 0.0

        t0 = tick()
        rebuilt = self.update_neighbours(state_in)
        t1 = tick()
        c = state_in.contacts
        box_lo, box_len, periodic = m._box_args()
        state_out.force.zero_()
        state_out.torque.zero_()
        state_out.wall_force.zero_()
        state_out.contact_count.zero_()
        state_out.contact_number.zero_()
        wp.launch(
            kc.particle_contacts, dim=m.count,
            inputs=[state_in.position, state_in.velocity, state_in.angular_velocity, m.radius, m.mass, m.inertia,
                    c.count, c.neighbours, m.params, box_len, periodic, float(dt), c.xi],
            outputs=[state_out.force, state_out.torque, c.normal_force, state_out.contact_number,
                     state_out.contact_count], device=d,
        )
        if m.walls:
            wp.launch(
                kc.wall_contacts, dim=m.count,
                inputs=[state_in.position, state_in.velocity, state_in.angular_velocity, m.radius, m.mass, m.inertia,
                        state_in.wall_point, m.wall_normals, m.wall_velocities, m.wall_params, float(dt), c.wall_xi],
                outputs=[state_out.force, state_out.torque, state_out.wall_force, c.wall_normal_force,
                         state_out.contact_number, state_out.contact_count], device=d,
            )
        wall_rolling = any((w.material or m.material).mu_r > 0.0 for w in m.walls) if m.walls else False
        if m.material.mu_r > 0.0 or wall_rolling:
            torque_before = self._scratch_torque(m.count)
            wp.launch(kc.add_vec3, dim=m.count, inputs=[state_out.torque, state_in.external_torque],
                      outputs=[torque_before], device=d)
            if m.material.mu_r > 0.0:
                wp.launch(kc.rolling_resistance, dim=m.count,
                          inputs=[state_in.angular_velocity, m.radius, m.inertia, torque_before, c.count,
                                  c.neighbours, c.normal_force, state_out.contact_number, float(m.material.mu_r),
                                  float(dt)],
                          outputs=[state_out.torque], device=d)
            if wall_rolling:
                wp.launch(kc.wall_rolling_resistance, dim=m.count,
                          inputs=[state_in.angular_velocity, m.radius, m.inertia, torque_before, m.wall_params,
                                  c.wall_normal_force, state_out.contact_number, float(dt)],
                          outputs=[state_out.torque], device=d)
        t2 = tick()
        wp.launch(
            ki.integrate_particles, dim=m.count,
            inputs=[state_in.position, state_in.velocity, state_in.angular_velocity, state_in.orientation,
                    state_out.force, state_out.torque, state_in.external_force, state_in.external_torque,
                    m.mass, m.inertia, m.virtual_mass, m.virtual_inertia, state_in.virtual_accel,
                    state_in.virtual_alpha, m.fixed, _vec3(m.gravity), float(dt), box_lo, box_len, periodic],
            outputs=[state_out.position, state_out.velocity, state_out.angular_velocity, state_out.orientation],
            device=d,
        )
        if m.walls:
            wp.launch(ki.advance_walls, dim=len(m.walls), inputs=[state_in.wall_point, m.wall_velocities, float(dt)],
                      outputs=[state_out.wall_point], device=d)
        t3 = tick()
        if state_out is not state_in:
            state_in.contacts, state_out.contacts = state_out.contacts, state_in.contacts
            state_in.contacts.needs_rebuild = True  # stale: its history now lives in state_out
        state_out.time = state_in.time + dt
        state_out.step_count = state_in.step_count + 1
        if timers is not None:
            timers["neighbours"] = timers.get("neighbours", 0.0) + (t1 - t0)
            timers["contacts"] = timers.get("contacts", 0.0) + (t2 - t1)
            timers["integrate"] = timers.get("integrate", 0.0) + (t3 - t2)
            timers["rebuilds"] = timers.get("rebuilds", 0) + int(bool(rebuilt))
        return state_out

    def run(self, state: ParticleState, steps: int, dt: float | None = None) -> ParticleState:
        for _ in range(int(steps)):
            self.step(state, dt=dt)
        return state

    def advance(self, state: ParticleState, steps: int, graphs: bool | None = None, chunk: int = 50) -> ParticleState:
        """``steps`` in-place steps of ``state`` at the default dt with no host read inside.

        With graphs (None: on CUDA), ``chunk`` steps are captured once per (state, material,
        dt) and replayed; the neighbour-list decision stays on the device and the device
        flags (non-finite particle, list overflow) are read once at the end. A capture or
        first launch that fails warns and the steps run eagerly. Same numbers as ``run``."""
        steps = int(steps)
        use = wp.get_device(self.model.device).is_cuda if graphs is None else bool(graphs)
        chunk = max(1, min(int(chunk), steps))
        done = 0
        if use and not self._graph_broken and steps >= chunk:
            graph, done = self._graph_for(state, chunk)  # a fresh capture has run once (its first launch)
            if graph is not None:
                while steps - done >= chunk:
                    wp.capture_launch(graph)
                    done += chunk
                    state.time += chunk * self.dt
                    state.step_count += chunk
                if self.check_device_flags(state):
                    self._graphs.clear()  # the list grew: the graphs hold the old one
        for _ in range(steps - done):
            self.step(state)
        return state

    def _graph_for(self, state, chunk):
        """(graph of ``chunk`` steps of ``state``, steps it has already run): a new graph is
        launched once (its first launch instantiates it and can fail: then (None, 0), and the
        solver steps eagerly)."""
        m = self.model
        key = (id(state), id(state.contacts), m.material_version, chunk, self.dt, state.contacts.capacity)
        if key in self._graphs and self._graphs[key][1] is state:
            return self._graphs[key][0], 0
        self._graphs.clear()  # one live graph: states and materials change between packing passes
        self.prepare_capture(state)
        t, n = state.time, state.step_count
        try:
            with wp.ScopedCapture(device=m.device) as cap:
                for _ in range(chunk):
                    self.step(state)
        except Exception as exc:  # noqa: BLE001 - any capture failure means: step eagerly
            state.time, state.step_count = t, n
            return self._graph_failed(exc)
        state.time, state.step_count = t, n
        try:
            wp.capture_launch(cap.graph)
        except Exception as exc:  # noqa: BLE001
            return self._graph_failed(exc)
        state.time += chunk * self.dt
        state.step_count += chunk
        self._graphs[key] = (cap.graph, state)  # holding the state keeps its id (the key) unique
        return cap.graph, chunk

    def _graph_failed(self, exc):
        warnings.warn(f"DEM steps could not be captured in a graph ({type(exc).__name__}: {exc}); "
                      "stepping without graphs", RuntimeWarning, stacklevel=3)
        self._graph_broken = True
        return None, 0
