"""The ``lbmdem`` command line.

Exit codes: 0 done, 2 bad input, 3 numerical instability, 1 other.
"""

import argparse
import json
import sys

from .errors import LbmDemError, SceneError, StabilityError

EXIT_OK, EXIT_OTHER, EXIT_INPUT, EXIT_UNSTABLE = 0, 1, 2, 3


def _cmd_info(args):
    import warp as wp

    wp.init()
    print(f"warp-lbmdem {__import__('warp_lbmdem').__version__}")
    print(f"warp {wp.__version__}")
    for d in wp.get_devices():
        extra = ""
        if d.is_cuda:
            extra = f"  sm_{d.arch}  {d.total_memory / 2**30:.1f} GiB"
        print(f"device {d.alias}: {d.name}{extra}")
    return EXIT_OK


# `bench all` on CUDA: the sizes the performance targets are stated at (256³ box, 10⁶
# frictional spheres, the default bed at 36 cells/d for the frozen-bed ratio, 50 k-grain fluidisation)
CUDA_SIZES = {"size": 256, "particles": 1_000_000, "cells_per_diameter": 36, "steps": 40}
CPU_SIZES = {"size": 64, "particles": 10_000, "cells_per_diameter": 8, "steps": 20}


def _sizes(args):
    """Benchmark sizes: what the command line gives, else the device's defaults (CUDA_SIZES, CPU_SIZES)."""
    import warp as wp

    cuda = wp.get_device(args.device).is_cuda
    base = CUDA_SIZES if cuda else CPU_SIZES
    return cuda, {k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in base.items()}


class _EchoRows(list):
    """`bench all` rows, each also written to stderr as one JSON line when it is measured, so a run
    stopped part-way keeps the rows it finished."""

    def _echo(self, row):
        print("bench row: " + json.dumps(row, default=float), file=sys.stderr, flush=True)

    def append(self, row):
        self._echo(row)
        super().append(row)

    def extend(self, rows):
        for r in rows:
            self.append(r)


def _cmd_bench(args):
    from . import bench

    from .distributed import rank_device, world

    args.device = rank_device(world(), args.device)  # several ranks: rank r on cuda:(r mod GPUs) for "cuda"
    _check_bench_options(args)
    what = args.what
    rows = _EchoRows() if what == "all" else []
    cuda, n = _sizes(args)
    if what in ("lbm", "all"):
        precisions = [args.precision] if what == "lbm" else ["fp32", "fp16", "fp64"]
        for p in precisions:
            rows.append(bench.bench_lbm(size=n["size"], steps=n["steps"], collision=args.collision, precision=p,
                                        device=args.device, threads=args.threads, weak=args.weak))
    if what in ("dem", "all"):
        from .bench.dem import bench_dem

        rows.append(bench_dem(n["particles"], device=args.device))
    if what in ("coupled", "all"):
        rows.extend(bench.bench_coupled(cells_per_diameter=n["cells_per_diameter"], steps=n["steps"],
                                        device=args.device, packing=args.packing, bed=args.bed,
                                        storage=args.storage, solid_boundary=args.solid_boundary))
    if what in ("fluidization", "all"):
        # the realistic fluidisation size on a GPU (50 k grains, 9 cells/d50: ~37 M cells); CPU-sized otherwise
        grains = args.grains if args.grains is not None else (50_000 if cuda else 400)
        cpd = args.fluid_cells_per_diameter if args.fluid_cells_per_diameter else (9 if cuda else 6)
        rows.append(bench.bench_fluidization(grains=grains, cells_per_diameter=cpd, steps=n["steps"],
                                             device=args.device, launch_sweep=args.launch_sweep))
    from .distributed import world

    comm = world()
    if comm is not None and comm.Get_rank() != 0:
        return EXIT_OK  # rank 0 prints the rows (the times are the slowest rank's)
    if args.json:
        print(json.dumps(rows if len(rows) > 1 else rows[0], indent=2, default=float))
    else:
        print(bench.format_table(rows))
    return EXIT_OK


