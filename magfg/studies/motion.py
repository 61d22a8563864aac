"""Motion tolerance (paper Sec. V, Fig. speed_results): slow drift and short spikes of the sensor.

Every case runs the same random start poses, EPM path and sensor noise as the static
baseline; only the sensor's motion differs (``magfg.sim.sensor_motion.MotionSpec``), and it
begins at ``motion_start`` s, once the filter has had time to converge:
- linear drift at constant speed along a random direction (world frame), no rotation;
- angular drift at constant rate about a random axis (sensor frame), no translation;
- a spike: a raised-cosine out-and-back excursion of 5 or 10 cm.
Starting the motion late differs from the paper, which moved the world frame throughout:
in simulation, convergence from T0 = I is so sensitive that any change to the truth
(even 0.01 mm/s of drift) reshuffles which poses converge, which would hide the effect
of the motion itself.
A sensor is *settled* when the paper's tolerance (every axis within 5 mm of the moving
truth, e_R < 0.1) holds over the last 150 EKF steps. The reference set is the sensors
that, in the static baseline, converged (paper's criterion) before the motion starts and
are settled at the end; a motion is *harmless* when at least ``HARMLESS`` of them are
still settled with it.
"""

import time
from dataclasses import asdict, dataclass

import numpy as np

from magfg.core.metrics import CONVERGED_STEPS
from magfg.core.rig import load_rig
from magfg.sim.sensor_motion import MotionSpec
from magfg.studies.batched_sim import make_scenario
from magfg.studies.configurations import check_paths
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import PAPER_STYLE, StudyOutput, figure, percent, yes_no
from magfg.studies.runs import SMOOTHER_PATIENCE, Traces, finite_median, run_ekf, run_smoother, smoother_class

HELP = "Tolerance of the EKF (and the smoother) to slow sensor drift and short spikes."
HARMLESS = 0.95  # share of the reference sensors (see the module docstring) that must stay settled
PAPER = {"linear_mm_s": 0.1, "angular_deg_s": 2.0, "spikes": {"50": 4.0, "100": 2.0}}  # harmless up to these


@dataclass(frozen=True)
class Params:
    poses: int = 100
    iterations: int = 350  # EKF updates; the last 150 judge "settled"
    n_epms: int = 2
    block: int = 20
    linear_mm_s: tuple = (0.01, 0.03, 0.1, 0.3, 1.0)
    angular_deg_s: tuple = (0.2, 0.6, 2.0, 6.0, 20.0)
    spikes: tuple = ((50, (1.0, 2.0, 4.0, 6.0, 8.0)), (100, (1.0, 2.0, 3.0, 4.0)))  # (size mm, durations s)
    motion_start: float = 40.0  # s: drifts begin and spikes start here
    smoother_poses: int = 3
    smoother_lag: float | None = None  # s; None: the smoother's default
    errors: str = "none"
    paths: str = "smooth"  # EPM configurations: "smooth" arm paths or "independent" draws
    seed: int = 0


QUICK = Params(poses=10, iterations=170, linear_mm_s=(0.1, 1.0), angular_deg_s=(2.0,), spikes=((50, (2.0,)),),
               motion_start=4.0, smoother_poses=1)


def cases(params):
    """(family, value, MotionSpec) for the static baseline and every drift and spike."""
    out = [("static", 0.0, MotionSpec())]
    out += [("linear", v, MotionSpec(kind="drift", linear_velocity=v * 1e-3, angular_velocity=0.0))
            for v in params.linear_mm_s]
    out += [("angular", w, MotionSpec(kind="drift", linear_velocity=0.0, angular_velocity=np.radians(w)))
            for w in params.angular_deg_s]
    out += [(f"spike {size:g} mm", d, MotionSpec(kind="spike", spike_size=size * 1e-3, spike_duration=d, spike_start=0.0))
            for size, durations in params.spikes for d in durations]
    return out


