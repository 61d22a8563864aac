"""The paper's SE(3) extended Kalman filter (da Veiga et al., Sec. II-C), batched over poses.

State: world-from-sensor pose T and its covariance P (6, 6) in the right-perturbation
tangent ξ = [ω, v]. One update consumes a block of n samples (n EPM configurations):
h = [|B_1| … |B_n|, B_1 … B_n, G] with B_i the sensor-frame field and G the unit up
direction in the sensor frame. Prediction is the paper's static model, P ← P + Qn (the
paper uses no gyro input); the update is T ← T·Exp(K ỹ), P̄ = P − K S Kᵀ, computed in the
algebraically identical information form (P⁻¹ + Hᵀ R⁻¹ H)⁻¹ so that a block costs 6 × 6
work instead of a (4n + 3)-square solve. Covariances are the paper's Table I, from rig.toml.

``BatchedEKF`` runs many independent filters at once (one per simulated pose): numpy calls
the rig's field model for every pose and sample, then one numba kernel (compiled on first
use, cached on disk) does the rest pose by pose, in scalars where it can, on numba's threads
for batches of THREADED_POSES or more (the same numbers: each pose is computed alone);
``PaperEKF`` is the online, one-sample-at-a-time filter built on it with a batch of one.
"""

import math

import numba
import numpy as np

from factors.compiled_rows import warm_up_configuration
from magfg.core.estimate import POOR_FIT, Estimate
from magfg.core.sample import SampleAccount
from magfg.estimators.outliers import SampleScreen
from magfg.estimators.quality import QualityGate, assess_estimate, reduced_chi2, worst_sigmas

DIVERGENCE_RADIUS = 2.0  # m from the workspace centre: an estimate beyond this has diverged
MIN_EPM_DISTANCE = 0.01  # m: an estimate this close to an EPM centre has diverged
# Table I's R allows ~100 µT per field axis, 30 × the sensor noise: a converged block's innovation
# χ²/dof (by R) is ~1e-3 on noise-only data and below 0.3 under the realistic error budget; a pose
# ≥ 10 mm off gives ≥ 3 (benchmarks/bench_quality.py). Above 2 (residuals ≈ 140 µT RMS, as the
# factor graph's 1000 at 3.9 µT) the block is not explained within R. The same R makes the
# information's σ about 30 × pessimistic, so the σ limit is the paper's 5 mm tolerance itself.
EKF_GATE = QualityGate(max_reduced_chi2=2.0, max_position_sigma=5e-3)
# Batches of at least this many poses run on numba's threads (``_update_kernel_threads``, the same numbers;
# numba.set_num_threads(1) keeps them on one, as the studies' workers do); smaller ones, such as a study
# chunk's or the online filter's, on the calling thread.
THREADED_POSES = 2_000
_SMALL_ANGLE = 1e-8  # rad; below this the retraction's coefficients use their Taylor series (as factors.lie)


def paper_covariances(ekf_params):
    """P0 (6, 6) and Qn (6, 6) in tangent order [ω, v], and per-row R for field norm and field."""
    p0 = np.diag([ekf_params.p0_orientation] * 3 + [ekf_params.p0_position] * 3)
    qn = np.diag([ekf_params.qn_orientation] * 3 + [ekf_params.qn_position] * 3)
    return p0, qn


@numba.njit(cache=True, error_model="numpy", inline="always")
def _accumulate(information, gradient, H, residual, weight, rows, WH):
    """Add ``rows`` rows of H (4, 6) with residuals ỹ and weights R⁻¹ (4,): Λ += Hᵀ W H (upper
    triangle), g += Hᵀ W ỹ. Returns their χ² terms Σ w ỹ². WH (4, 6) is scratch.

    Each entry of Λ takes the rows' sum in one go, one memory update per entry and call; the
    products w·H[r, a] are formed once per row and column (into WH) and reused for every entry."""
    chi2 = 0.0
    for r in range(rows):
        chi2 += weight[r] * residual[r] * residual[r]
        for a in range(6):
            WH[r, a] = weight[r] * H[r, a]
    for a in range(6):
        t = 0.0
        for r in range(rows):
            t += WH[r, a] * residual[r]
        gradient[a] += t
        for b in range(a, 6):
            t = 0.0
            for r in range(rows):
                t += WH[r, a] * H[r, b]
            information[a, b] += t
    return chi2


