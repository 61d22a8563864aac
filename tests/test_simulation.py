"""The simulator: deterministic, within the rig's limits, and consistent with the models."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, gravity_direction
from factors.lie import so3_exp
from magfg.io.recording import RecordingError, read_recording, write_recording
from magfg.sim.epm_paths import random_epm_paths
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def truth_rotations(recording):
    return Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()


def test_same_seed_same_recording_other_seed_differs():
    a = simulate(SimulationSpec(seconds=2, seed=7))
    b = simulate(SimulationSpec(seconds=2, seed=7))
    c = simulate(SimulationSpec(seconds=2, seed=8))
    np.testing.assert_array_equal(a.mag, b.mag)
    np.testing.assert_array_equal(a.epm_position, b.epm_position)
    assert not np.allclose(a.mag, c.mag)


@pytest.mark.parametrize("n_epms", [1, 2, 3, 4, 5, 6])
def test_epm_paths_stay_on_their_planes_within_speed_limits(rig, rng, n_epms):
    rate = 50.0
    position, axis = random_epm_paths(rig, n_epms, 2000, rate, rng)
    centres, in_plane = rig.plane_frames(n_epms)
    normals = rig.epm.faces[:n_epms]
    offset = position - centres
    np.testing.assert_allclose(np.einsum("nmi,mi->nm", offset, normals), 0.0, atol=1e-12)
    in_plane_coords = np.einsum("nmi,mki->nmk", offset, in_plane)
    assert np.all(np.abs(in_plane_coords) <= rig.epm.plane_half_side + 1e-12)
    speed = np.linalg.norm(np.diff(position, axis=0), axis=-1) * rate
    assert speed.max() <= rig.epm.motion.max_speed * (1 + 1e-9)
    assert speed.mean() > 0.3 * rig.epm.motion.max_speed  # it really moves
    np.testing.assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=1e-12)
    turn = np.arccos(np.clip(np.sum(axis[1:] * axis[:-1], axis=-1), -1, 1)) * rate
    assert turn.max() <= rig.epm.motion.max_angular_speed * (1 + 1e-6)


def test_noise_free_readings_invert_to_the_truth_with_the_models(rig):
    """Field and gravity predicted from truth and the models equal the readings up to noise+LSB."""
    recording = simulate(SimulationSpec(n_epms=3, seconds=4, seed=3, motion=MotionSpec("drift", 1e-3, 0.1)))
    R = truth_rotations(recording)
    field, _ = field_in_sensor(R, recording.truth_position, recording.epm_position, recording.epm_axis,
                               recording.epm_moment, rig.true_field_model)
    noise_bound = 5 * rig.magnetometer.noise + rig.magnetometer.lsb
    ok = ~recording.mag_saturated
    assert np.max(np.abs(recording.mag[ok] - field[ok])) < noise_bound
    assert np.std(recording.mag[ok] - field[ok]) == pytest.approx(rig.magnetometer.noise, rel=0.2)
    up, _ = gravity_direction(R, rig.up_world)
    specific_force = up * np.linalg.norm(rig.gravity_world)
    assert np.max(np.abs(recording.accel - specific_force)) < 5 * rig.imu.accel_noise + rig.imu.accel_lsb


def test_readings_are_quantized_to_the_lsb(rig):
    recording = simulate(SimulationSpec(seconds=1, seed=1))
    for values, lsb in ((recording.mag, rig.magnetometer.lsb), (recording.accel, rig.imu.accel_lsb)):
        counts = values / lsb
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)


def test_saturated_samples_are_flagged_and_clipped(rig):
    """With a 10 mT range, a sensor near the face of an EPM saturates part of the time."""
    small_range = replace(rig, magnetometer=replace(rig.magnetometer, range=0.010))
    spec = SimulationSpec(n_epms=1, seconds=20, seed=2, position=np.array([0.1, 0.0, 0.0]))
    recording = simulate(spec, rig=small_range)
    saturated = recording.mag_saturated
    assert saturated.any() and not saturated.all()
    np.testing.assert_allclose(np.max(np.abs(recording.mag[saturated]), axis=1), 0.010)
    assert np.all(np.max(np.abs(recording.mag[~saturated]), axis=1) < 0.010)


def test_spike_and_drift_motions_move_as_specified():
    spike = simulate(SimulationSpec(seconds=10, seed=5, motion=MotionSpec("spike", spike_size=0.05, spike_duration=4.0)))
    excursion = np.linalg.norm(spike.truth_position - spike.truth_position[0], axis=1)
    assert excursion.max() == pytest.approx(0.05, rel=1e-3)
    moving = spike.t[excursion > 1e-9]
    assert moving.max() - moving.min() == pytest.approx(4.0, abs=0.05)
    drift = simulate(SimulationSpec(seconds=10, seed=5, motion=MotionSpec("drift", 1e-3, np.radians(2.0))))
    travelled = np.linalg.norm(drift.truth_position[-1] - drift.truth_position[0])
    assert travelled == pytest.approx(1e-3 * (drift.t[-1] - drift.t[0]), rel=1e-9)
    R = truth_rotations(drift)
    angle = np.degrees(Rotation.from_matrix(R[0].T @ R[-1]).magnitude())
    assert angle == pytest.approx(2.0 * (drift.t[-1] - drift.t[0]), rel=1e-6)


def test_realistic_errors_perturb_readings_beyond_noise(rig):
    clean = simulate(SimulationSpec(seconds=2, seed=9, errors="none"))
    biased = simulate(SimulationSpec(seconds=2, seed=9, errors="realistic"))
    np.testing.assert_array_equal(clean.epm_position, biased.epm_position)  # the arms report the same
    assert np.mean(np.abs(biased.mag - clean.mag)) > 3 * rig.magnetometer.noise


def test_unknown_error_budget_and_epm_count_are_clear_errors():
    with pytest.raises(ValueError, match="error budget"):
        simulate(SimulationSpec(seconds=1, errors="optimistic"))
    with pytest.raises(ValueError, match="1..6 EPMs"):
        simulate(SimulationSpec(seconds=1, n_epms=7))


def ideal_imu(rig):
    """The rig with a perfect IMU: no noise, no turn-on bias, a negligible LSB."""
    return replace(rig, imu=replace(rig.imu, accel_noise_density=0.0, gyro_noise_density=0.0, gyro_turn_on_bias=0.0,
                                    accel_lsb=1e-12, gyro_lsb=1e-12))


MOVES = [MotionSpec("move", speed=0.01, turn=np.radians(20.0)), MotionSpec("move", speed=0.03, turn=np.radians(45.0)),
         MotionSpec("move", speed=0.001, turn=np.radians(2.0))]


@pytest.mark.parametrize("motion", MOVES)
def test_move_stays_in_the_workspace_at_the_asked_speed_and_turn_rate(rig, motion):
    recording = simulate(SimulationSpec(seconds=40, seed=4, motion=motion))
    assert np.all(np.abs(recording.truth_position) <= rig.workspace_side / 2.0)
    dt = np.diff(recording.t)
    speed = np.linalg.norm(np.diff(recording.truth_position, axis=0), axis=1) / dt
    assert np.mean(speed) == pytest.approx(motion.speed, rel=0.1)
    assert speed.max() > 1.5 * motion.speed  # eased: it speeds up and slows down
    R = Rotation.from_quat(recording.truth_orientation, scalar_first=True)
    turn = (R[:-1].inv() * R[1:]).magnitude() / dt
    assert np.mean(turn) == pytest.approx(motion.turn, rel=0.1)
    axis = recording.gyro / np.linalg.norm(recording.gyro, axis=1)[:, None]
    assert np.degrees(np.arccos(np.clip(axis[0] @ axis[-1], -1, 1))) > 30  # the rotation axis drifts


def test_a_move_too_short_to_reach_the_inner_cube_from_a_start_near_a_face_still_stays_in_the_workspace(rig):
    """6 mm of path from 1 mm inside a face (the inner cube is 20 mm inside): the path ends no
    farther out than it starts."""
    start = np.array([rig.workspace_side / 2.0 - 1e-3, 0.0, 0.0])
    recording = simulate(SimulationSpec(seconds=30, seed=2, position=start,
                                        motion=MotionSpec("move", speed=2e-4, turn=np.radians(0.4))))
    assert np.all(np.abs(recording.truth_position) <= rig.workspace_side / 2.0)
    length = np.sum(np.linalg.norm(np.diff(recording.truth_position, axis=0), axis=1))
    assert length == pytest.approx(6e-3, rel=0.05)


@pytest.mark.parametrize("motion", [MOVES[0], MotionSpec("drift", 1e-3, np.radians(10.0)), MotionSpec("static")])
def test_noise_free_gyro_integrates_to_the_truth_orientation(rig, motion):
    """Trapezoid integration of the gyro, R ← R exp(ω̄ dt), stays on the truth (0.005° after 10 s)."""
    recording = simulate(SimulationSpec(seconds=10, seed=6, motion=motion), rig=ideal_imu(rig))
    R = truth_rotations(recording)
    if motion.kind == "static":
        np.testing.assert_array_equal(recording.gyro, 0.0)
    dt = np.diff(recording.t)[:, None]
    steps = so3_exp(0.5 * (recording.gyro[1:] + recording.gyro[:-1]) * dt)
    integrated = R[0]
    worst = 0.0
    for i, step in enumerate(steps):
        integrated = integrated @ step
        worst = max(worst, Rotation.from_matrix(R[i + 1].T @ integrated).magnitude())
    assert np.degrees(worst) < 5e-3


@pytest.mark.parametrize("motion", [MOVES[1], MotionSpec("drift", 1e-3, np.radians(10.0))])
def test_noise_free_specific_force_is_the_truth_position_second_derivative(rig, motion):
    """R·accel + g equals the central second difference of the truth position, and is not just −g.

    The move's acceleration has a kink at each waypoint, where the sensor stops; samples near a
    stop (speed below 2 % of the mean) are left out of the comparison, and they are few."""
    recording = simulate(SimulationSpec(seconds=20, seed=8, motion=motion), rig=ideal_imu(rig))
    R = truth_rotations(recording)
    world = np.einsum("nij,nj->ni", R, recording.accel) + rig.gravity_world
    dt = recording.t[1] - recording.t[0]
    second = (recording.truth_position[2:] - 2 * recording.truth_position[1:-1] + recording.truth_position[:-2]) / dt ** 2
    speed = np.linalg.norm(recording.truth_position[2:] - recording.truth_position[:-2], axis=1) / (2 * dt)
    away = speed > 0.02 * np.mean(speed)
    assert np.mean(away) > 0.85
    np.testing.assert_allclose(world[1:-1][away], second[away], rtol=5e-3, atol=1e-5)  # rtol: O(dt²) of the difference
    if motion.kind == "move":
        assert np.abs(second).max() > 0.01  # the path really accelerates


def test_gyro_reads_bias_noise_on_the_lsb_and_saturation_is_flagged(rig):
    """Static: gyro − turn-on bias has the rig's noise; the bias stays within its bound; LSB counts are
    integers. A ±0.28 rad/s range at 20 °/s saturates on part of the samples, and those are flagged."""
    static = simulate(SimulationSpec(seconds=20, seed=10))
    bias = static.attrs["truth_gyro_bias"]
    assert np.all(np.abs(bias) <= rig.imu.gyro_turn_on_bias)
    np.testing.assert_allclose(np.mean(static.gyro, axis=0), bias, atol=5 * rig.imu.gyro_noise / np.sqrt(static.n_samples))
    assert np.std(static.gyro - bias) == pytest.approx(rig.imu.gyro_noise, rel=0.1)
    counts = static.gyro / rig.imu.gyro_lsb
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert not static.gyro_saturated.any()
    narrow = replace(rig, imu=replace(rig.imu, gyro_range=0.28))
    moving = simulate(SimulationSpec(seconds=20, seed=10, motion=MOVES[0]), rig=narrow)
    flagged = moving.gyro_saturated
    assert flagged.any() and not flagged.all()
    np.testing.assert_allclose(np.max(np.abs(moving.gyro[flagged]), axis=1), 0.28)
    assert np.all(np.max(np.abs(moving.gyro[~flagged]), axis=1) < 0.28)


def test_gyro_and_its_flags_round_trip_through_the_file(tmp_path):
    recording = simulate(SimulationSpec(seconds=2, seed=12, motion=MOVES[0]))
    recording.gyro_saturated[::7] = True
    write_recording(tmp_path / "move.h5", recording)
    back = read_recording(tmp_path / "move.h5")
    np.testing.assert_array_equal(back.gyro, recording.gyro)
    np.testing.assert_array_equal(back.gyro_saturated, recording.gyro_saturated)
    recording.gyro = None
    with pytest.raises(RecordingError, match="flags/gyro_saturated.*without the dataset 'gyro'"):
        write_recording(tmp_path / "bad.h5", recording)


def test_a_move_is_refused_a_negative_speed_or_a_workspace_without_room(rig):
    with pytest.raises(ValueError, match="speed and turn rate"):
        MotionSpec("move", speed=-0.01)
    tiny = replace(rig, workspace_side=0.03)
    with pytest.raises(ValueError, match="no room for a move"):
        simulate(SimulationSpec(seconds=2, motion=MOVES[0]), rig=tiny)
