"""Representative volume of a segmented image (``lbmdem rev``).

k and porosity of sub-volumes of growing size cut from an image scene's sample (scene.kind = "image"):
for each size s (cube edge in voxels) the cube centred in the image and, where the image holds more
than one cube of that size along some axis, the tiled cubes (non-overlapping, the tiling centred in
the image; at most ``max_tiles`` of them, chosen with a fixed seed where there are more). Each
sub-volume is its own image run (one cell a voxel, the scene's buffers, pressure faces, lateral
boundaries and run settings; ``image.tensor`` is off), so its k is what ``lbmdem run`` would report
for that cube alone.

Per size: the k of every sub-volume, their mean and standard deviation (the spread between
sub-volumes), the porosity mean/std and the connected (percolating) porosity. A sub-volume whose pore
space does not percolate along the flow axis (or that has no pore voxel) is reported with ``k_m_s =
null`` and its ``reason``; it counts in the porosities, not in k's mean.

The settling size is the smallest size from which the mean k of every larger size stays within
``tolerance`` of the largest size's k (the largest size itself does not count as settling: null if
only it qualifies, or if the largest size has no k).

numpy + the simulation; the figure through :func:`warp_lbmdem.plots.plot_rev`.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import SceneError, StabilityError

__all__ = ["MIN_SIZE", "default_sizes", "parse_sizes", "check_sizes", "subvolume_origins", "settling_size",
           "run_rev", "write_rev", "summary_line", "add_parser"]

MIN_SIZE = 4  # the measurement planes need a sample at least 4 voxels long (builders.image_planes)
DEFAULT_MAX_TILES = 8


def default_sizes(shape_zyx, count=4):
    """``count`` sizes from about a quarter of the smallest image edge to the smallest edge (voxels)."""
    m = int(min(shape_zyx))
    lo = max(MIN_SIZE, int(round(m / 4)))
    if m < MIN_SIZE:
        return []
    return sorted({int(round(v)) for v in np.linspace(lo, m, count)})


def parse_sizes(items):
    """--sizes values (``8 16 24`` or ``8,16,24``) as a sorted list of distinct ints; SceneError naming --sizes."""
    if items is None:
        return None
    out = []
    for item in items:
        for tok in str(item).replace(",", " ").split():
            try:
                v = float(tok)
            except ValueError:
                raise SceneError(f"--sizes: {tok!r} is not a number of voxels (give integers, e.g. --sizes 8 16 32)") \
                    from None
            if not math.isfinite(v) or v != int(v):
                raise SceneError(f"--sizes: {tok!r} is not a whole number of voxels")
            out.append(int(v))
    if not out:
        raise SceneError("--sizes: no size given")
    return sorted(set(out))


def check_sizes(sizes, shape_zyx):
    """Every size in [MIN_SIZE, smallest image edge], else a SceneError naming --sizes and the range."""
    m = int(min(shape_zyx))
    if m < MIN_SIZE:
        raise SceneError(f"the image is {list(shape_zyx)} voxels (z, y, x): a representative-volume study needs "
                         f"sub-volumes of at least {MIN_SIZE} voxels, so every edge must be ≥ {MIN_SIZE}")
    bad = [s for s in sizes if s < MIN_SIZE or s > m]
    if bad:
        raise SceneError(f"--sizes {bad} out of range: a sub-volume is a cube of {MIN_SIZE} to {m} voxels (the "
                         f"smallest edge of the {list(shape_zyx)} (z, y, x) image); ≤ {MIN_SIZE - 1} voxels is "
                         f"too short for the measurement planes")


def subvolume_origins(shape_zyx, size, max_tiles=DEFAULT_MAX_TILES, seed=0):
    """[(kind, (z0, y0, x0)), ...]: the centred cube first, then the tiled cubes (``tile``) where the image
    holds more than one cube of ``size`` (non-overlapping, the tiling centred; at most ``max_tiles``, drawn
    with ``seed`` where there are more), those that coincide with the centred one left out."""
    shape = [int(n) for n in shape_zyx]
    centred = tuple((n - size) // 2 for n in shape)
    out = [("centred", centred)]
    counts = [n // size for n in shape]
    if int(np.prod(counts)) <= 1 or max_tiles <= 0:
        return out
    offs = [(n - c * size) // 2 for n, c in zip(shape, counts)]
    tiles = [tuple(o + i * size for o, i in zip(offs, idx)) for idx in np.ndindex(*counts)]
    tiles = [t for t in tiles if t != centred]
    if len(tiles) > max_tiles:
        pick = np.sort(np.random.default_rng(seed).choice(len(tiles), size=max_tiles, replace=False))
        tiles = [tiles[i] for i in pick]
    out += [("tile", t) for t in tiles]
    return out


def settling_size(edges, k_means, k_ref, tolerance):
    """The smallest edge from which every larger edge's mean k is within ``tolerance`` of ``k_ref`` (the
    largest edge's k); None if only the largest qualifies, or k_ref is None."""
    if k_ref is None or not math.isfinite(k_ref) or k_ref <= 0 or len(edges) < 2:
        return None
    settled = None
    for e, k in sorted(zip(edges, k_means), reverse=True)[1:]:  # downwards from the second largest
        if k is None or not math.isfinite(k) or abs(k - k_ref) > tolerance * abs(k_ref):
            break
        settled = e
    return settled


