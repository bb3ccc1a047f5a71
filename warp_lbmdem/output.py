"""Run outputs: atomic files, the run folder, the USD scene, PNG figures, checkpoints.

Everything here is numpy + pxr + matplotlib + json; no warp. Every file is written
to a temporary name in its own folder, flushed to disk and renamed over the target
(``os.replace``), so a crash never leaves a half-written result behind: a reader
sees the old file or the new one.

Lengths and velocities come in SI (m, m/s); :class:`UsdSceneWriter` converts them to
stage units with ``meters_per_unit``.

Figures use matplotlib's object API with an Agg canvas (no pyplot, no global
backend switch), so they are safe in scripts, threads and notebooks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import io
import json
import math
import os
import re
import shutil
import time
import secrets
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .errors import LbmDemError, SceneError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_save_npz",
    "to_jsonable",
    "RunFolder",
    "UsdSceneWriter",
    "plot_velocity_slice",
    "plot_convergence",
    "plot_fluidization",
    "plot_rev",
    "plot_pareto",
    "plot_heatmap",
    "save_checkpoint",
    "load_checkpoint",
    "latest_checkpoint",
    "checkpoints_newest_first",
    "load_latest_intact_checkpoint",
    "INCOMPLETE_MARKER",
    "LOCK_NAME",
    "RunLock",
    "foreign_entries",
]

INCOMPLETE_MARKER = ".incomplete"


# the temporary name of _temp_name: .<stem>.<12 hex>.tmp<suffix>
_TEMP_RE = re.compile(r"\..+\.[0-9a-f]{12}\.tmp(\.[^./]+)?")

# ---------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------
# Run folder
# ---------------------------------------------------------------------------


def output_folder(out, *parts) -> Path:
    """``--out`` as given, else ``runs/<part>-…-<time>`` (the default folder of a run or a study)."""
    if out:
        return Path(out)
    return Path("runs") / "-".join([*(str(p) for p in parts if p), time.strftime("%Y%m%d-%H%M%S")])


# the names a run writes at the top of its run folder (run_scene, run_ladder, run_samples) and the folders
# it fills; --overwrite removes these and only these, in a folder that holds nothing else
LOCK_NAME = ".lbmdem.lock"
PROLONG_FIELDS = "steady_fields.npz"  # a ladder level's flow, kept until the next level has finished
RUN_FILES = frozenset({INCOMPLETE_MARKER, LOCK_NAME, "scene.toml", "results.json", "packing.npz", "scene.usda",
                       "velocity_slice.png", "convergence.png", "resolution_ladder.png", "fluidization.png",
                       PROLONG_FIELDS})
# the folders a run fills: its checkpoints (a later --resume would continue the other run) and the sub-runs
# of a ladder / several packings (kept as "finished" levels); ``RunFolder(overwrite=True)`` removes these
# and RUN_FILES (but the lock) of the earlier run, once the new run's input has passed
RUN_DIRS = ("checkpoints", "levels", "samples")
OVERWRITE_REMOVES = tuple(sorted(RUN_FILES - {LOCK_NAME})) + RUN_DIRS
_LEVEL_RE = re.compile(r"(cpd|cpv)_\d+")
_SEED_RE = re.compile(r"seed_-?\d+")
_CHECKPOINT_RE = re.compile(r"step_\d+\.npz(\.corrupt)?")
_RANK_FILE_RE = re.compile(r"rank_\d+_step_\d+\.npz")


def _listing(path: Path) -> list[Path]:
    try:
        return sorted(path.iterdir())
    except OSError as e:
        raise SceneError(f"--out '{path}': cannot list the folder ({e.strerror or e})") from e


def _is_results_file(path: Path) -> bool:
    """A results.json this program wrote: a JSON object naming the scene and its kind."""
    try:
        if path.stat().st_size > 256 * 2**20:
            return False
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and "kind" in d and "scene" in d


def _foreign_in(folder: Path, allowed, rel: str, out: list) -> None:
    """Append to ``out`` the entries of ``folder`` (shown as ``rel/name``) that ``allowed(name, path)``
    rejects; a sub-folder ``allowed`` accepts by returning a callable is searched with that callable."""
    for p in _listing(folder):
        name = f"{rel}{p.name}"
        if p.is_symlink():
            out.append(name)
            continue
        verdict = allowed(p)
        if callable(verdict):
            if p.is_dir():
                _foreign_in(p, verdict, name + "/", out)
            else:
                out.append(name)
        elif not verdict:
            out.append(name + ("/" if p.is_dir() else ""))


def _in_checkpoints(p: Path):
    if p.name == "ranks":
        return lambda q: q.is_file() and bool(_RANK_FILE_RE.fullmatch(q.name) or _TEMP_RE.fullmatch(q.name))
    return p.is_file() and bool(_CHECKPOINT_RE.fullmatch(p.name) or _TEMP_RE.fullmatch(p.name))


def _in_levels(p: Path):
    return _in_run_folder if _LEVEL_RE.fullmatch(p.name) else False


def _in_samples(p: Path):
    return _in_run_folder if _SEED_RE.fullmatch(p.name) else False


def _in_run_folder(p: Path):
    """What may stand in a run folder (or a level's, a sample's): the files and folders a run writes."""
    if p.name == "checkpoints":
        return _in_checkpoints
    if p.name == "levels":
        return _in_levels
    if p.name == "samples":
        return _in_samples
    if not p.is_file():
        return False
    if p.name == "results.json":
        return _is_results_file(p)
    return p.name in RUN_FILES or bool(_TEMP_RE.fullmatch(p.name))


def foreign_entries(path) -> list[str]:
    """The entries of a folder (searched through its checkpoints/, levels/ and samples/) that no run
    writes, by their path inside it: a user's own files, a results.json that is not a result of this
    program, a link.  [] for a folder that holds only a run's files."""
    out: list[str] = []
    _foreign_in(Path(path), _in_run_folder, "", out)
    return sorted(out, key=lambda e: (e.rstrip("/").count("/"), e))  # the top level's first


