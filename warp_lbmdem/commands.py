"""Workflow subcommands of ``lbmdem``: run."""


def _cmd_run(args):
    from .distributed import world

    comm = world()  # several ranks (mpiexec -n N): the lattice is split over them
    if comm is None:
        return _run(args, None)
    from .distributed import rank_device

    args.device = rank_device(comm, args.device)
    if comm.Get_rank() != 0:
        args.quiet = True  # rank 0 prints and writes the run folder the user reads
    return _run(args, comm)


def _run(args, comm):
    from .distributed import rank_out_dir, remove_scratch
    from .errors import SceneError
    from .files import check_out_path, safe_run_name
    from .run_folder import output_folder
    from .scene import load_scene, parse_set

    overrides = parse_set(args.set or [])
    if getattr(args, "memory_limit_gb", None) is not None:
        overrides["run.memory_limit_gb"] = args.memory_limit_gb
    # (on a CUDA device, Warp's default where --device is left out, the scene file's [cuda] table applies)
    scene = load_scene(args.scene or "default", overrides=overrides, device=args.device or "default")
    if args.single:  # one level of one packing (the first seed's, with its calibration)
        scene = single_scene(scene)
    if args.converge and scene.run.resolutions is None:
        from .ladder import default_resolutions

        scene = scene.with_overrides({"run.resolutions": default_resolutions(scene)})
    if args.ranks is not None and not getattr(args, "plan", False):
        raise SceneError("--ranks is used only with --plan (a run takes the ranks it was started on: mpiexec -n N)")
    if getattr(args, "plan", False):  # dry run: the memory plan (warp_lbmdem/memory_plan.py), nothing allocated
        from .memory_plan import plan_memory

        ranks = args.ranks if args.ranks is not None else (comm.Get_size() if comm is not None else 1)
        plan = plan_memory(scene, device=args.device, ranks=ranks)
        if comm is None or comm.Get_rank() == 0:
            print(plan.report())
        plan.check()
        _check_generated_bed(scene)  # what the run refuses before its first DEM step
        return 0
    if args.out:
        check_out_path(args.out)
    out = rank_out_dir(comm, output_folder(args.out, safe_run_name(scene.name)))
    try:
        return _run_scene_kind(args, scene, out, comm)
    finally:
        remove_scratch(comm, out)


def single_scene(scene):
    """``--single``: the scene's one level (domain.cells_per_diameter) on one packing, the first of
    particles.seeds (with its particles.seeds_deposition_s) when several are set."""
    if scene.particles.seeds is not None:
        from .ladder import sample_scene

        scene = sample_scene(scene, 0)
    return scene.with_overrides({"run.resolutions": None})


def _check_generated_bed(scene):
    """A generated packing's grain count against the bed it must make (simulation.check_packable), for
    every seed the run packs; a packing file or a scene without grains: nothing to check."""
    if scene.particles.seeds is not None and scene.run.sample_resolutions == "model":
        from .scene import check_model_plan

        check_model_plan(scene)
    if scene.kind not in ("permeability", "fluidization", "packing") or scene.particles.source != "generate":
        return
    from .simulation import check_packable

    for seed in scene.particles.seeds or (scene.particles.seed,):
        check_packable(scene, seed=seed)


