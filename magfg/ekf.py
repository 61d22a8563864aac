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
        position = np.where(active[:, None], self.position, 0.0)
        R = self.rotation
        field_world, gradient_world = summed_field_world(
            position[:, None, :], epm_position, epm_axis, self.epm_moment
        )
        field_sensor = np.einsum("pji,pnj->pni", R, field_world)
        norm = np.linalg.norm(field_world, axis=-1)
        # Jacobians (rows of H) with respect to [ω, v]: see factors.models.
        grad_in_sensor = np.einsum("pji,pnjk,pkl->pnil", R, gradient_world, R)
        unit_sensor = field_sensor / norm[..., None]
        h_norm_v = np.einsum("pni,pnik->pnk", unit_sensor, grad_in_sensor)
        h_field_w = hat(field_sensor)
        up_sensor = np.einsum("pji,j->pi", R, self.up_world)

        accel_mean = np.einsum("pn,pni->pi", accel_valid, accel)
        accel_norm = np.linalg.norm(accel_mean, axis=-1)
        gravity_ok = accel_valid.any(axis=1) & (accel_norm > 0)
        gravity_measured = accel_mean / np.where(gravity_ok, accel_norm, 1.0)[:, None]

        w_norm = mag_valid / self._r_norm  # (P, n)
        w_field = mag_valid[..., None] / self._r_field  # (P, n, 3)
        w_gravity = gravity_ok[:, None] / self._r_gravity  # (P, 1)

        innov_norm = np.linalg.norm(mag, axis=-1) - norm
        innov_field = mag - field_sensor
        innov_gravity = gravity_measured - up_sensor
        # Information matrix Hᵀ W H and vector Hᵀ W ỹ, block by block.
        info = np.zeros((n_poses, 6, 6))
        vec = np.zeros((n_poses, 6))
        info[:, 3:, 3:] += np.einsum("pn,pni,pnj->pij", w_norm, h_norm_v, h_norm_v)
        vec[:, 3:] += np.einsum("pn,pni,pn->pi", w_norm, h_norm_v, innov_norm)
        h_field = np.concatenate([h_field_w, grad_in_sensor], axis=-1)  # (P, n, 3, 6)
        info += np.einsum("pnr,pnri,pnrj->pij", w_field, h_field, h_field)
        vec += np.einsum("pnr,pnri,pnr->pi", w_field, h_field, innov_field)
        h_gravity_w = hat(up_sensor)
        info[:, :3, :3] += w_gravity[:, :, None] * np.einsum("pri,prj->pij", h_gravity_w, h_gravity_w)
        vec[:, :3] += w_gravity * np.einsum("pri,pr->pi", h_gravity_w, innov_gravity)

        predicted = self.covariance + self.process_noise
        posterior = np.linalg.inv(np.linalg.inv(predicted) + info)
        posterior = 0.5 * (posterior + np.swapaxes(posterior, -1, -2))
        step = np.einsum("pij,pj->pi", posterior, vec)  # K ỹ
        new_rotation, new_position = se3_retract(R, self.position, step)
        self.rotation = np.where(active[:, None, None], new_rotation, self.rotation)
        self.position = np.where(active[:, None], new_position, self.position)
        self.covariance = np.where(active[:, None, None], posterior, self.covariance)
        self._mark_diverged(epm_position)

    def _mark_diverged(self, epm_position):
        far = np.linalg.norm(self.position, axis=-1) > DIVERGENCE_RADIUS
        epm_last = epm_position[..., -1, :, :]
        distance = np.linalg.norm(self.position[:, None, :] - epm_last, axis=-1)
        near_epm = np.min(distance, axis=-1) < MIN_EPM_DISTANCE
        bad = ~np.all(np.isfinite(self.position), axis=-1) | ~np.all(np.isfinite(self.rotation), axis=(-1, -2))
        self.diverged |= far | near_epm | bad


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
