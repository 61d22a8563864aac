"""One synchronized 50 Hz sample, and the interface of online estimators."""

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from magfg.core.estimate import Estimate


GYRO_SATURATED = "gyroscope saturated (not integrated)"


@dataclass
class Sample:
    """Sensor readings and EPM poses at one instant.

    accel: (3,) m/s², sensor frame, specific force (+9.81 along world up at rest).
    mag: (3,) T, sensor frame. epm_position: (m, 3) m, world. epm_axis: (m, 3) unit
    magnetisation axes, world. Saturated readings are flagged, not clipped silently.
    """

    t: float  # s
    accel: np.ndarray
    mag: np.ndarray
    epm_position: np.ndarray
    epm_axis: np.ndarray
    gyro: np.ndarray | None = None  # (3,) rad/s, sensor frame
    mag_saturated: bool = False
    accel_saturated: bool = False
    gyro_saturated: bool = False


@dataclass
class SampleAccount:
    """What an estimator did with the samples it was given: used, or dropped by reason.

    received = used + Σ dropped. A sample is used when its field configuration (magnetometer
    reading and EPM poses) is; it is ``degraded`` when its accelerometer reading is not.
    """

    received: int = 0
    used: int = 0
    dropped: dict = field(default_factory=dict)  # reason -> count of samples whose field was not used
    degraded: dict = field(default_factory=dict)  # reason -> count of samples used in part

    def record(self, sample, verdict=None):
        """Count a sample as received and used, or dropped, by ``verdict`` (its ``field``, ``accel``
        and ``gyro`` reasons, None when usable: ``magfg.estimators.outliers.Verdict``); without
        one, by the sample's saturation flags alone. A used sample whose accelerometer or gyro
        reading is not is counted under ``degraded`` too."""
        if verdict is None:
            field_reason = "magnetometer saturated" if sample.mag_saturated else None
            partial = ["accelerometer saturated (field used, gravity not)" if sample.accel_saturated else None,
                       GYRO_SATURATED if sample.gyro_saturated else None]
        else:
            field_reason, partial = verdict.field, [verdict.accel, verdict.gyro]
        self.received += 1
        if field_reason is not None:
            self.drop(field_reason)
            return
        self.used += 1
        for reason in partial:
            if reason is not None:
                self.degrade(reason)

    def drop(self, reason):
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def degrade(self, reason):
        self.degraded[reason] = self.degraded.get(reason, 0) + 1

    @property
    def dropped_total(self):
        return sum(self.dropped.values())

    def summary(self):
        dropped = ", ".join(f"{n} {r}" for r, n in sorted(self.dropped.items())) or "none"
        text = f"{self.received} samples received, {self.used} used, dropped: {dropped}"
        if self.degraded:
            text += "; used in part: " + ", ".join(f"{n} {r}" for r, n in sorted(self.degraded.items()))
        return text


class OnlineEstimator(Protocol):
    """Takes samples one at a time; returns an estimate when a block completes."""

    account: SampleAccount

    def push(self, sample: Sample) -> Estimate | None: ...
