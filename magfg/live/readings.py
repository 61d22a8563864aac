"""Timestamped readings passed from the reader process and the EPM sources to the pipeline.

Times are seconds on the host's monotonic clock (``time.monotonic()``, CLOCK_MONOTONIC),
shifted to run time (seconds since the reader was ready) by the pipeline.
"""

from dataclasses import dataclass

import numpy as np

MAGNETOMETER = "magnetometer"
IMU = "IMU"
EPM = "EPM poses"


@dataclass(frozen=True)
class MagReading:
    """One Hall reading: field_T (3,) T, sensor frame; saturated as the driver flagged it."""

    t: float  # s
    field_T: np.ndarray
    saturated: bool


@dataclass(frozen=True)
class ImuReading:
    """One LSM6DS3 reading: accel_mps2 (3,) m/s² specific force and gyro_radps (3,) rad/s, sensor frame
    (None: a replayed recording without a gyroscope)."""

    t: float  # s
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray | None
    accel_saturated: bool
    gyro_saturated: bool = False


@dataclass(frozen=True)
class EpmPose:
    """Poses of all EPMs at one instant: position (m, 3) m and unit axis (m, 3), world frame."""

    t: float  # s
    position: np.ndarray
    axis: np.ndarray

    def shifted(self, dt):
        return EpmPose(self.t + dt, self.position, self.axis)


@dataclass(frozen=True)
class Delivery:
    """One reading of ``stream`` from the reader, with its running totals of failed reads and queue overflows."""

    stream: str
    reading: MagReading | ImuReading
    failed: int
    overflowed: int


@dataclass(frozen=True)
class Ready:
    """The reader's sensors are up; run time 0 is ``t0`` (monotonic s)."""

    t0: float


@dataclass(frozen=True)
class End:
    """The reader has stopped; nothing follows on the data queue."""


REPLAY_LEAD_S = 0.2  # s between the reader being ready and the first replayed reading


def replay_times(t, t0):
    """Monotonic times (N,) s at which a recording's samples at times ``t`` (N,) are replayed."""
    t = np.asarray(t, dtype=float)
    return t0 + REPLAY_LEAD_S + (t - t[0])