@numba.njit(cache=True, error_model="numpy")
def _cholesky(A, L):
    """Lower-triangular L (6, 6) with L Lᵀ = A for a symmetric positive definite A (NaN if it is not)."""
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = math.sqrt(s) if s > 0.0 else np.nan
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
        for i in range(j):
            L[i, j] = 0.0


@numba.njit(cache=True, error_model="numpy")
def _posterior(prior, information, posterior, L, M, C, X):
    """(prior⁻¹ + Λ)⁻¹ into ``posterior`` as X Xᵀ, X = L C⁻ᵀ, with L Lᵀ = prior and C Cᵀ = I + Lᵀ Λ L.

    I + Lᵀ Λ L has eigenvalues ≥ 1, so no ill-conditioned matrix is inverted, and X Xᵀ is
    symmetric to the last bit. ``information`` holds Λ's upper triangle; L, M, C, X are scratch.
    """
    _cholesky(prior, L)
    for i in range(6):  # X = Λ L (Λ from its upper triangle)
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += (information[i, k] if i <= k else information[k, i]) * L[k, j]
            X[i, j] = s
    for i in range(6):  # M = I + Lᵀ X, filled symmetric
        for j in range(i, 6):
            s = 0.0
            for k in range(i, 6):  # L[k, i] = 0 for k < i
                s += L[k, i] * X[k, j]
            M[i, j] = M[j, i] = s + (1.0 if i == j else 0.0)
    _cholesky(M, C)
    for i in range(6):  # row i of X: solve C xᵢ = (row i of L) by forward substitution, so X Cᵀ = L
        for j in range(6):
            s = L[i, j]
            for k in range(j):
                s -= C[j, k] * X[i, k]
            X[i, j] = s / C[j, j]
    for i in range(6):
        for j in range(i, 6):
            s = 0.0
            for k in range(6):
                s += X[i, k] * X[j, k]
            posterior[i, j] = posterior[j, i] = s


@numba.njit(cache=True, error_model="numpy")
def _retract(R, p, xi, R_out, p_out, W, RJ):
    """T·Exp(ξ) as ``factors.lie.se3_retract``: R' = R + R J_l W, p' = p + R J_l v, W = [ω]×."""
    w0, w1, w2 = xi[0], xi[1], xi[2]
    theta2 = w0 * w0 + w1 * w1 + w2 * w2
    theta = math.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        b, c = 0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0
    else:
        b, c = (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)
    W[0, 0], W[0, 1], W[0, 2] = 0.0, -w2, w1
    W[1, 0], W[1, 1], W[1, 2] = w2, 0.0, -w0
    W[2, 0], W[2, 1], W[2, 2] = -w1, w0, 0.0
    for i in range(3):  # R J_l = R (I + b W + c W²)
        for j in range(3):
            s = R[i, j]
            for k in range(3):
                wk = b * W[k, j]
                for l in range(3):
                    wk += c * W[k, l] * W[l, j]
                s += R[i, k] * wk
            RJ[i, j] = s
    for i in range(3):
        s = p[i]
        for j in range(3):
            t = R[i, j]
            for k in range(3):
                t += RJ[i, k] * W[k, j]
            R_out[i, j] = t
            s += RJ[i, j] * xi[3 + j]
        p_out[i] = s


