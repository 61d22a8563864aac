"""A grid of studies fanned out over one backend: one table (CSV + Markdown) and one figure.

``magfg study sweep --grid m=1,2,3 n=1,5,10,20 errors=none,realistic --study observer``
runs the study once per grid point (the product of the axes' values). An axis names a
field of the study's ``Params``, or a short name: ``m`` (EPMs: ``m_values`` or
``n_epms``) and ``n`` (configurations per block: ``n_values`` or ``block``); a field that
holds a tuple of values gets the one value of the point. A one-value axis just fixes a
field (``smoother_poses=0``). Every other field keeps the study's defaults (or --quick's).

Each grid point is one chunk of ``run_chunks``: it runs the whole study on one worker
(sequential inside, no cache) in a temporary folder and returns the files it wrote as
bytes, so workers need no shared file system; the sweep's cache holds one entry per
point, so an interrupted sweep resumes point by point. The files land in
OUT/points/<label>/ (summary.json and report.md; the points draw no figures, the sweep draws
one of the grid, and a point's own figures are a run of its study alone); the table has one row per point,
study cell (m, n) and estimator; positions in m (the Markdown shows mm).
"""

import csv
import dataclasses
import itertools
import json
import tempfile
import types
from pathlib import Path

import numpy as np

from magfg.core.rig import load_rig
from magfg.studies import observer, observer10k
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import StudyOutput, figure, percent

HELP = "A grid of studies (e.g. m × n × rig errors) over one backend: a CSV and Markdown table and a figure."
ALIASES = {"m": ("m_values", "n_epms"), "n": ("n_values", "block")}  # short axis name -> Params fields, first present
OBSERVER_METRICS = ("converged_fraction", "settled_fraction", "diverged_fraction", "mean_configurations",
                    "median_final_position_error", "median_final_trace_error")


def _observer_rows(summary):
    """One row per (m, n) cell and estimator of an observer summary."""
    rows = []
    for estimator in ("ekf", "smoother"):
        table = summary[estimator]
        if not isinstance(table, dict):  # "disabled (--smoother-poses 0)" and the like
            continue
        for m_key, by_n in table["converged_fraction"].items():
            for n_key in by_n:
                rows.append({"m": int(m_key.removeprefix("m=")), "n": int(n_key.removeprefix("n=")),
                             "estimator": estimator, **{k: table[k][m_key][n_key] for k in OBSERVER_METRICS}})
    return rows


def _observer10k_rows(summary):
    keys = ("converged_fraction", "below_1mm_fraction", "diverged_fraction", "median_final_position_error_converged")
    return [{"m": summary["params"]["n_epms"], "n": summary["params"]["block"], "estimator": "ekf",
             **{k: summary[k] for k in keys}}]


@dataclasses.dataclass(frozen=True)
class Sweepable:
    """A study the sweep can run: its module, its table rows and the error it plots (m)."""

    module: types.ModuleType
    rows: object  # summary dict -> list of row dicts
    error: str  # row key of the plotted position error, m
    error_label: str


SWEEPABLE = {
    "observer": Sweepable(observer, _observer_rows, "median_final_position_error",
                          "median final position error, all poses (mm)"),
    "observer10k": Sweepable(observer10k, _observer10k_rows, "median_final_position_error_converged",
                             "median final position error, converged poses (mm)"),
}


def _field(params, axis):
    """The Params field an axis name stands for."""
    fields = {f.name: f for f in dataclasses.fields(params)}
    for name in ALIASES.get(axis, ()) + (axis,):
        if name in fields:
            return fields[name]
    known = sorted(set(fields) | {a for a, names in ALIASES.items() if set(names) & set(fields)})
    raise ValueError(f"--grid: {type(params).__module__.rsplit('.', 1)[-1]} has no parameter {axis!r}; "
                     f"choose from {', '.join(known)}")


def _parser(params, field):
    """(text -> value, type name) for one point of ``field`` (the element type for a tuple field)."""
    default = getattr(params, field.name)
    if isinstance(default, tuple):
        kind = type(default[0]) if default else str
    elif default is not None:
        kind = type(default)
    else:  # e.g. float | None
        kind = next(t for t in getattr(field.type, "__args__", (str,)) if t is not type(None))
    if kind is bool:
        return (lambda text: {"true": True, "false": False}[text.lower()]), "true or false"
    if default is None:
        return (lambda text: None if text.lower() == "none" else kind(text)), f"{kind.__name__} or none"
    return kind, kind.__name__


