"""Checks of the lattice split over MPI ranks (warp_lbmdem.distributed), run under mpiexec by
tests/test_distributed.py:

    mpiexec -n N python tests/mpi_check.py CASE OUT.json [ARGS ...]

Every rank computes its comparison against the one-rank reference (built in the same process: the
whole lattice and its FluidSolver, or a Simulation(comm=None)); rank 0 writes OUT.json with
``{"case", "size", "args", "ranks": [per-rank dict, ...]}`` (comm.gather).  An unexpected error on
any rank prints its traceback and aborts every rank (exit status != 0, no OUT.json).

Cases
  duct [PREC]                  Poiseuille duct, body force along the periodic x, walls in y and z.
  bed SPEC [SPEC ...]          random frozen spheres between Zou-He pressure faces in z; SPEC is
                               PREC:STORAGE[:INTERP[:THREADS[:overlap|serial]]], e.g. fp32:lattice.
  ring [SPEC ...]              fully periodic box, spheres anywhere (some across the z seam), body
                               force along z: the ranks form a ring.
  sim PACKING [KEY=VALUE ...]  Simulation of scene "default" from the packing file, against one rank.
  sphere_array [KEY=VALUE ...] Simulation of scene "sphere_array_sc", against one rank.
  settling_refused [KEY=VALUE]  Simulation of scene "settling_sphere" on several ranks: the SceneError it
                               raises, if any (per rank: "raised", "message").
  settling [KEY=VALUE ...]     the settling sphere (moving grain) for 40 steps: its history against one rank.
  refused SCENE [KEY=VALUE]    the SceneError, if any, of building the Simulation of SCENE on several ranks.

The environment variable LBMDEM_TEST_DEVICE (cpu, cuda:0, ...), when set, is every rank's Warp device.
"""

import json
import os
import sys
import time
import traceback

import numpy as np
import warp as wp

wp.config.quiet = True
from mpi4py import MPI  # noqa: E402

from warp_lbmdem.distributed import DistributedFluidSolver, Slab  # noqa: E402
from warp_lbmdem.errors import SceneError  # noqa: E402
from warp_lbmdem.lbm import FluidModel, FluidSolver  # noqa: E402
from warp_lbmdem.solid_links import sphere_links  # noqa: E402

SHAPE = (12, 10, 17)
STEPS = 60


# ------------------------------------------------------------------ model level
def spheres(rng, n, lo_z, hi_z, shape=SHAPE):
    nx, ny, _ = shape
    c = rng.uniform([0.0, 0.0, lo_z], [nx, ny, hi_z], size=(n, 3))
    r = rng.uniform(1.2, 2.2, n)
    return c, r


def build(kw, grains, interp, slab=None):
    """The FluidModel of kw (the whole lattice; or slab's block) with the grains' solid links."""
    m = FluidModel(**(kw if slab is None else slab.model_kwargs(kw)))
    if grains is not None:
        c, r = grains
        if slab is None:
            links = sphere_links(kw["shape"], kw["periodic"], c, r)
        else:
            k = slab.grains_near(c, r, 2.0)
            links = sphere_links(kw["shape"], kw["periodic"], c[k], r[k], block=slab.block)
        m.set_solid_links(links, interp)
    return m


def compare_model(comm, kw, grains=None, interp="cli", threads=1, overlap=True, steps=STEPS, blow_up=False):
    """Step the whole lattice (one rank) and this rank's block side by side; compare the owned layers."""
    rank, size = comm.Get_rank(), comm.Get_size()
    nx, ny, nz = kw["shape"]
    t0 = time.perf_counter()
    gm = build(kw, grains, interp)
    gs = FluidSolver(gm, threads=1)
    ga, gb = gm.state(), gm.state()
    slab = Slab(nz, size, rank, periodic_z=kw["periodic"][2])
    lm = build(kw, grains, interp, slab)
    ls = DistributedFluidSolver(lm, slab, comm, threads=threads, overlap=overlap)
    la, lb = lm.state(), lm.state()
    for s in range(steps):
        last = s == steps - 1
        gs.step(ga, gb, macro=last)
        ga, gb = gb, ga
        ls.step(la, lb, macro=last)
        la, lb = lb, la
    a, b = slab.owned_local
    G = ga.f_lattice().reshape(19, nz, ny, nx)[:, slab.z0:slab.z1]
    L = la.f_lattice().reshape(19, lm.shape[2], ny, nx)[:, a:b]
    Gr, Lr = ga.rho_numpy()[slab.z0:slab.z1], la.rho_numpy()[a:b]
    Gu, Lu = ga.velocity_numpy()[slab.z0:slab.z1], la.velocity_numpy()[a:b]
    Gs = np.zeros((nz, ny, nx), bool) if gm.solid is None else gm.solid
    Ls = np.zeros((lm.shape[2], ny, nx), bool) if lm.solid is None else lm.solid
    mass_n, mom_n = ls.totals(la)
    mass_1, mom_1 = gs.totals(ga)
    umax = ls.check(la)  # collective: the largest |u| over the ranks
    umax_1 = gs.check(ga)
    diff = np.abs(G.astype(np.float64) - L.astype(np.float64))
    out = {
        "rank": rank, "layers": [slab.z0, slab.z1], "local_nz": slab.local_nz, "below": slab.below,
        "above": slab.above, "precision": kw["precision"], "storage": kw.get("storage", "lattice"),
        "interpolation": interp if grains is not None else None, "threads": threads, "overlap": overlap,
        "steps": steps, "f_identical": bool(np.array_equal(G, L)), "f_max_abs_diff": float(diff.max()),
        "f_cells_differing": int(np.count_nonzero(diff.max(axis=0))),
        "f_owned_nonzero": int(np.count_nonzero(L)),
        "rho_identical": bool(np.array_equal(Gr, Lr)), "u_identical": bool(np.array_equal(Gu, Lu)),
        "solid_identical": bool(np.array_equal(Gs[slab.z0:slab.z1], Ls[a:b])),
        "solid_owned": int(np.count_nonzero(Ls[a:b])),
        "mass_ranks": mass_n, "mass_one_rank": mass_1, "mass_diff": mass_n - mass_1,
        "momentum_ranks": [float(v) for v in mom_n], "momentum_one_rank": [float(v) for v in mom_1],
        "u_max_ranks": float(umax), "u_max_one_rank": float(umax_1), "u_max_owned": float(np.max(np.linalg.norm(Lu, axis=-1))),
        "halo_path": ls.exchange.path, "halo_bytes_per_step": int(ls.exchange.bytes_per_step),
        "seconds": time.perf_counter() - t0,
    }
    if blow_up:
        out["blow_up"] = stability_guard(comm, ls, la, slab)
    ls.close()
    gs.close()
    return out


