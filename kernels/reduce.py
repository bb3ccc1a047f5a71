"""Reductions over the lattice: stability guard, totals, plane averages."""

from typing import Any

import warp as wp

from .lattice import EX, EY, EZ, Q, W


@wp.kernel(enable_backward=False)
def stability_check(
    rho: wp.array(dtype=Any),
    u: wp.array(dtype=Any),
    u_max: float,
    bad_cell: wp.array(dtype=wp.int32),
    max_speed: wp.array(dtype=wp.float32),
):
    """bad_cell[0] = smallest cell index whose ρ or u is not finite or |u| > u_max."""
    i = wp.tid()
    r = float(rho[i])
    v = u[i]
    s = float(wp.length(v))
    ok = wp.isfinite(r) and wp.isfinite(s) and r > 0.0
    if not ok or s > u_max:
        wp.atomic_min(bad_cell, 0, i)
    if ok:
        wp.atomic_max(max_speed, 0, s)


@wp.kernel(enable_backward=False)
def total_mass_momentum(
    f: wp.array2d(dtype=Any),
    flags: wp.array(dtype=wp.uint8),
    use_flags: int,
    inv_scale: wp.float64,
    out: wp.array(dtype=wp.float64),
):
    """out += (Σ ρ, Σ ρu) over fluid cells, in float64 (populations stored as (f - w) × scale)."""
    i = wp.tid()
    if use_flags != 0:
        # fluid cells: flag 0, and 4 (covered by a moving grain since the last step: its fluid
        # goes to the grain in the next step); not 1 (fixed solid), 2 (placeholder inside a
        # moving grain), 5 (a placeholder that becomes fluid in the next step)
        fl = flags[i]
        if use_flags == 2:  # with the placeholders (their mass is the fluid they swallowed)
            if fl == wp.uint8(1):
                return
        elif fl != wp.uint8(0) and fl != wp.uint8(4):
            return
    m = wp.float64(0.0)
    jx = wp.float64(0.0)
    jy = wp.float64(0.0)
    jz = wp.float64(0.0)
    for q in range(Q):
        g = wp.float64(f[q, i]) * inv_scale
        m += g + wp.float64(wp.static(W[q]))
        jx += g * wp.float64(wp.static(float(EX[q])))
        jy += g * wp.float64(wp.static(float(EY[q])))
        jz += g * wp.float64(wp.static(float(EZ[q])))
    wp.atomic_add(out, 0, m)
    wp.atomic_add(out, 1, jx)
    wp.atomic_add(out, 2, jy)
    wp.atomic_add(out, 3, jz)


@wp.kernel(enable_backward=False)
def advance_seed(seed: wp.array(dtype=wp.int32)):
    """seed = [step, dither seed]: step += 1 and the seed of the new step, step × 2654435761 mod
    (2³¹ − 1) (lbm._step_seed on the host), so graphs replay with fresh stochastic rounding."""
    step = wp.int64(seed[0]) + wp.int64(1)
    seed[0] = wp.int32(step)
    seed[1] = wp.int32((step * wp.int64(2654435761)) % wp.int64(2147483647))


@wp.kernel(enable_backward=False)
def gather_float(src: wp.array(dtype=wp.float32), index: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.float32)):
    """out[i] = src[index[i]] (a lattice field at the fluid cells of a FluidLayout)."""
    i = wp.tid()
    out[i] = src[index[i]]
