"""Motion models of the fixed-lag smoother: each magnetic sample at its own pose.

Design: one key per block (pose x_k, world-frame velocity v_k, with "imu" also the IMU bias b_k),
at the time t_k of the block's last sample, joined to the previous block's keys by GTSAM's own
factors (``CombinedImuFactor`` with "imu"; with "constant_velocity" a ``BetweenFactorVector3``
velocity random walk and ``constant_velocity_factor``). A key per sample instead would multiply the
graph by the block size (20) and iSAM2's cost with it, while over one block (0.4 s) the IMU predicts
the pose to well under the field's noise (benchmarks/bench_imu.py: 0.7 mm after 1 s with the bias
known), so the in-block poses are predicted from the block key rather than estimated:

    sample i at τᵢ = t_k − tᵢ ≥ 0 before the key:  Rᵢ = R_k Dᵢ,  pᵢ = p_k − v_k τᵢ + ½ g τᵢ² + R_k cᵢ

with Dᵢ = ΔR_{ik}ᵀ and cᵢ = Dᵢ (Δv_{ik} τᵢ − Δp_{ik}) from the readings preintegrated from tᵢ to t_k
(GTSAM's ΔR, Δv, Δp convention: p_k = pᵢ + vᵢτ + ½gτ² + Rᵢ Δp_{ik}), about the bias estimate at the
time the block is added. The gyro bias matters more than its turn suggests: 0.3 °/s over 0.8 s turns
Dᵢ by 4 mrad but leaks gravity into the integrated specific force, moving cᵢ by about g δb τ³/6 = 4 mm,
tens of µT. So the rows follow the gyro bias to first order (``gyro_bias_sensitivity``): in the smoother
the chain's bias key, in a moving search window a bias key of its own with the turn-on bias as prior.
In the smoother they follow the chain's accelerometer bias too (``accel_bias_sensitivity``): its error
δb moves cᵢ by about ½ δb τᵢ², alike in every block of the lag, where it looks like an acceleration.
(In the search window a key for it, under the budget's prior, made the fixes no better: tried on the
moving benchmark's late fixes, they came 0.4–1.2 s later.)
Without a gyro ("constant_velocity"): Dᵢ = I, cᵢ = 0 and no gravity term, pᵢ = p_k − v_k τᵢ.
``moving_block_factor`` evaluates every sample's field at its pose, its Jacobian chained to the
key's pose (right perturbation, as ``factors.models``) and velocity.

Rest detection (``RestDetector``): over the latest ``REST_WINDOW`` samples (at least a block), the mean gyro reading minus the bias estimate is
compared with its noise (σ_g/√n per axis, plus the bias' own uncertainty) and the accelerometer's
scatter with its white noise (χ² of the deviations from the block mean, 3(n − 1) degrees of
freedom). Both thresholds are the 99.9 % quantiles, so a sensor at rest is called moving in about
1 block of 500 per test; 20 °/s is ~70 σ of the gyro test, a 10 mm/s path's changing tilt or
acceleration far beyond the accelerometer's.
"""

import gtsam
import numba
import numpy as np
from scipy.stats import chi2

from factors.compiled_rows import kernel_spec, mat3_into, raise_for_status, so3_exp_into, summed_field_gradient
from factors.gtsam_factors import LastLinearization, _fill_jacobian, pose_point
from factors.lie import hat
from factors.models import field_in_sensor
from magfg.estimators.blocks import Block

MOTION_MODELS = ("auto", "imu", "constant_velocity", "random_walk")
REST_QUANTILE = 0.999  # of both rest tests
REST_WINDOW = 20  # samples (0.4 s at 50 Hz) the rest tests look at
REST_GYRO_BIAS_SIGMA = np.radians(0.05)  # rad/s: what remains of the gyro bias once estimated
REST_PROCESS_NOISE_SCALE = 1e-4  # × the random walk's position variance between two keys (blocks) at rest


def resolve_motion_model(name, has_gyro, block_samples):
    """The model a smoother runs: "auto" is "imu" with gyro readings and blocks of at least two
    samples (the IMU is integrated between a block's samples), else "constant_velocity"."""
    if name not in MOTION_MODELS:
        raise ValueError(f"unknown motion model {name!r}; choose one of {MOTION_MODELS}")
    if name == "auto":
        return "imu" if has_gyro and block_samples >= 2 else "constant_velocity"
    if name == "imu" and not has_gyro:
        raise ValueError("the imu motion model needs gyro readings; these samples have none")
    if name == "imu" and block_samples < 2:
        raise ValueError(f"the imu motion model needs blocks of at least 2 samples, got {block_samples}")
    return name


