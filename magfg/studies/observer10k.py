"""The 10,000-pose study (paper Sec. III-C, Fig. sim_results_10k): m = 2 EPMs, n = 20.

The paper's EKF from T0 = I at random static poses (uniform in the workspace, uniform
orientation), in chunks of poses that share one set of random EPM configurations each:
one smooth arm path, or with ``paths = "independent"`` an independent draw per sample
(``magfg.studies.configurations``). Reported: error
traces over iterations (a subsample plus percentile bands), histograms of the
convergence step in position (every axis within 5 mm for 150 steps) and orientation
(e_R < 0.1 for 150 steps), the fraction converged by the paper's criterion, and the
fraction below 1 mm position error at the finish.

The criterion needs 150 in-tolerance steps, so with K iterations only convergence by
step K − 150 can be seen. Optional diagnostics rerun a subsample with (1) the other EPM
path model and (2) every sensor upright (true R = I), to show what drives the poses that do
not converge; the report sets both path models beside the paper's numbers. Main run and
diagnostics go to the workers as one set of chunks.
"""

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from magfg.core.metrics import CONVERGED_STEPS, CONVERGED_TRACE_ERROR, angle_error_deg
from magfg.core.rig import load_rig
from magfg.studies.batched_sim import make_scenario
from magfg.studies.configurations import PATHS, check_paths
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import PAPER_STYLE, StudyOutput, figure, percent, yes_no
from magfg.studies.runs import Traces, run_ekf

HELP = "The paper's 10,000-pose simulation (m = 2, n = 20): traces, convergence histograms, fraction below 1 mm."
PAPER = {"converged_fraction": 1.0, "below_1mm_fraction": 0.950, "orientation_converged_before": 1000}
BELOW = 1e-3  # m: the paper's "below 1 mm at finish"
PATH_LABELS = {"smooth": "smooth arm paths", "independent": "independent configurations"}
UPRIGHT = "upright sensors (true R = I)"
ANGLE_BINS = (0, 30, 60, 90, 120, 150, 180)  # deg, start orientation error (angle of the true R from T0 = I)
TRACES_SHOWN = 60


@dataclass(frozen=True)
class Params:
    poses: int = 10_000
    iterations: int = 500  # EKF updates K; convergence by step K − 150 is detectable
    chunk: int = 1000  # poses per chunk (one EPM path each)
    n_epms: int = 2
    block: int = 20
    diagnostics: int = 300  # poses per diagnostic variant (0: none)
    errors: str = "none"
    paths: str = "smooth"  # EPM configurations: "smooth" arm paths or "independent" draws
    seed: int = 0


QUICK = Params(poses=60, iterations=200, chunk=30, diagnostics=30)


def other_paths(paths):
    """The path model the diagnostics compare with."""
    return next(p for p in PATHS if p != paths)


def variants(paths):
    """Names of the diagnostic variants of a run on ``paths``: the other path model, upright sensors."""
    return PATH_LABELS[other_paths(paths)], UPRIGHT


def _chunk(rig, poses, iterations, n_epms, block, seed, errors, paths, upright=False):
    """One chunk: ``Traces``, each sensor's start orientation error (deg) from T0 = I, and the
    chunk's CPU seconds (its worker's process time)."""
    cpu = time.process_time()
    scenario = make_scenario(rig, n_epms, block, iterations, poses, seed=seed, errors=errors, paths=paths)
    if upright:
        scenario = dataclasses.replace(scenario, rotation=np.broadcast_to(np.eye(3), scenario.rotation.shape).copy())
    traces = run_ekf(rig, scenario)
    return {"traces": traces, "start_angle_deg": angle_error_deg(scenario.rotation, np.eye(3)),
            "cpu_seconds": time.process_time() - cpu}


def _tasks(rig, params, poses, paths, upright=False):
    """Chunks of ``poses`` poses; chunk i has seed [seed, i] whatever the variant (same poses, same EPM seeds)."""
    sizes = [min(params.chunk, poses - start) for start in range(0, poses, params.chunk)]
    return [dict(rig=rig, poses=size, iterations=params.iterations, n_epms=params.n_epms, block=params.block,
                 seed=[params.seed, index], errors=params.errors, paths=paths, upright=upright)
            for index, size in enumerate(sizes)]


def _gather(results):
    return Traces.concatenate([r["traces"] for r in results]), np.concatenate([r["start_angle_deg"] for r in results])


def _by_angle(converged, angle):
    bins = np.array(ANGLE_BINS)
    which = np.clip(np.digitize(angle, bins) - 1, 0, len(bins) - 2)
    return {f"{bins[i]}-{bins[i + 1]} deg": (float(converged[which == i].mean()) if np.any(which == i) else None)
            for i in range(len(bins) - 1)}


