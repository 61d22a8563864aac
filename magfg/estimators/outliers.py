"""Outlier screening of samples before they reach a factor or a filter update.

``SampleScreen`` judges one sample at a time, in time order, and says whether its field
configuration (magnetometer reading with its EPM poses) and its accelerometer reading are
usable, or names why not. Checks, each bounded by the rig (data/rig.toml):

- non-finite values;
- a field component beyond the magnetometer's range (a reading the chip cannot make);
- an EPM centre inside the workspace cube (an arm dropout written as zeros: no magnet can
  sit where the sensor is) or a magnetisation axis that is not a unit vector;
- an EPM pose that jumps: farther from the last accepted pose than an arm can move in the
  time between them (``SPEED_MARGIN`` × the rig's speed limits, plus a pose-noise floor);
- a field reading that jumps away from the last accepted one by more than the EPMs'
  motion allows (``FIELD_JUMP_RATE`` × |B| per second, at least ``FIELD_JUMP_FLOOR``);
- an accelerometer reading whose norm is far from |g| (the sensor is quasi-static; an
  all-zero reading has no direction).

Jump tests compare with the last accepted sample, so one bad sample does not poison the
next. A genuine step (e.g. a re-registered arm) is accepted again once ``REANCHOR_SAMPLES``
consecutive samples agree with one another: they become the new reference.

Offline, with the whole record at hand, a step that is later undone is told from a
re-registration (``magfg.estimators.epm_steps``); the screen then rejects the samples inside it
as jumps (``check(sample, epm_reverted=True)``) instead of re-anchoring.
"""

import math
from dataclasses import dataclass

import numpy as np

from magfg.core.sample import GYRO_SATURATED

NON_FINITE = "outlier: non-finite value"
FIELD_BEYOND_RANGE = "outlier: field beyond the magnetometer range"
EPM_IN_WORKSPACE = "outlier: EPM position inside the workspace (arm dropout)"
EPM_AXIS_NOT_UNIT = "outlier: EPM axis not a unit vector"
EPM_JUMP = "outlier: EPM pose jump faster than an arm moves"
FIELD_JUMP = "outlier: field jump inconsistent with the neighbouring samples"
ACCEL_NOT_GRAVITY = "outlier: accelerometer norm far from |g|"
OUTLIER_REASONS = (NON_FINITE, FIELD_BEYOND_RANGE, EPM_IN_WORKSPACE, EPM_AXIS_NOT_UNIT, EPM_JUMP, FIELD_JUMP,
                   ACCEL_NOT_GRAVITY)

RANGE_TOLERANCE = 0.02  # relative: a reading this far beyond the full scale is no reading
AXIS_TOLERANCE = 0.01  # |‖axis‖ − 1| allowed
SPEED_MARGIN = 5.0  # × the rig's arm speed limits (30 % of an arm's speed: 5 × is beyond full speed)
EPM_POSITION_FLOOR = 2e-3  # m: arm pose noise and registration jitter between two samples
EPM_AXIS_FLOOR = 0.01  # rad
# The field changes by at most ~(3 v / r + 2 ω) |B| per second for EPMs moving at v, ω at a
# distance r ≥ the plane offset (0.15 m): about 4 /s for the rig's limits. Five times that:
FIELD_JUMP_RATE = 20.0  # 1/s, relative to |B| of the last accepted reading
FIELD_JUMP_FLOOR_OF_RANGE = 0.1  # × magnetometer range: the smallest change called a jump
ACCEL_TOLERANCE = 0.2  # × |g|: a quasi-static sensor's specific force is near |g|
REANCHOR_SAMPLES = 10  # consecutive mutually consistent samples that replace the reference


@dataclass
class Verdict:
    """Why a sample's field configuration / accelerometer reading / gyro reading is unusable (None:
    usable, or no gyro reading at all)."""

    field: str | None = None
    accel: str | None = None
    gyro: str | None = None