def _run_scene_kind(args, scene, out, comm):
    from .run import run_scene

    say = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))
    if comm is not None:
        say(f"{comm.Get_size()} MPI ranks: the lattice split in z-slabs (rank 0 writes the run folder)")
    echo = print if not (comm is not None and comm.Get_rank() != 0) else (lambda *a, **k: None)
    say(f"scene {scene.name} ({scene.kind}) → {out}")
    if scene.particles.seeds is not None:
        from .ladder import run_samples, samples_line

        results, folder = run_samples(scene, out, device=args.device, resume=args.resume, overwrite=args.overwrite,
                                      progress=not args.quiet, log=say)
        echo(samples_line(results.extra["samples"]))
        echo(f"porosity = {results.porosity:.4f} ± {results.porosity_uncertainty:.4f} between the packings   "
              f"({results.wall_time_s:.1f} s on {results.device})")
        say(f"results: {folder / 'results.json'}")
        return 0
    if scene.run.resolutions is not None:
        from .ladder import run_ladder, uncertainty_line

        results, folder = run_ladder(scene, out, device=args.device, resume=args.resume, overwrite=args.overwrite,
                                     progress=not args.quiet, log=say)
        lad = results.extra["ladder"]
        echo(uncertainty_line(lad))
        echo(f"porosity = {results.porosity:.4f}   Re = {results.reynolds:.3g}   ({results.wall_time_s:.1f} s on "
              f"{results.device})")
        say(f"results: {folder / 'results.json'}")
        return 0
    results, folder = run_scene(scene, out, device=args.device, resume=args.resume, overwrite=args.overwrite,
                                progress=not args.quiet, log=say)
    if results.kind in ("permeability", "fluidization", "sphere_array", "poiseuille", "image"):
        echo(f"k = {results.k_m_s:.4g} m/s   K = {results.K_m2:.4g} m²   porosity = {results.porosity:.4f}"
              f"   Re = {results.reynolds:.3g}   Ma = {results.mach:.3g}   steps = {results.steps}"
              f"   converged = {results.converged}   ({results.wall_time_s:.1f} s on {results.device})")
        if results.extra.get("discretisation"):
            from .ladder import single_level_line

            echo(single_level_line(results))
    elif results.kind == "settling_sphere":
        ex = results.extra
        e = ex.get("experiment")
        if e is not None:  # the scene reproduces a measured experiment: that is the reference
            hist = (f"   velocity history {e['window_s'][0]:g}-{e['window_s'][1]:g} s: mean {e['history_mean_error']:+.1%}, "
                    f"largest difference {e['history_largest_difference']:.1%}" if "history_mean_error" in e else "")
            echo(f"largest settling speed = {e['max_velocity_m_s']:.4g} m/s   experiment = "
                  f"{e['experiment_max_velocity_m_s']:.4g} m/s ({e['max_velocity_error']:+.1%}){hist}   ({e['experiment']})")
        echo(f"terminal velocity = {ex.get('terminal_velocity_m_s', float('nan')):.4g} m/s   drag law = "
              f"{ex.get('reference_velocity_m_s', float('nan')):.4g} m/s   Re = {ex.get('terminal_reynolds', results.reynolds):.3g}"
              f"   ({results.wall_time_s:.1f} s on {results.device})")
    else:
        echo(f"porosity = {results.porosity:.4f} ± {results.porosity_uncertainty:.4f}"
              f"   ({results.wall_time_s:.1f} s on {results.device})")
    say(f"results: {folder / 'results.json'}")
    return 0


def add_subcommands(sub):
    """Register the workflow subcommands on the argparse sub-parser collection."""
    s = sub.add_parser("run", help="run a scene (default: the packaged quick scene) and write its run folder")
    s.add_argument("scene", nargs="?", default=None, help="packaged scene name or path to a .toml file")
    s.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    s.add_argument("--out", default=None, help="run folder (default runs/<scene>-<time>)")
    s.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="override a scene key (repeatable)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run from its last checkpoint")
    s.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--converge", action="store_true",
                   help="run a resolution ladder (run.resolutions, or a default one) and report the grid-converged k "
                        "with its Grid Convergence Index band")
    s.add_argument("--plan", action="store_true",
                   help="dry run: resolve the scene and print its plan (lattice shape, cells, memory by part, steps), "
                        "allocate nothing; exit 2 if the run would be refused")
    s.add_argument("--ranks", type=int, default=None, metavar="N",
                   help="with --plan: the memory of one rank of N MPI ranks (default: the ranks this was started on)")
    s.add_argument("--memory-limit-gb", type=float, default=None, metavar="GIB",
                   help="most memory the run may plan to use (scene key run.memory_limit_gb; default 90 %% of the "
                        "device's)")
    s.add_argument("--single", action="store_true",
                   help="one level at domain.cells_per_diameter even if the scene names run.resolutions")
    s.set_defaults(func=_cmd_run)
    from .validation import add_parser as _add_validate

    _add_validate(sub)  # lbmdem validate (warp_lbmdem/validation/)
    from .studies.stability import add_parser as _add_stability
    from .studies.tradeoff import add_parser as _add_tradeoff

    _add_tradeoff(sub)  # lbmdem tradeoff (warp_lbmdem/studies/tradeoff.py)
    _add_stability(sub)  # lbmdem stability (warp_lbmdem/studies/stability.py)
    from .studies.rev import add_parser as _add_rev

    _add_rev(sub)  # lbmdem rev (warp_lbmdem/studies/rev.py)
    return sub