def parse_grid(params, items):
    """{axis: (values, ...)} from ``["m=1,2,3", "errors=none,realistic"]``, values typed as the field's."""
    grid = {}
    for item in items:
        axis, sep, values = item.partition("=")
        axis = axis.strip()
        if not sep or not axis or not values.strip():
            raise ValueError(f"--grid: {item!r} is not AXIS=V1,V2,...")
        if axis in grid:
            raise ValueError(f"--grid: axis {axis!r} is given twice")
        field = _field(params, axis)
        if any(_field(params, other).name == field.name for other in grid):
            raise ValueError(f"--grid: {axis!r} and another axis both set {field.name}")
        parse, kind = _parser(params, field)
        try:
            parsed = tuple(parse(v.strip()) for v in values.split(","))
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"--grid: {item!r}: each value of {field.name} must be {kind}") from None
        if len(set(parsed)) != len(parsed):
            raise ValueError(f"--grid: {item!r} repeats a value")
        grid[axis] = parsed
    if not grid:
        raise ValueError("--grid: give at least one AXIS=V1,V2,...")
    return grid


def grid_points(grid):
    """Every point of the grid, {axis: value}, the last axis varying fastest."""
    return [dict(zip(grid, values)) for values in itertools.product(*grid.values())]


def point_params(params, point):
    """``params`` with the point's values (a tuple field gets a one-value tuple)."""
    changes = {}
    for axis, value in point.items():
        name = _field(params, axis).name
        changes[name] = (value,) if isinstance(getattr(params, name), tuple) else value
    return dataclasses.replace(params, **changes)


def label(point, grid):
    """A folder name for a point from its varying axes: m=1_n=5_errors=none."""
    return "_".join(f"{axis}={value}" for axis, value in point.items() if len(grid[axis]) > 1) or "point"


def _point(study, params, rig):
    """One grid point: the whole study in a temporary folder; {file name: bytes} of what it wrote."""
    with tempfile.TemporaryDirectory(prefix="magfg-sweep-") as folder:
        SWEEPABLE[study].module.run(params, folder, Execution(jobs=1, backend="sequential", progress=False), rig,
                                    figures=False)
        return {path.name: path.read_bytes() for path in sorted(Path(folder).iterdir()) if path.is_file()}


def run(study, base, grid, out_dir, execution=None, rig=None):
    """Run ``study`` at every point of ``grid`` over ``base`` Params; writes sweep.csv, sweep.md, sweep.png.

    Returns the table rows (dicts: the point's axes, the cell's m and n, the estimator, the metrics).
    """
    if study not in SWEEPABLE:
        raise ValueError(f"the sweep runs {', '.join(SWEEPABLE)}, not {study!r}")
    execution = execution or Execution()
    rig = rig or load_rig()
    points = grid_points(grid)
    params = [point_params(base, point) for point in points]
    if hasattr(base, "errors"):
        for p in params:
            rig.error_budget(p.errors)  # an unknown budget fails here, not in a worker
    tasks = [dict(study=study, params=p, rig=rig) for p in params]
    results = run_chunks(_point, tasks, execution, desc=f"sweep: {study} at {len(points)} points")
    out = Path(out_dir)
    rows = []
    for point, files in zip(points, results):
        folder = out / "points" / label(point, grid)
        folder.mkdir(parents=True, exist_ok=True)
        for name, content in files.items():
            (folder / name).write_bytes(content)
        summary = json.loads(files["summary.json"])
        rows += [{**point, **row, "folder": f"points/{label(point, grid)}"} for row in SWEEPABLE[study].rows(summary)]
    _write_csv(out / "sweep.csv", rows)
    output = StudyOutput(out)
    _plot(output, rows, grid, SWEEPABLE[study])
    _write_markdown(out / "sweep.md", rows, study, grid, SWEEPABLE[study], len(points))
    return rows


def _write_csv(path, rows):
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)


def _mm(value):
    return "–" if value is None else f"{1e3 * value:.3g}"


