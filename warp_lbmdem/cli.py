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


def _cmd_bench(args):
    from . import bench

    rows = []
    what = args.what
    if what in ("lbm", "all"):
        precisions = [args.precision] if what == "lbm" else ["fp32", "fp16", "fp64"]
        for p in precisions:
            rows.append(bench.bench_lbm(size=args.size, steps=args.steps, collision=args.collision, precision=p,
                                        device=args.device, threads=args.threads))
    if what in ("dem", "all"):
        from .bench_dem import bench_dem

        rows.append(bench_dem(args.particles, device=args.device))
    if what in ("coupled", "all"):
        rows.extend(bench.bench_coupled(cells_per_diameter=args.cells_per_diameter, steps=args.steps,
                                        device=args.device, packing=args.packing, bed=args.bed))
    if what in ("fluidization", "all"):
        import warp as wp

        # the realistic size on a GPU (50 k grains, 9 cells/d50: ~37 M cells); CPU-sized otherwise
        cuda = wp.get_device(args.device).is_cuda
        grains = args.grains if args.grains is not None else (50_000 if cuda else 400)
        cpd = args.fluid_cells_per_diameter if args.fluid_cells_per_diameter else (9 if cuda else 6)
        rows.append(bench.bench_fluidization(grains=grains, cells_per_diameter=cpd, steps=args.steps,
                                             device=args.device))
    if args.json:
        print(json.dumps(rows if len(rows) > 1 else rows[0], indent=2, default=float))
    else:
        print(bench.format_table(rows))
    return EXIT_OK


def build_parser():
    p = argparse.ArgumentParser(prog="lbmdem", description="LBM-DEM permeability of granular soils (NVIDIA Warp)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="Warp version and the devices it sees")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("bench", help="benchmarks: lbm, dem, coupled, fluidization, all")
    s.add_argument("what", choices=["lbm", "dem", "coupled", "fluidization", "all"])
    s.add_argument("--cells-per-diameter", type=int, default=8, help="coupled: lattice resolution of the bed")
    s.add_argument("--packing", default=None, help="coupled: a packing .npz to reuse (default: pack one)")
    s.add_argument("--bed", choices=["both", "frozen", "moving"], default="both",
                   help="coupled: run the frozen-bed row, the moving-bed row, or both")
    s.add_argument("--size", type=int, default=64, help="lbm: box edge in cells")
    s.add_argument("--steps", type=int, default=20)
    s.add_argument("--collision", choices=["bgk", "trt"], default="trt")
    s.add_argument("--precision", choices=["fp64", "fp32", "fp16"], default="fp32")
    s.add_argument("--particles", type=int, default=10000, help="dem: particle count")
    s.add_argument("--grains", type=int, default=None,
                   help="fluidization: grains in the bed (default 50000 on CUDA, 400 on the CPU)")
    s.add_argument("--fluid-cells-per-diameter", type=int, default=None,
                   help="fluidization: lattice resolution of d50 (default 9 on CUDA, 6 on the CPU)")
    s.add_argument("--threads", type=int, default=None, help="CPU slab threads (default: one per core)")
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
        return args.func(args)
    except SceneError as e:
        if args.debug:
            raise
        print(f"lbmdem: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except StabilityError as e:
        if args.debug:
            raise
        print(f"lbmdem: numerical instability: {e}", file=sys.stderr)
        return EXIT_UNSTABLE
    except LbmDemError as e:
        if args.debug:
            raise
        print(f"lbmdem: error: {e}", file=sys.stderr)
        return EXIT_OTHER
    except KeyboardInterrupt:
        print("lbmdem: interrupted", file=sys.stderr)
        return EXIT_OTHER


if __name__ == "__main__":
    sys.exit(main())
