"""Stability map: τ × Mach × collision on a standard case, each run classified.

Standard case: Stokes flow through a simple cubic array of voxelised (bounce-back)
spheres — one sphere of solid fraction φ in a periodic cube of ``cells`` cells, driven by
a Guo body force along x (the bare fluid solver, :mod:`warp_lbmdem.lbm`).

Reference: the same lattice run with TRT at τ = 1, fp64, a tiny force (Ma 1e-3), to
a tight steady state.  In Stokes flow with TRT (Λ = 3/16) the velocity field per unit
g/ν does not depend on τ, so that run gives both the reference permeability
K_ref = ν U / g and the velocity field per unit g/ν.

Each (τ, Ma, collision) run uses the force that gives a peak Stokes velocity of
Ma · c_s, starts from the reference field scaled to it (so that the map tests whether a
run *stays* on the answer and whether it grows noise, not how long it takes from rest —
that is a cost, see ``lbmdem tradeoff``), and steps until the permeability is steady:
the change per check interval, times the number of intervals of the Darcy relaxation
time K_ref/ν, below ``steady_tol`` (an estimate of the distance still to go).

Classes:

* ``accurate``: steady, |K/K_ref − 1| ≤ tolerance;
* ``inaccurate``: steady, error above the tolerance (BGK's τ-dependent walls, inertia at
  high Re, compressibility at high Ma) — a wrong answer, flagged;
* ``unstable``: stopped with :class:`~warp_lbmdem.errors.StabilityError` (non-finite
  populations, ρ ≤ 0, or a speed above the package's guard, Ma 0.3 — or 1.5 × the
  target peak speed where that is higher);
* ``not converged``: stopped with :class:`~warp_lbmdem.validation.flows.ConvergenceError` (no steady
  state within ``max_steps``: unsteady flow, or too slow a relaxation).

No run ends in a silent NaN: the guard checks every interval, and a non-finite K is a
StabilityError.
"""

import csv
import io
import math
import time

import numpy as np

from ..errors import StabilityError
from ..validation.flows import ConvergenceError, sphere_mask
from ..units import CS, MA_MAX

__all__ = ["TAUS", "MACHS", "COLLISIONS", "CLASSES", "reference_case", "run_case", "classify", "stability_map",
           "write_stability", "format_table"]

TAUS = (0.5001, 0.501, 0.51, 0.55, 0.6, 0.8, 1.0, 2.0, 5.0, 10.0)
MACHS = (0.01, 0.03, 0.1, 0.2, 0.3)
COLLISIONS = ("bgk", "trt")
CLASSES = ("accurate", "inaccurate", "unstable", "not converged")


class _Case:
    def __init__(self, cells, solid_fraction):
        self.cells = int(cells)
        self.solid_fraction = float(solid_fraction)
        self.radius = self.cells * (3.0 * self.solid_fraction / (4.0 * math.pi)) ** (1.0 / 3.0)
        self.mask = sphere_mask(self.cells, self.radius)


def _permeability(state, mask, nu, g):
    rho = state.rho_numpy()
    ux = state.velocity_numpy()[..., 0]
    U = float((ux * rho)[~mask].sum() / mask.size / rho[~mask].mean())
    return nu * U / g, U


def _march(model, state_a, state_b, nu, g, mask, guard, interval, max_steps, steady_tol, relax_steps):
    from ..lbm import FluidSolver

    solver = FluidSolver(model, threads=1)
    hist = []
    steps = 0
    try:
        while steps < max_steps:
            for i in range(interval):
                solver.step(state_a, state_b, macro=(i == interval - 1))
                state_a, state_b = state_b, state_a
            steps += interval
            solver.check(state_a, step=steps, u_max=guard)
            K, U = _permeability(state_a, mask, nu, g)
            if not math.isfinite(K):
                raise StabilityError(f"permeability is not finite at step {steps}", step=steps)
            hist.append(K)
            if len(hist) >= 3:
                change = abs(hist[-1] - hist[-2]) / max(abs(K), 1e-30)
                if change * max(1.0, relax_steps / interval) < steady_tol:
                    return state_a, steps, K, U
        change = abs(hist[-1] - hist[-2]) / max(abs(hist[-1]), 1e-30) if len(hist) > 1 else float("nan")
        raise ConvergenceError(f"no steady state after {max_steps} steps (relative change of K per {interval} "
                               f"steps {change:.3g})")
    finally:
        solver.close()


