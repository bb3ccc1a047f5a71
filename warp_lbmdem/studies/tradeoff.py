"""Speed against accuracy: run one scene over a grid of settings and measure both.

``lbmdem tradeoff SCENE --sweep key=v1,v2,… [--sweep …]`` runs the scene once per
setting (the Cartesian product of the sweeps, or one key at a time around the first value
of each with ``one_at_a_time``), and writes

* ``tradeoff.csv``: one row per setting — the swept values, k, the error against the
  scene's reference, wall time, process CPU time (all threads; less sensitive to other
  load on the machine), steps, lattice cell updates, whether the run converged, its status;
* ``tradeoff.png``: relative error against wall time (log–log, every point labelled, the
  Pareto front drawn);
* ``tradeoff.json``: the same rows plus the reference, device and Warp version.

The reference depends on the scene's kind (the CSV's ``reference`` column says which):

* ``sphere_array``: Zick & Homsy (1982) for the simple cubic array at the scene's solid
  fraction (a copy of their table ships in ``warp_lbmdem/data``); the body- and face-centred
  arrays (``particles.arrangement``) have no table here and take the finest run.  A run's drag
  coefficient follows from its hydraulic conductivity: with F = G L³, G = ρ g i and
  V_d = k i,  K = F / (6π μ a V_d) = g L³ / (6π ν a k).
* ``poiseuille``: the analytic mean velocity of the rectangular duct (Fourier series).
* ``settling_sphere``: when every run reproduces a measured experiment (ten Cate et al.'s E1-E4; E4
  is the packaged scene), the experiment's measured largest speed u_max, against the run's (from
  its displacement, more than a diameter above the floor; the CSV adds the history's mean error and
  largest difference where the experiment has a history); otherwise the drag law's terminal velocity
  (Schiller–Naumann × the Di Felice wall factor) against the run's plateau speed.
* anything else (a packed bed): the finest run of the sweep — most cells per diameter,
  then fp64 > fp32 > fp16, TRT over BGK, most solid-fraction sub-samples.

A run that stops with :class:`~warp_lbmdem.errors.StabilityError` is a row with status
``unstable`` (no k); one that reaches ``run.max_steps`` unconverged is flagged
``not converged`` and its error is still reported.  Only the fluid run is timed (the
packing of a bed is generated once and reused for every setting that does not change it;
kernels are compiled before the clock starts).
"""

import csv
import io
import itertools
import math
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import SceneError, StabilityError
from ..references import array_cell_edge, array_drag_coefficient

__all__ = ["parse_sweeps", "settings_grid", "zick_homsy_K", "reference_k", "run_tradeoff", "write_tradeoff",
           "drag_coefficient_from_k", "format_table"]

DATA = Path(__file__).resolve().parents[1] / "data"

#: short names for labels
_SHORT = {
    "domain.cells_per_diameter": "cpd",
    "fluid.collision": "",
    "fluid.precision": "",
    "fluid.solid_subsamples": "ss",
    "fluid.psm_omega": "Ω",
    "fluid.psm_weighting": "B",
    "fluid.tau": "τ",
    "fluid.magic_lambda": "Λ",
}
_PREC_RANK = {"fp16": 0, "fp32": 1, "fp64": 2}


# ---------------------------------------------------------------------------- sweeps
def parse_sweeps(items):
    """``["domain.cells_per_diameter=6,12", "fluid.collision=trt,bgk"]`` → [(key, [6, 12]), (key, [...])]."""
    from ..scene import SCHEMA, _parse_literal

    out = []
    seen = set()
    for item in items or ():
        if not isinstance(item, str) or "=" not in item:
            raise SceneError(f"--sweep expects KEY=V1,V2,... (e.g. domain.cells_per_diameter=6,12), got {item!r}")
        key, values = item.split("=", 1)
        key = key.strip()
        if key not in SCHEMA:
            raise SceneError(f"--sweep: unknown scene key {key!r}")
        if key in seen:
            raise SceneError(f"--sweep: key {key!r} given twice")
        seen.add(key)
        vals = [_parse_literal(v) for v in values.split(",") if v.strip() != ""]
        if not vals:
            raise SceneError(f"--sweep {key}: no values")
        out.append((key, vals))
    return out


