"""Registers, spills and SASS instruction count of the fluid kernel's configurations, on a
machine without a GPU (docs/performance.md and docs/kernel_operators.md quote them).

Warp compiles each StepConfig to sm_90 PTX (``wp.compile_aot_module``, NVRTC); ``ptxas`` (CUDA
toolkit, on PATH) assembles it and reports registers and spills; the instruction count is the
kernel's .text section size / 16 bytes (one sm_90 instruction).  That count is static: every
branch of the kernel counted once.  NVRTC may emit a newer PTX ISA version than the local
ptxas reads; the header is lowered to ``--ptx-version`` (default 9.0), which this kernel's PTX
does not depend on.

    python tools/kernel_sass.py [variant ...]      # variants: see VARIANTS below
"""
import argparse
import os
import struct
import subprocess
import tempfile

import warp as wp

wp.config.log_level = wp.LOG_WARNING
from warp_lbmdem.kernels.collide_stream import StepConfig, make_step_kernel  # noqa: E402

BED = dict(periodic=(True, True, False), bc_axis=2, bc_low="pressure", bc_high="pressure")
BOX = dict(periodic=(True, True, True), bc_axis=-1, bc_low="none", bc_high="none")
VARIANTS = {
    "empty_fp32": dict(BOX),
    "empty_fp16": dict(BOX, precision="fp16"),
    "empty_fp16_nearest": dict(BOX, precision="fp16", fp16_rounding="nearest"),
    "empty_fp64": dict(BOX, precision="fp64"),
    "frozen": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True, compact=True),
    "frozen_lattice": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True),
    "frozen_slots": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True, compact=True,
                         bounce_slots=True),
    "frozen_lattice_slots": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True,
                                 bounce_slots=True),
    "frozen_slots_64regs": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True,
                                compact=True, bounce_slots=True, max_registers=64),
    "frozen_fluid_storage": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True,
                                 fluid_storage=True),
    "frozen_fluid_storage_fp16": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True,
                                      fluid_storage=True, precision="fp16"),
    "moving": dict(BED, psm=True, moving_solid=True),
    # sharp frozen grains (fluid.solid_boundary): solid nodes only, half-way or interpolated links
    "sharp_bounce_back": dict(BED, solid=True, mask=True),
    "sharp_cli": dict(BED, solid=True, mask=True, interpolation="cli"),
    "sharp_linear": dict(BED, solid=True, mask=True, interpolation="linear"),
    "sharp_cli_fluid_storage": dict(BED, solid=True, mask=True, interpolation="cli", fluid_storage=True),
    "sharp_bounce_back_fluid_storage": dict(BED, solid=True, mask=True, fluid_storage=True),
    "sharp_cli_fp16": dict(BED, solid=True, mask=True, interpolation="cli", precision="fp16"),
    "frozen_64regs": dict(BED, solid=True, psm=True, fixed_grains=True, exchange=False, mask=True, max_registers=64),
    # operators the variants above leave out (docs/kernel_operators.md): BGK, Guo forcing, the
    # macroscopic output, a velocity face, the PSM momentum exchange of grains at rest, a sphere array
    "empty_bgk": dict(BOX, collision="bgk"),
    "empty_force_macro": dict(BOX, force=True, macro=True),
    "inlet_velocity_fp16": dict(BED, bc_low="velocity", precision="fp16"),
    "psm_array_exchange": dict(BOX, solid=True, psm=True, fixed_grains=True, mask=True, force=True),
    "psm_array_source_eps": dict(BOX, solid=True, psm=True, fixed_grains=True, mask=True, force=True,
                                 psm_omega="source", psm_weighting="epsilon"),
    "sharp_cli_force_bgk": dict(BOX, solid=True, mask=True, interpolation="cli", force=True, collision="bgk"),
    "moving_macro_source": dict(BED, psm=True, moving_solid=True, macro=True, psm_omega="source"),
}


def text_instructions(cubin):
    """Instructions in the cubin's .text.* sections (ELF64 section headers)."""
    b = open(cubin, "rb").read()
    shoff, = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]
    names = secs[shstrndx][4]
    total = 0
    for s in secs:
        name = b[names + s[0]: b.index(b"\0", names + s[0])].decode()
        if name.startswith(".text."):
            total += s[5] // 16
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="*", help=f"any of {', '.join(VARIANTS)} (default: all)")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--ptx-version", default="9.0")
    ap.add_argument("--wide", dest="flat", action="store_false",
                    help="2-D population indexing (lattices of 2^31 / 19 cells or more) instead of the flat view")
    a = ap.parse_args()
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    wp.init()
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.variants or VARIANTS:
            kernel = make_step_kernel(StepConfig(**{"flat_index": a.flat, **VARIANTS[name]}))
            d = os.path.join(tmp, name)
            ptx = str(wp.compile_aot_module(kernel.module, arch=a.arch, module_dir=d, use_ptx=True)[0])
            lines = open(ptx).read().splitlines()
            lines = [f".version {a.ptx_version}" if ln.startswith(".version") else ln for ln in lines]
            fixed = os.path.join(d, "k.ptx")
            open(fixed, "w").write("\n".join(lines) + "\n")
            cubin = os.path.join(d, "k.cubin")
            r = subprocess.run(["ptxas", f"-arch=sm_{a.arch}", "-v", fixed, "-o", cubin], capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"ptxas failed for {name}:\n{r.stderr}")
            info = " | ".join(ln.split(":", 2)[-1].strip() for ln in r.stderr.splitlines() if "Used" in ln or "spill" in ln)
            print(f"{name:20s} {text_instructions(cubin):6d} SASS instructions | {info}")


if __name__ == "__main__":
    main()
