"""Checkpoints: a step, its arrays and a JSON meta record in one .npz written atomically, and the
newest checkpoint of a folder that still reads back whole.

numpy + json; no warp.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .atomic import _as_numpy, atomic_save_npz, to_jsonable
from .errors import LbmDemError

__all__ = ["save_checkpoint", "load_checkpoint", "latest_checkpoint", "checkpoints_newest_first",
           "load_latest_intact_checkpoint"]


_STEP_KEY = "__step__"
_META_KEY = "__meta__"


def save_checkpoint(path, step: int, arrays: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``arrays`` (numpy or ``wp.array``), the ``step`` and JSON-able ``meta`` as one .npz, atomically."""
    bad = [k for k in arrays if k.startswith("__")]
    if bad:
        raise ValueError(f"checkpoint array names must not start with '__': {bad}")
    meta_text = json.dumps(to_jsonable(dict(meta or {})), allow_nan=False)
    return atomic_save_npz(path, **{k: _as_numpy(v) for k, v in arrays.items()},
                           **{_STEP_KEY: np.asarray(int(step), dtype=np.int64), _META_KEY: np.asarray(meta_text)})


def load_checkpoint(path) -> tuple[int, dict[str, np.ndarray], dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint`: ``(step, arrays, meta)``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if _STEP_KEY not in z.files or _META_KEY not in z.files:
                raise LbmDemError(f"'{path}' is not a warp-lbmdem checkpoint (no step / meta record)")
            step = int(z[_STEP_KEY])
            meta = json.loads(str(z[_META_KEY]))
            arrays = {k: z[k] for k in z.files if k not in (_STEP_KEY, _META_KEY)}
    except LbmDemError:
        raise
    except FileNotFoundError:
        raise
    except Exception as e:  # noqa: BLE001  (a truncated or corrupt file: zipfile.BadZipFile, EOFError, zlib.error,
        # a CRC mismatch, OSError, ValueError, JSONDecodeError, ...: numpy and zipfile raise many kinds)
        raise LbmDemError(f"cannot read checkpoint '{path}' ({type(e).__name__}: {e}): the file is truncated or "
                          f"corrupt") from e
    if not isinstance(meta, dict):
        raise LbmDemError(f"cannot read checkpoint '{path}': its meta record is not a table")
    return step, arrays, meta


_CKPT_RE = re.compile(r"step_(\d+)\.npz$")


def checkpoints_newest_first(folder) -> list[Path]:
    """The checkpoints in ``folder`` (``step_*.npz``), the largest step first ([] without any)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _CKPT_RE.fullmatch(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found, key=lambda t: t[0], reverse=True)]


def latest_checkpoint(folder) -> Path | None:
    """The checkpoint with the largest step in ``folder`` (``step_*.npz``), or None."""
    found = checkpoints_newest_first(folder)
    return found[0] if found else None


def load_latest_intact_checkpoint(folder):
    """The newest checkpoint in ``folder`` that reads back whole (a kill or a full disk can leave the
    newest one truncated or corrupt: the one before it is then used).

    Returns ``(loaded, bad)``: ``loaded`` is ``(path, step, arrays, meta)`` of the newest readable
    checkpoint, or None when there is none (no checkpoint, or every one unreadable); ``bad`` lists
    ``(path, reason)`` of the newer ones that could not be read, newest first.  What to do about them
    (say so, refuse) is the caller's: :func:`warp_lbmdem.run.run_scene` logs the fallback and
    refuses a resume whose checkpoints are all unreadable."""
    bad = []
    for p in checkpoints_newest_first(folder):
        try:
            step, arrays, meta = load_checkpoint(p)
        except FileNotFoundError:  # removed meanwhile (another process pruning): not corrupt
            continue
        except LbmDemError as e:
            bad.append((p, str(e)))
            continue
        return (p, step, arrays, meta), bad
    return None, bad
