"""The resolution ladder: one packing run at several resolutions, Richardson-extrapolated, with the
Grid Convergence Index of the finest level as its discretisation uncertainty.

``run.resolutions = [N1, N2, N3]`` (cells per d50, increasing; for an image, cells per voxel:
``image.cells_per_voxel`` of each level, the same voxels on finer lattices) runs the scene once per
level into ``levels/cpd_NN/`` (``levels/cpv_NN/``) of the run folder (each a complete run folder),
the same packing at every level, each level after the first starting from the coarser level's steady flow interpolated onto
its lattice (:meth:`Simulation.start_from`).  The run folder's ``results.json`` is the finest
level's, with the ladder added:

* ``k_m_s``: the Richardson-extrapolated k (the finest level's k in ``k_finest_m_s``);
* ``k_band_m_s``: [low, high], the GCI band of the finest level (Celik et al. 2008) moved onto
  the extrapolated value, outside the asymptotic range never narrower than 1.25 × the finest three
  levels' data range (:func:`ladder_summary`; the band is the discretisation uncertainty only);
* ``ladder``: every level's k, steps and wall time, the observed order p, GCI, the asymptotic-range
  flag and its warnings (:func:`warp_lbmdem.convergence.convergence_study`).

A resumed ladder keeps the levels that finished (their results.json) and resumes the one that was
running from its checkpoint, or, where it had written none, runs it again from the coarser level's
flow (kept in that level's folder until the next level has finished): the k of the uninterrupted
ladder.  Every level's memory plan is checked before the first level runs.
"""

import contextlib
import json
import math
import time
from pathlib import Path

import numpy as np

from .convergence import convergence_study
from .errors import SceneError
from .distributed import is_lead, lead_value
from .atomic import atomic_save_npz
from .checkpoints import latest_checkpoint
from .run_folder import PROLONG_FIELDS, RunFolder
from .units import G

__all__ = ["run_ladder", "EXPECTED_ORDER"]

# formal order of the frozen bed's boundary models (half-way and interpolated bounce-back,
# partially saturated cells: second order in Δx; docs/accuracy.md)
EXPECTED_ORDER = 2.0
DATA_RANGE_FACTOR = 1.25  #: outside the asymptotic range the band is at least this times the levels' data range


def check_ladder(scene):
    """A ladder runs one geometry at several resolutions: a permeability of frozen grains or the sphere
    array (a scene that names run.resolutions for anything else runs one level from Python, and is
    refused here)."""
    levels = list(scene.run.resolutions or ())
    if len(levels) < 2:
        raise SceneError(f"run.resolutions must name two or more levels, got {levels}")
    if scene.kind not in ("permeability", "sphere_array", "image"):
        raise SceneError(f"run.resolutions runs a permeability at several resolutions: it needs scene.kind "
                         f"'permeability' (frozen grains), 'sphere_array' or 'image', got '{scene.kind}' (lbmdem run "
                         f"--single runs one level)")
    if scene.kind == "permeability" and not scene.particles.frozen:
        raise SceneError("run.resolutions needs particles.frozen = true: moving grains are not one geometry at every "
                         "level (lbmdem run --single runs one level)")


def level_key(scene):
    """What a ladder's levels are: (the scene key set per level, the row's key, the unit for the
    terminal): cells per d50 (per sphere diameter), or for an image cells per voxel."""
    if scene.kind == "image":
        return "image.cells_per_voxel", "cells_per_voxel", "cells/voxel"
    return "domain.cells_per_diameter", "cells_per_diameter", "cells/d"


def level_n(row):
    """A ladder row's resolution (cells per diameter, or per voxel for an image)."""
    return row["cells_per_voxel"] if "cells_per_voxel" in row else row["cells_per_diameter"]


def level_folder(out_dir, n, scene=None):
    prefix = "cpv" if scene is not None and scene.kind == "image" else "cpd"
    return Path(out_dir) / "levels" / f"{prefix}_{int(n):02d}"


def check_levels_memory(level_scenes, packing, device, levels, unit):
    """Plan each level's memory as its run will (``Simulation._plan_memory``: the packing given, or a
    generated one's box estimated) and refuse the first that does not fit (SceneError naming the
    level), before any level runs.  An image's lattices grow with the level: its finest is planned."""
    from .distributed import world
    from .memory_plan import plan_memory

    comm = world()
    ranks = comm.Get_size() if comm is not None else 1
    pairs = list(zip(levels, level_scenes))
    if pairs and pairs[0][1].kind == "image":
        pairs = pairs[-1:]
    for n, sc in pairs:
        plan = plan_memory(sc, packing=packing, device=device, ranks=ranks, levels=[sc.domain.cells_per_diameter])
        try:
            plan.check()
        except SceneError as e:
            raise SceneError(f"run.resolutions = {list(levels)}: the level at {n} {unit} cannot run here, so no level "
                             f"is run: {e}") from e