def reference_case(cells=8, solid_fraction=0.216, device=None, max_steps=200000):
    """The TRT τ = 1 fp64 reference: dict(K, field per unit g/ν (u, ρ−1), peak speed per unit g/ν)."""
    from ..lbm import FluidModel

    case = _Case(cells, solid_fraction)
    tau = 1.0
    nu = (tau - 0.5) / 3.0
    g = 1e-3 * CS * nu / (case.cells**2 / 50.0)
    n = case.cells
    model = FluidModel(shape=(n, n, n), tau=tau, collision="trt", precision="fp64", solid=case.mask,
                       body_force=(g, 0.0, 0.0), device=device)
    state, steps, K, U = _march(model, model.state(), model.state(), nu, g, case.mask, guard=1.0, interval=100,
                                max_steps=max_steps, steady_tol=1e-9, relax_steps=0.0)
    u = state.velocity_numpy()
    rho = state.rho_numpy()
    scale = g / nu
    return {"K": K, "cells": n, "solid_fraction": case.solid_fraction, "radius": case.radius, "steps": steps,
            "u_per": u / scale, "drho_per": (rho - 1.0) / scale,
            "umax_per": float(np.max(np.linalg.norm(u, axis=-1))) / scale, "case": case}


def run_case(ref, tau, mach, collision, precision="fp32", device=None, max_steps=30000, interval=100,
             steady_tol=1e-4, magic_lambda=3.0 / 16.0):
    """One run of the map.  Returns dict(K, error, steps, mach_measured, reynolds); raises StabilityError
    (also for τ ≤ 1/2) or ConvergenceError."""
    from ..lbm import U_MAX_GUARD, FluidModel

    case = ref["case"]
    n = case.cells
    nu = (tau - 0.5) / 3.0
    u_peak = mach * CS
    g = u_peak * nu / ref["umax_per"]
    scale = g / nu
    model = FluidModel(shape=(n, n, n), tau=tau, collision=collision, magic_lambda=magic_lambda,
                       precision=precision, solid=case.mask, body_force=(g, 0.0, 0.0), device=device)
    a = model.state(rho=1.0 + ref["drho_per"] * scale, u=ref["u_per"] * scale)
    b = model.state()
    # the package's guard (Ma 0.3), raised to 1.5 × the target peak speed for targets near it
    guard = max(U_MAX_GUARD, 1.5 * u_peak)
    state, steps, K, U = _march(model, a, b, nu, g, case.mask, guard=guard, interval=interval,
                                max_steps=max_steps, steady_tol=steady_tol, relax_steps=ref["K"] / nu)
    umax = float(np.max(np.linalg.norm(state.velocity_numpy(), axis=-1)))
    return {"K": K, "error": K / ref["K"] - 1.0, "steps": steps, "mach_measured": umax / CS,
            "reynolds": u_peak * 2.0 * case.radius / nu}


def classify(ref, tau, mach, collision, tolerance=0.02, **kw):
    """Run one case and classify it; returns a row dict (never raises for a numerical outcome)."""
    t0 = time.perf_counter()
    row = {"tau": tau, "mach": mach, "collision": collision, "class": "", "error": float("nan"),
           "K": float("nan"), "steps": 0, "mach_measured": float("nan"),
           "reynolds": mach * CS * 2.0 * ref["case"].radius / max((tau - 0.5) / 3.0, 1e-300),
           "package_guard": "refused: Ma >= %g" % MA_MAX if mach >= MA_MAX else "", "message": ""}
    try:
        r = run_case(ref, tau, mach, collision, **kw)
        row.update(r)
        row["class"] = "accurate" if abs(r["error"]) <= tolerance else "inaccurate"
    except StabilityError as e:
        row.update({"class": "unstable", "message": str(e), "steps": e.step or 0})
    except ConvergenceError as e:
        row.update({"class": "not converged", "message": str(e), "steps": kw.get("max_steps", 30000)})
    row["wall_time_s"] = time.perf_counter() - t0
    return row