@numba.njit(cache=True, error_model="numpy", inline="always")
def _hat_rows(H, x, first):
    """Rows first … first + 2, columns 0-2 of H: [x]×, the ∂/∂ω of Rᵀ y for x = Rᵀ y."""
    H[first, 0], H[first, 1], H[first, 2] = 0.0, -x[2], x[1]
    H[first + 1, 0], H[first + 1, 1], H[first + 1, 2] = x[2], 0.0, -x[0]
    H[first + 2, 0], H[first + 2, 1], H[first + 2, 2] = -x[1], x[0], 0.0


@numba.njit(cache=True, error_model="numpy", inline="always")
def _dot(x0, x1, x2, y):
    """x0 y[0] + x1 y[1] + x2 y[2], summed in that order."""
    return x0 * y[0] + x1 * y[1] + x2 * y[2]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _transpose_times(r, x0, x1, x2):
    """Rᵀ x for R given row-major as a 9-tuple r: component i is R[0, i] x0 + R[1, i] x1 + R[2, i] x2."""
    return (r[0] * x0 + r[3] * x1 + r[6] * x2, r[1] * x0 + r[4] * x1 + r[7] * x2, r[2] * x0 + r[5] * x1 + r[8] * x2)


@numba.njit(cache=True, error_model="numpy")
def _update_poses(first, last, rotation, position, covariance, diverged, process_noise, field_world, gradient_world,
                  accel, mag, mag_valid, accel_valid, up_world, sample_weights, gravity_weights, last_epm_position,
                  new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged):
    """Poses first … last − 1 of ``_update_kernel``, written into its outputs (made by ``_outputs``)."""
    n = mag.shape[1]
    information, prior, gradient = np.empty((6, 6)), np.empty((6, 6)), np.empty(6)
    L, M, C, X = np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    R = np.empty((3, 3))
    H, residual = np.empty((4, 6)), np.empty(4)  # one sample's rows of H (or the gravity block's 3) and ỹ
    WH = np.empty((4, 6))  # R⁻¹ H, scratch of _accumulate
    step, W, RJ = np.empty(6), np.empty((3, 3)), np.empty((3, 3))
    for p in range(first, last):
        active = not diverged[p]
        for i in range(3):
            for j in range(3):
                R[i, j] = rotation[p, i, j] if active else (1.0 if i == j else 0.0)
        r = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])  # R, row-major
        information[:] = 0.0
        gradient[:] = 0.0
        total = 0.0
        for s in range(n):
            if not mag_valid[p, s]:
                continue
            rows[p] += 4
            b = _transpose_times(r, field_world[p, s, 0], field_world[p, s, 1], field_world[p, s, 2])  # Rᵀ f
            norm = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
            m0, m1, m2 = mag[p, s, 0], mag[p, s, 1], mag[p, s, 2]
            H[0, 0] = H[0, 1] = H[0, 2] = 0.0  # |B|: ∂/∂ω = 0, ∂/∂v = b̂ᵀ Gs
            _hat_rows(H, b, 1)  # B: ∂/∂ω = [b]×, ∂/∂v = Gs
            for j in range(3):  # column j of Gs = Rᵀ G R, the gradient in the sensor frame, from G R's
                column = (r[j], r[3 + j], r[6 + j])
                G_column = (_dot(gradient_world[p, s, 0, 0], gradient_world[p, s, 0, 1], gradient_world[p, s, 0, 2], column),
                            _dot(gradient_world[p, s, 1, 0], gradient_world[p, s, 1, 1], gradient_world[p, s, 1, 2], column),
                            _dot(gradient_world[p, s, 2, 0], gradient_world[p, s, 2, 1], gradient_world[p, s, 2, 2], column))
                Gs = _transpose_times(r, G_column[0], G_column[1], G_column[2])
                H[0, 3 + j] = _dot(b[0], b[1], b[2], Gs) / norm
                H[1, 3 + j], H[2, 3 + j], H[3, 3 + j] = Gs
            residual[0] = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2) - norm
            residual[1], residual[2], residual[3] = m0 - b[0], m1 - b[1], m2 - b[2]
            total += _accumulate(information, gradient, H, residual, sample_weights, 4, WH)
        g0 = g1 = g2 = 0.0  # the gravity block: Σ of the valid accelerometer samples, normalized
        for s in range(n):
            if accel_valid[p, s]:
                g0 += accel[p, s, 0]
                g1 += accel[p, s, 1]
                g2 += accel[p, s, 2]
        g_norm = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        if g_norm > 0.0:
            rows[p] += 3
            u = _transpose_times(r, up_world[0], up_world[1], up_world[2])  # Rᵀ up
            _hat_rows(H, u, 0)  # G: ∂/∂ω = [u]×, ∂/∂v = 0
            for i in range(3):
                H[i, 3] = H[i, 4] = H[i, 5] = 0.0
            residual[0], residual[1], residual[2] = g0 / g_norm - u[0], g1 / g_norm - u[1], g2 / g_norm - u[2]
            total += _accumulate(information, gradient, H, residual, gravity_weights, 3, WH)
        chi2[p] = total
        for i in range(6):
            for j in range(i, 6):
                block_information[p, i, j] = block_information[p, j, i] = information[i, j]
        if not active:
            new_rotation[p], new_position[p], new_covariance[p] = rotation[p], position[p], covariance[p]
            continue
        for i in range(6):
            for j in range(6):
                prior[i, j] = covariance[p, i, j] + process_noise[i, j]
        _posterior(prior, information, new_covariance[p], L, M, C, X)
        for i in range(6):  # K ỹ = P̄ HᵀR⁻¹ỹ
            s = 0.0
            for j in range(6):
                s += new_covariance[p, i, j] * gradient[j]
            step[i] = s
        _retract(R, position[p], step, new_rotation[p], new_position[p], W, RJ)
        x = new_position[p]
        epms = last_epm_position[p if last_epm_position.shape[0] > 1 else 0]
        closest = np.inf
        for j in range(epms.shape[0]):
            d0, d1, d2 = x[0] - epms[j, 0], x[1] - epms[j, 1], x[2] - epms[j, 2]
            closest = min(closest, d0 * d0 + d1 * d1 + d2 * d2)
        if not (closest >= MIN_EPM_DISTANCE**2 and x[0] * x[0] + x[1] * x[1] + x[2] * x[2] <= DIVERGENCE_RADIUS**2):
            new_diverged[p] = True