def save_level_fields(sub, fields):
    """A level's flow (``Simulation.steady_fields``) into its folder, for the next level to start from on
    a resume (float64, as the uninterrupted ladder hands it on)."""
    arrays = {k: np.asarray(v) for k, v in fields.items()}
    atomic_save_npz(Path(sub) / PROLONG_FIELDS, **arrays)


def load_level_fields(sub):
    """The flow :func:`save_level_fields` kept in a level's folder, or None (not kept, or unreadable)."""
    path = Path(sub) / PROLONG_FIELDS
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        return {"drho_per_drive": d["drho_per_drive"], "u_per_drive_m_s": d["u_per_drive_m_s"], "fluid": d["fluid"],
                "origin": d["origin"], "dx": float(d["dx"]), "periodic": tuple(bool(b) for b in d["periodic"])}
    except (OSError, ValueError, KeyError, EOFError):
        return None


def drop_level_fields(subs):
    for sub in subs:
        with contextlib.suppress(FileNotFoundError):
            (Path(sub) / PROLONG_FIELDS).unlink()


def _finished(sub):
    return (Path(sub) / "results.json").exists() and not RunFolder.is_incomplete(sub)


def _joined(items):
    items = [str(x) for x in items]
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def ladder_resume_phrase(scene, out_dir):
    """What ``--resume`` does with an interrupted ladder's folder, from the state its levels are in: the
    finished levels kept, the level that was running continued from its newest checkpoint or (none
    written) run from the coarser level's kept flow, as the uninterrupted ladder does."""
    from .run import checkpoint_step

    levels = list(scene.run.resolutions)
    unit = level_key(scene)[2]
    subs = [level_folder(out_dir, n, scene) for n in levels]
    done = [n for n, sub in zip(levels, subs) if _finished(sub)]
    todo = [i for i, sub in enumerate(subs) if not _finished(sub)]
    kept = f"keeps the finished level{'s' if len(done) > 1 else ''} {_joined(done)} {unit} and " if done else ""
    if not todo:
        return f"{kept}writes the ladder's result (no level runs again)"
    i = todo[0]
    n = levels[i]
    step = checkpoint_step(latest_checkpoint(subs[i] / "checkpoints"))
    ci = scene.run.checkpoint_interval
    if step is not None:
        how = f"continues the {n} {unit} level from its newest checkpoint, step {step}"
    else:
        why = ("run.checkpoint_interval = 0 writes none" if ci <= 0 else
               f"the first is written at step {ci}, run.checkpoint_interval")
        if i == 0:
            start = "from rest"
        elif load_level_fields(subs[i - 1]) is not None:
            start = f"from the {levels[i - 1]} {unit} level's flow, as the uninterrupted ladder does"
        else:
            start = "from rest (the coarser level's flow was not kept)"
        how = f"runs the {n} {unit} level again from step 0, {start} (it had written no checkpoint: {why})"
    rest = levels[i + 1:]
    return kept + how + (f", then {_joined(rest)} {unit}" if rest else "")


