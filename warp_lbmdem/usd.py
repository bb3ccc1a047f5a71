"""The USD stage of a run (:class:`UsdSceneWriter`): grains as ``UsdGeom.Points``, fluid velocity as
slices and arrows, written atomically.

Lengths and velocities come in SI (m, m/s); :class:`UsdSceneWriter` converts them to stage units with
``meters_per_unit``.  numpy + pxr (+ matplotlib for the colour maps); no warp.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .atomic import _as_numpy, _atomic_path

__all__ = ["UsdSceneWriter"]


def _speed_colors(speed: np.ndarray, vmax: float, cmap: str = "viridis", bad=(0.5, 0.5, 0.5)) -> np.ndarray:
    """RGB (…,3) float32 of a colormap over |u| / vmax; NaN (solid) -> ``bad``."""
    from matplotlib import colormaps

    s = np.asarray(speed, dtype=np.float64)
    t = np.clip(np.nan_to_num(s / vmax if vmax > 0 else np.zeros_like(s), nan=0.0), 0.0, 1.0)
    rgb = colormaps[cmap](t)[..., :3].astype(np.float32)
    rgb[~np.isfinite(s)] = bad
    return rgb


class UsdSceneWriter:
    """A USD stage of a run: grains as ``UsdGeom.Points``, fluid velocity as slices and arrows.

    Inputs are SI (m, m/s) and converted to stage units with ``meters_per_unit``.
    Time codes are the caller's (typically the output frame index, with
    ``time_codes_per_second`` frames per second of playback); the stage's start and
    end time codes are the smallest and largest written.

    Layout::

        /World                 Xform (default prim)
        /World/Grains          Points: points, widths (= 2r), velocities [, primvars:orientations]
        /World/Fluid/<name>    Mesh of a slice: primvars displayColor (uniform), speed, velocity
        /World/Fluid/<name>_arrows  BasisCurves (linear, 2 points per arrow)
        /World/Domain          BasisCurves: the box outline (optional)
        /World/PoreSurface     Mesh: the solid–pore voxel faces of an image sample (optional, static)

    Nothing is written until :meth:`save`, which exports to a temporary file and renames it.
    """

    def __init__(self, path, meters_per_unit: float = 1.0, up_axis: str = "Z", time_codes_per_second: float = 24.0):
        from pxr import Usd, UsdGeom

        if up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
        if not meters_per_unit > 0:
            raise ValueError(f"meters_per_unit must be > 0, got {meters_per_unit!r}")
        if not time_codes_per_second > 0:
            raise ValueError(f"time_codes_per_second must be > 0, got {time_codes_per_second!r}")
        self.path = Path(path)
        if self.path.suffix not in (".usd", ".usda", ".usdc"):
            raise ValueError(f"USD path must end in .usd, .usda or .usdc, got '{self.path}'")
        self.meters_per_unit = float(meters_per_unit)
        self.up_axis = up_axis
        self.time_codes_per_second = float(time_codes_per_second)
        self.stage = Usd.Stage.CreateInMemory()
        self._world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(self._world.GetPrim())
        UsdGeom.Scope.Define(self.stage, "/World/Fluid")
        self._grains = None
        self._slices: dict[str, dict] = {}
        self._times: set[float] = set()

    # -- helpers
    def _len(self, a) -> np.ndarray:
        return np.asarray(a, dtype=np.float64) / self.meters_per_unit

    def _tc(self, time_code):
        from pxr import Usd

        t = float(time_code)
        self._times.add(t)
        return Usd.TimeCode(t)

    @property
    def time_codes(self) -> list[float]:
        return sorted(self._times)

    # -- grains
    def add_grains_frame(self, time_code, positions, radii, velocities=None, orientations=None, colors=None):
        """One time sample of the grains.

        ``positions`` (N,3) m, ``radii`` (N,) m, ``velocities`` (N,3) m/s,
        ``orientations`` (N,4) quaternions as (x, y, z, w) (Warp's order),
        ``colors`` (N,3) RGB in [0,1] (default: a constant sand colour).
        """
        from pxr import Gf, Sdf, UsdGeom, Vt

        pos = self._len(_as_numpy(positions)).reshape(-1, 3)
        n = len(pos)
        rad = self._len(_as_numpy(radii)).reshape(-1)
        if rad.shape != (n,):
            raise ValueError(f"radii must have shape ({n},), got {rad.shape}")
        tc = self._tc(time_code)
        if self._grains is None:
            self._grains = UsdGeom.Points.Define(self.stage, "/World/Grains")
            self._grains.CreateWidthsAttr()
            self._grains.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
            if colors is None:
                self._grains.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
                    Vt.Vec3fArray([Gf.Vec3f(0.76, 0.62, 0.42)])
                )
        g = self._grains
        g.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pos.astype(np.float32)), tc)
        g.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy((2.0 * rad).astype(np.float32)), tc)
        if velocities is not None:
            vel = self._len(_as_numpy(velocities)).reshape(-1, 3)
            if len(vel) != n:
                raise ValueError(f"velocities must have shape ({n}, 3), got {vel.shape}")
            attr = g.GetVelocitiesAttr() or g.CreateVelocitiesAttr()
            attr.Set(Vt.Vec3fArray.FromNumpy(vel.astype(np.float32)), tc)
        if orientations is not None:
            q = np.asarray(_as_numpy(orientations), dtype=np.float32).reshape(-1, 4)
            if len(q) != n:
                raise ValueError(f"orientations must have shape ({n}, 4), got {q.shape}")
            pv = UsdGeom.PrimvarsAPI(g).CreatePrimvar("orientations", Sdf.ValueTypeNames.QuatfArray, UsdGeom.Tokens.vertex)
            pv.Set(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(q)), tc)
        if colors is not None:
            c = np.asarray(_as_numpy(colors), dtype=np.float32).reshape(-1, 3)
            g.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(c), tc)
        if n:
            r = float(rad.max())
            lo, hi = pos.min(axis=0) - r, pos.max(axis=0) + r
        else:
            lo = hi = np.zeros(3)
        g.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), tc)

    # -- fluid slices
    def add_velocity_slice(
        self,
        name: str,
        time_code,
        origin,
        axis_u,
        axis_v,
        values,
        cell_size: float,
        vmax: float | None = None,
        arrows: bool = True,
        arrows_per_side: int = 24,
        cmap: str = "viridis",
    ):
        """One time sample of a planar slice of the fluid velocity.

        ``values`` (nu, nv, 3) velocity vectors (m/s) of the cells of the slice, NaN in
        solid cells; cell (i, j) covers ``origin + [i, i+1]·cell_size·axis_u +
        [j, j+1]·cell_size·axis_v`` (``origin`` is the slice's corner, m). The Mesh gets a
        uniform ``displayColor`` (colormap of |u| over ``vmax``, default this frame's
        maximum; grey for solid), ``primvars:speed`` and ``primvars:velocity``; with
        ``arrows`` a BasisCurves prim gets one 2-point segment per ``stride`` cells,
        the longest ``0.9·stride`` cells long.
        """
        from pxr import Gf, Sdf, Tf, UsdGeom, Vt

        vals = np.asarray(_as_numpy(values), dtype=np.float64)
        if vals.ndim != 3 or vals.shape[2] != 3:
            raise ValueError(f"values must have shape (nu, nv, 3), got {vals.shape}")
        nu, nv = vals.shape[:2]
        u = np.asarray(axis_u, dtype=np.float64)
        v = np.asarray(axis_v, dtype=np.float64)
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        h = float(cell_size) / self.meters_per_unit
        o = self._len(origin)
        speed = np.linalg.norm(vals, axis=2)  # NaN where solid
        finite = np.isfinite(speed)
        if vmax is None:
            vmax = float(speed[finite].max()) if finite.any() else 0.0
        vmax = vmax if vmax > 0 else 1.0
        tc = self._tc(time_code)
        ident = Tf.MakeValidIdentifier(name)
        prim_path = f"/World/Fluid/{ident}"

        info = self._slices.get(ident)
        if info is None:
            mesh = UsdGeom.Mesh.Define(self.stage, prim_path)
            ii, jj = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
            pts = o + (ii[..., None] * h) * u + (jj[..., None] * h) * v
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.reshape(-1, 3).astype(np.float32)))
            fi, fj = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
            a = (fi * (nv + 1) + fj).reshape(-1)
            quads = np.stack([a, a + nv + 1, a + nv + 2, a + 1], axis=1)
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(nu * nv, 4, np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(quads.reshape(-1).astype(np.int32)))
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDoubleSidedAttr(True)
            flat = pts.reshape(-1, 3)
            mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, flat.min(0))), Gf.Vec3f(*map(float, flat.max(0)))]))
            info = {"shape": (nu, nv), "mesh": mesh, "curves": None}
            self._slices[ident] = info
            if arrows:
                stride = max(1, math.ceil(max(nu, nv) / max(1, arrows_per_side)))
                # an arrow every stride cells, at least one per row (a slice one cell thin: poiseuille)
                ci = np.arange(min(stride // 2, nu - 1), nu, stride)
                cj = np.arange(min(stride // 2, nv - 1), nv, stride)
                curves = UsdGeom.BasisCurves.Define(self.stage, prim_path + "_arrows")
                curves.CreateTypeAttr(UsdGeom.Tokens.linear)
                curves.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(ci) * len(cj), 2, np.int32)))
                curves.CreateWidthsAttr(Vt.FloatArray([0.15 * stride * h]))
                curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
                info.update(curves=curves, ci=ci, cj=cj, stride=stride)
        elif info["shape"] != (nu, nv):
            raise ValueError(f"slice '{name}' was {info['shape']} cells, got {(nu, nv)}")

        mesh = info["mesh"]
        colors = _speed_colors(speed, vmax, cmap).reshape(-1, 3)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform).Set(Vt.Vec3fArray.FromNumpy(colors), tc)
        pv = UsdGeom.PrimvarsAPI(mesh)
        pv.CreatePrimvar("speed", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.uniform).Set(
            Vt.FloatArray.FromNumpy(np.nan_to_num(speed, nan=0.0).reshape(-1).astype(np.float32)), tc
        )
        pv.CreatePrimvar("velocity", Sdf.ValueTypeNames.Vector3fArray, UsdGeom.Tokens.uniform).Set(
            Vt.Vec3fArray.FromNumpy(np.nan_to_num(vals, nan=0.0).reshape(-1, 3).astype(np.float32)), tc
        )

        curves = info["curves"]
        if curves is not None:
            ci, cj, stride = info["ci"], info["cj"], info["stride"]
            II, JJ = np.meshgrid(ci, cj, indexing="ij")
            base = o + ((II[..., None] + 0.5) * h) * u + ((JJ[..., None] + 0.5) * h) * v
            vec = np.nan_to_num(vals[II, JJ], nan=0.0) / self.meters_per_unit
            scale = 0.9 * stride * h / (vmax / self.meters_per_unit)
            tip = base + vec * scale
            pts = np.stack([base.reshape(-1, 3), tip.reshape(-1, 3)], axis=1).reshape(-1, 3)
            curves.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)), tc)
            col = _speed_colors(speed[II, JJ], vmax, cmap).reshape(-1, 3)
            curves.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform).Set(Vt.Vec3fArray.FromNumpy(col), tc)
            lo, hi = pts.min(0), pts.max(0)
            curves.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), tc)

    def add_voxel_surface(self, solid_zyx, origin, cell_size, name: str = "PoreSurface", max_faces: int = 4_000_000,
                          color=(0.55, 0.5, 0.45)) -> int:
        """The surface between solid and pore voxels of a lattice (``solid_zyx`` [z, y, x] bool, ``origin``
        the lower corner of cell (0, 0, 0) and ``cell_size`` its edge, m) as one Mesh of square faces, one a
        solid–pore voxel pair, not time-varying, double-sided. Faces on the lattice's outer faces are not
        drawn. Returns the face count; above ``max_faces`` nothing is written and the count is returned
        negated (the caller says so)."""
        from pxr import Gf, UsdGeom, Vt

        sol = np.asarray(solid_zyx, dtype=bool)
        nz, ny, nx = sol.shape
        quads = []
        # corners as integer lattice points (z, y, x); the face between cells k and k+1 along an axis lies
        # on the plane k+1 of that axis and spans the other two axes' unit square
        unit = {0: ((0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)),
                1: ((0, 0, 0), (0, 0, 1), (1, 0, 1), (1, 0, 0)),
                2: ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0))}
        count = 0
        for a in range(3):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[a], hi[a] = slice(0, -1), slice(1, None)
            cells = np.argwhere(sol[tuple(lo)] != sol[tuple(hi)])
            count += len(cells)
            if count > max_faces:
                return -count
            cells[:, a] += 1
            quads.append(cells[:, None, :] + np.asarray(unit[a])[None, :, :])
        if count == 0:
            return 0
        corners = np.concatenate(quads).reshape(-1, 3).astype(np.int64)
        key = (corners[:, 0] * (ny + 1) + corners[:, 1]) * (nx + 1) + corners[:, 2]
        uniq, index = np.unique(key, return_inverse=True)
        cz, rem = np.divmod(uniq, (ny + 1) * (nx + 1))
        cy, cx = np.divmod(rem, nx + 1)
        o = np.asarray(origin, dtype=np.float64)
        pts = self._len(np.stack([o[0] + cx * cell_size, o[1] + cy * cell_size, o[2] + cz * cell_size], axis=1))
        mesh = UsdGeom.Mesh.Define(self.stage, f"/World/{name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(count, 4, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(index.astype(np.int32)))
        mesh.CreateDoubleSidedAttr(True)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, color))]))
        lo_, hi_ = pts.min(0), pts.max(0)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo_)), Gf.Vec3f(*map(float, hi_))]))
        return count

    def add_domain_box(self, lo, hi, name: str = "Domain"):
        """The outline of the box ``lo``–``hi`` (m) as 12 line segments (not time-varying)."""
        from pxr import Gf, UsdGeom, Vt

        lo, hi = self._len(lo), self._len(hi)
        c = np.array([[lo[0] if (k & 1) == 0 else hi[0], lo[1] if (k & 2) == 0 else hi[1], lo[2] if (k & 4) == 0 else hi[2]] for k in range(8)])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        pts = np.array([c[e] for pair in edges for e in pair])
        curves = UsdGeom.BasisCurves.Define(self.stage, f"/World/{name}")
        curves.CreateTypeAttr(UsdGeom.Tokens.linear)
        curves.CreateCurveVertexCountsAttr(Vt.IntArray([2] * len(edges)))
        curves.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        curves.CreateWidthsAttr(Vt.FloatArray([float(np.max(hi - lo)) * 0.003]))
        curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        curves.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(0.8, 0.8, 0.8)]))
        curves.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))

    # -- save
    def save(self) -> Path:
        """Set the stage metadata and write the file atomically (temp file + rename)."""
        from pxr import UsdGeom

        st = self.stage
        UsdGeom.SetStageMetersPerUnit(st, self.meters_per_unit)
        UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.z if self.up_axis == "Z" else UsdGeom.Tokens.y)
        st.SetTimeCodesPerSecond(self.time_codes_per_second)
        st.SetFramesPerSecond(self.time_codes_per_second)
        times = self.time_codes or [0.0]
        st.SetStartTimeCode(times[0])
        st.SetEndTimeCode(times[-1])
        with _atomic_path(self.path) as tmp:
            if not st.GetRootLayer().Export(str(tmp)):
                raise OSError(f"cannot write USD file '{self.path}'")
        return self.path
