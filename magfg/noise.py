"""Measurement and process noise of the factor graph, derived from the rig's sensor specs."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GraphNoise:
    """Standard deviations used by the factor graph (SI units)."""

    field: float  # T per axis, one magnetometer sample (noise and LSB quantization)
    field_norm: float  # T, |B| of one sample
    gravity: float  # per axis of the unit up direction, one accelerometer sample
    rotation_per_sqrt_second: float  # rad/√s, random-walk process noise
    position_per_sqrt_second: float  # m/√s


def graph_noise(rig):
    """Sensor noise plus uniform quantization (LSB²/12); process noise from the paper's Qn.

    The paper applies Qn once per EKF step of n samples at the sampling rate, so its
    density per second is Qn · rate / n.
    """
    field = np.hypot(rig.magnetometer.noise, rig.magnetometer.lsb / np.sqrt(12.0))
    accel = np.hypot(rig.imu.accel_noise, rig.imu.accel_lsb / np.sqrt(12.0))
    steps_per_second = rig.rate / rig.block
    return GraphNoise(
        field=field,
        field_norm=field,
        gravity=accel / np.linalg.norm(rig.gravity_world),
        rotation_per_sqrt_second=np.sqrt(rig.ekf.qn_orientation * steps_per_second),
        position_per_sqrt_second=np.sqrt(rig.ekf.qn_position * steps_per_second),
    )