def _names(entries, n=6) -> str:
    shown = ", ".join(entries[:n])
    return shown + (f" and {len(entries) - n} more" if len(entries) > n else "")


class RunLock:
    """The lock file of a run folder (:data:`LOCK_NAME`): the process id and host of the run that holds
    it, while it runs; removed when it ends.  A second run, resume or overwrite of the folder is refused
    (SceneError naming the process) while that process is alive; a lock left by a process that no longer
    runs (killed) is taken over, and ``log`` says so.  On POSIX the file is also held with ``flock``, so
    that two processes cannot both take over one stale lock."""

    def __init__(self, folder, log=None):
        self.path = Path(folder) / LOCK_NAME
        self.fd = None
        log = log or (lambda msg: None)
        for _ in range(20):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                raise SceneError(f"--out '{folder}': cannot write the run folder's lock file '{self.path}' "
                                 f"({e.strerror or e}); give a folder you can write to") from e
            if not _flock(fd):  # held by a live process (this host, or one sharing the file system)
                holder = _read_lock(fd)
                os.close(fd)
                raise SceneError(_in_use(folder, self.path, holder))
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # removed by the run that held it, between our open and our flock: try again
                os.close(fd)
                continue
            holder = _read_lock(fd)
            if holder is not None and holder.get("pid") != os.getpid():
                alive = _alive(holder)
                if alive is not False:  # alive here, or on another host (whose processes cannot be seen)
                    os.close(fd)
                    raise SceneError(_in_use(folder, self.path, holder, unknown=alive is None))
                log(f"run folder '{folder}': taking over the stale lock of process {holder.get('pid')} on "
                    f"{holder.get('host')} (started {holder.get('started', '?')}), which no longer runs")
            elif holder is None and os.fstat(fd).st_size:
                log(f"run folder '{folder}': taking over a lock file that cannot be read ({self.path.name})")
            text = json.dumps({"pid": os.getpid(), "host": _host(), "started": time.strftime("%Y-%m-%d %H:%M:%S")})
            os.ftruncate(fd, 0)
            os.pwrite(fd, (text + "\n").encode(), 0)
            os.fsync(fd)
            self.fd = fd
            return
        raise SceneError(f"--out '{folder}': the lock file '{self.path}' keeps changing: another run is starting "
                         f"there; pick another folder")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        with contextlib.suppress(OSError):
            os.close(self.fd)
        self.fd = None


