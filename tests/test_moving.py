"""The smoother's motion models (magfg.estimators.motion) against simulated ground truth.

Exact-cylinder recordings with the realistic error budget. The moving runs start from the true
pose (a stand-in initializer): what is tested is tracking, not the static-assuming global search.
"""

import gtsam
import numpy as np
import pytest

from magfg.estimators.batch import batch_refine
from magfg.estimators.blocks import blocks_of
from magfg.estimators.initializer import GlobalInitializer, InitResult
from magfg.estimators.blocks import merge_blocks
from magfg.estimators.motion import (RestClock, accel_bias_sensitivity, gyro_bias_sensitivity, in_block_offsets,
                                     moving_block_factor, resolve_motion_model, sample_poses)
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def rotation_at(recording, i):
    return gtsam.Rot3.Quaternion(*recording.truth_orientation[i]).matrix()


class TrueStart:
    """Initializer stand-in (``GlobalInitializer``'s interface): the true pose at the newest
    block's last sample, found at once for no work."""

    def __init__(self, recording):
        self.recording = recording

    def block_budget(self, seconds):
        return 0

    def search(self, blocks, seed=None, moving=False, bias=None):
        return Found(self.solve(blocks, moving))

    def solve(self, blocks, moving=False):
        i = int(np.searchsorted(self.recording.t, blocks[-1].t))
        t, p = self.recording.t, self.recording.truth_position
        velocity = (p[i] - p[i - 1]) / (t[i] - t[i - 1]) if moving else None  # a moving fix: with its velocity
        return InitResult(True, "fix", rotation_at(self.recording, i), p[i], velocity=velocity)


class Found:
    """A decided ``Search``: ``advance`` returns its result whatever the budget."""

    units = 0.0

    def __init__(self, result):
        self.result = result

    def advance(self, budget):
        return self.result


def moving_recording(seed, speed, turn_deg, seconds=8.0, stop=0.0):
    motion = MotionSpec("move", speed=speed, turn=np.radians(turn_deg), stop=stop)
    return simulate(SimulationSpec(seconds=seconds, seed=seed, motion=motion, errors="realistic", field_model="cylinder"))


def track(rig, recording, true_start=True, **settings):
    """(position errors m, rest verdicts) of the smoother's estimates over the recording."""
    smoother = FixedLagLocalizer(rig, recording.epm_moment, settings=SmootherSettings(**settings),
                                 initializer=TrueStart(recording) if true_start else None)
    errors, rest = [], []
    for sample in recording.samples():
        estimate = smoother.push(sample)
        if estimate is not None:
            i = int(np.searchsorted(recording.t, estimate.t))
            errors.append(np.linalg.norm(estimate.position - recording.truth_position[i]))
            rest.append(smoother.at_rest)
    return np.array(errors), rest, smoother


def test_motion_model_names_resolve_and_refuse():
    assert resolve_motion_model("auto", True, 20) == "imu"
    assert resolve_motion_model("auto", False, 20) == "constant_velocity"
    assert resolve_motion_model("auto", True, 1) == "constant_velocity"  # nothing to integrate within a block
    with pytest.raises(ValueError, match="gyro"):
        resolve_motion_model("imu", False, 20)
    with pytest.raises(ValueError, match="at least 2 samples"):
        resolve_motion_model("imu", True, 1)
    with pytest.raises(ValueError, match="unknown motion model"):
        resolve_motion_model("teleport", True, 20)


