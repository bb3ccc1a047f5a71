"""Atomic files: every file is written to a temporary name in its own folder, flushed to disk and
renamed over the target (``os.replace``), so a crash never leaves a half-written file behind: a
reader sees the old file or the new one.  Also :func:`to_jsonable`, the conversion of results to
plain JSON types.

numpy + json; no warp.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import math
import os
import re
import secrets
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_save_npz", "to_jsonable"]


# the temporary name of _temp_name: .<stem>.<12 hex>.tmp<suffix>
_TEMP_RE = re.compile(r"\..+\.[0-9a-f]{12}\.tmp(\.[^./]+)?")


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_name(path: Path) -> Path:
    """A fresh temporary name next to ``path`` that keeps its suffix (USD picks the format by it)."""
    for _ in range(100):
        tmp = path.parent / f".{path.stem}.{secrets.token_hex(6)}.tmp{path.suffix}"
        try:  # O_EXCL: never reuse a name; mode 0o666 & ~umask like an ordinary new file
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"cannot create a temporary file next to '{path}'")


@contextlib.contextmanager
def _atomic_path(path):
    """Yield a temporary path next to ``path``; on success fsync it and rename it over ``path``.

    On any error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    with _atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return path


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def to_jsonable(obj, nonfinite: str = "null"):
    """Convert ``obj`` into plain JSON types.

    numpy scalars/arrays -> numbers/lists, tuples/sets -> lists, Path -> str,
    dataclasses -> dicts, Enum -> value. NaN and ±inf become ``None`` (``nonfinite="null"``)
    or the strings ``"NaN"``, ``"Infinity"``, ``"-Infinity"`` (``nonfinite="string"``).
    """

    def fix_float(x: float):
        if math.isfinite(x):
            return x
        if nonfinite == "string":
            return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")
        return None

    def conv(o):
        if o is None or isinstance(o, (bool, str)):
            return o
        if isinstance(o, int):
            return o
        if isinstance(o, float):
            return fix_float(o)
        if isinstance(o, np.bool_):
            return bool(o)
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, np.floating):
            return fix_float(float(o))
        if isinstance(o, np.complexfloating):
            return [fix_float(float(o.real)), fix_float(float(o.imag))]
        if isinstance(o, np.ndarray):
            return conv(o.tolist())
        if isinstance(o, Mapping):
            return {str(k.value if isinstance(k, enum.Enum) else k): conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if isinstance(o, (set, frozenset)):
            return [conv(v) for v in sorted(o, key=repr)]
        if isinstance(o, os.PathLike):
            return os.fspath(o)
        if isinstance(o, enum.Enum):
            return conv(o.value)
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            return {f.name: conv(getattr(o, f.name)) for f in dataclasses.fields(o)}
        if hasattr(o, "numpy") and callable(o.numpy):  # wp.array and friends
            return conv(np.asarray(o.numpy()))
        raise TypeError(f"cannot write {type(o).__name__} to JSON: {o!r}")

    return conv(obj)


def atomic_write_json(path, obj, indent: int = 2, nonfinite: str = "null") -> Path:
    """Write ``obj`` as JSON atomically (see :func:`to_jsonable` for the conversions).

    The whole document is serialised before anything touches the disk, so an object
    that cannot be written leaves the old file intact.
    """
    text = json.dumps(to_jsonable(obj, nonfinite), indent=indent, allow_nan=False, ensure_ascii=False)
    return atomic_write_text(path, text + "\n")


def _as_numpy(a):
    if hasattr(a, "numpy") and callable(a.numpy) and not isinstance(a, np.ndarray):
        return np.asarray(a.numpy())
    return np.asarray(a)


def atomic_save_npz(path, compressed: bool = False, **arrays) -> Path:
    """``np.savez`` (or ``savez_compressed``) to ``path`` atomically. Arrays may be ``wp.array``s."""
    arrays = {k: _as_numpy(v) for k, v in arrays.items()}
    save = np.savez_compressed if compressed else np.savez
    path = Path(path)
    with _atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object: numpy does not append ".npz"
            save(f, **arrays)
    return path
