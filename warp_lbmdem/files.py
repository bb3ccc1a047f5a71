"""Input files before they are read: regular files of bounded size, array headers against the bytes
a file holds, archives measured before they are inflated, and run-folder names.

A path named by a scene or the command line (a scene file, a packing file, an image) must be a
regular file (a FIFO would block the read forever, /dev/zero or /dev/urandom would be read until
memory runs out) no larger than the bound of its kind.  A ``.npy`` header (alone, or a member of an
``.npz`` archive) must not claim more voxels than its bytes hold, and an archive's members are
measured from the zip directory before any of them is inflated.  Every refusal is a
:class:`~warp_lbmdem.errors.SceneError` (exit 2) naming the file.

numpy only (no warp).
"""

from __future__ import annotations

import math
import os
import re
import stat
import zipfile
from pathlib import Path

import numpy as np

from .errors import SceneError

__all__ = ["MAX_SCENE_BYTES", "MAX_PACKING_BYTES", "MAX_INFLATION", "check_regular_file", "read_text_file", "npy_header",
           "check_npy_file", "npz_members", "safe_run_name", "check_out_path"]

#: the largest scene file (TOML text) read: a scene is a few kB of keys
MAX_SCENE_BYTES = 4 * 2**20
#: the largest packing file read: 100 million grains' positions and radii as float64 are 3.2 GB, and
#: the lattice of more grains than that fits no device
MAX_PACKING_BYTES = 4 * 2**30
#: an archive member larger than INFLATION_FLOOR bytes inflated may be at most this many times its stored
#: size: numeric arrays of real data (grain positions, radii, segmented voxels) deflate far less; a zip bomb
#: (DEFLATE's limit is about 1032) is refused from the zip directory, before it is inflated
MAX_INFLATION = 200
INFLATION_FLOOR = 64 * 2**20


def _size_text(n) -> str:
    for unit, f in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= f:
            return f"{n / f:.3g} {unit}"
    return f"{int(n)} bytes"


def check_regular_file(path, what, max_bytes=None) -> int:
    """The size in bytes of ``path``, which must be a regular file (symbolic links followed) of at most
    ``max_bytes``; else a SceneError naming ``what`` (e.g. "scene file") and the path."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise SceneError(f"cannot read {what} '{path}': no such file") from None
    except OSError as e:
        raise SceneError(f"cannot read {what} '{path}': {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise SceneError(f"{what} '{path}' is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise SceneError(f"{what} '{path}' is {kind}: give a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise SceneError(f"{what} '{path}' is {_size_text(st.st_size)}, more than the {_size_text(max_bytes)} "
                         f"a {what} may have")
    return int(st.st_size)


def read_text_file(path, what, max_bytes=MAX_SCENE_BYTES) -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes`` (SceneError otherwise)."""
    check_regular_file(path, what, max_bytes)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise SceneError(f"cannot read {what} '{path}': {e.strerror or e}") from None
    if len(data) > max_bytes:  # (grew while being read)
        raise SceneError(f"{what} '{path}' is more than the {_size_text(max_bytes)} a {what} may have")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"cannot read {what} '{path}': not UTF-8 text ({e})") from None


