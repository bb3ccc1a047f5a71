"""Solid fraction of spheres on the lattice, kept per particle (partially saturated cells).

Lattice units: cell (i, j, k) covers [i, i+1] × [j, j+1] × [k, k+1]; particle positions
and radii are in cells.  The fraction ε of a cell covered by a sphere is exact (0 or 1)
for cells wholly outside or inside it, and sub-sampled on an n³ grid of points for the
cells its surface cuts.

Building the compact list of partially saturated cells takes three launches over the
particles (atomics; not slab-split):

1. ``mark_cells``: every cell a sphere may touch gets counted;
2. ``assign_entries`` (over cells that were touched): one entry of the compact list each;
3. ``fill_entries``: each particle writes its ε into a free slot of its cells' entries.

``clear_entries`` undoes exactly the cells of the previous list (incremental update of a
moving bed: the full lattice is never swept).
"""

import numpy as np
import warp as wp


@wp.func
def wrap_min_image(d: float, n: int, periodic: int) -> float:
    if periodic != 0:
        h = 0.5 * float(n)
        if d > h:
            d = d - float(n)
        if d < -h:
            d = d + float(n)
    return d


@wp.func
def wrap_index(i: int, n: int, periodic: int) -> int:
    if periodic != 0:
        if i < 0:
            i = i + n
        if i >= n:
            i = i - n
        return i
    if i < 0 or i >= n:
        return -1
    return i


@wp.func
def cell_touches(cx: float, cy: float, cz: float, r: float) -> bool:
    """Does the unit cell with lower corner (cx, cy, cz) (relative to the centre) reach into the sphere?"""
    nx = wp.max(wp.max(cx, -(cx + 1.0)), 0.0)
    ny = wp.max(wp.max(cy, -(cy + 1.0)), 0.0)
    nz = wp.max(wp.max(cz, -(cz + 1.0)), 0.0)
    return nx * nx + ny * ny + nz * nz < r * r


@wp.func
def cell_fraction(cx: float, cy: float, cz: float, r: float, samples: int) -> float:
    """Fraction of the unit cell with lower corner at (cx, cy, cz) relative to the sphere centre."""
    # nearest and farthest points of the cell from the centre
    nx = wp.max(wp.max(cx, -(cx + 1.0)), 0.0)
    ny = wp.max(wp.max(cy, -(cy + 1.0)), 0.0)
    nz = wp.max(wp.max(cz, -(cz + 1.0)), 0.0)
    if nx * nx + ny * ny + nz * nz >= r * r:
        return 0.0
    fx = wp.max(wp.abs(cx), wp.abs(cx + 1.0))
    fy = wp.max(wp.abs(cy), wp.abs(cy + 1.0))
    fz = wp.max(wp.abs(cz), wp.abs(cz + 1.0))
    if fx * fx + fy * fy + fz * fz <= r * r:
        return 1.0
    inside = int(0)
    h = 1.0 / float(samples)
    r2 = r * r
    for a in range(samples):
        x = cx + (float(a) + 0.5) * h
        for b in range(samples):
            y = cy + (float(b) + 0.5) * h
            for c in range(samples):
                z = cz + (float(c) + 0.5) * h
                if x * x + y * y + z * z <= r2:
                    inside += 1
    return float(inside) / float(samples * samples * samples)


@wp.func
def box_cell(c: wp.vec3, r: float, t: int, span: int, nx: int, ny: int, nz: int, px: int, py: int,
             pz: int) -> wp.vec4i:
    """Cell t of the span³ block that starts at the cell holding c − r: (i, j, k) unwrapped and
    the wrapped cell index, the index -1 past the sphere's bounding box or off a non-periodic edge."""
    di = t % span
    dj = (t / span) % span
    dk = t / (span * span)
    i = int(wp.floor(c[0] - r)) + di
    j = int(wp.floor(c[1] - r)) + dj
    k = int(wp.floor(c[2] - r)) + dk
    cell = int(-1)
    if i <= int(wp.floor(c[0] + r)) and j <= int(wp.floor(c[1] + r)) and k <= int(wp.floor(c[2] + r)):
        ii = wrap_index(i, nx, px)
        jj = wrap_index(j, ny, py)
        kk = wrap_index(k, nz, pz)
        if ii >= 0 and jj >= 0 and kk >= 0:
            cell = (kk * ny + jj) * nx + ii
    return wp.vec4i(i, j, k, cell)


def box_span(max_radius):
    """Cells per axis that a sphere of radius ≤ max_radius (lattice units) can touch."""
    return int(np.floor(2.0 * float(max_radius))) + 2


# The voxelisation kernels run one thread per (grain, cell of its bounding box), launched as
# (grains, span³): a few large grains (a settling sphere, a bed at 36 cells/d) still fill the
# device.  On the CPU the threads run in launch order, the order of a loop per grain.


