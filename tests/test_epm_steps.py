"""Offline EPM-step analysis: a step undone later is rejected as a whole, a lasting one is judged by
the field, and the batch does not report poses from arm reports the field contradicts."""

from dataclasses import replace

import numpy as np
import pytest

from factors.lie import so3_exp
from magfg.core.estimate import OK, OUTLIER_REJECTED
from magfg.core.evaluation import truth_at
from magfg.estimators.batch import batch_refine
from magfg.estimators.blocks import blocks_of
from magfg.estimators.epm_steps import LASTING_STEP_CHI2, LastingStep, distrusted_sides, find_epm_steps
from magfg.estimators.outliers import EPM_JUMP
from magfg.core.sample import SampleAccount
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


@pytest.fixture(scope="module")
def drifting():
    """A sensor turning 2°/s with no gyro in the recording, three EPMs: the kind of record where the
    accelerometer cannot vouch that the sensor stood still."""
    return replace(simulate(SimulationSpec(seconds=12, seed=5, n_epms=3, motion=MotionSpec("drift"))), gyro=None)


def stepped(recording, arm, span, step):
    position = recording.epm_position.copy()
    position[span, arm] += step
    return replace(recording, epm_position=position)


def test_smooth_arm_paths_have_no_steps(rig, drifting):
    steps = find_epm_steps(drifting.t, drifting.epm_position, drifting.epm_axis, rig)
    assert not steps.reverted.any() and steps.lasting == []


@pytest.mark.parametrize("start, stop", [(100, 101), (100, 160), (37, 300)])
def test_a_step_undone_later_marks_exactly_the_samples_between(rig, drifting, start, stop):
    recording = stepped(drifting, 1, slice(start, stop), [0.05, -0.04, 0.03])
    steps = find_epm_steps(recording.t, recording.epm_position, recording.epm_axis, rig)
    assert np.flatnonzero(steps.reverted).tolist() == list(range(start, stop))
    assert steps.lasting == []


def test_a_step_that_lasts_is_listed_with_its_arm_time_and_size(rig, drifting):
    recording = stepped(drifting, 2, slice(400, None), [0.0, 0.12, 0.0])
    steps = find_epm_steps(recording.t, recording.epm_position, recording.epm_axis, rig)
    assert not steps.reverted.any()
    [step] = steps.lasting
    assert (step.arm, step.t) == (2, recording.t[400])
    assert step.distance == pytest.approx(0.12, abs=0.01)


def test_an_undone_step_is_rejected_and_counted_not_reanchored(rig, drifting):
    recording = stepped(drifting, 0, slice(200, 260), [0.0, 0.0, 0.08])
    account = SampleAccount()
    blocks_of(recording, rig.block, account, rig=rig)
    assert account.dropped[EPM_JUMP] == 60


def test_a_step_of_an_arm_without_a_pose_change_in_the_field_is_not_distrusted():
    """Segments whose poses scatter as everywhere else in the record: no side is distrusted."""
    rng = np.random.default_rng(0)
    count = 12
    rotation = np.array([so3_exp(1e-3 * rng.normal(size=3)) for _ in range(count)])
    position = 1e-3 * rng.normal(size=(count, 3))
    information = np.repeat(np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e6)])[None], count, axis=0)
    first_t, last_t = np.arange(count) * 0.4, np.arange(count) * 0.4 + 0.38
    step = LastingStep(t=3.0, arm=0, distance=0.1, turn=0.0)
    reasons = distrusted_sides([step], first_t, last_t, np.arange(count), rotation, position, information, np.ones(count, bool))
    assert all(r is None for r in reasons)
    position[8:] += [0.03, 0.0, 0.0]  # the field moves the sensor 30 mm at the step: the shorter side (after) goes
    reasons = distrusted_sides([step], first_t, last_t, np.arange(count), rotation, position, information, np.ones(count, bool))
    assert [r is not None for r in reasons] == [False] * 7 + [True] * 5
    assert "EPM 1's reported pose stepped by 100 mm at t = 3.00 s" in reasons[8]
    assert LASTING_STEP_CHI2 < 100


def errors_of_ok(recording, estimates):
    ok = [e for e in estimates if e.quality == OK]
    _, truth = truth_at(recording, np.array([e.t for e in ok]))
    return np.linalg.norm(np.array([e.position for e in ok]) - truth, axis=1)


@pytest.mark.parametrize("span", [slice(200, 260), slice(450, None)], ids=["undone", "lasting to the end"])
def test_batch_reports_no_ok_pose_from_mis_registered_arm_reports(rig, drifting, span):
    recording = stepped(drifting, 0, span, [0.09, 0.0, 0.05])
    result = batch_refine(recording, rig)
    assert errors_of_ok(recording, result.estimates).max() < 1e-3  # 2.3 and 11 mm if the steps are not analysed
    assert sum(e.quality == OK for e in result.estimates) >= len(result.estimates) // 2
    if span.stop is None:  # the field contradicts the shorter side: its estimates are marked, with the reason
        after = [e for e in result.estimates if e.t > recording.t[span.start] + 0.4]
        assert after and all(e.quality == OUTLIER_REJECTED and "not trusted" in e.reason for e in after)
