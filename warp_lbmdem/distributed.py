"""The lattice split over MPI ranks (mpi4py): z-slab blocks, one-layer halos, the face exchange.

A scene whose lattice needs more memory than one device has runs as ``mpiexec -n N lbmdem run
SCENE``: rank r owns the z-layers [z0, z1) of the global lattice (near-equal blocks along z, the
flow axis of beds and images and the slowest axis of the cell index, so a block is one
contiguous range of cells) plus one halo layer on each side that has a neighbour.

* :class:`Slab` is the decomposition: which layers a rank owns, its local lattice (owned + halos),
  the local fluid model (the global one with the Zou-He faces only on the ranks that hold them,
  the split axis closed at the halos, which no owned cell reads beyond), the grains that touch
  the block (with their periodic images) and the global ↔ local plane offsets.
* :class:`HaloExchange` moves, after each step, the five populations that cross each face (e_z =
  +1 upwards, e_z = -1 downwards) of the layer next to a neighbour, packed by a Warp kernel into
  one contiguous buffer per face (``kernels.halo``); on CUDA the device buffers go to MPI directly
  when the MPI is CUDA-aware, else through pinned host buffers (:func:`cuda_aware_mpi` says which).
* :class:`DistributedFluidSolver` is a :class:`~warp_lbmdem.lbm.FluidSolver` over the owned layers:
  a step computes the layers next to a neighbour first, posts the exchange, computes the interior
  while the messages travel, then writes the received halo.  Every owned cell does exactly the
  arithmetic of the one-rank step (its pulls read the same values): with the same solid geometry
  (frozen grains' sharp boundaries are computed in the whole lattice's coordinates) the populations
  are bit for bit those of one rank.  Partially saturated cells and moving grains are voxelised in
  the block's coordinates and their forces summed over the ranks: the same to float32 rounding.

One rank (no ``mpiexec``, or ``-n 1``) never enters this module's solver: it is today's code path.
"""

import ctypes
import math
import os
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from .errors import LbmDemError, SceneError, StabilityError
from .kernels import halo as kh
from .kernels.lattice import E, Q
from .lbm import FluidSolver, FluidState

__all__ = ["Slab", "HaloExchange", "DistributedFluidSolver", "launched_size", "world", "cuda_aware_mpi",
           "MPI_INSTALL_HINT"]

wp.set_module_options({"enable_backward": False}, kh)

MPI_INSTALL_HINT = "pip install '.[mpi]' (mpi4py and the MPICH wheel from PyPI)"
# the launchers' rank-count variables: MPICH/Hydra (PMI), Open MPI, PMIx, Slurm
_SIZE_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE", "SLURM_NTASKS")
UP = tuple(q for q in range(Q) if E[q][2] == 1)  # populations a layer sends to the block above
DOWN = tuple(q for q in range(Q) if E[q][2] == -1)


def launched_size() -> int:
    """The rank count an MPI launcher started this process with (1 outside one), from its environment."""
    for var in _SIZE_VARS:
        v = os.environ.get(var)
        if v and v.strip().isdigit():
            return max(1, int(v))
    return 1


def world():
    """MPI.COMM_WORLD when this process is one of several ranks, else None (one rank: no MPI is loaded).

    A launch of several ranks without mpi4py is refused (LbmDemError, exit 2 from the CLI)."""
    n = launched_size()
    if n <= 1:
        return None
    try:
        from mpi4py import MPI
    except ImportError as exc:
        raise SceneError(f"this process is one of {n} MPI ranks, but mpi4py is not installed ({exc}): "
                         f"{MPI_INSTALL_HINT}, or run one rank without mpiexec") from None
    comm = MPI.COMM_WORLD
    return comm if comm.Get_size() > 1 else None


