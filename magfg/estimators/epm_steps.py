"""EPM-pose steps over a whole record: the ones undone later, and the ones that last.

An arm cannot move faster than the rig's limits, so a reported EPM pose that jumps between two
consecutive samples (the screen's jump test, ``magfg.estimators.outliers``) is a fault of the
report: a tracker glitch, an arm mis-registered for a while, or a re-registration. Online, the
screen rejects a few samples and then accepts the new level. Offline, the whole record tells more:

- a step **undone** by a later, opposite step (within ``REVERT_HORIZON`` s) was a transient:
  every sample between the two is wrong and is rejected (``EpmSteps.reverted``);
- a step that **lasts** leaves two levels, and the EPM data alone cannot say which is right; the
  batch asks the field (``magfg.estimators.batch``): if the sensor's pose from the blocks after
  the step disagrees with the pose before it, the shorter side is not trusted (``EpmSteps.lasting``).
"""

from dataclasses import dataclass, field

import numpy as np

from factors.lie import so3_log
from magfg.estimators.outliers import EPM_AXIS_FLOOR, EPM_POSITION_FLOOR, SPEED_MARGIN

REVERT_HORIZON = 10.0  # s: a step undone within this time was a transient; a longer offset, a re-registration


@dataclass(frozen=True)
class LastingStep:
    """A step of EPM ``arm``'s reported pose that is not undone: at time ``t`` s (the first sample of
    the new level), by ``distance`` m (position) and ``turn`` rad (axis)."""

    t: float
    arm: int
    distance: float
    turn: float


@dataclass
class EpmSteps:
    reverted: np.ndarray  # (N,) bool: samples inside a step that is undone later
    lasting: list = field(default_factory=list)  # LastingStep, in time order


def find_epm_steps(t, epm_position, epm_axis, rig):
    """The ``EpmSteps`` of a record: t (N,) s; epm_position (N, m, 3) m, epm_axis (N, m, 3) unit, world.

    Steps are jumps between consecutive plausible poses (finite, outside the workspace; the
    screen rejects the others for their own reasons). A later step undoes one when their position
    and axis changes cancel to within the two intervals' jump limits (the arms keep moving meanwhile).
    """
    t = np.asarray(t, dtype=float)
    position, axis = np.asarray(epm_position, dtype=float), np.asarray(epm_axis, dtype=float)
    plausible = (np.isfinite(t) & np.all(np.isfinite(position), axis=(1, 2)) & np.all(np.isfinite(axis), axis=(1, 2))
                 & np.all(np.max(np.abs(position), axis=2) >= rig.workspace_side / 2.0, axis=1))
    index = np.flatnonzero(plausible)
    steps = EpmSteps(reverted=np.zeros(len(t), dtype=bool))
    if len(index) < 2:
        return steps
    motion = rig.epm.motion
    dt = np.maximum(np.diff(t[index]), 0.0)  # (K-1,) s between consecutive plausible samples
    position_limit = EPM_POSITION_FLOOR + SPEED_MARGIN * motion.max_speed * dt
    axis_limit = EPM_AXIS_FLOOR + SPEED_MARGIN * motion.max_angular_speed * dt  # rad ≈ chord of unit axes
    d_position, d_axis = np.diff(position[index], axis=0), np.diff(axis[index], axis=0)  # (K-1, m, 3)
    moved, turned = np.linalg.norm(d_position, axis=2), np.linalg.norm(d_axis, axis=2)  # (K-1, m)
    jumps = np.flatnonzero(np.any((moved > position_limit[:, None]) | (turned > axis_limit[:, None]), axis=1))
    paired = np.zeros(len(dt), dtype=bool)  # per interval: its jump already belongs to an undone step
    landing = t[index][jumps + 1]  # time of the first sample after each jump
    for order, a in enumerate(jumps):
        if paired[a]:
            continue
        later = jumps[order + 1:np.searchsorted(landing, landing[order] + REVERT_HORIZON, side="right")]
        undone = _undoing_step(a, later[~paired[later]], d_position, d_axis, position_limit, axis_limit)
        if undone is None:
            arm = int(np.argmax(np.maximum(moved[a] / position_limit[a], turned[a] / axis_limit[a])))
            steps.lasting.append(LastingStep(float(t[index[a + 1]]), arm, float(moved[a, arm]),
                                             float(2.0 * np.arcsin(min(turned[a, arm] / 2.0, 1.0)))))
            continue
        steps.reverted[index[a + 1]:index[undone + 1]] = True
        paired[[a, undone]] = True
    return steps


def _undoing_step(a, later, d_position, d_axis, position_limit, axis_limit):
    """The first of the ``later`` jumps (interval indices, in time order) whose position and axis changes
    cancel jump ``a``'s, or None."""
    if not len(later):
        return None
    cancels = (np.all(np.linalg.norm(d_position[a] + d_position[later], axis=-1)
                      <= (position_limit[a] + position_limit[later])[:, None], axis=1)
               & np.all(np.linalg.norm(d_axis[a] + d_axis[later], axis=-1)
                        <= (axis_limit[a] + axis_limit[later])[:, None], axis=1))
    first = np.flatnonzero(cancels)
    return int(later[first[0]]) if len(first) else None