@numba.njit(cache=True)
def _outputs(rotation, position, covariance, diverged):
    """The update's output arrays for P poses (see ``_update_kernel``); ``rows`` zeroed, ``diverged`` copied."""
    n_poses = rotation.shape[0]
    return (np.empty_like(rotation), np.empty_like(position), np.empty_like(covariance), np.empty(n_poses),
            np.zeros(n_poses, dtype=np.int64), np.empty_like(covariance), diverged.copy())


@numba.njit(cache=True, error_model="numpy")
def _update_kernel(rotation, position, covariance, diverged, process_noise, field_world, gradient_world, accel, mag,
                   mag_valid, accel_valid, up_world, sample_weights, gravity_weights, last_epm_position):
    """The update of ``BatchedEKF.update`` after the field model, pose by pose.

    rotation (P, 3, 3), position (P, 3) m, covariance (P, 6, 6); diverged (P,) bool: frozen
    poses are evaluated at R = I (their field was taken at a stand-in position) and keep
    their state. field_world (P, n, 3) T and gradient_world (P, n, 3, 3) T/m at the
    estimate; accel (P, n, 3) m/s², mag (P, n, 3) T, sensor frame; valid masks (P, n);
    up_world (3,); weights R⁻¹ of [|B|, B_x, B_y, B_z] (4,) and of [G_x, G_y, G_z] (3,);
    last_epm_position (1 or P, m, 3) m, the EPM centres at the block's last sample.
    Returns the new rotation, position and covariance, the innovation χ² ỹᵀR⁻¹ỹ and its
    row count (P,), the block's own information HᵀR⁻¹H (P, 6, 6), and ``diverged`` with the
    poses added whose new position is non-finite, beyond DIVERGENCE_RADIUS of the centre or
    within MIN_EPM_DISTANCE of an EPM (NaN fails every comparison, and a non-finite rotation
    always comes with a non-finite position: p' = p + R J_l v involves every entry of R and ξ).
    """
    new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged = _outputs(
        rotation, position, covariance, diverged)
    _update_poses(0, rotation.shape[0], rotation, position, covariance, diverged, process_noise, field_world,
                  gradient_world, accel, mag, mag_valid, accel_valid, up_world, sample_weights, gravity_weights,
                  last_epm_position, new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged)
    return new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged


@numba.njit(cache=True, error_model="numpy", parallel=True)
def _update_kernel_threads(rotation, position, covariance, diverged, process_noise, field_world, gradient_world, accel,
                           mag, mag_valid, accel_valid, up_world, sample_weights, gravity_weights, last_epm_position,
                           slices):
    """``_update_kernel`` on numba's threads, which take the poses in ``slices`` contiguous slices: the
    same numbers to the bit (every pose is computed alone, by the same code)."""
    new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged = _outputs(
        rotation, position, covariance, diverged)
    n_poses = rotation.shape[0]
    slices = min(n_poses, slices)
    for k in numba.prange(slices):
        _update_poses(k * n_poses // slices, (k + 1) * n_poses // slices, rotation, position, covariance, diverged,
                      process_noise, field_world, gradient_world, accel, mag, mag_valid, accel_valid, up_world,
                      sample_weights, gravity_weights, last_epm_position, new_rotation, new_position, new_covariance,
                      chi2, rows, block_information, new_diverged)
    return new_rotation, new_position, new_covariance, chi2, rows, block_information, new_diverged


class BatchedEKF:
    """P independent paper EKFs advanced together; all arrays carry a leading pose axis.

    rotation (P, 3, 3), position (P, 3) m, covariance (P, 6, 6). ``diverged`` (P,) marks
    filters whose estimate left the plausible region; they are frozen, not updated.
    """

    def __init__(self, rig, n_poses, epm_moment, rotation=None, position=None):
        self.rig = rig
        self.field_model = rig.field_model
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        p0, self.process_noise = paper_covariances(rig.ekf)
        self.rotation = np.broadcast_to(np.eye(3) if rotation is None else rotation, (n_poses, 3, 3)).copy()
        self.position = np.broadcast_to(np.zeros(3) if position is None else position, (n_poses, 3)).copy()
        self.covariance = np.broadcast_to(p0, (n_poses, 6, 6)).copy()
        self.diverged = np.zeros(n_poses, dtype=bool)
        # The last update's fit: the innovation χ² ỹᵀR⁻¹ỹ, its row count and the block's own
        # information HᵀR⁻¹H, for the quality check of its estimates (see ``update``).
        self.innovation_chi2 = np.full(n_poses, np.nan)
        self.innovation_rows = np.zeros(n_poses, dtype=int)
        self.block_information = np.zeros((n_poses, 6, 6))
        self.up_world = np.ascontiguousarray(rig.up_world, dtype=float)
        # Information weights R⁻¹ (1/T², and 1 for the unit up direction) of one sample's rows
        # [field norm, field x, y, z] and of the gravity rows [up x, y, z].
        self._sample_weights = np.concatenate([[1.0 / rig.ekf.r_field_norm], 1.0 / np.asarray(rig.ekf.r_field, dtype=float)])
        self._gravity_weights = np.full(3, 1.0 / rig.ekf.r_gravity)

    def update(self, accel, mag, epm_position, epm_axis, mag_valid=None, accel_valid=None):
        """One prediction + update on a block of n samples for every pose.

        accel (P, n, 3) m/s² and mag (P, n, 3) T, sensor frame; epm_position (n, m, 3) or
        (P, n, m, 3) m and epm_axis likewise, world frame. ``mag_valid`` / ``accel_valid``
        (P, n) bool exclude samples (e.g. saturated): their rows are left out of h.

        The innovation χ² (``innovation_chi2``) is ỹᵀR⁻¹ỹ at the predicted pose, normalized by
        R alone: does the predicted pose explain the block within the measurement noise? (By
        S = H P Hᵀ + R it would also allow the paper's large orientation Qn, ~1.8° per step,
        i.e. hundreds of µT at mT fields: too loose to tell a pose 30 mm off.)
        """
        n_poses, n = mag.shape[:2]
        mag_valid = np.ones((n_poses, n), dtype=bool) if mag_valid is None else np.asarray(mag_valid, dtype=bool)
        accel_valid = np.ones((n_poses, n), dtype=bool) if accel_valid is None else np.asarray(accel_valid, dtype=bool)
        # Frozen (diverged) filters are evaluated at a harmless stand-in position, then left unchanged;
        # filters whose new estimate left the plausible region are frozen from now on.
        diverged = self.diverged
        position = np.where(diverged[:, None], 0.0, self.position) if diverged.any() else self.position
        field_world, gradient_world = self.field_model(position[:, None, :], epm_position, epm_axis,
                                                       self.epm_moment)  # (P, n, 3) T, (P, n, 3, 3) T/m
        epm_position = np.asarray(epm_position, dtype=float)
        last_epm_position = epm_position[..., -1, :, :].reshape(-1, *epm_position.shape[-2:])  # (1 or P, m, 3)
        c = np.ascontiguousarray
        arguments = (c(self.rotation), c(self.position), c(self.covariance), c(diverged, dtype=bool), self.process_noise,
                     c(field_world), c(gradient_world), c(accel, dtype=float), c(mag, dtype=float), c(mag_valid),
                     c(accel_valid), self.up_world, self._sample_weights, self._gravity_weights, c(last_epm_position))
        threads = numba.get_num_threads() if n_poses >= THREADED_POSES else 1
        if threads > 1:
            with numba.parallel_chunksize(1):  # slices handed out one at a time, to whichever thread is free
                outputs = _update_kernel_threads(*arguments, 8 * threads)
        else:
            outputs = _update_kernel(*arguments)
        (self.rotation, self.position, self.covariance, self.innovation_chi2, self.innovation_rows,
         self.block_information, self.diverged) = outputs


def _compile_kernel(rig, epm_moment):
    """One update of a throwaway filter on a dummy one-sample block, so that the numba kernel's
    compilation (seconds, on the first run after an install; cached on disk after it) happens when
    an online filter is built and not in the first block of a live session."""
    far, axis = warm_up_configuration(len(epm_moment))
    BatchedEKF(rig, 1, epm_moment).update(np.array([[[0.0, 0.0, 9.81]]]), np.full((1, 1, 3), 1e-6), far, axis)
    worst_sigmas(np.eye(6), EKF_GATE)  # every block's estimate is judged


class PaperEKF:
    """The paper's EKF, online: push samples one at a time, get an estimate per block.

    A block is ``block`` consecutive samples (default: the rig's n = 20). Saturated
    readings and outliers (``magfg.estimators.outliers``) inside a block are excluded from
    the update (zero weight, the paper's mathematics unchanged) and counted as dropped.
    Starts at T0 = I with the paper's P0 unless told otherwise.

    Every block's estimate is judged (``magfg.estimators.quality``, ``EKF_GATE``): the
    update's innovation χ² (ỹᵀR⁻¹ỹ over the block's rows, see ``BatchedEKF.update``;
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
        _compile_kernel(rig, self.filter.epm_moment)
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