def _check(params, rig):
    check_paths(params.paths)
    window_start = (params.iterations - CONVERGED_STEPS) * params.block / rig.rate  # s
    longest = max((d for _, durations in params.spikes for d in durations), default=0.0)
    if params.iterations <= CONVERGED_STEPS:
        raise ValueError(f"iterations must exceed the {CONVERGED_STEPS}-step settling window, got {params.iterations}")
    if params.motion_start + longest >= window_start:
        raise ValueError(f"motion must start, and spikes end, before the settling window starts at {window_start:g} s: "
                         f"start {params.motion_start:g} s + {longest:g} s is too late; run more iterations")


def _scenario(rig, motion, poses, iterations, n_epms, block, seed, errors, motion_start, paths):
    return make_scenario(rig, n_epms, block, iterations, poses, seed=seed, motion=motion, errors=errors,
                         motion_start=motion_start, paths=paths)


def _ekf_case(rig, motion, poses, iterations, n_epms, block, seed, errors, motion_start, paths):
    return run_ekf(rig, _scenario(rig, motion, poses, iterations, n_epms, block, seed, errors, motion_start,
                                  paths)).outcome()


def _smoother_case(rig, motion, poses, iterations, n_epms, block, seed, errors, motion_start, paths, smoother_poses,
                   lag):
    scenario = _scenario(rig, motion, poses, iterations, n_epms, block, seed, errors, motion_start, paths)
    return Traces.concatenate([run_smoother(rig, scenario, pose, lag) for pose in range(smoother_poses)]).outcome()


def _effects(outcomes, listed, start_block):
    """Per case: share of the reference sensors still settled, and their median final errors.

    Reference: converged in the static baseline by block ``start_block`` (before any
    motion) and settled there at the end.
    """
    static = outcomes[0]
    baseline = static["settled"] & (static["converged_step"] > 0) & (static["converged_step"] <= start_block)
    effects = []
    for (family, value, _), o in zip(listed, outcomes):
        kept = o["settled"][baseline].mean() if baseline.any() else np.nan
        effects.append({
            "family": family, "value": value, "reference": int(baseline.sum()),
            "settled_fraction": float(o["settled"].mean()),
            "kept_fraction": float(kept), "harmless": bool(kept >= HARMLESS),
            "median_final_position_error": finite_median(o["final_position_error"][baseline]),
            "median_final_trace_error": finite_median(o["final_trace_error"][baseline]),
        })
    return effects


def _limits(effects):
    """Largest value of each family up to which every tested value is harmless (None: not even the first)."""
    limits = {}
    for family in dict.fromkeys(e["family"] for e in effects if e["family"] != "static"):
        rows = sorted((e for e in effects if e["family"] == family), key=lambda e: e["value"])
        limit = None
        for row in rows:
            if not row["harmless"]:
                break
            limit = row["value"]
        limits[family] = limit
    return limits


