"""Active sensing (issue 12): random smooth vs planned EPM paths, with and without the actuation constraint.

For m = 1, 2, 3 EPMs, the same random static poses (uniform in the workspace, any orientation) are
localized on three path kinds under the same arm limits: ``random`` (the smooth random path of
``magfg simulate``), ``planned`` (``magfg.planning.BlockPlanner`` in the loop, each sensor its own
arms, starting at rest where the random path starts) and ``planned_actuated`` (the same, holding the
field at the estimated robot position within 5° and 5 % of a commanded field: the field the start
configuration makes at the workspace centre, where both estimators start). Estimators: the paper's EKF
from T0 = I (batched, every pose) and the fixed-lag smoother (a subsample; its planner uses prior pose
hypotheses until its first fix).

Reported per (m, path, estimator): converged fraction and median configurations to convergence n·k
(the paper's criterion: 150 consecutive blocks within 5 mm per axis and tr(I − R̂ᵀR) < 0.1), median
final errors, the first block's window at the true pose (log det, rank and condition number of its
whitened information, Table I R as in the conditioning study) and the mean over the run's blocks of each
block's own log det there (the target's information gain per block: planned or actuated minus random,
m = 2, the smoother's runs); for the smoother, the share whose first
fix came from the first 0.4 s of data (the initializer's first attempt, on the first block alone, and
within tolerance); for the actuated paths, the share of configurations within the tolerance.
"""

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from magfg.core.metrics import (CONVERGED_STEPS, angle_error_deg, convergence_step,
                                within_tolerance)
from magfg.core.rig import load_rig
from magfg.planning import ActuationConstraint, BlockPlanner, InformationWeights, PlannerSettings, pose_information
from magfg.sim.closed_loop import EkfLoop, FixedPath, SmootherLoop, closed_loop
from magfg.studies.batched_sim import make_scenario
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import PAPER_STYLE, StudyOutput, figure, percent, yes_no

HELP = "Active sensing: random vs planned EPM paths (± actuation constraint), m = 1, 2, 3, the paper's EKF and the smoother."
PATHS = ("random", "planned", "planned_actuated")
ESTIMATORS = ("ekf", "smoother")
PAPER = {"converged_fraction": 1.0}  # the paper's EKF from T0 = I on its (unspecified) random paths
TARGETS = {"ekf_converged_fraction": 0.99, "speedup": 5.0, "smoother_first_fix_fraction": 0.99, "gain_retained": 0.5}
RANK_TOLERANCE = 1e-9  # eigenvalues below this × the largest count as zero


@dataclass(frozen=True)
class Params:
    poses: int = 1000  # EKF poses per (m, path)
    iterations: int = 200  # EKF blocks (convergence by block iterations − 150 is detectable)
    chunk: int = 100  # EKF poses per chunk
    smoother_poses: int = 20  # of the same poses, also run through the smoother
    smoother_blocks: int = 160  # blocks per smoother run (< 150: no convergence figures)
    m_values: tuple = (1, 2, 3)
    block: int = 20
    candidates: int = 256  # planner candidates per block
    horizon: int = 1  # planner horizon, blocks
    stride: int = 5  # every stride-th sample scored
    actuation_angle_deg: float = 5.0
    actuation_magnitude: float = 0.05
    errors: str = "none"
    seed: int = 0


QUICK = Params(poses=8, iterations=155, chunk=8, smoother_poses=2, smoother_blocks=6, m_values=(1, 2), candidates=32)


def _planner(rig, params, m):
    settings = PlannerSettings(candidates=params.candidates, horizon=params.horizon, stride=params.stride)
    return BlockPlanner(rig, m, params.block, settings)


def _scenario(rig, params, m, poses, seed, blocks):
    return make_scenario(rig, m, params.block, blocks, poses, seed=seed, errors=params.errors)