LASTING_STEP_CHI2 = 29.0  # χ²(3) beyond which a rotation or position change across a step is not the record's scatter (p ≈ 3e-6)
JUDGE_WINDOW = 2.0  # s: a step is judged by usable segments within this time of it on both sides
# A segment judges a step when its own data fit its pose and determine it within these σ (loose:
# single blocks of an m = 3 rig reach a few mm; a pose whose rotation about the field is free does not).
JUDGE_ROTATION_SIGMA = np.radians(10.0)  # rad
JUDGE_POSITION_SIGMA = 10e-3  # m
_MIN_CLEAN_PAIRS = 5  # consecutive pose pairs without a step between them that the scatter needs
_CHI2_3_MEDIAN = 2.366  # median of χ²(3)


def distrusted_sides(lasting, first_t, last_t, segment, rotation, position, information, usable):
    """(B,) str or None: why each block's EPM reports are not trusted after a lasting step.

    first_t, last_t (B,) s: each block's first and last sample time; ``segment`` (B,) its segment
    (consecutive blocks solved as one pose from their data alone: rotation (S, 3, 3), position
    (S, 3) m world, information (S, 6, 6) in the sensor-frame tangent [ω, v]; ``usable`` (S,)
    whether that pose fits its data and they determine it within ``JUDGE_ROTATION_SIGMA`` and
    ``JUDGE_POSITION_SIGMA``). For each lasting step, the rotation and the position change
    between the nearest usable segments on either side (within ``JUDGE_WINDOW``) are each weighed by their covariances (a
    χ²(3) statistic), scaled by the record's own excess scatter: the median of the same statistic
    between usable segments as far apart (in segments) with no step between them, over the median
    of χ²(3) (unmodelled rig errors make poses scatter more than their information
    claims, and a steady motion adds to it; rotation and position apart, since a sensor may turn
    steadily and stand still). When either is beyond ``LASTING_STEP_CHI2``, the field contradicts
    one side of the step's EPM reports, and the
    shorter side (up to the neighbouring lasting steps) is distrusted, with any block that
    straddles the step.
    """
    reasons = np.full(len(first_t), None, dtype=object)
    if not lasting:
        return reasons
    start = np.array([first_t[segment == s].min() for s in range(len(rotation))])
    end = np.array([last_t[segment == s].max() for s in range(len(rotation))])
    used = np.flatnonzero(usable)
    covariance = np.full_like(information, np.nan)
    covariance[used] = np.linalg.inv(information[used])

    def change(a, b):  # (6,) [rad, m] of segment b's pose relative to a's, and (2,) its rotation and position χ²
        delta = np.r_[so3_log(rotation[a].T @ rotation[b]), rotation[a].T @ (position[b] - position[a])]
        both = covariance[a] + covariance[b]
        return delta, np.array([delta[axes] @ np.linalg.solve(both[axes, axes], delta[axes])
                                for axes in (slice(0, 3), slice(3, 6))])

    times = np.array([step.t for step in lasting])

    def excess(lag):  # (2,) the record's rotation and position scatter over pairs ``lag`` segments apart, or None
        pairs = [(a, a + lag) for a in used if a + lag < len(rotation) and usable[a + lag]
                 and not np.any((start[a] < times) & (times <= end[a + lag]))]
        if len(pairs) < _MIN_CLEAN_PAIRS:
            return None
        return np.maximum(1.0, np.median([change(a, b)[1] for a, b in pairs], axis=0) / _CHI2_3_MEDIAN)

    bounds = np.r_[-np.inf, times, np.inf]
    for k, step in enumerate(lasting):
        earlier = used[(end[used] < step.t) & (end[used] >= step.t - JUDGE_WINDOW)]
        later = used[(start[used] >= step.t) & (start[used] <= step.t + JUDGE_WINDOW)]
        if not len(earlier) or not len(later):
            continue  # no usable segment just before or after it: the field cannot judge it
        scatter = excess(later[0] - earlier[-1])
        if scatter is None:
            continue  # too few pairs as far apart to tell the record's scatter
        jump, chi2 = change(earlier[-1], later[0])
        statistic = float(np.max(chi2 / scatter))
        if statistic <= LASTING_STEP_CHI2:
            continue
        before = (last_t < step.t) & (first_t >= bounds[k])
        after = (first_t >= step.t) & (last_t < bounds[k + 2])
        straddling = (first_t < step.t) & (last_t >= step.t)
        side = before if before.sum() < after.sum() else after
        turn, moved = np.degrees(np.linalg.norm(jump[:3])), 1e3 * np.linalg.norm(jump[3:])
        reasons[(side | straddling) & (reasons == None)] = (  # noqa: E711 (elementwise)
            f"EPM {step.arm + 1}'s reported pose stepped by {1e3 * step.distance:.0f} mm at t = {step.t:.2f} s "
            f"and the field puts the sensor {moved:.1f} mm / {turn:.1f}° from where it was (χ² {statistic:.0f} "
            f"after the record's own scatter): the EPM reports on this side of the step are not trusted")
    return reasons