def in_block_offsets(block, gravity_world, bias=None, with_imu=True):
    """(τ (k,) s, D (k, 3, 3), c (k, 3) m, w (k, 3) m world) of the block's configurations relative
    to its key at ``block.t`` (module docstring); ``bias`` a ``ConstantBias`` subtracted from the
    readings. Without the IMU (or sample times): D = I, c = w = 0."""
    k = block.n_configurations
    tau = block.t - block.t_field
    if not with_imu or block.gyro is None or block.t_samples is None:
        return tau, np.broadcast_to(np.eye(3), (k, 3, 3)), np.zeros((k, 3)), np.zeros((k, 3))
    bias = bias or gtsam.imuBias.ConstantBias()
    D, c = _imu_offsets(np.asarray(block.t_samples, dtype=float), np.asarray(block.gyro, dtype=float),
                        np.asarray(bias.gyroscope(), dtype=float), np.asarray(block.accel - bias.accelerometer(), dtype=float),
                        np.asarray(block.field_index, dtype=np.int64), np.asarray(tau, dtype=float))
    w = 0.5 * np.asarray(gravity_world, dtype=float) * (tau ** 2)[:, None]
    return tau, D, c, w


@numba.njit(cache=True)
def _integrate_block(t, gyro, gyro_bias, accel, dR, dv, dp, step):
    """ΔR (n, 3, 3), Δv, Δp (n, 3) of the readings gyro (n, 3) rad/s minus ``gyro_bias`` (3,) and the
    bias-corrected accel (n, 3) m/s² at times t (n,) s, integrated forward from the block's first
    sample (midpoint rotation, trapezoid specific force, as magfg.estimators.imu), into the given
    arrays (``step`` (3, 3) scratch)."""
    n = t.shape[0]
    phi, later, a = np.empty(3), np.empty(3), np.empty(3)
    for i in range(3):
        for j in range(3):
            dR[0, i, j] = 1.0 if i == j else 0.0
        dv[0, i] = 0.0
        dp[0, i] = 0.0
    for j in range(n - 1):
        dt = t[j + 1] - t[j]
        for x in range(3):
            phi[x] = 0.5 * ((gyro[j, x] - gyro_bias[x]) + (gyro[j + 1, x] - gyro_bias[x])) * dt
        so3_exp_into(phi, step)
        mat3_into(dR[j], step, dR[j + 1])
        for x in range(3):
            later[x] = step[x, 0] * accel[j + 1, 0] + step[x, 1] * accel[j + 1, 1] + step[x, 2] * accel[j + 1, 2]
        for x in range(3):
            later[x] = 0.5 * (accel[j, x] + later[x])
        for x in range(3):
            a[x] = dR[j, x, 0] * later[0] + dR[j, x, 1] * later[1] + dR[j, x, 2] * later[2]
        for x in range(3):
            dp[j + 1, x] = dp[j, x] + dv[j, x] * dt + 0.5 * a[x] * dt * dt
            dv[j + 1, x] = dv[j, x] + a[x] * dt


@numba.njit(cache=True)
def _offsets_from(dR, dv, dp, field_index, tau, D, c):
    """The in-block offsets D (k, 3, 3) and c (k, 3) m (module docstring) of the configurations at
    ``field_index`` (k,), τ (k,) s before the key, from ``_integrate_block``'s ΔR, Δv, Δp."""
    n = dR.shape[0]
    v, p, v_ik, p_ik, r = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for q in range(field_index.shape[0]):
        i = field_index[q]
        for x in range(3):
            for y in range(3):  # D = (R_iᵀ R_n)ᵀ
                D[q, y, x] = dR[i, 0, x] * dR[n - 1, 0, y] + dR[i, 1, x] * dR[n - 1, 1, y] + dR[i, 2, x] * dR[n - 1, 2, y]
        for x in range(3):
            v[x] = dv[n - 1, x] - dv[i, x]
            p[x] = dp[n - 1, x] - dp[i, x] - dv[i, x] * tau[q]
        for x in range(3):  # Δv_ik, Δp_ik: R_iᵀ v, R_iᵀ p
            v_ik[x] = dR[i, 0, x] * v[0] + dR[i, 1, x] * v[1] + dR[i, 2, x] * v[2]
            p_ik[x] = dR[i, 0, x] * p[0] + dR[i, 1, x] * p[1] + dR[i, 2, x] * p[2]
        for x in range(3):
            r[x] = v_ik[x] * tau[q] - p_ik[x]
        for x in range(3):
            c[q, x] = D[q, x, 0] * r[0] + D[q, x, 1] * r[1] + D[q, x, 2] * r[2]


