"""Pairing by time: each magnetometer reading with the nearest IMU reading and the EPM pose at its time.

The magnetometer reading is the anchor (it is what the EPM poses must match). Its EPM pose
is interpolated between the poses just before and after it when both lie within
``epm_tolerance``; otherwise the nearest pose within the tolerance is taken; otherwise
the reading is unpaired. Its IMU reading is the nearest unused one within
``imu_tolerance`` (each IMU reading is used at most once). An anchor is decided as soon as
a later EPM pose and a later IMU reading have arrived (nothing nearer can come), or
``max_wait`` after its time with what has arrived. Readings no anchor can use any more
are dropped and counted; each stream must arrive in time order (others are dropped as
out of order). An EPM pose stamped far out of line with the clock (more than
``clock_ahead`` s after or ``clock_behind`` s before the run time it arrives at) is
dropped under its own reason and does not move the stream's order, so one pose stamped
in the future cannot make the later ones "out of order". Times are run-time seconds; all
vectors as in ``magfg.core.sample.Sample``.
"""

from collections import deque
from dataclasses import dataclass

import numpy as np

from magfg.live.account import StreamAccount
from magfg.live.readings import EPM, IMU, MAGNETOMETER
from magfg.core.sample import Sample

OUT_OF_ORDER = "out of order (not later than the previous one)"


@dataclass(frozen=True)
class PairingSettings:
    epm_tolerance: float = 0.02  # s: one period of the arms' 50 Hz pose stream
    imu_tolerance: float = 0.02  # s: one period at the sensors' 50 Hz
    max_wait: float = 0.25  # s after an anchor's time before it is decided with what has arrived
    clock_ahead: float = 1.0  # s: an EPM pose stamped later than this after its arrival is out of line
    clock_behind: float = 10.0  # s: ... or earlier than this before it

    def __post_init__(self):
        for name in ("epm_tolerance", "imu_tolerance", "max_wait", "clock_ahead", "clock_behind"):
            if not getattr(self, name) > 0:
                raise ValueError(f"pairing {name} must be positive seconds, got {getattr(self, name)}")


def interpolate_pose(before, after, t):
    """EPM position (m, 3) m and unit axis (m, 3), world frame, at ``t`` between two poses (linear, renormalised)."""
    if after.t == before.t:
        return before.position, before.axis
    w = (t - before.t) / (after.t - before.t)
    position = (1.0 - w) * before.position + w * after.position
    axis = (1.0 - w) * before.axis + w * after.axis
    return position, axis / np.linalg.norm(axis, axis=-1, keepdims=True)


class Pairer:
    """Streams in (``add_mag``, ``add_imu``, ``add_epm``), ``Sample`` objects out (``pop_ready``, ``flush``)."""

    def __init__(self, settings=None):
        self.settings = settings or PairingSettings()
        self.accounts = {MAGNETOMETER: StreamAccount(), IMU: StreamAccount(), EPM: StreamAccount()}
        self._mags = deque()  # undecided anchors
        self._imus = deque()  # IMU readings not yet used
        self._poses = deque()  # [pose, used] not yet pruned
        self._last = {MAGNETOMETER: -np.inf, IMU: -np.inf, EPM: -np.inf}
        s = self.settings
        self.no_epm = f"unpaired: no EPM pose within {s.epm_tolerance:g} s"
        self.no_imu = f"unpaired: no IMU reading within {s.imu_tolerance:g} s"
        self.no_mag = f"unpaired: no magnetometer reading within {s.imu_tolerance:g} s"
        self.unused_pose = f"unused: no magnetometer reading within {s.epm_tolerance:g} s"
        self.out_of_line = (f"out of line with the clock (stamped more than {s.clock_ahead:g} s ahead of "
                            f"or {s.clock_behind:g} s behind its arrival)")

    def _accept(self, stream, t):
        account = self.accounts[stream]
        account.read += 1
        if t <= self._last[stream]:
            account.drop(OUT_OF_ORDER)
            return False
        self._last[stream] = t
        return True

    def add_mag(self, reading):
        if self._accept(MAGNETOMETER, reading.t):
            self._mags.append(reading)

    def add_imu(self, reading):
        if self._accept(IMU, reading.t):
            self._imus.append(reading)

    def add_epm(self, pose, now=None):
        """Take a pose that arrived at run time ``now`` (None: unknown); False if it is out of line with the clock."""
        s = self.settings
        if now is not None and not now - s.clock_behind <= pose.t <= now + s.clock_ahead:
            self.accounts[EPM].read += 1
            self.accounts[EPM].drop(self.out_of_line)
            return False
        if self._accept(EPM, pose.t):
            self._poses.append([pose, False])
        return True

    @property
    def undecided(self):
        return len(self._mags)

    def pop_ready(self, now):
        """Samples of every anchor that can be decided at run time ``now`` (s), in time order."""
        samples = []
        while self._mags:
            t = self._mags[0].t
            complete = self._last[EPM] >= t and self._last[IMU] >= t
            if not (complete or now >= t + self.settings.max_wait):
                break
            samples += self._decide(self._mags.popleft())
        self._prune(self._mags[0].t if self._mags else max(self._last[MAGNETOMETER], now - self.settings.max_wait))
        return samples

    def flush(self):
        """Decide every anchor with what has arrived and settle every reading (end of run)."""
        samples = []
        while self._mags:
            samples += self._decide(self._mags.popleft())
        self._prune(np.inf)
        return samples

    def _epm_at(self, t):
        """(position, axis, the pose entries used) at ``t``, or None."""
        tol = self.settings.epm_tolerance
        before = after = None
        for entry in self._poses:
            if entry[0].t <= t:
                before = entry
            else:
                after = entry
                break
        if before is not None and before[0].t == t:
            return before[0].position, before[0].axis, [before]
        near_before = before is not None and t - before[0].t <= tol
        near_after = after is not None and after[0].t - t <= tol
        if near_before and near_after:
            return (*interpolate_pose(before[0], after[0], t), [before, after])
        candidates = [e for e, near in ((before, near_before), (after, near_after)) if near]
        if not candidates:
            return None
        nearest = min(candidates, key=lambda e: abs(e[0].t - t))
        return nearest[0].position, nearest[0].axis, [nearest]

    def _imu_at(self, t):
        near = [r for r in self._imus if abs(r.t - t) <= self.settings.imu_tolerance]
        return min(near, key=lambda r: abs(r.t - t)) if near else None

    def _decide(self, mag):
        epm = self._epm_at(mag.t)
        imu = self._imu_at(mag.t)
        if epm is None or imu is None:
            self.accounts[MAGNETOMETER].drop(self.no_epm if epm is None else self.no_imu)
            return []
        position, axis, entries = epm
        for entry in entries:
            entry[1] = True
        self._imus.remove(imu)
        return [Sample(t=mag.t, accel=imu.accel_mps2, mag=mag.field_T, epm_position=position, epm_axis=axis,
                       gyro=imu.gyro_radps, mag_saturated=mag.saturated, accel_saturated=imu.accel_saturated,
                       gyro_saturated=imu.gyro_saturated)]

    def _prune(self, earliest_anchor):
        """Settle readings no anchor at or after ``earliest_anchor`` (s) can use."""
        while self._imus and self._imus[0].t < earliest_anchor - self.settings.imu_tolerance:
            self._imus.popleft()
            self.accounts[IMU].drop(self.no_mag)
        while self._poses and self._poses[0][0].t < earliest_anchor - self.settings.epm_tolerance:
            _, used = self._poses.popleft()
            if used:
                self.accounts[EPM].used += 1
            else:
                self.accounts[EPM].drop(self.unused_pose)