def _headline(traces, orientation_limit):
    """The paper's three numbers for ``Traces``: converged, below 1 mm at finish, orientation converged in time."""
    steps = traces.convergence()
    return {"poses": int(len(traces.diverged)),
            "converged_fraction": float((steps["both"] > 0).mean()),
            "below_1mm_fraction": float((traces.position_error[:, -1] < BELOW).mean()),
            "orientation_converged_before_fraction": float(
                ((steps["orientation"] > 0) & (steps["orientation"] < orientation_limit)).mean())}


def run(params, out_dir, execution=None, rig=None, figures=True):
    """Run the 10k study; writes summary.json, observer10k.png and observer10k_why.png (unless not
    ``figures``), report.md."""
    if params.iterations <= CONVERGED_STEPS:
        raise ValueError(f"iterations must exceed the criterion's {CONVERGED_STEPS} steps, got {params.iterations}")
    if params.poses < 1 or params.chunk < 1:
        raise ValueError(f"poses and chunk must be at least 1, got {params.poses} and {params.chunk}")
    check_paths(params.paths)
    execution = execution or Execution()
    rig = rig or load_rig()
    start = time.perf_counter()
    count = min(max(params.diagnostics, 0), params.poses)  # poses per diagnostic variant
    groups = {"main": _tasks(rig, params, params.poses, params.paths)}
    if count:
        other, upright = variants(params.paths)
        groups[other] = _tasks(rig, params, count, other_paths(params.paths))
        groups[upright] = _tasks(rig, params, count, params.paths, upright=True)
    results = run_chunks(_chunk, [task for tasks in groups.values() for task in tasks], execution,
                         desc=f"observer10k ({params.poses} poses" + (f", diagnostics 2 × {count})" if count else ")"))
    gathered, offset = {}, 0
    for name, tasks in groups.items():
        gathered[name] = _gather(results[offset:offset + len(tasks)])
        offset += len(tasks)
    seconds = time.perf_counter() - start
    traces, start_angle = gathered["main"]
    outcome = traces.outcome()
    steps = traces.convergence()
    converged = steps["both"] > 0
    below = traces.position_error[:, -1] < BELOW
    detectable = params.iterations - CONVERGED_STEPS + 1  # latest convergence step the criterion can see
    orientation_limit = min(PAPER["orientation_converged_before"], detectable)
    diagnostics = _diagnostics(params, gathered, converged, start_angle, count)
    by_paths = {params.paths: _headline(traces, orientation_limit)}
    if count:
        by_paths[other_paths(params.paths)] = _headline(gathered[variants(params.paths)[0]][0], orientation_limit)
    output = StudyOutput(out_dir, figures)
    _plot(output, traces, steps, params)
    _plot_why(output, diagnostics, params.paths)
    summary = {
        "study": "observer10k",
        "paths": params.paths,
        "poses": params.poses,
        "iterations": params.iterations,
        "converged_fraction": float(converged.mean()),
        "below_1mm_fraction": float(below.mean()),
        "below_1mm_fraction_of_converged": float(below[converged].mean()) if converged.any() else None,
        "diverged_fraction": float(outcome["diverged"].mean()),
        "position_converged_fraction": float((steps["position"] > 0).mean()),
        "orientation_converged_fraction": float((steps["orientation"] > 0).mean()),
        "orientation_converged_before": orientation_limit,
        "orientation_converged_before_fraction": by_paths[params.paths]["orientation_converged_before_fraction"],
        "by_paths": by_paths,
        "latest_detectable_step": detectable,
        "convergence_step_percentiles": {
            kind: (dict(zip(("50", "90", "99", "100"), np.percentile(s[s > 0], [50, 90, 99, 100]))) if np.any(s > 0) else None)
            for kind, s in steps.items()},
        "median_final_position_error_converged": float(np.median(traces.position_error[converged, -1])) if converged.any() else None,
        "median_final_trace_error_converged": float(np.median(traces.trace_error[converged, -1])) if converged.any() else None,
        "diagnostics": diagnostics,
        "paper": PAPER,
        "params": dataclasses.asdict(params),
        "seconds": seconds,
        "chunk_cpu_seconds": float(sum(r["cpu_seconds"] for r in results)),
        "seconds_total": time.perf_counter() - start,
    }
    output.write_summary(summary)
    _write_report(output, summary, params)
    return summary


def baseline_name(paths):
    return f"baseline ({PATH_LABELS[paths]}, random orientation)"