def _stats(values):
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return None, None
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else None)


def _load(scene, overrides):
    from ..scene import Scene, load_scene

    if isinstance(scene, Scene):
        return scene.with_overrides(overrides) if overrides else scene
    return load_scene(scene, overrides=overrides)


def run_rev(scene, sizes=None, tolerance=0.05, device=None, overrides=None, image=None,
            max_tiles=DEFAULT_MAX_TILES, log=None):
    """The representative-volume study of an image scene (name, path or Scene); ``image`` an array or
    ImageSample instead of image.file. Returns the rev.json dict."""
    import warp as wp

    from ..image import ImageSample, image_from_params, load_image, percolating_pores
    from ..simulation import Simulation

    log = log or (lambda msg: None)
    ov = dict(overrides or {})
    ov["image.tensor"] = False  # one run a sub-volume, along domain.flow_axis
    sc = _load(scene, ov)
    if sc.kind != "image":
        raise SceneError(f"lbmdem rev needs an image scene (scene.kind = 'image', e.g. scenes/image_sample.toml): "
                         f"scene '{sc.name}' is of kind {sc.kind!r}")
    if sc.flow.driver == "body_force" and not sc.image.mirror:
        raise SceneError("lbmdem rev with flow.driver = 'body_force' needs image.mirror = true: a sub-volume cut from "
                         "the image is not periodic, so its faces would be joined across the periodic boundary as they "
                         "are (--set image.mirror=true, or flow.driver = 'pressure')")
    if not (math.isfinite(tolerance) and 0 < tolerance < 1):
        raise SceneError(f"--tolerance must be in (0, 1) (a fraction: 0.05 is 5 %), got {tolerance!r}")
    if int(max_tiles) < 0:
        raise SceneError(f"--max-tiles must be ≥ 0, got {max_tiles!r}")
    p = sc.image
    if image is None:
        img = load_image(p)
    elif isinstance(image, ImageSample):
        img = image
    else:
        img = image_from_params(image, p)
    shape = tuple(int(n) for n in img.solid.shape)
    sizes = default_sizes(shape) if sizes is None else sorted({int(s) for s in sizes})
    check_sizes(sizes, shape)
    ax = sc.domain.flow_axis_index
    periodic = sc.domain.lateral == "periodic"
    vox = float(img.voxel_size_m)
    dev = wp.get_device(device)
    t_start = time.perf_counter()
    levels = []
    for s in sizes:
        subs = []
        origins = subvolume_origins(shape, s, max_tiles=max_tiles)
        log(f"size {s} voxels ({s * vox * 1e3:.4g} mm): {len(origins)} sub-volume(s)")
        for kind, (z0, y0, x0) in origins:
            solid = img.solid[z0:z0 + s, y0:y0 + s, x0:x0 + s]
            frac = None if img.fraction is None else img.fraction[z0:z0 + s, y0:y0 + s, x0:x0 + s]
            sub = {"kind": kind, "origin_zyx": [z0, y0, x0],
                   "porosity": 1.0 - float(solid.mean() if frac is None else frac.mean(dtype=np.float64)),
                   "connected_porosity": 0.0, "k_m_s": None, "K_m2": None, "converged": None, "steps": 0,
                   "wall_time_s": 0.0, "reason": None}
            if solid.all():
                sub["reason"] = "no pore voxel"
            else:
                sample = ImageSample(solid, vox, source=f"{img.source}[{z0}:{z0 + s}, {y0}:{y0 + s}, {x0}:{x0 + s}]",
                                     solid_labels=img.solid_labels, fraction=frac)
                try:
                    _, n_conn = percolating_pores(sample.oriented(ax), periodic, where="the sub-volume", device=dev)
                except SceneError as e:
                    sub["reason"] = f"does not percolate along {'xyz'[ax]}" + (
                        f": {str(e).split(': ', 1)[1].split(';')[0]}" if ": " in str(e) else "")
                else:
                    sub["connected_porosity"] = n_conn
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            sim = Simulation(sc, device=dev, image=sample)
                            r = sim.run()
                        sub.update(converged=bool(r.converged), steps=int(r.steps), wall_time_s=float(r.wall_time_s))
                        if math.isfinite(r.k_m_s) and r.k_m_s > 0:
                            sub.update(k_m_s=float(r.k_m_s), K_m2=float(r.K_m2))
                        else:
                            sub["reason"] = f"no positive finite k (k = {r.k_m_s!r})"
                    except StabilityError as e:
                        sub["reason"] = f"unstable: {e}"
            subs.append(sub)
            log(f"  {kind} at (z, y, x) = ({z0}, {y0}, {x0}): porosity {sub['porosity']:.4f}, "
                + (f"k = {sub['k_m_s']:.4g} m/s, {sub['steps']} steps" if sub["k_m_s"] is not None
                   else f"k = null ({sub['reason']})"))
        k_mean, k_std = _stats([u["k_m_s"] for u in subs])
        n_mean, n_std = _stats([u["porosity"] for u in subs])
        c_mean, c_std = _stats([u["connected_porosity"] for u in subs])
        levels.append({"edge_voxels": s, "edge_m": s * vox, "n_subvolumes": len(subs),
                       "n_percolating": sum(u["k_m_s"] is not None for u in subs),
                       "k_mean_m_s": k_mean, "k_std_m_s": k_std, "porosity_mean": n_mean, "porosity_std": n_std,
                       "connected_porosity_mean": c_mean, "connected_porosity_std": c_std, "subvolumes": subs})
    k_ref = levels[-1]["k_mean_m_s"]
    for lv in levels:
        k = lv["k_mean_m_s"]
        lv["relative_to_largest"] = (k / k_ref - 1.0) if (k is not None and k_ref) else None
        lv["within_tolerance"] = bool(k is not None and k_ref and abs(k - k_ref) <= tolerance * abs(k_ref))
    settle = settling_size([lv["edge_voxels"] for lv in levels], [lv["k_mean_m_s"] for lv in levels], k_ref,
                           tolerance)
    return {"scene": sc.name, "kind": sc.kind,
            "image": {"source": img.source, "shape_zyx": list(shape), "voxel_size_m": vox,
                      "porosity": img.porosity},
            "flow_axis": "xyz"[ax], "lateral": sc.domain.lateral,
            "buffer_cells": sc.domain.buffer_cells if sc.flow.driver == "pressure" else 0, "drive": sc.flow.driver,
            "mirrored": bool(sc.image.mirror),
            "tolerance": float(tolerance), "sizes_voxels": list(sizes), "max_tiles": int(max_tiles),
            "k_largest_m_s": k_ref, "settling_size_voxels": settle,
            "settling_size_m": settle * vox if settle is not None else None,
            "levels": levels, "device": dev.alias, "device_name": dev.name, "warp_version": wp.__version__,
            "run": {"max_steps": sc.run.max_steps, "min_steps": sc.run.min_steps,
                    "convergence_tol": sc.run.convergence_tol},
            "wall_time_s": time.perf_counter() - t_start}