@numba.njit(cache=True)
def _imu_offsets(t, gyro, gyro_bias, accel, field_index, tau):
    """D (k, 3, 3) and c (k, 3) m of the in-block offsets (module docstring) from the block's readings
    gyro (n, 3) rad/s minus ``gyro_bias`` (3,) and bias-corrected accel (n, 3) m/s² at times t (n,) s."""
    n, k = t.shape[0], field_index.shape[0]
    dR, dv, dp = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3))
    _integrate_block(t, gyro, gyro_bias, accel, dR, dv, dp, np.empty((3, 3)))
    D, c = np.empty((k, 3, 3)), np.empty((k, 3))
    _offsets_from(dR, dv, dp, field_index, tau, D, c)
    return D, c


GYRO_BIAS_STEP = 1e-4  # rad/s: the central difference of ``gyro_bias_sensitivity``


def gyro_bias_sensitivity(block, bias=None):
    """How the block's in-block offsets move with the gyro bias under them: S_rot (k, 3, 3), the
    change of Dᵢ as a rotation vector φᵢ (Dᵢ → Exp(φᵢ) Dᵢ, key frame) per rad/s of bias (sensor
    frame), and S_pos (k, 3, 3) m/(rad/s), the change of cᵢ; central differences of
    ``in_block_offsets`` about ``bias`` (one compiled kernel runs the six integrations). A gyro bias
    error leaks gravity into the integrated specific force, so cᵢ moves by about g δb τᵢ³/6 (4 mm at
    0.3 °/s over 0.8 s), Dᵢ by δb τᵢ (the offsets' gravity term w does not depend on the bias)."""
    bias = bias or gtsam.imuBias.ConstantBias()
    tau = block.t - block.t_field
    return _bias_sensitivity(np.asarray(block.t_samples, dtype=float), np.asarray(block.gyro, dtype=float),
                             np.asarray(bias.gyroscope(), dtype=float),
                             np.asarray(block.accel - bias.accelerometer(), dtype=float),
                             np.asarray(block.field_index, dtype=np.int64), np.asarray(tau, dtype=float),
                             GYRO_BIAS_STEP)


@numba.njit(cache=True)
def _bias_sensitivity(t, gyro, gyro_bias, accel, field_index, tau, h):
    """``gyro_bias_sensitivity``'s S_rot, S_pos from the raw gyro readings (n, 3) rad/s, the bias
    estimate (3,) rad/s and the bias-corrected accel (n, 3) m/s²: the offsets at the bias ± h along
    each axis (readings minus (bias ± h), as ``in_block_offsets`` subtracts a bias), in one set of
    scratch arrays."""
    n, k = t.shape[0], field_index.shape[0]
    dR, dv, dp, step = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((3, 3))
    D_plus, D_minus, c_plus, c_minus = np.empty((k, 3, 3)), np.empty((k, 3, 3)), np.empty((k, 3)), np.empty((k, 3))
    S_rot, S_pos = np.empty((k, 3, 3)), np.empty((k, 3, 3))
    plus, minus, M = np.empty(3), np.empty(3), np.empty((3, 3))
    for j in range(3):
        plus[:] = gyro_bias
        minus[:] = gyro_bias
        plus[j] = gyro_bias[j] + h
        minus[j] = gyro_bias[j] - h
        _integrate_block(t, gyro, plus, accel, dR, dv, dp, step)
        _offsets_from(dR, dv, dp, field_index, tau, D_plus, c_plus)
        _integrate_block(t, gyro, minus, accel, dR, dv, dp, step)
        _offsets_from(dR, dv, dp, field_index, tau, D_minus, c_minus)
        for q in range(k):
            for x in range(3):  # M = D₊ D₋ᵀ, a turn of 2h rad: its log is vee(M − Mᵀ)/2 to 1e-8
                for y in range(3):
                    M[x, y] = D_plus[q, x, 0] * D_minus[q, y, 0] + D_plus[q, x, 1] * D_minus[q, y, 1] \
                        + D_plus[q, x, 2] * D_minus[q, y, 2]
            S_rot[q, 0, j] = (M[2, 1] - M[1, 2]) / (4 * h)
            S_rot[q, 1, j] = (M[0, 2] - M[2, 0]) / (4 * h)
            S_rot[q, 2, j] = (M[1, 0] - M[0, 1]) / (4 * h)
            for a in range(3):
                S_pos[q, a, j] = (c_plus[q, a] - c_minus[q, a]) / (2 * h)
    return S_rot, S_pos


