"""The outlier screen: clean simulated data pass untouched, each kind of outlier is rejected
under its own reason, one bad sample does not poison the next, a genuine step re-anchors."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magfg.estimators import outliers
from magfg.estimators.outliers import SampleScreen
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def verdicts(rig, recording):
    screen = SampleScreen(rig)
    return [screen.check(s) for s in recording.samples()]


@pytest.fixture(scope="module")
def clean():
    return simulate(SimulationSpec(seconds=4, seed=21))


@pytest.mark.parametrize("spec", [
    SimulationSpec(seconds=10, seed=1, errors="realistic"),
    SimulationSpec(seconds=10, seed=2, motion=MotionSpec("spike", spike_size=0.10, spike_duration=2.0)),
    SimulationSpec(seconds=10, seed=3, n_epms=3, motion=MotionSpec("drift")),
])
def test_clean_recordings_pass_the_screen(rig, spec):
    recording = simulate(spec)
    for i, verdict in enumerate(verdicts(rig, recording)):
        assert verdict.field == ("magnetometer saturated" if recording.mag_saturated[i] else None)
        assert verdict.accel == ("accelerometer saturated (field used, gravity not)"
                                 if recording.accel_saturated[i] else None)


def mutated(recording, name, index, value):
    array = getattr(recording, name).copy()
    array[index] = value
    return replace(recording, **{name: array})


CASES = {
    "arm dropout": ("epm_position", 0.0, outliers.EPM_IN_WORKSPACE, "field"),
    "0.9 T reading": ("mag", [0.9, 0.0, 0.0], outliers.FIELD_BEYOND_RANGE, "field"),
    "in-range field spike": ("mag", [0.0, 0.03, -0.02], outliers.FIELD_JUMP, "field"),
    "NaN field": ("mag", np.nan, outliers.NON_FINITE, "field"),
    "non-unit EPM axis": ("epm_axis", 0.5, outliers.EPM_AXIS_NOT_UNIT, "field"),
    "zero accelerometer": ("accel", 0.0, outliers.ACCEL_NOT_GRAVITY, "accel"),
    "infinite accelerometer": ("accel", np.inf, outliers.NON_FINITE, "accel"),
}


@pytest.mark.parametrize("case", CASES)
def test_each_outlier_is_rejected_alone_under_its_reason(rig, clean, case):
    name, value, reason, part = CASES[case]
    index = 57
    result = verdicts(rig, mutated(clean, name, index, value))
    rejected = [i for i, v in enumerate(result) if getattr(v, part) is not None]
    assert rejected == [index]
    assert getattr(result[index], part) == reason
    other = "accel" if part == "field" else "field"
    assert all(getattr(v, other) is None for v in result)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(index=st.integers(1, 150), epm=st.integers(0, 1), jump=st.floats(0.03, 0.5))
def test_a_one_sample_epm_jump_is_rejected_and_its_neighbours_are_not(rig, clean, index, epm, jump):
    position = clean.epm_position.copy()
    position[index, epm] *= 1.0 + jump / np.linalg.norm(position[index, epm])  # outwards: never into the workspace
    result = verdicts(rig, replace(clean, epm_position=position))
    assert [i for i, v in enumerate(result) if v.field is not None] == [index]
    assert result[index].field == outliers.EPM_JUMP


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=st.integers(1, 150), step=st.floats(0.15, 0.5))
def test_a_lasting_step_is_accepted_after_the_reanchor_run(rig, clean, start, step):
    """A re-registered arm (every later pose offset): rejected for REANCHOR_SAMPLES samples, then used.

    (The step exceeds what even 5 × the arm's speed covers in those samples, 0.1 m.)"""
    position = clean.epm_position.copy()
    position[start:, 0] *= 1.0 + step / np.linalg.norm(position[start, 0])
    result = verdicts(rig, replace(clean, epm_position=position))
    rejected = [i for i, v in enumerate(result) if v.field is not None]
    assert rejected == list(range(start, start + outliers.REANCHOR_SAMPLES))


def test_a_twenty_sample_dropout_does_not_poison_the_samples_after_it(rig, clean):
    position = clean.epm_position.copy()
    position[40:60] = 0.0
    result = verdicts(rig, replace(clean, epm_position=position))
    assert [i for i, v in enumerate(result) if v.field is not None] == list(range(40, 60))
