"""The figures of a run, one function each; every one returns a ``matplotlib.figure.Figure`` (Agg, no pyplot).

Units on the axes: time in s, positions and errors in mm, angles in degrees, fields in mT.
Several estimate runs overlay in one colour each; only ``ok`` estimates are drawn as poses
and errors (the others are counted on the quality figure).
"""

import itertools

import numpy as np
from matplotlib.figure import Figure

from magfg.core.estimate import QUALITIES
from magfg.plots.runs import run_errors

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
EPM_COLOUR, TRUTH_COLOUR = "tab:gray", "black"
AXIS_NAMES = ("x", "y", "z")


def _figure(rows, width=9.0, height=7.0, **kwargs):
    fig = Figure(figsize=(width, height), layout="constrained")
    return fig, fig.subplots(rows, 1, squeeze=False, **kwargs)[:, 0]


def _colours(runs):
    return zip(runs, itertools.cycle(COLOURS))


def _error_panels(fig, axes, series, unit_scale, unit, title):
    """Error components with ±3σ bands: ``series`` is [(label, colour, t, error (K, 3), sigma (K, 3))]."""
    for i, ax in enumerate(axes):
        for label, colour, t, error, sigma in series:
            ax.plot(t, unit_scale * error[:, i], color=colour, linewidth=1.0, label=label)
            band = 3.0 * unit_scale * sigma[:, i]
            if np.any(np.isfinite(band)):
                ax.fill_between(t, -band, band, color=colour, alpha=0.15, linewidth=0,
                                label=f"{label} ±3σ" if i == 0 else None)
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_ylabel(f"{AXIS_NAMES[i]} ({unit})")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", fontsize="small", ncol=2)
    axes[-1].set_xlabel("time (s)")
    return fig


def _error_figure(recording, runs, part, scale, unit, title):
    """±3σ error panels of ``part`` ("position" or "orientation" of ``RunErrors``), ok estimates of every run."""
    fig, axes = _figure(3, sharex=True)
    series = []
    for run, colour in _colours(runs):
        errors = run_errors(recording, run)
        ok = run.ok
        series.append((run.label, colour, errors.t[ok], getattr(errors, part)[ok], getattr(errors, f"{part}_sigma")[ok]))
    return _error_panels(fig, axes, series, scale, unit, title)


def position_error_figure(recording, runs):
    """Position error (estimate − truth) per world axis in mm with ±3σ bands, ok estimates of every run."""
    return _error_figure(recording, runs, "position", 1e3, "mm", "position error, world frame (estimate − truth), ±3σ")


def orientation_error_figure(recording, runs):
    """Orientation error Log(R_estᵀ R_true) per sensor axis in degrees with ±3σ bands."""
    return _error_figure(recording, runs, "orientation", np.degrees(1.0), "deg",
                         "orientation error, sensor frame (Log(R_estᵀ R_true)), ±3σ")


def _cube_edges(half):
    corners = np.array(list(itertools.product((-half, half), repeat=3)))
    for a, b in itertools.combinations(range(8), 2):
        if np.count_nonzero(corners[a] != corners[b]) == 1:
            yield corners[[a, b]]


def path_figure(recording, runs, workspace_side):
    """The EPMs' paths, the true path and each run's ok positions in 3D, with the workspace cube (mm)."""
    fig = Figure(figsize=(8.0, 7.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    mm = 1e3
    for edge in _cube_edges(workspace_side / 2.0):
        ax.plot(*(mm * edge.T), color="lightgray", linewidth=0.8)
    for j in range(recording.n_epms):
        path = mm * recording.epm_position[:, j]
        ax.plot(*path.T, color=EPM_COLOUR, linewidth=0.8, label="EPM paths" if j == 0 else None)
        ax.text(*path[0], f"EPM {j + 1}", fontsize="small", color=EPM_COLOUR)
    if recording.has_truth:
        ax.plot(*(mm * recording.truth_position.T), color=TRUTH_COLOUR, linewidth=1.5, label="truth")
    for run, colour in _colours(runs):
        ok = run.ok
        ax.plot(*(mm * run.position[ok].T), color=colour, marker=".", markersize=3, linewidth=0.8, label=run.label)
    points = [recording.epm_position.reshape(-1, 3), np.full((1, 3), workspace_side / 2.0),
              np.full((1, 3), -workspace_side / 2.0)] + [run.position[run.ok] for run in runs]
    low, high = (mm * f(np.vstack(points), axis=0) for f in (np.min, np.max))
    margin = 0.05 * (high - low).max()
    ax.set_xlim(low[0] - margin, high[0] + margin)
    ax.set_ylim(low[1] - margin, high[1] + margin)
    ax.set_zlim(low[2] - margin, high[2] + margin)
    ax.set_box_aspect(high - low + 2 * margin)
    ax.set_xlabel("x (mm)"), ax.set_ylabel("y (mm)"), ax.set_zlabel("z (mm)")
    ax.set_title("paths, world frame: workspace cube, EPMs, truth, estimates (ok)")
    ax.legend(loc="upper left", fontsize="small")
    return fig


def field_figure(recording, field_range):
    """Field components and magnitude in mT against the magnetometer's ±range; saturation flags below."""
    fig, (field_ax, flag_ax) = _figure(2, sharex=True, height=6.0, gridspec_kw={"height_ratios": [3, 1]})
    mT, t = 1e3, recording.t
    for i, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        field_ax.plot(t, mT * recording.mag[:, i], color=colour, linewidth=0.7, label=f"B{AXIS_NAMES[i]}")
    field_ax.plot(t, mT * np.linalg.norm(recording.mag, axis=1), color="black", linewidth=1.2, label="|B|")
    for sign in (-1, 1):
        field_ax.axhline(sign * mT * field_range, color="gray", linestyle="--", linewidth=0.8,
                         label="magnetometer range" if sign > 0 else None)
    field_ax.set_ylabel("field, sensor frame (mT)")
    field_ax.set_title("magnetic field and saturation")
    field_ax.legend(loc="upper right", fontsize="small", ncol=5)
    field_ax.grid(True, alpha=0.3)
    for offset, (name, label) in enumerate((("mag_saturated", "field"), ("accel_saturated", "accel"))):
        flags = recording.flags(name)
        flag_ax.step(t, offset + 0.8 * flags, where="post", linewidth=1.0,
                     label=f"{label} saturated ({np.count_nonzero(flags)})")
    flag_ax.set_yticks([0, 1], ["field", "accel"])
    flag_ax.set_ylim(-0.2, 2.0)
    flag_ax.set_xlabel("time (s)")
    flag_ax.legend(loc="upper right", fontsize="small", ncol=2)
    return fig


def quality_figure(runs):
    """Each estimate's quality flag over time, one row per quality, runs offset within a row."""
    fig, (ax,) = _figure(1, height=3.5)
    step = 0.6 / max(len(runs), 1)
    for k, (run, colour) in enumerate(_colours(runs)):
        level = np.array([QUALITIES.index(q) for q in run.quality], dtype=float)
        counts = ", ".join(f"{q} {np.count_nonzero(run.quality == q)}" for q in QUALITIES
                           if np.count_nonzero(run.quality == q))
        ax.scatter(run.t, level - 0.3 + (k + 0.5) * step, s=6, color=colour, label=f"{run.label}: {counts}")
    ax.set_yticks(range(len(QUALITIES)), QUALITIES)
    ax.set_ylim(-0.5, len(QUALITIES) - 0.5)
    ax.invert_yaxis()
    ax.set_xlabel("time (s)")
    ax.set_title("estimate quality")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    return fig
