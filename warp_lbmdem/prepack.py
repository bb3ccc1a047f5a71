"""Deposit a sample set's packings side by side: each in its own process on the CPU (the DEM that every
generated bed comes from), while the run goes on with the packing it needs first.  Only for a run on a
GPU, whose CPU cores are otherwise idle: a CPU run's lattice steps use every core already (measured on 2
cores: the default scene's three packings took longer side by side than one after the other).

Every generated bed is deposited by the CPU's DEM in a fixed order (``simulation.scene_packing``), so a
packing made in another process is the one the run would make itself, bit for bit.  A packing whose
deposition fails in a worker is made again in the run's own process, which then reports the failure as
it would have; the workers never write into the run folder.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor

#: the environment variable that caps the worker processes (0 or 1: every packing is made in the run's own
#: process, one after the other)
WORKERS_ENV = "LBMDEM_PACK_WORKERS"


def worker_count(n_packings: int) -> int:
    """How many worker processes deposit ``n_packings`` beds beside the run: one core is left to the run,
    at most one process a packing, capped by $LBMDEM_PACK_WORKERS; 0 where it is not worth a process."""
    cap = os.environ.get(WORKERS_ENV)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n = min(int(n_packings), max(1, cores - 1))
    if cap is not None:
        try:
            n = min(n, int(cap))
        except ValueError:
            from .errors import SceneError

            raise SceneError(f"${WORKERS_ENV} must be an integer ≥ 0 (worker processes that deposit packings), "
                             f"got {cap!r}") from None
    if cap is not None and int(cap) <= 1:
        return 0
    return n if cores > 1 and n_packings >= 1 else 0


def _deposit(scene):
    """A worker's job: the scene's packing (a picklable Packing)."""
    import warp as wp

    wp.config.quiet = True
    from .simulation import scene_packing

    return scene_packing(scene)


class Prepacker:
    """Packings deposited in worker processes, started at once: ``get(i)`` waits for the i-th (None if
    none was started for it or its worker failed: the caller then packs it itself)."""

    def __init__(self, scenes: dict, device=None):
        self._futures: dict = {}
        self._pool = None
        from .scene import is_cuda_device

        n = worker_count(len(scenes)) if scenes and is_cuda_device(device or "default") else 0
        if n < 1 or not scenes:
            return
        # spawn: a fresh interpreter (no fork of a process that has initialised CUDA)
        self._pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))
        for i, sc in scenes.items():
            self._futures[i] = self._pool.submit(_deposit, sc)

    def get(self, i):
        fut: Future | None = self._futures.pop(i, None)
        if fut is None:
            return None
        try:
            return fut.result()
        except Exception:  # the run's own process packs it again and reports what went wrong, as it would
            return None

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
