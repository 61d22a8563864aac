"""Conditioning (paper Sec. III-B, Fig. cond_num): N_c = σ_max / σ_min of ∇_T O on three planes.

N_c is computed on the workspace planes XY (z = 0), XZ (y = 0) and YZ (x = 0), for m EPMs
and the first n of 100 EPM configurations, with the sensor axes aligned with the world
(R = I). The rows of ∇_T O mix units (T for |B| and B, a unit vector for G) and its
columns mix rad and m, so N_c depends on the units chosen. We report both
- whitened: N_c of R^(-1/2) ∇_T O with the paper's Table I R (dimensionless rows; the
  paper's P0 is the same for position and orientation, so scaling the columns by
  P0^(1/2) would not change it) — the headline, it is what the EKF's information sees;
- raw: N_c of ∇_T O in SI units (T, T/m, 1/rad), which is what the paper's formula says
  literally; it is invariant to R, the whitened one nearly so (R's z field variance is
  twice x and y).
Configurations come from two models (see ``configurations``): ``path`` (n consecutive
50 Hz samples of a random EPM path, what an EKF block sees) and ``independent``.
"""

import time
from dataclasses import dataclass

import numpy as np

from magfg.core.rig import load_rig
from magfg.studies.configurations import MODELS, configurations
from magfg.studies.observability import codistribution_blocks, stack
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import PAPER_STYLE, StudyOutput, figure, yes_no

HELP = "Condition number of the codistribution over the workspace planes, for m EPMs and n configurations."
PLANES = ("XY", "XZ", "YZ")  # z = 0, y = 0, x = 0
SCALINGS = ("whitened", "raw")
FAR_BETTER = 2.0  # "m >= 2 far better than m = 1": median N_c at least this many times lower, every n
LITTLE_GAIN = 1.5  # "little gain beyond m = 2": N_c(m = 2) / N_c(m = 6) below this, every n
PLATEAU_RATIO = 1.25  # "plateau near n = 20": N_c(n = 20) / N_c(largest n) at most this, for every m


@dataclass(frozen=True)
class Params:
    grid: int = 21  # points per axis on each plane
    m_values: tuple = (1, 2, 4, 6)
    n_values: tuple = (2, 3, 5, 7, 10, 15, 20, 30, 50, 70, 100)
    draws: int = 5  # independent sets of configurations per (m, model); medians run over draws too
    seed: int = 0


QUICK = Params(grid=5, m_values=(1, 2), n_values=(2, 20, 50), draws=1)


def plane_points(rig, plane, grid):
    """Grid points (grid², 3) m, world frame, on ``plane`` through the workspace centre."""
    half = rig.workspace_side / 2.0
    a, b = np.meshgrid(np.linspace(-half, half, grid), np.linspace(-half, half, grid), indexing="xy")
    zero = np.zeros_like(a)
    coords = {"XY": (a, b, zero), "XZ": (a, zero, b), "YZ": (zero, a, b)}[plane]
    return np.stack([c.ravel() for c in coords], axis=-1)


def condition_numbers(rig, points, epm_position, epm_axis, epm_moment, n_values):
    """N_c (2, len(n_values), P) — whitened then raw — at points (P, 3) for the first n configurations."""
    rotation = np.broadcast_to(np.eye(3), (len(points), 3, 3))
    config_rows, gravity_rows = codistribution_blocks(rig, rotation, points, epm_position, epm_axis, epm_moment)
    out = np.empty((len(SCALINGS), len(n_values), len(points)))
    for s, scaling in enumerate(SCALINGS):
        for i, n in enumerate(n_values):
            sv = np.linalg.svd(stack(rig, config_rows[:, :n], gravity_rows, scaling == "whitened"), compute_uv=False)
            out[s, i] = sv[:, 0] / sv[:, -1]
    return out


def _task(rig, m, model, draw, seed, grid, n_values):
    """N_c (planes, scalings, n, grid²) for one draw of max(n_values) configurations."""
    rng = np.random.default_rng([seed, m, MODELS.index(model), draw])
    epm_position, epm_axis = configurations(rig, model, m, max(n_values), rng)
    moment = np.full(m, rig.epm.moment)
    return np.stack([condition_numbers(rig, plane_points(rig, plane, grid), epm_position, epm_axis, moment, n_values)
                     for plane in PLANES])


