"""The paper's SE(3) extended Kalman filter (da Veiga et al., Sec. II-C), batched over poses.

State: world-from-sensor pose T and its covariance P (6, 6) in the right-perturbation
tangent ξ = [ω, v]. One update consumes a block of n samples (n EPM configurations):
h = [|B_1| … |B_n|, B_1 … B_n, G] with B_i the sensor-frame field and G the unit up
direction in the sensor frame (its rows are stacked here sample by sample, [|B_i|, B_i],
then G). Prediction is the paper's static model, P ← P + Qn (the paper uses no gyro
input); the update is T ← T·Exp(K ỹ), P̄ = P − K S Kᵀ, computed in the
algebraically identical information form (P⁻¹ + Hᵀ R⁻¹ H)⁻¹ so that a block costs 6 × 6
solves instead of a (4n + 3)-square one. Covariances are the paper's Table I, from rig.toml.

``BatchedEKF`` runs many independent filters at once (one per simulated pose) in numpy;
``PaperEKF`` is the online, one-sample-at-a-time filter built on it with a batch of one.
"""

import numpy as np

from factors.dipole import summed_field_world
from factors.lie import hat, se3_retract
from magfg.core.estimate import Estimate
from magfg.core.sample import SampleAccount

DIVERGENCE_RADIUS = 2.0  # m from the workspace centre: an estimate beyond this has diverged
MIN_EPM_DISTANCE = 0.01  # m: an estimate this close to an EPM centre has diverged
_EYE3, _EYE6 = np.eye(3), np.eye(6)
_EYE3.flags.writeable = _EYE6.flags.writeable = False


def paper_covariances(ekf_params):
    """P0 (6, 6) and Qn (6, 6) in tangent order [ω, v], and per-row R for field norm and field."""
    p0 = np.diag([ekf_params.p0_orientation] * 3 + [ekf_params.p0_position] * 3)
    qn = np.diag([ekf_params.qn_orientation] * 3 + [ekf_params.qn_position] * 3)
    return p0, qn