def run_ladder(scene, out_dir, device=None, resume=False, overwrite=False, progress=True, log=None, on_start=None,
               lock=True):
    """Run ``scene`` at each of ``scene.run.resolutions``; returns (Results of the finest level with
    the ladder in ``extra``, the run folder).

    Every level's memory plan is checked before the first level runs, and the run folder is first
    written (an earlier run removed, with ``overwrite``) only once the first level to run has built
    its lattice: a refused input leaves an earlier run as it was.  Each level but the finest keeps
    its flow (:data:`~warp_lbmdem.run_folder.PROLONG_FIELDS`) until the next level has finished, so a
    resume starts a level that had written no checkpoint from the coarser level's flow, as the
    uninterrupted ladder did.  ``on_start`` and ``lock`` as :func:`warp_lbmdem.run.run_scene`'s."""
    from .packing import Packing
    from .run import check_finished_run, interrupt_note, run_scene
    from .simulation import scene_packing

    log = log or (lambda msg: None)
    check_ladder(scene)
    levels = list(scene.run.resolutions)
    key, row_key, unit = level_key(scene)
    lead = is_lead()
    folder = RunFolder(out_dir, resume=resume and lead, overwrite=overwrite, start=False, lock=lock and lead,
                       log=log)  # (other ranks: scratch)
    if lead:  # interrupted: the exception says what --resume will do
        folder.on_interrupt = lambda e: interrupt_note(e, folder, ladder_resume_phrase(scene, out_dir))
    with folder:
        t0 = time.perf_counter()
        level_scenes = [scene.with_overrides({key: int(n), "run.resolutions": None}) for n in levels]
        packing = None
        pk_file = folder.path / "packing.npz"
        if scene.kind == "permeability":  # one packing for every level (a sphere array has none)
            # (several MPI ranks: rank 0's folder decides; lead_value is the value itself on one rank)
            packing = lead_value(Packing.load(pk_file) if (resume and pk_file.exists()) else None)
        # every level's plan before anything runs: a generated packing's box estimated first (refused before
        # its deposition), then planned on the packing made
        check_levels_memory(level_scenes, packing, device, levels, unit)
        if scene.kind == "permeability" and packing is None:
            packing = scene_packing(scene, log=log)
            check_levels_memory(level_scenes, packing, device, levels, unit)
        started = []

        def begin():  # the first write: once the first level to run has passed its checks
            if started:
                return
            if on_start is not None:
                on_start()
            folder.start()
            if packing is not None and not pk_file.exists():
                packing.save(pk_file)
            started.append(True)

        rows = []
        fields = None
        last = None
        for i, n in enumerate(levels):
            sub = level_folder(out_dir, n, scene)
            level_scene = level_scenes[i]
            done = sub / "results.json"
            res = lead_value(json.loads(done.read_text()) if resume and done.exists() and
                             not RunFolder.is_incomplete(sub) else None)
            if res is not None:
                check_finished_run(sub, level_scene, res.get("scene_resolved"))
                rows.append(_row(n, res, reused=True, key=row_key))
                log(f"level {i + 1}/{len(levels)} ({n} {unit}): kept from the earlier run, k = {res['k_m_s']:.4g} m/s")
                # the next level (if it wrote no checkpoint) starts from this level's flow, as it did uninterrupted
                fields = lead_value(load_level_fields(sub) if i + 1 < len(levels) else None)
                if fields is None and i + 1 < len(levels):
                    log(f"  its flow ({PROLONG_FIELDS}) was not kept: the next level starts from its checkpoint, "
                        f"or from rest")
                continue
            log(f"level {i + 1}/{len(levels)}: {n} {'cells per voxel' if scene.kind == 'image' else 'cells per d50'}")
            keep = {}

            def grab(sim, sub=sub, i=i):
                keep["fields"] = sim.steady_fields()
                keep["shape"] = list(sim.shape)
                keep["started_from_coarser"] = bool(sim.initial_fields_used)
                if i + 1 < len(levels) and lead:  # (before the level's results.json: a resume always finds it)
                    save_level_fields(sub, keep["fields"])

            results, _ = run_scene(level_scene, sub, device=device,
                                   resume=lead_value(resume and RunFolder.is_incomplete(sub)),
                                   overwrite=overwrite, progress=progress, log=log, packing=packing,
                                   initial_fields=fields, on_finish=grab,
                                   desc=f"level {i + 1}/{len(levels)} ({n} {unit})", ladder_level=True,
                                   on_start=begin, lock=False)
            if lead:  # the coarser levels' flow is no longer needed: this level has finished
                drop_level_fields([level_folder(out_dir, m, scene) for m in levels[:i]])
            fields = keep["fields"]
            row = _row(n, results.as_dict(), key=row_key)
            row["lattice_shape"] = keep["shape"]
            row["started_from_coarser"] = keep["started_from_coarser"]
            rows.append(row)
            last = results
            log(f"  k = {results.k_m_s:.5g} m/s after {results.steps} steps ({results.wall_time_s:.1f} s)")
        begin()  # (every level kept: the folder starts here)
        if lead:
            drop_level_fields([level_folder(out_dir, m, scene) for m in levels])
        if last is None:  # every level was kept: read the finest again
            last = _results_from_folder(level_folder(out_dir, levels[-1], scene))
        study = convergence_study([level_n(r) for r in rows], [r["k_m_s"] for r in rows],
                                  expected_order=EXPECTED_ORDER)
        summary = ladder_summary(rows, study)
        results = last
        results.extra.pop("discretisation", None)  # (a single level's estimate: the ladder measured it)
        results.extra["ladder"] = summary
        results.extra["k_finest_m_s"] = summary["k_finest_m_s"]
        if math.isfinite(summary["k_extrapolated_m_s"]):
            results.k_m_s = summary["k_extrapolated_m_s"]
            results.K_m2 = results.k_m_s * scene.fluid.kinematic_viscosity_m2_s / G
        results.wall_time_s = time.perf_counter() - t0
        payload = results.as_dict()
        payload["k_band_m_s"] = summary["k_band_m_s"]
        payload["k_uncertainty"] = summary["uncertainty"]
        payload["scene_resolved"] = _scene_dict(scene)
        payload["levels_folder"] = "levels"
        from .plots import plot_resolution_ladder
        from .scene import scene_to_toml

        folder.write_text("scene.toml", scene_to_toml(scene))
        for name in ("scene.usda", "velocity_slice.png", "convergence.png"):  # the finest level's, at the top
            finest = level_folder(out_dir, levels[-1], scene) / name
            if finest.exists():
                folder.write_bytes(name, finest.read_bytes())
        plot_resolution_ladder(folder.file("resolution_ladder.png"), [level_n(r) for r in rows],
                               [r["k_m_s"] for r in rows], summary["k_extrapolated_m_s"], summary["k_band_m_s"],
                               summary["order_used"], title=f"{scene.name}: k against resolution")
        folder.write_json("results.json", payload)
        folder.finish()
    return results, Path(out_dir)


def _results_from_folder(path):
    """The Results of a finished run folder (its results.json), for a resumed ladder or sample set."""
    from .simulation import Results

    d = json.loads((Path(path) / "results.json").read_text())
    return Results(**{k: v for k, v in d.items() if k in Results.__dataclass_fields__})