def _claims(median, params):
    """The paper's three claims on median N_c (m, n) curves; None where an m is not in the sweep."""
    m = list(params.m_values)
    n = list(params.n_values)
    out = {}
    if 1 in m and 2 in m:
        ratio = median[m.index(1)] / median[m.index(2)]
        out["m1_over_m2"] = {"per_n": dict(zip(map(str, n), ratio)), "holds": bool(np.all(ratio >= FAR_BETTER))}
    if 2 in m and max(m) > 2:
        ratio = median[m.index(2)] / median[m.index(max(m))]
        out[f"m2_over_m{max(m)}"] = {"per_n": dict(zip(map(str, n), ratio)), "holds": bool(np.all(ratio < LITTLE_GAIN))}
    if 20 in n and n[-1] > 20:
        ratio = median[:, n.index(20)] / median[:, -1]
        onset = [n[int(np.argmax(curve <= PLATEAU_RATIO * curve[-1]))] for curve in median]
        out["n20_over_nmax"] = {"per_m": dict(zip(map(str, m), ratio)), "holds": bool(np.all(ratio <= PLATEAU_RATIO)),
                                "plateau_onset_n": dict(zip(map(str, m), onset))}
    return out


def run(params, out_dir, execution=None, rig=None):
    """Run the conditioning study; writes summary.json, two figures and report.md."""
    start = time.perf_counter()
    execution = execution or Execution()
    rig = rig or load_rig()
    keys = [(m, model, draw) for model in MODELS for m in params.m_values for draw in range(params.draws)]
    tasks = [dict(rig=rig, m=m, model=model, draw=draw, seed=params.seed, grid=params.grid, n_values=params.n_values)
             for m, model, draw in keys]
    results = run_chunks(_task, tasks, execution, desc="conditioning")
    # nc[model]: (m, draws, planes, scalings, n, grid²)
    nc = {model: np.array([[results[keys.index((m, model, d))] for d in range(params.draws)] for m in params.m_values])
          for model in MODELS}
    medians = {model: {scaling: np.median(np.moveaxis(nc[model][:, :, :, s], 3, 1).reshape(len(params.m_values), len(params.n_values), -1), axis=-1)
                       for s, scaling in enumerate(SCALINGS)} for model in MODELS}
    output = StudyOutput(out_dir)
    _plot_maps(output, rig, nc, params)
    _plot_curves(output, medians, params)
    plane_medians = {model: {plane: {scaling: {f"m={m}": dict(zip(map(str, params.n_values), np.median(
        nc[model][i, :, p, s], axis=(0, -1)))) for i, m in enumerate(params.m_values)}
        for s, scaling in enumerate(SCALINGS)} for p, plane in enumerate(PLANES)} for model in MODELS}
    summary = {
        "study": "conditioning",
        "median_condition_number": {model: {scaling: {f"m={m}": dict(zip(map(str, params.n_values), medians[model][scaling][i]))
                                                      for i, m in enumerate(params.m_values)} for scaling in SCALINGS}
                                    for model in MODELS},
        "median_by_plane": plane_medians,
        "all_finite": bool(all(np.all(np.isfinite(v)) for v in nc.values())),
        "claims": {model: {scaling: _claims(medians[model][scaling], params) for scaling in SCALINGS} for model in MODELS},
        "thresholds": {"far_better": FAR_BETTER, "little_gain": LITTLE_GAIN, "plateau_ratio": PLATEAU_RATIO},
        "params": {"grid": params.grid, "m_values": params.m_values, "n_values": params.n_values,
                   "draws": params.draws, "seed": params.seed},
        "seconds": time.perf_counter() - start,
    }
    output.write_summary(summary)
    _write_report(output, summary, params)
    return summary


def _plot_maps(output, rig, nc, params):
    """Fig. (a): whitened N_c on the XZ plane for the largest n, one panel per m, one row per model."""
    half = 100.0 * rig.workspace_side / 2.0  # cm
    plane, s, n = PLANES.index("XZ"), SCALINGS.index("whitened"), params.n_values[-1]
    maps = {model: np.median(nc[model][:, :, plane, s, -1], axis=1).reshape(len(params.m_values), params.grid, params.grid)
            for model in MODELS}
    low = min(np.log10(v).min() for v in maps.values())
    high = max(np.log10(v).max() for v in maps.values())
    fig, axes = figure(len(MODELS), len(params.m_values), width=3.0 * len(params.m_values) + 1.0, height=5.6,
                       squeeze=False)
    for row, model in enumerate(MODELS):
        for col, m in enumerate(params.m_values):
            ax = axes[row, col]
            image = ax.imshow(np.log10(maps[model][col]), origin="lower", extent=(-half, half, -half, half),
                              vmin=low, vmax=high, cmap="viridis")
            ax.set_title(f"m = {m}, {model} configurations", fontsize=9)
            ax.set_xlabel("x (cm)")
            ax.set_ylabel("z (cm)")
    fig.colorbar(image, ax=axes, label="log10 N_c (whitened, dimensionless)")
    fig.suptitle(f"(a) condition number on the XZ plane (y = 0), n = {n} (median of {params.draws} draws)", fontsize=10)
    output.save_figure(fig, "conditioning_maps")


