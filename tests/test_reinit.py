"""Re-initialization on a budget: the anytime search (``initializer.Search``) in the smoother.

Budgets are work units (deterministic), never wall-clock time; benchmarks/bench_reinit.py
measures what a unit costs.
"""

from dataclasses import replace

import gtsam
import numpy as np

from magfg.core.evaluation import evaluate
from factors.lie import so3_exp
from magfg.estimators.blocks import BlockBuilder
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.outliers import SampleScreen
from magfg.estimators.smoother import FixedLagLocalizer
from magfg.sim.simulator import SimulationSpec, simulate

ROTATION = so3_exp(np.array([0.3, -0.2, 0.5]))
POSITION = np.array([0.01, -0.02, 0.015])  # m, world
JUMP = np.array([0.03, 0.04, 0.0])  # m: 5 cm
TURN = so3_exp(np.radians([0.0, 0.0, 120.0]))  # with the jump: the tracked pose cannot follow it
JUMP_TIME = 4.0  # s


def blocks_of(rig, recording, count):
    builder, blocks = BlockBuilder(SampleScreen(rig)), []
    for sample in recording.samples():
        builder.add(sample)
        if len(builder) == rig.block:
            blocks.append(builder.build())
        if len(blocks) == count:
            return blocks
    return blocks


def static(position, seconds=10.0, rotation=ROTATION):
    """A static recording; one seed, so every pose sees the same EPM paths and noise."""
    return simulate(SimulationSpec(seconds=seconds, seed=4, rotation=rotation, position=position))


def test_the_budgeted_search_gives_the_unbounded_answer(rig):
    """Cutting the attempt into per-block budgets changes when it finishes, not what it finds."""
    blocks = blocks_of(rig, static(POSITION), 2)
    initializer = GlobalInitializer(rig, static(POSITION, 1.0).epm_moment)
    whole = initializer.solve(blocks)
    # a quarter of a block's budget, so that the attempt is cut into several pieces whatever the calibration
    search, budget, calls = initializer.search(blocks), initializer.block_budget(rig.block / rig.rate) // 4, 0
    while (result := search.advance(budget)) is None:
        calls += 1
    assert whole.ok and result.ok and calls >= 1 and search.overruns == 0
    np.testing.assert_allclose(result.position, whole.position, atol=1e-9)
    np.testing.assert_allclose(result.rotation, whole.rotation, atol=1e-9)
    assert np.linalg.norm(result.position - POSITION) < 1e-3


def test_a_seed_near_the_pose_fixes_at_a_fraction_of_the_global_search(rig):
    recording = static(POSITION, 2.0)
    blocks = blocks_of(rig, recording, 2)
    initializer = GlobalInitializer(rig, recording.epm_moment)
    seed = gtsam.Pose3(gtsam.Rot3(ROTATION @ so3_exp(np.radians([2.0, -1.0, 1.0]))), POSITION + 3e-3)
    seeded, unseeded = initializer.search(blocks, seed=seed), initializer.search(blocks)
    assert seeded.advance(np.inf).ok and unseeded.advance(np.inf).ok
    assert np.linalg.norm(seeded.result.position - POSITION) < 1e-3
    assert seeded.units < unseeded.units / 10


def test_reinitialization_after_a_5cm_jump_stays_within_budget_and_recovers(rig):
    before, after = static(POSITION), static(POSITION + JUMP, rotation=TURN @ ROTATION)
    assert np.isclose(np.linalg.norm(JUMP), 0.05)
    samples = [s for s in before.samples() if s.t < JUMP_TIME] + [s for s in after.samples() if s.t >= JUMP_TIME]
    smoother = FixedLagLocalizer(rig, before.epm_moment)
    estimates = [e for s in samples if (e := smoother.push(s)) is not None]
    assert smoother.fixes == 2  # the first fix and the re-initialization
    assert 0 < smoother.search_max_units <= smoother.search_budget
    # Back on track within 3 s of the jump, at the new pose.
    recovered = [e for e in estimates if e.t > JUMP_TIME and np.linalg.norm(e.position - POSITION - JUMP) < 1e-3]
    assert recovered and recovered[0].t < JUMP_TIME + 3.0
    final = evaluate(after, [estimates[-1]])
    assert final.position_error[-1] < 1e-3 and final.angle_error_deg[-1] < 0.5


def test_garbage_never_costs_more_than_the_budget_per_block(rig):
    """Field readings no pose explains (shuffled in time): no fix ever, and every block's search
    within its budget."""
    recording = simulate(SimulationSpec(seconds=6, seed=12))
    shuffled = replace(recording, mag=np.random.default_rng(0).permutation(recording.mag))
    smoother = FixedLagLocalizer(rig, recording.epm_moment)
    estimates = [e for s in shuffled.samples() if (e := smoother.push(s)) is not None]
    assert estimates == [] and smoother.fixes == 0
    assert smoother.search_blocks == recording.n_samples // rig.block
    assert 0 < smoother.search_max_units <= smoother.search_budget
    assert smoother.last_init is not None and not smoother.last_init.ok
