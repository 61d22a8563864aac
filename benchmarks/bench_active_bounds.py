"""What bounds the paper's EKF from T0 = I on planned paths (issue 12's ≥ 99 % target), m = 2.

The same random static poses (noise only) through the paper's EKF from T0 = I for 200 blocks of
n = 20, on five kinds of EPM path:
- ``random``: the simulator's smooth random path under rig.toml's arm limits;
- ``planned``: ``magfg.planning.BlockPlanner`` in the loop at the EKF's own posterior (the product);
- ``planned at the truth``: the same planner given the true pose (with the EKF's information), an
  oracle no real planner has: the most informative blocks the arm limits allow for each sensor;
- ``random, arms 10× faster``: the smooth random path with 10× the speed and acceleration limits;
- ``independent``: every configuration drawn anew (no arm limits), the model of the paper's 100 %.
Prints, per path kind, the converged fraction (the paper's criterion), the share of filters that
diverged (estimate beyond 2 m of the workspace centre, frozen) and the median configurations to
convergence n·k, and draws them (benchmarks/out/active_bounds.png). The figures say whether
information, or the filter's first updates from T0 = I, limit the convergence.
Run: python benchmarks/bench_active_bounds.py [--poses N] [--candidates C] [--jobs J] [--out DIR]
"""

import argparse
import dataclasses
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from joblib import Parallel, delayed  # noqa: E402

from magfg.core.metrics import convergence_step, within_tolerance  # noqa: E402
from magfg.core.rig import load_rig  # noqa: E402
from magfg.planning import BlockPlanner, PlannerSettings  # noqa: E402
from magfg.sim.closed_loop import EkfLoop, FixedPath, closed_loop  # noqa: E402
from magfg.sim.epm_paths import random_epm_paths  # noqa: E402
from magfg.studies.batched_sim import make_scenario  # noqa: E402
from magfg.studies.configurations import independent_configurations  # noqa: E402

KINDS = ("random", "planned", "planned at the truth", "random, arms 10× faster", "independent")
N_EPMS, BLOCK, BLOCKS = 2, 20, 200


class TruthPlanningEkf(EkfLoop):
    """The paper's EKF whose planner is handed the true poses (rotation (P, 3, 3), position (P, 3) m)."""

    def __init__(self, rig, truth, epm_moment):
        super().__init__(rig, len(truth[0]), epm_moment)
        self.truth = truth

    def hypotheses(self, rng):
        _, _, information = super().hypotheses(rng)
        return self.truth[0][:, None], self.truth[1][:, None], information


def faster_arms(rig, factor):
    """``rig`` with its EPM arms' speed and acceleration limits (linear and angular) × ``factor``."""
    m = rig.epm.motion
    motion = dataclasses.replace(m, max_speed=factor * m.max_speed, max_acceleration=factor * m.max_acceleration,
                                 max_angular_speed=factor * m.max_angular_speed,
                                 max_angular_acceleration=factor * m.max_angular_acceleration)
    return dataclasses.replace(rig, epm=dataclasses.replace(rig.epm, motion=motion))


def run_kind(kind, poses, candidates, seed):
    """(converged fraction, diverged fraction, median n·k or None, seconds) of one path kind."""
    start = time.perf_counter()
    rig = load_rig()
    scenario = make_scenario(rig, N_EPMS, BLOCK, BLOCKS, poses, seed=[seed, N_EPMS])
    truth = (scenario.rotation, scenario.position)
    planner = BlockPlanner(rig, N_EPMS, BLOCK, PlannerSettings(candidates=candidates, horizon=1, stride=5))
    path_rng = np.random.default_rng([seed, 1])
    epm_position, epm_axis = scenario.epm_position, scenario.epm_axis
    if kind == "random, arms 10× faster":
        epm_position, epm_axis = random_epm_paths(faster_arms(rig, 10.0), N_EPMS, BLOCKS * BLOCK, rig.rate, path_rng)
    elif kind == "independent":
        epm_position, epm_axis = independent_configurations(rig, N_EPMS, BLOCKS * BLOCK, path_rng)
    source = planner if kind.startswith("planned") else FixedPath(planner, epm_position, epm_axis)
    estimator = (TruthPlanningEkf(rig, truth, scenario.epm_moment) if kind == "planned at the truth"
                 else EkfLoop(rig, poses, scenario.epm_moment))
    run = closed_loop(rig, estimator, source, truth, epm_position[:2], epm_axis[:2], BLOCKS, scenario.errors,
                      np.random.default_rng([seed, 2]))
    ok = within_tolerance(scenario.position[:, None], run.position, scenario.rotation[:, None], run.rotation)
    steps = convergence_step(ok)
    converged = steps > 0
    median = float(np.median(BLOCK * steps[converged])) if converged.any() else None
    return float(converged.mean()), float(estimator.ekf.diverged.mean()), median, time.perf_counter() - start


def plot(results, poses, path):
    """Converged and diverged fractions per path kind, as bars."""
    fig, ax = plt.subplots(figsize=(8.0, 3.8))
    x = np.arange(len(KINDS))
    ax.bar(x - 0.2, [r[0] for r in results], 0.4, color="tab:green", label="converged (paper's criterion)")
    ax.bar(x + 0.2, [r[1] for r in results], 0.4, color="tab:red", label="diverged (frozen)")
    ax.axhline(0.99, color="black", linestyle="--", linewidth=1, label="issue 12's target 99 %")
    ax.set_xticks(x, [kind.replace(", ", ",\n").replace(" at the", "\nat the") for kind in KINDS], fontsize=8)
    ax.set_ylim(0, 1.2)
    ax.set_ylabel("fraction of poses")
    ax.set_title(f"paper's EKF from T0 = I, m = {N_EPMS}, {poses} poses, {BLOCKS} blocks of n = {BLOCK}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=200, help="poses per path kind (default 200)")
    parser.add_argument("--candidates", type=int, default=128, help="planner candidates per block (default 128)")
    parser.add_argument("--jobs", type=int, default=-1, help="joblib n_jobs (default: one worker per core)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "out")
    args = parser.parse_args()
    print(f"{len(KINDS)} path kinds, {args.poses} poses each (the planned ones take minutes):", flush=True)
    results = Parallel(n_jobs=args.jobs, verbose=10)(delayed(run_kind)(kind, args.poses, args.candidates, args.seed)
                                                     for kind in KINDS)
    print(f"paper's EKF from T0 = I, m = {N_EPMS}, {args.poses} poses, {BLOCKS} blocks of n = {BLOCK}, noise only, "
          f"planner {args.candidates} candidates:")
    print("| EPM path | converged | diverged | median n·k | s |")
    print("|---|---:|---:|---:|---:|")
    for kind, (converged, diverged, median, seconds) in zip(KINDS, results):
        print(f"| {kind} | {converged:.1%} | {diverged:.1%} | {'–' if median is None else f'{median:.0f}'} "
              f"| {seconds:.0f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    plot(results, args.poses, args.out / "active_bounds.png")
    print(f"figure: {args.out / 'active_bounds.png'}")


if __name__ == "__main__":
    main()