def _scene_dict(scene):
    from .scene import scene_to_dict

    return scene_to_dict(scene)


def _row(n, res, reused=False, key="cells_per_diameter"):
    return {key: int(n), "k_m_s": float(res["k_m_s"]), "steps": int(res.get("steps", 0)),
            "converged": bool(res.get("converged", False)), "wall_time_s": float(res.get("wall_time_s", float("nan"))),
            "kept_from_earlier_run": reused}


def ladder_summary(rows, study):
    """The ladder's figures for results.json: levels, p, extrapolated k and its band.

    Outside the asymptotic range (the observed order far from the expected one, oscillating levels)
    the GCI takes Roache's conservative safety factor Fs = 3 instead of 1.25 and an order no higher
    than the formal one (an observed order above it makes the band shrink without reason: a
    30-grain lattice bed's 6/8/10 cells/d gave p = 10.8 and a band of ± 0.05 % that missed its
    16 cells/d value by 2.3 %), and the half-width is at least 1.25 times the data range of the
    three finest levels (after the data range Δ_M of Eça & Hoekstra 2014: where two levels agree by
    chance the GCI of the finest pair is small however far the levels are from the limit; the same bed's band with
    Fs = 3 and p = 2 alone was ± 2.3 % and held its 16 cells/d value by 0.03 %), and the flag
    says so; the extrapolation keeps the observed order."""
    from .convergence import gci

    d = study.as_dict()
    p = d.get("p")
    if not d.get("asymptotic") and len(rows) >= 3 and p is not None and math.isfinite(p) \
            and d.get("safety", 3.0) < 3.0:
        expected = float(d.get("p_expected") or EXPECTED_ORDER)
        p_band = min(p, expected) if p >= 0.5 else expected
        g = gci([level_n(r) for r in rows], [r["k_m_s"] for r in rows], p_band, safety=3.0)
        d["gci_fine"], d["safety"], d["p_band"] = g.gci_fine, g.safety, p_band
        d["warnings"] = list(d.get("warnings", [])) + [
            f"not in the asymptotic range: the GCI uses Fs = 3 and p = {p_band:.3g}"]
    k1 = float(rows[-1]["k_m_s"])
    k_ext = float(d["f_ext"]) if d.get("f_ext") is not None else float("nan")
    gci = float(d["gci_fine"]) if d.get("gci_fine") is not None else float("nan")
    # the GCI is a band on the finest level; the same half-width is put about the extrapolated value,
    # which it must contain to be of use (Roache: the GCI band brackets the grid-converged value)
    half = gci * abs(k1) if math.isfinite(gci) else float("nan")
    floor = None
    if not d.get("asymptotic") and len(rows) >= 3 and math.isfinite(half):
        ks = [float(r["k_m_s"]) for r in rows[-3:]]  # the levels the study's order and GCI come from
        floor = DATA_RANGE_FACTOR * (max(ks) - min(ks))
        d["data_range_half_width_m_s"] = floor
        if floor > half:
            half = floor
            d["band_from"] = "data range"
            d["warnings"] = list(d.get("warnings", [])) + [
                f"the band's half-width is {DATA_RANGE_FACTOR:g} × the levels' data range ({floor:.4g} m/s), "
                "larger than the GCI (after Eça & Hoekstra 2014)"]
    centre = k_ext if math.isfinite(k_ext) else k1
    band = [centre - half, centre + half] if math.isfinite(half) else [float("nan"), float("nan")]
    lo_f, hi_f = k1 - half, k1 + half
    if math.isfinite(half) and (band[0] <= 0.0 or lo_f <= 0.0) and k1 > 0:
        # a permeability is positive: a band that reaches k ≤ 0 holds no information (levels too coarse or
        # too few for the GCI), so none is given
        d["warnings"] = list(d.get("warnings", [])) + [
            f"the band cannot be estimated: the GCI's half-width ({half:.4g} m/s) reaches k ≤ 0 about "
            f"{centre:.4g} m/s (levels {'/'.join(str(level_n(r)) for r in rows)}: too coarse or too few; add a "
            f"finer level, three levels or more)"]
        d["band_from"] = "cannot be estimated"
        half = float("nan")
        band = [float("nan"), float("nan")]
        lo_f = hi_f = float("nan")
    return {
        "levels": rows,
        "k_finest_m_s": k1,
        "k_extrapolated_m_s": k_ext,
        "k_band_m_s": band,
        "k_band_finest_m_s": [lo_f, hi_f],
        "observed_order": d.get("p_observed"),
        "order_used": d.get("p"),
        "gci_fine": gci,
        "asymptotic": bool(d.get("asymptotic")),
        "warnings": list(d.get("warnings", [])),
        "study": d,
        "uncertainty": {
            "relative": (half / abs(centre)) if math.isfinite(half) and centre else float("nan"),
            "holds": [("discretisation (GCI of the finest level, Celik et al. 2008, Fs = %.2f)" % d.get("safety", float("nan")))
                      if floor is None or floor <= gci * abs(k1) else
                      "discretisation (%g × the finest three levels' data range, above the GCI: after Eça & Hoekstra 2014)"
                      % DATA_RANGE_FACTOR],
            "excludes": ["sample-to-sample scatter of the packing (one seed)", "the time-convergence tolerance "
                         "(run.convergence_tol)"],
        },
    }


