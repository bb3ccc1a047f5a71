"""Packing generator: a granular bed of a given size distribution at a target porosity.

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

Porosity is measured in a central region away from the floor, the free surface (2 d_max
margins) and lateral walls (1.5 d_max), with the exact sphere-slab volume (caps) and a
fixed quadrature for spheres cut by lateral planes. The uncertainty is the standard error
over ``n_slabs`` horizontal sub-slabs: std(slab porosities) / sqrt(n_slabs).

Packing files (``Packing.load`` / :func:`load_packing_file`, scene key ``particles.file``) are
checked, not trusted: shapes, finite values, radii > 0, lengths within ``LENGTH_RANGE``, grains
inside the box, no massive overlaps; what is missing (box, region) is derived from the grains, and
the porosity is measured from the grains again, so a stale stored value cannot reach a run's results.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import warp as wp

from warp_lbmdem.dem import DEMSolver, Material, ParticleModel, Wall
from warp_lbmdem.errors import SceneError

__all__ = ["SizeDistribution", "Packing", "PackingFileWarning", "pack", "measure_porosity", "load_packing_file"]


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


# ----------------------------------------------------------------------------- porosity
def _unit_ball_points(n_side: int = 16):
    g = (np.arange(n_side) + 0.5) / n_side * 2.0 - 1.0
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p[np.sum(p * p, 1) <= 1.0]


_BALL = _unit_ball_points()


def _slab_volume(zc, r, z1, z2):
    """Exact volume of spheres (centre height zc, radius r) between planes z1 < z2."""
    lo = np.clip(z1 - zc, -r, r)
    hi = np.clip(z2 - zc, -r, r)
    return np.pi * (r * r * (hi - lo) - (hi**3 - lo**3) / 3.0)


def measure_porosity(positions, radii, region_lo, region_hi, lateral_periodic=True, n_slabs=4):
    """Porosity of the box region [region_lo, region_hi] (lateral x, y; vertical z).

    Returns (porosity, standard error over n_slabs sub-slabs, slab porosities).
    With lateral_periodic the region spans the whole periodic cross-section (positions
    wrapped), so only the z cut matters and the volume is exact; otherwise spheres cut by
    a lateral plane are integrated with a fixed 16^3 quadrature."""
    x = np.asarray(positions, float)
    r = np.asarray(radii, float)
    lo = np.asarray(region_lo, float)
    hi = np.asarray(region_hi, float)
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    edges = np.linspace(lo[2], hi[2], n_slabs + 1)
    if lateral_periodic:
        inside_lat = np.ones(len(r), bool)
        cut_lat = np.zeros(len(r), bool)
    else:
        inside_lat = np.all((x[:, :2] - r[:, None] >= lo[:2]) & (x[:, :2] + r[:, None] <= hi[:2]), axis=1)
        outside = np.any((x[:, :2] + r[:, None] <= lo[:2]) | (x[:, :2] - r[:, None] >= hi[:2]), axis=1)
        cut_lat = ~inside_lat & ~outside
    solid = []
    for z1, z2 in zip(edges[:-1], edges[1:]):
        v = float(np.sum(_slab_volume(x[inside_lat, 2], r[inside_lat], z1, z2)))
        for i in np.flatnonzero(cut_lat):
            if x[i, 2] + r[i] <= z1 or x[i, 2] - r[i] >= z2:
                continue
            p = x[i] + r[i] * _BALL
            ok = np.all((p[:, :2] >= lo[:2]) & (p[:, :2] <= hi[:2]), 1) & (p[:, 2] >= z1) & (p[:, 2] <= z2)
            v += 4.0 / 3.0 * np.pi * r[i] ** 3 * ok.mean()
        solid.append(v)
    slab_vol = area * np.diff(edges)
    n_slab = 1.0 - np.asarray(solid) / slab_vol
    n_total = 1.0 - sum(solid) / (area * (hi[2] - lo[2]))
    return float(n_total), float(np.std(n_slab, ddof=1) / math.sqrt(n_slabs)), n_slab


# ----------------------------------------------------------------------------- packing
@dataclass
class Packing:
    """A packed bed: positions (m), radii (m), box, measured porosity and how it was made."""

    positions: np.ndarray
    radii: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    periodic: tuple
    porosity: float
    porosity_uncertainty: float
    region_lo: np.ndarray
    region_hi: np.ndarray
    porosity_slabs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    parameters: dict = field(default_factory=dict)

    @property
    def count(self) -> int:
        return int(len(self.radii))

    @property
    def bed_height(self) -> float:
        return float(np.max(self.positions[:, 2] + self.radii) - self.box_lo[2])

    def save(self, path):
        """Write the packing to ``path`` (.npz): to a temporary file beside it, then renamed, so a
        crash never leaves a half-written packing."""
        path = os.fspath(path)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as fh:
            self._savez(fh)
        os.replace(tmp, path)

    def _savez(self, fh):
        np.savez(
            fh,
            positions=self.positions,
            radii=self.radii,
            box_lo=self.box_lo,
            box_hi=self.box_hi,
            periodic=np.asarray(self.periodic, bool),
            porosity=self.porosity,
            porosity_uncertainty=self.porosity_uncertainty,
            region_lo=self.region_lo,
            region_hi=self.region_hi,
            porosity_slabs=self.porosity_slabs,
            parameters=json.dumps(self.parameters),
        )

    @classmethod
    def load(cls, path, log=None) -> "Packing":
        """Read a packing file and check it: see :func:`load_packing_file`."""
        return load_packing_file(path, log=log)


def _central_region(positions, radii, box_lo, box_hi, periodic_lateral, d_max, floor_margin, top_margin, wall_margin):
    top = np.percentile(positions[:, 2] + radii, 99.0)
    lo = np.array(box_lo, float)
    hi = np.array(box_hi, float)
    lo[2] = box_lo[2] + floor_margin * d_max
    hi[2] = top - top_margin * d_max
    if not periodic_lateral:
        lo[:2] += wall_margin * d_max
        hi[:2] -= wall_margin * d_max
    return lo, hi


# ----------------------------------------------------------------------------- packing files
class PackingFileWarning(UserWarning):
    """A packing file was read, but part of it was derived, re-measured or ignored."""


PACKING_REQUIRED = ("positions", "radii")
PACKING_OPTIONAL = ("box_lo", "box_hi", "periodic", "porosity", "porosity_uncertainty", "region_lo", "region_hi",
                    "porosity_slabs", "parameters")
PACKING_FORMAT = ("an .npz archive (np.savez) with 'positions' (n, 3) m and 'radii' (n,) m; optional: 'box_lo' and "
                  "'box_hi' (3,) m, 'periodic' (3,) bool, 'region_lo' and 'region_hi' (3,) m, 'porosity', "
                  "'porosity_uncertainty', 'porosity_slabs', 'parameters' (JSON text)")
POROSITY_WARN_TOL = 0.005  # stored vs measured porosity: a warning above this
POROSITY_SAME_TOL = 1e-6  # below this the stored value is the same measurement (float32 rounding): kept
MAX_OVERLAP_FRACTION = 0.5  # of the smaller radius; DEM packings stay below ~0.5 %
# lengths a packing file may hold (m): radii in it, |coordinates| below its top; beyond, r³ and squared
# distances leave float64 (a 1e-290 m grain's volume is 0) and the checks below would misjudge them
LENGTH_RANGE = (1e-100, 1e100)
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


def _fmt(v):
    return "[" + ", ".join(f"{float(a):.6g}" for a in np.asarray(v).ravel()) + "]"


def _read_packing_arrays(path, name):
    """The known arrays of an .npz packing file, read without pickles; SceneError for anything else."""
    p = Path(path)
    if not p.exists():
        raise SceneError(f"packing file '{name}': no such file")
    if p.is_dir():
        raise SceneError(f"packing file '{name}' is a directory, not an .npz file; expected {PACKING_FORMAT}")
    from .files import MAX_PACKING_BYTES, check_regular_file

    check_regular_file(p, "packing file", MAX_PACKING_BYTES)  # not a FIFO or a device (opening one could block)
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise SceneError(f"packing file '{name}': cannot read it ({e.strerror or e})") from None
    if not head:
        raise SceneError(f"packing file '{name}' is empty (0 bytes); expected {PACKING_FORMAT}")
    if head.startswith(_NPY_MAGIC):
        raise SceneError(f"packing file '{name}' is a single .npy array, not an .npz archive: write it with "
                         f"np.savez(path, positions=..., radii=...); expected {PACKING_FORMAT}")
    if not head.startswith(_ZIP_MAGIC):
        looks = "text" if all(32 <= b < 127 or b in b"\t\r\n" for b in head) else "binary data"
        raise SceneError(f"packing file '{name}' is not an .npz archive (it starts with {looks} {head!r}, not a "
                         f"zip header); expected {PACKING_FORMAT}")
    from .files import npz_members

    # the known arrays measured from the zip directory and their headers before any is inflated
    npz_members(p, f"packing file '{name}'", names=set(PACKING_REQUIRED + PACKING_OPTIONAL),
                max_total=MAX_PACKING_BYTES)
    out = {}
    try:
        with np.load(p, allow_pickle=False) as z:
            files = list(z.files)
            for key in PACKING_REQUIRED + PACKING_OPTIONAL:
                if key not in files:
                    continue
                try:
                    out[key] = np.asarray(z[key])
                except ValueError as e:
                    if "pickle" in str(e).lower():
                        raise SceneError(
                            f"packing file '{name}': array '{key}' holds pickled Python objects (dtype=object); "
                            f"pickles are refused (loading one can run code): store plain numeric arrays"
                        ) from None
                    raise SceneError(f"packing file '{name}': array '{key}' cannot be read ({e}); the file is "
                                     f"truncated or corrupt") from None
    except SceneError:
        raise
    except Exception as e:  # noqa: BLE001  (zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError, ...)
        raise SceneError(f"packing file '{name}' is not a readable .npz archive ({type(e).__name__}: {e}); the "
                         f"file is truncated or corrupt") from None
    missing = [k for k in PACKING_REQUIRED if k not in out]
    if missing:
        what = ", ".join(f"'{k}'" for k in missing)
        held = ", ".join(f"'{k}'" for k in files) or "no arrays"
        raise SceneError(f"packing file '{name}': required array{'s' if len(missing) > 1 else ''} {what} missing "
                         f"(it holds {held}); required: 'positions' (n, 3) m and 'radii' (n,) m")
    return out


def _numeric(name, key, a, what):
    a = np.asarray(a)
    if a.dtype.kind not in "iuf":
        raise SceneError(f"packing file '{name}': '{key}' must hold numbers ({what}), got dtype {a.dtype}")
    return a if a.dtype.kind == "f" else a.astype(np.float64)


def _vec3(name, key, a):
    v = _numeric(name, key, a, "x, y, z in m")
    if v.shape != (3,):
        raise SceneError(f"packing file '{name}': '{key}' must be 3 numbers (x, y, z in m), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise SceneError(f"packing file '{name}': '{key}' must be finite, got {v.tolist()}")
    return v.astype(np.float64)


def _scalar(a):
    """A finite float from a stored scalar, else None."""
    try:
        v = np.asarray(a)
        if v.size != 1 or v.dtype.kind not in "iuf":
            return None
        v = float(v.reshape(()))
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _massive_overlaps(x, r, box_lo, box_hi, periodic, fraction=MAX_OVERLAP_FRACTION, chunk=1_000_000,
                      budget=None):
    """Pairs of grains overlapping (r_i + r_j - |x_i - x_j|) by more than ``fraction`` of the smaller radius.

    Cell grid of edge 2 r_max (cells ranked per axis, so any coordinates fit), the 27 neighbour
    cells by sorted-key search, candidate pairs expanded in chunks of ``chunk``; lateral periodic
    axes through image grains within one cell of each side. Returns (count, worst, complete):
    worst = (i, j, overlap, overlap / smaller radius, distance) of the largest relative overlap or
    None; complete is False when more than ``budget`` candidate pairs were examined after
    overlaps were found (the count is then a lower bound) or 20 ``budget`` without any (default
    budget: max(5e6, 200 n), above the ~30 n candidates of a real bed)."""
    n = len(r)
    if n < 2:
        return 0, None, True
    budget = max(5_000_000, 200 * n) if budget is None else budget
    h = 2.0 * float(np.max(r))
    pts, orig = x, np.arange(n)
    for a in (0, 1):
        if not periodic[a]:
            continue
        shift = np.zeros(3)
        shift[a] = box_hi[a] - box_lo[a]
        near_lo = pts[:, a] < box_lo[a] + h
        near_hi = pts[:, a] > box_hi[a] - h
        pts = np.concatenate([pts, pts[near_lo] + shift, pts[near_hi] - shift])
        orig = np.concatenate([orig, orig[near_lo], orig[near_hi]])
    rad = r[orig]
    cf = np.floor((pts - pts.min(0)) / h)
    uniq = [np.unique(cf[:, a]) for a in range(3)]
    dims = [len(u) for u in uniq]

    def key_of(c):
        k = np.zeros(len(c), np.int64)
        ok = np.ones(len(c), bool)
        for a in range(3):
            rk = np.minimum(np.searchsorted(uniq[a], c[:, a]), dims[a] - 1)
            ok &= uniq[a][rk] == c[:, a]
            k = k * dims[a] + rk
        return np.where(ok, k, -1)

    order = np.argsort(key_of(cf), kind="stable")
    skey = key_of(cf)[order]
    hits = []  # (i, j, ratio, overlap, distance) arrays
    examined = 0
    complete = True
    grains = np.arange(n)
    for off in ((a, b, c) for a in (-1.0, 0.0, 1.0) for b in (-1.0, 0.0, 1.0) for c in (-1.0, 0.0, 1.0)):
        nk = key_of(cf[:n] + np.array(off))
        ok = nk >= 0
        iv, nk = grains[ok], nk[ok]
        start = np.searchsorted(skey, nk, "left")
        cnt = np.searchsorted(skey, nk, "right") - start
        ok = cnt > 0
        iv, start, cnt = iv[ok], start[ok], cnt[ok]
        cum0 = np.concatenate([[0], np.cumsum(cnt)])
        s = 0
        while s < len(iv):
            e = int(np.searchsorted(cum0, cum0[s] + chunk, "right")) - 1
            e = min(max(e, s + 1), len(iv))
            c = cnt[s:e]
            tot = int(cum0[e] - cum0[s])
            i = np.repeat(iv[s:e], c)
            j = order[np.repeat(start[s:e] - (cum0[s:e] - cum0[s]), c) + np.arange(tot)]
            jo = orig[j]
            keep = i < jo  # each pair once; a grain and its own image never
            i, j, jo = i[keep], j[keep], jo[keep]
            dist = np.sqrt(np.sum((x[i] - pts[j]) ** 2, axis=1))
            ov = r[i] + rad[j] - dist
            rmin = np.minimum(r[i], rad[j])
            bad = ov > fraction * rmin
            if np.any(bad):
                hits.append((i[bad], jo[bad], ov[bad] / rmin[bad], ov[bad], dist[bad]))
            examined += tot
            s = e
            if (hits and examined > budget) or examined > 20 * budget:
                complete = False
                break
        if not complete:
            break
    if not hits:
        return 0, None, complete
    i, j, ratio, ov, dist = (np.concatenate(col) for col in zip(*hits))
    by_ratio = np.argsort(-ratio, kind="stable")
    _, first = np.unique((i * n + j)[by_ratio], return_index=True)  # a pair met directly and via an image
    w = by_ratio[0]
    return len(first), (int(i[w]), int(j[w]), float(ov[w]), float(ratio[w]), float(dist[w])), complete


def load_packing_file(path, log=None) -> Packing:
    """Read a packing file (``particles.file``) and check it; every defect is a SceneError naming the file.

    Format: :data:`PACKING_FORMAT` (what :meth:`Packing.save` writes; ``positions`` and ``radii``
    are enough). Checked: shapes (positions (n, 3), radii (n,), n >= 1), finite values, radii > 0,
    radii in [1e-100, 1e100] m and coordinates within ±1e100 m (:data:`LENGTH_RANGE`), box_lo < box_hi,
    every grain centre inside the box, no pair of grains overlapping by more
    than half the smaller radius (lateral periodic images included), the region inside the box.
    Derived when absent (a :class:`PackingFileWarning` says what): the box (lateral: the grains'
    bounding box; floor at min(z - r); top at max(z + r)), ``periodic`` (none: the porosity is
    measured as beside lateral walls, right either way) and the central region (as :func:`pack`
    derives it, with smaller margins if the bed is shallow). A stored region reaching above the
    top of the grains is derived again.

    The porosity is always measured from the grains over the region (:func:`measure_porosity`);
    a stored value is kept only when it is the same measurement (within 1e-6), and a difference
    above 0.005 is warned about. The measured value is what a run reports."""
    name = str(path)
    say = log or (lambda msg: None)

    def warn(msg):
        msg = f"packing file '{name}': {msg}"
        say(msg)
        warnings.warn(msg, PackingFileWarning, stacklevel=4)

    z = _read_packing_arrays(path, name)
    pos = _numeric(name, "positions", z["positions"], "grain centres x, y, z in m")
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise SceneError(f"packing file '{name}': 'positions' must have shape (n, 3) (grain centres x, y, z in m), "
                         f"got shape {pos.shape}")
    n = pos.shape[0]
    rad = _numeric(name, "radii", z["radii"], "grain radii in m")
    if rad.shape != (n,):
        raise SceneError(f"packing file '{name}': 'radii' must have shape (n,) = ({n},), one radius per row of "
                         f"'positions', got shape {rad.shape}")
    if n < 1:
        raise SceneError(f"packing file '{name}' holds no grains ('positions' has 0 rows): a packing needs at "
                         f"least 1 grain")
    bad = ~np.all(np.isfinite(pos), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError(f"packing file '{name}': 'positions' must be finite: {int(bad.sum())} grain(s) with NaN "
                         f"or infinite coordinates (first: grain {i}, {pos[i].tolist()})")
    bad = ~np.isfinite(rad)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError(f"packing file '{name}': 'radii' must be finite: {int(bad.sum())} grain(s) with NaN or "
                         f"infinite radius (first: grain {i}, {rad[i]!r})")
    bad = rad <= 0
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError(f"packing file '{name}': 'radii' must be > 0 (m): {int(bad.sum())} grain(s) with a zero "
                         f"or negative radius (first: grain {i}, radius {float(rad[i]):.6g} m)")
    lo_len, hi_len = LENGTH_RANGE
    # (compared in float64: a float32 file's values against the float64 bounds without an overflowing cast)
    bad = (rad.astype(np.float64) < lo_len) | (rad.astype(np.float64) > hi_len)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError(f"packing file '{name}': 'radii' must lie in [{lo_len:g}, {hi_len:g}] m: {int(bad.sum())} "
                         f"grain(s) outside (first: grain {i}, radius {float(rad[i]):.6g} m)")
    bad = np.any(np.abs(pos.astype(np.float64)) > hi_len, axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError(f"packing file '{name}': 'positions' must lie within ±{hi_len:g} m: {int(bad.sum())} "
                         f"grain(s) beyond (first: grain {i}, {pos[i].tolist()})")
    x = pos.astype(np.float64)
    r = rad.astype(np.float64)
    derived = []

    # box
    if ("box_lo" in z) != ("box_hi" in z):
        has = "box_lo" if "box_lo" in z else "box_hi"
        raise SceneError(f"packing file '{name}': 'box_lo' and 'box_hi' go together, the file has only '{has}': "
                         f"store both, or neither (the box is then derived from the grains)")
    if "box_lo" in z:
        box_lo, box_hi = _vec3(name, "box_lo", z["box_lo"]), _vec3(name, "box_hi", z["box_hi"])
        if np.any(np.abs(np.concatenate([box_lo, box_hi])) > hi_len):
            raise SceneError(f"packing file '{name}': 'box_lo' and 'box_hi' must lie within ±{hi_len:g} m, got "
                             f"box_lo = {_fmt(box_lo)} m, box_hi = {_fmt(box_hi)} m")
    else:
        box_lo = np.array([np.min(x[:, 0] - r), np.min(x[:, 1] - r), np.min(x[:, 2] - r)])
        box_hi = np.array([np.max(x[:, 0] + r), np.max(x[:, 1] + r), np.max(x[:, 2] + r)])
        derived.append(f"box {_fmt(box_lo)}..{_fmt(box_hi)} m (the grains' extent; floor at min(z - r))")
    if np.any(box_lo >= box_hi) or not np.all(np.isfinite(box_hi - box_lo)):
        raise SceneError(f"packing file '{name}': the box needs box_lo < box_hi on every axis, got box_lo = "
                         f"{_fmt(box_lo)} m, box_hi = {_fmt(box_hi)} m")
    tol = 1e-6 * (box_hi - box_lo)  # float32 positions wrapped onto a periodic side
    out = np.any((x < box_lo - tol) | (x > box_hi + tol), axis=1)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise SceneError(
            f"packing file '{name}': {int(out.sum())} grain centre(s) outside the box [box_lo, box_hi] = "
            f"[{_fmt(box_lo)}, {_fmt(box_hi)}] m (first: grain {i} at {_fmt(x[i])} m); every centre must lie in "
            f"the box (a grain may stick out by at most its radius). To widen the box, store box_lo = "
            f"{_fmt(np.minimum(box_lo, x.min(0)))} and box_hi = {_fmt(np.maximum(box_hi, x.max(0)))}, or drop both "
            f"to have the box derived from the grains")

    # lateral boundaries
    if "periodic" in z:
        per = np.asarray(z["periodic"])
        if per.shape != (3,) or per.dtype.kind not in "biuf" or not np.all(np.isin(per, (0, 1))):
            raise SceneError(f"packing file '{name}': 'periodic' must be 3 booleans (x, y, z), got "
                             f"{per.tolist() if per.size <= 6 else per.shape}")
        periodic = tuple(bool(p) for p in per)
    else:
        periodic = (False, False, False)
        derived.append("periodic: none stored, porosity measured as beside lateral walls (right for both)")
    periodic_lat = periodic[0] and periodic[1]

    count, worst, complete = _massive_overlaps(x, r, box_lo, box_hi, periodic)
    if count:
        i, j, ov, ratio, dist = worst
        pairs = f"{count} pair of grains overlaps" if count == 1 else f"{count} pairs of grains overlap"
        if not complete:
            pairs = f"at least {count} pairs of grains overlap (the check stopped early)"
        raise SceneError(
            f"packing file '{name}': {pairs} by more than {MAX_OVERLAP_FRACTION * 100:.0f} % of the smaller radius"
            f" (worst: grains {i} and {j}, radii {r[i]:.4g} and {r[j]:.4g} m, centres {dist:.4g} m apart: "
            f"overlap {ov:.4g} m = {ratio * 100:.0f} % of the smaller radius); allowed: at most "
            f"{MAX_OVERLAP_FRACTION * 100:.0f} % (packed grains touch, they do not interpenetrate)")
    if not complete:
        warn("the overlap check stopped early (too many candidate pairs: very polydisperse grains?)")

    # region
    top = float(np.max(x[:, 2] + r))
    region = None
    if "region_lo" in z and "region_hi" in z:
        rlo, rhi = _vec3(name, "region_lo", z["region_lo"]), _vec3(name, "region_hi", z["region_hi"])
        if np.any(rlo >= rhi):
            raise SceneError(f"packing file '{name}': the porosity region needs region_lo < region_hi on every "
                             f"axis, got region_lo = {_fmt(rlo)} m, region_hi = {_fmt(rhi)} m")
        for key, v in (("region_lo", rlo), ("region_hi", rhi)):
            if np.any(v < box_lo - tol) or np.any(v > box_hi + tol):
                raise SceneError(f"packing file '{name}': '{key}' = {_fmt(v)} m must lie inside the box "
                                 f"[{_fmt(box_lo)}, {_fmt(box_hi)}] m")
        if rhi[2] > top:
            warn(f"the stored porosity region (z {rlo[2]:.6g}..{rhi[2]:.6g} m) reaches above the top of the grains "
                 f"(z = {top:.6g} m): region derived again from the grains")
        else:
            region = (rlo, rhi)
    elif "region_lo" in z or "region_hi" in z:
        warn("only one of 'region_lo' / 'region_hi' is stored: region derived from the grains")
    if region is None:
        d_max = 2.0 * float(np.max(r))
        for fm, tm, need in ((2.0, 2.0, 2.0 * d_max), (1.0, 1.5, 0.0)):
            rlo, rhi = _central_region(x, r, box_lo, box_hi, periodic_lat, d_max, fm, tm, 1.5)
            if rhi[2] - rlo[2] > need and np.all(rhi[:2] > rlo[:2]):
                break
        else:
            raise SceneError(
                f"packing file '{name}': the bed is too small for a central porosity region (margins 1 d_max above "
                f"the floor, 1.5 d_max below the surface{'' if periodic_lat else ', 1.5 d_max from the sides'}; "
                f"d_max = {d_max:.4g} m, bed {_fmt(box_lo)}..{_fmt(box_hi)} m): store 'region_lo' and 'region_hi' "
                f"in the file, or use a larger bed")
        derived.append(f"porosity region {_fmt(rlo)}..{_fmt(rhi)} m (floor margin {fm:g} d_max, top margin "
                       f"{tm:g} d_max{'' if periodic_lat else ', side margins 1.5 d_max'})")
        region = (rlo, rhi)
    rlo, rhi = region

    # porosity: measured from the grains
    slabs_stored = np.asarray(z["porosity_slabs"]) if "porosity_slabs" in z else np.zeros(0)
    slabs_ok = slabs_stored.ndim == 1 and 2 <= slabs_stored.size <= 64 and slabs_stored.dtype.kind == "f"
    n_slabs = slabs_stored.size if slabs_ok else 4
    # the porosity region spans the periodic cross-section: exact cap volumes; else quadrature at the sides
    whole = periodic_lat and bool(np.all(np.abs(rlo[:2] - box_lo[:2]) <= tol[:2])
                                  and np.all(np.abs(rhi[:2] - box_hi[:2]) <= tol[:2]))
    with np.errstate(over="ignore", invalid="ignore"):  # absurd (finite) extents: caught just below
        n_meas, err_meas, slabs_meas = measure_porosity(x, r, rlo, rhi, lateral_periodic=bool(whole), n_slabs=n_slabs)
    if not math.isfinite(n_meas) or n_meas >= 1.0 - 1e-9:
        raise SceneError(f"packing file '{name}': the porosity region {_fmt(rlo)}..{_fmt(rhi)} m holds no grains "
                         f"(measured porosity {n_meas:.4g})")
    if n_meas <= 0.0:
        raise SceneError(f"packing file '{name}': the grains fill more than the porosity region "
                         f"{_fmt(rlo)}..{_fmt(rhi)} m (measured porosity {n_meas:.4g}): they overlap too much")
    params = {}
    if "parameters" in z:
        try:
            params = json.loads(str(z["parameters"]))
            if not isinstance(params, dict):
                raise TypeError(type(params).__name__)
        except (ValueError, TypeError, RecursionError) as e:
            warn(f"'parameters' is not JSON text of an object ({type(e).__name__}): ignored")
            params = {}
    stored = _scalar(z["porosity"]) if "porosity" in z else None
    if stored is not None and abs(stored - n_meas) <= POROSITY_SAME_TOL:
        porosity = stored
        u = _scalar(z["porosity_uncertainty"]) if "porosity_uncertainty" in z else None
        err = u if u is not None and u >= 0.0 else err_meas
        slabs = slabs_stored if slabs_ok and np.all(np.isfinite(slabs_stored)) else slabs_meas
    else:
        porosity, err, slabs = n_meas, err_meas, slabs_meas
        if stored is not None:
            params["porosity_stored"] = stored
            if abs(stored - n_meas) > POROSITY_WARN_TOL:
                warn(f"stored porosity {stored:.4f} differs from what its grains give, {n_meas:.4f}, by "
                     f"{abs(stored - n_meas):.4f} (more than {POROSITY_WARN_TOL:g}) over the region "
                     f"{_fmt(rlo)}..{_fmt(rhi)} m: the run uses the measured {n_meas:.4f}")
        elif "porosity" in z:
            warn(f"stored 'porosity' is not a finite number: ignored; measured from the grains: {n_meas:.4f}")
        else:
            derived.append(f"porosity {n_meas:.4f} measured from the grains")
    if derived:
        params["derived"] = derived
        warn("derived what the file does not store: " + "; ".join(derived))
    return Packing(
        positions=pos, radii=rad, box_lo=box_lo, box_hi=box_hi, periodic=periodic, porosity=float(porosity),
        porosity_uncertainty=float(err), region_lo=rlo, region_hi=rhi, porosity_slabs=np.asarray(slabs, float),
        parameters=params,
    )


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