def test_in_block_poses_follow_the_true_path_and_the_factor_jacobian_matches_finite_differences(rig):
    recording = moving_recording(1, 0.01, 20.0, seconds=2.0)
    block = blocks_of(recording, rig.block, rig=rig)[2]
    offsets = in_block_offsets(block, rig.gravity_world,
                               gtsam.imuBias.ConstantBias(recording.truth_rig_accel_bias, recording.attrs["truth_gyro_bias"]))
    k = int(np.searchsorted(recording.t, block.t))
    R, p = rotation_at(recording, k), recording.truth_position[k]
    v = (recording.truth_position[k + 1] - recording.truth_position[k - 1]) * rig.rate / 2.0
    rotations, positions = sample_poses(R, p, v, offsets)
    samples = k - rig.block + 1 + block.field_index
    assert np.abs(positions - recording.truth_position[samples]).max() < 2e-4  # m, over 0.4 s at 10 mm/s
    truth = np.array([rotation_at(recording, i) for i in samples])
    assert np.abs(rotations - truth).max() < 2e-3  # 0.1° after turning up to 8°
    factor = moving_block_factor(1, 2, block, offsets, recording.epm_moment,
                                 gtsam.noiseModel.Unit.Create(3 * block.n_configurations), rig.field_model)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(gtsam.Rot3(R), p))
    values.insert(2, v)
    analytic = factor.linearize(values).jacobian()[0]
    base, numeric, h = factor.unwhitenedError(values), [], 1e-6
    for j in range(9):
        shifted = gtsam.Values()
        shifted.insert(1, values.atPose3(1).retract(np.eye(6)[j] * h) if j < 6 else values.atPose3(1))
        shifted.insert(2, v + (np.eye(3)[j - 6] * h if j >= 6 else 0.0))
        numeric.append((factor.unwhitenedError(shifted) - base) / h)
    numeric = np.array(numeric).T
    assert np.abs(analytic - numeric).max() < 1e-4 * np.abs(numeric).max()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_imu_smoother_tracks_10_mm_per_s_and_20_deg_per_s(rig, seed):
    errors, _, smoother = track(rig, moving_recording(seed, 0.01, 20.0))
    assert smoother.motion_model == "imu" and smoother.fixes == 1 and smoother.status == "tracking"
    assert np.median(errors) < 3e-3
    assert errors[-1] < 6e-3


def test_without_gyro_constant_velocity_tracks_1_mm_per_s(rig):
    recording = moving_recording(5, 0.001, 2.0)
    recording.gyro = None
    errors, _, smoother = track(rig, recording)
    assert smoother.motion_model == "constant_velocity" and smoother.fixes == 1
    assert np.median(errors) < 5e-3


def test_rest_detector_switches_on_a_stop_and_go_path(rig):
    recording = moving_recording(4, 0.01, 20.0, seconds=12.0, stop=2.0)
    errors, rest, _ = track(rig, recording)
    ends = np.searchsorted(recording.t, np.arange(1, len(rest) + 1) * rig.block / rig.rate - 0.5 / rig.rate)
    still = [not np.any(np.diff(recording.truth_position[i - rig.block + 1:i + 1], axis=0)) for i in ends]
    agree = np.mean([bool(r) == s for r, s in zip(rest, still)])
    assert any(still) and not all(still)
    assert agree > 0.9
    assert np.median(errors) < 3e-3


def test_static_smoother_is_within_1_3_of_the_static_batch(rig):
    ratios = []
    for seed in (0, 1, 2):
        recording = simulate(SimulationSpec(seconds=8.0, seed=seed, errors="realistic", field_model="cylinder"))
        errors, rest, _ = track(rig, recording, true_start=False)
        batch = batch_refine(recording, rig, static=True).estimates[-1]
        batch_error = np.linalg.norm(batch.position - recording.truth_position[-1])
        assert all(rest[-5:])
        ratios.append(errors[-1] / max(batch_error, 1e-4))
    assert np.median(ratios) < 1.3


def turning_window(rig):
    """A 0.8 s window at 10 mm/s and 20 °/s: (window, its true IMU bias, Values with the true pose (key
    1) and velocity (key 2) at its end, rows(bias, **key): its moving-block factor, offsets integrated
    with ``bias``)."""
    recording = moving_recording(1, 0.01, 20.0, seconds=2.0)
    window = merge_blocks(blocks_of(recording, rig.block, rig=rig)[2:4])
    true_bias = gtsam.imuBias.ConstantBias(recording.truth_rig_accel_bias, recording.attrs["truth_gyro_bias"])
    k = int(np.searchsorted(recording.t, window.t))
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(gtsam.Rot3(rotation_at(recording, k)), recording.truth_position[k]))
    values.insert(2, (recording.truth_position[k + 1] - recording.truth_position[k - 1]) * rig.rate / 2.0)
    noise = gtsam.noiseModel.Unit.Create(3 * window.n_configurations)

    def rows(bias, **key):
        offsets = in_block_offsets(window, rig.gravity_world, bias)
        return moving_block_factor(1, 2, window, offsets, recording.epm_moment, noise, rig.field_model, **key)

    return window, true_bias, values, rows


