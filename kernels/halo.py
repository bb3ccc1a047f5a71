"""Halo exchange of a lattice split in z-slabs over MPI ranks (warp_lbmdem.distributed).

A pull step of a cell on a block's first or last layer reads, from the neighbour block's layer
next to it, only the populations that cross the face: the five with e_z = +1 coming up from
below, the five with e_z = -1 coming down from above.  A layer's columns of f are contiguous (its
cells, or with fluid storage its fluid cells, in lattice order): ``pack_columns`` copies the five
rows of columns [col0, col0 + n) into one contiguous (5, n) buffer that a single MPI message
carries; ``unpack_columns`` writes a received buffer into the halo layer's columns.
"""

from typing import Any

import warp as wp


@wp.kernel
def pack_columns(f: wp.array2d(dtype=Any), dirs: wp.array(dtype=wp.int32), col0: int, buf: wp.array2d(dtype=Any)):
    k, i = wp.tid()
    buf[k, i] = f[dirs[k], col0 + i]


@wp.kernel
def unpack_columns(buf: wp.array2d(dtype=Any), dirs: wp.array(dtype=wp.int32), col0: int, f: wp.array2d(dtype=Any)):
    k, i = wp.tid()
    f[dirs[k], col0 + i] = buf[k, i]
