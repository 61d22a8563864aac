"""Many simulated sensors on one shared EPM path, read block by block.

``read_shared_path`` is ``magfg.sim.sensor_model.read_sensors`` for P poses that share the
same n EPM configurations, without flattening P × n copies of the EPM states and without
the field gradient the sensor model does not need. It draws its noise in exactly the
order ``read_sensors`` would on the flattened (pose-major) batch, so the two agree
reading for reading (tests/test_studies.py checks it). The field is the rig's truth model
(``Rig.true_field_model``, the cylinder's field without its gradient); for the point dipole a
component-wise kernel computes it faster. A small numba kernel turns it (and gravity) into the
sensor frame in one pass (the same products and sums as numpy's, so the same bits).

A ``Scenario`` is everything a batched run needs: truth poses, the EPM path, the fixed
rig errors and the seed of the sensor noise.
"""

from dataclasses import dataclass

import numba
import numpy as np

from factors.dipole import MU0_OVER_4PI
from magfg.core.sample import Sample
from magfg.sim.sensor_model import draw_errors, quantize_and_saturate
from magfg.sim.sensor_motion import MotionSpec, random_pose, sensor_trajectory
from magfg.studies.configurations import run_configurations


def _field_components(position, epm_position, moment_vector):
    """Summed dipole field as x, y, z arrays (P, n), world frame; arguments as ``shared_path_field``.

    Component arrays (P, n, m) are much faster in numpy than trailing axes of length 3.
    """
    position = np.asarray(position, dtype=float)
    if position.ndim == 2:
        position = position[:, None, :]
    r = [position[..., i, None] - epm_position[..., i] for i in range(3)]  # 3 × (P, n, m)
    mv = [moment_vector[..., i] for i in range(3)]
    inv_d2 = 1.0 / (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    scale = MU0_OVER_4PI * inv_d2 * np.sqrt(inv_d2)
    along = 3.0 * (r[0] * mv[0] + r[1] * mv[1] + r[2] * mv[2]) * inv_d2
    return [(scale * (along * r[i] - mv[i])).sum(axis=-1) for i in range(3)]


def shared_path_field(position, epm_position, moment_vector):
    """Summed point-dipole field (P, n, 3) in T, world frame.

    position (P, 3) or (P, n, 3) m, world; epm_position (n, m, 3) m and moment_vector
    (n, m, 3) A·m², world, shared by all P sensors.
    """
    return np.stack(_field_components(position, epm_position, moment_vector), axis=-1)


@numba.njit(cache=True)
def _to_sensor(rotation, vector):
    """Rᵀ v (P, n, 3), sensor frame, of world vectors v (P, n, 3); rotation (P, 1 or n, 3, 3) world
    from sensor. In one pass without temporaries, each component R[0, i] v_x + R[1, i] v_y +
    R[2, i] v_z in that order (numpy's products and sums, so the same bits)."""
    n_poses, n = vector.shape[0], vector.shape[1]
    out = np.empty((n_poses, n, 3))
    per_sample = rotation.shape[1] > 1
    for p in range(n_poses):
        for s in range(n):
            t = s if per_sample else 0
            v0, v1, v2 = vector[p, s, 0], vector[p, s, 1], vector[p, s, 2]
            for i in range(3):
                out[p, s, i] = rotation[p, t, 0, i] * v0 + rotation[p, t, 1, i] * v1 + rotation[p, t, 2, i] * v2
    return out


def read_shared_path(rig, rotation, position, epm_position, epm_axis, epm_moment, errors, rng, rows=None):
    """Readings of P sensors over n shared EPM configurations, as ``read_sensors`` makes them.

    rotation (P, 3, 3) or (P, n, 3, 3) world from sensor; position (P, 3) or (P, n, 3) m,
    world; epm_position, epm_axis (n, m, 3) as the arms report them (world); epm_moment
    (m,) A·m²; errors a ``RigCalibration`` (the hidden rig errors). Noise is drawn for all P sensors; ``rows`` (index
    array) then selects the sensors to compute, so the noise a sensor gets does not
    depend on which others are computed. Returns accel (R, n, 3) m/s² and mag (R, n, 3)
    T in the sensor frame and their saturation flags (R, n), R = len(rows) or P.
    """
    rotation = np.asarray(rotation, dtype=float)
    position = np.asarray(position, dtype=float)
    n_poses, n = rotation.shape[0], len(epm_position)
    # the field's noise, then the accelerometer's: in one call the same draws as two rng.normal calls, a
    # third faster (standard_normal skips normal's loc and scale)
    mag_noise, accel_noise = rng.standard_normal(size=(2, n_poses, n, 3))
    if rows is not None:
        rotation, position = rotation[rows], position[rows]
        mag_noise, accel_noise = mag_noise[rows], accel_noise[rows]
    true_epm_position = epm_position + errors.epm_position
    true_epm_axis = np.einsum("mij,nmj->nmi", errors.epm_axis_rotation, epm_axis)
    moment_vector = (np.asarray(epm_moment, dtype=float) * errors.moment_scale)[:, None] * true_epm_axis
    if rig.epm.field_model == "dipole":
        field_world = np.stack(_field_components(position, true_epm_position, moment_vector), axis=-1)
    else:
        sensor_position = position[:, None, :] if position.ndim == 2 else position
        field_world = rig.true_field_model.field(sensor_position, true_epm_position, true_epm_axis,
                                                 np.asarray(epm_moment, dtype=float) * errors.moment_scale)
    per_sample_rotation = rotation[:, None] if rotation.ndim == 3 else rotation
    field_sensor = _to_sensor(per_sample_rotation, field_world)
    at_rest = np.tile(-np.asarray(rig.gravity_world, dtype=float), per_sample_rotation.shape[:2] + (1,))  # m/s², world
    specific_force = _to_sensor(per_sample_rotation, at_rest)
    mag = field_sensor @ errors.hall_matrix.T + errors.hall_offset + rig.magnetometer.noise * mag_noise
    accel = specific_force + errors.accel_bias + rig.imu.accel_noise * accel_noise
    mag, mag_saturated = quantize_and_saturate(mag, rig.magnetometer.lsb, rig.magnetometer.range)
    accel, accel_saturated = quantize_and_saturate(accel, rig.imu.accel_lsb, rig.imu.accel_range)
    return {"accel": accel, "mag": mag, "mag_saturated": mag_saturated, "accel_saturated": accel_saturated}


@dataclass(frozen=True)
class Scenario:
    """P sensors on one shared EPM path, read in blocks of ``block`` samples.

    rotation (P, 3, 3) for static sensors or (P, N, 3, 3) per sample, world from sensor;
    position (P, 3) or (P, N, 3) m, world; epm_position, epm_axis (N, m, 3) world, as
    reported; epm_moment (m,) A·m²; ``noise_seed`` seeds the sensor noise of the run.
    """

    rotation: np.ndarray
    position: np.ndarray
    epm_position: np.ndarray
    epm_axis: np.ndarray
    epm_moment: np.ndarray
    errors: object  # magfg.core.rig_calibration.RigCalibration, the hidden rig errors
    block: int
    rate: float  # Hz
    noise_seed: int

    @property
    def n_poses(self):
        return self.rotation.shape[0]

    @property
    def n_blocks(self):
        return len(self.epm_position) // self.block

    @property
    def static(self):
        return self.rotation.ndim == 3

    def truth(self, sample):
        """True rotation (P, 3, 3) and position (P, 3) at sample index ``sample``."""
        if self.static:
            return self.rotation, self.position
        return self.rotation[:, sample], self.position[:, sample]

    def block_slice(self, k):
        return slice(k * self.block, (k + 1) * self.block)

    def block_readings(self, rig, k, rng, rows=None):
        """Readings of block k (see ``read_shared_path``) with that block's EPM states."""
        s = self.block_slice(k)
        rotation = self.rotation if self.static else self.rotation[:, s]
        position = self.position if self.static else self.position[:, s]
        return read_shared_path(rig, rotation, position, self.epm_position[s], self.epm_axis[s],
                                self.epm_moment, self.errors, rng, rows)

    def samples(self, rig, pose):
        """The readings of sensor ``pose`` as online ``Sample``s, identical to a batched run's."""
        rng = np.random.default_rng(self.noise_seed)
        for k in range(self.n_blocks):
            readings = self.block_readings(rig, k, rng, rows=np.array([pose]))
            for i, sample in enumerate(range(k * self.block, (k + 1) * self.block)):
                yield Sample(
                    t=sample / self.rate, accel=readings["accel"][0, i], mag=readings["mag"][0, i],
                    epm_position=self.epm_position[sample], epm_axis=self.epm_axis[sample],
                    mag_saturated=bool(readings["mag_saturated"][0, i]),
                    accel_saturated=bool(readings["accel_saturated"][0, i]),
                )


def make_scenario(rig, n_epms, block, n_blocks, n_poses, seed, motion=None, errors="none", motion_start=0.0,
                  paths="smooth"):
    """Random poses (``random_pose``), random EPM configurations and one error draw, from ``seed``.

    ``seed`` is an int or a sequence of ints (numpy ``SeedSequence`` entropy). Poses,
    EPM path, sensor motion, rig errors and noise come from separate streams, so the
    same seed gives the same start poses whatever the EPM count, block size or motion.
    The sensors stay at their start poses until ``motion_start`` s, then follow
    ``motion`` (a ``MotionSpec``; static by default) with its clock starting there; the
    run lasts n_blocks × block samples at the rig's rate. ``paths`` ("smooth" or
    "independent", ``magfg.studies.configurations.PATHS``) is the model of the EPM
    configurations: one smooth random path, or an independent draw per sample.
    """
    if block < 1 or n_blocks < 1 or n_poses < 1:
        raise ValueError(f"need block, n_blocks and n_poses >= 1, got {block}, {n_blocks}, {n_poses}")
    if motion_start < 0:
        raise ValueError(f"motion_start must be >= 0 s, got {motion_start}")
    motion = motion or MotionSpec()
    pose_rng, path_rng, motion_rng, error_rng, noise = np.random.SeedSequence(seed).spawn(5)
    pose_rng, path_rng, motion_rng, error_rng = map(np.random.default_rng, (pose_rng, path_rng, motion_rng, error_rng))
    n_samples = block * n_blocks
    starts = [random_pose(rig, pose_rng) for _ in range(n_poses)]
    rotation = np.array([r for r, _ in starts])
    position = np.array([p for _, p in starts])
    epm_position, epm_axis = run_configurations(rig, paths, n_epms, n_samples, path_rng)
    if motion.kind != "static":
        t = np.maximum(np.arange(n_samples) / rig.rate - motion_start, 0.0)
        paths = [sensor_trajectory(t, r, p, motion, motion_rng) for r, p in starts]
        rotation = np.array([r for r, _ in paths])
        position = np.array([p for _, p in paths])
    return Scenario(
        rotation=rotation, position=position, epm_position=epm_position, epm_axis=epm_axis,
        epm_moment=np.full(n_epms, rig.epm.moment), errors=draw_errors(rig.error_budget(errors), n_epms, error_rng),
        block=block, rate=rig.rate, noise_seed=int(noise.generate_state(1, np.uint64)[0]),
    )
