"""The run workflow: scene → Simulation → run folder (results.json, USD, PNG, checkpoints).

Every file is written atomically (temporary name, then rename); a run that fails before
writing anything leaves no folder behind; ``resume=True`` continues from the last
checkpoint of an interrupted run.
"""

import hashlib
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import warp as wp

from .dem import ContactState, ParticleState
from .errors import LbmDemError, SceneError
from .kernels.lattice import Q
from .atomic import to_jsonable
from .checkpoints import load_checkpoint, save_checkpoint
from .plots import plot_convergence, plot_velocity_slice
from .run_folder import RunFolder
from .usd import UsdSceneWriter
from .scene import load_scene, scene_to_dict, scene_to_toml
from .simulation import Simulation

__all__ = ["run_scene"]


# what a checkpoint of a scene with moving grains holds besides the fluid: the grains' state, their
# contact history, the cell flags (moving bounce-back nodes and placeholders) and the positions of
# the last voxelisation (re-voxelised on restore: the same ε field the flags were made with)
_DEM_ARRAYS = ParticleState.ARRAYS
_CONTACT_ARRAYS = ContactState.ARRAYS


# ----------------------------------------------------------------------------- resume fingerprint
# Each checkpoint's meta records the resolved scene (scene_to_dict, every key) and a hash of the
# packing the run used; a resume compares them with the scene and packing it is given and refuses a
# difference (SceneError: exit 2), which would otherwise continue the old state under the new scene
# and report a k of neither, or crash on a lattice of another shape.  Every physical and numerical
# key is compared, except these, which may change on resume without changing what a step computes:
RESUME_MAY_CHANGE = frozenset({
    # labels: the run's name and free text
    "scene.name", "scene.description",
    # where the run stops, not what its steps do (resuming to run longer, or to a tighter tolerance,
    # is what --resume is for); a fluidization's are per gradient step: kept for it, below
    "run.max_steps", "run.min_steps", "run.convergence_tol", "run.stop_height_m",
    # outputs: how often a checkpoint is written, how many USD frames
    "run.checkpoint_interval", "run.output_frames",
    # guards that stop a run with an error, never change a step (raised to get past that error)
    "run.dem_substeps_max", "run.allow_fast_particles",
    # drivers of run_ladder / run_samples: run_scene runs one level at domain.cells_per_diameter and
    # one packing of particles.seed, which are compared
    "run.resolutions", "particles.seeds",
    # where the populations are stored: the same steps bit for bit (a checkpoint holds every cell)
    "fluid.storage",
    # the packing file's path: compared by content instead (the packing hash), so the same file
    # moved resumes and a different file at the same path is refused
    "particles.file",
})
# a fluidization's finished gradient steps ran under these: changing them would mix two tables
_FLUIDIZATION_KEEPS = frozenset({"run.max_steps", "run.min_steps", "run.convergence_tol"})


def _flat_scene(scene_dict):
    """{"fluid.tau": 0.8, ...} of a scene_to_dict(-like) nested dict, JSON-normalised (lists, plain
    numbers), as a checkpoint's meta gives it back."""
    flat = {f"{sec}.{k}": v for sec, body in scene_dict.items() if isinstance(body, dict) for k, v in body.items()}
    return json.loads(json.dumps(to_jsonable(flat), allow_nan=False))


def _compared_keys(kind):
    return RESUME_MAY_CHANGE - _FLUIDIZATION_KEEPS if kind == "fluidization" else RESUME_MAY_CHANGE


def scene_differences(old_scene_dict, new_scene):
    """[(key, old, new)] of the keys a resume compares (every key but :data:`RESUME_MAY_CHANGE`) that
    differ between a recorded scene (scene_to_dict form) and ``new_scene``.  A key only one side
    knows (another version's schema) is not compared."""
    old, new = _flat_scene(old_scene_dict), _flat_scene(scene_to_dict(new_scene))
    skip = _compared_keys(new_scene.kind)
    return [(k, old[k], new[k]) for k in new if k in old and k not in skip and old[k] != new[k]]


