"""Simulated observer (paper Sec. III-C, Fig. sim_results): convergence speed n·k over m and n.

For each number of EPMs m and block size n, the paper's EKF starts from T0 = I at the
same random static poses (uniform in the workspace, uniform orientation) with one random
set of EPM configurations per (m, n): a smooth arm path, or with ``paths = "independent"`` an
independent draw per sample (``magfg.studies.configurations``). Speed is n·k, the EPM configurations used until the paper's
criterion holds (every axis within 5 mm and e_R < 0.1 for 150 consecutive steps). Each
(m, n) runs ceil(budget / n) + 150 blocks, so every n gets the same configuration budget
before the final 150-step window; a pose that has not converged by then counts as not
converged. The fixed-lag smoother (``magfg.estimators.smoother``), when it imports, runs on the
first few of the same poses with the same readings.
"""

import math
import time
from dataclasses import dataclass

import numpy as np

from magfg.core.metrics import CONVERGED_STEPS
from magfg.core.rig import load_rig
from magfg.studies.batched_sim import make_scenario
from magfg.studies.configurations import check_paths
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import PAPER_STYLE, StudyOutput, figure, percent, yes_no
from magfg.studies.runs import Traces, run_ekf, run_smoother, smoother_class, summarize

HELP = "Convergence speed n·k of the paper's EKF (and the smoother) for m = 1..6 EPMs and n configurations."
FASTER = 2.0  # "much faster": mean n·k of m = 1 at least this many times that of m = 2, every n
MARGINAL = 1.5  # "marginal difference": mean n·k of m = 2 and m = 6 within this factor, every n


@dataclass(frozen=True)
class Params:
    poses: int = 100
    m_values: tuple = (1, 2, 3, 4, 5, 6)
    n_values: tuple = (2, 5, 10, 20, 50, 100)
    budget: int = 4000  # EPM configurations before the final 150-step window (EKF)
    smoother_poses: int = 5  # first poses also run through the smoother (0: none)
    smoother_budget: int = 400  # the smoother's configuration budget (it converges within a few blocks)
    smoother_lag: float | None = None  # s; None: the smoother's default
    errors: str = "none"  # rig.toml error budget
    paths: str = "smooth"  # EPM configurations: "smooth" arm paths or "independent" draws
    seed: int = 0


QUICK = Params(poses=12, m_values=(1, 2), n_values=(5, 20), budget=300, smoother_poses=2, smoother_budget=100)


def blocks_for(budget, n):
    """Blocks run for block size n: the budget in configurations, then the 150-step window."""
    return math.ceil(budget / n) + CONVERGED_STEPS


def _ekf_cell(rig, m, n, poses, blocks, seed, errors, paths):
    return run_ekf(rig, make_scenario(rig, m, n, blocks, poses, seed=seed, errors=errors, paths=paths)).outcome()


def _smoother_cell(rig, m, n, poses, blocks, seed, errors, paths, smoother_poses, smoother_blocks, lag):
    """The smoother on the first ``smoother_poses`` sensors of the EKF's scenario, same readings."""
    scenario = make_scenario(rig, m, n, blocks, poses, seed=seed, errors=errors, paths=paths)
    runs = [run_smoother(rig, scenario, pose, lag, smoother_blocks) for pose in range(smoother_poses)]
    return Traces.concatenate(runs).outcome()


def _table(stats, params, key):
    return {f"m={m}": {f"n={n}": stats[(m, n)][key] for n in params.n_values} for m in params.m_values}


def _claims(stats, params):
    """The paper's four statements about Fig. sim_results, on mean n·k."""
    mean = {k: (v["mean_configurations"] if v["mean_configurations"] is not None else np.nan) for k, v in stats.items()}
    ns, ms = params.n_values, params.m_values
    claims = {}
    if 1 in ms and 2 in ms:
        ratio = np.array([mean[(1, n)] / mean[(2, n)] for n in ns])
        claims["m1_over_m2"] = {"per_n": dict(zip(map(str, ns), ratio)), "holds": bool(np.all(ratio >= FASTER))}
    top = max(ms)
    if 2 in ms and top > 2:
        ratio = np.array([mean[(2, n)] / mean[(top, n)] for n in ns])
        claims[f"m2_over_m{top}"] = {"per_n": dict(zip(map(str, ns), ratio)),
                                     "holds": bool(np.all((ratio <= MARGINAL) & (ratio >= 1 / MARGINAL)))}
    if 1 in ms and len(ns) > 1:
        curve = [mean[(1, n)] for n in ns]
        claims["m1_faster_with_n"] = {"per_n": dict(zip(map(str, ns), curve)), "holds": bool(curve[-1] < curve[0])}
    fastest = {str(m): ns[int(np.nanargmin([mean[(m, n)] for n in ns]))] for m in ms
               if m >= 2 and not all(np.isnan(mean[(m, n)]) for n in ns)}
    if fastest and 20 in ns:
        near = set(ns[max(ns.index(20) - 1, 0): ns.index(20) + 2])
        claims["fastest_n_for_m_ge_2"] = {"per_m": fastest, "holds": all(v in near for v in fastest.values())}
    return claims


