"""Measurement and process noise of the factor graph, derived from the rig's sensor specs."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GraphNoise:
    """Standard deviations used by the factor graph (SI units)."""

    field: float  # T per axis, one magnetometer sample (noise and LSB quantization)
    field_relative: float  # relative model error of the field (unmodelled rig errors), per axis
    gravity: float  # per axis of the unit up direction, one accelerometer sample
    rotation_per_sqrt_second: float  # rad/√s, random-walk process noise
    position_per_sqrt_second: float  # m/√s

    def field_sigmas(self, mag_sensor):
        """Per-axis σ (k, 3) in T of k field readings: noise ⊕ relative model error × |B|."""
        magnitude = np.linalg.norm(mag_sensor, axis=-1, keepdims=True)
        return np.broadcast_to(np.hypot(self.field, self.field_relative * magnitude), np.shape(mag_sensor))


def graph_noise(rig):
    """Sensor noise plus uniform quantization (LSB²/12); process noise from the paper's Qn.

    The paper's Qn (rig.toml [ekf]) is taken as the random-walk variance per second:
    over dt seconds the pose may wander by Qn · dt.
    """
    field = np.hypot(rig.magnetometer.noise, rig.magnetometer.lsb / np.sqrt(12.0))
    accel = np.hypot(rig.imu.accel_noise, rig.imu.accel_lsb / np.sqrt(12.0))
    return GraphNoise(
        field=field,
        field_relative=rig.factor_graph_field_relative_error,
        gravity=accel / np.linalg.norm(rig.gravity_world),
        rotation_per_sqrt_second=np.sqrt(rig.ekf.qn_orientation),
        position_per_sqrt_second=np.sqrt(rig.ekf.qn_position),
    )
