"""Estimate files as plot inputs: poses, qualities and covariances, and their errors against a recording's truth.

The covariance (CSV columns ``cov_*``, tangent ξ = [ω, v], right perturbation T·Exp(ξ)) is
in the sensor frame; position errors and their σ are given in the world frame
(Σ_world = R Σ_vv Rᵀ), orientation errors δ = Log(R_estᵀ R_true) and their σ in the sensor frame.
"""

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from factors.lie import so3_log
from magfg.core.evaluation import truth_at
from magfg.io.estimates import COVARIANCE_HEADER, read_estimates_csv

_UPPER = np.triu_indices(6)


@dataclass
class EstimateRun:
    """One estimate file: t (K,) s, position (K, 3) m world, rotation (K, 3, 3) world from sensor,
    quality (K,) str, covariance (K, 6, 6) (NaN where unknown), label."""

    label: str
    t: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    quality: np.ndarray
    covariance: np.ndarray

    @property
    def ok(self):
        return self.quality == "ok"


def _covariances(path, rows):
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader)]
        columns = [header.index(c) if c in header else None for c in COVARIANCE_HEADER]
        upper = np.full((rows, len(COVARIANCE_HEADER)), np.nan)
        for k, row in enumerate(r for r in reader if r):
            upper[k] = [float(row[c]) if c is not None and row[c].strip() else np.nan for c in columns]
    covariance = np.zeros((rows, 6, 6))
    covariance[:, _UPPER[0], _UPPER[1]] = upper
    covariance[:, _UPPER[1], _UPPER[0]] = upper
    return covariance


def read_run(path, label=None):
    """An ``EstimateRun`` from an estimate CSV (errors name the file, line and column)."""
    t, position, quaternion, quality = read_estimates_csv(path, with_quality=True)
    rotation = Rotation.from_quat(quaternion, scalar_first=True).as_matrix() if len(t) else np.zeros((0, 3, 3))
    return EstimateRun(label or Path(path).stem, t, position, rotation, quality, _covariances(path, len(t)))


@dataclass
class RunErrors:
    """Errors of a run against truth: position (K, 3) m world, orientation (K, 3) rad sensor frame, and 1σ of each."""

    t: np.ndarray
    position: np.ndarray
    position_sigma: np.ndarray
    orientation: np.ndarray
    orientation_sigma: np.ndarray


def run_errors(recording, run):
    """The run's errors against ``recording``'s truth (which it must have)."""
    R_true, p_true = truth_at(recording, run.t)
    R_world = run.rotation
    position_cov = R_world @ run.covariance[:, 3:, 3:] @ np.swapaxes(R_world, -1, -2)
    orientation = so3_log(np.swapaxes(R_world, -1, -2) @ R_true)
    return RunErrors(run.t, run.position - p_true, np.sqrt(np.diagonal(position_cov, axis1=1, axis2=2)),
                     orientation, np.sqrt(np.diagonal(run.covariance[:, :3, :3], axis1=1, axis2=2)))


def run_from_estimates(estimates, label):
    """An ``EstimateRun`` from ``magfg.core.estimate.Estimate`` objects (as written to the CSV)."""
    covariance = np.array([np.full((6, 6), np.nan) if e.covariance is None else e.covariance for e in estimates])
    return EstimateRun(label, np.array([e.t for e in estimates]), np.array([e.position for e in estimates]).reshape(-1, 3),
                       np.array([e.rotation for e in estimates]).reshape(-1, 3, 3),
                       np.array([e.quality for e in estimates], dtype=str), covariance.reshape(-1, 6, 6))