def _diagnostics(params, gathered, converged, start_angle, count):
    """Converged fraction by start orientation error, and on the two variants (same poses, same seeds)."""
    out = {"converged_by_start_angle": _by_angle(converged, start_angle)}
    if count <= 0:
        return out
    out["subsample_poses"] = count
    # The variants' chunks repeat the first chunks' seeds: same start poses and EPM seeds.
    out[baseline_name(params.paths)] = float(converged[:count].mean())
    for variant in variants(params.paths):
        out[variant] = float((gathered[variant][0].convergence()["both"] > 0).mean())
    return out


def _bands(ax, values, iterations, rng, good, scale, threshold, paper_label):
    shown = rng.choice(len(values), size=min(TRACES_SHOWN, len(values)), replace=False)
    k = np.arange(1, iterations + 1)
    for i in shown:
        ax.semilogy(k, scale * values[i], color="tab:blue" if good[i] else "tab:red", linewidth=0.5, alpha=0.35)
    low, q1, median, q3, high = np.nanpercentile(scale * values, [5, 25, 50, 75, 95], axis=0)
    ax.fill_between(k, low, high, color="grey", alpha=0.25, label="5–95 % of poses")
    ax.fill_between(k, q1, q3, color="grey", alpha=0.45, label="25–75 %")
    ax.semilogy(k, median, color="black", linewidth=1.5, label="median")
    ax.plot([], [], color="tab:blue", linewidth=0.8, label=f"{len(shown)} poses: converged")
    ax.plot([], [], color="tab:red", linewidth=0.8, label="not converged")
    ax.axhline(threshold, **PAPER_STYLE, label=paper_label)
    ax.set_xlabel("EKF iteration k")


def _hist(ax, steps, limit, paper_line=None, paper_label=None):
    ok = steps[steps > 0]
    bins = np.linspace(1, limit, 41)
    ax.hist(ok, bins=bins, color="tab:blue")
    if paper_line is not None:
        ax.axvline(paper_line, **PAPER_STYLE, label=paper_label)
    ax.set_xlabel("convergence step k (EKF iterations)")
    ax.set_ylabel("poses")
    ax.set_title(ax.get_title() + f"\nnot converged: {percent(np.mean(steps <= 0))}", fontsize=10)


def _plot(output, traces, steps, params):
    rng = np.random.default_rng(0)
    good = steps["both"] > 0
    fig, axes = figure(2, 2, width=11.0, height=8.0)
    _bands(axes[0, 0], traces.position_error, params.iterations, rng, good, 1e3, 1.0,
           "1 mm (paper: 95.0 % below at finish)")
    axes[0, 0].set_ylabel("position error e_p (mm)")
    below = np.mean(traces.position_error[:, -1] < BELOW)
    axes[0, 0].set_title(f"(a) position error, {params.poses} poses, m = {params.n_epms}, n = {params.block}\n"
                         f"below 1 mm at finish: {percent(below)} (paper: 95.0 %)", fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="center right")
    _bands(axes[1, 0], traces.trace_error, params.iterations, rng, good, 1.0, CONVERGED_TRACE_ERROR,
           "e_R = 0.1 (criterion)")
    axes[1, 0].set_ylabel("orientation error e_R = tr(I − R̂ᵀR) (dimensionless)")
    axes[1, 0].set_title("(c) orientation error", fontsize=10)
    axes[1, 0].legend(fontsize=7, loc="center right")
    limit = params.iterations - CONVERGED_STEPS + 1
    axes[0, 1].set_title("(b) convergence in position (all axes < 5 mm for 150 steps)", fontsize=10)
    _hist(axes[0, 1], steps["position"], limit)
    axes[1, 1].set_title("(d) convergence in orientation (e_R < 0.1 for 150 steps)", fontsize=10)
    paper = PAPER["orientation_converged_before"]
    _hist(axes[1, 1], steps["orientation"], limit, paper if paper <= limit else None, "paper: all before 1000")
    if paper > limit:
        axes[1, 1].text(0.98, 0.9, f"paper: all before k = {paper}\n(beyond this run's {limit})", ha="right",
                        va="top", transform=axes[1, 1].transAxes, fontsize=8)
    output.save_figure(fig, "observer10k")