def uncertainty_line(summary):
    """One line for the terminal: the extrapolated k with its band, the finest level, p."""
    lo, hi = summary["k_band_m_s"]
    k = summary["k_extrapolated_m_s"]
    lv = summary["levels"]
    n = "/".join(str(level_n(r)) for r in lv)
    unit = "cells/voxel" if "cells_per_voxel" in lv[-1] else "cells/d"
    if not math.isfinite(k):
        return (f"k = {summary['k_finest_m_s']:.4g} m/s at {level_n(lv[-1])} {unit} (levels {n}: no "
                f"extrapolation: {'; '.join(summary['warnings']) or 'levels do not converge'})")
    if not (_finite(lo) and _finite(hi)):
        why = next((w for w in summary["warnings"] if w.startswith("the band cannot be estimated")),
                   "the band cannot be estimated")
        return (f"k = {k:.4g} m/s extrapolated (levels {n} {unit}, p = {summary['order_used']:.2f}; finest level "
                f"{summary['k_finest_m_s']:.4g} m/s), no uncertainty band: {why}")
    rel = summary["uncertainty"]["relative"]
    st = summary["study"]
    flag = "" if summary["asymptotic"] else (
        f"\n  levels outside the asymptotic range ({st.get('convergence', '?')}, p = {summary['order_used']:.2f} "
        f"against {st.get('p_expected', EXPECTED_ORDER):g}): " + (
            f"band {DATA_RANGE_FACTOR:g} × the levels' data range, wider than the GCI (after Eça & Hoekstra 2014)"
            if st.get("band_from") == "data range" else
            f"band with Roache's Fs = {st.get('safety', 3):g} and p = {st.get('p_band', summary['order_used']):.3g}"))
    return (f"k = {k:.4g} m/s ± {rel * 100:.1f} % [{lo:.4g}, {hi:.4g}] (grid-converged, levels {n} {unit}, "
            f"p = {summary['order_used']:.2f}; finest level {summary['k_finest_m_s']:.4g} m/s){flag}")


# ---------------------------------------------------------------------------- single levels
def default_resolutions(scene):
    """The ladder ``--converge`` runs when the scene names none: the scene's cells per diameter N
    and two finer levels (N, 4N/3, 5N/3, rounded), the ratios that kept the default bed's
    extrapolation within 2 % of its fine-grid limit (docs/accuracy.md).  An image: its cells per
    voxel c and 2c, 3c (the voxel geometry on lattices 2 and 3 times finer)."""
    if scene.kind == "image":
        c = int(scene.image.cells_per_voxel)
        return [c, 2 * c, 3 * c]
    n = int(scene.domain.cells_per_diameter)
    return [n, int(round(n * 4 / 3)), int(round(n * 5 / 3))]


def single_level_line(results):
    """The terminal line of a single-level run: k with its estimated discretisation error."""
    d = results.extra["discretisation"]
    e = d["relative"]
    if not math.isfinite(e):
        return f"  discretisation error of k: {d['basis']}"
    if "model" not in d:  # measured against an exact solution
        return f"  discretisation error of k = {e * 100:+.2f} % ({d['basis']})"
    k_inf = results.k_m_s / (1.0 + e)
    return (f"  discretisation error of k ≈ {e * 100:+.1f} %, grid-converged k ≈ {k_inf:.4g} m/s (estimated from the "
            f"default bed's measured convergence with {d.get('model', '?')}; lbmdem run --converge measures this "
            f"sample's own)")


# ---------------------------------------------------------------------------- several samples
def sample_scene(scene, i, level=None):
    """The scene of the i-th of particles.seeds: that seed (with its particles.seeds_deposition_s), one
    packing; ``level``: at that one resolution (domain.cells_per_diameter) instead of the ladder."""
    p = scene.particles
    ov = {"particles.seed": int(p.seeds[i]), "particles.seeds": None, "particles.seeds_deposition_s": None,
          "run.sample_resolutions": "each"}
    if p.seeds_deposition_s is not None:
        ov["particles.deposition_s"] = float(p.seeds_deposition_s[i])
    if level is not None:
        ov.update({"run.resolutions": None, "domain.cells_per_diameter": int(level)})
    return scene.with_overrides(ov)


