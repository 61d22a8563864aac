"""Online estimators by name, their estimates checked for continuity, and a run over a recording."""

import sys

from tqdm import tqdm

from magfg.estimators.calibrated import corrected_moments
from magfg.estimators.ekf import PaperEKF
from magfg.estimators.motion import RestClock
from magfg.estimators.quality import ContinuityGate
from magfg.estimators.smoother import FixedLagLocalizer

ONLINE_METHODS = ("smoother", "ekf")


class ContinuityChecked:
    """An online estimator whose estimates also pass the robot's speed limits (``ContinuityGate``),
    the time the IMU saw the sensor at rest (``RestClock``) counted at the robot's rest speed.

    Every other attribute (``account``, ``status``, …) is the wrapped estimator's.
    """

    def __init__(self, estimator, rig):
        self.estimator = estimator
        self.continuity = ContinuityGate(rig.robot)
        self.rest_clock = RestClock(rig.imu, rig.rate)

    def push(self, sample):
        self.continuity.note_rest(self.rest_clock.push(sample))
        estimate = self.estimator.push(sample)
        return None if estimate is None else self.continuity.judge(estimate)

    def __getattr__(self, name):
        if name == "estimator":  # not yet set (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.estimator, name)


class Calibrated:
    """An online estimator fed samples corrected by the rig's calibration (``corrected_sample``):
    it was built with the true moments; the saturation flags stay the raw readings'.

    Every other attribute (``account``, ``status``, …) is the wrapped estimator's.
    """

    def __init__(self, estimator, calibration):
        self.estimator, self.calibration = estimator, calibration

    def push(self, sample):
        return self.estimator.push(self.calibration.corrected_sample(sample))

    def __getattr__(self, name):
        if name == "estimator":  # not yet set (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.estimator, name)


def make_online_estimator(method, rig, epm_moment, block=None, lag=None):
    """An online estimator for ``method``, fed one sample at a time; with ``rig.calibration``
    it sees calibrated samples and moments (a calibration for another EPM count is refused)."""
    if rig.calibration is not None:
        epm_moment = corrected_moments(rig.calibration, epm_moment)
    if method == "ekf":
        estimator = PaperEKF(rig, epm_moment, block=block)
    elif method == "smoother":
        estimator = FixedLagLocalizer(rig, epm_moment, block=block, lag=lag)
    else:
        raise ValueError(f"unknown method {method!r}; choose one of {ONLINE_METHODS}")
    if rig.calibration is not None:
        estimator = Calibrated(estimator, rig.calibration)
    return ContinuityChecked(estimator, rig)


def run_online(estimator, recording, progress=True):
    """Push every sample of ``recording`` through ``estimator``; return its estimates."""
    estimates = []
    samples = tqdm(recording.samples(), total=recording.n_samples, unit="sample", desc="localizing",
                   disable=None if progress else True, file=sys.stderr, mininterval=0.5, leave=False)
    for sample in samples:
        estimate = estimator.push(sample)
        if estimate is not None:
            estimates.append(estimate)
    return estimates
