"""The estimate every magfg estimator emits, and the estimate CSV contract.

CSV header ``t,x,y,z,qw,qx,qy,qz`` then optional covariance columns; one row per
estimate; ``t`` is the time (s) of the last sample used; position (m) and quaternion
(w, x, y, z) are world from sensor.
"""

import csv
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

CSV_HEADER = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]
TANGENT_NAMES = ["wx", "wy", "wz", "vx", "vy", "vz"]
COVARIANCE_HEADER = [f"cov_{a}_{b}" for i, a in enumerate(TANGENT_NAMES) for b in TANGENT_NAMES[i:]]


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


def write_estimates_csv(path, estimates):
    """Write estimates to ``path`` in the CSV contract (covariance columns if all have one)."""
    with_cov = bool(estimates) and all(e.covariance is not None for e in estimates)
    upper = np.triu_indices(6)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_HEADER + (COVARIANCE_HEADER if with_cov else []))
        for e in estimates:
            row = [e.t, *e.position, *e.quaternion_wxyz]
            if with_cov:
                row += list(np.asarray(e.covariance)[upper])
            writer.writerow([f"{v:.9g}" for v in row])


def read_estimates_csv(path):
    """Read an estimate CSV back as (t (K,), position (K, 3), quaternion_wxyz (K, 4))."""
    data = np.genfromtxt(path, delimiter=",", names=True, ndmin=1)
    missing = [c for c in CSV_HEADER if c not in (data.dtype.names or ())]
    if missing:
        raise ValueError(f"{path}: not a magfg estimate CSV, missing columns {missing}")
    position = np.stack([data["x"], data["y"], data["z"]], axis=-1)
    quaternion = np.stack([data["qw"], data["qx"], data["qy"], data["qz"]], axis=-1)
    return data["t"], position, quaternion