class _JumpTest:
    """A value compared with the last accepted one; a consistent run of rejected values re-anchors it."""

    def __init__(self, is_jump):
        self.is_jump = is_jump  # (value, reference, dt) -> bool
        self.reference = None  # (t, value) of the last accepted value
        self.previous = None  # (t, value) of the last value seen
        self.streak = 0

    def check(self, t, value):
        """True when ``value`` at time ``t`` s jumps from the reference (then it is not accepted)."""
        previous, self.previous = self.previous, (t, value)
        if self.reference is None or not self.is_jump(value, self.reference[1], t - self.reference[0]):
            self.streak = 0
            return False
        consistent = previous is not None and not self.is_jump(value, previous[1], t - previous[0])
        self.streak = self.streak + 1 if consistent else 0
        if self.streak >= REANCHOR_SAMPLES:
            self.streak = 0
            return False
        return True

    def accept(self, t, value):
        self.reference = (t, value)


class SampleScreen:
    """Screens the samples of one stream in time order (``check``); keeps the jump references.

    A few 3-vectors per sample: plain floats (``math``) cost a fraction of numpy's per-call overhead.
    """

    def __init__(self, rig):
        self.rig = rig
        self.half_side = rig.workspace_side / 2.0
        self.field_limit = rig.magnetometer.range * (1.0 + RANGE_TOLERANCE)
        self.field_floor = FIELD_JUMP_FLOOR_OF_RANGE * rig.magnetometer.range
        self.gravity = float(np.linalg.norm(rig.gravity_world))
        motion = rig.epm.motion
        self.speed = SPEED_MARGIN * motion.max_speed
        self.angular_speed = SPEED_MARGIN * motion.max_angular_speed
        self._epm = _JumpTest(self._epm_jump)
        self._field = _JumpTest(self._field_jump)

    def _epm_jump(self, pose, reference, dt):
        moved = max(map(math.dist, pose[0], reference[0]))
        cosine = min(sum(a * b for a, b in zip(u, v)) for u, v in zip(pose[1], reference[1]))
        turned = math.acos(max(-1.0, min(1.0, cosine)))
        return moved > EPM_POSITION_FLOOR + self.speed * dt or turned > EPM_AXIS_FLOOR + self.angular_speed * dt

    def _field_jump(self, field, reference, dt):
        limit = max(self.field_floor, FIELD_JUMP_RATE * dt * math.hypot(*reference))
        return math.dist(field, reference) > limit

    def check(self, sample, epm_reverted=False):
        """The ``Verdict`` on ``sample`` (a ``magfg.core.sample.Sample``); saturation flags are judged too.

        ``epm_reverted``: the sample lies inside an EPM step that is undone later (``magfg.estimators.epm_steps``).
        """
        return Verdict(field=self._field_reason(sample, epm_reverted), accel=self._accel_reason(sample),
                       gyro=_gyro_reason(sample))

    def _field_reason(self, s, epm_reverted):
        mag = np.asarray(s.mag, dtype=float).tolist()
        position = np.asarray(s.epm_position, dtype=float).tolist()
        axis = np.asarray(s.epm_axis, dtype=float).tolist()
        if not (_finite(mag) and all(map(_finite, position)) and all(map(_finite, axis))):
            return NON_FINITE
        if any(max(map(abs, p)) < self.half_side for p in position):
            return EPM_IN_WORKSPACE
        if any(abs(math.hypot(*a) - 1.0) > AXIS_TOLERANCE for a in axis):
            return EPM_AXIS_NOT_UNIT
        if epm_reverted or self._epm.check(s.t, (position, axis)):
            return EPM_JUMP
        self._epm.accept(s.t, (position, axis))
        if s.mag_saturated:
            return "magnetometer saturated"
        if max(map(abs, mag)) > self.field_limit:
            return FIELD_BEYOND_RANGE
        if self._field.check(s.t, mag):
            return FIELD_JUMP
        self._field.accept(s.t, mag)
        return None

    def _accel_reason(self, s):
        accel = np.asarray(s.accel, dtype=float).tolist()
        if not _finite(accel):
            return NON_FINITE
        if s.accel_saturated:
            return "accelerometer saturated (field used, gravity not)"
        if abs(math.hypot(*accel) - self.gravity) > ACCEL_TOLERANCE * self.gravity:
            return ACCEL_NOT_GRAVITY
        return None


def _gyro_reason(s):
    """Why the sample's gyro reading may not be integrated (None: it may, or there is none)."""
    if s.gyro is None:
        return None
    if not _finite(np.asarray(s.gyro, dtype=float).tolist()):
        return NON_FINITE
    return GYRO_SATURATED if s.gyro_saturated else None


def _finite(values):
    return all(map(math.isfinite, values))