def _host() -> str:
    import socket

    return socket.gethostname()


def _flock(fd) -> bool:
    """An exclusive, non-blocking flock on ``fd``: False if another open file holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: the process id alone decides
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:  # a file system without flock: the process id alone decides
        return True
    return True


def _read_lock(fd):
    try:
        d = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and isinstance(d.get("pid"), int) else None


def _alive(holder):
    """Whether the lock's process runs: True, False, or None when it ran on another host."""
    if holder.get("host") != _host():
        return None
    pid = holder["pid"]
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except OSError:
        return False
    # a zombie (ended, not yet reaped by its parent) no longer runs
    with contextlib.suppress(OSError, IndexError):
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return False
    return True


def _in_use(folder, path, holder, unknown=False) -> str:
    who = (f"process {holder.get('pid')} on {holder.get('host')} (started {holder.get('started', '?')})"
           if holder else "another process")
    text = f"run folder '{folder}' is in use by {who}, which holds its lock file '{path}'"
    if unknown:
        return (text + f": that host's processes cannot be checked from here; wait for it to end, or, if it no "
                f"longer runs, remove '{path}'")
    return text + ": wait for it to end, or pick another --out folder"


class RunFolder:
    """One folder per run, marked ``.incomplete`` until :meth:`finish`.

    ``RunFolder(path)`` checks the folder and, with ``start=True`` (the default), starts it: creates it
    and the marker.  With ``start=False`` nothing is removed or written (but the lock file) until
    :meth:`start`, which a run calls once its scene, packing, image and memory plan have passed: an
    input refused before then leaves an earlier run as it was.  Use it as a context manager: on a
    clean exit it finishes; on an exception a folder this run created and has written nothing into
    is removed again (no empty run folder left behind), while a folder with outputs keeps them and
    the marker, so it can be inspected or resumed.

    An existing non-empty folder is refused unless ``resume=True`` or ``overwrite=True``:

    * ``resume``: the folder must hold an interrupted run (its ``.incomplete`` marker); a finished
      run (results.json, no marker), an empty folder and a folder of other files are refused
      (SceneError: nothing to resume).
    * ``overwrite``: the folder must hold a run's files only (:func:`foreign_entries`: a user's own
      files, or a results.json that is not this program's, are refused and nothing is removed);
      :meth:`start` removes them all, so a later resume cannot continue the other run.

    Either way, temporary files an interrupted atomic write left behind (``.<name>.<hex>.tmp<suffix>``,
    in the folder and in ``checkpoints/``) are removed at :meth:`start`.

    ``on_interrupt``: called with the exception when a KeyboardInterrupt leaves the ``with`` block
    (after :meth:`fail`): a run attaches what ``--resume`` will do (``warp_lbmdem.run.interrupt_note``).

    ``lock=True``: the folder's lock file (:class:`RunLock`) is taken before anything else is looked
    at, and released when the folder is left: a second run on a folder in use is refused naming the
    process that holds it.  ``log`` receives the line of a stale lock taken over.
    """

    def __init__(self, path, *, resume: bool = False, overwrite: bool = False, start: bool = True,
                 lock: bool = False, log=None):
        self.path = Path(path)
        self._created = not self.path.exists()
        self._overwrite = bool(overwrite and not resume)
        self._started = False
        self._lock = None
        self.finished = False
        self.on_interrupt = None  # callable(exception) after an interrupt (KeyboardInterrupt) left the folder
        if not self._created and not self.path.is_dir():
            raise SceneError(f"--out '{self.path}' exists and is not a folder: give a folder path (a new one, "
                             f"or an earlier run folder with --resume / --overwrite)")
        if self._created and resume:
            raise SceneError(f"--resume: run folder '{self.path}' does not exist (nothing to resume); "
                             f"drop --resume to start a new run there")
        try:
            if lock:
                if self._created:
                    self._mkdir()
                self._lock = RunLock(self.path, log=log)
            if not self._created:
                self._check_existing(resume, overwrite)
        except BaseException:
            self._release()
            if self._created:
                with contextlib.suppress(OSError):
                    self.path.rmdir()
            raise
        if start:
            self.start()

    def _mkdir(self) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            where = e.filename or self.path
            raise SceneError(f"--out '{self.path}': cannot write the run folder ('{where}': {e.strerror or e}); "
                             f"give a folder you can write to") from e

    def _check_existing(self, resume, overwrite) -> None:
        entries = [p for p in _listing(self.path) if p.name != LOCK_NAME]
        names = {p.name for p in entries}
        runlike = bool(names & {"scene.toml", "results.json", INCOMPLETE_MARKER})
        if resume:
            if not entries:
                raise SceneError(f"--resume: run folder '{self.path}' is empty: nothing to resume; drop --resume "
                                 f"to start a new run there")
            if INCOMPLETE_MARKER not in names:
                if "results.json" in names:
                    raise SceneError(f"run folder '{self.path}' holds a complete run (results.json, no "
                                     f"{INCOMPLETE_MARKER} marker): nothing to resume; use --overwrite to run it "
                                     f"again, or another --out folder")
                raise SceneError(f"--resume: '{self.path}' is not an interrupted run folder (no {INCOMPLETE_MARKER} "
                                 f"marker; it holds {_names(sorted(names))}): nothing to resume; give the run "
                                 f"folder of an interrupted run")
            return
        if overwrite:
            if not entries:
                return
            foreign = foreign_entries(self.path)
            if foreign:
                raise SceneError(f"--overwrite: '{self.path}' is not a run folder: it holds files a run does not "
                                 f"write ({_names(foreign)}); nothing was removed: pick another --out folder, or "
                                 f"move those files out")
            if not runlike:
                raise SceneError(f"--overwrite: '{self.path}' is not a run folder (no scene.toml, results.json or "
                                 f"{INCOMPLETE_MARKER}; it holds {_names(sorted(names))}); nothing was removed: "
                                 f"pick another --out folder")
            return
        if names - {INCOMPLETE_MARKER}:
            what = "a run" if runlike else "other files"
            raise SceneError(f"--out '{self.path}' already holds {what}: pick another folder, or --resume to "
                             f"continue an interrupted run there, or --overwrite to replace it")

    def start(self) -> None:
        """Begin writing: with ``overwrite`` remove the earlier run's files, then create the folder and
        its ``.incomplete`` marker (once; every writer calls it)."""
        if self._started:
            return
        try:
            if not self._created and self.path.is_dir():
                if self._overwrite:
                    self._remove_previous_run()
                self._remove_stale_temps()
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.marker, "run in progress\n")
        except OSError as e:
            where = e.filename or self.path
            raise SceneError(f"--out '{self.path}': cannot write the run folder ('{where}': {e.strerror or e}); "
                             f"give a folder you can write to") from e
        self._started = True

    @property
    def started(self) -> bool:
        return self._started

    def _remove_stale_temps(self) -> None:
        for folder in (self.path, self.checkpoint_dir):
            if folder.is_dir():
                for p in folder.iterdir():
                    if _TEMP_RE.fullmatch(p.name) and p.is_file():
                        with contextlib.suppress(FileNotFoundError):
                            p.unlink()

    def _remove_previous_run(self) -> None:
        """``overwrite``: remove the earlier run (checked at construction to hold a run's files only):
        the names a run writes, and nothing else."""
        for p in _listing(self.path):
            if not (p.name in OVERWRITE_REMOVES or _TEMP_RE.fullmatch(p.name)):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()

    # -- paths
    @property
    def marker(self) -> Path:
        return self.path / INCOMPLETE_MARKER

    def file(self, name: str) -> Path:
        """Path of an output file inside the folder (sub-folders are created; the folder is started)."""
        self.start()
        p = self.path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    def checkpoint_path(self, step: int) -> Path:
        return self.file(f"checkpoints/step_{int(step):09d}.npz")

    def latest_checkpoint(self) -> Path | None:
        return latest_checkpoint(self.checkpoint_dir)

    def checkpoints_newest_first(self) -> list[Path]:
        return checkpoints_newest_first(self.checkpoint_dir)

    def load_latest_intact_checkpoint(self):
        """:func:`load_latest_intact_checkpoint` of this folder's checkpoints."""
        return load_latest_intact_checkpoint(self.checkpoint_dir)

    # -- writers (atomic)
    def write_json(self, name: str, obj, **kw) -> Path:
        return atomic_write_json(self.file(name), obj, **kw)

    def write_text(self, name: str, text: str) -> Path:
        return atomic_write_text(self.file(name), text)

    def write_bytes(self, name: str, data: bytes) -> Path:
        return atomic_write_bytes(self.file(name), data)

    def save_checkpoint(self, step: int, arrays: Mapping, meta: Mapping | None = None, keep: int = 2) -> Path:
        """Write a checkpoint for ``step`` and keep only the newest ``keep`` (0 = all)."""
        p = save_checkpoint(self.checkpoint_path(step), step, arrays, meta or {})
        if keep > 0:
            for old in sorted(self.checkpoint_dir.glob("step_*.npz"))[:-keep]:
                with contextlib.suppress(FileNotFoundError):
                    old.unlink()
        return p

    # -- state
    @staticmethod
    def is_incomplete(path) -> bool:
        return (Path(path) / INCOMPLETE_MARKER).exists()

    def has_outputs(self) -> bool:
        return any(p.name not in (INCOMPLETE_MARKER, LOCK_NAME) for p in self.path.iterdir()) \
            if self.path.is_dir() else False

    def finish(self) -> None:
        """Mark the run complete (removes ``.incomplete``)."""
        self.start()
        with contextlib.suppress(FileNotFoundError):
            self.marker.unlink()
        _fsync_dir(self.path)
        self.finished = True

    def fail(self) -> None:
        """The run failed: remove the folder if this run created it and wrote nothing; else keep the marker."""
        self._release()
        if self._created and not self.has_outputs():
            shutil.rmtree(self.path, ignore_errors=True)

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            try:
                if not self.finished:
                    self.finish()
            finally:
                self._release()
        else:
            self.fail()
            if issubclass(exc_type, KeyboardInterrupt) and self.on_interrupt is not None and exc is not None:
                self.on_interrupt(exc)
        return False

    def __repr__(self) -> str:
        return f"RunFolder('{self.path}')"