def packing_fingerprint(packing):
    """sha256 (hex) of a packing's grains and box: positions, radii (float64), box_lo, box_hi and the
    periodic flags; None without a packing."""
    if packing is None:
        return None
    h = hashlib.sha256()
    for name in ("positions", "radii", "box_lo", "box_hi"):
        a = np.ascontiguousarray(np.asarray(getattr(packing, name), dtype=np.float64))
        h.update(name.encode() + str(a.shape).encode() + a.tobytes())
    h.update(b"periodic" + np.asarray(packing.periodic, dtype=bool).tobytes())
    return h.hexdigest()


def _fmt_value(v):
    return repr(v) if isinstance(v, str) else json.dumps(v)


def _mismatch_error(out_path, against, lines):
    body = "\n".join(f"  {line}" for line in lines)
    return SceneError(
        f"cannot resume run folder '{out_path}': the scene and packing given do not match {against} (old → new):\n"
        f"{body}\ncontinuing the old state under another scene would report a result of neither; resume with "
        f"the original scene and packing (the folder's scene.toml and packing.npz), or use --overwrite to start "
        f"this scene again")


def _reference(folder, ck, log):
    """What a resume is checked against: (recorded scene dict or None, packing hash or None, what it
    is).  A checkpoint of this version records both; an older one's scene is read from the folder's
    scene.toml (written by the segment that wrote the checkpoint) and its packing from packing.npz."""
    fp = ck[3].get("fingerprint") if ck is not None else None
    if isinstance(fp, dict) and isinstance(fp.get("scene"), dict):
        return fp["scene"], fp.get("packing_sha256"), f"the run that wrote {ck[0].parent.name}/{ck[0].name}"
    if ck is not None:
        log(f"warning: checkpoint {ck[0].name} records no scene fingerprint (written by an older version): the "
            f"scene is checked against the run folder's scene.toml only")
    pk_hash = None
    pk_file = folder.path / "packing.npz"
    if pk_file.exists():
        from .packing import Packing

        pk_hash = packing_fingerprint(Packing.load(pk_file))
    toml = folder.path / "scene.toml"
    if not toml.exists():
        return None, pk_hash, "the run folder's packing.npz"
    try:
        recorded = scene_to_dict(load_scene(toml))
    except SceneError as e:
        log(f"warning: the run folder's scene.toml cannot be read back ({e}): the scene is not checked")
        recorded = None
    return recorded, pk_hash, "the run recorded in the run folder's scene.toml (and packing.npz)"


def _check_packing(ref_hash, packing, what, against, out_path, scene):
    """Refuse ``packing`` (the one this resume would use, from ``what``) unless its hash is the
    recorded one."""
    if ref_hash is None or packing is None:
        return
    new = packing_fingerprint(packing)
    if new != ref_hash:
        line = f"the packing ({what}): sha256 {ref_hash[:12]}… → {new[:12]}… (other grains or box)"
        if what.startswith("particles.file"):
            line = f"particles.file {_fmt_value(scene.particles.file)} holds another packing than the run's: " \
                   f"sha256 {ref_hash[:12]}… → {new[:12]}…"
        raise _mismatch_error(out_path, against, [line])


def check_finished_run(sub, scene, recorded_dict):
    """A resumed ladder or sample set keeps a finished level's result: refuse it (SceneError, the keys
    named) when the scene that level ran (its results.json ``scene_resolved``) is not ``scene``."""
    if not isinstance(recorded_dict, dict):
        return
    diff = scene_differences(recorded_dict, scene)
    if diff:
        raise _mismatch_error(sub, f"the finished run in '{sub}' (its results.json)",
                              [f"{k}: {_fmt_value(a)} → {_fmt_value(b)}" for k, a, b in diff])


def _checkpoint_to_resume(folder, log):
    """The newest intact checkpoint (path, step, arrays, meta) or None; a corrupt newer one is named
    and skipped, and a folder whose checkpoints are all unreadable is refused (SceneError)."""
    loaded, bad = folder.load_latest_intact_checkpoint()
    if bad and loaded is None:
        names = "\n".join(f"  {why}" for _, why in bad)
        raise SceneError(f"cannot resume run folder '{folder.path}': no checkpoint can be read:\n{names}\n"
                         f"use --overwrite to start the run again")
    for p, why in bad:
        log(f"warning: {why}; resuming from the previous checkpoint, {loaded[0].name}")
    return loaded, bad


