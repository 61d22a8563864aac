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

import math

import gtsam
import numba
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from factors.compiled_rows import so3_exp_into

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
    # writeable C-order copies: numba compiles its kernel anew for read-only or strided arrays
    gyro, accel = np.array(gyro, dtype=float, order="C"), np.array(accel, dtype=float, order="C")
    mean_accel, mean_gyro = np.empty(3), np.empty(3)
    for k in range(i, j):
        dt = t[k + 1] - t[k]
        _trapezoid_step(gyro[k], accel[k], gyro[k + 1], accel[k + 1], dt, mean_accel, mean_gyro)
        pim.integrateMeasurement(mean_accel, mean_gyro, dt)
    return pim


@numba.njit(cache=True)
def _trapezoid_step(gyro_0, accel_0, gyro_1, accel_1, dt, mean_accel, mean_gyro):
    """The step between two readings (gyro rad/s, accel m/s², sensor frame) dt s apart, as GTSAM
    integrates it (module docstring), into mean_accel, mean_gyro (3,): the mean rate, and the mean of
    accel_0 and accel_1 rotated into the sensor frame at the first reading. Returns whether the step
    is finite (it is not when a reading is not)."""
    phi, step = np.empty(3), np.empty((3, 3))
    for x in range(3):
        mean_gyro[x] = 0.5 * (gyro_0[x] + gyro_1[x])
        phi[x] = mean_gyro[x] * dt
    so3_exp_into(phi, step)
    finite = True
    for x in range(3):
        rotated = step[x, 0] * accel_1[0] + step[x, 1] * accel_1[1] + step[x, 2] * accel_1[2]
        mean_accel[x] = 0.5 * (accel_0[x] + rotated)
        finite = finite and math.isfinite(mean_accel[x]) and math.isfinite(mean_gyro[x])
    return finite


class RunningPreintegration:
    """``preintegrate`` of the readings since a key's sample, one step as each sample arrives, so
    that a block's update only takes the result (integrating a block of 20 samples at its end cost
    0.1–0.2 ms of the update's latency). The same steps in the same order as ``preintegrate``."""

    def __init__(self, params):
        self.params = params
        self._pim = None
        self._mean_accel, self._mean_gyro = np.empty(3), np.empty(3)  # a step's readings (scratch)

    def start(self, reading, bias):
        """Integrate from ``reading`` = (t s, gyro (3,) rad/s, accel (3,) m/s², sensor frame) about
        ``bias`` (a ``ConstantBias``); None stops."""
        self._pim = None if reading is None else gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        self._bias = bias
        if reading is not None:
            reading = (reading[0], np.array(reading[1], dtype=float), np.array(reading[2], dtype=float))
        self._first = self._last = reading

    def add(self, t, gyro, accel):
        """One reading after the last: its step is integrated; one without a usable gyro or
        accelerometer reading, or not later than the last, stops the integration."""
        if self._pim is None:
            return
        last_t, last_gyro, last_accel = self._last
        if gyro is None or accel is None or not t > last_t:
            self._pim = None
            return
        gyro, accel = np.array(gyro, dtype=float), np.array(accel, dtype=float)  # writeable, as preintegrate's
        if not _trapezoid_step(last_gyro, last_accel, gyro, accel, t - last_t, self._mean_accel, self._mean_gyro):
            self._pim = None
            return
        self._pim.integrateMeasurement(self._mean_accel, self._mean_gyro, t - last_t)
        self._last = (t, gyro, accel)

    def take(self, t_from, t_to, bias):
        """The preintegrated measurements from ``t_from`` to ``t_to`` (s) about ``bias``, or None when
        that is not what was integrated; either way the integration stops."""
        pim, self._pim = self._pim, None
        if pim is None or self._first[0] != t_from or self._last[0] != t_to:
            return None
        return pim if np.array_equal(self._bias.vector(), bias.vector()) else None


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
