"""Active sensing (issue 12): the targets, measured by ``magfg study active``, and the planner's speed.

Prints the planner's time for one block over thousands of candidates, then runs the study (random vs
planned vs planned with the actuation constraint; m = 1, 2, 3; the paper's EKF and the smoother) at the
sizes given and prints every target with its figure. Writes figures and report to benchmarks/out/active.
Run: python benchmarks/bench_active.py [--poses N] [--smoother-poses N] [--candidates C] [--jobs J]
"""

import argparse
import os
import time
from pathlib import Path

import numpy as np

from magfg.core.rig import load_rig
from magfg.planning import ArmState, BlockPlanner, PlannerSettings
from magfg.planning.planner import prior_hypotheses
from magfg.studies import active
from magfg.studies.parallel import Execution


def planner_speed(rig, candidates, repeats=3):
    """Median s of one plan for one problem (m = 2, the posterior mean as the one hypothesis)."""
    rng = np.random.default_rng(0)
    planner = BlockPlanner(rig, 2, settings=PlannerSettings(candidates=candidates))
    state = ArmState.at_rest(planner.limits, planner.limits.centres, np.tile([0.0, 0.0, 1.0], (2, 1)))
    hypotheses = prior_hypotheses(rig, 1, rng)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        planner.plan(state, *hypotheses, rng)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _fmt(value, fmt):
    return "–" if value is None else fmt.format(value)


def main():
    defaults = active.Params()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=defaults.poses, help="EKF poses per (m, path)")
    parser.add_argument("--smoother-poses", type=int, default=defaults.smoother_poses)
    parser.add_argument("--candidates", type=int, default=defaults.candidates, help="planner candidates per block")
    parser.add_argument("--chunk", type=int, default=defaults.chunk)
    parser.add_argument("--jobs", type=int, default=-1, help="joblib n_jobs (default: one worker per core)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "out" / "active")
    args = parser.parse_args()
    rig = load_rig()
    for candidates in (1024, 4096):
        print(f"planner, one block, {candidates} candidates (m = 2, horizon 2 blocks): {planner_speed(rig, candidates):.3f} s")
    params = active.Params(poses=args.poses, smoother_poses=args.smoother_poses, candidates=args.candidates,
                           chunk=args.chunk)
    s = active.run(params, args.out, Execution(jobs=args.jobs, cache_dir=args.out / "cache"))
    t, met = s["targets"], s["targets"]["met"]
    print(f"active study: {params.poses} EKF poses and {params.smoother_poses} smoother poses per (m, path), "
          f"{params.candidates} candidates, {os.cpu_count()} cores, {s['seconds']:.0f} s")
    for m in params.m_values:
        for path in active.PATHS:
            for estimator, r in s[f"m={m}"][path].items():
                print(f"  m = {m} {path:17s} {estimator:8s} converged {_fmt(r['converged_fraction'], '{:.1%}'):>6s}  "
                      f"median n·k {_fmt(r['median_configurations'], '{:.0f}'):>5s}  "
                      f"final e_p {_fmt(None if r['median_final_position_error'] is None else 1e3 * r['median_final_position_error'], '{:.3f}')} mm  "
                      f"window logdet {r['mean_window_logdet']:.1f}  run logdet {r['mean_run_logdet']:.1f}  N_c {_fmt(r['median_window_condition'], '{:.0f}')}"
                      + (f"  first fix ≤ 0.4 s {r['first_fix_fraction']:.0%}" if "first_fix_fraction" in r else "")
                      + (f"  constraint held {r['constraint_fraction']:.0%}" if "constraint_fraction" in r else ""))
    print("targets:")
    print(f"  EKF m = 2 planned converged ≥ 99 %: {_fmt(t['ekf_planned_m2_converged_fraction'], '{:.1%}')} "
          f"({'met' if met['ekf_converged'] else 'missed'})")
    print(f"  median configurations random / planned ≥ 5: {_fmt(t['ekf_m2_speedup'], '{:.2f}')} "
          f"({'met' if met['speedup'] else 'missed'})")
    print(f"  smoother first fix from 0.4 s ≥ 99 %: {_fmt(t['smoother_planned_m2_first_fix_fraction'], '{:.1%}')} "
          f"({'met' if met['smoother_first_fix'] else 'missed'})")
    print(f"  m = 1 planned error / m = 2 random error ≤ 1: EKF {_fmt(t['ekf_m1_planned_error_over_m2_random'], '{:.2f}')}, "
          f"smoother {_fmt(t['smoother_m1_planned_error_over_m2_random'], '{:.2f}')} "
          f"({'met' if met['m1_planned_reaches_m2_random'] else 'missed'})")
    print(f"  actuated gain retained ≥ 50 %: {_fmt(t['gain_retained'], '{:.0%}')} "
          f"(per block over the run: planned {_fmt(t['m2_information_gain_nats'], '{:.2f}')} nats, actuated "
          f"{_fmt(t['m2_actuated_information_gain_nats'], '{:.2f}')} nats over random; "
          f"{'met' if met['gain_retained'] else 'missed'}); first block alone: planned "
          f"{_fmt(t['m2_information_gain_nats_first_block'], '{:.2f}')}, actuated "
          f"{_fmt(t['m2_actuated_information_gain_nats_first_block'], '{:.2f}')} nats")
    print(f"  figures and report: {args.out}")


if __name__ == "__main__":
    main()