def accel_bias_sensitivity(block, bias=None):
    """S_acc (k, 3, 3): how the block's in-block offsets cᵢ (m, key frame) move with the accelerometer
    bias under them (per m/s², sensor frame), about ``bias``'s gyroscope part. cᵢ is linear in the
    bias-corrected specific force, so this is exact: −cᵢ of a constant unit reading along each axis.
    A bias error of δb moves cᵢ by about ½ δb τᵢ²: a small shift per block, but the same in every
    block of the lag, where it looks like an acceleration; with offsets frozen at the bias of the
    block's insertion, the IMU chain's bias and velocity followed it, 9–13 mm off at σ 1–2 mm
    (benchmarks/bench_moving.py, runs 7 and 42 at 10 mm/s, 22 at 30 mm/s)."""
    bias = bias or gtsam.imuBias.ConstantBias()
    tau = block.t - block.t_field
    return _accel_sensitivity(np.asarray(block.t_samples, dtype=float), np.asarray(block.gyro, dtype=float),
                              np.asarray(bias.gyroscope(), dtype=float), np.asarray(block.field_index, dtype=np.int64),
                              np.asarray(tau, dtype=float))


@numba.njit(cache=True)
def _accel_sensitivity(t, gyro, gyro_bias, field_index, tau):
    """``accel_bias_sensitivity``'s S_acc from the raw gyro readings (n, 3) rad/s and the gyro bias
    estimate (3,) rad/s, in one set of scratch arrays."""
    n, k = t.shape[0], field_index.shape[0]
    dR, dv, dp, step = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((3, 3))
    unit, D, c = np.zeros((n, 3)), np.empty((k, 3, 3)), np.empty((k, 3))
    S_acc = np.empty((k, 3, 3))
    for j in range(3):
        unit[:, :] = 0.0
        unit[:, j] = 1.0
        _integrate_block(t, gyro, gyro_bias, unit, dR, dv, dp, step)
        _offsets_from(dR, dv, dp, field_index, tau, D, c)
        for q in range(k):
            for a in range(3):
                S_acc[q, a, j] = -c[q, a]
    return S_acc


def sample_poses(R, p, v, offsets):
    """World-from-sensor poses (k, 3, 3), (k, 3) of the configurations, from the key (R, p, v)."""
    tau, D, c, w = offsets
    return R @ D, p + c @ R.T - tau[:, None] * v + w


@numba.njit(cache=True)
def _moving_rows(R, p, v, tau, D, c, w, epm_position, epm_axis, epm_moment, kind, radius, length):
    """``moving_block_factor``'s predicted field (k, 3) T sensor frame, its Jacobians on the key's pose
    (k, 3, 6) and velocity (k, 3, 3), and a status code (``factors.compiled_rows``): the numbers of
    ``sample_poses`` and ``factors.models.field_in_sensor`` chained as in the factor, compiled, with
    3 × 3 scratch arrays instead of one allocation per product."""
    k = tau.shape[0]
    Ri = np.empty((k, 3, 3))
    points = np.empty((k, 3))
    for i in range(k):
        mat3_into(R, D[i], Ri[i])
        for a in range(3):
            points[i, a] = p[a] + R[a, 0] * c[i, 0] + R[a, 1] * c[i, 1] + R[a, 2] * c[i, 2] - tau[i] * v[a] + w[i, a]
    field_world, gradient_world, status = summed_field_gradient(points, epm_position, epm_axis, epm_moment,
                                                                kind, radius, length)
    field, J_pose, J_velocity = np.empty((k, 3)), np.empty((k, 3, 6)), np.empty((k, 3, 3))
    A, J_v, J_vD = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for i in range(k):
        Q, G, f = Ri[i], gradient_world[i], field_world[i]
        for x in range(3):  # the sensor-frame field Rᵢᵀ f, and A = Rᵢᵀ ∇B
            field[i, x] = Q[0, x] * f[0] + Q[1, x] * f[1] + Q[2, x] * f[2]
            for y in range(3):
                A[x, y] = Q[0, x] * G[0, y] + Q[1, x] * G[1, y] + Q[2, x] * G[2, y]
        mat3_into(A, Q, J_v)  # d/d(translation along the sample's axes)
        for x in range(3):  # J_vD = J_v Dᵢᵀ
            for y in range(3):
                J_vD[x, y] = J_v[x, 0] * D[i, y, 0] + J_v[x, 1] * D[i, y, 1] + J_v[x, 2] * D[i, y, 2]
        b0, b1, b2 = field[i, 0], field[i, 1], field[i, 2]
        S = ((0.0, -b2, b1), (b2, 0.0, -b0), (-b1, b0, 0.0))  # [Rᵢᵀ f]×
        c0, c1, c2 = c[i, 0], c[i, 1], c[i, 2]
        C = ((0.0, -c2, c1), (c2, 0.0, -c0), (-c1, c0, 0.0))  # [cᵢ]×
        for x in range(3):
            for y in range(3):
                turn = S[x][0] * D[i, y, 0] + S[x][1] * D[i, y, 1] + S[x][2] * D[i, y, 2]
                J_pose[i, x, y] = turn - (J_vD[x, 0] * C[0][y] + J_vD[x, 1] * C[1][y] + J_vD[x, 2] * C[2][y])
                J_pose[i, x, 3 + y] = J_vD[x, y]
                J_velocity[i, x, y] = -tau[i] * (J_v[x, 0] * Q[y, 0] + J_v[x, 1] * Q[y, 1] + J_v[x, 2] * Q[y, 2])
    return field, J_pose, J_velocity, status


