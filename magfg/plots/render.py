"""All figures of a run written into a folder as PNG and SVG."""

from pathlib import Path

from magfg.plots.figures import field_figure, orientation_error_figure, path_figure, position_error_figure, quality_figure

SUFFIXES = (".png", ".svg")


def run_figures(recording, runs, rig):
    """{name: Figure} for ``recording`` and estimate ``runs`` (``EstimateRun``), and [(name, why not drawn)]."""
    figures = {"path": path_figure(recording, runs, rig.workspace_side),
               "field": field_figure(recording, rig.magnetometer.range)}
    skipped = []
    if runs:
        figures["quality"] = quality_figure(runs)
    else:
        skipped.append(("quality", "no estimate file given"))
    if recording.has_truth and runs:
        figures["position_error"] = position_error_figure(recording, runs)
        figures["orientation_error"] = orientation_error_figure(recording, runs)
    else:
        reason = "the recording has no truth" if not recording.has_truth else "no estimate file given"
        skipped += [("position_error", reason), ("orientation_error", reason)]
    return figures, skipped


def write_figures(figures, out_dir, dpi=120):
    """Save each figure as NAME.png and NAME.svg in ``out_dir`` (created); return the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in figures.items():
        for suffix in SUFFIXES:
            path = out / f"{name}{suffix}"
            fig.savefig(path, dpi=dpi)
            written.append(path)
    return written