def stability_map(taus=TAUS, machs=MACHS, collisions=COLLISIONS, cells=8, solid_fraction=0.216, tolerance=0.02,
                  precision="fp32", max_steps=30000, device=None, log=None):
    """Run the grid; returns dict(rows, reference, settings)."""
    import warp as wp

    log = log or (lambda msg: None)
    dev = wp.get_device(device)
    t0 = time.perf_counter()
    ref = reference_case(cells, solid_fraction, device=dev)
    log(f"reference: TRT tau = 1 fp64, {cells}^3 cells, phi = {solid_fraction}: K = {ref['K']:.6g} cells^2 "
        f"({ref['steps']} steps, {time.perf_counter() - t0:.1f} s)")
    rows = []
    for c in collisions:
        for ma in machs:
            for tau in taus:
                row = classify(ref, tau, ma, c, tolerance=tolerance, precision=precision, max_steps=max_steps,
                               device=dev)
                err = row["error"]
                log(f"{c} Ma {ma:<5g} tau {tau:<7g} {row['class']:<14s} "
                    f"{'' if not math.isfinite(err) else f'{100 * err:+.2f} %'}  {row['steps']} steps "
                    f"{row['wall_time_s']:.2f} s")
                rows.append(row)
    counts = {k: sum(r["class"] == k for r in rows) for k in CLASSES}
    return {"rows": rows, "counts": counts, "reference_K": ref["K"], "reference_steps": ref["steps"],
            "settings": {"cells": cells, "solid_fraction": solid_fraction, "tolerance": tolerance,
                         "precision": precision, "max_steps": max_steps, "taus": list(taus), "machs": list(machs),
                         "collisions": list(collisions)},
            "device": dev.alias, "device_name": dev.name, "warp_version": wp.__version__,
            "wall_time_s": time.perf_counter() - t0}


_COLS = ["collision", "tau", "mach", "class", "error", "K", "steps", "mach_measured", "reynolds", "package_guard",
         "wall_time_s", "message"]


def write_stability(result, out):
    """stability.csv, stability.png (heat map: rows collision × Ma, columns τ), stability.json."""
    from pathlib import Path

    from ..atomic import atomic_write_json, atomic_write_text
    from ..plots import plot_heatmap

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = result["rows"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_COLS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: (f"{r[c]:.6g}" if isinstance(r.get(c), float) and math.isfinite(r[c]) else
                        ("" if isinstance(r.get(c), float) else r.get(c, ""))) for c in _COLS})
    csv_path = atomic_write_text(out / "stability.csv", buf.getvalue())
    json_path = atomic_write_json(out / "stability.json", result)
    s = result["settings"]
    taus, machs, colls = s["taus"], s["machs"], s["collisions"]
    ylab = [f"{c.upper()} Ma {m:g}" for c in colls for m in machs]
    lookup = {(r["collision"], r["mach"], r["tau"]): r for r in rows}
    classes = np.empty((len(ylab), len(taus)), dtype=object)
    ann = np.empty_like(classes)
    for yi, (c, m) in enumerate((c, m) for c in colls for m in machs):
        for xi, t in enumerate(taus):
            r = lookup.get((c, m, t))
            if r is None:
                classes[yi, xi], ann[yi, xi] = "not run", ""
                continue
            classes[yi, xi] = r["class"]
            e = r["error"]
            ann[yi, xi] = f"{100 * e:+.2g}" if abs(e) < 0.1 and math.isfinite(e) else f"{100 * e:+.0f}" if math.isfinite(e) else _why(r)
    names = list(CLASSES) + (["not run"] if (classes == "not run").any() else [])
    png_path = plot_heatmap(out / "stability.png", [f"{t:g}" for t in taus], ylab, classes, class_names=names,
                            annotations=ann, xlabel="τ", ylabel="collision, target peak Mach",
                            title=f"SC array {s['cells']}³ φ={s['solid_fraction']:g} {s['precision']}: K error (%) "
                                  f"vs TRT τ=1, tol {100 * s['tolerance']:g} %")
    return {"csv": csv_path, "png": png_path, "json": json_path}


def _why(row):
    """Short reason of a stop, for the heat map."""
    m = row.get("message", "")
    if row["class"] == "unstable":
        return "NaN" if "non-finite" in m else ("speed" if "|u|" in m else ("ρ≤0" if "density" in m else "stop"))
    return "" if row["class"] != "not converged" else "∞"


