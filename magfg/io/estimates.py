"""The estimate CSV contract.

CSV header ``t,x,y,z,qw,qx,qy,qz`` then optional covariance columns; one row per
estimate; ``t`` is the time (s) of the last sample used; position (m) and quaternion
(w, x, y, z) are world from sensor.
"""

import csv

import numpy as np

CSV_HEADER = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]
TANGENT_NAMES = ["wx", "wy", "wz", "vx", "vy", "vz"]
COVARIANCE_HEADER = [f"cov_{a}_{b}" for i, a in enumerate(TANGENT_NAMES) for b in TANGENT_NAMES[i:]]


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