def run(params, out_dir, execution=None, rig=None):
    """Run the motion study; writes summary.json, motion.png and report.md."""
    start = time.perf_counter()
    execution = execution or Execution()
    rig = rig or load_rig()
    _check(params, rig)
    listed = cases(params)
    base = dict(rig=rig, poses=params.poses, iterations=params.iterations, n_epms=params.n_epms, block=params.block,
                seed=params.seed, errors=params.errors, motion_start=params.motion_start, paths=params.paths)
    start_block = int(params.motion_start * rig.rate // params.block)
    results = {"ekf": _effects(run_chunks(_ekf_case, [dict(base, motion=m) for _, _, m in listed], execution,
                                          desc="motion EKF"), listed, start_block)}
    if smoother_class() is None:
        smoother_state = "not available (import magfg.estimators.smoother failed)"
    elif params.smoother_poses <= 0:
        smoother_state = "disabled (--smoother-poses 0)"
    else:
        smoother_state = "ran"
        tasks = [dict(base, motion=m, smoother_poses=min(params.smoother_poses, params.poses), lag=params.smoother_lag)
                 for _, _, m in listed]
        results["smoother"] = _effects(run_chunks(_smoother_case, tasks, execution, desc="motion smoother"), listed,
                                       start_block)
    output = StudyOutput(out_dir)
    _plot(output, results, params)
    summary = {
        "study": "motion",
        "effects": results,
        "harmless_up_to": {name: _limits(effects) for name, effects in results.items()},
        "smoother": smoother_state,
        "harmless_rule": f"at least {HARMLESS:.0%} of the reference sensors (static: converged before the motion "
                         f"starts, settled at the end) still settled",
        "reference_poses": {name: effects[0]["reference"] for name, effects in results.items()},
        "paper_harmless_up_to": PAPER,
        "rate": rig.rate,
        "params": asdict(params),
        "seconds": time.perf_counter() - start,
    }
    output.write_summary(summary)
    _write_report(output, summary, params)
    return summary


def _plot(output, results, params):
    families = [("linear", "linear drift speed (mm/s)", PAPER["linear_mm_s"]),
                ("angular", "angular drift rate (°/s)", PAPER["angular_deg_s"])]
    colours = {"ekf": "tab:blue", "smoother": "tab:orange"}
    labels = {"ekf": "EKF", "smoother": "smoother"}
    markers = ["o-", "^--", "s:"]
    fig, axes = figure(2, 3, width=13.0, height=7.5, squeeze=False)
    for name, effects in results.items():
        colour, label = colours[name], labels[name]
        static = next(e for e in effects if e["family"] == "static")
        for col, (family, _, _) in enumerate(families):
            rows = [e for e in effects if e["family"] == family]
            axes[0, col].semilogx([e["value"] for e in rows], [e["kept_fraction"] for e in rows], "o-", color=colour,
                                  label=label)
            axes[1, col].loglog([e["value"] for e in rows], [_mm(e) for e in rows], "o-", color=colour, label=label)
            axes[1, col].axhline(_mm(static), color=colour, linewidth=0.8, alpha=0.6, label=f"{label}, static")
        for (size, _), marker in zip(params.spikes, markers):
            rows = [e for e in effects if e["family"] == f"spike {size:g} mm"]
            axes[0, 2].plot([e["value"] for e in rows], [e["kept_fraction"] for e in rows], marker, color=colour,
                            label=f"{label}, {size / 10:g} cm")
            axes[1, 2].semilogy([e["value"] for e in rows], [_mm(e) for e in rows], marker, color=colour,
                                label=f"{label}, {size / 10:g} cm")
    for col, (_, xlabel, paper) in enumerate(families):
        for row in (0, 1):
            axes[row, col].axvline(paper, **PAPER_STYLE, label=f"paper: harmless up to {paper:g}")
            axes[row, col].set_xlabel(xlabel)
    for size, limit in PAPER["spikes"].items():
        for row in (0, 1):
            axes[row, 2].axvline(limit, **PAPER_STYLE)
        axes[0, 2].text(limit, 0.02, f" paper: {int(size) // 10} cm\n harmless ≤ {limit:g} s", fontsize=7)
    for col in range(3):
        axes[0, col].set_ylabel("share of reference poses still settled")
        axes[0, col].set_ylim(-0.02, 1.05)
        axes[0, col].axhline(HARMLESS, color="red", linewidth=0.8, linestyle="--", label=f"harmless ≥ {HARMLESS:.0%}")
        axes[1, col].set_ylabel("median final position error (mm)")
        for row in (0, 1):
            axes[row, col].legend(fontsize=7)
    axes[0, 2].set_xlabel("spike duration (s)")
    axes[1, 2].set_xlabel("spike duration (s)")
    axes[0, 0].set_title("(a) linear drift", fontsize=10)
    axes[0, 1].set_title("(b) angular drift", fontsize=10)
    axes[0, 2].set_title("(c) spikes", fontsize=10)
    fig.suptitle(f"{params.poses} poses (EKF; smoother: first {params.smoother_poses}), m = {params.n_epms}, "
                 f"n = {params.block}, motion from {params.motion_start:g} s, {params.iterations} iterations", fontsize=10)
    output.save_figure(fig, "motion")


def _mm(effect):
    value = effect["median_final_position_error"]
    return np.nan if value is None else 1e3 * value


def _verdict(limit, paper):
    if limit is None:
        return "none harmless", "**no**"
    return f"harmless up to {limit:g}", yes_no(limit >= paper)


def _write_report(output, summary, params):
    comparison = []
    for name, limits in summary["harmless_up_to"].items():
        ours, verdict = _verdict(limits.get("linear"), PAPER["linear_mm_s"])
        comparison.append((f"{name}: linear drift harmless (mm/s)", f"up to {PAPER['linear_mm_s']:g}", ours, verdict))
        ours, verdict = _verdict(limits.get("angular"), PAPER["angular_deg_s"])
        comparison.append((f"{name}: angular drift harmless (°/s)", f"up to {PAPER['angular_deg_s']:g}", ours, verdict))
        for size, paper in PAPER["spikes"].items():
            key = f"spike {float(size):g} mm"
            if key in limits:
                ours, verdict = _verdict(limits[key], paper)
                comparison.append((f"{name}: {int(size) // 10} cm spike harmless (s)", f"up to {paper:g}", ours, verdict))
    tables = []
    for name, effects in summary["effects"].items():
        lines = ["| motion | value | settled | kept | median final e_p (mm) | median final e_R |", "|---|---|---|---|---|---|"]
        for e in effects:
            ep = "–" if e["median_final_position_error"] is None else f"{1e3 * e['median_final_position_error']:.3f}"
            er = "–" if e["median_final_trace_error"] is None else f"{e['median_final_trace_error']:.1e}"
            lines.append(f"| {e['family']} | {e['value']:g} | {percent(e['settled_fraction'])} | "
                         f"{percent(e['kept_fraction'])} | {ep} | {er} |")
        tables.append((f"{name}: per case", "\n".join(lines)))
    sections = [
        ("Method", f"""
{params.poses} random start poses (EKF; the smoother on the first {params.smoother_poses}), m = {params.n_epms},
n = {params.block}, EPM configurations `{params.paths}`, {params.iterations} EKF iterations ({params.iterations * params.block / summary['rate']:g} s at {summary['rate']:g} Hz); every motion
begins at {params.motion_start:g} s (see below). Values: linear drift in mm/s, angular drift in °/s, spike duration in s.
"settled": within the paper's tolerance of the moving truth over the last 150 steps; "kept": settled
among the reference poses (static baseline: converged before {params.motion_start:g} s and settled at the end;
{summary['reference_poses']} of them); harmless: kept ≥ {HARMLESS:.0%}. Smoother: {summary['smoother']};
a smoother run that gives no estimate for {SMOOTHER_PATIENCE:g} s of data in a row is stopped and its remaining
blocks count as no estimate (out of tolerance)."""),
        *tables,
        ("Where we differ, and why", f"""
The paper moved the (virtual) world frame for the whole experiment; we start each motion at
{params.motion_start:g} s, after the filter has had time to converge, because convergence from T0 = I in our
simulation is chaotic: any change to the truth reshuffles which poses converge (run with
`--motion-start 0` to see it), which would swamp the effect of the motion. So our limits are
tracking limits of a converged filter.

The paper's limits come from experiments on the dual-arm rig with the arms at 30 % speed; ours from the
simulation with rig.toml's arm limits and the paper's EKF covariances (Qn allows about 3 mm and 1.8° of
random walk per 0.4 s step). The EKF only tracks motion its process noise allows, so the limits move with
Qn and with n; we do not tune either. The static baseline itself settles on only part of the poses (see
observer10k), so "kept" is measured on those."""),
    ]
    output.write_report("Motion tolerance: drift and spikes", comparison, sections)
