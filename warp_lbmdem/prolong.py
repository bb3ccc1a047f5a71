"""Prolongation of LBM fields between resolutions: :func:`prolong_field` interpolates a steady
lattice field (ρ, u, …) from a coarse lattice to a finer one, to start a finer level from a coarser
level's solution.

Array layout as in :mod:`warp_lbmdem.lbm`: fields are (nz, ny, nx) or (nz, ny, nx, 3); ``origin``,
``dx``, ``shape`` and ``periodic`` are given in (x, y, z) order; cell (i, j, k) has its centre at
origin + ((i, j, k) + 0.5) dx (``origin`` is the lattice corner, as in
:class:`warp_lbmdem.coupling.PsmLattice`).

Pure numpy: no Warp.
"""

from __future__ import annotations

import numpy as np

__all__ = ["prolong_field"]


def _as3(v, name):
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {v}")
    return a


def _axis_stencil(n_c, o_c, d_c, n_f, o_f, d_f, periodic):
    """Linear-interpolation stencil along one axis: indices i0, i1 (length n_f) and weight w
    of i1.  Fine centre x = o_f + (j + 0.5) d_f; coarse continuous index t = (x − o_c)/d_c − 0.5."""
    t = (o_f + (np.arange(n_f) + 0.5) * d_f - o_c) / d_c - 0.5
    if periodic:
        i0 = np.floor(t)
        w = t - i0
        i0 = i0.astype(np.int64) % n_c
        i1 = (i0 + 1) % n_c
    else:
        t = np.clip(t, 0.0, n_c - 1.0)
        i0 = np.minimum(np.floor(t).astype(np.int64), max(n_c - 2, 0))
        w = t - i0
        i1 = np.minimum(i0 + 1, n_c - 1)
        w = np.where(i1 == i0, 0.0, w)
    return i0, i1, w


def _interp_separable(arr, stencils, dtype):
    """Trilinear interpolation of arr (nz, ny, nx, ...) with per-axis stencils, axis by axis."""
    out = arr
    for axis, (i0, i1, w) in zip((2, 1, 0), stencils):  # x, y, z
        shape = [1] * out.ndim
        shape[axis] = w.size
        ww = w.astype(dtype).reshape(shape)
        a0 = np.take(out, i0, axis=axis)
        a1 = np.take(out, i1, axis=axis)
        a1 -= a0
        a1 *= ww
        a0 += a1
        out = a0
    return out


def _extend_into_solid(values, filled, passes, periodic):
    """Fill unfilled cells with the mean of their filled face neighbours, ``passes`` times.

    values (nz, ny, nx[, c]), filled bool (nz, ny, nx).  Non-periodic axes do not wrap.
    Returns (values, filled) copies; an approximation of "the nearest fluid value" within
    ``passes`` cells (cells further from any fluid stay unfilled)."""
    v = np.array(values, copy=True)
    ok = filled.copy()
    extra = v.ndim - 3
    for _ in range(passes):
        if ok.all():
            break
        acc = np.zeros_like(v)
        cnt = np.zeros(ok.shape, dtype=np.int32)
        for axis, per in zip((2, 1, 0), periodic):  # x, y, z
            n = ok.shape[axis]
            for shift in (1, -1):
                if n == 1 and not per:
                    continue
                vs = np.roll(v, shift, axis=axis)
                os_ = np.roll(ok, shift, axis=axis)
                if not per:  # drop the wrapped-around slab
                    sl = [slice(None)] * 3
                    sl[axis] = 0 if shift == 1 else n - 1
                    os_[tuple(sl)] = False
                m = os_[(...,) + (None,) * extra] if extra else os_
                acc += np.where(m, vs, 0)
                cnt += os_
        new = (~ok) & (cnt > 0)
        if not new.any():
            break
        c = cnt[(...,) + (None,) * extra] if extra else cnt
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = acc / np.maximum(c, 1)
        nm = new[(...,) + (None,) * extra] if extra else new
        v = np.where(nm, mean, v)
        ok |= new
    return v, ok