def settings_grid(sweeps, one_at_a_time=False):
    """The list of settings (dicts key → value) a sweep stands for.

    Cartesian product by default; with ``one_at_a_time`` the base setting (first value of
    every key) and then each other value of each key with the others at their base.
    """
    if not sweeps:
        return [{}]
    keys = [k for k, _ in sweeps]
    if not one_at_a_time:
        return [dict(zip(keys, combo)) for combo in itertools.product(*[v for _, v in sweeps])]
    base = {k: v[0] for k, v in sweeps}
    grid = [dict(base)]
    for k, vals in sweeps:
        for v in vals[1:]:
            s = dict(base)
            s[k] = v
            if s not in grid:
                grid.append(s)
    return grid


def _label(setting):
    parts = []
    for k, v in setting.items():
        short = _SHORT.get(k, k.split(".")[-1])
        parts.append(f"{short}={v}" if short else str(v))
    return " ".join(parts) if parts else "scene"


# ---------------------------------------------------------------------------- references
def zick_homsy_table():
    """(solid fractions, K) of Zick & Homsy (1982), simple cubic array."""
    phi, K = [], []
    with open(DATA / "zick_homsy_sc.csv", encoding="utf-8") as fh:
        rows = [r for r in fh if r.strip() and not r.startswith("#")]
    for r in csv.DictReader(io.StringIO("".join(rows))):
        phi.append(float(r["solid_fraction"]))
        K.append(float(r["K"]))
    return np.array(phi), np.array(K)


def zick_homsy_K(solid_fraction):
    """Zick & Homsy's K at φ (log-linear interpolation between their tabulated fractions)."""
    phi, K = zick_homsy_table()
    if not (phi[0] <= solid_fraction <= phi[-1]):
        raise SceneError(f"solid fraction {solid_fraction} is outside Zick & Homsy's table "
                         f"({phi[0]} … {phi[-1]})")
    return float(np.exp(np.interp(solid_fraction, phi, np.log(K))))


def _array_cell(scene):
    """(a, L, m): the sphere radius, the periodic cube's edge and its sphere count (particles.arrangement)."""
    from ..scene import array_sites

    a = scene.particles.radius_m
    m = len(array_sites(scene.particles))
    return a, array_cell_edge(a, scene.particles.solid_fraction, m), m


def drag_coefficient_from_k(scene, k_m_s):
    """The drag coefficient K of a sphere-array run (k: hydraulic conductivity;
    references.array_drag_coefficient)."""
    a, L, m = _array_cell(scene)
    return array_drag_coefficient(k_m_s, L, a, m, scene.fluid.kinematic_viscosity_m2_s, scene.run.gravity_m_s2)


def duct_mean_velocity_factor(w1, w2, terms=200):
    """U = factor · G / μ for a rectangular duct of sides w1, w2 (m): the Fourier-series solution."""
    h, w = min(w1, w2), max(w1, w2)
    s = sum(math.tanh(n * math.pi * w / (2.0 * h)) / n**5 for n in range(1, 2 * terms, 2))
    return h * h / 12.0 * (1.0 - 192.0 * h / (math.pi**5 * w) * s)