def _checkpoint_arrays(sim):
    # f as stored (fp16: (f - w) × 2^12), with the scale, so a checkpoint written before the scale
    # existed (no "f_storage_scale": 1) is restored right; every lattice cell, whatever
    # fluid.storage, so a run resumes with the other storage too
    arrays = {"f": sim.fluid_state.f_lattice(), "f_storage_scale": np.float64(sim.fluid_model.storage_scale)}
    for key, values in sim.history.items():
        arrays[f"history__{key}"] = np.asarray(values, dtype=np.int64 if key == "step" else np.float64)
    if getattr(sim, "moving", False):
        st = sim.dem_state
        c = st.contacts
        arrays.update({f"dem__{k}": getattr(st, k).numpy() for k in _DEM_ARRAYS})
        arrays.update({f"contacts__{k}": getattr(c, k).numpy() for k in _CONTACT_ARRAYS})
        arrays["flags"] = sim.fluid_model.flags.numpy()
        arrays["pos_voxelised"] = sim._pos_voxelised.numpy()
        arrays["moving_scalars"] = np.array([st.time, st.step_count, sim.dem_steps, sim.psm.voxelisations,
                                             int(bool(c.needs_rebuild)), c.builds], dtype=np.float64)
    progress = getattr(sim, "fluidization_progress", None)
    if progress is not None:  # the gradient steps finished so far and the one running
        arrays["fluidization_progress"] = np.asarray(json.dumps(progress, default=lambda o: o.item()))
    return arrays


def _put(obj, name, values):
    """Write a checkpointed array back: in place when the shape matches, else a new array (a contact
    list that had grown)."""
    a = getattr(obj, name)
    if tuple(a.shape) == tuple(values.shape):
        a.assign(wp.array(values, dtype=a.dtype, device=a.device))
    else:
        setattr(obj, name, wp.array(values, dtype=a.dtype, device=a.device))


def _restore(sim, step, arrays):
    f = arrays["f"]
    m = sim.fluid_model
    if np.asarray(f).size != Q * m.cell_count:  # (a scene check missed: a checkpoint without fingerprint)
        raise SceneError(f"the checkpoint holds {np.asarray(f).size // Q} lattice cells, this scene's lattice "
                         f"{tuple(m.shape)} has {m.cell_count}: it was written for another scene or resolution; "
                         f"use --overwrite to start this scene again")
    saved_scale = float(arrays["f_storage_scale"]) if "f_storage_scale" in arrays else 1.0
    if saved_scale != sim.fluid_model.storage_scale:
        f = f.astype(np.float64) * (sim.fluid_model.storage_scale / saved_scale)
    sim.fluid_state.set_f_lattice(f)
    sim.step_count = int(step)
    sim.fluid_solver.steps_done = int(step)
    sim.history = {}
    for name, values in arrays.items():
        if name.startswith("history__"):
            key = name[len("history__"):]
            sim.history[key] = [int(v) for v in values] if key == "step" else [float(v) for v in values]
    if getattr(sim, "moving", False):
        if "moving_scalars" not in arrays:
            raise LbmDemError("this checkpoint holds the fluid only (written before moving grains could resume); "
                              "start the run again without --resume")
        st = sim.dem_state
        c = st.contacts
        for k in _DEM_ARRAYS:
            _put(st, k, arrays[f"dem__{k}"])
        for k in _CONTACT_ARRAYS:
            _put(c, k, arrays[f"contacts__{k}"])
        c.capacity = int(c.neighbours.shape[1])
        c._next = None
        t, n_dem, dem_steps, vox, rebuild, builds = arrays["moving_scalars"].tolist()
        st.time, st.step_count = float(t), int(n_dem)
        c.needs_rebuild = bool(rebuild)
        c.host_builds = int(builds)
        sim.dem_steps = int(dem_steps)
        _put(sim.fluid_model, "flags", arrays["flags"])
        _put(sim, "_pos_voxelised", arrays["pos_voxelised"])
        sim.psm.update(sim._pos_voxelised, st.velocity, st.angular_velocity, sim._grain_radius_si, check=False)
        sim.psm._host_voxelisations = int(vox)
    if sim.scene.kind == "fluidization":
        if "fluidization_progress" not in arrays:
            raise LbmDemError("this checkpoint does not hold the fluidization's gradient steps (written by an older "
                              "version); start the run again without --resume")
        sim.fluidization_resume = json.loads(str(arrays["fluidization_progress"]))