def run_samples(scene, out_dir, device=None, resume=False, overwrite=False, progress=True, log=None, lock=True):
    """``particles.seeds``: one packing per seed, each run (a ladder with run.resolutions) into
    ``samples/seed_S/``; the run folder's results.json reports the mean k over the samples, their
    scatter and the discretisation band.  Returns (Results, folder) as run_scene does.  The memory
    plan (every level of a sample's ladder, the packings' boxes estimated) is checked before the first
    sample runs; the folder is first written once the first sample to run has passed its checks."""
    from .run import check_finished_run, interrupt_note, run_scene
    from .scene import scene_to_dict, scene_to_toml

    log = log or (lambda msg: None)
    seeds = list(scene.particles.seeds)
    from .scene import check_model_plan

    mc = check_model_plan(scene) if scene.run.sample_resolutions == "model" else None
    lead = is_lead()
    folder = RunFolder(out_dir, resume=resume and lead, overwrite=overwrite, start=False, lock=lock and lead,
                       log=log)  # (other ranks: scratch)
    state = {"i": 0}
    if lead:  # interrupted: the exception says what --resume will do
        folder.on_interrupt = lambda e: interrupt_note(e, folder, _samples_phrase(seeds, out_dir, state["i"], e))
    with folder, contextlib.ExitStack() as stack:
        t0 = time.perf_counter()
        # (without run.resolutions every packing runs its one level: "first" changes nothing)
        first_only = scene.run.sample_resolutions == "first" and scene.run.resolutions is not None
        n0 = min(scene.run.resolutions) if first_only else None
        sample_scenes = [sample_scene(scene, i, level=n0 if first_only and i > 0 else None) for i in range(len(seeds))]
        first = sample_scenes[0]
        if first.run.resolutions is not None:
            check_ladder(first)
            key, _, unit = level_key(first)
            lv = list(first.run.resolutions)
            check_levels_memory([first.with_overrides({key: int(n), "run.resolutions": None}) for n in lv], None, device,
                                lv, unit)
        else:
            n = first.domain.cells_per_diameter
            check_levels_memory([first], None, device, [n], level_key(first)[2])
        started = []

        def begin():  # the first write: once the first sample to run has passed its checks
            if not started:
                folder.start()
                started.append(True)

        per = []
        last = None
        # the one-level samples that start afresh are deposited in worker processes meanwhile (one process:
        # none); a resumed sample's packing is its folder's
        from .distributed import world
        from .prepack import Prepacker

        fresh = {i: sc for i, sc in enumerate(sample_scenes)
                 if sc.run.resolutions is None and not (resume and (Path(out_dir) / "samples" / f"seed_{int(seeds[i])}").exists())}
        prepack = Prepacker(fresh if world() is None and len(fresh) > 1 else {}, device)
        stack.callback(prepack.close)
        for i, seed in enumerate(seeds):
            state["i"] = i
            sub = Path(out_dir) / "samples" / f"seed_{int(seed)}"
            # (the first seed's calibration, particles.deposition_s, is tried first for every seed, unless
            # particles.seeds_deposition_s gives each seed its own)
            # (with run.sample_resolutions = "first": the coarsest level only, taken to the limit by the first
            # ladder's ratio)
            sc = sample_scenes[i]
            log(f"sample {i + 1}/{len(seeds)}: particles.seed = {seed}"
                + (f" ({n0} cells/d50, the first packing's grid ratio)" if first_only and i > 0 else ""))
            d = lead_value(json.loads((sub / "results.json").read_text()) if resume and (sub / "results.json").exists()
                           and not RunFolder.is_incomplete(sub) else None)
            if d is not None:
                check_finished_run(sub, sc, d.get("scene_resolved"))
                lad = (d.get("extra") or {}).get("ladder")
                # (run.resolutions may change on a resume: a kept sample must have run what this scene asks)
                ran = [level_n(r) for r in lad["levels"]] if lad else None
                want = list(sc.run.resolutions) if sc.run.resolutions is not None else None
                if ran != want or (want is None and int(d.get("scene_resolved", {}).get("domain", {}).get(
                        "cells_per_diameter", sc.domain.cells_per_diameter)) != sc.domain.cells_per_diameter):
                    raise SceneError(f"{sub}: the finished sample ran {'levels ' + str(ran) if ran else 'one level'}, "
                                     f"this scene asks for {'levels ' + str(want) if want else 'one level'} "
                                     f"(run.resolutions, run.sample_resolutions): run it again with --overwrite")
                per.append({"seed": int(seed), "k_run_m_s": float(d["k_m_s"]), "porosity": float(d["porosity"]),
                            "k_band_m_s": d.get("k_band_m_s"), "kept_from_earlier_run": True,
                            "levels": lad["levels"] if lad else None, "converged": bool(d.get("converged", True))})
                continue
            again = lead_value(resume and RunFolder.is_incomplete(sub))
            if sc.run.resolutions is not None:
                res, _ = run_ladder(sc, sub, device=device, resume=again, overwrite=overwrite, progress=progress, log=log,
                                    on_start=begin, lock=False)
                band = res.extra["ladder"]["k_band_m_s"]
                levels = res.extra["ladder"]["levels"]
            else:
                res, _ = run_scene(sc, sub, device=device, resume=again, overwrite=overwrite, progress=progress, log=log,
                                   on_start=begin, lock=False, packing=None if again else prepack.get(i))
                band = levels = None
            per.append({"seed": int(seed), "k_run_m_s": float(res.k_m_s), "porosity": float(res.porosity),
                        "k_band_m_s": band, "kept_from_earlier_run": False, "levels": levels,
                        "converged": bool(res.converged)})
            last = res
        per = _sample_k(per, n0, mc)
        begin()  # (every sample kept: the folder starts here)
        summary = samples_summary(per)
        if mc is not None:  # what took each packing to the grid limit, and on what basis
            summary["grid_model"] = {k: mc[k] for k in ("model", "relative", "uncertainty", "packing_spread_relative",
                                                        "levels", "basis")}
        if last is None:
            last = _results_from_folder(Path(out_dir) / "samples" / f"seed_{seeds[-1]}")
        results = last
        results.k_m_s = summary["k_mean_m_s"]
        results.K_m2 = results.k_m_s * scene.fluid.kinematic_viscosity_m2_s / G
        results.porosity = summary["porosity_mean"]
        results.porosity_uncertainty = summary["porosity_std"]
        results.extra["samples"] = summary
        results.wall_time_s = time.perf_counter() - t0
        payload = results.as_dict()
        # one packing's lattice measurements would read as the sand's: they stay in samples/seed_S/
        for key in SAMPLE_SET_DROPS:
            payload.pop(key, None)
        payload["extra"] = {"samples": summary}
        payload["converged"] = all(bool(p.get("converged", True)) for p in per)
        payload["k_band_m_s"] = summary["k_band_m_s"]
        payload["k_uncertainty"] = summary["uncertainty"]
        payload["scene_resolved"] = scene_to_dict(scene)
        payload["samples_folder"] = "samples"
        import warp as wp

        payload["warp_version"] = wp.__version__
        payload["device"] = wp.get_device(device).alias
        payload["device_name"] = wp.get_device(device).name
        folder.write_text("scene.toml", scene_to_toml(scene))
        # the first packing's pictures and USD scene at the top, as a ladder shows its finest level's
        first_dir = Path(out_dir) / "samples" / f"seed_{int(seeds[0])}"
        for name in SAMPLE_SET_SHOWS:
            if lead and (first_dir / name).is_file():
                folder.write_bytes(name, (first_dir / name).read_bytes())
        folder.write_json("results.json", payload)
        folder.finish()
    return results, Path(out_dir)