def _blocks_information(rig, params, rotation, position, run, epm_moment):
    """Whitened information (Table I R), (P, K, 6, 6), of each of the K blocks of a run's configurations
    (``run.epm_position``, ``run.epm_axis`` (P, K·n, m, 3), world) at the true poses, rotation (P, 3, 3)
    and position (P, 3) m."""
    n_poses, samples, m = run.epm_position.shape[:3]
    shape = (n_poses, samples // params.block, params.block, m, 3)
    return pose_information(rotation[:, None], position[:, None], run.epm_position.reshape(shape),
                            run.epm_axis.reshape(shape), epm_moment, InformationWeights.paper(rig), rig.field_model,
                            rig.up_world)


def _window(information):
    """log det, rank and condition number of whitened information (..., 6, 6)."""
    eig = np.linalg.eigvalsh(information)
    rank = np.count_nonzero(eig > RANK_TOLERANCE * eig[..., -1:], axis=-1)
    return {"window_logdet": np.sum(np.log(np.maximum(eig, 1e-300)), axis=-1),
            "window_rank": rank, "window_condition": np.sqrt(eig[..., -1] / np.maximum(eig[..., 0], 1e-300))}


def _constraint(rig, params, scenario, rows):
    """The commanded field (P, 3) T, world: what the start configuration makes where the estimators start,
    the workspace centre (the EKF's T0 = I; the smoother's first planning hypothesis)."""
    field, _ = rig.field_model(np.zeros((len(rows), 3)), scenario.epm_position[1], scenario.epm_axis[1],
                               scenario.epm_moment)
    return ActuationConstraint(field=field, angle=np.radians(params.actuation_angle_deg),
                               magnitude=params.actuation_magnitude)


def _outcome(rig, params, scenario, rows, run, constraint):
    """Per-sensor results of a closed-loop run (plain arrays)."""
    R, p = scenario.rotation[rows], scenario.position[rows]
    ok = within_tolerance(p[:, None], run.position, R[:, None], run.rotation)
    step = convergence_step(ok)
    out = {"converged_step": step, "final_position_error": np.linalg.norm(run.position[:, -1] - p, axis=-1),
           "final_angle_deg": angle_error_deg(R, run.rotation[:, -1]),
           "first_ok_block": np.where(ok.any(axis=1), np.argmax(ok, axis=1), -1)}
    information = _blocks_information(rig, params, R, p, run, scenario.epm_moment)  # (P, K, 6, 6)
    out.update(_window(information[:, 0]))  # the first block's
    out["run_logdet"] = np.linalg.slogdet(information)[1].mean(axis=1)
    if constraint is not None:
        # The estimate each block was planned from: the previous block's (before the first, the start T0 = I).
        previous = np.concatenate([np.zeros_like(run.position[:, :1]), run.position[:, :-1]], axis=1)
        previous = np.where(np.isfinite(previous), previous, 0.0)
        at = np.repeat(previous, params.block, axis=1)
        field = constraint.field_at(at, run.epm_position, run.epm_axis, scenario.epm_moment, rig.field_model)
        out["constraint_fraction"] = np.mean(constraint.violation(field, extra=1) <= 1.0, axis=1)
        out["planner_feasible_fraction"] = run.feasible.mean(axis=1)
    return out


def _ekf_chunk(rig, params, m, path, poses, seed):
    scenario = _scenario(rig, params, m, poses, seed, params.iterations)
    planner = _planner(rig, params, m)
    rows = np.arange(poses)
    source = FixedPath(planner, scenario.epm_position, scenario.epm_axis) if path == "random" else planner
    constraint = _constraint(rig, params, scenario, rows) if path == "planned_actuated" else None
    rng = np.random.default_rng([*seed, PATHS.index(path)])
    estimator = EkfLoop(rig, poses, scenario.epm_moment)
    run = closed_loop(rig, estimator, source, (scenario.rotation, scenario.position), scenario.epm_position[:2],
                      scenario.epm_axis[:2], params.iterations, scenario.errors, rng, constraint)
    out = _outcome(rig, params, scenario, rows, run, constraint)
    out["diverged"] = estimator.ekf.diverged.copy()
    return out


def _smoother_chunk(rig, params, m, path, pose, seed):
    scenario = _scenario(rig, params, m, params.smoother_poses, seed, params.smoother_blocks)
    planner = _planner(rig, params, m)
    rows = np.array([pose])
    source = FixedPath(planner, scenario.epm_position, scenario.epm_axis) if path == "random" else planner
    constraint = _constraint(rig, params, scenario, rows) if path == "planned_actuated" else None
    rng = np.random.default_rng([*seed, pose, PATHS.index(path)])
    estimator = SmootherLoop(rig, scenario.epm_moment, params.block)
    run = closed_loop(rig, estimator, source, (scenario.rotation[rows], scenario.position[rows]),
                      scenario.epm_position[:2], scenario.epm_axis[:2], params.smoother_blocks, scenario.errors, rng,
                      constraint)
    out = _outcome(rig, params, scenario, rows, run, constraint)
    got = np.isfinite(run.position[0, :, 0])
    first = int(np.argmax(got)) if got.any() else -1
    first_ok = first >= 0 and bool(within_tolerance(scenario.position[pose], run.position[0, first],
                                                    scenario.rotation[pose], run.rotation[0, first]))
    out["first_fix_from_first_block"] = np.array([bool(estimator.first_attempt_ok) and first_ok])
    out["first_estimate_block"] = np.array([first])
    return out


def _tasks(rig, params):
    ekf, smoother = [], []
    for m in params.m_values:
        for path in PATHS:
            for index, start in enumerate(range(0, params.poses, params.chunk)):
                ekf.append(dict(rig=rig, params=params, m=m, path=path, poses=min(params.chunk, params.poses - start),
                                seed=[params.seed, m, index]))
            smoother += [dict(rig=rig, params=params, m=m, path=path, pose=i, seed=[params.seed, m, 10_000])
                         for i in range(params.smoother_poses)]
    return ekf, smoother


def _gather(results, tasks):
    """(m, path) -> concatenated per-sensor arrays."""
    grouped = {}
    for task, result in zip(tasks, results):
        grouped.setdefault((task["m"], task["path"]), []).append(result)
    return {key: {name: np.concatenate([r[name] for r in rs]) for name in rs[0]} for key, rs in grouped.items()}


def _median(values):
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else None


def _summarize(o, block, blocks, rate):
    converged = o["converged_step"] > 0
    measurable = blocks >= CONVERGED_STEPS
    s = {
        "poses": int(len(converged)),
        "converged_fraction": float(converged.mean()) if measurable else None,
        "median_configurations": float(np.median(block * o["converged_step"][converged])) if converged.any() else None,
        "median_final_position_error": _median(o["final_position_error"]),
        "median_final_angle_deg": _median(o["final_angle_deg"]),
        "median_window_condition": _median(o["window_condition"]),
        "mean_window_logdet": float(np.mean(o["window_logdet"])),
        "mean_run_logdet": float(np.mean(o["run_logdet"])),
        "window_full_rank_fraction": float(np.mean(o["window_rank"] == 6)),
    }
    if "diverged" in o:
        s["diverged_fraction"] = float(o["diverged"].mean())
    if "constraint_fraction" in o:
        s["constraint_fraction"] = float(np.mean(o["constraint_fraction"]))
        s["planner_feasible_fraction"] = float(np.mean(o["planner_feasible_fraction"]))
    if "first_fix_from_first_block" in o:
        s["first_fix_fraction"] = float(np.mean(o["first_fix_from_first_block"]))
        first = o["first_estimate_block"]
        s["median_first_estimate_s"] = _median(np.where(first >= 0, (first + 1) * block / rate, np.nan))
    return s


def _targets(summary, params):
    """The issue's targets from the summary (None where a figure is missing)."""
    def get(m, path, estimator, key):
        return summary.get(f"m={m}", {}).get(path, {}).get(estimator, {}).get(key)

    def ratio(a, b):
        return None if a is None or b is None or b == 0 else a / b

    out = {}
    converged = get(2, "planned", "ekf", "converged_fraction")
    out["ekf_planned_m2_converged_fraction"] = converged
    out["ekf_m2_speedup"] = ratio(get(2, "random", "ekf", "median_configurations"),
                                  get(2, "planned", "ekf", "median_configurations"))
    first_block_seconds = params.block / load_rig().rate
    out["smoother_planned_m2_first_fix_fraction"] = get(2, "planned", "smoother", "first_fix_fraction")
    out["first_fix_seconds_of_data"] = first_block_seconds
    out["ekf_m1_planned_error_over_m2_random"] = ratio(get(1, "planned", "ekf", "median_final_position_error"),
                                                       get(2, "random", "ekf", "median_final_position_error"))
    out["smoother_m1_planned_error_over_m2_random"] = ratio(get(1, "planned", "smoother", "median_final_position_error"),
                                                            get(2, "random", "smoother", "median_final_position_error"))
    # The gain per block over the whole run, at the truth (the smoother's runs: its estimate, where the
    # constraint holds the field, settles after the first fix; the EKF's jumps for seconds), and that of the
    # first block alone, where the smoother's planner designs for its prior (the EKF's for T0 = I).
    which = "smoother" if params.smoother_poses else "ekf"
    for key, suffix in (("mean_run_logdet", ""), ("mean_window_logdet", "_first_block")):
        random, planned, actuated = (get(2, p, which, key) for p in PATHS)
        out[f"m2_information_gain_nats{suffix}"] = None if planned is None else planned - random
        out[f"m2_actuated_information_gain_nats{suffix}"] = None if actuated is None else actuated - random
        out[f"gain_retained{suffix}"] = ratio(out[f"m2_actuated_information_gain_nats{suffix}"],
                                              out[f"m2_information_gain_nats{suffix}"])
    out["met"] = {
        "ekf_converged": converged is not None and converged >= TARGETS["ekf_converged_fraction"],
        "speedup": out["ekf_m2_speedup"] is not None and out["ekf_m2_speedup"] >= TARGETS["speedup"],
        "smoother_first_fix": (out["smoother_planned_m2_first_fix_fraction"] or 0.0) >= TARGETS["smoother_first_fix_fraction"],
        "m1_planned_reaches_m2_random": (out["ekf_m1_planned_error_over_m2_random"] is not None
                                         and out["ekf_m1_planned_error_over_m2_random"] <= 1.0),
        "gain_retained": out["gain_retained"] is not None and out["gain_retained"] >= TARGETS["gain_retained"],
    }
    return out


def run(params, out_dir, execution=None, rig=None):
    """Run the study; writes summary.json, active.png and report.md into ``out_dir``."""
    if params.poses < 1 or params.chunk < 1 or params.smoother_poses < 0 or params.iterations < 1:
        raise ValueError(f"poses, chunk and iterations must be ≥ 1 and smoother_poses ≥ 0, got {params}")
    if not set(params.m_values) <= {1, 2, 3, 4, 5, 6}:
        raise ValueError(f"m_values must be EPM counts in 1..6, got {params.m_values}")
    execution = execution or Execution()
    rig = rig or load_rig()
    start = time.perf_counter()
    ekf_tasks, smoother_tasks = _tasks(rig, params)
    ekf = _gather(run_chunks(_ekf_chunk, ekf_tasks, execution, desc=f"active: EKF ({len(ekf_tasks)} chunks)"), ekf_tasks)
    smoother = _gather(run_chunks(_smoother_chunk, smoother_tasks, execution,
                                  desc=f"active: smoother ({len(smoother_tasks)} runs)"), smoother_tasks) if smoother_tasks else {}
    summary = {"study": "active"}
    for m in params.m_values:
        summary[f"m={m}"] = {path: {
            "ekf": _summarize(ekf[(m, path)], params.block, params.iterations, rig.rate),
            **({"smoother": _summarize(smoother[(m, path)], params.block, params.smoother_blocks, rig.rate)}
               if smoother else {}),
        } for path in PATHS}
    summary["targets"] = _targets(summary, params)
    summary.update({"paper": PAPER, "params": dataclasses.asdict(params), "seconds": time.perf_counter() - start})
    output = StudyOutput(out_dir)
    _plot(output, summary, params)
    output.write_summary(summary)
    _write_report(output, summary, params)
    return summary


def _bars(ax, summary, params, estimator, key, scale=1.0):
    width = 0.8 / len(PATHS)
    colors = {"random": "tab:grey", "planned": "tab:blue", "planned_actuated": "tab:orange"}
    for j, path in enumerate(PATHS):
        values = [summary[f"m={m}"][path].get(estimator, {}).get(key) for m in params.m_values]
        values = [np.nan if v is None else scale * v for v in values]
        ax.bar(np.arange(len(params.m_values)) + (j - 1) * width, values, width, color=colors[path], label=path)
    ax.set_xticks(range(len(params.m_values)), [f"m = {m}" for m in params.m_values])


def _plot(output, summary, params):
    fig, axes = figure(2, 2, width=11.0, height=8.0)
    _bars(axes[0, 0], summary, params, "ekf", "converged_fraction")
    axes[0, 0].axhline(PAPER["converged_fraction"], **PAPER_STYLE, label="paper: 100 %")
    axes[0, 0].axhline(TARGETS["ekf_converged_fraction"], color="tab:green", linestyle="--", linewidth=1, label="target 99 %")
    axes[0, 0].set_ylim(0, 1.05)
    axes[0, 0].set_ylabel("fraction converged (paper's criterion)")
    axes[0, 0].set_title(f"(a) paper's EKF from T0 = I, {params.poses} poses per bar", fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    _bars(axes[0, 1], summary, params, "ekf", "median_configurations")
    axes[0, 1].set_ylabel("median configurations to convergence n·k")
    axes[0, 1].set_title("(b) EKF: configurations to convergence (converged poses)", fontsize=10)
    axes[0, 1].legend(fontsize=7)
    _bars(axes[1, 0], summary, params, "ekf", "median_final_position_error", 1e3)
    axes[1, 0].set_yscale("log")
    axes[1, 0].set_ylabel("median final position error (mm)")
    axes[1, 0].set_title("(c) EKF: final position error", fontsize=10)
    axes[1, 0].legend(fontsize=7)
    if params.smoother_poses:
        _bars(axes[1, 1], summary, params, "smoother", "first_fix_fraction")
        axes[1, 1].axhline(TARGETS["smoother_first_fix_fraction"], color="tab:green", linestyle="--", linewidth=1,
                           label="target 99 %")
        axes[1, 1].set_ylim(0, 1.05)
        axes[1, 1].set_ylabel("fraction with a fix from the first 0.4 s")
        axes[1, 1].set_title(f"(d) smoother: first fix from the first block, {params.smoother_poses} poses per bar",
                             fontsize=10)
        axes[1, 1].legend(fontsize=7, loc="lower right")
    output.save_figure(fig, "active")


def _fmt(value, fmt="{:.3g}"):
    return "–" if value is None else fmt.format(value)


def _write_report(output, s, params):
    t = s["targets"]
    comparison = [
        ("EKF from T0 = I converges (m = 2, planned)", percent(PAPER["converged_fraction"]),
         _fmt(t["ekf_planned_m2_converged_fraction"], "{:.1%}"), yes_no(t["met"]["ekf_converged"])),
    ]
    rows = ["| m | path | estimator | converged | median n·k | final e_p (mm) | final e_R (°) | window N_c | full rank | first fix ≤ 0.4 s | constraint held |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in params.m_values:
        for path in PATHS:
            for estimator, r in s[f"m={m}"][path].items():
                rows.append(f"| {m} | {path} | {estimator} | {_fmt(r['converged_fraction'], '{:.1%}')} | "
                            f"{_fmt(r['median_configurations'], '{:.0f}')} | "
                            f"{_fmt(None if r['median_final_position_error'] is None else 1e3 * r['median_final_position_error'])} | "
                            f"{_fmt(r['median_final_angle_deg'])} | {_fmt(r['median_window_condition'])} | "
                            f"{percent(r['window_full_rank_fraction'])} | {_fmt(r.get('first_fix_fraction'), '{:.1%}')} | "
                            f"{_fmt(r.get('constraint_fraction'), '{:.1%}')} |")
    targets = "\n".join([
        f"- EKF (m = 2) on planned paths converges on {_fmt(t['ekf_planned_m2_converged_fraction'], '{:.1%}')} of {params.poses} poses "
        f"(target ≥ 99 %): {'met' if t['met']['ekf_converged'] else 'missed'}",
        f"- median configurations to convergence, random / planned: {_fmt(t['ekf_m2_speedup'], '{:.2f}')} × (target ≥ 5 ×): "
        f"{'met' if t['met']['speedup'] else 'missed'}",
        f"- smoother (m = 2, planned) first fix from the first {t['first_fix_seconds_of_data']:.1f} s of data: "
        f"{_fmt(t['smoother_planned_m2_first_fix_fraction'], '{:.1%}')} of {params.smoother_poses} (target ≥ 99 %): "
        f"{'met' if t['met']['smoother_first_fix'] else 'missed'}",
        f"- m = 1 planned over m = 2 random, median final position error: EKF {_fmt(t['ekf_m1_planned_error_over_m2_random'], '{:.2f}')}, "
        f"smoother {_fmt(t['smoother_m1_planned_error_over_m2_random'], '{:.2f}')} (target ≤ 1): "
        f"{'met' if t['met']['m1_planned_reaches_m2_random'] else 'missed'}",
        f"- information gain per block over random, mean over the run (m = 2, {'smoother' if params.smoother_poses else 'EKF'} runs, at the truth): planned {_fmt(t['m2_information_gain_nats'], '{:.2f}')} nats, "
        f"actuated {_fmt(t['m2_actuated_information_gain_nats'], '{:.2f}')} nats: retained {_fmt(t['gain_retained'], '{:.0%}')} "
        f"(target ≥ 50 %): {'met' if t['met']['gain_retained'] else 'missed'}; the first block alone: planned "
        f"{_fmt(t['m2_information_gain_nats_first_block'], '{:.2f}')} nats, actuated "
        f"{_fmt(t['m2_actuated_information_gain_nats_first_block'], '{:.2f}')} nats",
    ])
    sections = [
        ("Method", f"""
{params.poses} random static poses per (m, path) for the paper's EKF from T0 = I ({params.iterations} blocks of
n = {params.block}), {params.smoother_poses} of them also through the fixed-lag smoother ({params.smoother_blocks}
blocks); rig errors `{params.errors}`. The planner draws {params.candidates} candidate rollouts per block (horizon
{params.horizon} block, every {params.stride}th sample scored) under rig.toml's arm limits and picks the largest
D-optimal gain at the estimator's posterior. Wall time {s['seconds']:.0f} s."""),
        ("Results", "\n".join(rows)),
        ("Targets", targets),
        ("Where we differ, and why", """
The paper reports that its EKF from T0 = I converged on every pose. On our smooth random arm paths it does
not, and choosing each block for information does not rescue the poses the filter loses in its first
updates from T0 = I: there each update is a full Gauss–Newton step from a linearization far off, and more
information per block makes it wilder (planned at the true pose, an oracle, the EKF converges less often:
benchmarks/bench_active_bounds.py). Diversity within a block is what helps, and within the arm limits a
block of 20 samples covers at most 4 cm and 0.4 rad per EPM, far from the independent configurations on
which the EKF converges (observer10k diagnostics)."""),
    ]
    output.write_report("Active sensing: planned vs random EPM paths", comparison, sections)