def _plot_curves(output, medians, params):
    """Fig. (b): median N_c over the three planes against n, one line per m."""
    fig, axes = figure(len(SCALINGS), len(MODELS), width=10.0, height=7.0, squeeze=False)
    for r, scaling in enumerate(SCALINGS):
        for c, model in enumerate(MODELS):
            ax = axes[r, c]
            for i, m in enumerate(params.m_values):
                ax.semilogy(params.n_values, medians[model][scaling][i], "o-", markersize=3, label=f"m = {m}")
            ax.axvline(20, **PAPER_STYLE, label="paper: plateau at n ≈ 20")
            ax.set_xlabel("EPM configurations in the model, n")
            unit = "dimensionless" if scaling == "whitened" else "SI rows and columns"
            ax.set_ylabel(f"median N_c, {scaling} ({unit})")
            ax.set_title(f"{model} configurations, {scaling}", fontsize=10)
            ax.legend(fontsize=8)
    fig.suptitle("(b) condition number against n (median over XY, XZ, YZ grid points and draws)", fontsize=10)
    output.save_figure(fig, "conditioning_vs_n")


def _claim_row(summary, key, model, scaling):
    claim = summary["claims"][model][scaling][key]
    if "per_n" in claim:
        values = np.array(list(claim["per_n"].values()))
        ends = ", ".join(f"n={k}: {v:.2f}" for k, v in claim["per_n"].items() if k in ("2", "20", list(claim["per_n"])[-1]))
        text = f"{values.min():.2f}–{values.max():.2f} over n ({ends})"
    else:
        text = ", ".join(f"m={k}: {v:.2f}" for k, v in claim["per_m"].items())
    if "plateau_onset_n" in claim:
        text += "; first n within 25 % of the last: " + ", ".join(f"m={k}: {v}" for k, v in claim["plateau_onset_n"].items())
    return text, yes_no(claim["holds"])


def _write_report(output, summary, params):
    comparison = []
    top = max(params.m_values)
    for model in MODELS:
        for scaling in SCALINGS:
            label = f"({model}, {scaling})"
            for key, claim, paper in (
                ("m1_over_m2", f"m ≥ 2 far better than m = 1: N_c(m=1)/N_c(m=2) per n {label}", f"≫ 1 (we test ≥ {FAR_BETTER})"),
                (f"m2_over_m{top}", f"little gain beyond m = 2: N_c(m=2)/N_c(m={top}) per n {label}", f"≈ 1 (we test < {LITTLE_GAIN})"),
                ("n20_over_nmax", f"plateau near n = 20: N_c(n=20)/N_c(n={params.n_values[-1]}) per m {label}",
                 f"≈ 1 (we test ≤ {PLATEAU_RATIO})"),
            ):
                if key not in summary["claims"][model][scaling]:
                    continue  # the sweep lacks the m or n values this claim needs
                ours, verdict = _claim_row(summary, key, model, scaling)
                comparison.append((claim, paper, ours, verdict))
    med = summary["median_condition_number"]
    lines = []
    for model in MODELS:
        for scaling in SCALINGS:
            rows = ", ".join(f"{m}: {v[str(params.n_values[0])]:.3g} → {v[str(params.n_values[-1])]:.3g}"
                             for m, v in med[model][scaling].items())
            lines.append(f"- {model}, {scaling}: median N_c at n = {params.n_values[0]} → {params.n_values[-1]}: {rows}")
    sections = [
        ("Method", f"""
Grid of {params.grid} × {params.grid} points on each plane XY (z = 0), XZ (y = 0), YZ (x = 0) of the
workspace cube; sensor axes aligned with the world. For each m and configuration model, {params.draws}
independent draws of {params.n_values[-1]} EPM configurations; N_c for the first n of them. Curves are
medians over all grid points of the three planes and all draws. All N_c finite: {summary['all_finite']}."""),
        ("Units: whitened and raw", """
The paper does not say how it scaled the rows (T, T, unit vector) or the columns (rad, m). Raw N_c in SI
units changes with the units (field rows in mT instead of T, say, would change it), so on its own it says
as much about units as about geometry; the whitened N_c (rows divided by the paper's measurement standard
deviations) is dimensionless and is what the EKF's information matrix sees. The verdicts are given for
both; where they differ, prefer the whitened one."""),
        ("Medians", "\n".join(lines)),
        ("Configuration models", """
`path` uses n consecutive 50 Hz samples of one smooth EPM path (what one EKF block sees; n = 100 spans 2 s
of arm motion at ≤ 0.1 m/s); `independent` uses n configurations scattered over the EPM planes. With
independent draws, N_c settles after a few configurations (the information matrix is an average of
i.i.d. terms); along a path it keeps improving with n because more samples span more of the path. The
paper's plateau statement fits the independent model better; our EKF runs on the path model."""),
    ]
    output.write_report("Conditioning of the measurement model", comparison, sections)