@wp.kernel(enable_backward=False)
def mark_cells(
    pos: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    span: int,
    margin: float,
    cell_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """Count every cell that reaches within ``margin`` cells of a sphere (0: the cells it touches; a
    margin gives the fluid cells beside its surface an entry too, for their links' momentum)."""
    p, t = wp.tid()
    c = pos[p]
    r = radius[p] + margin
    if t == 0:
        ext = int(wp.floor(c[0] + r)) - int(wp.floor(c[0] - r))
        ext = wp.max(ext, int(wp.floor(c[1] + r)) - int(wp.floor(c[1] - r)))
        ext = wp.max(ext, int(wp.floor(c[2] + r)) - int(wp.floor(c[2] - r)))
        if ext + 1 > span:
            wp.atomic_add(overflow, 2, 1)  # a grain larger than the radius the lattice was built for
    b = box_cell(c, r, t, span, nx, ny, nz, px, py, pz)
    if b[3] >= 0:
        if cell_touches(float(b[0]) - c[0], float(b[1]) - c[1], float(b[2]) - c[2], r):
            wp.atomic_add(cell_count, b[3], 1)


@wp.kernel(enable_backward=False)
def assign_entries(
    cell_count: wp.array(dtype=wp.int32),
    capacity: int,
    n_entries: wp.array(dtype=wp.int32),
    psm_index: wp.array(dtype=wp.int32),
    psm_cell: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    cell = wp.tid()
    if cell_count[cell] > 0:
        e = wp.atomic_add(n_entries, 0, 1)
        if e < capacity:
            psm_index[cell] = e
            psm_cell[e] = cell
        else:
            wp.atomic_add(overflow, 0, 1)


@wp.kernel(enable_backward=False)
def fill_entries(
    pos: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    samples: int,
    slots: int,
    span: int,
    psm_index: wp.array(dtype=wp.int32),
    entry_fill: wp.array(dtype=wp.int32),
    psm_particle: wp.array2d(dtype=wp.int32),
    psm_eps: wp.array2d(dtype=float),
    overflow: wp.array(dtype=wp.int32),
):
    p, t = wp.tid()
    c = pos[p]
    r = radius[p]
    b = box_cell(c, r, t, span, nx, ny, nz, px, py, pz)
    if b[3] >= 0:
        eps = cell_fraction(float(b[0]) - c[0], float(b[1]) - c[1], float(b[2]) - c[2], r, samples)
        if eps > 0.0:
            e = psm_index[b[3]]
            if e >= 0:
                s = wp.atomic_add(entry_fill, e, 1)
                if s < slots:
                    psm_particle[e, s] = p
                    psm_eps[e, s] = eps
                else:
                    wp.atomic_add(overflow, 1, 1)


@wp.kernel(enable_backward=False)
def clear_entries(
    n_entries: wp.array(dtype=wp.int32),
    psm_cell: wp.array(dtype=wp.int32),
    psm_index: wp.array(dtype=wp.int32),
    cell_count: wp.array(dtype=wp.int32),
    psm_particle: wp.array2d(dtype=wp.int32),
    psm_eps: wp.array2d(dtype=float),
    entry_fill: wp.array(dtype=wp.int32),
    psm_exchange: wp.array2d(dtype=wp.vec3),
):
    e = wp.tid()
    if e < n_entries[0]:
        cell = psm_cell[e]
        if cell >= 0:
            psm_index[cell] = -1
            cell_count[cell] = 0
        psm_cell[e] = -1
    entry_fill[e] = 0
    for k in range(psm_particle.shape[1]):
        psm_particle[e, k] = -1
        psm_eps[e, k] = 0.0
        psm_exchange[e, k] = wp.vec3()


@wp.kernel(enable_backward=False)
def particles_to_lattice(
    pos_si: wp.array(dtype=wp.vec3),
    vel_si: wp.array(dtype=wp.vec3),
    omega_si: wp.array(dtype=wp.vec3),
    radius_si: wp.array(dtype=float),
    origin: wp.vec3,
    inv_dx: float,
    dt: float,
    pos_lu: wp.array(dtype=wp.vec3),
    vel_lu: wp.array(dtype=wp.vec3),
    omega_lu: wp.array(dtype=wp.vec3),
    radius_lu: wp.array(dtype=float),
):
    p = wp.tid()
    pos_lu[p] = (pos_si[p] - origin) * inv_dx
    vel_lu[p] = vel_si[p] * (dt * inv_dx)
    omega_lu[p] = omega_si[p] * dt
    radius_lu[p] = radius_si[p] * inv_dx


@wp.kernel(enable_backward=False)
def wrap_periodic_positions(
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    pos_lu: wp.array(dtype=wp.vec3),
):
    p = wp.tid()
    c = pos_lu[p]
    if px != 0:
        c[0] = c[0] - float(nx) * wp.floor(c[0] / float(nx))
    if py != 0:
        c[1] = c[1] - float(ny) * wp.floor(c[1] / float(ny))
    if pz != 0:
        c[2] = c[2] - float(nz) * wp.floor(c[2] / float(nz))
    pos_lu[p] = c


@wp.kernel(enable_backward=False)
def hydrodynamic_force(
    psm_cell: wp.array(dtype=wp.int32),
    psm_particle: wp.array2d(dtype=wp.int32),
    psm_exchange: wp.array2d(dtype=wp.vec3),
    pos_lu: wp.array(dtype=wp.vec3),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    n_entries: wp.array(dtype=wp.int32),
    chunk: int,
    force_lu: wp.array(dtype=wp.vec3),
    torque_lu: wp.array(dtype=wp.vec3),
):
    """F_p = −Σ_cells B Σ_q Ω_q e_q (the fluid gained the opposite); T_p = Σ r × F (lattice units).

    One thread sums ``chunk`` consecutive entries and adds a grain's running sum with one atomic
    when the grain changes: consecutive entries are neighbouring cells, mostly of one grain, so
    this cuts the atomics on the same few addresses by up to ``chunk``× (on an H100 the one-atomic-
    per-entry version took 6 ms of an 11.5 ms coupled step at 50 k grains, 28 M entries)."""
    t = wp.tid()
    n = n_entries[0]
    cur = int(-1)
    fa = wp.vec3(0.0)
    ta = wp.vec3(0.0)
    for i in range(chunk):
        e = t * chunk + i
        if e < n:
            cell = psm_cell[e]
            x = cell % nx
            y = (cell / nx) % ny
            z = cell / (nx * ny)
            for k in range(psm_particle.shape[1]):
                p = psm_particle[e, k]
                if p >= 0:
                    c = pos_lu[p]
                    r = wp.vec3(
                        wrap_min_image(float(x) + 0.5 - c[0], nx, px),
                        wrap_min_image(float(y) + 0.5 - c[1], ny, py),
                        wrap_min_image(float(z) + 0.5 - c[2], nz, pz),
                    )
                    f = -psm_exchange[e, k]
                    if p != cur:
                        if cur >= 0:
                            wp.atomic_add(force_lu, cur, fa)
                            wp.atomic_add(torque_lu, cur, ta)
                        cur = p
                        fa = f
                        ta = wp.cross(r, f)
                    else:
                        fa = fa + f
                        ta = ta + wp.cross(r, f)
    if cur >= 0:
        wp.atomic_add(force_lu, cur, fa)
        wp.atomic_add(torque_lu, cur, ta)


@wp.kernel(enable_backward=False)
def solid_fraction_field(
    psm_cell: wp.array(dtype=wp.int32),
    psm_particle: wp.array2d(dtype=wp.int32),
    psm_eps: wp.array2d(dtype=float),
    n_entries: wp.array(dtype=wp.int32),
    eps_out: wp.array(dtype=float),
):
    e = wp.tid()
    if e >= n_entries[0]:
        return
    cell = psm_cell[e]
    s = float(0.0)
    for k in range(psm_particle.shape[1]):
        if psm_particle[e, k] >= 0:
            s += psm_eps[e, k]
    eps_out[cell] = wp.min(s, 1.0)


@wp.kernel(enable_backward=False)
def moved_beyond(
    pos: wp.array(dtype=wp.vec3),
    pos_ref: wp.array(dtype=wp.vec3),
    box_len: wp.vec3,
    periodic: wp.vec3i,
    threshold: float,
    flag: wp.array(dtype=wp.int32),
):
    """flag[0] = 1 if some grain is farther than threshold (minimum image on periodic axes)
    from pos_ref (the caller zeroes flag; a device-side branch reads it)."""
    p = wp.tid()
    d = pos[p] - pos_ref[p]
    for a in range(3):
        if periodic[a] != 0:
            h = 0.5 * box_len[a]
            if d[a] > h:
                d[a] = d[a] - box_len[a]
            if d[a] < -h:
                d[a] = d[a] + box_len[a]
    if wp.dot(d, d) > threshold * threshold:
        flag[0] = 1


@wp.kernel(enable_backward=False)
def update_covered_flags(
    n_entries: wp.array(dtype=wp.int32),
    psm_cell: wp.array(dtype=wp.int32),
    psm_index: wp.array(dtype=wp.int32),
    psm_particle: wp.array2d(dtype=wp.int32),
    psm_eps: wp.array2d(dtype=float),
    full: float,
    centre_rule: int,
    pos: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    flags: wp.array(dtype=wp.uint8),
):
    """After a voxelisation of moving grains: a cell with Σε ≥ ``full`` (the frozen path's rule
    for bounce-back nodes) is covered, or with ``centre_rule`` a cell whose centre lies inside a
    grain (the staircase surface of Ladd's moving bounce-back), provided that each of its 18
    neighbours has an entry (the fluid beside it needs one for the link momentum; sub-sampling
    can fill a cell whose corner neighbour misses the sphere; the centre rule's voxelisation
    lists every cell within 0.75 of a surface).  Flags of collide_stream: 2 placeholder, 4 newly
    covered, 5 newly uncovered; 1 (fixed solid) is never touched.  The grain with the largest ε
    (the centre rule: the one that holds the centre deepest) goes to slot 0 (the fluid kernel
    takes the wall velocity from it)."""
    e = wp.tid()
    if e >= n_entries[0]:
        return
    cell = psm_cell[e]
    f = flags[cell]
    if f == wp.uint8(1):
        return
    x = cell % nx
    y = (cell / nx) % ny
    z = cell / (nx * ny)
    eps = float(0.0)
    big = float(-1.0e30)
    first = int(0)
    inside = int(0)
    for k in range(psm_particle.shape[1]):
        p = psm_particle[e, k]
        if p >= 0:
            eps += psm_eps[e, k]
            score = float(psm_eps[e, k])
            if centre_rule != 0:
                c = pos[p]
                dxc = wrap_min_image(float(x) + 0.5 - c[0], nx, px)
                dyc = wrap_min_image(float(y) + 0.5 - c[1], ny, py)
                dzc = wrap_min_image(float(z) + 0.5 - c[2], nz, pz)
                score = radius[p] - wp.sqrt(dxc * dxc + dyc * dyc + dzc * dzc)  # > 0: the centre is inside
                if score > 0.0:
                    inside = 1
            if score > big:
                big = score
                first = k
    covered = eps >= full
    if centre_rule != 0:
        covered = inside != 0
    if covered:
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if dx * dx + dy * dy + dz * dz > 0 and dx * dx + dy * dy + dz * dz < 3:
                        i = wrap_index(x + dx, nx, px)
                        j = wrap_index(y + dy, ny, py)
                        k2 = wrap_index(z + dz, nz, pz)
                        if i >= 0 and j >= 0 and k2 >= 0:
                            if psm_index[(k2 * ny + j) * nx + i] < 0:
                                covered = False
    if covered:
        if first != 0:
            p0 = psm_particle[e, 0]
            e0 = psm_eps[e, 0]
            psm_particle[e, 0] = psm_particle[e, first]
            psm_eps[e, 0] = psm_eps[e, first]
            psm_particle[e, first] = p0
            psm_eps[e, first] = e0
        if f == wp.uint8(0):
            flags[cell] = wp.uint8(4)
        if f == wp.uint8(5):
            flags[cell] = wp.uint8(2)  # its placeholder was not released yet
    else:
        if f == wp.uint8(2):
            flags[cell] = wp.uint8(5)
        if f == wp.uint8(4):
            flags[cell] = wp.uint8(0)  # its fluid was not swallowed yet


@wp.kernel(enable_backward=False)
def release_stale_flags(psm_index: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.uint8)):
    """Covered-cell flags of cells that left the partially saturated list (a grain moved a
    whole cell between voxelisations) go back to fluid."""
    c = wp.tid()
    f = flags[c]
    if f > wp.uint8(1) and psm_index[c] < 0:
        flags[c] = wp.uint8(0)


@wp.kernel(enable_backward=False)
def split_entry_cells(
    n_entries: wp.array(dtype=wp.int32),
    psm_cell: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.uint8),
    counts: wp.array(dtype=wp.int32),
    grain_cells: wp.array(dtype=wp.int32),
    covered_cells: wp.array(dtype=wp.int32),
):
    """After ``update_covered_flags``: the cells of the compact list in two lists for the split fluid
    step (collide_stream.StepConfig.moving_part), the placeholders (flags 2, 4) in ``covered_cells``
    and the others in ``grain_cells`` (both filled with -1 beforehand, ``counts`` zeroed).  Between
    voxelisations no cell changes list: the step turns 4 into 2 and 5 into 0 only."""
    e = wp.tid()
    if e >= n_entries[0]:
        return
    cell = psm_cell[e]
    f = flags[cell]
    if f == wp.uint8(2) or f == wp.uint8(4):
        covered_cells[wp.atomic_add(counts, 1, 1)] = cell
    else:
        grain_cells[wp.atomic_add(counts, 0, 1)] = cell