def cuda_aware_mpi() -> bool:
    """Whether the loaded MPI passes CUDA device buffers itself (MPICH's MPIX_GPU_query_support or
    Open MPI's MPIX_Query_cuda_support); LBMDEM_MPI_CUDA_AWARE=0/1 overrides the query."""
    env = os.environ.get("LBMDEM_MPI_CUDA_AWARE")
    if env in ("0", "1"):
        return env == "1"
    from mpi4py import MPI  # noqa: F401  (loads libmpi into the process)

    lib = ctypes.CDLL(None)
    try:
        f = lib.MPIX_GPU_query_support  # MPICH >= 4: (MPIX_GPU_SUPPORT_CUDA = 0, int*)
        out = ctypes.c_int(0)
        return f(0, ctypes.byref(out)) == 0 and out.value == 1
    except AttributeError:
        pass
    try:
        return int(lib.MPIX_Query_cuda_support()) == 1  # Open MPI
    except AttributeError:
        return False


class Slab:
    """The z-slab block of rank ``rank`` of ``size`` on a lattice of ``nz`` global layers.

    z0, z1 : the global layers the rank owns; lo, hi : halo layers below / above (1 where a
    neighbour is, 0 at a closed end); offset : the global z of local layer 0; local_nz.
    below, above : the neighbour ranks (None at a closed end; on a periodic axis the ring).
    """

    def __init__(self, nz, size, rank, periodic_z=False, halo=1):
        self.nz, self.size, self.rank, self.periodic_z, self.halo = int(nz), int(size), int(rank), bool(periodic_z), 1
        if halo != 1:
            raise SceneError("the halo is one layer (the pull step and the linear / CLI links read one layer)")
        if self.size < 1 or not 0 <= self.rank < self.size:
            raise SceneError(f"rank {rank} of {size} ranks")
        bounds = [self.nz * r // self.size for r in range(self.size + 1)]
        self.bounds = bounds
        self.z0, self.z1 = bounds[self.rank], bounds[self.rank + 1]
        thinnest = min(b - a for a, b in zip(bounds[:-1], bounds[1:]))
        if self.size > 1 and thinnest < 2:
            raise SceneError(f"{self.size} ranks split the lattice's {self.nz} z-layers into blocks of {thinnest} "
                             f"layer(s): a block needs at least 2 (its two faces exchange with the neighbours); use at "
                             f"most {self.nz // 2} ranks or a finer lattice (domain.cells_per_diameter)")
        multi = self.size > 1
        self.below = (self.rank - 1) % self.size if multi and (self.periodic_z or self.rank > 0) else None
        self.above = (self.rank + 1) % self.size if multi and (self.periodic_z or self.rank < self.size - 1) else None
        self.lo = 1 if self.below is not None else 0
        self.hi = 1 if self.above is not None else 0
        self.offset = self.z0 - self.lo
        self.local_nz = self.z1 - self.z0 + self.lo + self.hi

    @property
    def owned_local(self):
        """(first, last + 1) owned layer in local indices."""
        return self.lo, self.lo + self.z1 - self.z0

    def local_z(self, z_global):
        return int(z_global) - self.offset

    def owns(self, z_global) -> bool:
        return self.z0 <= int(z_global) < self.z1

    def model_kwargs(self, kw):
        """The local FluidModel's arguments from the global one's: the local lattice, the split axis
        closed at the halos (no owned cell reads beyond them), the Zou-He faces of the split axis only
        on the ranks that hold them, a solid field sliced."""
        kw = dict(kw)
        if self.size == 1:
            return kw
        nx, ny, nz = kw["shape"]
        if nz != self.nz:
            raise SceneError(f"the slab was made for {self.nz} layers, the model has {nz}")
        kw["shape"] = (nx, ny, self.local_nz)
        per = list(kw.get("periodic", (True, True, True)))
        per[2] = False
        kw["periodic"] = tuple(per)
        if kw.get("bc_axis", -1) == 2:
            if self.below is not None:
                kw["bc_low"] = "none"
            if self.above is not None:
                kw["bc_high"] = "none"
        if kw.get("solid") is not None:
            kw["solid"] = self.local_slice(np.asarray(kw["solid"]))
        return kw

    def local_slice(self, field):
        """The local layers (owned + halos) of a global (nz, ...) field."""
        idx = np.arange(self.offset, self.offset + self.local_nz)
        if self.periodic_z:
            idx %= self.nz
        return field[idx]

    def owned_slice(self, local_field):
        """The owned layers of a local (local_nz, ...) field."""
        a, b = self.owned_local
        return local_field[a:b]

    def grains_near(self, centres, radii, reach):
        """Indices of the grains (lattice units, global z) within ``reach`` cells of the local lattice's
        layers (wrapping on a periodic z): the grains a rank voxelises."""
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if self.size == 1:
            return np.arange(len(radii))
        lo, hi = float(self.offset), float(self.offset + self.local_nz)
        near = np.zeros(len(radii), dtype=bool)
        for s in ((-self.nz, 0, self.nz) if self.periodic_z else (0,)):
            z = centres[:, 2] + s
            near |= (z + radii + reach > lo) & (z - radii - reach < hi)
        return np.flatnonzero(near)

    @property
    def block(self):
        """(z_off, layers) of the local lattice, as ``solid_links.sphere_links(block=...)`` takes it."""
        return self.offset, self.local_nz

    def describe(self):
        return {"ranks": self.size, "rank": self.rank, "layers": [self.z0, self.z1], "halo_below": self.lo,
                "halo_above": self.hi, "local_layers": self.local_nz}


class HaloExchange:
    """The face exchange of a block after each step (five populations a face, one message each way)."""

    TAG_UP, TAG_DOWN = 11, 12

    def __init__(self, slab: Slab, comm, solver: FluidSolver):
        from mpi4py import MPI

        self.MPI = MPI
        self.slab, self.comm, self.solver = slab, comm, solver
        m = solver.model
        self.device = m.device
        a, b = slab.owned_local
        start = solver._layer_start
        # (send layer, receive halo layer, populations, neighbour, tag out, tag in)
        self.faces = []
        if slab.above is not None:  # up: my top layer's e_z=+1 populations; in: the block above's e_z=-1 into my top halo
            self.faces.append(dict(send=(start(b - 1), start(b)), recv=(start(b), start(b + 1)), send_dirs=UP,
                                   recv_dirs=DOWN, peer=slab.above, tag_out=self.TAG_UP, tag_in=self.TAG_DOWN))
        if slab.below is not None:
            self.faces.append(dict(send=(start(a), start(a + 1)), recv=(start(a - 1), start(a)), send_dirs=DOWN,
                                   recv_dirs=UP, peer=slab.below, tag_out=self.TAG_DOWN, tag_in=self.TAG_UP))
        self.cuda = self.device.is_cuda
        self.cuda_aware = cuda_aware_mpi() if self.cuda else False
        self.path = "host" if not self.cuda else ("cuda-aware" if self.cuda_aware else "pinned-host staging")
        dt = m.storage_dtype
        for fc in self.faces:
            ns, nr = fc["send"][1] - fc["send"][0], fc["recv"][1] - fc["recv"][0]
            fc["send_buf"] = wp.zeros((5, max(ns, 1)), dtype=dt, device=self.device)
            fc["recv_buf"] = wp.zeros((5, max(nr, 1)), dtype=dt, device=self.device)
            fc["send_dirs_a"] = wp.array(np.array(fc["send_dirs"], np.int32), dtype=wp.int32, device=self.device)
            fc["recv_dirs_a"] = wp.array(np.array(fc["recv_dirs"], np.int32), dtype=wp.int32, device=self.device)
            fc["ns"], fc["nr"] = ns, nr
            if self.cuda and not self.cuda_aware:
                fc["send_host"] = wp.zeros_like(fc["send_buf"], device="cpu", pinned=True)
                fc["recv_host"] = wp.zeros_like(fc["recv_buf"], device="cpu", pinned=True)
        self._check_counts()
        self.bytes_per_step = sum(5 * (fc["ns"] + fc["nr"]) for fc in self.faces) * np.dtype(
            {wp.float16: np.float16, wp.float32: np.float32, wp.float64: np.float64}[dt]).itemsize

    def _check_counts(self):
        """The layer a rank sends and the halo its neighbour receives it in hold the same cells."""
        MPI = self.MPI
        reqs, got = [], []
        for fc in self.faces:
            mine = np.array([fc["ns"]], np.int64)
            theirs = np.zeros(1, np.int64)
            reqs.append(self.comm.Isend(mine, dest=fc["peer"], tag=fc["tag_out"] + 100))
            reqs.append(self.comm.Irecv(theirs, source=fc["peer"], tag=fc["tag_in"] + 100))
            got.append((fc, theirs))
        MPI.Request.Waitall(reqs)
        for fc, theirs in got:
            if int(theirs[0]) != fc["nr"]:
                raise LbmDemError(f"rank {self.slab.rank}: the halo from rank {fc['peer']} holds {fc['nr']} cells, "
                                  f"the neighbour sends {int(theirs[0])}: the ranks' solid flags differ")

    def _mpi_buf(self, fc, which):
        MPI = self.MPI
        if self.cuda and not self.cuda_aware:
            arr = fc[f"{which}_host"].numpy()
        elif self.cuda:
            return [fc[f"{which}_buf"], MPI.BYTE]
        else:
            arr = fc[f"{which}_buf"].numpy()
        return [arr.view(np.uint8), MPI.BYTE]

    def start(self, state: FluidState):
        """Pack the faces of ``state`` (its owned layers next to a neighbour are this step's) and post the
        messages; returns the requests."""
        reqs = []
        for fc in self.faces:
            if fc["ns"]:
                wp.launch(kh.pack_columns, dim=(5, fc["ns"]), inputs=[state.f, fc["send_dirs_a"], fc["send"][0]],
                          outputs=[fc["send_buf"]], device=self.device)
            if self.cuda and not self.cuda_aware:
                wp.copy(fc["send_host"], fc["send_buf"])
        if self.cuda:
            # (also before the receives are posted: the last step's unpack may still read their buffers)
            wp.synchronize_device(self.device)
        for fc in self.faces:
            reqs.append(self.comm.Irecv(self._mpi_buf(fc, "recv"), source=fc["peer"], tag=fc["tag_in"]))
        for fc in self.faces:
            reqs.append(self.comm.Isend(self._mpi_buf(fc, "send"), dest=fc["peer"], tag=fc["tag_out"]))
        return reqs

    def finish(self, state: FluidState, reqs):
        """Wait for the messages and write the received populations into the halo layers."""
        self.MPI.Request.Waitall(reqs)
        for fc in self.faces:
            if self.cuda and not self.cuda_aware:
                wp.copy(fc["recv_buf"], fc["recv_host"])
            if fc["nr"]:
                wp.launch(kh.unpack_columns, dim=(5, fc["nr"]), inputs=[fc["recv_buf"], fc["recv_dirs_a"],
                                                                         fc["recv"][0]],
                          outputs=[state.f], device=self.device)

    def exchange(self, state: FluidState):
        self.finish(state, self.start(state))

    def exchange_cell_layers(self, values: wp.array):
        """Copy a per-cell (lattice-ordered) array's owned face layers into the neighbours' halo layers (the
        solid flags of moving grains after a voxelisation: a halo cell's "covered" depends on cells beyond
        the block, which only its owner sees)."""
        m = self.solver.model
        nx, ny, _ = m.shape
        a, b = self.slab.owned_local
        layer = nx * ny
        host = values.numpy()  # (the array itself on the CPU, a copy on CUDA: assigned back below)
        reqs, recvs = [], []
        for fc, (send_z, recv_z) in zip(self.faces, self._face_layers(a, b)):
            buf = np.empty(layer, dtype=host.dtype)
            reqs.append(self.comm.Irecv(buf.view(np.uint8), source=fc["peer"], tag=fc["tag_in"] + 200))
            recvs.append((recv_z, buf))
            out = np.ascontiguousarray(host[send_z * layer:(send_z + 1) * layer])
            reqs.append(self.comm.Isend(out.view(np.uint8), dest=fc["peer"], tag=fc["tag_out"] + 200))
        self.MPI.Request.Waitall(reqs)
        for z, buf in recvs:
            host[z * layer:(z + 1) * layer] = buf
        if self.cuda:
            values.assign(host)

    def _face_layers(self, a, b):
        """(owned layer sent, halo layer received) of each face, in the order of ``faces``."""
        out = []
        if self.slab.above is not None:
            out.append((b - 1, b))
        if self.slab.below is not None:
            out.append((a, a - 1))
        return out


class DistributedFluidSolver(FluidSolver):
    """A FluidSolver of one block of a lattice split over MPI ranks (:class:`Slab`): the step updates the
    owned layers and exchanges the faces; checks and totals are reduced over the ranks."""

    def __init__(self, model, slab: Slab, comm, threads=None, overlap=True):
        nx, ny, _ = model.shape
        super().__init__(model, threads=threads, compact=False, bounce_slots=False, owned=slab.owned_local,
                         hash_offset=slab.offset * nx * ny if model.precision == "fp16" else None)
        self.slab, self.comm = slab, comm
        self.exchange = HaloExchange(slab, comm, self)
        a, b = slab.owned_local
        self._faces = ([(a, a + 1)] if slab.below is not None else []) + \
                      ([(b - 1, b)] if slab.above is not None else [])
        ia, ib = a + (1 if slab.below is not None else 0), b - (1 if slab.above is not None else 0)
        self._interior = [(ia, ib)] if ib > ia else []
        self.overlap = bool(overlap)
        # the interior runs on a worker while this thread drives the messages (MPI progresses in its calls)
        self._worker = ThreadPoolExecutor(1) if self.overlap and self.device.is_cpu else None

    def step(self, state_in, state_out, macro=False, psm=None):
        m = self.model
        if m.psm and psm is None:
            raise ValueError("this fluid model has partially saturated cells: pass psm=")
        if self._faces:
            self.launch_region(state_in, state_out, macro, psm, region=self._faces)
        if not self.overlap:
            if self._interior:
                self.launch_region(state_in, state_out, macro, psm, region=self._interior)
            self.exchange.exchange(state_out)
        else:
            reqs = self.exchange.start(state_out)
            fut = None
            if self._interior:
                if self._worker is not None:
                    fut = self._worker.submit(self.launch_region, state_in, state_out, macro, psm, self._interior)
                else:  # CUDA: the launches are asynchronous on the stream
                    self.launch_region(state_in, state_out, macro, psm, region=self._interior)
            self.exchange.finish(state_out, reqs)
            if fut is not None:
                fut.result()
        self.finish_step(state_out)

    def check(self, state, step=None, **kw):
        """The stability guard of every rank: raised on all of them when one block blew up (the cell named
        in global coordinates); returns the largest |u| over the ranks."""
        from mpi4py import MPI

        msg, umax = None, 0.0
        try:
            umax = super().check(state, step=step, **kw)
        except StabilityError as exc:
            cell = exc.cell if getattr(exc, "cell", None) is not None else None
            msg = str(exc)
            if cell is not None:
                g = (cell[0], cell[1], cell[2] + self.slab.offset)
                msg = re.sub(r"\(x, y, z\) = \([^)]*\)", f"(x, y, z) = {g}", msg)
            msg = (msg, None if cell is None else (cell[0], cell[1], cell[2] + self.slab.offset))
        msgs = self.comm.allgather(msg)
        bad = [mm for mm in msgs if mm is not None]
        if bad:
            raise StabilityError(bad[0][0], step=step, cell=bad[0][1])
        return float(self.comm.allreduce(umax, op=MPI.MAX))

    def totals(self, state, placeholders=False):
        """(mass, momentum) of the fluid cells the ranks own, summed over the ranks (float64, on the host)."""
        from mpi4py import MPI

        m = self.model
        f = state.f_lattice().astype(np.float64) / m.storage_scale
        nx, ny, _ = m.shape
        a, b = self.slab.owned_local
        f = f[:, a * nx * ny:b * nx * ny]
        fluid = np.ones(f.shape[1], bool) if m.solid is None else ~m.solid.reshape(-1)[a * nx * ny:b * nx * ny]
        g = f[:, fluid] + np.asarray([1.0 / 3.0] + [1.0 / 18.0] * 6 + [1.0 / 36.0] * 12)[:, None]
        e = np.asarray(E, dtype=np.float64)
        local = np.concatenate([[g.sum()], e.T @ g.sum(axis=1)])
        tot = np.zeros(4)
        self.comm.Allreduce(local, tot, op=MPI.SUM)
        return float(tot[0]), tot[1:4].copy()

    def close(self):
        if self._worker is not None:
            self._worker.shutdown(wait=False)
            self._worker = None
        super().close()


def plane_sum_allreduce(comm, local_profiles):
    """Sum the per-plane profiles (arrays of the global planes, zero where a rank owns none) over the ranks."""
    if comm is None:
        return local_profiles
    from mpi4py import MPI

    out = {}
    for key, v in local_profiles.items():
        v = np.ascontiguousarray(v, dtype=np.float64)
        r = np.empty_like(v)
        comm.Allreduce(v, r, op=MPI.MAX if key.endswith("_max") else MPI.SUM)
        out[key] = r
    return out


def bytes_per_rank_step(nx, ny, precision):
    """Bytes a block sends and receives a step through one face pair: five populations of a layer each way."""
    item = {"fp16": 2, "fp32": 4, "fp64": 8}[precision]
    return 2 * 5 * nx * ny * item


def comm_ratio(nx, ny, nz_block, precision, faces=2):
    """The halo bytes of a step against the step's own bytes (19 loads and 19 stores a cell)."""
    item = {"fp16": 2, "fp32": 4, "fp64": 8}[precision]
    halo = faces * 2 * 5 * nx * ny * item
    step = 2 * Q * item * nx * ny * nz_block
    return halo / step if step else math.inf


def local_rank(comm) -> int:
    """This rank's index among the ranks of its host (the launcher's variable, else the world rank)."""
    for var in ("MPI_LOCALRANKID", "OMPI_COMM_WORLD_LOCAL_RANK", "PMIX_LOCAL_RANK", "SLURM_LOCALID"):
        v = os.environ.get(var)
        if v and v.strip().isdigit():
            return int(v)
    return comm.Get_rank() if comm is not None else 0


def rank_device(comm, device):
    """The device of this rank: ``cuda`` (or no --device on a machine with GPUs) maps rank r to
    cuda:(local rank mod local GPU count); a device named with its index, or ``cpu``, is every rank's."""
    if comm is None:
        return device
    name = None if device is None else str(device)
    if name in (None, "cuda"):
        n = wp.get_cuda_device_count()
        if n == 0:
            if name == "cuda":
                raise SceneError("--device cuda: this machine has no CUDA device")
            return "cpu"
        return f"cuda:{local_rank(comm) % n}"
    return device


def rank_out_dir(comm, out):
    """The run folder of this rank: rank 0's (the one the user reads); the other ranks write theirs (the same
    results, measured collectively) into a scratch folder that :func:`remove_scratch` removes."""
    import tempfile

    if comm is None:
        return out
    out = comm.bcast(str(out) if comm.Get_rank() == 0 else None, root=0)
    if comm.Get_rank() == 0:
        return out
    return os.path.join(tempfile.mkdtemp(prefix=f"lbmdem-rank{comm.Get_rank()}-"), os.path.basename(out) or "run")


def remove_scratch(comm, path):
    import shutil

    if comm is not None and comm.Get_rank() != 0 and path:
        shutil.rmtree(os.path.dirname(str(path)), ignore_errors=True)


def lead_value(value):
    """Rank 0's ``value`` on every rank (each rank's own on one rank): the decisions taken from the run folder,
    which only rank 0 holds (the other ranks write into scratch folders), must be the same on every rank."""
    comm = world()
    return value if comm is None else comm.bcast(value, root=0)


def is_lead() -> bool:
    """This process writes the run folder: one rank, or rank 0 of several."""
    comm = world()
    return comm is None or comm.Get_rank() == 0
