"""Command-line options checked like scene keys: numbers parsed, ranges named, output paths checked
before any work starts.  Every refusal is a :class:`~warp_lbmdem.errors.SceneError` (exit 2) naming the
option, the value and what is allowed, e.g. ``--cells must be ≥ 4, got 0``.

No warp.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from .errors import SceneError

__all__ = ["in_range", "number_list", "out_folder", "out_file"]


def _bounds_text(gt=None, ge=None, lt=None, le=None) -> str:
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if ge is not None:
        parts.append(f"≥ {ge:g}")
    if lt is not None:
        parts.append(f"< {lt:g}")
    if le is not None:
        parts.append(f"≤ {le:g}")
    return " and ".join(parts)


def in_range(flag, value, *, gt=None, ge=None, lt=None, le=None, what="a number"):
    """``value`` (a number argparse parsed, or None for "not given") within the bounds, else a SceneError
    naming ``flag`` and the allowed range; a NaN or infinite value is refused as well."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{flag} must be {what} ({_bounds_text(gt, ge, lt, le)}), got {value!r}")
    bad = ((gt is not None and not value > gt) or (ge is not None and not value >= ge)
           or (lt is not None and not value < lt) or (le is not None and not value <= le))
    if bad:
        raise SceneError(f"{flag} must be {_bounds_text(gt, ge, lt, le)}, got {value!r}")
    return value


def number_list(flag, text, *, gt=None, ge=None, lt=None, le=None, integer=False) -> tuple:
    """A comma-separated list of numbers (``"0.6,0.8,1"``), each within the bounds: at least one, finite,
    no repeats; else a SceneError naming ``flag``."""
    items = [t.strip() for t in str(text).split(",")]
    if not any(items):
        raise SceneError(f"{flag}: no value given (a comma-separated list, e.g. {flag} 0.6,0.8,1)")
    out = []
    for tok in items:
        if not tok:
            raise SceneError(f"{flag} {text!r}: an empty item between commas")
        try:
            v = int(tok) if integer else float(tok)
        except ValueError:
            raise SceneError(f"{flag}: {tok!r} is not {'a whole number' if integer else 'a number'} (a "
                             f"comma-separated list, e.g. {flag} 0.6,0.8,1)") from None
        if not math.isfinite(v):
            raise SceneError(f"{flag}: {tok!r} is not a finite number")
        in_range(flag, v, gt=gt, ge=ge, lt=lt, le=le)
        if v in out:
            raise SceneError(f"{flag}: {tok!r} is given twice")
        out.append(v)
    return tuple(out)


def out_folder(out, flag="--out") -> Path | None:
    """An output folder (None: the default one) checked before the work starts: its name usable (files.
    check_out_path), not an existing file."""
    if out is None:
        return None
    from .files import check_out_path

    p = check_out_path(out, flag)
    if p.exists() and not p.is_dir():
        raise SceneError(f"{flag} '{out}' is a file: name a folder (the results are written in it)")
    return p


def out_file(path, flag) -> Path | None:
    """An output file (None: not asked for) checked before the work starts: not a folder, in a folder that
    exists and can be written."""
    if path is None:
        return None
    from .files import check_out_path

    p = check_out_path(path, flag)
    if p.is_dir():
        raise SceneError(f"{flag} '{path}' is a folder: name a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise SceneError(f"{flag} '{path}': the folder '{parent}' does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SceneError(f"{flag} '{path}': the folder '{parent}' cannot be written")
    return p
