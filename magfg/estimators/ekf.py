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

from factors.lie import hat, se3_retract
from magfg.core.estimate import POOR_FIT, Estimate
from magfg.core.sample import SampleAccount
from magfg.estimators.outliers import SampleScreen
from magfg.estimators.quality import QualityGate, assess_estimate, reduced_chi2

DIVERGENCE_RADIUS = 2.0  # m from the workspace centre: an estimate beyond this has diverged
MIN_EPM_DISTANCE = 0.01  # m: an estimate this close to an EPM centre has diverged
# Table I's R allows ~100 µT per field axis, 30 × the sensor noise: a converged block's innovation
# χ²/dof (by R) is ~1e-3 on noise-only data and below 0.3 under the realistic error budget; a pose
# ≥ 10 mm off gives ≥ 3 (benchmarks/bench_quality.py). Above 2 (residuals ≈ 140 µT RMS, as the
# factor graph's 1000 at 3.9 µT) the block is not explained within R. The same R makes the
# information's σ about 30 × pessimistic, so the σ limit is the paper's 5 mm tolerance itself.
EKF_GATE = QualityGate(max_reduced_chi2=2.0, max_position_sigma=5e-3)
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
        # The last update's fit (see ``_record_fit``), for the quality check of its estimates.
        self.innovation_chi2 = np.full(n_poses, np.nan)
        self.innovation_rows = np.zeros(n_poses, dtype=int)
        self.block_information = np.zeros((n_poses, 6, 6))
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
        field_world, gradient_world = self.rig.field_model(position[:, None, :], epm_position, epm_axis,
                                                           self.epm_moment)  # (P, n, 3) T, (P, n, 3, 3) T/m
        field = field_world @ R  # sensor frame, Rᵀ B (rows)
        gradient = (gradient_world.reshape(n_poses, n, 9) @ _congruence(R)).reshape(n_poses, n, 3, 3)  # Rᵀ (dB/dp) R
        Hy, weight = self._rows(R, field, gradient, accel, mag, mag_valid, accel_valid)
        posterior, step, information = self._information_step(Hy, weight)
        self._record_fit(Hy, weight, information)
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
        return posterior, (posterior @ information[..., 6:])[..., 0], information

    def _record_fit(self, Hy, weight, information):
        """Keep the update's fit: innovation χ², its row count and the block's own information HᵀR⁻¹H.

        The innovation ỹ (the block's misfit at the predicted pose) is normalized by R alone,
        ỹᵀR⁻¹ỹ: does the predicted pose explain the block within the measurement noise? (By
        S = H P Hᵀ + R it would also allow the paper's large orientation Qn, ~1.8° per step,
        i.e. hundreds of µT at mT fields: too loose to tell a pose 30 mm off.)
        """
        innovation = Hy[..., 6]
        self.innovation_chi2 = np.einsum("pr,pr->p", weight[..., 0], innovation * innovation)
        self.innovation_rows = np.count_nonzero(weight[..., 0], axis=-1)
        self.block_information = information[..., :6]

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
    readings and outliers (``magfg.estimators.outliers``) inside a block are excluded from
    the update (zero weight, the paper's mathematics unchanged) and counted as dropped.
    Starts at T0 = I with the paper's P0 unless told otherwise.

    Every block's estimate is judged (``magfg.estimators.quality``, ``EKF_GATE``): the
    update's innovation χ² (ỹᵀR⁻¹ỹ over the block's rows, see ``BatchedEKF._record_fit``;
    early estimates from T0 = I fail it, rightly), and the information of the block
    itself (HᵀR⁻¹H) plus what earlier well-fitting blocks gave, carried through the
    process noise Qn (the filter's own P also holds P0 and every update, right or wrong,
    so it is no evidence). A block with no usable field reading still yields an estimate,
    marked ``no_data`` (or ``outlier_rejected``): the filter's pose, carried, not measured.
    A filter that diverged (frozen) yields ``poor_fit`` estimates.
    """

    def __init__(self, rig, epm_moment, block=None, rotation=None, position=None, gate=None):
        self.block = rig.block if block is None else int(block)
        if self.block < 1:
            raise ValueError(f"block must be at least 1 sample, got {self.block}")
        self.filter = BatchedEKF(rig, 1, epm_moment, rotation, position)
        self.gate = gate or EKF_GATE
        self.account = SampleAccount()
        self.screen = SampleScreen(rig)
        self._process_information = np.linalg.inv(self.filter.process_noise)
        self._vetted = np.zeros((6, 6))  # information of the well-fitting blocks so far, 1/rad², 1/m²
        self._filled = 0  # samples of the current block already in the buffers
        self._buffers = None  # the block's arrays in BatchedEKF.update's layout, made on the first sample
        self._dropped = {}  # reason -> samples of the current block whose field was left out
        self._last_epm = None  # EPM pose of the last usable sample: a finite stand-in for rejected ones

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
        verdict = self.screen.check(sample)
        self.account.record(sample, verdict)
        if self._buffers is None:
            n_epms = len(sample.epm_position)
            self._buffers = self._new_buffers(n_epms)
            self._last_epm = (np.full((n_epms, 3), 1e3), np.tile([0.0, 0.0, 1.0], (n_epms, 1)))
        b, k = self._buffers, self._filled
        field_ok, accel_ok = verdict.field is None, verdict.accel is None
        if field_ok:
            self._last_epm = (sample.epm_position, sample.epm_axis)
        else:
            self._dropped[verdict.field] = self._dropped.get(verdict.field, 0) + 1
        # Left-out readings get zero weight; finite stand-ins keep NaN out of the products.
        b["accel"][0, k] = sample.accel if accel_ok else 0.0
        b["mag"][0, k] = sample.mag if field_ok else 0.0
        b["epm_position"][k], b["epm_axis"][k] = self._last_epm
        b["mag_valid"][0, k], b["accel_valid"][0, k] = field_ok, accel_ok
        self._filled += 1
        if self._filled < self.block:
            return None
        self._filled = 0
        f = self.filter
        f.update(**b)
        quality, reason = self._judge(int(np.count_nonzero(b["mag_valid"])))
        self._dropped = {}
        return Estimate(t=sample.t, rotation=f.rotation[0].copy(), position=f.position[0].copy(),
                        covariance=f.covariance[0].copy(), quality=quality, reason=reason)

    def _judge(self, configurations):
        """(quality, reason) of the update just made; folds a well-fitting block into the vetted information."""
        f = self.filter
        # Information after the prediction: (Λ⁻¹ + Qn)⁻¹ = Λ − Λ (Λ + Qn⁻¹)⁻¹ Λ, defined for a singular Λ.
        vetted = self._vetted
        predicted = vetted - vetted @ np.linalg.solve(vetted + self._process_information, vetted)
        information = predicted + f.block_information[0]
        chi2, rows = float(f.innovation_chi2[0]), int(f.innovation_rows[0])
        fits = configurations > 0 and np.isfinite(chi2) and reduced_chi2(chi2, rows) <= self.gate.max_reduced_chi2
        self._vetted = 0.5 * (information + information.T) if fits else predicted
        if self.diverged:
            return POOR_FIT, "the filter diverged (left the plausible region) and is frozen"
        return assess_estimate(chi2, rows, information, configurations, self._dropped, self.gate)