def reference_k(scene):
    """(k_ref m/s or None, description) for a scene: analytic / Zick & Homsy, None → finest run."""
    g = scene.run.gravity_m_s2
    nu = scene.fluid.kinematic_viscosity_m2_s
    if scene.kind == "sphere_array" and scene.particles.arrangement != "sc":
        return None, None  # no reference table for the body- and face-centred arrays here: the finest run
    if scene.kind == "sphere_array":
        phi = scene.particles.solid_fraction
        K = zick_homsy_K(phi)
        a, L, _ = _array_cell(scene)
        k = g * L**3 / (6.0 * math.pi * nu * a * K)
        return k, f"Zick & Homsy 1982, simple cubic array, phi = {phi:g}: K = {K:.4g}"
    if scene.kind == "poiseuille":
        if scene.domain.lateral != "walls":
            raise SceneError("a poiseuille scene needs domain.lateral = 'walls' for its analytic reference")
        size = scene.domain.size_m
        w1, w2 = (size[a] for a in scene.domain.lateral_axes)
        # U = c G / μ with G = ρ g i  ⇒  k = U / i = c g / ν
        k = duct_mean_velocity_factor(w1, w2) * g / nu
        return k, f"analytic rectangular duct {w1 * 1e3:g} mm x {w2 * 1e3:g} mm (Fourier series)"
    return None, "finest run of the sweep"


def _fineness(scene):
    f = scene.fluid
    return (scene.domain.cells_per_diameter, _PREC_RANK.get(f.precision, 0), int(f.collision == "trt"),
            f.solid_subsamples)


# ---------------------------------------------------------------------------- running
def _packing_key(scene):
    from ..scene import scene_to_dict

    d = scene_to_dict(scene)
    return repr((d["particles"], d["material"], d["domain"]["lateral"], d["run"]["gravity_m_s2"]))


def _precompile(sim):
    """Load the fluid kernels before timing (compilation is not a cost of the setting)."""
    import warp as wp

    try:
        for k in sim.fluid_solver._kernels.values():
            wp.load_module(k.module, device=sim.device)
        from ..kernels import reduce

        wp.load_module(reduce, device=sim.device)
    except Exception:  # noqa: BLE001 - timing nicety only
        pass