def _rank_dir(shared):
    return Path(shared) / "checkpoints" / "ranks"


def _rank_file(shared, rank, step):
    """A rank's checkpoint file of a run on several MPI ranks (its block of the lattice; the rest as rank 0's)."""
    p = _rank_dir(shared) / f"rank_{int(rank):05d}_step_{int(step):09d}.npz"
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def _check_rank_count(loaded, ranks):
    """A checkpoint resumes on the rank count that wrote it (each rank file holds one block)."""
    wrote = int((loaded[3].get("mpi") or {}).get("ranks", 1))
    if wrote != ranks:
        how = f"mpiexec -n {wrote} lbmdem run ... --resume" if wrote > 1 else "lbmdem run ... --resume without mpiexec"
        raise SceneError(f"checkpoint '{loaded[0].name}' was written by {wrote} MPI rank(s), this run has {ranks}: each "
                         f"rank's file holds its own block of the lattice; resume with {how}")


def _rank_checkpoint(comm, shared, loaded, log):
    """Several ranks resuming: rank 0's choice of checkpoint (step and the rank count that wrote it) to every
    rank, and each rank's own block from its rank file; a rank file that cannot be read stops every rank
    with the files named."""
    info = None
    if comm.Get_rank() == 0 and loaded is not None:
        _check_rank_count(loaded, comm.Get_size())
        info = loaded[1]
    step = comm.bcast(info, root=0)
    if step is None:
        return None
    err, mine = None, None
    try:
        path = _rank_file(shared, comm.Get_rank(), step)
        st, arrays, meta = load_checkpoint(path)
        mine = (path, st, arrays, meta) if comm.Get_rank() != 0 else (loaded[0], st, arrays, loaded[3])
    except (LbmDemError, OSError) as e:
        err = f"rank {comm.Get_rank()}: {e}"
    errs = [e for e in comm.allgather(err) if e]
    if errs:
        raise SceneError("cannot resume: the rank files of checkpoint step " f"{step} do not all read back:\n  " +
                         "\n  ".join(errs) + "\nuse --overwrite to start the run again")
    return mine


def checkpoint_step(path):
    """The step of a checkpoint file ``step_NNNNNNNNN.npz`` (None for another name)."""
    m = re.fullmatch(r"step_(\d+)\.npz", Path(path).name) if path is not None else None
    return int(m.group(1)) if m else None


def _single_phrase(folder, ci):
    """What ``--resume`` does with an interrupted single run's folder: continue from its newest
    checkpoint, or (none written) run again from step 0, and why there is none."""
    step = checkpoint_step(folder.latest_checkpoint())
    if step is not None:
        return f"continues it from its newest checkpoint, step {step}"
    why = ("run.checkpoint_interval = 0 writes none" if ci <= 0 else
           f"the first is written at step {ci}, run.checkpoint_interval")
    return f"runs it again from step 0: no checkpoint had been written ({why})"


def interrupt_note(exc, folder, phrase):
    """Attach to an interrupt ``exc`` (KeyboardInterrupt) what ``--resume`` will do with the RunFolder
    ``folder`` it left: ``exc.resume_phrase`` (``phrase``: what a resume does, for a ladder or sample
    set above it to build on), ``exc.run_folder`` and ``exc.resume_note``, the sentence the command
    line prints."""
    exc.resume_phrase = phrase
    exc.run_folder = folder.path
    if not folder.path.exists():
        exc.resume_note = "nothing had been written (no run folder is left): run it again, without --resume"
    elif not folder.started:
        exc.resume_note = (f"the run had not started: run folder '{folder.path}' is as it was (nothing removed or "
                           f"written)")
    else:
        exc.resume_note = (f"`lbmdem run ... --resume --out {folder.path}` (the same scene and --set options) "
                           f"{phrase}")