def run(params, out_dir, execution=None, rig=None, figures=True):
    """Run the observer sweep; writes summary.json, observer.png (unless not ``figures``) and report.md."""
    start = time.perf_counter()
    check_paths(params.paths)
    execution = execution or Execution()
    rig = rig or load_rig()
    cells = [(m, n) for m in params.m_values for n in params.n_values]
    tasks = [dict(rig=rig, m=m, n=n, poses=params.poses, blocks=blocks_for(params.budget, n), seed=params.seed,
                  errors=params.errors, paths=params.paths) for m, n in cells]
    outcomes = run_chunks(_ekf_cell, tasks, execution, desc="observer EKF")
    ekf = {cell: summarize(o, cell[1]) for cell, o in zip(cells, outcomes)}
    smoother = None
    smoother_state = "not available (import magfg.estimators.smoother failed)" if smoother_class() is None else (
        "disabled (--smoother-poses 0)" if params.smoother_poses <= 0 else "ran")
    if smoother_state == "ran":
        smoother_tasks = [dict(task, smoother_poses=min(params.smoother_poses, params.poses),
                               smoother_blocks=blocks_for(params.smoother_budget, task["n"]), lag=params.smoother_lag)
                          for task in tasks]
        outcomes = run_chunks(_smoother_cell, smoother_tasks, execution, desc="observer smoother")
        smoother = {cell: summarize(o, cell[1]) for cell, o in zip(cells, outcomes)}
    output = StudyOutput(out_dir, figures)
    _plot(output, ekf, smoother, params)
    summary = {
        "study": "observer",
        "ekf": {key: _table(ekf, params, key) for key in next(iter(ekf.values()))},
        "smoother": ({key: _table(smoother, params, key) for key in next(iter(smoother.values()))}
                     if smoother else smoother_state),
        "claims": {"ekf": _claims(ekf, params), "smoother": _claims(smoother, params) if smoother else smoother_state},
        "thresholds": {"faster": FASTER, "marginal": MARGINAL},
        "blocks_per_n": {f"n={n}": blocks_for(params.budget, n) for n in params.n_values},
        "params": {k: getattr(params, k) for k in Params.__dataclass_fields__},
        "seconds": time.perf_counter() - start,
    }
    output.write_summary(summary)
    _write_report(output, summary, ekf, smoother, params)
    return summary


def _plot(output, ekf, smoother, params):
    fig, (speed, fraction) = figure(1, 2, width=11.0, height=5.0)
    colours = {m: f"C{i}" for i, m in enumerate(params.m_values)}
    for name, stats, style in (("EKF", ekf, "o-"), ("smoother", smoother, "s--")):
        if stats is None:
            continue
        for m in params.m_values:
            mean = [stats[(m, n)]["mean_configurations"] for n in params.n_values]
            mean = [np.nan if v is None else v for v in mean]
            speed.loglog(params.n_values, mean, style, color=colours[m], markersize=4, label=f"{name}, m = {m}")
            fraction.semilogx(params.n_values, [stats[(m, n)]["converged_fraction"] for n in params.n_values], style,
                              color=colours[m], markersize=4, label=f"{name}, m = {m}")
    for ax in (speed, fraction):
        ax.axvline(20, **PAPER_STYLE, label="paper: fastest near n = 20 (m ≥ 2)")
        ax.set_xlabel("EPM configurations per EKF update, n")
        ax.set_xticks(params.n_values, [str(n) for n in params.n_values])
        ax.set_xticks([], minor=True)
    speed.set_ylabel("mean n·k over converged poses (EPM configurations)")
    speed.set_title(f"(a) convergence speed, {params.poses} random static poses", fontsize=10)
    fraction.set_ylabel("fraction converged (paper's criterion)")
    fraction.set_ylim(-0.02, 1.02)
    fraction.set_title("(b) converged within the budget (paper: all)", fontsize=10)
    fraction.axhline(1.0, **PAPER_STYLE)
    handles, labels = speed.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 7), fontsize=7)
    output.save_figure(fig, "observer")


