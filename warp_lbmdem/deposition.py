"""Packing generator (DEM deposition): a granular bed of a given size distribution at a target porosity.

Procedure (``pack``):

1. diameters drawn from a :class:`SizeDistribution` (sieve table or uniform range; default
   the Wentworth coarse-sand class 0.5-1.0 mm, mass uniformly spread over the range);
2. grains inserted without overlap on a jittered lattice (pitch 1.05 d_max) above a floor,
   in a box with lateral walls or lateral periodic boundaries;
3. deposition under gravity until the kinetic energy has decayed, with a *deposition
   friction* chosen by a control parameter s in [0, 1] (:func:`deposition_friction`:
   mu 0 -> real, then rolling resistance 0 -> mu_r_loose, then mu real -> mu_loose).
   Frictionless grains settle dense, rough grains with rolling resistance loose;
4. s is found by bisection / regula falsi on the measured porosity (same grains, same
   initial positions each time); a target outside [n(0), n(1)] is a SceneError stating the
   reached range;
   The porosity used is the one *after* step 5, which is part of every trial;
5. the real sliding friction and restitution are restored and the bed relaxed until the
   kinetic energy has decayed again. Rolling resistance stays at the deposition value
   (``parameters["final_mu_r"]``) unless the material sets its own: it stands in for grain
   shape, and without it a loose bed collapses when shaken.

Reduced stiffness: during packing Young's modulus is multiplied by ``stiffness_scale``
(default 0.01, i.e. 6.1 MPa for Table-2 sand); the step grows as 1/sqrt(E). Geometry is
what a packing is for; the overlaps under self weight stay below ~0.5 % of a radius at
this scale for beds a few cm deep (reported as ``max_overlap``).

Porosity is measured as :func:`warp_lbmdem.packing.measure_porosity` does, in the central region of
the bed; the result is a :class:`warp_lbmdem.packing.Packing`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from warp_lbmdem.dem import DEMSolver, Material, ParticleModel, Wall
from warp_lbmdem.errors import SceneError
from warp_lbmdem.packing import Packing, _central_region, measure_porosity

__all__ = ["SizeDistribution", "pack", "deposition_friction", "bed_depth_estimate", "min_packable_count"]


# ----------------------------------------------------------------------------- sizes
@dataclass(frozen=True)
class SizeDistribution:
    """Particle size distribution by mass: sieve sizes (m, increasing) and the mass
    fraction of each interval between consecutive sizes. Within an interval the mass is
    spread uniformly in diameter (linear interpolation of the sieve curve)."""

    sizes: tuple
    mass_fractions: tuple
    name: str = ""

    def __post_init__(self):
        s = np.asarray(self.sizes, float)
        f = np.asarray(self.mass_fractions, float)
        if s.ndim != 1 or s.size < 2 or not np.all(np.isfinite(s)) or s[0] <= 0 or np.any(np.diff(s) <= 0):
            raise SceneError(f"packing.sizes must be >= 2 increasing positive diameters (m), got {self.sizes!r}")
        if f.shape != (s.size - 1,) or np.any(f < 0) or not np.isclose(f.sum(), 1.0, atol=1e-6):
            raise SceneError(
                f"packing.mass_fractions must be {s.size - 1} non-negative numbers summing to 1, got {self.mass_fractions!r}"
            )

    @classmethod
    def uniform(cls, d_min: float, d_max: float, name: str = "") -> "SizeDistribution":
        if not (0 < d_min < d_max):
            raise SceneError(f"packing.d_min must be in (0, d_max = {d_max!r}), got {d_min!r}")
        return cls((d_min, d_max), (1.0,), name or f"uniform {d_min * 1e3:g}-{d_max * 1e3:g} mm")

    @classmethod
    def from_sieve(cls, sizes, percent_passing, name: str = "sieve") -> "SizeDistribution":
        """From a sieve table: sizes (m, increasing) and % (or fraction) passing each size."""
        p = np.asarray(percent_passing, float)
        if p.max() > 1.0 + 1e-9:
            p = p / 100.0
        if np.any(np.diff(p) < 0) or abs(p[-1] - 1.0) > 1e-6 or p[0] < 0:
            raise SceneError(f"packing.percent_passing must increase to 100 %, got {list(percent_passing)!r}")
        frac = np.diff(p)
        frac = frac / frac.sum()
        return cls(tuple(float(x) for x in sizes), tuple(float(x) for x in frac), name)

    @classmethod
    def wentworth_coarse_sand(cls) -> "SizeDistribution":
        return cls.uniform(0.5e-3, 1.0e-3, "Wentworth coarse sand 0.5-1.0 mm")

    @property
    def d_max(self) -> float:
        return float(self.sizes[-1])

    @property
    def d_min(self) -> float:
        return float(self.sizes[0])

    def sample(self, n: int, rng) -> np.ndarray:
        """n diameters. Mass uniform in d on [a, b] means number density ~ d^-3 there."""
        s = np.asarray(self.sizes, float)
        f = np.asarray(self.mass_fractions, float)
        a, b = s[:-1], s[1:]
        # mean particle mass per unit mass fraction ~ 1 / (number per unit mass): number ~ f / <d^3>_mass
        # number of grains per unit mass in bin k ~ int d^-3 dd / int d^0 dd over the bin
        num_per_mass = (0.5 * (a**-2 - b**-2)) / (b - a)
        w = f * num_per_mass
        w = w / w.sum()
        k = rng.choice(len(w), size=n, p=w)
        u = rng.random(n)
        ak, bk = a[k], b[k]
        return (ak**-2 - u * (ak**-2 - bk**-2)) ** -0.5



class _Depositor:
    """One bed (grains, box, initial positions) deposited under gravity for a given s."""

    def __init__(self, radii, box_lo, box_hi, periodic_lateral, x0, v0, material, stiffness_scale, restitution,
                 mu_r_loose, mu_loose, device, ke_tol, max_time, check_every):
        self.radii = radii
        self.box_lo, self.box_hi = box_lo, box_hi
        self.periodic_lateral = periodic_lateral
        self.x0, self.v0 = x0, v0
        self.material = material
        self.pack_material = replace(material, E=material.E * stiffness_scale, e=restitution)
        self.mu_r_loose = mu_r_loose
        self.mu_loose = max(mu_loose, material.mu)
        walls = [Wall((0, 0, box_lo[2]), (0, 0, 1))]
        if not periodic_lateral:
            walls += [
                Wall((box_lo[0], 0, 0), (1, 0, 0)), Wall((box_hi[0], 0, 0), (-1, 0, 0)),
                Wall((0, box_lo[1], 0), (0, 1, 0)), Wall((0, box_hi[1], 0), (0, -1, 0)),
            ]
        self.model = ParticleModel(
            radii, self.pack_material, walls=walls, box_lo=box_lo, box_hi=box_hi,
            periodic=(periodic_lateral, periodic_lateral, False), gravity=(0, 0, -9.81), device=device,
        )
        h0 = float(np.max(x0[:, 2]) - box_lo[2])
        self.v_max = max(1.0, 1.2 * math.sqrt(2 * 9.81 * h0))
        self.solver = DEMSolver(self.model, v_max=self.v_max)
        m_mean = float(np.mean(self.model.mass_np))
        self.ke_threshold = ke_tol * len(radii) * m_mean * 9.81 * 2.0 * float(np.mean(radii))
        self.max_time = max_time
        self.check_every = check_every
        self.steps = 0

    def _settle(self, state, min_time=0.0):
        t = 0.0
        while True:
            self.solver.advance(state, self.check_every)  # on CUDA: graph replays, one read per check
            self.steps += self.check_every
            t += self.check_every * self.solver.dt
            ke = state.kinetic_energy()
            if not math.isfinite(ke):
                raise SceneError("packing diverged (non-finite kinetic energy); lower stiffness_scale or restitution")
            if (t >= min_time and ke < self.ke_threshold) or t >= self.max_time:
                return t, ke

    def friction(self, s):
        """Deposition friction for control s in [0, 1]: (mu, mu_r)."""
        return deposition_friction(s, self.material.mu, self.mu_r_loose, self.mu_loose)

    def deposit(self, s):
        mu, mu_r = self.friction(s)
        mat = replace(self.pack_material, mu=mu, mu_r=mu_r)
        self.model.set_material(mat)
        state = self.model.state(self.x0, velocities=self.v0)
        t, ke = self._settle(state, min_time=0.02)
        return state, t, ke

    def relax_with(self, state, material, mu_r):
        self.model.set_material(replace(material, E=self.pack_material.E, mu_r=mu_r))
        return self._settle(state, min_time=0.005)


def deposition_friction(s: float, mu_real: float, mu_r_loose: float, mu_loose: float):
    """Control path s in [0, 1] -> (mu, mu_r) during deposition:

    * s in [0, 1/3]: mu 0 -> mu_real, no rolling resistance (dense end);
    * s in [1/3, 2/3]: mu_real, mu_r 0 -> mu_r_loose;
    * s in [2/3, 1]: mu mu_real -> mu_loose, mu_r_loose (loose end).

    Beds deposited with mu above the real one partly collapse when the real friction is
    restored (mu = 1, mu_r = 1: n = 0.487 deposited, 0.454 after restoring mu = 0.5, 300
    grains); the porosity that counts is the one after restoring it."""
    s = min(max(float(s), 0.0), 1.0)
    if s <= 1.0 / 3.0:
        return 3.0 * s * mu_real, 0.0
    if s <= 2.0 / 3.0:
        return mu_real, (3.0 * s - 1.0) * mu_r_loose
    return mu_real + (3.0 * s - 2.0) * (mu_loose - mu_real), mu_r_loose


def _insert(radii, box_lo, box_hi, d_max, rng):
    pitch = 1.05 * d_max
    nx = int(math.floor((box_hi[0] - box_lo[0]) / pitch))
    ny = int(math.floor((box_hi[1] - box_lo[1]) / pitch))
    n = len(radii)
    nz = int(math.ceil(n / (nx * ny)))
    ii = np.arange(n)
    ix, iy, iz = ii % nx, (ii // nx) % ny, ii // (nx * ny)
    offx = box_lo[0] + 0.5 * ((box_hi[0] - box_lo[0]) - nx * pitch) + 0.5 * pitch
    offy = box_lo[1] + 0.5 * ((box_hi[1] - box_lo[1]) - ny * pitch) + 0.5 * pitch
    x = np.stack([offx + ix * pitch, offy + iy * pitch, box_lo[2] + 0.5 * pitch + iz * pitch], 1).astype(float)
    slack = (0.5 * pitch - radii)[:, None]
    x += rng.uniform(-1, 1, size=x.shape) * 0.9 * slack
    return x, nz


def bed_depth_estimate(n_particles: int, distribution: "SizeDistribution", porosity: float | None = None,
                       aspect: float = 1.5, floor_margin: float = 2.0, top_margin: float = 2.0, seed: int = 0):
    """What :func:`pack` would build, before any DEM: (lateral size m, bed depth m, depth of the central
    region after the margins, in d_max).  The depth is the solid volume over (1 − porosity) × the box's
    area, as the deposited bed's 99th-percentile top lies within a few % of it (200 grains of the
    default sand at porosity 0.40: estimate 3.8 d_max, deposited 3.8 d_max)."""
    d = distribution.sample(int(n_particles), np.random.default_rng(seed))
    d_max = distribution.d_max
    v_solid = float(np.sum(np.pi / 6.0 * d**3))
    n_guess = 0.42 if porosity is None else porosity
    lateral = max(4.0 * d_max, (v_solid / (1.0 - n_guess) / aspect) ** (1.0 / 3.0))
    depth = v_solid / ((1.0 - n_guess) * lateral * lateral)
    return lateral, depth, depth / d_max - floor_margin - top_margin


def min_packable_count(distribution: "SizeDistribution", porosity: float | None = None, region_d_max: float = 2.0,
                       **kw) -> int:
    """The smallest grain count whose estimated central region (:func:`bed_depth_estimate`) is
    ``region_d_max`` d_max deep."""
    n = 20
    while bed_depth_estimate(n, distribution, porosity, **kw)[2] < region_d_max and n < 10**7:
        n = int(math.ceil(n * 1.1))
    lo, hi = max(20, int(n / 1.1)), n
    while lo < hi:  # bisect the last step
        mid = (lo + hi) // 2
        if bed_depth_estimate(mid, distribution, porosity, **kw)[2] < region_d_max:
            lo = mid + 1
        else:
            hi = mid
    return hi


def pack(
    target_porosity: float | None = None,
    n_particles: int = 1000,
    distribution: SizeDistribution | None = None,
    lateral: str = "periodic",
    lateral_size: float | None = None,
    aspect: float = 1.5,
    material: Material | None = None,
    stiffness_scale: float = 0.01,
    restitution: float = 0.1,
    mu_r_loose: float = 1.0,
    mu_loose: float = 2.0,
    tolerance: float = 0.005,
    max_iterations: int = 10,
    n_slabs: int = 4,
    floor_margin: float = 2.0,
    top_margin: float = 2.0,
    wall_margin: float = 1.5,
    ke_tol: float = 5e-5,
    max_time: float = 0.5,
    check_every: int = 250,
    seed: int = 0,
    deposition_s: float | None = None,
    start_s: float | None = None,
    device=None,
    log=None,
) -> Packing:
    """Pack ``n_particles`` grains to ``target_porosity``.

    With ``target_porosity=None`` a single deposition is made at ``deposition_s`` (default:
    the real friction, s = 1/3).

    See the module docstring for the method. ``log`` is a callable taking a string (progress)."""
    t_start = time.perf_counter()
    material = material if material is not None else Material()
    distribution = distribution if distribution is not None else SizeDistribution.wentworth_coarse_sand()
    if lateral not in ("periodic", "walls"):
        raise SceneError(f"packing.lateral must be 'periodic' or 'walls', got {lateral!r}")
    if n_particles < 20:
        raise SceneError(f"packing.n_particles must be >= 20, got {n_particles!r}")
    if target_porosity is not None and not (0.2 < target_porosity < 0.7):
        raise SceneError(f"packing.target_porosity must be in (0.2, 0.7), got {target_porosity!r}")
    if not (0.0 < stiffness_scale <= 1.0):
        raise SceneError(f"packing.stiffness_scale must be in (0, 1], got {stiffness_scale!r}")
    periodic_lateral = lateral == "periodic"
    rng = np.random.default_rng(seed)
    d = distribution.sample(int(n_particles), rng)
    radii = 0.5 * d
    d_max = distribution.d_max
    v_solid = float(np.sum(np.pi / 6.0 * d**3))
    if lateral_size is None:
        n_guess = 0.42 if target_porosity is None else target_porosity
        lateral_size = max(4.0 * d_max, (v_solid / (1.0 - n_guess) / aspect) ** (1.0 / 3.0))
    L = float(lateral_size)
    if L < 4.0 * d_max:
        raise SceneError(f"packing.lateral_size must be >= 4 d_max = {4 * d_max:.4g} m, got {L:.4g} m")
    h_est = v_solid / ((1.0 - 0.36) * L * L)  # densest bed height
    if h_est - (floor_margin + top_margin) * d_max < 1.0 * d_max:  # checked again (2 d_max) on the real bed
        raise SceneError(
            f"packing.n_particles = {n_particles} makes a bed about {h_est / d_max:.2g} d_max deep: too shallow "
            f"for a central region after the {floor_margin:g} + {top_margin:g} d_max margins"
        )
    box_lo = np.zeros(3)
    x0, nz = _insert(radii, box_lo, np.array([L, L, 1.0]), d_max, rng)
    box_hi = np.array([L, L, float(np.max(x0[:, 2]) + 2 * d_max)])
    v0 = rng.normal(scale=0.01, size=x0.shape)

    dep = _Depositor(radii, box_lo, box_hi, periodic_lateral, x0, v0, material, stiffness_scale, restitution,
                     mu_r_loose, mu_loose, device, ke_tol, max_time, check_every)

    def measure(state):
        x = state.position.numpy().astype(float)
        lo, hi = _central_region(x, radii, box_lo, box_hi, periodic_lateral, d_max, floor_margin, top_margin,
                                 wall_margin)
        if hi[2] - lo[2] < 2.0 * d_max:
            raise SceneError(
                f"packing: bed too shallow for a central region ({(hi[2] - lo[2]) / d_max:.2g} d_max after margins); "
                f"raise n_particles or aspect"
            )
        n, err, slabs = measure_porosity(x, radii, lo, hi, periodic_lateral, n_slabs)
        return n, err, slabs, x, lo, hi

    def say(msg):
        if log is not None:
            log(msg)

    history = []

    def run(s):
        state, t, ke = dep.deposit(s)
        n_dep = measure(state)[0]
        # restore the real sliding friction and restitution; rolling resistance stays at the
        # deposition value unless the material has its own (it stands in for grain shape and is
        # what keeps a loose bed loose)
        mu_d, mu_r_d = dep.friction(s)
        mu_r_final = material.mu_r if material.mu_r > 0.0 else mu_r_d
        t2, ke = dep.relax_with(state, material, mu_r_final)
        res = measure(state)
        history.append({"s": s, "porosity": res[0], "uncertainty": res[1], "porosity_deposited": n_dep,
                        "time": t + t2, "ke": ke, "mu_r_final": mu_r_final})
        say(f"deposition s={s:.4f} (mu={mu_d:.3f}, mu_r={mu_r_d:.3f}): n = {n_dep:.4f}; "
            f"with real friction: n = {res[0]:.4f} +- {res[1]:.4f} ({t + t2:.3f} s simulated)")
        return state, res

    first = None
    if target_porosity is not None and start_s is not None:
        # a calibration found before (a scene's particles.deposition_s): one deposition when it still
        # gives the target, else the search below as if no start had been given
        if not (0.0 <= float(start_s) <= 1.0):
            raise SceneError(f"particles.deposition_s must be in [0, 1], got {start_s!r}")
        state, res = run(float(start_s))
        if abs(res[0] - target_porosity) <= tolerance:
            first = (float(start_s), state, res)
        else:
            say(f"deposition s={float(start_s):.4f} gave n = {res[0]:.4f}, not {target_porosity} within {tolerance}: "
                f"calibrating")
    if first is not None:
        s_best, state, res = first
    elif target_porosity is None:
        s_best = 1.0 / 3.0 if deposition_s is None else float(deposition_s)
        state, res = run(s_best)
    else:
        state_lo, res_lo = run(0.0)
        if target_porosity < res_lo[0] - tolerance:
            raise SceneError(
                f"packing.target_porosity = {target_porosity:g} is below the densest porosity reached "
                f"({res_lo[0]:.4f}, frictionless deposition); reachable range [{res_lo[0]:.4f}, loosest]"
            )
        best = (abs(res_lo[0] - target_porosity), 0.0, state_lo, res_lo)
        if best[0] > tolerance:
            state_hi, res_hi = run(1.0)
            if target_porosity > res_hi[0] + tolerance:
                raise SceneError(
                    f"packing.target_porosity = {target_porosity:g} is outside the reachable range "
                    f"[{res_lo[0]:.4f}, {res_hi[0]:.4f}] (deposition friction mu 0..{max(mu_loose, material.mu):g}, "
                    f"rolling mu_r 0..{mu_r_loose:g})"
                )
            if abs(res_hi[0] - target_porosity) < best[0]:
                best = (abs(res_hi[0] - target_porosity), 1.0, state_hi, res_hi)
            a, na, b, nb = 0.0, res_lo[0], 1.0, res_hi[0]
            it = 0
            while best[0] > tolerance and it < max_iterations:
                it += 1
                # regula falsi, kept inside the bracket (bisection when it stalls)
                s = a + (target_porosity - na) * (b - a) / (nb - na) if nb != na else 0.5 * (a + b)
                s = float(np.clip(s, a + 0.1 * (b - a), b - 0.1 * (b - a)))
                st, res = run(s)
                if abs(res[0] - target_porosity) < best[0]:
                    best = (abs(res[0] - target_porosity), s, st, res)
                if res[0] < target_porosity:
                    a, na = s, res[0]
                else:
                    b, nb = s, res[0]
            if best[0] > tolerance:
                raise SceneError(
                    f"packing.target_porosity = {target_porosity:g} not reached within {tolerance:g} after "
                    f"{len(history)} depositions (closest {best[3][0]:.4f}; reached range "
                    f"[{min(h['porosity'] for h in history):.4f}, {max(h['porosity'] for h in history):.4f}])"
                )
        _, s_best, state, res = best

    n, err, slabs, x, lo, hi = res
    from warp_lbmdem.dem import _worst_overlap  # noqa: PLC0415 (diagnostic only)

    worst, _, _ = _worst_overlap(dep.model, state)
    params = {
        "target_porosity": target_porosity,
        "n_particles": int(n_particles),
        "distribution": {"name": distribution.name, "sizes": list(distribution.sizes),
                         "mass_fractions": list(distribution.mass_fractions)},
        "lateral": lateral,
        "material": {k: getattr(material, k) for k in ("E", "nu", "mu", "e", "mu_r", "density")},
        "stiffness_scale": stiffness_scale,
        "packing_E": dep.pack_material.E,
        "restitution_during_packing": restitution,
        "deposition_s": s_best,
        "deposition_mu": deposition_friction(s_best, material.mu, mu_r_loose, mu_loose)[0],
        "deposition_mu_r": deposition_friction(s_best, material.mu, mu_r_loose, mu_loose)[1],
        "final_mu_r": material.mu_r if material.mu_r > 0.0 else deposition_friction(s_best, material.mu, mu_r_loose, mu_loose)[1],
        "max_overlap": worst,
        "iterations": history,
        "dem_steps": dep.steps,
        "dt": dep.solver.dt,
        "seed": seed,
        "wall_time_s": time.perf_counter() - t_start,
    }
    return Packing(
        positions=x.astype(np.float32), radii=radii.astype(np.float32), box_lo=box_lo, box_hi=box_hi,
        periodic=(periodic_lateral, periodic_lateral, False), porosity=n, porosity_uncertainty=err,
        region_lo=lo, region_hi=hi, porosity_slabs=np.asarray(slabs), parameters=params,
    )