#: the keys of one run that a sample set's results.json leaves out (each sample's results.json has them)
SAMPLE_SET_DROPS = ("steps", "hydraulic_gradient", "discharge_velocity_m_s", "pressure_drop_pa", "reynolds", "mach",
                    "carman_kozeny_k_m_s", "history", "units", "counters")

#: the files of the first packing a sample set's folder shows at its top
SAMPLE_SET_SHOWS = ("scene.usda", "velocity_slice.png", "convergence.png", "resolution_ladder.png")


def _samples_phrase(seeds, out_dir, i, exc):
    """What ``--resume`` does with an interrupted sample set: keep the finished samples, continue the
    one that was running (as its own ladder or run would: ``exc.resume_phrase`` of that sample)."""
    subs = [Path(out_dir) / "samples" / f"seed_{int(s)}" for s in seeds]
    done = [s for s, sub in zip(seeds, subs) if _finished(sub)]
    kept = f"keeps the finished sample{'s' if len(done) > 1 else ''} of seed {_joined(done)} and " if done else ""
    todo = [j for j, sub in enumerate(subs) if not _finished(sub)]
    if not todo:
        return f"{kept}writes the samples' result (no sample runs again)"
    j = todo[0]
    inner = getattr(exc, "resume_phrase", None) if getattr(exc, "run_folder", None) == subs[j] else None
    how = f"for seed {seeds[j]} {inner}" if inner and subs[j].is_dir() else f"runs seed {seeds[j]} from its start"
    rest = seeds[j + 1:]
    return kept + how + (f", then seed {_joined(rest)}" if rest else "")


def _sample_k(per, n0=None, model=None):
    """Each sample's k: its own (a ladder's extrapolated k, or its one level's); with ``n0`` (the first
    sample alone ran the ladder) every other sample's level at n0 cells/d50 times the first ladder's ratio
    of extrapolated k to its level at n0; with ``model`` (convergence_model.model_correction: run.sample_resolutions
    = "model") every sample's one level divided by 1 + e, its band ± the model's uncertainty."""
    if model is not None:
        out = []
        for p in per:
            q = {k: v for k, v in p.items() if k not in ("levels", "k_run_m_s")}
            k = p["k_run_m_s"] / (1.0 + model["relative"])
            q.update(k_m_s=k, k_level_m_s=p["k_run_m_s"], grid_model_relative=model["relative"],
                     k_band_m_s=[k * (1.0 - model["uncertainty"]), k * (1.0 + model["uncertainty"])])
            out.append(q)
        return out
    out = []
    ratio = None
    if n0 is not None:
        first = per[0]
        k_n0 = next((float(r["k_m_s"]) for r in first["levels"] or () if level_n(r) == int(n0)), None)
        if k_n0 is None:
            raise SceneError(f"the first packing's ladder has no level at {n0}: its ratio cannot take the others "
                             f"to the limit (run it again with --overwrite)")
        ratio = first["k_run_m_s"] / k_n0
    for i, p in enumerate(per):
        q = {k: v for k, v in p.items() if k != "levels"}
        if ratio is not None and i > 0:
            q.update(k_m_s=ratio * p["k_run_m_s"], k_level_m_s=p["k_run_m_s"], level_cells_per_diameter=int(n0),
                     grid_ratio=ratio)
        else:
            q["k_m_s"] = p["k_run_m_s"]
        del q["k_run_m_s"]
        out.append(q)
    return out


