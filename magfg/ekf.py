"""The paper's SE(3) extended Kalman filter (da Veiga et al., Sec. II-C), batched over poses.

State: world-from-sensor pose T and its covariance P (6, 6) in the right-perturbation
tangent ξ = [ω, v]. One update consumes a block of n samples (n EPM configurations):
h = [|B_1| … |B_n|, B_1 … B_n, G] with B_i the sensor-frame field and G the unit up
direction in the sensor frame. Prediction is the paper's static model, P ← P + Qn (the
paper uses no gyro input); the update is T ← T·Exp(K ỹ), P̄ = P − K S Kᵀ, computed in the
algebraically identical information form (P⁻¹ + Hᵀ R⁻¹ H)⁻¹ so that a block costs 6 × 6
solves instead of a (4n + 3)-square one. Covariances are the paper's Table I, from rig.toml.

``BatchedEKF`` runs many independent filters at once (one per simulated pose) in numpy;
``PaperEKF`` is the online, one-sample-at-a-time filter built on it with a batch of one.
"""

import numpy as np

from factors.dipole import summed_field_world
from factors.lie import hat, se3_retract
from magfg.estimate import Estimate
from magfg.sample import SampleAccount

DIVERGENCE_RADIUS = 2.0  # m from the workspace centre: an estimate beyond this has diverged
MIN_EPM_DISTANCE = 0.01  # m: an estimate this close to an EPM centre has diverged


def paper_covariances(ekf_params):
    """P0 (6, 6) and Qn (6, 6) in tangent order [ω, v], and per-row R for field norm and field."""
    p0 = np.diag([ekf_params.p0_orientation] * 3 + [ekf_params.p0_position] * 3)
    qn = np.diag([ekf_params.qn_orientation] * 3 + [ekf_params.qn_position] * 3)
    return p0, qn