def _check_bench_options(args):
    """The benchmark sizes checked like scene keys before anything is built (exit 2 naming the option)."""
    from .options import in_range

    in_range("--size", args.size, ge=2, what="a whole number of cells")
    in_range("--steps", args.steps, ge=1, what="a whole number of steps")
    in_range("--particles", args.particles, ge=1, what="a whole number of particles")
    in_range("--grains", args.grains, ge=1, what="a whole number of grains")
    in_range("--cells-per-diameter", args.cells_per_diameter, ge=4, le=64)  # domain.cells_per_diameter
    in_range("--fluid-cells-per-diameter", args.fluid_cells_per_diameter, ge=4, le=64)
    in_range("--threads", args.threads, ge=1, what="a whole number of threads")
    args.launch_sweep = parse_launch_sweep(getattr(args, "launch_sweep", None))


def parse_launch_sweep(text):
    """``--launch-sweep "128:0,256:128"``: (block_dim, max_registers) pairs, checked (exit 2 naming the
    option); None when not given."""
    from .errors import SceneError
    from .lbm import BLOCK_DIMS

    if text is None:
        return None
    out = []
    for item in str(text).split(","):
        bd, _, mr = item.strip().partition(":")
        try:
            pair = (int(bd), int(mr or 0))
        except ValueError:
            pair = None
        if pair is None or pair[0] not in BLOCK_DIMS or not (pair[1] == 0 or 32 <= pair[1] <= 255):
            raise SceneError(f"--launch-sweep takes BLOCK_DIM:MAX_REGISTERS pairs, comma separated (block_dim one of "
                             f"{', '.join(map(str, BLOCK_DIMS))}; max_registers 0 for the compiler's choice, or "
                             f"32..255), got {item.strip()!r}")
        out.append(pair)
    return out


# what Warp's native start-up prints on a machine without the NVIDIA driver (a CPU-only laptop or CI)
_NO_DRIVER = ("Could not find or load the NVIDIA CUDA driver", "Unable to determine CUDA driver version")


def init_warp(device=None):
    """wp.init(), with the native "no CUDA driver" warnings dropped unless a CUDA device was asked for
    (``device`` starting with "cuda"); anything else Warp prints at start-up is passed on."""
    import os
    import tempfile

    import warp as wp

    want_cuda = str(device or "").startswith("cuda")
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # stderr is not a file (captured): nothing to filter
        fd = None
    if fd is None or want_cuda:
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            wp.init()
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
    for line in text.splitlines():
        if not any(m in line for m in _NO_DRIVER):
            print(line, file=sys.stderr)


def _cache_problem(path):
    """Why the kernel cache folder ``path`` cannot be used (made and written), or None."""
    import os
    import tempfile

    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        return e.strerror or str(e)
    return None


def prepare_kernel_cache():
    """Warp's kernel cache folder, checked before wp.init() creates it: WARP_CACHE_PATH that cannot be made
    or written is a SceneError naming it; the default folder (under a read-only HOME, common on clusters)
    falls back to a temporary cache, removed at exit, and says so on stderr."""
    import os

    import warp as wp

    env = os.environ.get("WARP_CACHE_PATH")
    if wp.config.kernel_cache_dir is not None:
        return
    if env is not None:
        path = os.path.join(os.path.realpath(env), wp.config.version)
        why = _cache_problem(path)
        if why:
            raise SceneError(f"WARP_CACHE_PATH = {env!r}: Warp's kernel cache folder '{path}' cannot be made or "
                             f"written ({why}); set WARP_CACHE_PATH to a folder you can write, or unset it")
        return
    try:
        from warp._src.thirdparty import appdirs

        path = appdirs.user_cache_dir(appname="warp", appauthor="NVIDIA", version=wp.config.version)
    except Exception:  # noqa: BLE001  (another Warp layout: Warp chooses and reports its folder itself)
        return
    why = _cache_problem(path)
    if not why:
        return
    import atexit
    import shutil
    import tempfile

    tmp = tempfile.mkdtemp(prefix="lbmdem-warp-cache-")
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    wp.config.kernel_cache_dir = tmp
    print(f"lbmdem: note: Warp's kernel cache folder '{path}' cannot be written ({why}): using a temporary cache "
          f"'{tmp}', removed at exit (kernels compile again next time; set WARP_CACHE_PATH to a writable folder to "
          f"keep them)", file=sys.stderr)