@numba.njit(cache=True)
def _gyro_bias_rows(J_pose, c, S_rot, S_pos, out, first):
    """out[:, :, first:first + 3] = (J_ω + J_v [cᵢ]×) S_rot + J_v S_pos: the rows' Jacobian on the gyro bias (rad/s)
    from the pose Jacobian J_pose (k, 3, 6) = [J_ω, J_v] and ``gyro_bias_sensitivity``'s S (the key's
    rotation columns also move cᵢ, which a turn of Dᵢ alone does not: hence the [cᵢ]× term)."""
    M = np.empty((3, 3))
    for i in range(J_pose.shape[0]):
        c0, c1, c2 = c[i, 0], c[i, 1], c[i, 2]
        C = ((0.0, -c2, c1), (c2, 0.0, -c0), (-c1, c0, 0.0))
        for x in range(3):
            for y in range(3):
                M[x, y] = J_pose[i, x, y] + (J_pose[i, x, 3] * C[0][y] + J_pose[i, x, 4] * C[1][y]
                                             + J_pose[i, x, 5] * C[2][y])
        for x in range(3):
            for y in range(3):
                out[i, x, first + y] = (M[x, 0] * S_rot[i, 0, y] + M[x, 1] * S_rot[i, 1, y] + M[x, 2] * S_rot[i, 2, y]
                                        + J_pose[i, x, 3] * S_pos[i, 0, y] + J_pose[i, x, 4] * S_pos[i, 1, y]
                                        + J_pose[i, x, 5] * S_pos[i, 2, y])


@numba.njit(cache=True)
def _accel_bias_rows(J_pose, S_acc, out):
    """out[:, :, :3] = J_v S_acc: the rows' Jacobian on the accelerometer bias (m/s²) from the pose
    Jacobian J_pose (k, 3, 6) = [J_ω, J_v] and ``accel_bias_sensitivity``'s S_acc (a bias moves cᵢ only)."""
    for i in range(J_pose.shape[0]):
        for x in range(3):
            for y in range(3):
                out[i, x, y] = (J_pose[i, x, 3] * S_acc[i, 0, y] + J_pose[i, x, 4] * S_acc[i, 1, y]
                                + J_pose[i, x, 5] * S_acc[i, 2, y])


