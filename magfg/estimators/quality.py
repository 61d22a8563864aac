"""The check every estimate passes before it is reported: goodness of fit and observability.

Goodness of fit: the normalized residual χ² (Σ whitened residual²) over the rows that
produced the estimate, divided by its degrees of freedom (rows − 6). Observability: the
eigenvalues of the pose information matrix Λ (6, 6, in ξ = [ω, v], 1/rad² and 1/m²)
scaled by the largest standard deviations a usable pose may have,
D Λ D with D = diag(σ_rot_max · 1₃, σ_pos_max · 1₃): an eigenvalue below 1 is a pose
direction the data determine worse than that, so the estimate is ``unobservable``.
"""

from dataclasses import dataclass

import numpy as np

from magfg.core.estimate import NO_DATA, OK, OUTLIER_REJECTED, POOR_FIT, UNOBSERVABLE


@dataclass(frozen=True)
class QualityGate:
    max_reduced_chi2: float = 1000.0  # χ²/dof above this is no longer noise and rig error
    max_position_sigma: float = 5e-3  # m, worst-direction σ of a usable position
    max_rotation_sigma: float = np.radians(3.0)  # rad, worst-direction σ of a usable orientation


def reduced_chi2(chi2, rows):
    """χ² per degree of freedom (rows − 6, at least 1)."""
    return float(chi2) / max(int(rows) - 6, 1)


def worst_sigmas(information, gate):
    """Worst-direction σ of rotation (rad) and position (m) implied by ``information`` (6, 6).

    A singular or non-finite information gives infinite σ.
    """
    information = np.asarray(information, dtype=float)
    if not np.all(np.isfinite(information)):
        return np.inf, np.inf
    scale = np.array([gate.max_rotation_sigma] * 3 + [gate.max_position_sigma] * 3)
    eigenvalues, vectors = np.linalg.eigh(scale[:, None] * information * scale[None, :])
    if eigenvalues[0] <= 0:
        return np.inf, np.inf
    # Covariance in the scaled tangent is V diag(1/λ) Vᵀ; its rotation and position blocks.
    covariance = (vectors / eigenvalues) @ vectors.T
    rotation = gate.max_rotation_sigma * np.sqrt(np.linalg.eigvalsh(covariance[:3, :3]).max())
    position = gate.max_position_sigma * np.sqrt(np.linalg.eigvalsh(covariance[3:, 3:]).max())
    return rotation, position


def assess(chi2, rows, information, gate=QualityGate()):
    """(quality, reason) of an estimate whose ``rows`` residual rows give ``chi2`` and ``information``."""
    if not np.isfinite(chi2):
        return POOR_FIT, "the residual is not finite"
    reduced = reduced_chi2(chi2, rows)
    if reduced > gate.max_reduced_chi2:
        return POOR_FIT, f"poor fit: χ²/dof = {reduced:.1f} > {gate.max_reduced_chi2:g}"
    rotation, position = worst_sigmas(information, gate)
    if rotation > gate.max_rotation_sigma or position > gate.max_position_sigma:
        return UNOBSERVABLE, (f"unobservable: σ_position = {1e3 * position:.3g} mm, "
                              f"σ_rotation = {np.degrees(rotation):.3g}° (limits {1e3 * gate.max_position_sigma:g} mm, "
                              f"{np.degrees(gate.max_rotation_sigma):g}°)")
    return OK, ""


def data_quality(configurations, dropped):
    """(quality, reason) of an estimate whose own data kept no field configuration, else None.

    ``dropped`` {reason: count} of the samples left out: ``outlier_rejected`` when outliers
    were among them, ``no_data`` otherwise (nothing usable: saturated, or no sample).
    """
    if configurations:
        return None
    if any(reason.startswith("outlier") for reason in dropped):
        return OUTLIER_REJECTED, "every field reading of this estimate was rejected: " + _listed(dropped)
    return NO_DATA, "no usable field reading" + (": " + _listed(dropped) if dropped else "")


def assess_estimate(chi2, rows, information, configurations, dropped, gate=QualityGate()):
    """(quality, reason) of an estimate from its own data (``configurations`` usable, ``dropped``
    {reason: count} left out), its χ² over ``rows`` and its pose ``information``.

    An estimate that fails the gate after outliers were rejected from its data is
    ``outlier_rejected``: what remained could not support an ok answer.
    """
    judged = data_quality(configurations, dropped)
    if judged is not None:
        return judged
    quality, reason = assess(chi2, rows, information, gate)
    outliers = {r: n for r, n in dropped.items() if r.startswith("outlier")}
    if quality != OK and outliers:
        return OUTLIER_REJECTED, f"{reason}, after rejecting " + _listed(outliers)
    return quality, reason


def _listed(counts):
    return ", ".join(f"{n} {reason}" for reason, n in sorted(counts.items()))