def _check_device(device):
    """--device names a device this machine has, else a SceneError (exit 2) listing those it has."""
    if device is None:
        return
    import warp as wp

    try:
        wp.get_device(device)
    except (ValueError, RuntimeError, TypeError) as e:
        have = ", ".join(d.alias for d in wp.get_devices())
        raise SceneError(f"--device {device!r} is not available here ({e}); devices: {have}") from e


def build_parser():
    p = argparse.ArgumentParser(prog="lbmdem", description="LBM-DEM permeability of granular soils (NVIDIA Warp)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="Warp version and the devices it sees")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("bench", help="benchmarks: lbm, dem, coupled, fluidization, all")
    s.add_argument("what", choices=["lbm", "dem", "coupled", "fluidization", "all"])
    s.add_argument("--cells-per-diameter", type=int, default=None,
                   help="coupled: lattice resolution of the bed (default 8; 36 on CUDA)")
    s.add_argument("--packing", default=None, help="coupled: a packing .npz to reuse (default: pack one)")
    s.add_argument("--bed", choices=["both", "frozen", "moving"], default="both",
                   help="coupled: run the frozen-bed row, the moving-bed row, or both")
    s.add_argument("--solid-boundary", default="interpolated",
                   help="coupled: the frozen bed's fluid.solid_boundary, interpolated | psm | bounce_back "
                        "(interpolated:RULE for one fluid.interpolation, e.g. interpolated:parabolic), or a comma list")
    s.add_argument("--storage", default="auto",
                   help="coupled: the frozen bed's fluid.storage, auto | lattice | fluid, or a comma list "
                        "(one frozen row each)")
    s.add_argument("--size", type=int, default=None, help="lbm: box edge in cells (default 64; 256 on CUDA)")
    s.add_argument("--steps", type=int, default=None, help="timed steps (default 20; 40 on CUDA)")
    s.add_argument("--collision", choices=["bgk", "trt"], default="trt")
    s.add_argument("--precision", choices=["fp64", "fp32", "fp16"], default="fp32")
    s.add_argument("--particles", type=int, default=None,
                   help="dem: particle count (default 10000; 1000000 on CUDA)")
    s.add_argument("--grains", type=int, default=None,
                   help="fluidization: grains in the bed (default 50000 on CUDA, 400 on the CPU)")
    s.add_argument("--fluid-cells-per-diameter", type=int, default=None,
                   help="fluidization: lattice resolution of d50 (default 9 on CUDA, 6 on the CPU)")
    s.add_argument("--threads", type=int, default=None, help="CPU slab threads (default: one per core)")
    s.add_argument("--launch-sweep", default=None, metavar="BD:MR,...",
                   help="fluidization: the coupled step again with each fluid-kernel launch, BLOCK_DIM:MAX_REGISTERS "
                        "(threads a CUDA block; registers a thread, 0 the compiler's choice), one entry each in the "
                        "row's launch_sweep")
    s.add_argument("--weak", action="store_true",
                   help="lbm under mpiexec -n N: a size x size x (size N) box, a size³ block a rank (weak scaling); "
                        "default: the size³ box split over the ranks (strong scaling)")
    s.add_argument("--device", default=None)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench)

    from . import commands

    commands.add_subcommands(sub)
    return p


