"""Sharp solid boundaries of spheres that do not move: which cells are solid, and where each cut
link meets the sphere surface.

Lattice units: cell (i, j, k) has its node at the centre (i + ½, j + ½, k + ½); grain positions and
radii are in cells.  A cell is solid when its node lies inside a grain.  A *cut link* joins a fluid
node x_f to the solid node x_f − e_q that the pull of direction q reads from; its wall distance is

    q_w = |x_f − x_w| / |e_q|,  x_w the first point of the segment x_f → x_f − e_q inside any grain,

so 0 < q_w ≤ 1 (½ is the half-way bounce-back wall).  Both kernels run one thread per
(grain, cell of its bounding box), like the voxeliser (:mod:`.voxelize`).
"""

import warp as wp

from .voxelize import box_cell

@wp.func
def block_cell(b: wp.vec4i, nx: int, ny: int, nz: int, pz: int, z_off: int, nz_block: int) -> int:
    """The index in a block of nz_block z-layers from layer z_off of the lattice cell ``box_cell`` found
    (-1 outside the block).  The node's coordinates stay the whole lattice's, so a block's solid nodes
    and wall distances are bit for bit the whole lattice's."""
    if b[3] < 0:
        return -1
    k = b[3] / (nx * ny)
    kb = k - z_off
    if pz != 0:
        kb = kb % nz
        if kb < 0:
            kb = kb + nz
    if kb < 0 or kb >= nz_block:
        return -1
    return b[3] - k * nx * ny + kb * nx * ny


# the link kernel visits the cells within r + LINK_REACH of a centre: a D3Q19 link is at most √2 long
LINK_REACH = 1.5


@wp.kernel(enable_backward=False)
def mark_centres_inside(
    pos: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    span: int,
    z_off: int,
    nz_block: int,
    flags: wp.array(dtype=wp.uint8),
):
    """flags[cell] = 1 where the cell's node lies inside grain p (strictly: |x − c| < r).

    (nx, ny, nz, periodic) are the whole lattice's; the flags are those of the block of nz_block
    layers from layer z_off (the whole lattice: 0 and nz), indexed in the block."""
    p, t = wp.tid()
    c = pos[p]
    r = radius[p]
    b = box_cell(c, r, t, span, nx, ny, nz, px, py, pz)
    cell = block_cell(b, nx, ny, nz, pz, z_off, nz_block)
    if cell < 0:
        return
    d = wp.vec3(float(b[0]) + 0.5, float(b[1]) + 0.5, float(b[2]) + 0.5) - c
    if wp.dot(d, d) < r * r:
        flags[cell] = wp.uint8(1)


@wp.kernel(enable_backward=False)
def cut_link_distances(
    pos: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    nx: int,
    ny: int,
    nz: int,
    px: int,
    py: int,
    pz: int,
    span: int,
    z_off: int,
    nz_block: int,
    link_mask: wp.array(dtype=wp.uint32),
    link_base: wp.array(dtype=wp.int32),
    src_offsets: wp.array(dtype=wp.vec3i),
    q_wall: wp.array(dtype=float),
):
    """For every cut link of a fluid cell near grain p, the entry of the link into p:
    q_wall[link] = min(q_wall[link], t) with x_f − t e_q on p's surface, 0 ≤ t ≤ 1.

    link_mask: bit 0 the cell is solid, bit q the node x − e_q is solid (``build_link_mask``);
    link_base[cell]: index of the cell's first cut link; its links follow in ascending q.
    src_offsets[q] = −e_q.  q_wall starts above 1 (no grain met yet)."""
    p, t = wp.tid()
    c = pos[p]
    r = radius[p]
    b = box_cell(c, r + LINK_REACH, t, span, nx, ny, nz, px, py, pz)
    cell = block_cell(b, nx, ny, nz, pz, z_off, nz_block)
    if cell < 0:
        return
    m = link_mask[cell]
    if (m & wp.uint32(1)) != wp.uint32(0) or m == wp.uint32(0):
        return
    x0 = wp.vec3(float(b[0]) + 0.5, float(b[1]) + 0.5, float(b[2]) + 0.5) - c
    cc = wp.dot(x0, x0) - r * r
    if cc <= 0.0:
        return  # (a fluid node is outside every grain)
    base = link_base[cell]
    k = int(0)
    for q in range(1, 19):
        if (m & (wp.uint32(1) << wp.uint32(q))) != wp.uint32(0):
            o = src_offsets[q]
            d = wp.vec3(float(o[0]), float(o[1]), float(o[2]))
            a = wp.dot(d, d)
            bb = 2.0 * wp.dot(x0, d)
            disc = bb * bb - 4.0 * a * cc
            if disc >= 0.0:
                t1 = (-bb - wp.sqrt(disc)) / (2.0 * a)
                if t1 >= 0.0 and t1 <= 1.0:
                    wp.atomic_min(q_wall, base + k, t1)
            k += 1