def test_the_rows_follow_the_gyro_bias_to_first_order(rig):
    """A 0.8 s window at 10 mm/s and 20 °/s, its offsets integrated with a gyro bias 0.3-0.4 °/s off
    the truth: the rows, with the bias key at that difference, are the rows integrated with the true
    bias to within 5 % of the difference's effect (here 2 mT: gravity leaking into the integrated
    specific force moves the poses by millimetres; the rest is second order), whether the key is a
    Vector3 or the chain's ConstantBias."""
    window, true_bias, values, rows = turning_window(rig)
    error = np.radians([0.3, -0.2, 0.4])
    used = gtsam.imuBias.ConstantBias(true_bias.accelerometer(), true_bias.gyroscope() - error)
    exact, stale = rows(true_bias).unwhitenedError(values), rows(used).unwhitenedError(values)
    assert np.linalg.norm(exact - stale) > 1e-5  # T: far above the field noise
    sensitivity = gyro_bias_sensitivity(window, used)
    with_vector, with_bias = gtsam.Values(values), gtsam.Values(values)
    with_vector.insert(3, error)
    with_bias.insert(3, true_bias)
    for key_values, key in ((with_vector, (3, *sensitivity)), (with_bias, (3, *sensitivity, used))):
        followed = rows(used, bias_sensitivity=key).unwhitenedError(key_values)
        assert np.linalg.norm(followed - exact) < 0.05 * np.linalg.norm(exact - stale)
    J_vector = rows(used, bias_sensitivity=(3, *sensitivity)).linearize(with_vector).jacobian()[0][:, -3:]
    J_bias = rows(used, bias_sensitivity=(3, *sensitivity, used)).linearize(with_bias).jacobian()[0][:, -6:]
    np.testing.assert_allclose(J_bias[:, 3:], J_vector, rtol=1e-9, atol=1e-12)  # [accelerometer, gyroscope]
    assert not J_bias[:, :3].any()


def test_the_offsets_follow_the_accelerometer_bias_exactly_and_the_rows_to_first_order(rig):
    """The same window, its offsets integrated with an accelerometer bias 0.01 m/s² per axis (the
    realistic budget's σ) off the truth: cᵢ is linear in the bias-corrected specific force, so the
    sensitivity carries the offsets to the true bias's exactly; the rows, with the chain's ConstantBias
    at the truth, follow them to first order (within 5 % of the difference's effect: 3 mm at the
    window's start), and their Jacobian's accelerometer columns are central differences of the rows
    in the key's accelerometer part."""
    window, true_bias, values, rows = turning_window(rig)
    used = gtsam.imuBias.ConstantBias(true_bias.accelerometer() - np.array([0.01, -0.01, 0.01]), true_bias.gyroscope())
    S_acc = accel_bias_sensitivity(window, used)
    c_true, c_used = (in_block_offsets(window, rig.gravity_world, bias)[2] for bias in (true_bias, used))
    np.testing.assert_allclose(c_used + S_acc @ (true_bias.accelerometer() - used.accelerometer()), c_true,
                               rtol=0, atol=1e-12 * np.abs(c_true - c_used).max())
    key = (3, *gyro_bias_sensitivity(window, used), used, S_acc)
    exact, stale = rows(true_bias).unwhitenedError(values), rows(used).unwhitenedError(values)
    with_bias = gtsam.Values(values)
    with_bias.insert(3, true_bias)
    followed = rows(used, bias_sensitivity=key).unwhitenedError(with_bias)
    assert np.linalg.norm(exact - stale) > 1e-5  # T: far above the field noise
    assert np.linalg.norm(followed - exact) < 0.05 * np.linalg.norm(exact - stale)
    J = rows(used, bias_sensitivity=key).linearize(with_bias).jacobian()[0][:, -6:-3]
    h = 1e-4
    for axis in range(3):
        step = np.eye(3)[axis] * h
        shifted = [gtsam.Values(values) for _ in range(2)]
        for sign, v in zip((1, -1), shifted):
            v.insert(3, gtsam.imuBias.ConstantBias(true_bias.accelerometer() + sign * step, true_bias.gyroscope()))
        numeric = (rows(used, bias_sensitivity=key).whitenedError(shifted[0])
                   - rows(used, bias_sensitivity=key).whitenedError(shifted[1])) / (2 * h)
        np.testing.assert_allclose(J[:, axis], numeric, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 6])
