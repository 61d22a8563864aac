"""Run an estimator over a recording and report what it did."""

import sys

from tqdm import tqdm

from magfg.estimators.ekf import PaperEKF
from magfg.estimators.smoother import FixedLagLocalizer

ONLINE_METHODS = ("smoother", "ekf")


def make_online_estimator(method, rig, epm_moment, block=None, lag=None):
    """An online estimator for ``method``, fed one sample at a time."""
    if method == "ekf":
        return PaperEKF(rig, epm_moment, block=block)
    if method == "smoother":
        return FixedLagLocalizer(rig, epm_moment, block=block, lag=lag)
    raise ValueError(f"unknown method {method!r}; choose one of {ONLINE_METHODS}")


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
