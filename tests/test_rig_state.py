"""The rig's fixed errors as a key of the smoother's graph (magfg.estimators.rig_state)."""

import dataclasses

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.calibration.rig_session import calibrate_rig
from magfg.estimators.blocks import blocks_of
from magfg.estimators.motion import in_block_offsets, moving_block_factor
from magfg.estimators.online import Calibrated
from magfg.estimators.rig_state import RigErrorKey, field_error_names, field_error_sigmas
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def test_the_key_holds_the_errors_the_budget_allows(rig):
    realistic = rig.error_budget("realistic")
    key = RigErrorKey.for_budget(realistic, 2, 7)
    assert len(field_error_names(2)) == len(field_error_sigmas(realistic, 2)) == 6 * 2 + 9
    assert key.names == field_error_names(2)  # every realistic error is nonzero
    no_offset = RigErrorKey.for_budget(dataclasses.replace(realistic, hall_offset=0.0), 2, 7)
    assert "hall_x.offset" not in no_offset.names and len(no_offset.names) == 6 * 2 + 6
    assert RigErrorKey.for_budget(rig.error_budget("none"), 2, 7) is None
    assert RigErrorKey.for_budget(None, 2, 7) is None


def test_a_moving_factor_with_rig_errors_is_linear_in_them_with_the_rows_as_jacobian(rig):
    recording = simulate(SimulationSpec(seconds=2.0, seed=3, motion=MotionSpec("move", speed=0.01, turn=np.radians(20)),
                                        errors="realistic", field_model="cylinder"))
    block = blocks_of(recording, rig.block, rig=rig)[2]
    k = int(np.searchsorted(recording.t, block.t))
    pose = gtsam.Pose3(gtsam.Rot3.Quaternion(*recording.truth_orientation[k]), recording.truth_position[k])
    key = RigErrorKey.for_budget(rig.error_budget("realistic"), 2, 0)
    rows = key.rows(pose, block, recording.epm_moment)
    assert rows.shape == (3 * block.n_configurations, len(key.names))
    offsets = in_block_offsets(block, rig.gravity_world)
    unit = gtsam.noiseModel.Unit.Create(3 * block.n_configurations)
    plain = moving_block_factor(1, 2, block, offsets, recording.epm_moment, unit, rig.field_model)
    with_errors = moving_block_factor(1, 2, block, offsets, recording.epm_moment, unit, rig.field_model,
                                      (key.key, rows))
    theta = key.sigmas * np.random.default_rng(0).normal(size=len(key.sigmas))
    values = gtsam.Values()
    values.insert(1, pose)
    values.insert(2, np.zeros(3))
    values.insert(key.key, theta)
    expected = plain.unwhitenedError(values) + rows @ theta
    assert np.allclose(with_errors.unwhitenedError(values), expected, rtol=0, atol=1e-15)
    jacobians = with_errors.linearize(values).jacobian()[0]
    assert np.array_equal(jacobians[:, 9:], rows)
    assert np.allclose(jacobians[:, :9], plain.linearize(values).jacobian()[0], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="rig-error rows"):
        moving_block_factor(1, 2, block, offsets, recording.epm_moment, unit, rig.field_model, (key.key, rows[:-1]))


def test_a_moving_sensor_teaches_the_smoother_its_hall_misalignment_and_the_key_outlives_the_lag(rig):
    """20 s at 10 mm/s and 20 °/s, exact cylinders, the realistic error budget, which the smoother's
    prior assumes too. Turning, the sensor shows the Hall axes' misalignment (a rotation of the
    readings that its own orientation, held by the gyro and the accelerometer, does not make):
    the graph's estimate of it lands within 3 σ of the truth, σ well below the prior's."""
    motion = MotionSpec("move", speed=0.01, turn=np.radians(20))
    recording = simulate(SimulationSpec(seconds=20.0, seed=4, motion=motion, errors="realistic", field_model="cylinder"))
    smoother = FixedLagLocalizer(rig, recording.epm_moment, settings=SmootherSettings(motion_model="imu"))
    estimates = [e for s in recording.samples() if (e := smoother.push(s)) is not None]
    assert estimates[-1].quality == "ok" and smoother.fixes == 1
    state = smoother.rig_error_state()
    assert state is not None  # 20 s after the first block: ten times the lag, never marginalized
    # the simulator's Hall matrix is diag(1 + gain) · Exp(misalignment): its rows' norms are the gains
    hall = recording.truth_rig_hall_matrix
    gain = np.sqrt(np.einsum("ij,ij->i", hall, hall))
    misalignment = Rotation.from_matrix(hall / gain[:, None]).as_rotvec()
    prior = rig.error_budget("realistic").hall_misalignment
    for axis, truth in zip("xyz", misalignment):
        value, sigma = state[f"hall_{axis}.misalignment"]
        assert sigma < 0.6 * prior
        assert abs(value - truth) < 3 * sigma


def test_a_calibrated_rig_keeps_its_residual_as_noise_and_gets_no_key(rig):
    """A rig calibrated from an 8-pose tracked session (as benchmarks/bench_rig_fidelity.py's rig 1):
    no rig-error key, the calibration's residual stays noise, and the smoother ends on the truth. On
    that benchmark's own run of this rig, a key scaled to the small residual made GTSAM's elimination
    indeterminate (IndeterminateLinearSystemException)."""
    session = simulate(SimulationSpec(seconds=30.0, seed=100_001, errors="realistic", rig_seed=1,
                                      motion=MotionSpec("poses", poses=8)), rig)
    fitted = calibrate_rig([session], rig)
    calibrated = rig.with_calibration(fitted.calibration, fitted.field_relative_error)
    recording = simulate(SimulationSpec(seconds=70.0, seed=1, errors="realistic", rig_seed=1), rig)
    smoother = Calibrated(FixedLagLocalizer(calibrated, recording.epm_moment), calibrated.calibration)
    estimates = [e for s in recording.samples() if (e := smoother.push(s)) is not None]
    assert smoother.rig_error_state() is None
    last_ok = [e for e in estimates if e.quality == "ok"][-1]
    assert np.linalg.norm(last_ok.position - recording.truth_position[-1]) < 0.5e-3