class BatchedEKF:
    """P independent paper EKFs advanced together; all arrays carry a leading pose axis.

    rotation (P, 3, 3), position (P, 3) m, covariance (P, 6, 6). ``diverged`` (P,) marks
    filters whose estimate left the plausible region; they are frozen, not updated.
    """

    def __init__(self, rig, n_poses, epm_moment, rotation=None, position=None):
        self.rig = rig
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        p0, self.process_noise = paper_covariances(rig.ekf)
        self.rotation = np.broadcast_to(np.eye(3) if rotation is None else rotation, (n_poses, 3, 3)).copy()
        self.position = np.broadcast_to(np.zeros(3) if position is None else position, (n_poses, 3)).copy()
        self.covariance = np.broadcast_to(p0, (n_poses, 6, 6)).copy()
        self.diverged = np.zeros(n_poses, dtype=bool)
        self.up_world = rig.up_world
        self._r_norm = rig.ekf.r_field_norm
        self._r_field = rig.ekf.r_field
        self._r_gravity = rig.ekf.r_gravity

    def update(self, accel, mag, epm_position, epm_axis, mag_valid=None, accel_valid=None):
        """One prediction + update on a block of n samples for every pose.

        accel (P, n, 3) m/s² and mag (P, n, 3) T, sensor frame; epm_position (n, m, 3) or
        (P, n, m, 3) m and epm_axis likewise, world frame. ``mag_valid`` / ``accel_valid``
        (P, n) bool exclude samples (e.g. saturated) by giving them zero weight.
        """
        n_poses, n = mag.shape[:2]
        mag_valid = np.ones((n_poses, n), dtype=bool) if mag_valid is None else mag_valid
        accel_valid = np.ones((n_poses, n), dtype=bool) if accel_valid is None else accel_valid
        active = ~self.diverged
        R = self.rotation
        Rt = np.swapaxes(R, -1, -2)
        position = np.where(active[:, None], self.position, 0.0)
        field_world, gradient_world = summed_field_world(position[:, None, :], epm_position, epm_axis, self.epm_moment)
        norm = np.sqrt(np.einsum("pni,pni->pn", field_world, field_world))
        field_sensor = (Rt[:, None] @ field_world[..., None])[..., 0]  # (P, n, 3)
        up_sensor = Rt @ self.up_world  # (P, 3)
        # Rows of H with respect to [ω, v] (see factors.models), stacked as the paper's h.
        grad_in_sensor = Rt[:, None] @ gradient_world @ R[:, None]  # (P, n, 3, 3)
        h_norm = np.zeros((n_poses, n, 6))
        h_norm[..., 3:] = (field_sensor[..., None, :] @ grad_in_sensor)[..., 0, :] / norm[..., None]
        h_field = np.concatenate([hat(field_sensor), grad_in_sensor], axis=-1).reshape(n_poses, 3 * n, 6)
        h_gravity = np.concatenate([hat(up_sensor), np.zeros((n_poses, 3, 3))], axis=-1)
        H = np.concatenate([h_norm, h_field, h_gravity], axis=1)  # (P, 4n + 3, 6)

        accel_sum = (accel_valid[:, None, :] @ accel)[:, 0]  # (P, 3)
        accel_norm = np.sqrt(np.einsum("pi,pi->p", accel_sum, accel_sum))
        gravity_ok = accel_valid.any(axis=1) & (accel_norm > 0)
        gravity_measured = accel_sum / np.where(gravity_ok, accel_norm, 1.0)[:, None]
        innovation = np.concatenate(
            [np.sqrt(np.einsum("pni,pni->pn", mag, mag)) - norm, (mag - field_sensor).reshape(n_poses, 3 * n),
             gravity_measured - up_sensor], axis=1)
        weight = np.concatenate(
            [mag_valid / self._r_norm, (mag_valid[..., None] / self._r_field).reshape(n_poses, 3 * n),
             np.repeat(gravity_ok[:, None] / self._r_gravity, 3, axis=1)], axis=1)
        HtW = np.swapaxes(H * weight[..., None], -1, -2)  # Hᵀ R⁻¹ (rows left out have zero weight)
        predicted = self.covariance + self.process_noise
        # (P⁻¹ + HᵀR⁻¹H)⁻¹ = P (I + HᵀR⁻¹H P)⁻¹: one 6 × 6 inverse per pose.
        posterior = predicted @ np.linalg.inv(np.eye(6) + HtW @ H @ predicted)
        posterior = 0.5 * (posterior + np.swapaxes(posterior, -1, -2))
        step = (posterior @ (HtW @ innovation[..., None]))[..., 0]  # K ỹ
        new_rotation, new_position = se3_retract(R, self.position, step)
        self.rotation = np.where(active[:, None, None], new_rotation, self.rotation)
        self.position = np.where(active[:, None], new_position, self.position)
        self.covariance = np.where(active[:, None, None], posterior, self.covariance)
        self._mark_diverged(epm_position)

    def _mark_diverged(self, epm_position):
        position = self.position
        offsets = position[:, None, :] - epm_position[..., -1, :, :]
        near_epm = np.einsum("pmi,pmi->pm", offsets, offsets).min(axis=-1) < MIN_EPM_DISTANCE**2
        far = np.einsum("pi,pi->p", position, position) > DIVERGENCE_RADIUS**2
        # NaN fails every comparison, so a non-finite pose is caught by "not within bounds".
        finite = np.isfinite(position.sum(axis=-1) + self.rotation.sum(axis=(-1, -2)))
        self.diverged |= far | near_epm | ~finite


class PaperEKF:
    """The paper's EKF, online: push samples one at a time, get an estimate per block.

    A block is ``block`` consecutive samples (default: the rig's n = 20). Saturated
    readings inside a block are excluded from the update and counted as dropped.
    Starts at T0 = I with the paper's P0 unless told otherwise.
    """

    def __init__(self, rig, epm_moment, block=None, rotation=None, position=None):
        self.block = rig.block if block is None else int(block)
        if self.block < 1:
            raise ValueError(f"block must be at least 1 sample, got {self.block}")
        self.filter = BatchedEKF(rig, 1, epm_moment, rotation, position)
        self.account = SampleAccount()
        self._buffer = []

    @property
    def diverged(self):
        return bool(self.filter.diverged[0])

    def push(self, sample):
        self.account.received += 1
        if sample.mag_saturated:
            self.account.drop("magnetometer saturated")
        else:
            self.account.used += 1
            if sample.accel_saturated:
                self.account.degrade("accelerometer saturated (field used, gravity not)")
        self._buffer.append(sample)
        if len(self._buffer) < self.block:
            return None
        block, self._buffer = self._buffer, []
        mag_valid = np.array([[not s.mag_saturated for s in block]])
        accel_valid = np.array([[not s.accel_saturated for s in block]])
        self.filter.update(
            accel=np.array([[s.accel for s in block]]),
            mag=np.array([[s.mag for s in block]]),
            epm_position=np.array([s.epm_position for s in block]),
            epm_axis=np.array([s.epm_axis for s in block]),
            mag_valid=mag_valid,
            accel_valid=accel_valid,
        )
        f = self.filter
        return Estimate(t=block[-1].t, rotation=f.rotation[0].copy(), position=f.position[0].copy(),
                        covariance=f.covariance[0].copy())