def format_table(result, collision):
    """Markdown grid (rows Ma, columns τ) of class and error for one collision operator."""
    s = result["settings"]
    lookup = {(r["collision"], r["mach"], r["tau"]): r for r in result["rows"]}
    short = {"accurate": "ok", "inaccurate": "WRONG", "unstable": "unstable", "not converged": "no steady"}
    lines = ["| Ma \\ τ | " + " | ".join(f"{t:g}" for t in s["taus"]) + " |", "|---|" + "---|" * len(s["taus"])]
    for m in s["machs"]:
        cells = []
        for t in s["taus"]:
            r = lookup.get((collision, m, t))
            if r is None:
                cells.append("")
                continue
            e = r["error"] if r.get("error") is not None else float("nan")  # JSON null = NaN
            cells.append(short[r["class"]] + (f" {100 * e:+.1f}%" if math.isfinite(e) else
                                              (f" ({_why(r)})" if r["class"] == "unstable" else "")))
        lines.append(f"| {m:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line
def _cmd_stability(args):
    from ..options import in_range, number_list, out_folder
    from ..run_folder import output_folder

    # every option checked before the reference case runs (the ranges of the scene keys they stand for)
    taus = number_list("--taus", args.taus, gt=0.5, le=20)  # fluid.tau
    machs = number_list("--machs", args.machs, gt=0, lt=1)  # a target peak Mach number, below the speed of sound
    in_range("--cells", args.cells, ge=4, le=256, what="a whole number of cells")
    in_range("--solid-fraction", args.solid_fraction, gt=0, le=math.pi / 6)  # (the simple cubic array's spheres touch)
    in_range("--tolerance", args.tolerance, gt=0, lt=1)
    in_range("--max-steps", args.max_steps, ge=1, what="a whole number of steps")
    out_folder(args.out)
    out = output_folder(args.out, "stability")
    say = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))
    colls = tuple(c.strip() for c in args.collisions.split(",") if c.strip())
    for c in colls:
        if c not in COLLISIONS:
            from ..errors import SceneError

            raise SceneError(f"--collisions: {c!r} is not one of {COLLISIONS}")
    if not colls:
        from ..errors import SceneError

        raise SceneError(f"--collisions: no collision given (one or more of {', '.join(COLLISIONS)})")
    result = stability_map(taus=taus, machs=machs, collisions=colls, cells=args.cells,
                           solid_fraction=args.solid_fraction, tolerance=args.tolerance, precision=args.precision,
                           max_steps=args.max_steps, device=args.device, log=say)
    paths = write_stability(result, out)
    for c in colls:
        print(f"\n{c.upper()}  (class, error of K against TRT tau = 1)")
        print(format_table(result, c))
    print("\n" + ", ".join(f"{k}: {v}" for k, v in result["counts"].items())
          + f"   ({result['wall_time_s']:.0f} s on {result['device']}, {result['device_name']})")
    print(f"wrote {paths['csv']} and {paths['png']}")
    return 0


def add_parser(sub):
    """``lbmdem stability`` on the argparse sub-parser collection."""
    s = sub.add_parser("stability", help="tau x Mach x collision map on a periodic sphere array: accurate / "
                                         "inaccurate / unstable / not converged (stability.csv, stability.png)")
    s.add_argument("--taus", default=",".join(f"{t:g}" for t in TAUS), help="comma-separated tau values")
    s.add_argument("--machs", default=",".join(f"{m:g}" for m in MACHS), help="comma-separated target peak Mach")
    s.add_argument("--collisions", default=",".join(COLLISIONS), help="bgk,trt")
    s.add_argument("--cells", type=int, default=8, help="periodic cube edge (cells)")
    s.add_argument("--solid-fraction", type=float, default=0.216)
    s.add_argument("--tolerance", type=float, default=0.02, help="relative error of K above which a run is "
                                                                  "'inaccurate'")
    s.add_argument("--precision", choices=["fp64", "fp32", "fp16"], default="fp32")
    s.add_argument("--max-steps", type=int, default=30000, help="step budget of one run")
    s.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    s.add_argument("--out", default=None, help="output folder (default runs/stability-<time>)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_stability)
    return s
