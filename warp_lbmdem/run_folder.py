"""The run folder: one folder per run, marked ``.incomplete`` until it finishes, held by a lock file
while it runs, and refused when it holds something a run does not write (:class:`RunFolder`,
:class:`RunLock`, :func:`foreign_entries`).  Its files are written atomically
(:mod:`warp_lbmdem.atomic`), its checkpoints through :mod:`warp_lbmdem.checkpoints`.

numpy + json; no warp.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import time
from pathlib import Path
from typing import Mapping

from .atomic import _TEMP_RE, _fsync_dir, atomic_write_bytes, atomic_write_json, atomic_write_text
from .checkpoints import checkpoints_newest_first, latest_checkpoint, load_latest_intact_checkpoint, save_checkpoint
from .errors import SceneError

__all__ = ["RunFolder", "RunLock", "foreign_entries", "output_folder", "INCOMPLETE_MARKER", "LOCK_NAME",
           "PROLONG_FIELDS", "OVERWRITE_REMOVES"]


INCOMPLETE_MARKER = ".incomplete"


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