def compile_kernels(field_model, epm_position, epm_axis, epm_moment, gravity_world):
    """Linearize a moving-block factor once on a two-sample block (epm_position, epm_axis (m, 3)
    world, away from the origin), without IMU offsets and with them and their bias key, and put
    it to the rest test, so that numba compiles the kernels for the argument types a smoother passes,
    before any data arrive."""
    block = Block(t=0.02, mag=np.zeros((2, 3)), epm_position=np.tile(epm_position, (2, 1, 1)),
                  epm_axis=np.tile(epm_axis, (2, 1, 1)), up_sensor=None, accel_count=0, received=2,
                  t_samples=np.array([0.0, 0.02]), accel=np.tile([0.0, 0.0, 9.81], (2, 1)), gyro=np.zeros((2, 3)),
                  field_index=np.arange(2), imu_ok=True)
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3())
    values.insert(1, np.zeros(3))
    values.insert(2, gtsam.imuBias.ConstantBias())
    sensitivity = (2, *gyro_bias_sensitivity(block), gtsam.imuBias.ConstantBias(), accel_bias_sensitivity(block))
    for with_imu in (False, True):
        offsets = in_block_offsets(block, gravity_world, with_imu=with_imu)
        moving_block_factor(0, 1, block, offsets, np.asarray(epm_moment, dtype=float), gtsam.noiseModel.Unit.Create(6),
                            field_model, bias_sensitivity=sensitivity if with_imu else None).linearize(values)
    _rest_statistics(block.accel, block.gyro, np.zeros(3))


def moving_block_factor(pose_key, velocity_key, block, offsets, epm_moment, noise, field_model, rig_errors=None,
                        bias_sensitivity=None):
    """The block's field rows (3k) with configuration i at its own pose (``sample_poses``), on the
    keys (Pose3, Vector3 velocity m/s world). Field models of ``factors.compiled_rows`` run compiled.

    rig_errors: None, or (key, J_θ (3k, P)) of the graph's rig-error key (``magfg.estimators.rig_state``):
    the rows then predict field + J_θ θ, linear in θ (P,).
    bias_sensitivity: None, or (key, S_rot, S_pos, reference) with ``gyro_bias_sensitivity``'s S: the gyro
    bias δb (rad/s, sensor frame) beyond the one the offsets were integrated with turns and moves each
    configuration's pose to first order (Dᵢ → Exp(S_rot δb) Dᵢ, cᵢ → cᵢ + S_pos δb), chained through
    the rows' pose Jacobian at each linearization. reference None: the key is a Vector3 δb; else the
    ConstantBias the offsets used, and the key is the graph's ConstantBias (δb = its gyroscope − the
    reference's), so a block's offsets follow the bias the IMU chain estimates after it was added.
    With a ConstantBias, a fifth entry S_acc (``accel_bias_sensitivity``) makes them follow its
    accelerometer part too (cᵢ → cᵢ + S_acc δa, δa = its accelerometer − the reference's: exact in cᵢ,
    and the rows follow to first order through their pose Jacobian, as for the gyro bias)."""
    measured = np.array(block.mag, dtype=float)
    epm_position, epm_axis = np.array(block.epm_position, dtype=float), np.array(block.epm_axis, dtype=float)
    epm_moment = np.array(epm_moment, dtype=float)
    tau, D, c, w = (np.array(o, dtype=float, order="C") for o in offsets)
    D_T = np.swapaxes(D, -1, -2)
    rows = 3 * len(measured)
    keys = [pose_key, velocity_key]
    if rig_errors is not None:
        keys.append(rig_errors[0])
        J_rig = np.array(rig_errors[1], dtype=float)
        if J_rig.shape[0] != rows:
            raise ValueError(f"rig-error rows have shape {J_rig.shape}, expected ({rows}, P)")
    if bias_sensitivity is not None:
        keys.append(bias_sensitivity[0])
        S_rot, S_pos = (np.array(S, dtype=float) for S in bias_sensitivity[1:3])
        reference = bias_sensitivity[3] if len(bias_sensitivity) > 3 else None
        S_acc = np.array(bias_sensitivity[4], dtype=float) if len(bias_sensitivity) > 4 else None
        if S_acc is not None and reference is None:
            raise ValueError("the accelerometer-bias sensitivity needs a ConstantBias key (a reference bias)")
    spec = kernel_spec(field_model)
    last = LastLinearization()

    def bias_rows(J_pose):
        """The rows' Jacobian on the bias key's tangent, (3k, 3) for a gyro-bias Vector3, or (3k, 6) for a
        ConstantBias ([accelerometer, gyroscope], the accelerometer's columns zero without S_acc), from
        the pose Jacobian (k, 3, 6)."""
        J = np.zeros((len(J_pose), 3, 3 if reference is None else 6))
        _gyro_bias_rows(J_pose, c, S_rot, S_pos, J, J.shape[2] - 3)
        if S_acc is not None:
            _accel_bias_rows(J_pose, S_acc, J)
        return J.reshape(rows, -1)

    def bias_delta(values):
        """δb on the key's tangent: the Vector3 itself, or [accelerometer − the reference's (0 without
        S_acc), gyroscope − the reference's]."""
        if reference is None:
            return values.atVector(keys[-1])
        bias = values.atConstantBias(keys[-1])
        accel = bias.accelerometer() - reference.accelerometer() if S_acc is not None else np.zeros(3)
        return np.concatenate([accel, bias.gyroscope() - reference.gyroscope()])

    def linearized(R, p, v):
        if spec is not None:
            # fresh, writeable C-order copies: numba compiles a kernel anew for read-only or Fortran-order
            # arrays (as GTSAM returns)
            field, J_pose, J_velocity, status = _moving_rows(*(np.array(a, order="C") for a in (R, p, v)), tau, D, c,
                                                             w, epm_position, epm_axis, epm_moment, *spec)
            raise_for_status(status)
        else:
            Ri, pi = sample_poses(R, p, v, (tau, D, c, w))
            field, J = field_in_sensor(Ri, pi, epm_position, epm_axis, epm_moment, field_model)
            J_w, J_v = J[..., :3], J[..., 3:]
            J_vD = J_v @ D_T
            J_pose = np.concatenate([J_w @ D_T - J_vD @ hat(c), J_vD], axis=-1)
            J_velocity = -tau[:, None, None] * (J_v @ np.swapaxes(Ri, -1, -2))
        J_bias = None if bias_sensitivity is None else bias_rows(J_pose)
        return (field - measured).ravel(), J_pose.reshape(rows, 6), J_velocity.reshape(rows, 3), J_bias

    def error(this, values, H):
        keys = this.keys()
        R, p, pose = pose_point(values.atPose3(keys[0]))
        v = np.asarray(values.atVector(keys[1]), dtype=float)
        point = np.concatenate([pose, v])
        residual, J_pose, J_velocity, J_bias = last.at(point, lambda: linearized(R, p, v))
        linear = []  # terms linear in their keys: (rows' Jacobian on the key's tangent, key index, value)
        if rig_errors is not None:
            linear.append((J_rig, 2, values.atVector(keys[2])))
        if bias_sensitivity is not None:
            linear.append((J_bias, len(keys) - 1, bias_delta(values)))
        for J, _, value in linear:
            residual = residual + J @ value
        if H is not None:
            _fill_jacobian(H, J_pose, rows)
            _fill_jacobian(H, J_velocity, rows, 3, index=1)
            for J, index, _ in linear:
                _fill_jacobian(H, J, rows, J.shape[1], index=index)
        return residual

    return gtsam.CustomFactor(noise, keys, error)