def summary_line(result):
    """One line: the settling size (or that k did not settle) and each size's mean k."""
    tol = 100 * result["tolerance"]
    parts = []
    for lv in result["levels"]:
        k = lv["k_mean_m_s"]
        ks = "null" if k is None else f"{k:.4g}"
        if k is not None and lv["k_std_m_s"] is not None:
            ks += f"±{lv['k_std_m_s']:.2g}"
        parts.append(f"{lv['edge_voxels']}:{ks}" + ("" if lv["n_percolating"] == lv["n_subvolumes"]
                                                     else f" ({lv['n_percolating']}/{lv['n_subvolumes']} percolate)"))
    big = result["levels"][-1]
    kref = "null" if result["k_largest_m_s"] is None else f"{result['k_largest_m_s']:.4g} m/s"
    s = result["settling_size_voxels"]
    head = (f"REV: k settles within {tol:g} % of the {big['edge_voxels']}-voxel k ({kref}) from {s} voxels "
            f"({s * result['image']['voxel_size_m'] * 1e3:.4g} mm)" if s is not None else
            f"REV: k does not settle within {tol:g} % of the {big['edge_voxels']}-voxel k ({kref}) below that size")
    return f"{head};   k (m/s) by edge in voxels: " + ",  ".join(parts)


def write_rev(result, out):
    """rev.json and rev.png in the folder ``out``; returns their paths."""
    from ..atomic import atomic_write_json
    from ..plots import plot_rev

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json_path = atomic_write_json(out / "rev.json", result)
    lv = result["levels"]
    png_path = plot_rev(out / "rev.png", [x["edge_m"] for x in lv],
                        [[u["k_m_s"] for u in x["subvolumes"]] for x in lv],
                        [x["k_mean_m_s"] for x in lv], [x["k_std_m_s"] for x in lv],
                        tolerance=result["tolerance"], settling_edge=result["settling_size_m"],
                        title=f"{result['scene']}: representative volume (flow along {result['flow_axis']})")
    return {"json": json_path, "png": png_path}