def test_a_moving_window_is_fixed_at_its_end_with_its_velocity(rig, seed):
    """30 mm/s and 45 °/s over a 0.8 s window: the static search cannot explain it (no fix, or a wrong
    one); modelling the window's motion from the IMU finds the pose at its last sample."""
    recording = moving_recording(seed, 0.03, 45.0, seconds=3.0)
    window = blocks_of(recording, rig.block, rig=rig)[4:6]
    initializer = GlobalInitializer(rig, recording.epm_moment)
    i = int(np.searchsorted(recording.t, window[-1].t))
    true_velocity = (recording.truth_position[i + 1] - recording.truth_position[i - 1]) * rig.rate / 2.0
    moving = initializer.search(window, moving=True).advance(np.inf)
    assert moving.ok, moving.reason
    assert np.linalg.norm(moving.position - recording.truth_position[i]) < 6e-3
    assert np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(rotation_at(recording, i).T @ moving.rotation))) < np.radians(4.0)
    assert np.linalg.norm(moving.velocity - true_velocity) < 0.015
    static = initializer.search(window).advance(np.inf)
    assert not static.ok or np.linalg.norm(static.position - recording.truth_position[i]) > 0.01


def test_the_smoother_finds_a_moving_sensor_with_no_prior(rig):
    recording = moving_recording(3, 0.03, 45.0, seconds=6.0)
    smoother = FixedLagLocalizer(rig, recording.epm_moment)
    ok = []
    for sample in recording.samples():
        estimate = smoother.push(sample)
        if estimate is not None and estimate.ok:
            i = int(np.searchsorted(recording.t, estimate.t))
            ok.append((estimate.t, np.linalg.norm(estimate.position - recording.truth_position[i])))
    t, errors = np.array(ok).T
    assert t[0] < 5.0  # s of data to the first ok estimate (a static window search found none in 30 s)
    assert np.median(errors) < 5e-3


def test_the_rest_clock_counts_a_static_sensor_and_not_a_turning_one(rig):
    static = simulate(SimulationSpec(seconds=4.0, seed=8, errors="realistic"))
    turning = moving_recording(8, 0.001, 2.0, seconds=4.0)
    counted = {}
    for name, recording in (("static", static), ("turning", turning)):
        clock = RestClock(rig.imu, rig.rate)
        counted[name] = sum(clock.push(s) for s in recording.samples())
    assert counted["static"] >= 3.6 - 1e-9  # the windows of 0.4 s, one false alarm allowed (1 in 500 expected)
    assert counted["turning"] == 0.0


def test_a_slow_turn_the_rest_test_calls_rest_does_not_become_gyro_bias(rig):
    """0.2 mm/s and 0.4 °/s: before the gyro bias is known the rest test cannot see the turn. When a
    block at rest held the orientation as well as the position, the bias key took up the turn, the
    rest test then kept calling the sensor still, the heading drifted by 2.5-3.5° and the track by up
    to 14 mm (median 6.6 mm on this recording). Holding only the position, the smoother keeps the
    gyro's turn and the bias estimate stays near the truth."""
    motion = MotionSpec("move", speed=0.0002, turn=np.radians(0.4))
    recording = simulate(SimulationSpec(seconds=30.0, seed=10_101, rig_seed=1, motion=motion, errors="realistic",
                                        field_model="cylinder"), rig)
    errors, _, smoother = track(rig, recording, true_start=False, motion_model="imu")
    bias_error = smoother._bias.gyroscope() - recording.attrs["truth_gyro_bias"]
    assert np.degrees(np.abs(bias_error)).max() < 0.1  # °/s
    assert np.median(errors[len(errors) // 3:]) < 5e-3  # the last 20 s within the paper's tolerance