def constant_velocity_factor(previous_pose, previous_velocity, pose, dt, sigmas):
    """Rows [Log(R_{k−1}ᵀ R_k) (rad), p_k − p_{k−1} − v_{k−1} dt (m, world)] on (x_{k−1}, v_{k−1}, x_k),
    ``sigmas`` (6,): the orientation's random walk and the position's integrated velocity noise."""
    dt = float(dt)

    velocity_jacobian = np.zeros((6, 3))
    velocity_jacobian[3:] = -dt * np.eye(3)
    last = LastLinearization()

    def linearized(Ra, pa, Rb, pb, v):
        relative = Ra.T @ Rb
        residual = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(relative)), pb - pa - dt * v])
        first, second = np.zeros((6, 6)), np.zeros((6, 6))
        first[:3, :3] = -relative.T
        first[3:, 3:] = -Ra
        second[:3, :3] = np.eye(3)
        second[3:, 3:] = Rb
        return residual, first, second

    def error(this, values, H):
        keys = this.keys()
        Ra, pa, a = pose_point(values.atPose3(keys[0]))
        Rb, pb, b = pose_point(values.atPose3(keys[1]))
        v = np.asarray(values.atVector(keys[2]), dtype=float)
        point = np.concatenate([a, b, v])
        residual, first, second = last.at(point, lambda: linearized(Ra, pa, Rb, pb, v))
        if H is not None:
            H[0], H[1], H[2] = first, second, velocity_jacobian
        return residual

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float)),
                              [previous_pose, pose, previous_velocity], error)