# ---------------------------------------------------------------------------- command line
def _cmd_rev(args):
    from ..run_folder import output_folder
    from ..scene import parse_set

    from ..options import in_range, out_folder

    overrides = parse_set(args.set or [])
    sizes = parse_sizes(args.sizes)
    in_range("--tolerance", args.tolerance, gt=0, lt=1)
    in_range("--max-tiles", args.max_tiles, ge=0, what="a whole number of sub-volumes")
    out_folder(args.out)
    out = output_folder(args.out, "rev", Path(str(args.scene)).stem)
    if out.exists() and not out.is_dir():
        raise SceneError(f"--out '{out}' is a file: name a folder (rev.json and rev.png are written in it)")
    say = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))
    result = run_rev(args.scene, sizes=sizes, tolerance=args.tolerance, device=args.device, overrides=overrides,
                     max_tiles=args.max_tiles, log=say)
    paths = write_rev(result, out)
    print(summary_line(result))
    say(f"wrote {paths['json']} and {paths['png']}")
    return 0


def add_parser(sub):
    """``lbmdem rev`` on the argparse sub-parser collection."""
    s = sub.add_parser("rev", help="representative volume of an image scene: k and porosity of centred and tiled "
                                   "sub-volumes of growing size (rev.json, rev.png)")
    s.add_argument("scene", help="packaged image scene name or path to a .toml file (scene.kind = 'image')")
    s.add_argument("--sizes", nargs="+", default=None, metavar="N",
                   help=f"sub-volume edges in voxels ({MIN_SIZE} to the smallest image edge; default 4 sizes from "
                        f"about a quarter of the smallest edge to all of it)")
    s.add_argument("--tolerance", type=float, default=0.05,
                   help="settling band around the largest size's k, a fraction (default 0.05: 5 %%)")
    s.add_argument("--max-tiles", type=int, default=DEFAULT_MAX_TILES,
                   help=f"most tiled sub-volumes a size, besides the centred one (default {DEFAULT_MAX_TILES}; "
                        f"0: the centred cubes only)")
    s.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="override for every run")
    s.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    s.add_argument("--out", default=None, help="output folder (default runs/rev-<scene>-<time>)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_rev)
    return s