def _congruence(R):
    """(P, 9, 9) matrices K, K[3j + k, 3i + l] = R_ji R_kl: flattened row-major, Rᵀ G R = G K.

    One product per pose then rotates all n gradients of a block into the sensor frame.
    """
    return (R[:, :, None, :, None] * R[:, None, :, None, :]).reshape(-1, 9, 9)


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
        # Information weights R⁻¹ of one sample's rows [field norm, field x, y, z] (1/T²) and of the
        # gravity block's rows [padding, up x, y, z]; the padding row carries no information.
        w_field = 1.0 / np.asarray(rig.ekf.r_field, dtype=float)
        self._sample_weights = np.concatenate([[1.0 / rig.ekf.r_field_norm], w_field])
        self._gravity_weights = np.array([0.0] + [1.0 / rig.ekf.r_gravity] * 3)
        self._row_weights = {}  # n -> (n + 1, 4) weights of a block update's rows, made once per n

    def _weights(self, n):
        """Weights R⁻¹ (n + 1, 4) of the stacked rows for blocks of n samples (see ``update``)."""
        if n not in self._row_weights:
            weights = np.concatenate([np.tile(self._sample_weights, (n, 1)), self._gravity_weights[None]])
            weights.flags.writeable = False
            self._row_weights[n] = weights
        return self._row_weights[n]

    def update(self, accel, mag, epm_position, epm_axis, mag_valid=None, accel_valid=None):
        """One prediction + update on a block of n samples for every pose.

        accel (P, n, 3) m/s² and mag (P, n, 3) T, sensor frame; epm_position (n, m, 3) or
        (P, n, m, 3) m and epm_axis likewise, world frame. ``mag_valid`` / ``accel_valid``
        (P, n) bool exclude samples (e.g. saturated) by giving them zero weight.
        """
        n_poses, n = mag.shape[:2]
        mag_valid = np.ones((n_poses, n), dtype=bool) if mag_valid is None else mag_valid
        accel_valid = np.ones((n_poses, n), dtype=bool) if accel_valid is None else accel_valid
        # Frozen (diverged) filters are evaluated at a harmless stand-in pose, then left unchanged.
        frozen = np.count_nonzero(self.diverged) > 0
        R, position = self.rotation, self.position
        if frozen:
            active = ~self.diverged
            R = np.where(active[:, None, None], R, _EYE3)
            position = np.where(active[:, None], position, 0.0)
        field_world, gradient_world = summed_field_world(position[:, None, :], epm_position, epm_axis,
                                                         self.epm_moment)  # (P, n, 3) T, (P, n, 3, 3) T/m
        field = field_world @ R  # sensor frame, Rᵀ B (rows)
        gradient = (gradient_world.reshape(n_poses, n, 9) @ _congruence(R)).reshape(n_poses, n, 3, 3)  # Rᵀ (dB/dp) R
        Hy, weight = self._rows(R, field, gradient, accel, mag, mag_valid, accel_valid)
        posterior, step = self._information_step(Hy, weight)
        new_rotation, new_position = se3_retract(R, self.position, step)
        if frozen:
            new_rotation = np.where(active[:, None, None], new_rotation, self.rotation)
            new_position = np.where(active[:, None], new_position, self.position)
            posterior = np.where(active[:, None, None], posterior, self.covariance)
        self.rotation, self.position, self.covariance = new_rotation, new_position, posterior
        self._mark_diverged(epm_position)

    def _rows(self, R, field, gradient, accel, mag, mag_valid, accel_valid):
        """[H | ỹ] (P, 4 (n + 1), 7) and the row weights R⁻¹ (P, 4 (n + 1), 1) of the paper's h.

        h is stacked in n + 1 blocks of 4 rows: sample i gives [|B_i|, B_i] (field and gradient in
        the sensor frame, T and T/m), the gravity block [padding, G] (a zero row of zero weight
        keeps the blocks alike). Columns 0-5 are H with respect to [ω, v] (see factors.models),
        column 6 the innovation, so that one product gives both HᵀR⁻¹H and HᵀR⁻¹ỹ.
        """
        n_poses, n = mag.shape[:2]
        # The n + 1 predicted vectors, then the n + 1 measured ones (mag, Σ valid accel): one norm call.
        vectors = np.concatenate([field, (self.up_world @ R)[:, None], mag, accel_valid[:, None, :] @ accel], axis=1)
        norms = np.sqrt(np.einsum("pbi,pbi->pb", vectors, vectors))
        predicted, measured = vectors[:, :n + 1], vectors[:, n + 1:]
        predicted_norm, measured_norm = norms[:, :n + 1], norms[:, n + 1:]
        gravity_ok = measured_norm[:, n] > 0  # false when no sample is valid: the sum is then exactly 0
        np.divide(measured[:, n], measured_norm[:, n, None], out=measured[:, n], where=gravity_ok[:, None])
        valid = np.concatenate([mag_valid, gravity_ok[:, None]], axis=1)  # (P, n + 1)
        weight = (valid[..., None] * self._weights(n)).reshape(n_poses, -1, 1)
        Hy = np.zeros((n_poses, n + 1, 4, 7))
        Hy[:, :n, 0, 3:6] = np.einsum("pni,pnij->pnj", field / predicted_norm[:, :n, None], gradient)  # ∂|B|/∂v
        Hy[..., 1:, :3] = hat(predicted)
        Hy[:, :n, 1:, 3:6] = gradient
        np.subtract(measured_norm, predicted_norm, out=Hy[..., 0, 6])
        np.subtract(measured, predicted, out=Hy[..., 1:, 6])
        return Hy.reshape(n_poses, 4 * (n + 1), 7), weight

    def _information_step(self, Hy, weight):
        """Posterior covariance (P, 6, 6) and step K ỹ (P, 6) from [H | ỹ] and row weights (see ``_rows``)."""
        HtW = (Hy[..., :6] * weight).swapaxes(-1, -2)  # Hᵀ R⁻¹ (rows left out have zero weight)
        information = HtW @ Hy  # [HᵀR⁻¹H | HᵀR⁻¹ỹ]
        prior = self.covariance + self.process_noise
        # (P⁻¹ + HᵀR⁻¹H)⁻¹ = P (I + HᵀR⁻¹H P)⁻¹: one 6 × 6 inverse per pose.
        posterior = prior @ np.linalg.inv(_EYE6 + information[..., :6] @ prior)
        posterior = 0.5 * (posterior + posterior.swapaxes(-1, -2))
        return posterior, (posterior @ information[..., 6:])[..., 0]

    def _mark_diverged(self, epm_position):
        """Freeze filters whose position is non-finite, too far out, or at an EPM of the last sample."""
        position = self.position
        offsets = position[:, None, :] - epm_position[..., -1, :, :]  # (P, m, 3) m
        closest = np.einsum("pmi,pmi->pm", offsets, offsets).min(axis=-1)
        # NaN fails every comparison, so "ok" is false for a non-finite position. A non-finite
        # rotation always comes with one: p' = p + R J_l v (se3_retract) involves every entry of R and ξ.
        ok = (closest >= MIN_EPM_DISTANCE**2) & (np.einsum("pi,pi->p", position, position) <= DIVERGENCE_RADIUS**2)
        self.diverged |= ~ok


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
        self._filled = 0  # samples of the current block already in the buffers
        self._buffers = None  # the block's arrays in BatchedEKF.update's layout, made on the first sample

    @property
    def diverged(self):
        return bool(self.filter.diverged[0])

    def _new_buffers(self, n_epms):
        """Arrays for one block, filled as samples arrive (update keeps no reference, so they are reused)."""
        n = self.block
        return dict(accel=np.empty((1, n, 3)), mag=np.empty((1, n, 3)), epm_position=np.empty((n, n_epms, 3)),
                    epm_axis=np.empty((n, n_epms, 3)), mag_valid=np.empty((1, n), dtype=bool),
                    accel_valid=np.empty((1, n), dtype=bool))

    def push(self, sample):
        self.account.record(sample)
        if self._buffers is None:
            self._buffers = self._new_buffers(len(sample.epm_position))
        b, k = self._buffers, self._filled
        b["accel"][0, k], b["mag"][0, k] = sample.accel, sample.mag
        b["epm_position"][k], b["epm_axis"][k] = sample.epm_position, sample.epm_axis
        b["mag_valid"][0, k], b["accel_valid"][0, k] = not sample.mag_saturated, not sample.accel_saturated
        self._filled += 1
        if self._filled < self.block:
            return None
        self._filled = 0
        f = self.filter
        f.update(**b)
        return Estimate(t=sample.t, rotation=f.rotation[0].copy(), position=f.position[0].copy(),
                        covariance=f.covariance[0].copy())