def stability_guard(comm, ls, state, slab):
    """The last rank's block blows up at one cell: every rank raises, naming that cell in global coordinates."""
    from warp_lbmdem.errors import StabilityError

    cell = None
    if comm.Get_rank() == comm.Get_size() - 1:
        nx, ny, _ = ls.model.shape
        x, y, zl = 3, 4, slab.owned_local[0] + 1
        u = state.u.numpy()
        u[(zl * ny + y) * nx + x] = (0.5, 0.0, 0.0)
        state.u.assign(u)
        cell = [x, y, slab.z0 + 1]
    cell = comm.bcast(cell, root=comm.Get_size() - 1)
    try:
        ls.check(state, step=7)
    except StabilityError as e:
        return {"raised": True, "message": str(e), "cell": list(e.cell) if e.cell is not None else None,
                "expected_cell": cell}
    return {"raised": False, "message": None, "cell": None, "expected_cell": cell}


def case_duct(comm, args):
    prec = args[0] if args else "fp32"
    kw = dict(shape=SHAPE, tau=0.8, precision=prec, periodic=(True, False, False), body_force=(1e-5, 0.0, 0.0))
    return [compare_model(comm, kw, blow_up=True)]


def bed_grains():
    return spheres(np.random.default_rng(3), 14, 2.5, SHAPE[2] - 2.5)


def case_bed(comm, args):
    out = []
    grains = bed_grains()
    for spec in args or ["fp32:lattice"]:
        p = spec.split(":")
        prec, storage = p[0], p[1] if len(p) > 1 else "lattice"
        interp = p[2] if len(p) > 2 else "cli"
        threads = int(p[3]) if len(p) > 3 else 1
        overlap = (p[4] if len(p) > 4 else "overlap") == "overlap"
        kw = dict(shape=SHAPE, tau=0.8, precision=prec, periodic=(True, True, False), bc_axis=2, bc_low="pressure",
                  bc_high="pressure", rho_low=1.005, rho_high=0.995, storage=storage)
        r = compare_model(comm, kw, grains, interp, threads=threads, overlap=overlap)
        r["spec"] = spec
        out.append(r)
    return out


def ring_grains():
    rng = np.random.default_rng(5)
    c, r = spheres(rng, 12, 0.0, SHAPE[2])
    # two more across the periodic z seam, one from each side
    c = np.vstack([c, [[3.5, 4.2, 0.4], [8.3, 6.1, SHAPE[2] - 0.6]]])
    r = np.concatenate([r, [1.9, 1.7]])
    return c, r


def case_ring(comm, args):
    c, r = ring_grains()
    out = []
    for spec in args or ["fp32:lattice"]:
        p = spec.split(":")
        prec, storage = p[0], p[1] if len(p) > 1 else "lattice"
        kw = dict(shape=SHAPE, tau=0.8, precision=prec, periodic=(True, True, True), body_force=(0.0, 0.0, 2e-5),
                  storage=storage)
        res = compare_model(comm, kw, (c, r), "cli")
        res["spec"] = spec
        res["grains_across_seam"] = int(np.count_nonzero((c[:, 2] - r < 0) | (c[:, 2] + r > SHAPE[2])))
        out.append(res)
    return out


# ------------------------------------------------------------------ simulation level
RESULT_KEYS = ("k_m_s", "discharge_velocity_m_s", "pressure_drop_pa", "porosity", "steps")


