"""The estimate every magfg estimator emits: a world-from-sensor pose, its time, covariance and quality.

An estimate is a claim. ``quality`` says whether the data support it:

- ``ok``: the fit is consistent with the noise model and every pose direction is determined;
- ``poor_fit``: normalized residual χ² too large (wrong pose, wrong model, bad data);
- ``unobservable``: some direction of the pose is not determined by the data used;
- ``outlier_rejected``: samples of this estimate's data were rejected as outliers and what
  remained could not support an ``ok`` answer (the pose is carried over, not measured);
- ``no_data``: no usable sample at all (every reading saturated, dropped or rejected).

Only ``ok`` estimates are to be used as poses; the others are written so that nothing is
lost silently, and are counted in every summary.
"""

from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

OK = "ok"
POOR_FIT = "poor_fit"
UNOBSERVABLE = "unobservable"
OUTLIER_REJECTED = "outlier_rejected"
NO_DATA = "no_data"
QUALITIES = (OK, POOR_FIT, UNOBSERVABLE, OUTLIER_REJECTED, NO_DATA)


@dataclass
class Estimate:
    """One pose estimate: world-from-sensor rotation and position at time t.

    ``covariance`` (6, 6), if known, is in the right-perturbation tangent ξ = [ω, v]
    (rad², m²), the convention of GTSAM's Pose3 marginals. ``quality`` is one of
    ``QUALITIES``; ``reason`` says in words why an estimate is not ``ok``.
    """

    t: float  # s, time of the last sample used
    rotation: np.ndarray  # (3, 3) world from sensor
    position: np.ndarray  # (3,) m, world frame
    covariance: np.ndarray | None = None
    quality: str = OK
    reason: str = ""

    def __post_init__(self):
        if self.quality not in QUALITIES:
            raise ValueError(f"estimate quality {self.quality!r} is not one of {QUALITIES}")

    @property
    def ok(self):
        return self.quality == OK

    @property
    def quaternion_wxyz(self):
        return Rotation.from_matrix(self.rotation).as_quat(scalar_first=True)


def quality_counts(estimates):
    """{quality: count} over ``estimates``, every quality present (zeros included), in ``QUALITIES`` order."""
    counts = Counter(e.quality for e in estimates)
    return {q: counts.get(q, 0) for q in QUALITIES}


def quality_summary(estimates):
    """One line: how many estimates of each quality, e.g. ``quality: 120 ok, 3 poor_fit``."""
    counts = quality_counts(estimates)
    parts = [f"{n} {q}" for q, n in counts.items() if n or q == OK]
    return "quality: " + ", ".join(parts)