def _finished_state(sim):
    """(done, converged, change): whether ``sim.run`` would stop at the current state without a step
    (run.max_steps reached, or the convergence test of Simulation.run passing), from the restored
    history.  A fluidisation run keeps its own per-gradient book: never done here."""
    rp = sim.scene.run
    if sim.scene.kind == "fluidization" or not sim.history.get("step"):
        return False, False, float("nan")
    change = sim._relative_change_per_1000()
    converged = sim.stop_reached(change)
    return converged or sim.step_count >= rp.max_steps, converged, change


def _velocity_slice(sim):
    """Velocity (m/s) on the mid-plane y = const, at the scene's physical gradient: a frozen bed
    whose lattice ran at a scaled-down head (Darcy: u ∝ i) is shown scaled back up."""
    j = sim.shape[1] // 2
    vel, eps = sim.gathered_slice_y(j)  # (nz, nx, 3), (nz, nx); the whole lattice's on several ranks
    v = vel * (sim.units.velocity_scale / getattr(sim, "gradient_scale", 1.0))  # m/s
    return j, v, eps


def _grain_circles(sim, j):
    """Grains cut by the slice y = (j + 0.5) dx: circles (x, z, r) in m."""
    if not sim.has_grains:
        return []
    y = sim.origin[1] + (j + 0.5) * sim.units.dx
    out = []
    for p, r in zip(sim.grain_positions, sim.grain_radii):
        dy = p[1] - y
        if abs(dy) < r:
            out.append((p[0], p[2], math.sqrt(r * r - dy * dy)))
    return out


