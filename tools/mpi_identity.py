"""Populations of a lattice split over MPI ranks against one rank, bit for bit (run under mpiexec).

usage: mpiexec -n N python tools/mpi_identity.py CASE [PRECISION] [STORAGE] [THREADS] [DEVICE]
CASE: duct (walls, body force) | bed (pressure faces, spheres, linear links) | bedcli (CLI links) |
ring (periodic z, spheres, body force).  Every rank prints whether its owned layers equal the one-rank run's.
"""
import sys

import numpy as np
import warp as wp

wp.config.quiet = True
wp.init()
from mpi4py import MPI
from warp_lbmdem.lbm import FluidModel, FluidSolver
from warp_lbmdem.distributed import Slab, DistributedFluidSolver
from warp_lbmdem.solid_links import sphere_links
comm = MPI.COMM_WORLD; r, n = comm.rank, comm.size
case = sys.argv[1]; prec = sys.argv[2] if len(sys.argv) > 2 else "fp32"; storage = sys.argv[3] if len(sys.argv) > 3 else "lattice"
device = sys.argv[5] if len(sys.argv) > 5 else "cpu"
wp.set_device(device)
rng = np.random.default_rng(3)
nx, ny, nz = 12, 10, 17
if case == "duct":
    kw = dict(shape=(nx, ny, nz), tau=0.8, precision=prec, periodic=(True, False, False), body_force=(1e-5, 0, 0))
    links = None
elif case in ("bed", "bedcli", "ring"):
    cen = rng.uniform([0, 0, 2], [nx, ny, nz - 2], size=(14, 3)); rad = rng.uniform(1.2, 2.2, 14)
    per = (True, True, case == "ring")
    if case == "ring":
        cen = rng.uniform([0, 0, 0], [nx, ny, nz], size=(14, 3))
        kw = dict(shape=(nx, ny, nz), tau=0.8, precision=prec, periodic=per, body_force=(0, 0, 2e-5), storage=storage)
    else:
        kw = dict(shape=(nx, ny, nz), tau=0.8, precision=prec, periodic=per, bc_axis=2, bc_low="pressure",
                  bc_high="pressure", rho_low=1.005, rho_high=0.995, storage=storage)
    links = (cen, rad)
def build(model_kw, slab=None):
    m = FluidModel(**model_kw)
    if links is not None:
        c, rr = links
        if slab is not None:
            k = slab.grains_near(c, rr, 2.0); c, rr = c[k], rr[k]
            L = sphere_links(kw["shape"], kw["periodic"], c, rr, block=slab.block)
        else:
            L = sphere_links(m.shape, m.periodic, c, rr)
        m.set_solid_links(L, "cli" if case != "bed" else "linear")
    return m
gm = build(kw)
gs = FluidSolver(gm, threads=1)
a, b = gm.state(), gm.state()
slab = Slab(nz, n, r, periodic_z=kw["periodic"][2])
lm = build(slab.model_kwargs(kw), slab)
ls = DistributedFluidSolver(lm, slab, comm, threads=int(sys.argv[4]) if len(sys.argv) > 4 else 1)
la, lb = lm.state(), lm.state()
steps = 60
for s in range(steps):
    gs.step(a, b, macro=(s == steps - 1)); a, b = b, a
    ls.step(la, lb, macro=(s == steps - 1)); la, lb = lb, la
G = a.f_lattice().reshape(19, nz, ny, nx)[:, slab.z0:slab.z1]
L = la.f_lattice().reshape(19, lm.shape[2], ny, nx)[:, slab.owned_local[0]:slab.owned_local[1]]
Gr = a.rho_numpy()[slab.z0:slab.z1]; Lr = la.rho_numpy()[slab.owned_local[0]:slab.owned_local[1]]
ok = np.array_equal(G, L) and np.array_equal(Gr, Lr)
mt = ls.totals(la); mg = gs.totals(a)
print(case, prec, storage, "rank", r, "layers", slab.z0, slab.z1, "identical", ok, "maxdiff", float(np.max(np.abs(G.astype(float)-L))), "mass", mt[0], mg[0], "path", ls.exchange.path, flush=True)
