"""What the sensors read: true physics plus the rig's errors, noise, LSB and range.

``draw_errors`` samples the fixed, unknown-to-the-estimator errors of one recording from
an error budget (rig.toml [errors.*]) as a ``RigCalibration`` (true = corrected(reported));
``read_sensors`` turns true poses and true EPM states into accelerometer and Hall readings,
quantized to the LSB and saturated at the range, with saturated samples flagged; ``read_gyro``
does the same for the LSM6DS3's gyroscope from the body angular rate, with the per-power-up bias
of ``draw_gyro_bias``. A ``RigDrift`` makes the rig change during the recording (moments
warming, a Hall offset step) on top of those fixed errors.
"""

from dataclasses import dataclass

import numpy as np

from factors.lie import so3_exp
from magfg.core.rig_calibration import RigCalibration


def draw_errors(budget, n_epms, rng):
    """Sample a rig's hidden errors (a ``RigCalibration``) from an ``ErrorBudget`` (none for 'none')."""
    gain = np.diag(1.0 + budget.hall_gain * rng.normal(size=3))
    misalignment = so3_exp(budget.hall_misalignment * rng.normal(size=3))
    return RigCalibration(
        epm_position=budget.epm_position * rng.normal(size=(n_epms, 3)),
        epm_axis_rotation=so3_exp(budget.epm_axis * rng.normal(size=(n_epms, 3))),
        moment_scale=1.0 + budget.moment_spread * rng.normal(size=n_epms),
        hall_matrix=gain @ misalignment,
        hall_offset=budget.hall_offset * rng.normal(size=3),
        accel_bias=budget.accel_bias * rng.normal(size=3),
    )


@dataclass(frozen=True)
class RigDrift:
    """How the rig changes during a recording, on top of its fixed errors (every EPM alike).

    moment_ramp: relative change of each moment from the first sample to the last, linear
    (−0.02: the magnets lose 2 %); moment_step: relative change at step_time; hall_step (3,) T:
    a step of the Hall offset (sensor frame) at step_time; step_time in s from the first
    sample (None: mid-recording).
    """

    moment_ramp: float = 0.0
    moment_step: float = 0.0
    hall_step: tuple = (0.0, 0.0, 0.0)
    step_time: float | None = None

    def __post_init__(self):
        step = np.array(self.hall_step, dtype=float)
        if step.shape != (3,) or not np.all(np.isfinite(step)):
            raise ValueError(f"hall_step must be 3 finite numbers (T), got {self.hall_step!r}")
        for name in ("moment_ramp", "moment_step"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= -1.0:
                raise ValueError(f"{name} must be a finite relative change above −1, got {getattr(self, name)!r}")
        if self.step_time is not None and not (np.isfinite(self.step_time) and self.step_time >= 0):
            raise ValueError(f"step_time must be a non-negative number of seconds, got {self.step_time!r}")
        object.__setattr__(self, "hall_step", tuple(float(v) for v in step))

    def series(self, t):
        """Per sample of times t (N,) s: the moment factor (N,) (× every true moment) and the Hall
        offset change (N, 3) T, sensor frame."""
        t = np.asarray(t, dtype=float) - t[0]
        span = t[-1] if t[-1] > 0 else 1.0
        after = t >= (0.5 * t[-1] if self.step_time is None else self.step_time)
        factor = (1.0 + self.moment_ramp * t / span) * np.where(after, 1.0 + self.moment_step, 1.0)
        return factor, after[:, None] * np.array(self.hall_step)


def quantize_and_saturate(value, lsb, full_range):
    """Round 3-vectors value (..., 3) to the LSB and clip at ±range; returns (reading, saturated (...) bool)."""
    over = np.abs(value) >= full_range
    saturated = over[..., 0] | over[..., 1] | over[..., 2]  # np.any(axis=-1) is ~5× slower on a length-3 axis
    reading = np.clip(np.round(value / lsb) * lsb, -full_range, full_range)
    return reading, saturated


def read_sensors(rig, rotation, position, epm_position, epm_axis, epm_moment, errors, rng, acceleration=None,
                 drift=None):
    """Simulated readings for true poses (N, 3, 3), (N, 3) and reported EPM states.

    epm_position (N, m, 3) m and epm_axis (N, m, 3) are what the arms report; the field is
    computed from the true EPM states implied by ``errors`` with the rig's model
    (``rig.true_field_model``: the exact cylinder unless the rig says dipole). The accelerometer
    reads the specific force Rᵀ(a − g) of the world-frame acceleration (N, 3) m/s² (None: at rest).
    Returns a dict with accel (N, 3) m/s² and mag (N, 3) T in the sensor frame, and their saturation flags.
    ``drift``: (moment factor (N,), Hall offset change (N, 3) T) from ``RigDrift.series``, or None.
    """
    true_epm_position = epm_position + errors.epm_position
    true_epm_axis = np.einsum("mij,nmj->nmi", errors.epm_axis_rotation, epm_axis)
    true_moment = epm_moment * errors.moment_scale
    offset_change = 0.0
    if drift is not None:
        factor, offset_change = drift
        true_moment = true_moment * np.asarray(factor)[:, None]  # (N, m)
    field_world, _ = rig.true_field_model(position, true_epm_position, true_epm_axis, true_moment)
    field_sensor = np.einsum("nji,nj->ni", rotation, field_world)
    mag_true = field_sensor @ errors.hall_matrix.T + errors.hall_offset + offset_change
    mag = mag_true + rig.magnetometer.noise * rng.normal(size=mag_true.shape)
    proper = np.broadcast_to(-rig.gravity_world if acceleration is None else acceleration - rig.gravity_world,
                             np.shape(position))
    specific_force = np.einsum("nji,nj->ni", rotation, proper) + errors.accel_bias
    accel = specific_force + rig.imu.accel_noise * rng.normal(size=specific_force.shape)
    mag, mag_saturated = quantize_and_saturate(mag, rig.magnetometer.lsb, rig.magnetometer.range)
    accel, accel_saturated = quantize_and_saturate(accel, rig.imu.accel_lsb, rig.imu.accel_range)
    return {"accel": accel, "mag": mag, "mag_saturated": mag_saturated, "accel_saturated": accel_saturated}


def draw_gyro_bias(rig, rng):
    """The gyroscope's turn-on bias (3,) rad/s, sensor frame: uniform within ±``gyro_turn_on_bias``."""
    return rig.imu.gyro_turn_on_bias * rng.uniform(-1.0, 1.0, size=3)


def read_gyro(rig, angular_rate, bias, rng):
    """Gyroscope readings (N, 3) rad/s, sensor frame, of the body rate ``angular_rate`` (N, 3) rad/s:
    rate + bias + white noise (``rig.imu.gyro_noise``), on the LSB, clipped at the range; and the
    saturation flags (N,)."""
    rate = angular_rate + bias + rig.imu.gyro_noise * rng.normal(size=np.shape(angular_rate))
    return quantize_and_saturate(rate, rig.imu.gyro_lsb, rig.imu.gyro_range)
