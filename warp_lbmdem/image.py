"""Segmented 3-D images as the solid of a permeability run (scene.kind = "image").

A segmented image (a micro-CT scan, a synthetic sample) is read from a file (``.npy``, ``.npz``,
headerless ``raw``, ``.tif`` if :mod:`tifffile` is installed) or taken as a numpy array, segmented
into solid and pore by ``image.solid_labels`` and held as an :class:`ImageSample`: a boolean solid
array in (z, y, x) order (``image.axis_order`` says how the file's axes map to x, y, z).

The lattice has one cell per voxel (Δx = ``image.voxel_size_m``). The fluid model drives the flow
along the lattice's z axis (pressure faces on z, as a packed bed), so a flow along x or y is run
on the image turned so that the flow axis becomes z (:meth:`ImageSample.oriented`, a cyclic
permutation of the axes: right-handed, velocity components map back with :func:`lattice_axes`).

Only the pore space that percolates along the flow axis carries flow: the pore voxels connected
(6-neighbour, lateral wrap-around when the lateral boundaries are periodic) to both the inlet and
the outlet face, found by a flood fill (numpy, no scipy). The other pore voxels (isolated pores
and dead-end clusters that reach one face only) are made solid on the lattice; an image without a
percolating path is refused with a :class:`~warp_lbmdem.errors.SceneError`.

This module is numpy only (no warp).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SceneError
from .files import check_npy_file, check_regular_file, npz_members

__all__ = ["ImageSample", "load_image", "oriented_shape", "planned_orientation", "image_from_array", "lattice_axes", "flood_fill", "percolating_pores",
           "read_image_array", "image_file_shape", "tifffile_available"]

# flow axis (0 x, 1 y, 2 z) -> the original axes that the lattice's x, y, z are (a cyclic permutation)
_LATTICE_AXES = {0: (1, 2, 0), 1: (2, 0, 1), 2: (0, 1, 2)}


def lattice_axes(flow_axis: int) -> tuple[int, int, int]:
    """The original axes (0 x, 1 y, 2 z) that the lattice's x, y and z axes are when the flow runs
    along ``flow_axis`` (which becomes the lattice's z): a cyclic permutation, so the turned sample
    keeps its handedness. A lattice velocity component c is the original component lattice_axes[c]."""
    return _LATTICE_AXES[int(flow_axis)]


def oriented_shape(shape_zyx, flow_axis: int) -> tuple[int, int, int]:
    """(nz', ny', nx') of an image of ``shape_zyx`` turned so that ``flow_axis`` is the lattice's z."""
    xyz = tuple(shape_zyx)[::-1]
    lat = [xyz[a] for a in lattice_axes(flow_axis)]
    return lat[2], lat[1], lat[0]


def planned_orientation(shape_zyx, scene, flow_axis=None) -> tuple[int, int, int]:
    """The image's lattice orientation a memory plan sizes: along domain.flow_axis (or ``flow_axis``), or,
    with image.tensor, the largest of the three runs' lattices (the buffers lie along the flow)."""
    if flow_axis is not None or not scene.image.tensor:
        return oriented_shape(shape_zyx, scene.domain.flow_axis_index if flow_axis is None else flow_axis)
    buf = 2 * scene.domain.buffer_cells if scene.flow.driver == "pressure" else 0
    shapes = [oriented_shape(shape_zyx, a) for a in range(3)]
    return max(shapes, key=lambda s: (s[0] + buf) * s[1] * s[2])


def tifffile_available() -> bool:
    try:
        import tifffile  # noqa: F401
    except ImportError:
        return False
    return True


def _to_zyx(arr: np.ndarray, axis_order: str) -> np.ndarray:
    """An array whose axes are named by ``axis_order`` (e.g. "xyz": arr[x, y, z]) as arr[z, y, x]."""
    return np.transpose(arr, [axis_order.index(c) for c in "zyx"])


def read_image_array(path, fmt="auto", shape=None, dtype="uint8", byte_order="little", npz_key=None, mmap=False):
    """The raw array of an image file, in the file's axis order (not segmented).

    fmt : "auto" (from the extension), "npy", "npz", "raw", "tiff". ``shape``/``dtype``/``byte_order``
    describe a raw file (C order: the last axis varies fastest). Errors are SceneErrors naming the file."""
    p = Path(path)
    fmt = resolve_format(p, fmt)
    if fmt == "tiff" and p.is_dir():
        return _read_tiff(p, path, shape_only=False)
    if not p.exists():
        raise SceneError(f"image.file: cannot read image file '{path}': no such file")
    check_regular_file(p, "image file")  # (a FIFO or a device: refused before it is opened)
    try:
        if fmt == "npy":
            if not _is_npz(p):
                check_npy_file(p, f"image.file '{path}'")  # the header's claim against the bytes, before allocating
            arr = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
            if not isinstance(arr, np.ndarray):
                arr.close()
                raise SceneError(f"image.file '{path}' is not a .npy array (an .npz archive?): set image.format")
            return arr
        if fmt == "npz":
            if not _is_npz(p):
                raise SceneError(f"image.file '{path}' is not an .npz archive (no zip header; a .npy array?): set "
                                 f"image.format")
            npz_key = _npz_image_key(p, path, npz_key)
            # the member's header against its inflated size, and its deflate ratio, before it is inflated
            npz_members(p, f"image.file '{path}'", names={npz_key})
            with np.load(p, allow_pickle=False) as z:
                return z[npz_key]
        if fmt == "raw":
            dt = raw_dtype(dtype, byte_order)
            if shape is None or len(shape) != 3:
                raise SceneError(f"image.shape must be the raw file's 3 axis lengths, got {shape!r}")
            need = int(np.prod(shape)) * dt.itemsize
            have = os.path.getsize(p)
            if have != need:
                raise SceneError(f"image.shape = {list(shape)} with image.dtype = {dtype!r} needs {need:,} bytes, "
                                 f"but the raw image.file '{path}' has {have:,}")
            if mmap:
                return np.memmap(p, dtype=dt, mode="r", shape=tuple(shape))
            return np.fromfile(p, dtype=dt).reshape(tuple(shape))
        if fmt == "tiff":
            return _read_tiff(p, path, shape_only=False)
    except SceneError:
        raise
    except (OSError, ValueError, EOFError, TypeError) as e:
        raise SceneError(f"image.file: cannot read image file '{path}' as {fmt}: {e}") from e
    raise SceneError(f"image.format must be one of 'npy', 'npz', 'raw', 'tiff', got {fmt!r}")


def _is_npz(p) -> bool:
    with open(p, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def _npz_image_key(p, path, npz_key):
    """The image's member of an .npz archive: image.npz_key, else its only array."""
    import zipfile

    try:
        with zipfile.ZipFile(p) as zf:
            keys = [n[:-4] if n.endswith(".npy") else n for n in zf.namelist()]
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise SceneError(f"image.file '{path}' is not a readable .npz archive ({type(e).__name__}: {e})") from None
    if npz_key is None:
        if len(keys) != 1:
            raise SceneError(f"image.file '{path}' holds the arrays {keys}: name the image's one with image.npz_key")
        return keys[0]
    if npz_key not in keys:
        raise SceneError(f"image.npz_key = {npz_key!r} is not in image.file '{path}' (arrays: {keys})")
    return npz_key


def image_file_header(params):
    """(shape, dtype) of the array an image file holds, in the file's axis order, read from its header
    only (npy, npz: the member's header; raw: image.shape and image.dtype; tiff: the pages' shape, dtype
    None); nothing is allocated."""
    p = Path(params.file)
    fmt = resolve_format(p, params.format)
    if fmt == "tiff":
        return tuple(_read_tiff(p, params.file, shape_only=True)), None
    if not p.exists():
        raise SceneError(f"image.file: cannot read image file '{params.file}': no such file")
    check_regular_file(p, "image file")
    where = f"image.file '{params.file}'"
    if fmt == "npy":
        if _is_npz(p):
            raise SceneError(f"image.file '{params.file}' is not a .npy array (an .npz archive?): set image.format")
        return check_npy_file(p, where)
    if fmt == "npz":
        if not _is_npz(p):
            raise SceneError(f"image.file '{params.file}' is not an .npz archive (no zip header; a .npy array?): set "
                             f"image.format")
        key = _npz_image_key(p, params.file, params.npz_key)
        return npz_members(p, where, names={key})[key]
    if fmt == "raw":
        return tuple(read_image_array(params.file, "raw", params.shape, params.dtype, params.byte_order,
                                      mmap=True).shape), raw_dtype(params.dtype, params.byte_order)
    raise SceneError(f"image.format must be one of 'npy', 'npz', 'raw', 'tiff', got {fmt!r}")


_EXT = {".npy": "npy", ".npz": "npz", ".raw": "raw", ".bin": "raw", ".tif": "tiff", ".tiff": "tiff"}


def tiff_slices(folder) -> list[Path]:
    """The .tif/.tiff files of a folder of z slices, in natural order (slice_2 before slice_10)."""
    files = [f for f in Path(folder).iterdir() if f.is_file() and f.suffix.lower() in (".tif", ".tiff")]
    return sorted(files, key=lambda f: [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", f.name)])


def _read_tiff(p: Path, where, shape_only=False):
    """A TIFF image: one multi-page file (pages = the first axis) or a folder of 2-D slices (one file a
    slice, natural order). ``shape_only``: the array's shape, without reading the voxels."""
    if not tifffile_available():
        raise SceneError(f"image.file '{where}' is a TIFF image: reading it needs the tifffile package "
                         f"(pip install tifffile, or the [tiff] extra), or save it as .npy")
    try:
        return _read_tiff_files(p, where, shape_only)
    except SceneError:
        raise
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001  (tifffile.TiffFileError, OSError, ValueError, KeyError, ...)
        raise SceneError(f"image.file '{where}': cannot read it as TIFF ({type(e).__name__}: {e})") from None


def _read_tiff_files(p: Path, where, shape_only):
    import tifffile

    if p.is_dir():
        files = tiff_slices(p)
        if not files:
            raise SceneError(f"image.file '{where}' is a folder without .tif/.tiff slices")
        shapes = {}
        for f in (files if not shape_only else files[:1] + files[-1:]):
            check_regular_file(f, "TIFF slice")
            try:
                with tifffile.TiffFile(f) as t:
                    shapes[f] = tuple(t.series[0].shape)
            except Exception as e:  # noqa: BLE001  (tifffile.TiffFileError: not a TIFF file)
                raise SceneError(f"image.file '{where}': slice '{f.name}' is not a readable TIFF image "
                                 f"({type(e).__name__}: {e})") from None
        first = shapes[files[0]]
        for f, sh in shapes.items():
            if len(sh) != 2 or sh != first:
                raise SceneError(f"image.file '{where}': slice '{f.name}' has shape {sh}, the first slice "
                                 f"'{files[0].name}' {first}: a folder of TIFF slices needs 2-D slices of one shape")
        if shape_only:
            return (len(files),) + first
        return np.stack([np.asarray(tifffile.imread(f)) for f in files])
    check_regular_file(p, "image file")
    with tifffile.TiffFile(p) as t:
        if shape_only:
            return tuple(t.series[0].shape)
        return np.asarray(t.series[0].asarray())


def resolve_format(path, fmt="auto") -> str:
    if fmt != "auto":
        return fmt
    if Path(path).is_dir():
        return "tiff"  # a folder of slices
    ext = Path(path).suffix.lower()
    if ext not in _EXT:
        raise SceneError(f"image.format: cannot tell the format of image.file '{path}' from its extension "
                         f"({ext or 'none'}): set image.format to 'npy', 'npz', 'raw' or 'tiff'")
    return _EXT[ext]


def raw_dtype(dtype, byte_order):
    dt = np.dtype(dtype)
    return dt.newbyteorder("<" if byte_order == "little" else ">") if dt.itemsize > 1 else dt


def image_file_shape(params) -> tuple[int, int, int]:
    """(nz, ny, nx) of the image a scene's [image] section names, reading as little as possible (the
    memory plan sizes the lattice from it before anything is built)."""
    shape, _ = image_file_header(params)
    if len(shape) != 3:
        raise SceneError(f"image.file '{params.file}' holds an array of shape {tuple(shape)}: a segmented 3-D image "
                         f"(3 axes) is needed (a multi-page TIFF or a folder of 2-D slices)")
    if min(shape) < 1:
        raise SceneError(f"image.file '{params.file}' holds an empty array of shape {tuple(shape)}")
    order = params.axis_order
    return tuple(int(shape[order.index(c)]) for c in "zyx")


def _check_3d(arr, where):
    if arr.ndim != 3:
        raise SceneError(f"image.file '{where}' holds an array of shape {tuple(arr.shape)}: a segmented 3-D image "
                         f"(3 axes) is needed")
    if min(arr.shape) < 1:
        raise SceneError(f"image.file '{where}' holds an empty array of shape {tuple(arr.shape)}")


@dataclass
class ImageSample:
    """A segmented image: ``solid`` bool (nz, ny, nx) (original frame), voxels of ``voxel_size_m``."""

    solid: np.ndarray
    voxel_size_m: float
    source: str = "<array>"
    solid_labels: tuple = (1,)
    info: dict = field(default_factory=dict)
    # a grey-level image: each voxel's solid fraction (float32, zyx); ``solid`` is then ε = 1
    fraction: np.ndarray | None = None

    def __post_init__(self):
        if self.fraction is not None:
            from .coupling import FULLY_COVERED  # (ε above which a fixed cell is a bounce-back node)

            self.fraction = np.ascontiguousarray(np.clip(np.asarray(self.fraction, dtype=np.float32), 0.0, 1.0))
            self.solid = self.fraction >= FULLY_COVERED
        self.solid = np.ascontiguousarray(np.asarray(self.solid, dtype=bool))
        _check_3d(self.solid, self.source)
        if not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise SceneError(f"image.voxel_size_m must be > 0, got {self.voxel_size_m!r}")
        if self.solid.all():
            raise SceneError(f"image '{self.source}' has no pore voxel (every voxel has a label in "
                             f"image.solid_labels = {list(self.solid_labels)}): nothing can flow")

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        nz, ny, nx = self.solid.shape
        return nx, ny, nz

    @property
    def porosity(self) -> float:
        """Pore voxels / all voxels (a grey image: 1 − the mean solid fraction)."""
        if self.fraction is not None:
            return 1.0 - float(np.mean(self.fraction, dtype=np.float64))
        return 1.0 - float(np.count_nonzero(self.solid)) / self.solid.size

    def oriented(self, flow_axis: int, field=None) -> np.ndarray:
        """The solid (or ``field``, e.g. the grey image's fraction), (nz', ny', nx'), turned so that
        ``flow_axis`` is the lattice's z (lattice_axes)."""
        xyz = np.transpose(self.solid if field is None else field, (2, 1, 0))
        lat = np.transpose(xyz, lattice_axes(flow_axis))
        return np.ascontiguousarray(np.transpose(lat, (2, 1, 0)))

    def equivalent_diameter_m(self) -> float:
        """6 V_s / S: the grain diameter of spheres with the sample's solid volume and surface; the surface
        is the voxel faces between solid and pore times 2/3 (the mean area of a surface's projection
        onto the faces of a voxel grid, Cauchy–Crofton). nan without solid."""
        s = self.solid if self.fraction is None else self.fraction >= 0.5
        faces = 0
        for a in range(3):
            faces += int(np.count_nonzero(np.diff(s.astype(np.int8), axis=a)))
        vs = float(np.count_nonzero(s))
        if faces == 0 or vs == 0:
            return float("nan")
        return 6.0 * vs / (faces * 2.0 / 3.0) * self.voxel_size_m


def coarsen_solid(solid, voxels_per_cell, fraction=False):
    """Blocks of n × n × n voxels as one cell, solid where at least half of the block is solid (with
    ``fraction``: ``solid`` is a solid fraction, averaged over the block); the sample cropped to a
    multiple of n on every axis (from its far ends).  Returns (solid or fraction, cropped voxels per
    axis of the array)."""
    n = int(voxels_per_cell)
    if n == 1:
        return solid, [0, 0, 0]
    shape = solid.shape
    keep = [s - s % n for s in shape]
    if min(keep) < n:
        raise SceneError(f"image.voxels_per_cell = {n} is more than the image's shortest axis "
                         f"({min(shape)} voxels): nothing is left to coarsen")
    blk = solid[:keep[0], :keep[1], :keep[2]].reshape(keep[0] // n, n, keep[1] // n, n, keep[2] // n, n)
    frac = blk.mean(axis=(1, 3, 5), dtype=np.float64)
    crop = [s - k for s, k in zip(shape, keep)]
    return (frac.astype(np.float32) if fraction else frac >= 0.5), crop


def refine_solid(solid, cells_per_voxel):
    """Each voxel as n × n × n cells (the same staircase geometry on a finer lattice)."""
    n = int(cells_per_voxel)
    if n == 1:
        return solid
    return np.repeat(np.repeat(np.repeat(solid, n, axis=0), n, axis=1), n, axis=2)


def _check_numeric(arr, source):
    """The voxels must be finite numbers (or booleans): a string or object image, or one NaN or infinite
    voxel, is refused naming the image."""
    kind = arr.dtype.kind
    if kind not in "biuf":
        what = {"U": "text", "S": "bytes", "O": "Python objects", "c": "complex numbers", "V": "records",
                "M": "dates", "m": "time spans"}.get(kind, str(arr.dtype))
        raise SceneError(f"image '{source}' holds {what} (dtype {arr.dtype}), not numbers: a segmented image "
                         f"holds integer labels (or booleans), a grey-level one numbers")
    if kind == "f":
        bad = ~np.isfinite(arr)
        n = int(np.count_nonzero(bad))
        if n:
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise SceneError(f"image '{source}' holds {n:,} voxel{'s' if n > 1 else ''} that {'are' if n > 1 else 'is'}"
                             f" not a finite number (NaN or infinite; the first at index {list(where)}): every "
                             f"voxel needs a value")


def image_from_array(arr, voxel_size_m, solid_labels=(1,), axis_order="zyx", source="<array>") -> ImageSample:
    """A segmented ImageSample from a numpy array: voxels whose value is in ``solid_labels`` are solid
    (a bool array: True solid), axes named by ``axis_order`` ("zyx": arr[z, y, x])."""
    arr = np.asarray(arr)
    _check_3d(arr, source)
    _check_numeric(arr, source)
    if arr.dtype.kind == "f" and not np.array_equal(arr, np.floor(arr)):
        lo, hi = float(np.min(arr)), float(np.max(arr))
        raise SceneError(f"image '{source}' holds floating-point values that are not whole labels (from {lo:.6g} to "
                         f"{hi:.6g}): image.solid_labels names whole values; a grey-level image needs image.grey = "
                         f"true with image.grey_range = [pore, solid] (e.g. [{lo:.6g}, {hi:.6g}]), or segment it "
                         f"into labels")
    if arr.dtype == bool:
        solid = arr if 1 in solid_labels else ~arr
    else:
        solid = np.isin(arr, np.asarray(solid_labels))
    if not solid.any():
        vals = np.unique(arr)
        shown = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in vals[:8].tolist()) + \
            (f", … ({vals.size} values)" if vals.size > 8 else "")
        hint = (f"set image.solid_labels = [{vals[-1].item():g}] if the higher value is the solid (the usual 0/"
                f"{vals[-1].item():g} segmentation)" if vals.size == 2 else
                "an image without solid is an empty box" if vals.size == 1 else
                "set image.solid_labels to the solid phase's values")
        raise SceneError(f"image '{source}' has no solid voxel: none of its values ({shown}) is in "
                         f"image.solid_labels = {list(solid_labels)}; {hint}")
    return ImageSample(_to_zyx(solid, axis_order), float(voxel_size_m), source=source,
                       solid_labels=tuple(solid_labels), info={"file_shape": list(arr.shape)})


def image_grey_from_array(arr, voxel_size_m, grey_range, axis_order="zyx", source="<array>") -> ImageSample:
    """A grey-level (partial-volume) ImageSample: ε = (value − pore) / (solid − pore), clipped to 0..1,
    with grey_range = (pore, solid)."""
    arr = np.asarray(arr)
    _check_3d(arr, source)
    _check_numeric(arr, source)
    pore, solid = (float(g) for g in grey_range)
    frac = (arr.astype(np.float64) - pore) / (solid - pore)
    frac = np.clip(frac, 0.0, 1.0).astype(np.float32)
    if not frac.any():
        raise SceneError(f"image '{source}' has no solid: every voxel's grey value is at or beyond the pore value "
                         f"image.grey_range[0] = {pore:g} (values {float(np.min(arr)):g} to {float(np.max(arr)):g}, "
                         f"image.grey_range = [{pore:g}, {solid:g}]): an image without solid is an empty box")
    return ImageSample(np.zeros(frac.shape, dtype=bool), float(voxel_size_m), source=source, solid_labels=(),
                       info={"file_shape": list(arr.shape), "grey_range": [pore, solid]},
                       fraction=_to_zyx(frac, axis_order))


def load_image(params) -> ImageSample:
    """The ImageSample a scene's [image] section names (``scene.image``)."""
    if params.file is None:
        raise SceneError("image.file is required when scene.kind = 'image' (from Python, pass the array as "
                         "Simulation(scene, image=array))")
    if params.voxel_size_m is None:
        raise SceneError("image.voxel_size_m is required when scene.kind = 'image' (the voxel edge, m)")
    arr = read_image_array(params.file, params.format, params.shape, params.dtype, params.byte_order,
                           params.npz_key)
    return image_from_params(arr, params, source=str(params.file))


def image_from_params(arr, params, source="<array>") -> ImageSample:
    """An ImageSample of ``arr`` read as a scene's [image] section says: grey levels (image.grey,
    image.grey_range) or labels (image.solid_labels), axes in image.axis_order."""
    if params.voxel_size_m is None:
        raise SceneError("image.voxel_size_m is required when scene.kind = 'image'")
    if params.grey:
        return image_grey_from_array(arr, params.voxel_size_m, params.grey_range, params.axis_order, source=source)
    return image_from_array(arr, params.voxel_size_m, params.solid_labels, params.axis_order, source=source)


def _grow(reach, pore, periodic_lateral):
    """One 6-neighbour dilation of ``reach`` inside ``pore`` (axis 0 is the flow axis, never wrapped)."""
    g = reach.copy()
    g[1:] |= reach[:-1]
    g[:-1] |= reach[1:]
    for a in (1, 2):
        if periodic_lateral:
            g |= np.roll(reach, 1, axis=a)
            g |= np.roll(reach, -1, axis=a)
        else:
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[a], hi[a] = slice(1, None), slice(None, -1)
            g[tuple(lo)] |= reach[tuple(hi)]
            g[tuple(hi)] |= reach[tuple(lo)]
    g &= pore
    return g


def flood_fill(pore, seed, periodic_lateral=False, device=None):
    """The voxels of ``pore`` 6-connected to ``seed`` (bool arrays (nz, ny, nx); axis 0 not periodic,
    axes 1 and 2 wrap around when ``periodic_lateral``).  ``device`` (a Warp device): in-place sweeps
    on it (kernels/flood.py); None: iterative dilation, numpy only (the reference)."""
    if device is not None:
        return _flood_fill_device(pore, seed, periodic_lateral, device)
    pore = np.asarray(pore, dtype=bool)
    reach = np.asarray(seed, dtype=bool) & pore
    count = int(np.count_nonzero(reach))
    while True:
        for _ in range(4):  # a few dilations between the (costlier) counts
            reach = _grow(reach, pore, periodic_lateral)
        new = int(np.count_nonzero(reach))
        if new == count:
            return reach
        count = new


def _flood_fill_device(pore, seed, periodic_lateral, device):
    import warp as wp

    from .kernels.flood import flood_sweep

    pore = np.ascontiguousarray(np.asarray(pore, dtype=bool))
    nz, ny, nx = pore.shape
    d = wp.get_device(device)
    p = wp.array(pore.reshape(-1).astype(np.uint8), dtype=wp.uint8, device=d)
    reach = wp.array((np.asarray(seed, dtype=bool) & pore).reshape(-1).astype(np.uint8), dtype=wp.uint8, device=d)
    changed = wp.zeros(1, dtype=wp.int32, device=d)
    reverse = 0
    while True:
        changed.zero_()
        wp.launch(flood_sweep, dim=pore.size, inputs=[p, reach, nx, ny, nz, int(bool(periodic_lateral)), reverse],
                  outputs=[changed], device=d)
        reverse ^= 1
        if int(changed.numpy()[0]) == 0:
            return reach.numpy().reshape(nz, ny, nx).astype(bool)


def face_mismatch(solid_zyx):
    """(across, inside): the fraction of voxels whose solid/pore state differs between the last and the
    first layer along z (across a periodic boundary), and the mean of that fraction between neighbouring
    layers inside. A sample periodic along z has across ≈ inside; a cut from a larger one has its faces
    as unrelated as two distant layers (measured 0.34–0.51 against 0.06–0.13 inside)."""
    s = np.asarray(solid_zyx, dtype=bool)
    if s.shape[0] < 2:
        return 0.0, 0.0
    inside = float(np.mean(s[1:] != s[:-1]))
    return float(np.mean(s[-1] != s[0])), inside


def periodic_percolating_pores(solid_zyx, periodic_lateral=False, where="image", device=None):
    """(connected, connected_porosity) of a sample periodic along z (a body-force drive): the pore voxels
    of the clusters that cross two periods, found with :func:`percolating_pores` on the sample stacked
    twice along z (a voxel belongs when either of its two copies does). SceneError if none crosses.
    Not exact: a dead-end cluster that winds round the periodic boundary twice or more without closing a
    path through it passes (a contrived tree; the run then gives k ≈ 0); an exact test would carry each
    voxel's lift (its number of windings) through the flood fill."""
    solid = np.asarray(solid_zyx, dtype=bool)
    n = solid.shape[0]
    try:
        both, _ = percolating_pores(np.concatenate([solid, solid]), periodic_lateral, where, device)
    except SceneError as e:
        raise SceneError(str(e).replace("no pore path joins the inlet face to the outlet face",
                                        "no pore path crosses the periodic sample (stacked twice along the flow)")
                         ) from None
    connected = both[:n] | both[n:]
    return connected, float(np.count_nonzero(connected)) / connected.size


def percolating_pores(solid_zyx, periodic_lateral=False, where="image", device=None):
    """(connected, connected_porosity): the pore voxels connected to both the inlet (z = 0) and the
    outlet (last z) face of a solid (nz, ny, nx) whose flow runs along z. SceneError if none is.
    ``device``: the flood fill's Warp device (None: numpy)."""
    pore = ~np.asarray(solid_zyx, dtype=bool)
    seed_in = np.zeros_like(pore)
    seed_in[0] = True
    from_in = flood_fill(pore, seed_in, periodic_lateral, device)
    if not from_in[-1].any():
        reached = int(np.max(np.nonzero(from_in.any(axis=(1, 2)))[0])) + 1 if from_in.any() else 0
        raise SceneError(f"{where} does not percolate along the flow axis: no pore path joins the inlet face to the "
                         f"outlet face (the pore space connected to the inlet reaches {reached} of "
                         f"{pore.shape[0]} voxel layers); k would be 0: choose another domain.flow_axis, another "
                         f"image.solid_labels or another sample")
    seed_out = np.zeros_like(pore)
    seed_out[-1] = True
    connected = from_in & flood_fill(from_in, seed_out, periodic_lateral, device)
    return connected, float(np.count_nonzero(connected)) / pore.size