class RestDetector:
    """Whether a block's IMU readings say the sensor stood still (module docstring)."""

    def __init__(self, imu, quantile=REST_QUANTILE):
        self.gyro_noise, self.accel_noise = imu.gyro_noise, imu.accel_noise
        self.gyro_bias_sigma = imu.gyro_turn_on_bias / np.sqrt(3.0)
        self.quantile = quantile
        self._gyro_threshold = chi2.ppf(quantile, 3)
        self._scatter_thresholds = {}  # samples n: the accelerometer test's χ²(3(n − 1)) quantile

    def at_rest(self, accel, gyro=None, gyro_bias=None, bias_known=False):
        """True when both tests pass on the readings accel (n, 3) m/s² and gyro (n, 3) rad/s (sensor
        frame; without gyro readings only the accelerometer's); None for fewer than 2 samples.
        ``gyro_bias`` (3,) rad/s the current estimate, ``bias_known`` whether it has been estimated
        (else the turn-on spread is allowed for)."""
        accel = np.array(accel, dtype=float, order="C")
        if len(accel) < 2:
            return None
        n = len(accel)
        gyro = _NO_GYRO if gyro is None else np.array(gyro, dtype=float, order="C")
        bias = np.zeros(3) if gyro_bias is None else np.array(gyro_bias, dtype=float)
        scatter, turn = _rest_statistics(accel, gyro, bias)
        if n not in self._scatter_thresholds:
            self._scatter_thresholds[n] = chi2.ppf(self.quantile, 3 * (n - 1))
        if scatter / self.accel_noise ** 2 > self._scatter_thresholds[n]:
            return False
        if not len(gyro):
            return True
        bias_sigma = REST_GYRO_BIAS_SIGMA if bias_known else self.gyro_bias_sigma
        variance = self.gyro_noise ** 2 / n + bias_sigma ** 2
        return bool(turn / variance <= self._gyro_threshold)


_NO_GYRO = np.empty((0, 3))


@numba.njit(cache=True)
def _rest_statistics(accel, gyro, gyro_bias):
    """(Σ |accelᵢ − mean|² (m²/s⁴), |mean gyro − bias|² (rad²/s²), 0 without gyro readings) of the
    readings accel (n, 3), gyro (n, 3) or (0, 3), sensor frame."""
    n = accel.shape[0]
    mean = np.zeros(3)
    for i in range(n):
        for a in range(3):
            mean[a] += accel[i, a]
    scatter = 0.0
    for i in range(n):
        for a in range(3):
            d = accel[i, a] - mean[a] / n
            scatter += d * d
    turn = 0.0
    if gyro.shape[0]:
        for a in range(3):
            total = 0.0
            for i in range(gyro.shape[0]):
                total += gyro[i, a]
            d = total / gyro.shape[0] - gyro_bias[a]
            turn += d * d
    return scatter, turn


def imu_testable(block):
    """Whether a block's IMU readings can be put to the rest test: it has them, and no accelerometer
    or gyro reading was left out."""
    return block.accel is not None and block.accel_count == block.received and (block.gyro is None or block.imu_ok)


def block_at_rest(detector, block, gyro_bias=None):
    """The rest test (a ``RestDetector``) on one block's own IMU readings: True, False, or None when
    they cannot tell (``imu_testable``)."""
    if not imu_testable(block):
        return None
    return detector.at_rest(block.accel, block.gyro, None if block.gyro is None else gyro_bias)


class RestClock:
    """Seconds of a sample stream that the rest test calls at rest, one window of ``REST_WINDOW``
    samples at a time (for ``magfg.estimators.quality.ContinuityGate.note_rest``). A window with
    an unusable reading (saturated, not finite) counts as moving; the gyro bias is taken as
    unknown (its turn-on spread allowed)."""

    def __init__(self, imu, rate):
        self.detector = RestDetector(imu)
        self.window_seconds = REST_WINDOW / float(rate)
        self._accel, self._gyro, self._usable = [], [], True

    def push(self, sample):
        """The seconds at rest that ``sample`` completes: a window's duration, or 0."""
        accel = np.asarray(sample.accel, dtype=float)
        self._usable &= not sample.accel_saturated and bool(np.all(np.isfinite(accel)))
        self._accel.append(accel)
        self._gyro.append(None if sample.gyro is None else np.asarray(sample.gyro, dtype=float))
        if len(self._accel) < REST_WINDOW:
            return 0.0
        gyro = None if any(g is None for g in self._gyro) else np.array(self._gyro)
        usable = self._usable and (gyro is None or bool(np.all(np.isfinite(gyro))))
        rest = usable and self.detector.at_rest(np.array(self._accel), gyro) is True
        self._accel, self._gyro, self._usable = [], [], True
        return self.window_seconds if rest else 0.0
