"""Judge the estimates marked ``ok`` in an estimate CSV against the true pose.

An ``ok`` estimate is *confidently wrong* when its position error e = p̂ − p (m, world) is
both larger than ``ERROR_LIMIT`` (20 mm) and larger than ``SIGMA_LIMIT`` (5) σ, where σ is
the estimate's own position standard deviation **along the error direction**:

    σ = sqrt(uᵀ R Σ_v Rᵀ u),   u = e / ‖e‖,

with Σ_v the (3, 3) translation block of the CSV's 6 × 6 covariance (tangent ξ = [ω, v],
right perturbation, so v is in the sensor frame and R, the estimate's world-from-sensor
rotation, takes it to the world frame). Along-the-error σ is never larger than the
worst-direction σ (sqrt of the largest eigenvalue of Σ_v), so this test flags at least as
much as a worst-direction one. An ``ok`` estimate whose covariance is missing, non-finite
or not positive along u claims certainty it does not have: σ = 0. An ``ok`` estimate with a
non-finite position or time is wrong by an infinite amount.

The truth for an estimate is the recording's true position at the sample nearest to the
estimate's time ``t`` (the time of the last sample it used).
"""

import csv
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from magfg.io.estimates import COVARIANCE_HEADER, CSV_HEADER, QUALITY_COLUMN

ERROR_LIMIT = 0.020  # m
SIGMA_LIMIT = 5.0
_UPPER = np.triu_indices(6)


@dataclass
class OkVerdict:
    """What one run's estimates claim and how the ``ok`` ones compare with the truth."""

    estimates: int = 0
    ok: int = 0
    wrong: int = 0  # ok estimates more than ERROR_LIMIT and SIGMA_LIMIT σ off
    max_error: float = 0.0  # m, largest position error among ok estimates
    wrong_error: float = 0.0  # m, largest error among the confidently wrong ones
    wrong_t: float = math.nan  # s, time of that estimate
    wrong_sigma: float = math.nan  # m, its σ along the error
    unreadable: str = ""  # why the CSV could not be read, if it could not


def _number(text):
    try:
        return float(text) if text.strip() else math.nan
    except ValueError:
        return math.nan


def sigma_along(covariance, rotation, direction):
    """σ (m) of the position along unit ``direction`` (world) from a 6 × 6 ξ = [ω, v] covariance."""
    if covariance is None or not np.all(np.isfinite(covariance)):
        return 0.0
    world = rotation @ covariance[3:, 3:] @ rotation.T
    variance = float(direction @ world @ direction)
    return math.sqrt(variance) if variance > 0.0 else 0.0


def _covariance(row):
    values = np.array([_number(row.get(name, "")) for name in COVARIANCE_HEADER])
    if np.all(np.isnan(values)):
        return None
    cov = np.zeros((6, 6))
    cov[_UPPER] = values
    return cov + np.triu(cov, 1).T


def judge_csv(path, truth_t, truth_position):
    """An ``OkVerdict`` for the estimate CSV at ``path`` against truth (N,) s and (N, 3) m."""
    verdict = OkVerdict()
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        verdict.unreadable = str(exc)
        return verdict
    verdict.estimates = len(rows)
    for row in rows:
        if (row.get(QUALITY_COLUMN) or "").strip() != "ok":
            continue
        verdict.ok += 1
        t, x, y, z, qw, qx, qy, qz = (_number(row.get(name) or "") for name in CSV_HEADER)
        position = np.array([x, y, z])
        quaternion = np.array([qw, qx, qy, qz])
        if not (math.isfinite(t) and np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))
                and np.linalg.norm(quaternion) > 0):
            error, sigma = math.inf, 0.0
        else:
            error_vector = position - truth_position[int(np.argmin(np.abs(truth_t - t)))]
            error = float(np.linalg.norm(error_vector))
            rotation = Rotation.from_quat(quaternion, scalar_first=True).as_matrix()
            sigma = sigma_along(_covariance(row), rotation, error_vector / error) if error > 0 else 0.0
        verdict.max_error = max(verdict.max_error, error)
        if error > ERROR_LIMIT and error > SIGMA_LIMIT * sigma:
            verdict.wrong += 1
            if error >= verdict.wrong_error:
                verdict.wrong_error, verdict.wrong_t, verdict.wrong_sigma = error, t, sigma
    return verdict
