"""IMU preintegration between pose keys with GTSAM's own classes (``CombinedImuFactor``).

Frames: GTSAM's body frame is the sensor frame (the LSM6DS3's axes, the frame of ``accel``
and ``gyro``), its navigation frame is the world (z up); a pose key holds world from sensor,
a velocity key the world-frame velocity (m/s), a bias key a ``gtsam.imuBias.ConstantBias``
(accelerometer m/s², gyroscope rad/s, sensor frame: reading = true + bias). Gravity is the
rig's ``gravity_world``; the accelerometer reads specific force Rᵀ(a − g).

Noise comes from the rig's LSM6DS3 entries: GTSAM wants continuous-time white-noise
densities, and the per-sample standard deviation σ of readings at period dt is the density
σ·√dt (so that integrating the samples gives the variance the simulator's noise has); the bias
random walks are rig.toml's (rad/s/√s, m/s²/√s).

Samples are integrated with the trapezoid rule: between readings i and i + 1 the angular rate is
their mean and the specific force the mean of reading i and reading i + 1 rotated back into the
sensor frame at t[i] (where GTSAM applies it), held for t[i+1] − t[i]. A zero-order hold lags half
a sample: at 20 °/s it tilts the attitude 0.2° in 5 s and mis-rotates gravity by several mm/s².
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from factors.lie import so3_exp

NAV_KEYS = (X, V, B)  # key makers for pose, velocity and bias at pose index k


def preintegration_params(rig, rate=None):
    """``gtsam.PreintegrationCombinedParams`` for the rig's LSM6DS3 sampled at ``rate`` Hz (the rig's by default)."""
    dt = 1.0 / (rate or rig.rate)
    imu = rig.imu
    params = gtsam.PreintegrationCombinedParams(np.asarray(rig.gravity_world, dtype=float))
    params.setAccelerometerCovariance(np.eye(3) * imu.accel_noise ** 2 * dt)
    params.setGyroscopeCovariance(np.eye(3) * imu.gyro_noise ** 2 * dt)
    params.setIntegrationCovariance(np.eye(3) * 1e-12)  # the position integral is exact given the rates
    params.setBiasAccCovariance(np.eye(3) * imu.accel_bias_random_walk ** 2)
    params.setBiasOmegaCovariance(np.eye(3) * imu.gyro_bias_random_walk ** 2)
    return params


def preintegrate(params, t, gyro, accel, t_from, t_to, bias=None):
    """The readings (t (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s², sensor frame) between the
    sample times ``t_from`` < ``t_to`` (both readings of ``t``) as ``PreintegratedCombinedMeasurements``
    about ``bias`` (a ``ConstantBias``; zero by default)."""
    i, j = np.searchsorted(t, [t_from, t_to])
    if not (j < len(t) and t[i] == t_from and t[j] == t_to and i < j):
        raise ValueError(f"preintegration runs between two sample times, got {t_from} s to {t_to} s")
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias or gtsam.imuBias.ConstantBias())
    mean_gyro = 0.5 * (gyro[i:j] + gyro[i + 1:j + 1])
    steps = np.diff(t[i:j + 1])
    # reading i + 1 rotated into the sensor frame at t[i], where GTSAM applies the step's specific force
    later = np.einsum("nij,nj->ni", so3_exp(mean_gyro * steps[:, None]), accel[i + 1:j + 1])
    mean_accel = 0.5 * (accel[i:j] + later)
    for a, w, dt in zip(mean_accel, mean_gyro, steps):
        pim.integrateMeasurement(a, w, dt)
    return pim


def add_imu_chain(graph, params, pose_times, t, gyro, accel, keys=NAV_KEYS, bias=None):
    """Add a ``CombinedImuFactor`` between the nav states of every two consecutive ``pose_times``
    (sample times of ``t``) to ``graph``; state k has keys ``keys[0](k)`` (Pose3), ``keys[1](k)``
    (velocity) and ``keys[2](k)`` (bias). Returns the preintegrated measurements, one per factor
    (``pim.predict`` gives initial values)."""
    pose_key, velocity_key, bias_key = keys
    pims = []
    for k, (t_from, t_to) in enumerate(zip(pose_times[:-1], pose_times[1:])):
        pim = preintegrate(params, t, gyro, accel, t_from, t_to, bias)
        graph.add(gtsam.CombinedImuFactor(pose_key(k), velocity_key(k), pose_key(k + 1), velocity_key(k + 1),
                                          bias_key(k), bias_key(k + 1), pim))
        pims.append(pim)
    return pims


def bias_prior_sigmas(rig, accel_bias_sigma):
    """Prior σ (6,) of a turn-on bias, accelerometer (m/s², the caller's calibration) then gyroscope
    (rad/s: the σ of the rig's uniform ±``gyro_turn_on_bias``), GTSAM's ``ConstantBias`` order."""
    gyro = rig.imu.gyro_turn_on_bias / np.sqrt(3.0)
    return np.concatenate([np.full(3, float(accel_bias_sigma)), np.full(3, gyro)])
