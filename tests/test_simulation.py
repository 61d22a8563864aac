"""The simulator: deterministic, within the rig's limits, and consistent with the models."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, gravity_direction
from magfg.sim.epm_paths import plane_frames, random_epm_paths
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
    centres, in_plane = plane_frames(rig, n_epms)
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