# two-sided 95 % quantiles of Student's t for 1..30 degrees of freedom
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def student_t975(dof: int) -> float:
    """The two-sided 95 % quantile of Student's t with ``dof`` degrees of freedom (beyond 30: the
    Cornish–Fisher expansion about the normal quantile, within 1e-4)."""
    if dof < 1:
        return float("nan")
    if dof <= len(_T975):
        return _T975[dof - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * dof) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * dof**2)


def samples_summary(per):
    """The sand's k from several packings: their mean; the sampling part of the band, the 95 % t-interval
    of the mean (t(0.975, n−1) s / √n); the grid part, the mean relative half-width of the samples' ladder
    bands (GCI, or its data-range floor; with run.sample_resolutions = "first" the first ladder's, which
    every sample's k takes through the grid ratio); the band their sum in quadrature (independent sources,
    both at about 95 %)."""
    k = np.array([p["k_m_s"] for p in per], dtype=float)
    n = k.size
    mean = float(k.mean())
    std = float(k.std(ddof=1)) if n > 1 else float("nan")
    sem = std / math.sqrt(n)
    sampling_rel = student_t975(n - 1) * sem / mean
    disc = [0.5 * (p["k_band_m_s"][1] - p["k_band_m_s"][0]) / p["k_m_s"] for p in per
            if p.get("k_band_m_s") and all(_finite(x) for x in p["k_band_m_s"])]
    # a sample whose ladder could not give a band: the band of the mean cannot be estimated either
    unestimated = [p for p in per if p.get("k_band_m_s") and not all(_finite(x) for x in p["k_band_m_s"])]
    disc_rel = float(np.mean(disc)) if disc and not unestimated else float("nan")
    total = math.sqrt(sampling_rel**2 + (disc_rel**2 if math.isfinite(disc_rel) else 0.0))
    holds = [f"sampling: the 95 % t-interval of the mean over {n} packings (t = {student_t975(n - 1):.3g}, "
             f"{n - 1} degrees of freedom)"]
    if unestimated:
        total = float("nan")
        holds.append(f"no band: the discretisation band of {len(unestimated)} sample ladder(s) cannot be estimated")
    elif math.isfinite(disc_rel) and any("grid_model_relative" in p for p in per):
        holds.append("grid: the measured convergence model's uncertainty (each packing's one level taken to the "
                     "grid limit by the default bed's measured convergence), added in quadrature")
    elif math.isfinite(disc_rel):
        holds.append("grid: the " + ("first packing's ladder band (GCI, or its data-range floor), which the other "
                                     "packings take through its grid ratio" if any("grid_ratio" in p for p in per)
                                     else "mean band half-width (GCI, or its data-range floor) of the samples' "
                                          "ladders") + ", added in quadrature")
    else:
        holds.append("no grid part (one level a sample: run.resolutions measures it)")
    poro = np.array([p["porosity"] for p in per], dtype=float)
    return {"samples": per, "k_mean_m_s": mean, "k_std_m_s": std, "k_sem_m_s": sem,
            "scatter_relative": std / mean, "sampling_relative": sampling_rel, "discretisation_relative": disc_rel,
            "k_band_m_s": [mean * (1.0 - total), mean * (1.0 + total)],
            "porosity_mean": float(poro.mean()), "porosity_std": float(poro.std(ddof=1)) if n > 1 else float("nan"),
            "uncertainty": {"relative": total, "sampling_relative": sampling_rel, "grid_relative": disc_rel,
                            "holds": holds}}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def samples_line(summary):
    lo, hi = summary["k_band_m_s"]
    n = len(summary["samples"])
    if not math.isfinite(summary["uncertainty"]["relative"]):
        return (f"k = {summary['k_mean_m_s']:.4g} m/s (mean of {n} packings: scatter "
                f"{summary['scatter_relative'] * 100:.1f} % between them), no uncertainty band: "
                f"{summary['uncertainty']['holds'][-1].removeprefix('no band: ')}")
    d = summary["discretisation_relative"]
    dtext = f", grid ±{d * 100:.1f} %" if math.isfinite(d) else ", grid not measured"
    return (f"k = {summary['k_mean_m_s']:.4g} m/s ± {summary['uncertainty']['relative'] * 100:.1f} % "
            f"[{lo:.4g}, {hi:.4g}] (the sand: mean of {n} packings; sampling "
            f"±{summary['sampling_relative'] * 100:.1f} %{dtext}; scatter {summary['scatter_relative'] * 100:.1f} % "
            f"between them)")