def run_scene(scene, out_dir, device=None, resume=False, overwrite=False, progress=True, log=None, packing=None,
              initial_fields=None, on_finish=None, desc=None, ladder_level=False, on_start=None, lock=True):
    """Run a scene and write its run folder.  Returns (Results, Path of the folder).

    initial_fields : another resolution's steady flow (``Simulation.steady_fields``) to start from
        (a resolution ladder; a resumed run starts from its checkpoint instead).
    on_finish : callable(sim) once the run is done, before the folder is finished.
    desc : the progress bar's label (a ladder names its level).
    ladder_level : one level of a ladder: its convergence.png leaves out the single level's estimated
        error (the ladder measures it).
    on_start : callable() once every input has passed, just before the run folder is first written (a
        ladder or sample set starts its own folder then).
    lock : hold the run folder's lock file while running (a second run on the folder is refused; a
        ladder's levels and a sample set's samples run under the lock of the folder above them).

    resume : continue from the folder's latest checkpoint.
      * A finished run (results.json and no ``.incomplete`` marker) is refused with a SceneError
        (nothing to resume; ``--overwrite`` runs it again), so its result is never rewritten (a
        resumed ladder keeps its finished levels without calling this).
      * A checkpoint at which the run had already stopped (run.max_steps reached, or the
        convergence test passing: a kill after the last checkpoint, before results.json) is not
        stepped further: the flow fields of that check (saved in such a checkpoint with the
        populations) are restored and the results measured from them, which reproduces the
        finished run's result exactly (a checkpoint of an older version without them is refused).
      * The scene and packing must be the run's: the checkpoint records the resolved scene and a
        hash of the packing (a checkpoint of an older version: the folder's scene.toml and
        packing.npz stand in, with a warning logged); a key that differs (all but
        :data:`RESUME_MAY_CHANGE`), another packing passed, or a packing file that holds other
        grains is refused with a SceneError naming each difference, old → new, before anything
        is built or written.
      * A checkpoint that cannot be read back (truncated, corrupt) is skipped for the previous
        one, which is logged, and set aside as ``<name>.corrupt`` once the run has resumed; when
        none can be read the resume is refused (SceneError naming the files; ``--overwrite``
        starts again).
    overwrite : the earlier run's files (:data:`~warp_lbmdem.run_folder.OVERWRITE_REMOVES`: its checkpoints,
        result, packing, pictures and sub-runs) are removed once the scene, packing, image and memory plan
        have passed, so a refused input leaves the earlier run as it was; a folder that holds other files
        is refused (SceneError) and nothing is removed.

    Interrupted (KeyboardInterrupt, or SIGTERM on the command line): the exception carries
    ``resume_note``, a sentence saying what ``--resume`` will do with the folder (:func:`interrupt_note`).

    run.checkpoint_interval is rounded up to a multiple of run.check_interval (checkpoints are
    written at checks); the interval used is logged and recorded as
    ``extra["checkpoint_interval_used"]``."""
    log = log or (lambda msg: None)
    out_path = Path(out_dir)
    from .distributed import world

    comm = world()  # several MPI ranks: rank 0 holds the run folder, every rank its block's checkpoint file
    rank = comm.Get_rank() if comm is not None else 0
    lead = rank == 0
    if comm is not None:
        resume = bool(comm.bcast(resume, root=0))
    rp = scene.run
    ci = rp.checkpoint_interval
    if ci > 0 and ci % rp.check_interval:
        ci = -(-ci // rp.check_interval) * rp.check_interval
        log(f"run.checkpoint_interval = {rp.checkpoint_interval} is not a multiple of run.check_interval = "
            f"{rp.check_interval} (checkpoints are written at checks): using {ci}")
    # (the other ranks' out_dir is a scratch folder of their own: warp_lbmdem.distributed.rank_out_dir)
    # (a finished run, an empty or foreign folder refused for resume; a folder of other files for overwrite;
    # nothing removed or written until folder.start(), below, once the scene has been built)
    folder = RunFolder(out_dir, resume=resume and lead, overwrite=overwrite, start=False, lock=lock and lead, log=log)
    if lead:  # interrupted (Ctrl-C, or SIGTERM on the command line): the exception says what --resume will do
        folder.on_interrupt = lambda e: interrupt_note(e, folder, _single_phrase(folder, ci))
    shared = Path(comm.bcast(str(folder.path), root=0)) if comm is not None else folder.path
    with folder:
        t0 = time.perf_counter()
        packing_file = folder.path / "packing.npz"
        loaded, bad, ref_hash, against = None, [], None, None
        if resume and lead:
            # before anything is built or written: the checkpoint to continue (the newest that reads
            # back) and the scene / packing that wrote it, which this scene and packing must match
            loaded, bad = _checkpoint_to_resume(folder, log)
            recorded, ref_hash, against = _reference(folder, loaded, log)
            if recorded is not None:
                diff = scene_differences(recorded, scene)
                if diff:
                    raise _mismatch_error(out_path, against,
                                          [f"{k}: {_fmt_value(a)} → {_fmt_value(b)}" for k, a, b in diff])
            from .packing import Packing

            if packing is not None:
                _check_packing(ref_hash, packing, "the packing passed to run_scene", against, out_path, scene)
            elif packing_file.exists():
                packing = Packing.load(packing_file)
                _check_packing(ref_hash, packing, "the run folder's packing.npz", against, out_path, scene)
                if scene.particles.source == "file":  # results.json names the file: it must hold this packing
                    _check_packing(ref_hash, Packing.load(scene.particles.file), "particles.file", against,
                                   out_path, scene)
        if comm is not None:  # every rank runs rank 0's packing (the run folder's, or the one passed)
            packing = comm.bcast(packing, root=0)
            if resume:
                loaded = _rank_checkpoint(comm, shared, loaded, log)
        elif resume and loaded is not None:
            _check_rank_count(loaded, 1)
        sim = Simulation(scene, device=device, packing=packing, log=log, initial_fields=initial_fields)
        pk_hash = packing_fingerprint(sim.packing)
        if resume and ref_hash is not None and pk_hash is not None and pk_hash != ref_hash:  # (a packing made anew)
            _check_packing(ref_hash, sim.packing, "the scene's packing, made anew", against, out_path, scene)
        # every input has passed (scene, packing, image, memory plan, the resume's fingerprint): the first write
        # (an overwrite removes the earlier run's files only now; a ladder's or sample set's folder starts first)
        if on_start is not None:
            on_start()
        folder.start()
        if sim.packing is not None and not packing_file.exists() and lead:
            sim.packing.save(packing_file)
        folder.write_text("scene.toml", scene_to_toml(scene))
        # recorded in every checkpoint (see RESUME_MAY_CHANGE): the whole resolved scene and the packing's hash
        fingerprint = {"scene": scene_to_dict(scene), "packing_sha256": pk_hash}
        start_step = 0
        nothing_left = None  # (converged, change) when the checkpoint resumed from is the run's end
        prior_wall = 0.0  # wall time of the earlier segments up to the checkpoint resumed from
        if resume and sim.fluid_model is not None:
            if loaded is not None:
                ck, step, arrays, meta = loaded
                _restore(sim, step, arrays)
                for p, _why in bad:  # the steps they held are run again: set aside, kept for inspection
                    if lead:
                        p.replace(p.with_name(p.name + ".corrupt"))
                        log(f"{p.name} set aside as {p.name}.corrupt")
                start_step = step
                prior_wall = float(meta.get("wall_time_s", 0.0))
                log(f"resumed from {ck.name} (step {step})")
                done, converged, change = _finished_state(sim)
                if done:
                    if "macro_rho" not in arrays:
                        raise LbmDemError(f"checkpoint '{ck}' is the run's end but holds no flow fields (written by "
                                          f"an older version): run it again with --overwrite")
                    _put(sim.fluid_state, "rho", arrays["macro_rho"])
                    _put(sim.fluid_state, "u", arrays["macro_u"])
                    nothing_left = (converged, change)
                    log("the run had finished at that checkpoint: its result is measured from it, no step is run")
        usd = None
        frame_every = None
        # a finished run resumed at its end keeps its scene.usda (a new one would hold one frame)
        keep_usd = nothing_left is not None and folder.file("scene.usda").exists()
        if comm is not None:  # (rank 0's folder decides: the frames gather the velocity slice from every rank)
            keep_usd = bool(comm.bcast(keep_usd, root=0))
        if sim.fluid_model is not None and rp.output_frames > 0 and not keep_usd:
            usd = UsdSceneWriter(folder.file("scene.usda"), meters_per_unit=1.0, up_axis="Z",
                                 time_codes_per_second=1.0 / (sim.units.dt * rp.check_interval))
            frame_every = max(1, rp.max_steps // (rp.output_frames * rp.check_interval)) * rp.check_interval
            if getattr(sim, "lattice_solid", None) is not None:  # an image sample: its pore space's surface
                faces = usd.add_voxel_surface(sim.lattice_solid, sim.origin, sim.units.dx)
                if faces < 0:
                    log(f"scene.usda: the pore surface has {-faces:,} voxel faces (above 4,000,000): not written")
        bar = None
        if progress and sim.fluid_model is not None:
            try:
                from tqdm import tqdm

                bar = tqdm(total=rp.max_steps, initial=start_step, unit="step", dynamic_ncols=True, leave=False,
                           desc=desc)
            except ImportError:  # pragma: no cover
                bar = None

        def write_frame(s):
            tc = s.step_count / rp.check_interval
            if sim.has_grains:
                moving = getattr(s, "moving", False)
                vel = s.dem_state.velocity.numpy() if moving else np.zeros_like(s.grain_positions)
                pos = s.dem_state.position.numpy() if moving else s.grain_positions
                ori = s.dem_state.orientation.numpy() if moving else None
                usd.add_grains_frame(tc, pos, s.grain_radii, velocities=vel, orientations=ori)
            j, v, eps = _velocity_slice(s)
            vv = np.where((eps >= 0.999)[..., None], np.nan, v)
            y = s.origin[1] + (j + 0.5) * s.units.dx
            usd.add_velocity_slice("slice_y", tc, origin=(s.origin[0], y, s.origin[2]), axis_u=(1, 0, 0),
                                   axis_v=(0, 0, 1), values=np.transpose(vv, (1, 0, 2)), cell_size=s.units.dx)

        def on_check(s):
            if usd is not None and s.step_count % frame_every == 0:
                write_frame(s)
            if ci > 0 and s.step_count % ci == 0:
                arrays = _checkpoint_arrays(s)
                if _finished_state(s)[0]:  # the run stops here: keep the check's fields to measure from
                    arrays["macro_rho"] = s.fluid_state.rho.numpy()
                    arrays["macro_u"] = s.fluid_state.u.numpy()
                meta = {"scene": scene.name, "wall_time_s": prior_wall + time.perf_counter() - t0,
                        "fingerprint": fingerprint}
                if comm is None:
                    folder.save_checkpoint(s.step_count, arrays, meta)
                    return
                # several ranks: every rank's block to its own file, then (all written) rank 0's checkpoint, which
                # names the rank count and the blocks: a checkpoint in checkpoints/ means every rank file is there
                sl = sim.slab
                save_checkpoint(_rank_file(shared, rank, s.step_count), s.step_count, arrays,
                                {"rank": rank, "ranks": sl.size, "layers": [sl.z0, sl.z1]})
                comm.Barrier()
                if lead:
                    meta["mpi"] = {"ranks": sl.size, "layers": [list(b) for b in zip(sl.bounds[:-1], sl.bounds[1:])]}
                    folder.save_checkpoint(s.step_count, arrays, meta)
                comm.Barrier()
                # (pruned after rank 0's checkpoint: the rank files of the checkpoints it keeps stay)
                for old in sorted(_rank_dir(shared).glob(f"rank_{rank:05d}_step_*.npz"))[:-2]:
                    old.unlink(missing_ok=True)

        if nothing_left is not None:
            results = sim._results(0.0, converged=nothing_left[0], change=nothing_left[1])
        else:
            results = sim.run(progress=bar, on_check=on_check)
        if bar is not None:
            if results.converged and bar.n < bar.total:  # converged before run.max_steps: the bar ends full
                bar.total = bar.n
                bar.refresh()
            bar.close()
        segment = time.perf_counter() - t0
        results.wall_time_s = prior_wall + segment  # over all segments, as if the run had not stopped
        results.extra["resumed_from_step"] = start_step
        results.extra["segment_wall_time_s"] = segment
        results.extra["checkpoint_interval_used"] = ci
        if usd is not None:
            if not usd.time_codes:
                write_frame(sim)
            usd.save()
        if sim.fluid_model is not None:
            j, v, eps = _velocity_slice(sim)
            speed = np.linalg.norm(v, axis=-1)
            speed = np.where(eps >= 0.999, np.nan, speed)
            o, dx = sim.origin, sim.units.dx
            nz, nx = speed.shape
            plot_velocity_slice(folder.file("velocity_slice.png"), speed.T,
                                extent=(o[0], o[0] + nx * dx, o[2], o[2] + nz * dx),
                                circles=_grain_circles(sim, j), title=f"{scene.name}: |u| on y = mid-plane",
                                xlabel="x", ylabel="z")
            fl = results.extra.get("fluidization")
            if fl:
                from .plots import plot_fluidization

                st = fl["steps"]
                plot_fluidization(folder.file("fluidization.png"), [r["gradient_measured"] for r in st],
                                  [r["pressure_drop_pa"] for r in st], [r["bed_height_m"] for r in st],
                                  fl["critical_gradient_terzaghi_bed"],
                                  weight_pressure=fl["submerged_weight_n"] / (sim.shape[0] * sim.shape[1] * dx * dx),
                                  title=f"{scene.name}: onset i = {fl['onset_gradient']:.3g}, "
                                        f"i_c = {fl['critical_gradient_terzaghi_bed']:.3g}")
            if results.history.get("step"):
                vd = results.history["discharge_velocity_m_s"]
                disc = results.extra.get("discretisation") or {}
                e = disc.get("relative", float("nan"))
                ref = label = None
                title = f"{scene.name}: convergence"
                if ladder_level:
                    pass
                elif vd and math.isfinite(e):  # the single level's discretisation error, as a grid-converged level
                    ref = float(vd[-1]) / (1.0 + e)
                    label = (f"{'exact' if 'model' not in disc else 'grid-converged (estimated)'} V_d: "
                             f"discretisation error of k {e * 100:+.1f} %")
                elif disc:
                    title += " (discretisation error of k unknown)"
                plot_convergence(folder.file("convergence.png"), results.history["step"], vd,
                                 ylabel="discharge velocity V_d (m/s)", title=title, reference=ref,
                                 reference_label=label or "reference")
        if on_finish is not None:
            on_finish(sim)
        payload = results.as_dict()
        payload["scene_resolved"] = scene_to_dict(scene)
        payload["warp_version"] = wp.__version__
        payload["device_name"] = sim.device.name
        payload["packing_sha256"] = pk_hash  # which bed: the same scene and seed give the same hash on every device
        folder.write_json("results.json", payload)
        folder.finish()
    return results, Path(out_dir)