def _write_markdown(path, rows, study, grid, sweepable, n_points):
    axes = list(dict.fromkeys([*(a for a, v in grid.items() if len(v) > 1), "m", "n", "estimator"]))
    head = [*axes, "converged", "diverged", sweepable.error_label]
    lines = [f"# Sweep of the {study} study", "",
             f"{n_points} grid points: " + " × ".join(f"{a} ∈ {{{', '.join(map(str, v))}}}" for a, v in grid.items())
             + ". One row per point, cell (m EPMs, n configurations per block) and estimator; each point's own "
               "summary, report and figures are in points/<point>/. The same table in SI units: sweep.csv.",
             "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for row in rows:
        cells = [str(row[a]) for a in axes] + [percent(row["converged_fraction"]), percent(row["diverged_fraction"]),
                                              _mm(row[sweepable.error])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "![sweep](sweep.png)"]
    path.write_text("\n".join(lines) + "\n")


def _varying(rows, grid):
    """The columns whose value changes across the rows, grid axes first, then the cell's m and n."""
    columns = list(dict.fromkeys(["n", "m", *grid]))
    return [c for c in columns if len({row[c] for row in rows}) > 1]


def _plot(output, rows, grid, sweepable):
    """Converged fraction and error against one axis; colours another; one column per value of the rest."""
    varying = _varying(rows, grid)
    x_axis = varying[0] if varying else None
    hue = varying[1] if len(varying) > 1 else None
    rest = varying[2:]
    panels = sorted({tuple(row[c] for c in rest) for row in rows}, key=str)
    fig, axes = figure(2, len(panels), width=max(6.0, 4.2 * len(panels)), height=7.0, squeeze=False, sharey="row")
    xs = sorted({row[x_axis] for row in rows}, key=_order) if x_axis else [None]
    numeric = all(isinstance(x, (int, float)) for x in xs)
    position = {x: (x if numeric else i) for i, x in enumerate(xs)}
    hues = sorted({row[hue] for row in rows}, key=_order) if hue else [None]
    for column, panel in enumerate(panels):
        top, bottom = axes[0, column], axes[1, column]
        for h_index, h in enumerate(hues):
            for estimator, style in (("ekf", "o-"), ("smoother", "s--")):
                chosen = sorted((r for r in rows if tuple(r[c] for c in rest) == panel and r["estimator"] == estimator
                                 and (hue is None or r[hue] == h)), key=lambda r: _order(r[x_axis]) if x_axis else 0)
                if not chosen:
                    continue
                x = [position[r[x_axis]] if x_axis else 0 for r in chosen]
                name = ("EKF" if estimator == "ekf" else "smoother") + (f", {hue} = {h}" if hue else "")
                top.plot(x, [r["converged_fraction"] for r in chosen], style, color=f"C{h_index}", label=name)
                error = [np.nan if r[sweepable.error] is None else 1e3 * r[sweepable.error] for r in chosen]
                bottom.plot(x, error, style, color=f"C{h_index}", label=name)
        title = ", ".join(f"{c} = {v}" for c, v in zip(rest, panel)) or "all points"
        top.set_title(title, fontsize=10)
        top.set_ylabel("fraction converged (paper's criterion)")
        top.set_ylim(-0.02, 1.02)
        bottom.set_ylabel(sweepable.error_label)
        bottom.set_yscale("log")
        for ax in (top, bottom):
            if x_axis:
                ax.set_xlabel(x_axis)
                if numeric and min(xs) > 0 and max(xs) / min(xs) >= 10:
                    ax.set_xscale("log")
                ax.set_xticks([position[x] for x in xs], [str(x) for x in xs])
                ax.set_xticks([], minor=True)
        top.legend(fontsize=7)
    fixed = ", ".join(f"{a} = {v[0]}" for a, v in grid.items() if len(v) == 1)
    fig.suptitle(f"sweep of the {sweepable.module.__name__.rsplit('.', 1)[-1]} study" + (f" ({fixed})" if fixed else ""))
    output.save_figure(fig, "sweep")


def _order(value):
    """Sort key: numbers by value before text."""
    return (0, value, "") if isinstance(value, (int, float)) else (1, 0, str(value))