# ---------------------------------------------------------------------------
# USD
# ---------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------
# Figures (PNG)
# ---------------------------------------------------------------------------


def _figure(figsize=(6.4, 4.8)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path, dpi=150) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "cm": 1e-2}


def plot_velocity_slice(
    path,
    speed,
    extent,
    circles: Iterable[tuple[float, float, float]] = (),
    title: str = "",
    *,
    length_unit: str = "mm",
    xlabel: str = "x",
    ylabel: str = "y",
    cbar_label: str = "|u| (m/s)",
    vmax: float | None = None,
    cmap: str = "viridis",
    dpi: int = 150,
) -> Path:
    """Velocity magnitude on a slice, with grain outlines, as a PNG.

    ``speed`` (nx, ny) m/s indexed [ix, iy] (NaN = solid, drawn grey); ``extent``
    (x0, x1, y0, y1) in m; ``circles`` [(cx, cy, r), ...] in m: the grains cut by the
    plane. Axes are shown in ``length_unit``.
    """
    from matplotlib.patches import Circle

    s = np.asarray(_as_numpy(speed), dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"speed must be 2-D (nx, ny), got shape {s.shape}")
    k = 1.0 / _LENGTH_UNITS[length_unit]
    x0, x1, y0, y1 = (float(e) * k for e in extent)
    fig = _figure(figsize=(6.4, max(2.5, min(9.0, 5.4 * (y1 - y0) / max(x1 - x0, 1e-30) + 0.8))))
    ax = fig.add_subplot()
    from matplotlib import colormaps

    cm = colormaps[cmap].with_extremes(bad=(0.6, 0.6, 0.6))
    im = ax.imshow(np.ma.masked_invalid(s.T), origin="lower", extent=(x0, x1, y0, y1), cmap=cm, vmin=0.0,
                   vmax=vmax, interpolation="nearest", aspect="equal")
    for cx, cy, r in circles:
        ax.add_patch(Circle((cx * k, cy * k), r * k, fill=False, edgecolor="white", linewidth=0.8))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel(f"{xlabel} ({length_unit})")
    ax.set_ylabel(f"{ylabel} ({length_unit})")
    if title:
        ax.set_title(title)
    fig.colorbar(im, ax=ax, label=cbar_label, shrink=0.9)
    return _save_png(fig, path, dpi)


