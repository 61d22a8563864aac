"""The estimate every magfg estimator emits: a world-from-sensor pose, its time and covariance."""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class Estimate:
    """One pose estimate: world-from-sensor rotation and position at time t.

    ``covariance`` (6, 6), if known, is in the right-perturbation tangent ξ = [ω, v]
    (rad², m²), the convention of GTSAM's Pose3 marginals.
    """

    t: float  # s, time of the last sample used
    rotation: np.ndarray  # (3, 3) world from sensor
    position: np.ndarray  # (3,) m, world frame
    covariance: np.ndarray | None = None

    @property
    def quaternion_wxyz(self):
        return Rotation.from_matrix(self.rotation).as_quat(scalar_first=True)

