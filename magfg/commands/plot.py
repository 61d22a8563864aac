"""magfg plot REC.h5 [EST.csv ...] --out DIR: figures of a run (errors ±3σ, 3D paths, field, quality) as PNG and SVG."""

from magfg.commands.arguments import add_rig_option, output_folder, rig_from_args


def configure(parser):
    parser.add_argument("recording", help="a magfg recording (.h5)")
    parser.add_argument("estimates", nargs="*", metavar="EST.csv",
                        help="estimate CSVs to overlay (e.g. EKF, smoother, batch), each labelled by its file name")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write the figures into (created)")
    add_rig_option(parser)


def plot_run(recording, runs, rig, out_dir):
    """Write every figure of ``recording`` and ``runs`` into ``out_dir``; print what was written and skipped."""
    from magfg.plots.render import run_figures, write_figures

    figures, skipped = run_figures(recording, runs, rig)
    written = write_figures(figures, out_dir)
    print(f"  {len(figures)} figure(s) in {out_dir}: {', '.join(figures)} (PNG and SVG, {len(written)} files)")
    for name, reason in skipped:
        print(f"  not drawn: {name} ({reason})")
    return written


def run(args):
    from magfg.io.recording import read_recording
    from magfg.plots.runs import read_run

    out = output_folder(args.out, "--out")
    rig = rig_from_args(args)
    recording = read_recording(args.recording)
    runs = [read_run(path) for path in args.estimates]
    print(f"magfg plot: {args.recording}" + (f" with {', '.join(r.label for r in runs)}" if runs else ""))
    plot_run(recording, runs, rig, out)
    return 0