def run_tradeoff(scene, sweeps, device=None, overrides=None, one_at_a_time=False, log=None, max_steps=None):
    """Run ``scene`` (name, path or Scene) over the settings; returns a dict with ``rows`` and ``reference``."""
    import warp as wp

    from ..scene import Scene, load_scene
    from ..simulation import Simulation

    log = log or (lambda msg: None)
    base_overrides = dict(overrides or {})
    grid = settings_grid(sweeps, one_at_a_time=one_at_a_time)
    # build (validate) every scene first: a bad value fails before hours of runs
    scenes = []
    for s in grid:
        ov = dict(base_overrides)
        ov.update(s)
        if isinstance(scene, Scene):
            scenes.append(scene.with_overrides(ov) if ov else scene)
        else:
            scenes.append(load_scene(scene, overrides=ov))
    if scenes[0].kind in ("packing", "fluidization"):
        raise SceneError(f"tradeoff measures k (or a settling sphere's terminal velocity): scene kind "
                         f"{scenes[0].kind!r} is not supported in this version (permeability, sphere_array, "
                         f"poiseuille, settling_sphere are)")
    settling = scenes[0].kind == "settling_sphere"
    dev = wp.get_device(device)
    packings = {}
    rows = []
    for n, (setting, sc) in enumerate(zip(grid, scenes)):
        if one_at_a_time and n > 0:
            label = _label({k: v for k, v in setting.items() if v != grid[0][k]})
        else:
            label = _label(setting) + (" (base)" if one_at_a_time and len(grid) > 1 else "")
        log(f"[{n + 1}/{len(grid)}] {label}")
        row = {"label": label, **setting, "status": "ok", "k_m_s": float("nan"), "wall_time_s": float("nan"),
               "steps": 0, "converged": False, "mach": float("nan"), "lattice_shape": "", "message": ""}
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                t0 = time.perf_counter()
                if sc.kind == "permeability":
                    # one packing per distinct particle set, reused by every fluid setting
                    key = _packing_key(sc)
                    if key in packings:
                        sim = Simulation(sc, device=dev, packing=packings[key])
                    else:
                        sim = Simulation(sc, device=dev, log=log)
                        packings[key] = sim.packing
                        row["packing_s"] = time.perf_counter() - t0
                else:
                    sim = Simulation(sc, device=dev)
                row["build_s"] = time.perf_counter() - t0
                _precompile(sim)
                c0 = time.process_time()
                res = sim.run(max_steps=max_steps)
                row["cpu_time_s"] = time.process_time() - c0
            if settling:
                # the measured quantity is the terminal velocity (stored in the k_m_s column's place), or, when
                # every run reproduces a measured experiment, the largest speed before the floor (below)
                res.k_m_s = res.extra["terminal_velocity_m_s"]
                row["dem_substeps"] = sim.dem_substeps
                row["settling_reference_m_s"] = res.extra["reference_velocity_m_s"]
                e = res.extra.get("experiment")
                if e is not None:
                    row["settling_max_m_s"] = e["max_velocity_m_s"]
                    row["settling_experiment_m_s"] = e["experiment_max_velocity_m_s"]
                    row["settling_experiment"] = e["experiment"]
                    if "history_mean_error" in e:  # the experiment has a measured history
                        row["history_mean_error"] = e["history_mean_error"]
                        row["history_largest_difference"] = e["history_largest_difference"]
                res.converged = True  # the sphere runs until max_steps by design
            row.update(k_m_s=res.k_m_s, wall_time_s=res.wall_time_s, steps=res.steps, converged=res.converged,
                       mach=res.mach, lattice_shape="x".join(str(v) for v in res.extra.get("lattice_shape", [])),
                       porosity=res.porosity)
            if caught:
                row["message"] = "; ".join(sorted({str(w.message) for w in caught}))
            if not math.isfinite(res.k_m_s) or res.k_m_s <= 0:
                row["status"] = "invalid k"
            elif not res.converged:
                row["status"] = "not converged"
            if sc.kind == "sphere_array":
                row["K_drag"] = drag_coefficient_from_k(sc, res.k_m_s)
            row["cell_updates"] = res.steps * int(np.prod(res.extra.get("lattice_shape", [0])))
        except StabilityError as e:
            row.update(status="unstable", message=str(e))
        row["_fineness"] = _fineness(sc)
        rows.append(row)
        log(f"    k = {row['k_m_s']:.5g} m/s  {row['wall_time_s']:.2f} s  {row['steps']} steps  {row['status']}")
    k_ref, desc = reference_k(scenes[0])
    if settling:
        ok = [r for r in rows if math.isfinite(r.get("settling_reference_m_s", float("nan")))]
        if ok and all("settling_experiment_m_s" in r for r in ok):
            # every run reproduces the measured experiment: its largest speed is the reference
            for r in ok:
                r["k_m_s"] = r["settling_max_m_s"]
            k_ref = ok[0]["settling_experiment_m_s"]
            desc = f"largest settling speed: measured u_max ({ok[0]['settling_experiment']})"
        elif ok:
            k_ref = ok[0]["settling_reference_m_s"]
            desc = "terminal velocity: Schiller-Naumann drag x Di Felice (1996) wall factor"
    ref_label = None
    if k_ref is None:
        ok = [r for r in rows if r["status"] in ("ok", "not converged") and math.isfinite(r["k_m_s"])]
        if not ok:
            raise StabilityError("no run of the sweep produced a permeability; no reference to compare with")
        best = max(ok, key=lambda r: r["_fineness"])  # first of the finest on ties
        k_ref = best["k_m_s"]
        ref_label = best["label"]
        desc = f"finest run of the sweep ({ref_label})"
    for r in rows:
        r.pop("_fineness", None)
        r["reference"] = desc
        r["reference_k_m_s"] = k_ref
        r["error_rel"] = (r["k_m_s"] - k_ref) / k_ref if math.isfinite(r["k_m_s"]) else float("nan")
        r["is_reference"] = r["label"] == ref_label
        r["device"] = dev.alias
    return {"scene": scenes[0].name, "kind": scenes[0].kind, "rows": rows, "reference": desc,
            "reference_k_m_s": k_ref, "device": dev.alias, "device_name": dev.name,
            "warp_version": wp.__version__, "sweeps": [[k, v] for k, v in sweeps],
            "one_at_a_time": bool(one_at_a_time), "overrides": base_overrides}