def main(argv=None):
    import warp as wp

    # the command line prints its own tables (and --json must be pure JSON on stdout):
    # silence Warp's start-up banner and module-load lines before anything initialises Warp
    # (Warp ≥ 1.20 uses config.log_level; config.quiet is the older switch)
    import logging

    wp.config.log_level = logging.WARNING
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        prepare_kernel_cache()
    except SceneError as e:
        print(f"lbmdem: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    init_warp(getattr(args, "device", None))
    from .distributed import world

    try:
        comm = world()
    except SceneError as e:  # several ranks started without mpi4py
        print(f"lbmdem: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    if comm is None:
        with _sigterm_as_interrupt():
            return _main(args)
    # several MPI ranks: an error is printed once (rank 0 at once, another rank after a pause in which rank 0's
    # abort, if it has the same error, ends it) and every rank stops with its exit code (MPI_Abort: a rank
    # waiting in a collective would wait forever)
    try:
        code = _main(args, quiet=comm.Get_rank() != 0)
    except BaseException:  # --debug re-raises: the traceback, then every rank stops (none waits in a collective)
        import traceback

        traceback.print_exc()
        sys.stderr.flush()
        comm.Abort(EXIT_OTHER)
        raise
    if code != EXIT_OK:
        sys.stdout.flush()
        sys.stderr.flush()
        if comm.Get_rank() != 0:  # (rank 0 prints the error and aborts first; a loaded host may start it late)
            import time

            time.sleep(5.0)
        comm.Abort(code)
    return code


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is: it ends as an interrupt does (exit 1, the run folder marked
    ``.incomplete``, its lock released, a message saying what ``--resume`` will do)."""


class _sigterm_as_interrupt:
    """Within: SIGTERM raises :class:`Terminated` (once; a second SIGTERM while it unwinds is ignored)."""

    def __enter__(self):
        import signal
        import threading

        self.previous = None
        if threading.current_thread() is threading.main_thread():
            fired = []

            def handler(signum, frame):
                if not fired:
                    fired.append(signum)
                    raise Terminated()

            self.previous = signal.signal(signal.SIGTERM, handler)
        return self

    def __exit__(self, *exc):
        import signal

        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
        return False


class _RankErr:
    """stderr of a rank other than 0: its error line waits a moment (rank 0's abort may end it first)."""

    def __init__(self, rank):
        self.rank = rank
        self.waited = False

    def write(self, text):
        import time

        if not self.waited:
            time.sleep(2.0)
            self.waited = True
        sys.__stderr__.write(f"[rank {self.rank}] {text}" if text.strip() else text)

    def flush(self):
        sys.__stderr__.flush()


def _main(args, quiet=False):
    err = sys.stderr
    if quiet:
        from .distributed import world

        err = _RankErr(world().Get_rank())
    try:
        _check_device(getattr(args, "device", None))
        return args.func(args)
    except SceneError as e:
        if args.debug:
            raise
        print(f"lbmdem: error: {e}", file=err)
        return EXIT_INPUT
    except StabilityError as e:
        if args.debug:
            raise
        print(f"lbmdem: numerical instability: {e}\nlbmdem: to make it stable: {e.remedy()}", file=err)
        return EXIT_UNSTABLE
    except LbmDemError as e:
        if args.debug:
            raise
        print(f"lbmdem: error: {e}", file=err)
        return EXIT_OTHER
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (Terminated)
        # on its own line (a progress bar may hold the current one); a run says what --resume will do
        what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        note = getattr(e, "resume_note", None)
        if note is None and args.command == "run":
            note = ("`lbmdem run ... --resume` with the same --out continues a run that had started (from its newest "
                    "checkpoint, or from step 0 where none was written)")
        print(f"\nlbmdem: {what}" + (f"; {note}" if note else ""), file=err)
        return EXIT_OTHER
    except OSError as e:  # the disk or the folder failed under a run (full, turned read-only, removed)
        if args.debug:
            raise
        where = f" '{e.filename}'" if e.filename else ""
        print(f"lbmdem: error: cannot read or write{where}: {e.strerror or e}. Files written before stay as they "
              f"are (each is written whole or not at all); a run can continue with --resume once the folder is "
              f"writable", file=err)
        return EXIT_OTHER
    except Exception as e:  # a defect of this program: say so, without a traceback unless --debug
        if args.debug:
            raise
        print(f"lbmdem: internal error: {type(e).__name__}: {e} (please report it; --debug shows the traceback)",
              file=err)
        return EXIT_OTHER


if __name__ == "__main__":
    sys.exit(main())