def prolong_field(values, origin_coarse, dx_coarse, shape_fine, origin_fine, dx_fine,
                  periodic=(True, True, False), weight=None, min_weight=1e-6, fill_passes=3):
    """Trilinear prolongation of a cell-centred lattice field to a finer (or any) lattice.

    Parameters
    ----------
    values : ndarray (nz, ny, nx) or (nz, ny, nx, C) (e.g. C = 3 for u), sampled at the
        coarse cell centres origin_coarse + ((i, j, k) + 0.5) dx_coarse.
    origin_coarse, origin_fine : lattice corners, (x, y, z), same length unit as dx.
    dx_coarse, dx_fine : cell sizes (scalar, or (dx, dy, dz)).
    shape_fine : **(nx, ny, nz)** of the fine lattice — the order of
        :attr:`warp_lbmdem.lbm.FluidModel.shape`; the result is (nz, ny, nx[, C]).
    periodic : per axis (x, y, z).  A periodic axis wraps with period n_coarse · dx_coarse;
        a non-periodic one clamps to the edge values (constant extrapolation beyond the
        first/last coarse centre).
    weight : optional (nz, ny, nx) fluid fraction of the coarse lattice (1 fluid, 0 solid,
        fractions for partially solid cells).  Then values·weight and weight are
        interpolated separately and divided where the interpolated weight > ``min_weight``,
        so the u = 0, ρ = 1 stored in solid cells does not pull the fluid values near grain
        surfaces.  Fine cells whose eight coarse neighbours are all solid take the
        "nearest fluid value": the fluid values are first extended into the solid by
        ``fill_passes`` passes of face-neighbour averaging, then interpolated the same way;
        cells further than that from any fluid get 0.
    min_weight : threshold on the interpolated weight.
    fill_passes : reach (in coarse cells) of the nearest-fluid fallback.

    Returns
    -------
    ndarray (nz_f, ny_f, nx_f[, C]), float32 for float32 input, else float64.

    Fully vectorised (per-axis gathers; no loop over cells): memory a few times the output.
    Linear fields are reproduced exactly between the first and last coarse centres.
    """
    v = np.asarray(values)
    if v.ndim not in (3, 4):
        raise ValueError(f"values must be (nz, ny, nx) or (nz, ny, nx, C), got shape {v.shape}")
    dtype = np.float32 if v.dtype == np.float32 else np.float64
    v = v.astype(dtype, copy=False)
    nz, ny, nx = v.shape[:3]
    nfx, nfy, nfz = (int(s) for s in shape_fine)
    if min(nfx, nfy, nfz) < 1:
        raise ValueError(f"shape_fine must be three positive cell counts (nx, ny, nz), got {shape_fine}")
    oc, of = _as3(origin_coarse, "origin_coarse"), _as3(origin_fine, "origin_fine")
    dc, df = _as3(dx_coarse, "dx_coarse"), _as3(dx_fine, "dx_fine")
    if np.any(dc <= 0) or np.any(df <= 0):
        raise ValueError("dx_coarse and dx_fine must be positive")
    per = tuple(bool(b) for b in periodic)
    if len(per) != 3:
        raise ValueError(f"periodic must have three entries (x, y, z), got {periodic}")
    stencils = [_axis_stencil(nc, oc[a], dc[a], nf, of[a], df[a], per[a])
                for a, (nc, nf) in enumerate(((nx, nfx), (ny, nfy), (nz, nfz)))]

    if weight is None:
        return _interp_separable(v, stencils, dtype)

    wgt = np.asarray(weight, dtype=dtype)
    if wgt.shape != (nz, ny, nx):
        raise ValueError(f"weight must have shape (nz, ny, nx) = {(nz, ny, nx)}, got {wgt.shape}")
    wgt = np.clip(wgt, 0.0, 1.0)
    wv = wgt[..., None] if v.ndim == 4 else wgt
    num = _interp_separable(v * wv, stencils, dtype)
    den = _interp_separable(wgt, stencils, dtype)
    good = den > min_weight
    dd = den[..., None] if v.ndim == 4 else den
    # where the weight vanishes, divide by 1 (those cells are replaced below)
    out = num / np.where(dd > min_weight, dd, 1.0).astype(dtype)
    bad = ~good
    if bad.any():
        gm = good[..., None] if v.ndim == 4 else good
        out = np.where(gm, out, 0).astype(dtype)
        if fill_passes > 0:
            ve, ok = _extend_into_solid(v * (wv > 0), wgt > 0, fill_passes, per)
            # gather-based trilinear interpolation only at the bad fine cells
            kz, jy, ix = np.nonzero(bad)
            (x0, x1, wx), (y0, y1, wy), (z0, z1, wz) = stencils
            okf = ok.astype(dtype)
            vo = ve * (okf[..., None] if v.ndim == 4 else okf)
            n2 = 0
            d2 = 0
            for zi, fz in ((z0[kz], 1 - wz[kz]), (z1[kz], wz[kz])):
                for yi, fy in ((y0[jy], 1 - wy[jy]), (y1[jy], wy[jy])):
                    for xi, fx in ((x0[ix], 1 - wx[ix]), (x1[ix], wx[ix])):
                        c = (fz * fy * fx).astype(dtype)
                        d2 = d2 + c * okf[zi, yi, xi]
                        n2 = n2 + (c[:, None] if v.ndim == 4 else c) * vo[zi, yi, xi]
            d2c = d2[:, None] if v.ndim == 4 else d2
            fill = np.where(d2c > min_weight, n2 / np.where(d2c > min_weight, d2c, 1.0), 0)
            out[kz, jy, ix] = fill.astype(dtype)
    return out