_BASE_COLUMNS = ["k_m_s", "K_drag", "dem_substeps", "reference_k_m_s", "error_rel", "history_mean_error",
                 "history_largest_difference", "wall_time_s", "cpu_time_s", "steps", "converged", "status",
                 "mach", "lattice_shape", "cell_updates", "build_s", "packing_s", "porosity", "is_reference",
                 "reference", "device", "message"]


def write_tradeoff(result, out):
    """Write tradeoff.csv, tradeoff.png and tradeoff.json in the folder ``out``; returns the paths."""
    from ..atomic import atomic_write_json, atomic_write_text
    from ..plots import plot_pareto

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = result["rows"]
    keys = [k for k, _ in result["sweeps"]]
    cols = ["label"] + keys + [c for c in _BASE_COLUMNS if any(c in r for r in rows)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: _fmt(r.get(c, "")) for c in cols})
    csv_path = atomic_write_text(out / "tradeoff.csv", buf.getvalue())
    json_path = atomic_write_json(out / "tradeoff.json", result)
    labels = [r["label"] + ("" if r["status"] == "ok" else f" ({r['status']})") for r in rows]
    times = [r["wall_time_s"] for r in rows]
    errs = [abs(r["error_rel"]) for r in rows]
    title = f"{result['scene']}: error vs {result['reference'].split(',')[0].split(' (')[0]}"
    png_path = plot_pareto(out / "tradeoff.png", times, errs, labels,
                           xlabel=f"wall time of the fluid run (s, {result['device_name']})",
                           ylabel="|relative error of k|", title=title)
    return {"csv": csv_path, "png": png_path, "json": json_path}


def _fmt(v):
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


def format_table(result):
    """Markdown table of a tradeoff result (for docs and the terminal)."""
    keys = [k for k, _ in result["sweeps"]]
    head = ["setting", "k (m/s)", "error", "wall time (s)", "steps", "status"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        err = r["error_rel"]
        e = "reference" if r.get("is_reference") else ("—" if not math.isfinite(err) else f"{100 * err:+.2f} %")
        k = "—" if not math.isfinite(r["k_m_s"]) else f"{r['k_m_s']:.4g}"
        lines.append(f"| {r['label']} | {k} | {e} | {r['wall_time_s']:.2f} | {r['steps']} | {r['status']} |")
    del keys
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line
def _cmd_tradeoff(args):
    from ..run_folder import output_folder
    from ..scene import parse_set

    from ..options import out_folder

    sweeps = parse_sweeps(args.sweep or [])
    overrides = parse_set(args.set or [])
    out_folder(args.out)  # an existing file, an unusable name: refused before the sweep runs
    out = output_folder(args.out, "tradeoff", Path(str(args.scene)).stem)
    say = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))
    result = run_tradeoff(args.scene, sweeps, device=args.device, overrides=overrides,
                          one_at_a_time=args.one_at_a_time, log=say)
    paths = write_tradeoff(result, out)
    print(format_table(result))
    print(f"reference: {result['reference']} (k = {result['reference_k_m_s']:.5g} m/s); device {result['device']} "
          f"({result['device_name']})")
    print(f"wrote {paths['csv']} and {paths['png']}")
    return 0


def add_parser(sub):
    """``lbmdem tradeoff`` on the argparse sub-parser collection."""
    s = sub.add_parser("tradeoff", help="run a scene over a grid of settings: error against wall time "
                                        "(tradeoff.csv, tradeoff.png)")
    s.add_argument("scene", help="packaged scene name or path to a .toml file")
    s.add_argument("--sweep", action="append", metavar="KEY=V1,V2,...",
                   help="a scene key and its values (repeatable; the grid is their Cartesian product)")
    s.add_argument("--one-at-a-time", action="store_true",
                   help="vary one key at a time around the first value of every sweep instead of the full grid")
    s.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="fixed override for every run")
    s.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    s.add_argument("--out", default=None, help="output folder (default runs/tradeoff-<scene>-<time>)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_tradeoff)
    return s