def _plot_why(output, diagnostics, paths):
    fig, (left, right) = figure(1, 2, width=11.0, height=4.2)
    by_angle = {k: v for k, v in diagnostics["converged_by_start_angle"].items() if v is not None}
    left.bar(range(len(by_angle)), list(by_angle.values()), color="tab:blue")
    left.set_xticks(range(len(by_angle)), list(by_angle), fontsize=8)
    left.axhline(1.0, **PAPER_STYLE, label="paper: all converge")
    left.set_xlabel("start orientation error, angle of true R from T0 = I")
    left.set_ylabel("fraction converged")
    left.set_ylim(0, 1.05)
    left.set_title("(a) converged fraction by start orientation error", fontsize=10)
    left.legend(fontsize=8, loc="lower left")
    names = [k for k in (baseline_name(paths), *variants(paths)) if k in diagnostics]
    if names:
        right.bar(range(len(names)), [diagnostics[k] for k in names], color=["tab:blue", "tab:green", "tab:orange"][:len(names)])
        right.set_xticks(range(len(names)), [k.replace(" (", "\n(") for k in names], fontsize=8)
    right.axhline(1.0, **PAPER_STYLE, label="paper: all converge")
    right.set_ylabel("fraction converged")
    right.set_ylim(0, 1.05)
    right.set_title(f"(b) same {diagnostics.get('subsample_poses', 0)} poses, one change each", fontsize=10)
    right.legend(fontsize=8, loc="lower left")
    output.save_figure(fig, "observer10k_why")


def _write_report(output, s, params):
    limit = s["orientation_converged_before"]
    comparison = []
    for paths, h in s["by_paths"].items():
        which = f"{PATH_LABELS[paths]}, {h['poses']} poses" + ("" if paths == s["paths"] else " (diagnostic subsample)")
        comparison += [
            (f"poses converged (paper's criterion); {which}", percent(PAPER["converged_fraction"]),
             percent(h["converged_fraction"]), yes_no(h["converged_fraction"] >= PAPER["converged_fraction"])),
            (f"position error below 1 mm at finish; {which}", percent(PAPER["below_1mm_fraction"]),
             percent(h["below_1mm_fraction"]), yes_no(h["below_1mm_fraction"] >= PAPER["below_1mm_fraction"])),
            (f"orientation converged before {limit} iterations; {which}", "100 % (before 1000)",
             percent(h["orientation_converged_before_fraction"]), yes_no(h["orientation_converged_before_fraction"] >= 1.0)),
        ]
    steps = "; ".join(f"{kind} " + ("–" if q is None else "/".join(f"{v:.0f}" for v in q.values()))
                      for kind, q in s["convergence_step_percentiles"].items())
    d = s["diagnostics"]
    why = "\n".join(f"- {k}: {percent(v)}" for k, v in d.items() if isinstance(v, float))
    angles = ", ".join(f"{k}: {'–' if v is None else percent(v)}" for k, v in d["converged_by_start_angle"].items())
    sections = [
        ("Method", f"""
{s['poses']} random static poses in chunks of {params.chunk} (EPM configurations: {PATH_LABELS[params.paths]}, one
random set per chunk), m = {params.n_epms},
n = {params.block}, K = {s['iterations']} EKF iterations, sensor noise and quantization, rig errors
`{params.errors}`, the paper's EKF from T0 = I. Convergence by step {s['latest_detectable_step']} is detectable
(the criterion needs 150 steps after it). Wall time {s['seconds']:.1f} s for the {s['poses']} poses and the
diagnostics ({s['seconds_total']:.1f} s with figures and report)."""),
        ("Headline numbers", f"""
- converged (paper's criterion): {percent(s['converged_fraction'])}; diverged (EKF gave up): {percent(s['diverged_fraction'])}
- below 1 mm at finish: {percent(s['below_1mm_fraction'])} of all poses, {percent(s['below_1mm_fraction_of_converged'] or 0.0)} of the converged
- converged in position: {percent(s['position_converged_fraction'])}, in orientation: {percent(s['orientation_converged_fraction'])}
- convergence step k, percentiles 50/90/99/100 of the converged: {steps}
- median final error of converged poses: {1e3 * (s['median_final_position_error_converged'] or np.nan):.3f} mm, e_R = {s['median_final_trace_error_converged'] or np.nan:.2e}"""),
        ("Where we differ, and why", f"""
The paper reports that every pose converged and 95.0 % ended below 1 mm. We keep the paper's EKF and
Table I parameters and starting point T0 = I, and find that a share of poses never converges (the
estimate walks off and the EKF marks it diverged), while the poses that do converge end well below
1 mm (noise-only simulation). Converged fraction by start orientation error: {angles}.

Diagnostics on the same poses and seeds, changing one thing each:

{why}

With n = 20 consecutive samples of a smooth arm path (0.4 s at ≤ 0.1 m/s), the configurations in a block
are nearly the same (observability study: consecutive pairs are 1–2 orders of magnitude closer to
degenerate), so each update is weakly informative about the rotation about gravity and the first
updates from T0 = I can run away. The paper's simulated EPM paths are not specified beyond "random";
ours follow rig.toml's arm limits. The paper's update is written T·exp(K ỹ t); magfg's EKF applies
the full step."""),
    ]
    output.write_report("The 10,000-pose simulation (m = 2, n = 20)", comparison, sections)
