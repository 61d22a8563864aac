"""magfg study STUDY --out DIR: reproduce one of the paper's claims, or all of them.

Each study writes summary.json, PNG figures and report.md (the paper's numbers beside
ours) into --out; ``all`` writes each study into DIR/<study> and an index DIR/report.md.
Chunk results are cached under DIR/cache, so a rerun or an interrupted run is cheap.
``sweep`` runs one study over a grid of parameters (``magfg.studies.sweep``).
"""

import dataclasses
import time

from magfg.commands.arguments import add_rig_option, output_folder, refuse_inapplicable, rig_from_args
from magfg.studies import active, conditioning, motion, observability, observer, observer10k
from magfg.studies.configurations import PATHS
from magfg.studies.parallel import BACKENDS, Execution
from magfg.studies.report import comparison_table
from magfg.studies.sweep import HELP as SWEEP_HELP, SWEEPABLE, grid_points, parse_grid, run as run_grid

STUDIES = {
    "observability": observability,
    "conditioning": conditioning,
    "observer": observer,
    "observer10k": observer10k,
    "motion": motion,
    "active": active,
}


def _common(parser):
    parser.add_argument("--out", required=True,
                        help="output directory: summary.json, figures, report.md; cache in OUT/cache")
    parser.add_argument("--quick", action="store_true", help="small sizes: seconds instead of minutes (smoke tests)")
    parser.add_argument("--seed", type=int, help="random seed (default 0)")
    parser.add_argument("--jobs", type=int, default=-1, help="parallel workers, joblib's n_jobs (default -1: one per core)")
    parser.add_argument("--backend", choices=BACKENDS, default="loky",
                        help="joblib backend (default loky: local processes; dask or ray for a cluster)")
    parser.add_argument("--address", help="dask scheduler or ray cluster address, with --backend dask|ray")
    parser.add_argument("--fresh", action="store_true", help="recompute chunks even if cached")
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write OUT/cache")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_rig_option(parser)


# Options that override a study's parameters: flag -> (Params field, type, help). Defaults come from Params.
SIZE_OPTIONS = {
    "--trials": ("trials", int, "random draws per (m, n)"),
    "--search": ("search", int, "pairs in the degeneracy search"),
    "--grid": ("grid", int, "grid points per axis on each plane"),
    "--draws": ("draws", int, "configuration draws per (m, model)"),
    "--poses": ("poses", int, "random sensor poses"),
    "--errors": ("errors", str, "rig.toml error budget ('none': noise and quantization only)"),
    "--budget": ("budget", int, "EKF configuration budget per (m, n) before the 150-step window"),
    "--iterations": ("iterations", int, "EKF updates per pose"),
    "--chunk": ("chunk", int, "poses per parallel chunk"),
    "--diagnostics": ("diagnostics", int, "poses per diagnostic variant (0: none)"),
    "--motion-start": ("motion_start", float, "s after which drifts begin and spikes start"),
    "--smoother-poses": ("smoother_poses", int, "poses also run through the fixed-lag smoother (0: none)"),
    "--smoother-lag": ("smoother_lag", float, "smoother lag in s (default: the smoother's own)"),
    "--smoother-blocks": ("smoother_blocks", int, "blocks per smoother run"),
    "--candidates": ("candidates", int, "planner candidates per block"),
}


def _sizes(parser, module):
    """The SIZE_OPTIONS that ``module.Params`` has, with its full and --quick defaults in the help."""
    full, quick = module.Params(), module.QUICK
    for flag, (field, kind, text) in SIZE_OPTIONS.items():
        if hasattr(full, field):
            default = getattr(full, field)
            if default is not None:
                text += f" (default {default}; --quick: {getattr(quick, field)})"
            parser.add_argument(flag, dest=field, type=kind, help=text)
    if hasattr(full, "paths"):
        parser.add_argument("--paths", choices=list(PATHS), help="EPM configurations: smooth random arm paths or "
                            f"independent random configurations, one per sample (default {full.paths})")


def configure(parser):
    sub = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    for name, module in STUDIES.items():
        command = sub.add_parser(name, help=module.HELP, description=module.HELP)
        _common(command)
        _sizes(command, module)
        command.set_defaults(study_names=[name])
    command = sub.add_parser("all", help="Every study, each into OUT/<study>, and an index OUT/report.md.",
                             description="Every study, each into OUT/<study>, and an index OUT/report.md.")
    _common(command)
    command.set_defaults(study_names=list(STUDIES))
    command = sub.add_parser("sweep", help=SWEEP_HELP, description=SWEEP_HELP)
    _common(command)
    command.add_argument("--study", required=True, choices=list(SWEEPABLE), help="the study run at each point")
    command.add_argument("--grid", nargs="+", required=True, metavar="AXIS=V1,V2",
                         help="axes of the grid: a Params field of the study or m / n (e.g. m=1,2,3 n=1,5,10,20 "
                              "errors=none,realistic); one value fixes a field (smoother_poses=0)")
    command.set_defaults(study_names=None)


def params_for(module, args, rig):
    """The study's Params: QUICK or full defaults, overridden by the options given."""
    params = module.QUICK if args.quick else module.Params()
    fields = {f.name for f in dataclasses.fields(params)}
    overrides = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    params = dataclasses.replace(params, **overrides)
    if "errors" in fields:
        rig.error_budget(params.errors)  # an unknown budget fails here, not in a worker
    return params


def check_args(args):
    """Refuse options that do not apply together; return --out as a Path."""
    refuse_inapplicable({"--address": (args.address, ("dask", "ray"))}, args.backend, "--backend")
    if args.fresh and args.no_cache:
        raise ValueError("--fresh recomputes cached chunks, --no-cache uses no cache: give one of them")
    return output_folder(args.out, "--out")


def execution_for(args, out):
    return Execution(jobs=args.jobs, backend=args.backend, address=args.address,
                     cache_dir=None if args.no_cache else out / "cache", fresh=args.fresh,
                     progress=not args.no_progress)


def run_sweep(args, out, rig):
    """magfg study sweep: the grid's points over the backend; sweep.csv, sweep.md, sweep.png in OUT."""
    module = SWEEPABLE[args.study].module
    base = module.QUICK if args.quick else module.Params()
    if args.seed is not None:
        base = dataclasses.replace(base, seed=args.seed)
    grid = parse_grid(base, args.grid)
    start = time.perf_counter()
    rows = run_grid(args.study, base, grid, out, execution_for(args, out), rig)
    print(f"magfg study sweep: {len(grid_points(grid))} points of {args.study}, {len(rows)} rows, "
          f"{time.perf_counter() - start:.1f} s, wrote {out / 'sweep.md'}")
    return 0


def run(args):
    out_root = check_args(args)
    rig = rig_from_args(args)
    if args.study_names is None:
        return run_sweep(args, out_root, rig)
    single = len(args.study_names) == 1
    execution = execution_for(args, out_root)
    index = ["# magfg paper studies", ""]
    for name in args.study_names:
        module = STUDIES[name]
        out = out_root if single else out_root / name
        start = time.perf_counter()
        module.run(params_for(module, args, rig), out, execution, rig)
        seconds = time.perf_counter() - start
        print(f"magfg study {name}: {seconds:.1f} s, wrote {out / 'report.md'}")
        index += [f"## [{name}]({name}/report.md) ({seconds:.0f} s)", "", comparison_table(out / "report.md"), ""]
    if not single:
        (out_root / "report.md").write_text("\n".join(index) + "\n")
        print(f"magfg study all: index {out_root / 'report.md'}")
    return 0