def plot_convergence(path, steps, values, ylabel: str, *, title: str = "", xlabel: str = "fluid step",
                     logy: bool = False, reference: float | None = None, reference_label: str = "reference",
                     dpi: int = 150) -> Path:
    """A quantity (e.g. V_d or k) against the step, optionally with a reference line."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(np.asarray(steps), np.asarray(values, dtype=float), "-", color="C0", marker="." if len(steps) < 60 else None)
    if reference is not None:
        ax.axhline(reference, color="C3", linestyle="--", label=reference_label)
        ax.legend()
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_resolution_ladder(path, cells, k, k_ext, band, p, *, title: str = "resolution ladder",
                           reference: float | None = None, reference_label: str = "reference",
                           dpi: int = 150) -> Path:
    """k of each level against N^−p (N cells per d50; a straight line in the asymptotic range), the
    Richardson-extrapolated k at N^−p = 0 with its GCI band."""
    n = np.asarray(cells, dtype=float)
    k = np.asarray(k, dtype=float)
    pp = float(p) if p is not None and np.isfinite(p) else 2.0
    x = n ** (-pp)
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(x, k, "o-", color="C0", label="levels")
    for xi, ki, ni in zip(x, k, n):
        ax.annotate(f"{int(ni)} cells/d", (xi, ki), textcoords="offset points", xytext=(4, 4), fontsize=8)
    if k_ext is not None and np.isfinite(k_ext):
        lo, hi = band
        ax.errorbar([0.0], [k_ext], yerr=[[k_ext - lo], [hi - k_ext]], fmt="s", color="C3", capsize=4,
                    label=f"extrapolated {k_ext:.4g} (GCI band)")
        ax.plot([0.0, x[-1]], [k_ext, k[-1]], ":", color="C3")
    if reference is not None:
        ax.axhline(reference, color="C2", linestyle="--", label=reference_label)
    ax.set_xlim(left=-0.05 * float(x.max()))
    ax.set_xlabel(f"N^-p (N cells per d50, p = {pp:.2f})")
    ax.set_ylabel("k (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_rev(path, edges_m, k_values, k_mean, k_std, *, tolerance: float = 0.05,
             settling_edge: float | None = None, title: str = "representative volume", length_unit: str = "mm",
             dpi: int = 150) -> Path:
    """k against the sub-volume edge (a representative-volume study): every sub-volume's k (dots), each
    size's mean with its standard deviation as error bars, the ± ``tolerance`` band around the largest
    size's mean and the settling edge (a vertical line) if there is one; a log k axis where k spans more
    than a decade. ``k_values`` is a list (one a
    size) of lists of k (None: the sub-volume does not percolate, left out); means/stds None: none."""
    u = 1.0 / _LENGTH_UNITS[length_unit]
    e = np.asarray(edges_m, dtype=float) * u
    mean = np.array([np.nan if m is None else m for m in k_mean], dtype=float)
    std = np.array([0.0 if s is None else s for s in k_std], dtype=float)
    fig = _figure()
    ax = fig.add_subplot()
    xs, ys = [], []
    for ei, ks in zip(e, k_values):
        for k in ks:
            if k is not None and np.isfinite(k):
                xs.append(ei)
                ys.append(k)
    if xs:
        ax.plot(xs, ys, ".", color="C0", alpha=0.4, label="sub-volumes")
    ok = np.isfinite(mean)
    pos = np.asarray(ys + list(mean[ok]), dtype=float)
    logy = pos.size > 1 and np.all(pos > 0) and pos.max() > 10 * pos.min()  # k over a decade: log axis
    low = np.minimum(std, 0.9 * mean) if logy else std  # a log axis cannot show a bar through 0
    ax.errorbar(e[ok], mean[ok], yerr=[low[ok], std[ok]], fmt="o-", color="C0", capsize=4, label="mean ± std")
    if ok.any() and np.isfinite(mean[-1]):
        ref = mean[-1]
        ax.axhspan(ref * (1 - tolerance), ref * (1 + tolerance), color="C2", alpha=0.15,
                   label=f"largest size ± {100 * tolerance:g} %")
        ax.axhline(ref, color="C2", linestyle="--", linewidth=0.8)
    if settling_edge is not None:
        ax.axvline(settling_edge * u, color="C3", linestyle=":", label=f"settles at {settling_edge * u:.4g} {length_unit}")
    for ei, ks in zip(e, k_values):
        n_ok = sum(k is not None and np.isfinite(k) for k in ks)
        lbl = f"{len(ks)}" if n_ok == len(ks) else f"{n_ok}/{len(ks)}"
        ax.annotate(f"n={lbl}", (ei, 0), xycoords=("data", "axes fraction"), textcoords="offset points",
                    xytext=(0, 4), ha="center", fontsize=7)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(f"sub-volume edge ({length_unit})")
    ax.set_ylabel("k (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_fluidization(path, gradients, pressure_drop, bed_height, i_c: float, *,
                      weight_pressure: float | None = None, title: str = "Upward seepage: heave",
                      dpi: int = 150) -> Path:
    """Pressure drop across the bed (Pa) and bed height (m) against the hydraulic gradient across the bed
    (the head lost over the bed's height, the gradient Terzaghi's i_c is written for).

    A vertical line marks Terzaghi's i_c; ``weight_pressure`` (Pa), the buoyant weight
    of the bed per area (G_s−1)(1−n)ρ_f g L, is drawn as a horizontal line if given.
    """
    i = np.asarray(gradients, dtype=float)
    fig = _figure(figsize=(6.4, 6.4))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(i, np.asarray(pressure_drop, dtype=float), "o-", color="C0", label="pressure drop across bed")
    if weight_pressure is not None:
        ax1.axhline(weight_pressure, color="C2", linestyle=":", label="buoyant weight of bed")
    ax2.plot(i, np.asarray(bed_height, dtype=float) * 1e3, "s-", color="C1", label="bed height")
    for ax in (ax1, ax2):
        ax.axvline(i_c, color="C3", linestyle="--", label=f"i_c = {i_c:.3g}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    ax1.set_ylabel("ΔP (Pa)")
    ax2.set_ylabel("bed height (mm)")
    ax2.set_xlabel("hydraulic gradient across the bed i")
    if title:
        ax1.set_title(title)
    return _save_png(fig, path, dpi)


def _pareto_front(times, errors):
    order = np.argsort(times, kind="stable")
    front, best = [], np.inf
    for k in order:
        if errors[k] < best:
            front.append(k)
            best = errors[k]
    return front


def plot_pareto(path, times, errors, labels: Sequence[str], *, xlabel: str = "wall time (s)",
                ylabel: str = "relative error", title: str = "Speed vs accuracy", dpi: int = 150) -> Path:
    """Log–log cost/error scatter with a label at every point and the Pareto front drawn."""
    t = np.asarray(times, dtype=float)
    e = np.abs(np.asarray(errors, dtype=float))
    if not (len(t) == len(e) == len(labels)):
        raise ValueError("times, errors and labels must have the same length")
    ok = (t > 0) & (e > 0) & np.isfinite(t) & np.isfinite(e)
    fig = _figure(figsize=(7.0, 5.0))
    ax = fig.add_subplot()
    ax.scatter(t[ok], e[ok], color="C0", zorder=3)
    for k in np.flatnonzero(ok):
        ax.annotate(str(labels[k]), (t[k], e[k]), textcoords="offset points", xytext=(4, 4), fontsize="x-small")
    idx = np.flatnonzero(ok)
    if len(idx):
        front = idx[_pareto_front(t[idx], e[idx])]
        ax.plot(t[front], e[front], "--", color="C3", label="Pareto front", zorder=2)
        ax.legend()
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_heatmap(path, x, y, classes, *, class_names: Sequence[str] | None = None, annotations=None,
                 xlabel: str = "", ylabel: str = "", title: str = "", colors: Sequence | None = None,
                 dpi: int = 150) -> Path:
    """A class map over two parameters, e.g. stable / unstable over (τ, cells per diameter).

    ``x`` (nx,) and ``y`` (ny,) are the tick values (numbers or strings); ``classes``
    (ny, nx) holds integer class indices into ``class_names``, or the class names
    themselves (strings; legend order = ``class_names`` or first appearance). Default
    colours run green, amber, red, blue, ...: list the good class first. ``annotations`` (ny, nx) optional text per cell (e.g. the error).
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    c = np.asarray(classes)
    if c.ndim != 2 or c.shape != (len(y), len(x)):
        raise ValueError(f"classes must have shape (len(y), len(x)) = ({len(y)}, {len(x)}), got {c.shape}")
    if c.dtype.kind in "iub":
        idx = c.astype(int)
        names = list(class_names) if class_names is not None else [str(k) for k in range(int(idx.max()) + 1)]
    else:
        names = list(class_names) if class_names is not None else list(dict.fromkeys(str(v) for v in c.ravel()))
        lookup = {n: k for k, n in enumerate(names)}
        idx = np.vectorize(lambda v: lookup[str(v)])(c)
    ncls = max(len(names), int(idx.max()) + 1)
    default = ["#4daf4a", "#ffbf00", "#e41a1c", "#377eb8", "#984ea3", "#999999", "#a65628", "#f781bf"]
    cmap = ListedColormap(list(colors) if colors is not None else [default[k % len(default)] for k in range(ncls)])
    fig = _figure(figsize=(max(4.0, 0.8 * len(x) + 2.5), max(3.0, 0.6 * len(y) + 1.8)))
    ax = fig.add_subplot()
    ax.imshow(idx, origin="lower", cmap=cmap, vmin=-0.5, vmax=ncls - 0.5, aspect="auto", interpolation="nearest")
    ax.set_xticks(range(len(x)), [str(v) for v in x])
    ax.set_yticks(range(len(y)), [str(v) for v in y])
    if annotations is not None:
        ann = np.asarray(annotations, dtype=object)
        for r in range(ann.shape[0]):
            for q in range(ann.shape[1]):
                if ann[r, q] is not None and str(ann[r, q]) != "":
                    ax.text(q, r, str(ann[r, q]), ha="center", va="center", fontsize="x-small")
    ax.legend(handles=[Patch(color=cmap(k), label=names[k]) for k in range(len(names))],
              loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


# ---------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------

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