def npy_header(f, where):
    """(shape, dtype, data bytes claimed, header length) of the .npy stream ``f`` at its start; SceneError
    if it is not one."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f, max_header_size=100_000)
        else:
            shape, fortran, dtype = fmt.read_array_header_2_0(f, max_header_size=100_000)
    except (ValueError, EOFError, OSError, SyntaxError, TypeError) as e:
        raise SceneError(f"{where} is not a readable .npy array ({e})") from None
    if dtype.hasobject:
        raise SceneError(f"{where} holds Python objects (dtype=object): pickles are refused (loading one can run "
                         f"code); store a numeric array")
    count = math.prod(int(n) for n in shape)
    return tuple(int(n) for n in shape), dtype, count * dtype.itemsize, f.tell()


def check_npy_file(path, where):
    """(shape, dtype) of an .npy file whose header claims no more data than the file holds."""
    size = check_regular_file(path, "image file")
    try:
        with open(path, "rb") as f:
            shape, dtype, need, head = npy_header(f, where)
    except OSError as e:
        raise SceneError(f"cannot read {where}: {e.strerror or e}") from None
    if need > size - head:
        raise SceneError(f"{where}: its .npy header claims an array of shape {list(shape)} ({dtype}, "
                         f"{need:,} bytes), but the file holds {max(size - head, 0):,} bytes of data: the file is "
                         f"truncated or its header is wrong")
    return shape, dtype


def npz_members(path, where, names=None, max_total=None):
    """{member name without .npy: (shape, dtype)} of the .npy members of an .npz archive (``names``: only
    those), read from the zip directory and each member's header only: each header must claim exactly the
    bytes its member holds when inflated, an inflated member above INFLATION_FLOOR at most MAX_INFLATION
    times its stored size, and (``max_total``) the members together at most that many bytes inflated."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise SceneError(f"{where} is not a readable .npz archive ({type(e).__name__}: {e}); the file is "
                         f"truncated or corrupt") from None
    out = {}
    total = 0
    with zf:
        for info in zf.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if names is not None and key not in names:
                continue
            if info.file_size > INFLATION_FLOOR and info.file_size > MAX_INFLATION * max(info.compress_size, 1):
                raise SceneError(f"{where}: array '{key}' inflates from {_size_text(info.compress_size)} to "
                                 f"{_size_text(info.file_size)} ({info.file_size / max(info.compress_size, 1):.0f} "
                                 f"times; numeric data deflates at most ~{MAX_INFLATION} times): refused before it "
                                 f"is inflated (a zip bomb?)")
            total += info.file_size
            if max_total is not None and total > max_total:
                raise SceneError(f"{where}: its arrays inflate to more than {_size_text(max_total)}, more than "
                                 f"it may hold: refused before they are inflated")
            try:
                with zf.open(info) as f:
                    shape, dtype, need, head = npy_header(f, f"{where}: array '{key}'")
            except SceneError:
                raise
            except Exception as e:  # noqa: BLE001  (zlib.error, BadZipFile, EOFError, NotImplementedError, ...)
                raise SceneError(f"{where}: array '{key}' cannot be read ({type(e).__name__}: {e}); the file is "
                                 f"truncated or corrupt") from None
            if need != info.file_size - head:
                raise SceneError(f"{where}: array '{key}' has a header that claims shape {list(shape)} ({dtype}, "
                                 f"{need:,} bytes), but the member holds {max(info.file_size - head, 0):,} bytes "
                                 f"of data: the file is truncated or corrupt")
            out[key] = (shape, dtype)
    return out


_UNSAFE = re.compile(r"[/\\\x00-\x1f\x7f:]+")


def safe_run_name(name) -> str:
    """``name`` as one folder name inside runs/: path separators (/ and \\), ':' and control characters
    become '_', a run of dots ('..') becomes '_', leading dots and spaces are dropped, at most 100
    characters and 200 bytes; 'run' if nothing is left. Any other name is kept as it is."""
    text = _UNSAFE.sub("_", str(name))
    text = re.sub(r"\.{2,}", "_", text)
    text = text.lstrip(". _")[:100]
    while len(text.encode("utf-8", "surrogateescape")) > 200:  # (with the time appended, within a name's 255 bytes)
        text = text[:-1]
    text = text.strip("_ ")
    return text or "run"


def check_out_path(out, flag="--out") -> Path:
    """``out`` as a Path, refused (SceneError) when a part of its name is too long for the file system or a
    folder above it exists but cannot be searched (entered): checked before any work starts."""
    p = Path(out)
    try:
        name_max = os.pathconf(p.parent if str(p.parent) else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for part in p.parts:
        if len(os.fsencode(part)) > name_max:
            raise SceneError(f"{flag} '{out}': the name '{part[:40]}…' has {len(os.fsencode(part))} bytes, more than "
                             f"the {name_max} a file name may have here")
    if len(os.fsencode(str(p.absolute()))) > 4000:
        raise SceneError(f"{flag} '{out}': the path is too long ({len(os.fsencode(str(p.absolute())))} bytes)")
    for folder in [*reversed(p.absolute().parents), p.absolute()]:
        try:
            st = os.stat(folder)
        except (FileNotFoundError, NotADirectoryError):
            break
        except OSError as e:
            raise SceneError(f"{flag} '{out}': cannot reach '{folder}' ({e.strerror or e}): give a folder you can "
                             f"write to") from None
        if folder != p.absolute() and stat.S_ISDIR(st.st_mode) and not os.access(folder, os.X_OK):
            raise SceneError(f"{flag} '{out}': the folder '{folder}' cannot be searched (no execute permission): "
                             f"give a folder you can write to")
    return p
