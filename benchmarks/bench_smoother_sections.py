"""Where the fixed-lag smoother's block update spends its time (the per-sample p99 target of 2 ms).

Runs the smoother (rig defaults: IMU motion model, cylinder field, rig-error key) over
simulated 60 s recordings (m = 2, static sensor with gyro, realistic errors) and times, in wall
clock, every push that completes a tracking block of a graph past its young phase, and the
pieces of that push: iSAM2's update, the marginal covariance, the block's χ² at the new
estimate, the factor's pieces (rest test, in-block offsets, their gyro-bias sensitivity, the
rig-error rows, the moving block factor), the block's packing and the quality check. Prints
each piece's median and 80th percentile per block (the per-sample p99 is about the block
update's 80th percentile: one sample in 20 ends a block) and what no piece accounts for.
The pieces are timed by wrapping the smoother's own functions, so they add a few µs each.
Run: python benchmarks/bench_smoother_sections.py [--recordings 3]
"""

import argparse
import collections
import time

import numpy as np

import magfg.estimators.blocks as blocks
import magfg.estimators.smoother as smoother
from magfg.core.rig import load_rig
from magfg.sim.simulator import SimulationSpec, simulate

# (owner, attribute, label): what is timed. Methods of FixedLagLocalizer and functions the
# smoother module calls by name.
PIECES = [
    (smoother.FixedLagLocalizer, "_add_block", "factors and keys of the block (all below in it)"),
    (smoother.FixedLagLocalizer, "_rest_verdict", "  rest test"),
    (smoother, "in_block_offsets", "  in-block offsets"),
    (smoother, "gyro_bias_sensitivity", "  their gyro-bias sensitivity"),
    (smoother.FixedLagLocalizer, "_rig_errors", "  rig-error rows"),
    (smoother, "moving_block_factor", "  moving block factor"),
    (smoother.FixedLagLocalizer, "_own_chi2", "block's χ² at the estimate"),
    (smoother, "assess_estimate", "quality check"),
    (smoother, "_information", "information of the covariance"),
    (blocks.BlockBuilder, "build", "block packing"),
]
SMOOTHER_CALLS = [("update", "iSAM2 update"), ("marginalCovariance", "marginal covariance"),
                  ("calculateEstimatePose3", "estimates"), ("calculateEstimateVector", "estimates"),
                  ("calculateEstimateConstantBias", "estimates")]


def timed(function, label, spent):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            spent[label] += time.perf_counter() - start
    return wrapper


class TimedSmoother:
    """The GTSAM smoother with its calls in SMOOTHER_CALLS timed."""

    def __init__(self, inner, spent):
        self._inner = inner
        for name, label in SMOOTHER_CALLS:
            setattr(self, name, timed(getattr(inner, name), label, spent))

    def __getattr__(self, name):
        return getattr(self._inner, name)


def instrument(spent):
    for owner, name, label in PIECES:
        setattr(owner, name, timed(getattr(owner, name), label, spent))
    reset = smoother.FixedLagLocalizer._reset_graph

    def timed_reset(self):
        reset(self)
        self._smoother = TimedSmoother(self._smoother, spent)
    smoother.FixedLagLocalizer._reset_graph = timed_reset


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=3, help="60-s recordings (default 3)")
    args = parser.parse_args()
    rig = load_rig()
    spent = collections.defaultdict(float)
    instrument(spent)
    per_block, totals = collections.defaultdict(list), []
    for seed in range(args.recordings):
        recording = simulate(SimulationSpec(n_epms=2, seconds=60.0, seed=1000 + seed))
        localizer = smoother.FixedLagLocalizer(rig, recording.epm_moment)
        for sample in recording.samples():
            spent.clear()
            start = time.perf_counter()
            estimate = localizer.push(sample)
            elapsed = time.perf_counter() - start
            past_young = localizer._keys_in_graph > localizer.settings.young_blocks
            if estimate is not None and localizer.status == "tracking" and past_young:
                totals.append(elapsed)
                for label, seconds in spent.items():
                    per_block[label].append(seconds)
    totals = 1e3 * np.array(totals)
    print(f"{len(totals)} tracking blocks past the young phase ({args.recordings} recordings of 60 s, one core):")
    print(f"  {'the whole push that ends a block':<48} median {np.median(totals):6.3f} ms   p80 {np.percentile(totals, 80):6.3f} ms")
    top_level = 0.0
    for label in dict.fromkeys([label for _, _, label in PIECES] + [label for _, label in SMOOTHER_CALLS]):
        values = 1e3 * np.array(per_block.get(label, [0.0]))
        print(f"  {label:<48} median {np.median(values):6.3f} ms   p80 {np.percentile(values, 80):6.3f} ms")
        if not label.startswith(" "):
            top_level += np.median(values)
    print(f"  {'not in any piece above (python glue)':<48} median {np.median(totals) - top_level:6.3f} ms (of the medians)")


if __name__ == "__main__":
    main()