def compare_sim(comm, scene, packing=None):
    from warp_lbmdem.simulation import Simulation

    t0 = time.perf_counter()
    ref = Simulation(scene, packing=packing, comm=None).run()
    t1 = time.perf_counter()
    sim = Simulation(scene, packing=packing)  # comm="auto": MPI.COMM_WORLD under mpiexec
    res = sim.run()
    t2 = time.perf_counter()
    out = {"rank": comm.Get_rank(), "one_rank": {k: getattr(ref, k) for k in RESULT_KEYS},
           "ranks": {k: getattr(res, k) for k in RESULT_KEYS},
           "history_one_rank": ref.history.get("k_m_s"), "history_ranks": res.history.get("k_m_s"),
           "mpi": res.extra.get("mpi"), "mpi_one_rank": ref.extra.get("mpi"),
           "cut_links": [ref.extra.get("cut_links"), res.extra.get("cut_links")],
           "lattice_shape": res.extra.get("lattice_shape"), "slab": sim.slab.describe() if sim.slab else None,
           "seconds_one_rank": t1 - t0, "seconds_ranks": t2 - t1}
    out["same"] = {k: out["one_rank"][k] == out["ranks"][k] for k in RESULT_KEYS}
    return out


def case_sim(comm, args):
    from warp_lbmdem.scene import load_scene

    pk, extra = args[0], list(args[1:])
    ov = ["domain.cells_per_diameter=5", "run.max_steps=200", "run.min_steps=200", "run.check_interval=100",
          "run.output_frames=0", "particles.source=file", f"particles.file={pk}"] + extra
    return [compare_sim(comm, load_scene("default", overrides=ov))]


def case_sphere_array(comm, args):
    from warp_lbmdem.scene import load_scene

    ov = ["fluid.solid_boundary=interpolated", "domain.cells_per_diameter=8", "run.max_steps=200",
          "run.min_steps=200", "run.check_interval=100", "run.output_frames=0"] + list(args)
    return [compare_sim(comm, load_scene("sphere_array_sc", overrides=ov))]


def refused(comm, name, overrides=()):
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    out = {"rank": comm.Get_rank(), "raised": None, "message": None}
    try:
        Simulation(load_scene(name, overrides=list(overrides)))
    except SceneError as e:
        out["raised"], out["message"] = type(e).__name__, str(e)
    return out


def case_refused(comm, args):
    return [refused(comm, args[0], args[1:])]


def case_settling_refused(comm, args):
    return [refused(comm, "settling_sphere", args)]


def case_settling(comm, args):
    """A moving sphere (partially saturated cells, DEM) in a closed box: the ranks' trajectory is one rank's."""
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    ov = ["domain.cells_per_diameter=5", "run.max_steps=40", "run.min_steps=0", "run.check_interval=20",
          "run.output_frames=0", "fluid.density_kg_m3=962", "fluid.kinematic_viscosity_m2_s=1.175e-4"] + list(args)
    sc = load_scene("settling_sphere", overrides=ov)  # (E3's oil: Ma < 0.1 at 5 cells/d)
    t0 = time.perf_counter()
    ref = Simulation(sc, comm=None).run()
    t1 = time.perf_counter()
    sim = Simulation(sc)
    res = sim.run()
    t2 = time.perf_counter()
    keys = sorted(k for k in ref.history if k in res.history)
    return [{"rank": comm.Get_rank(), "history_keys": keys,
             "history_one_rank": {k: ref.history[k] for k in keys}, "history_ranks": {k: res.history[k] for k in keys},
             "same": {k: ref.history[k] == res.history[k] for k in keys}, "steps": [ref.steps, res.steps],
             "mpi": res.extra.get("mpi"), "seconds_one_rank": t1 - t0, "seconds_ranks": t2 - t1}]


CASES = {"duct": case_duct, "bed": case_bed, "ring": case_ring, "sim": case_sim, "sphere_array": case_sphere_array,
         "settling_refused": case_settling_refused, "settling": case_settling, "refused": case_refused}


def main(argv):
    comm = MPI.COMM_WORLD
    if os.environ.get("LBMDEM_TEST_DEVICE"):  # the test's --device: every rank on that device
        wp.set_device(os.environ["LBMDEM_TEST_DEVICE"])
    if len(argv) < 2 or argv[0] not in CASES:
        if comm.Get_rank() == 0:
            print(f"usage: mpiexec -n N python {__file__} CASE OUT.json [ARGS]; CASE one of {sorted(CASES)}",
                  file=sys.stderr)
        return 2
    case, out, args = argv[0], argv[1], argv[2:]
    t0 = time.perf_counter()
    try:
        results = CASES[case](comm, args)
    except Exception:
        sys.stderr.write(f"[rank {comm.Get_rank()}] {case} failed:\n{traceback.format_exc()}")
        sys.stderr.flush()
        comm.Abort(1)
    per_rank = comm.gather({"rank": comm.Get_rank(), "results": results, "seconds": time.perf_counter() - t0},
                           root=0)
    if comm.Get_rank() == 0:
        with open(out, "w") as fh:
            json.dump({"case": case, "size": comm.Get_size(), "args": args, "ranks": per_rank}, fh, indent=1,
                      default=float)
    comm.Barrier()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
