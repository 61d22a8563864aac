"""The paper's error metrics and convergence criterion (Sec. II-D and III-C)."""

import numpy as np

CONVERGED_AXIS_ERROR = 5e-3  # m, every axis
CONVERGED_TRACE_ERROR = 0.1  # tr(I − R̂ᵀR)
CONVERGED_STEPS = 150  # consecutive estimator steps


def position_error(p_true, p_est):
    """e_p = ‖p − p̂‖ in m; arrays (..., 3), world frame."""
    return np.linalg.norm(np.asarray(p_true) - np.asarray(p_est), axis=-1)


def trace_error(R_true, R_est):
    """e_R = tr(I − R̂ᵀR) (dimensionless, 0..4) for rotations (..., 3, 3)."""
    return 3.0 - np.einsum("...ji,...ji->...", R_est, R_true)


def angle_error_deg(R_true, R_est):
    """Geodesic angle between rotations, degrees: e_R = 2(1 − cos θ)."""
    cos = np.clip(1.0 - trace_error(R_true, R_est) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def within_tolerance(p_true, p_est, R_true, R_est):
    """Per step: every position axis within 5 mm and e_R < 0.1 (the paper's test)."""
    axis_ok = np.all(np.abs(np.asarray(p_true) - np.asarray(p_est)) < CONVERGED_AXIS_ERROR, axis=-1)
    return axis_ok & (trace_error(R_true, R_est) < CONVERGED_TRACE_ERROR)


def convergence_step(ok, run=CONVERGED_STEPS):
    """Steps k (1-based count of estimator updates) until convergence, along the last axis.

    Convergence is the first step that starts ``run`` consecutive in-tolerance steps; the
    returned k is the number of updates used to get there (so the speed in EPM
    configurations is n·k). Returns -1 where the criterion is never met.
    """
    ok = np.asarray(ok, dtype=bool)
    steps = ok.shape[-1]
    if steps < run:
        return np.full(ok.shape[:-1], -1)
    counts = np.concatenate([np.zeros(ok.shape[:-1] + (1,), dtype=int), np.cumsum(ok, axis=-1)], axis=-1)
    window_ok = (counts[..., run:] - counts[..., :-run]) == run  # window starting at step i
    first = np.argmax(window_ok, axis=-1)
    return np.where(window_ok.any(axis=-1), first + 1, -1)