def _markdown_table(stats, params, key, fmt):
    head = "| m \\ n | " + " | ".join(str(n) for n in params.n_values) + " |"
    lines = [head, "|---" * (len(params.n_values) + 1) + "|"]
    for m in params.m_values:
        values = [stats[(m, n)][key] for n in params.n_values]
        lines.append(f"| {m} | " + " | ".join("–" if v is None else fmt(v) for v in values) + " |")
    return "\n".join(lines)


def _claim_text(claim):
    values = claim.get("per_n") or claim.get("per_m")
    return ", ".join(f"{k}: {'–' if v is None or (isinstance(v, float) and np.isnan(v)) else f'{v:.3g}'}"
                     for k, v in values.items())


def _write_report(output, summary, ekf, smoother, params):
    comparison = []
    top = max(params.m_values)
    statements = (
        ("m1_over_m2", "multiple EPMs converge much faster: mean n·k(m=1)/n·k(m=2) per n", f"≫ 1 (we test ≥ {FASTER})"),
        (f"m2_over_m{top}", f"2 vs {top} EPMs marginal: mean n·k(m=2)/n·k(m={top}) per n", f"≈ 1 (we test within ×{MARGINAL})"),
        ("m1_faster_with_n", "m = 1: larger n converges faster: mean n·k per n", "decreasing"),
        ("fastest_n_for_m_ge_2", "m ≥ 2: fastest n", "≈ 20 (we test the grid neighbours of 20)"),
    )
    for estimator in ("ekf", "smoother"):
        claims = summary["claims"][estimator]
        if not isinstance(claims, dict):
            comparison.append((f"{estimator}: all statements", "–", claims, "–"))
            continue
        for key, text, paper in statements:
            if key in claims:
                comparison.append((f"{estimator}: {text}", paper, _claim_text(claims[key]), yes_no(claims[key]["holds"])))
    comparison.append(("EKF: all poses converge", "100 %",
                       ", ".join(f"m={m}: {percent(min(ekf[(m, n)]['converged_fraction'] for n in params.n_values))}"
                                 f"–{percent(max(ekf[(m, n)]['converged_fraction'] for n in params.n_values))}"
                                 for m in params.m_values), yes_no(all(v["converged_fraction"] == 1.0 for v in ekf.values()))))
    sections = [
        ("Method", f"""
{params.poses} random static poses, the same for every (m, n); EPM configurations `{params.paths}`: one random
{"smooth arm path (rig.toml motion limits)" if params.paths == "smooth" else "independent draw per sample"} per (m, n), 50 Hz; sensor noise and quantization, rig errors `{params.errors}`; the paper's EKF
(magfg.estimators.ekf.BatchedEKF, Table I covariances) from T0 = I. Blocks per n: {summary['blocks_per_n']}.
Mean and median n·k are over converged poses only; the converged fraction says how many that is."""),
        ("EKF: mean n·k (EPM configurations)", _markdown_table(ekf, params, "mean_configurations", lambda v: f"{v:.0f}")),
        ("EKF: converged fraction", _markdown_table(ekf, params, "converged_fraction", percent)),
        ("EKF: diverged fraction (estimate left the workspace region; frozen by the EKF)",
         _markdown_table(ekf, params, "diverged_fraction", percent)),
    ]
    if smoother:
        sections += [
            (f"Smoother (first {params.smoother_poses} poses, budget {params.smoother_budget} configurations): mean n·k",
             _markdown_table(smoother, params, "mean_configurations", lambda v: f"{v:.0f}")),
            ("Smoother: converged fraction", _markdown_table(smoother, params, "converged_fraction", percent)),
        ]
    else:
        sections.append(("Smoother", summary["smoother"] + "."))
    sections.append(("Where we differ, and why", """
The paper reports that the observer converged for all tested poses. Here a share of poses never
converges: the EKF's estimate walks away from the truth and is eventually marked diverged. We keep the
paper's EKF and parameters (T0 = I, Table I) and report this as is. The observer10k study shows what
drives it: the EPM path model (n consecutive samples of a smooth arm path at 30 % speed are nearly
the same configuration, see the observability and conditioning studies; with independent EPM
configurations nearly every pose converges) and, to a lesser degree, the orientation distribution
(uniform over SO(3): many start poses are far from T0 = I)."""))
    output.write_report("Simulated observer: convergence speed over m and n", comparison, sections)
