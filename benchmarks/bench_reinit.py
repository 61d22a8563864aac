"""Re-initialization on a budget: what a work unit costs, and the smoother's real-time factor.

The smoother's search (``initializer.Search``) spends at most ``InitializerSettings.budget_fraction``
of each block's duration, counted in work units at ``unit_seconds`` each. This measures, on one
core (process CPU time), for three cases (m = 2, exact cylinder, noise only):

- first fix: a static recording from the start;
- jump: static, then at 4 s a 5 cm jump with a 120° turn (the track is lost and re-found);
- garbage: field readings shuffled in time, which no pose explains (the search never succeeds);

the seconds per work unit (search CPU time / units, against ``unit_seconds``), the costliest
block's compute over the block's duration, the real-time factor (compute / data time) and the
search's work units on its costliest block against the budget.

First, the calibration of ``initializer.PIECE_UNITS``: each piece of attempts on windows of 1, 4
and 10 blocks (with and without a seed) run one at a time, µs of CPU per work unit by piece kind
(the largest over the windows should stay below ``unit_seconds``).

Run: python benchmarks/bench_reinit.py [--seconds 12]
"""

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # one core

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import gtsam  # noqa: E402
import numpy as np  # noqa: E402

from factors.lie import so3_exp  # noqa: E402
from magfg.core.rig import load_rig  # noqa: E402
from magfg.estimators.blocks import BlockBuilder  # noqa: E402
from magfg.estimators.initializer import GlobalInitializer  # noqa: E402
from magfg.estimators.outliers import SampleScreen  # noqa: E402
from magfg.estimators.smoother import FixedLagLocalizer  # noqa: E402
from magfg.sim.simulator import SimulationSpec, simulate  # noqa: E402

ROTATION = so3_exp(np.array([0.3, -0.2, 0.5]))
POSITION = np.array([0.01, -0.02, 0.015])  # m, world
JUMP, TURN, JUMP_TIME = np.array([0.03, 0.04, 0.0]), so3_exp(np.radians([0.0, 0.0, 120.0])), 4.0


def cases(seconds):
    def static(position, rotation=ROTATION):
        return simulate(SimulationSpec(seconds=seconds, seed=4, rotation=rotation, position=position))

    before, after = static(POSITION), static(POSITION + JUMP, TURN @ ROTATION)
    garbage = replace(before, mag=np.random.default_rng(0).permutation(before.mag))
    yield "first fix", before.epm_moment, list(before.samples())
    yield "5 cm jump + 120°", before.epm_moment, ([s for s in before.samples() if s.t < JUMP_TIME]
                                                  + [s for s in after.samples() if s.t >= JUMP_TIME])
    yield "garbage", before.epm_moment, list(garbage.samples())


def piece_costs(rig, recording, windows=(1, 4, 10)):
    """{kind: largest µs per work unit over the windows}, one piece at a time."""
    builder, blocks = BlockBuilder(SampleScreen(rig)), []
    for sample in recording.samples():
        builder.add(sample)
        if len(builder) == rig.block:
            blocks.append(builder.build())
    initializer = GlobalInitializer(rig, recording.epm_moment)
    seed = gtsam.Pose3(gtsam.Rot3(ROTATION), POSITION + 0.02)
    worst = {}
    for count in windows:
        for start in (None, seed):
            search, seconds, units = initializer.search(blocks[:count], seed=start), {}, {}
            while search.result is None:
                before, clock = search.units, time.process_time()
                search.advance(0)  # exactly one piece
                kind = search.last_piece
                seconds[kind] = seconds.get(kind, 0.0) + time.process_time() - clock
                units[kind] = units.get(kind, 0.0) + search.units - before
            for kind in seconds:
                worst[kind] = max(worst.get(kind, 0.0), 1e6 * seconds[kind] / units[kind])
    return worst


def measure(rig, epm_moment, samples):
    smoother = FixedLagLocalizer(rig, epm_moment)
    block_seconds = smoother.block / rig.rate
    search_seconds, worst_block, total, current = 0.0, 0.0, 0.0, 0.0
    for i, sample in enumerate(samples, 1):
        searching = smoother.status != "tracking"
        start = time.process_time()
        smoother.push(sample)
        spent = time.process_time() - start
        current += spent
        total += spent
        if searching:
            search_seconds += spent
        if i % smoother.block == 0:
            worst_block, current = max(worst_block, current), 0.0
    data_seconds = len(samples) / rig.rate
    return dict(unit=search_seconds / max(smoother.search_units, 1), worst=worst_block / block_seconds,
                rtf=total / data_seconds, max_units=smoother.search_max_units, budget=smoother.search_budget,
                fixes=smoother.fixes, blocks=smoother.search_blocks, unit_setting=smoother.initializer.settings.unit_seconds)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=12.0, help="data per case in s (default 12)")
    args = parser.parse_args()
    rig = load_rig()
    costs = piece_costs(rig, simulate(SimulationSpec(seconds=6, seed=4, rotation=ROTATION, position=POSITION)))
    print("µs per work unit by piece kind (largest over windows of 1, 4, 10 blocks): "
          + ", ".join(f"{kind} {cost:.2f}" for kind, cost in costs.items()))
    print("| case | s per unit (setting) | costliest block / block duration | RTF | search units: costliest block / budget "
          "| search blocks | fixes |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, moments, samples in cases(args.seconds):
        r = measure(rig, moments, samples)
        print(f"| {name} | {1e6 * r['unit']:.2f} µs ({1e6 * r['unit_setting']:.2f}) | {r['worst']:.2f} | {r['rtf']:.2f} "
              f"| {r['max_units']:.0f} / {r['budget']} | {r['blocks']} | {r['fixes']} |", flush=True)


if __name__ == "__main__":
    main()
