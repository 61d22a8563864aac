"""The check every estimate passes before it is reported: goodness of fit and observability.

Goodness of fit: the normalized residual χ² (Σ whitened residual²) over the rows that
produced the estimate, divided by its degrees of freedom (rows − 6). Observability: the
eigenvalues of the pose information matrix Λ (6, 6, in ξ = [ω, v], 1/rad² and 1/m²)
scaled by the largest standard deviations a usable pose may have,
D Λ D with D = diag(σ_rot_max · 1₃, σ_pos_max · 1₃): an eigenvalue below 1 is a pose
direction the data determine worse than that, so the estimate is ``unobservable``.
The reported covariance is scaled by max(1, χ²/dof) (``inflated``), and the smoother's and
the static batch's add the bias the rig's fixed unknown errors cause
(``magfg.estimators.noise.rig_error_covariance``). Continuity
(``ContinuityGate``): an estimate that moved faster than the robot can since the last ok
one is ``poor_fit``, whatever its own fit.
"""

from dataclasses import dataclass

import numba
import numpy as np

from factors.lie import so3_log
from magfg.core.estimate import NO_DATA, OK, OUTLIER_REJECTED, POOR_FIT, UNOBSERVABLE


# χ²/dof above which a fit is not the noise model's (rig.toml [factor_graph]: sensor noise and
# the field's relative model and rig error). Measured with the realistic error budget, m = 2,
# 30 s, 20 rigs (benchmarks/bench_noise.py --chi2): a smoother block's χ²/dof is 0.005 at the
# median and at most 0.57 (static sensor), 0.055 and at most 0.86 (drifting 0.1 mm/s and 2°/s);
# the initializer's windows at most 0.15; noise-only recordings a tenth of that. The fixed rig
# errors are mostly absorbed by the pose (they bias it instead: ``rig_error_covariance``), so
# a good fit is well below 1; 5 is 6× the largest one seen, and a reading the screen let through
# (e.g. 0.9 T) or a pose that does not explain the data is far above it.
MAX_REDUCED_CHI2 = 5.0


@dataclass(frozen=True)
class QualityGate:
    max_reduced_chi2: float = MAX_REDUCED_CHI2  # χ²/dof above this is no longer noise and rig error
    max_position_sigma: float = 2e-3  # m, worst-direction σ of a usable position
    max_rotation_sigma: float = np.radians(3.0)  # rad, worst-direction σ of a usable orientation


# One block's estimate (the smoother's). Its reported σ includes the rig errors' share over the
# lag (``magfg.estimators.noise.rig_error_covariance``): 1.9 mm at the median, 2.9 mm at p90 of
# smoother estimates under the realistic budget (bench_noise.py); at 3 mm 93 % of them pass, with
# errors of 3.7 mm at p95. (The batch's chain poses, judged by ``QualityGate()``, report the
# noise model's σ alone, and the batch's start-up uses the gate's limits to pick determined poses.)
BLOCK_GATE = QualityGate(max_position_sigma=3e-3)


def reduced_chi2(chi2, rows):
    """χ² per degree of freedom (rows − 6, at least 1)."""
    return float(chi2) / max(int(rows) - 6, 1)


def inflated(covariance, chi2, rows):
    """``covariance`` scaled by χ²/dof when the residuals exceed what the noise model allows.

    Residuals larger than the noise model's are model error (rig errors, a sensor that moved
    within a block): the variance factor of weighted least squares, max(1, χ²/dof), keeps the
    reported σ from claiming more than the data support. None stays None.
    """
    if covariance is None or not np.isfinite(chi2):
        return covariance
    return np.asarray(covariance) * max(1.0, reduced_chi2(chi2, rows))


def worst_sigmas(information, gate):
    """Worst-direction σ of rotation (rad) and position (m) implied by ``information`` (6, 6).

    A singular or non-finite information gives infinite σ.
    """
    return _worst_sigmas(np.array(information, dtype=float, order="C"), float(gate.max_rotation_sigma),
                         float(gate.max_position_sigma))


@numba.njit(cache=True)
def _worst_sigmas(information, rotation_limit, position_limit):
    """``worst_sigmas`` compiled (its numpy version cost 60 µs of every smoother block): the
    eigendecomposition of D Λ D (module docstring); the covariance in the scaled tangent is
    V diag(1/λ) Vᵀ, and the σ are the largest eigenvalues' roots of its rotation and position blocks."""
    if not np.all(np.isfinite(information)):
        return np.inf, np.inf
    scale = np.empty(6)
    scale[:3], scale[3:] = rotation_limit, position_limit
    scaled = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            scaled[i, j] = scale[i] * information[i, j] * scale[j]
    eigenvalues, vectors = np.linalg.eigh(scaled)
    if eigenvalues[0] <= 0:
        return np.inf, np.inf
    rotation, position = np.zeros((3, 3)), np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(6):
                rotation[i, j] += vectors[i, k] * vectors[j, k] / eigenvalues[k]
                position[i, j] += vectors[3 + i, k] * vectors[3 + j, k] / eigenvalues[k]
    return (rotation_limit * np.sqrt(np.linalg.eigvalsh(rotation).max()),
            position_limit * np.sqrt(np.linalg.eigvalsh(position).max()))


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


CONTINUITY_SIGMAS = 5.0  # combined σ of two estimates allowed on top of the robot's reach
CONTINUITY_FLOOR_POSITION = 1e-3  # m
CONTINUITY_FLOOR_ROTATION = np.radians(1.0)  # rad


def _position_sigma_along(estimate, direction_world):
    """σ (m) of an estimate's position along a unit world direction (0 without a covariance)."""
    if estimate.covariance is None:
        return 0.0
    along_sensor = estimate.rotation.T @ direction_world
    return float(np.sqrt(max(along_sensor @ estimate.covariance[3:, 3:] @ along_sensor, 0.0)))


def _rotation_sigma(estimate):
    if estimate.covariance is None:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(estimate.covariance[:3, :3]).max(), 0.0)))


class ContinuityGate:
    """Marks an ok estimate that moved faster than the robot can since the last ok one.

    Magnetic data alone cannot tell a moved sensor from a mis-registered magnet (with one
    EPM, shifting the magnet shifts the best pose by the same amount, at a perfect fit);
    the robot's own speed limits (rig.toml [robot]) can. Reach between two estimates dt
    apart: max_speed · dt + ``CONTINUITY_SIGMAS`` · their combined σ + a floor, and the
    same for the rotation. Seconds that the IMU's rest test called at rest (``note_rest``,
    e.g. from ``magfg.estimators.motion.RestClock``) count at the robot's ``rest_speed``
    instead, so that a sensor the IMU saw standing still cannot drift to a wrong pose however
    long a mis-registered arm lasts. An estimate beyond reach becomes ``poor_fit``; the
    reference stays the last ok estimate, so a glitch does not become the new truth.
    """

    def __init__(self, robot):
        self.robot = robot
        self.reference = None  # the last ok estimate
        self.rejected = 0
        self._rest_seconds = 0.0  # of the data since the reference, called at rest by the IMU

    def note_rest(self, seconds):
        """Count ``seconds`` of data since the last call that the IMU's rest test called at rest."""
        self._rest_seconds += float(seconds)

    def judge(self, estimate):
        """``estimate``, marked ``poor_fit`` if it is ok but beyond the robot's reach."""
        if not estimate.ok:
            return estimate
        previous = self.reference
        if previous is not None:
            reason = self._beyond_reach(previous, estimate)
            if reason:
                self.rejected += 1
                estimate.quality, estimate.reason = POOR_FIT, reason
                return estimate
        self.reference = estimate
        self._rest_seconds = 0.0
        return estimate

    def _beyond_reach(self, previous, estimate):
        dt = max(estimate.t - previous.t, 0.0)
        resting = min(self._rest_seconds, dt)
        step = np.asarray(estimate.position) - np.asarray(previous.position)
        distance = float(np.linalg.norm(step))
        if distance > 0:
            direction = step / distance
            sigma = np.hypot(_position_sigma_along(previous, direction), _position_sigma_along(estimate, direction))
            reach = (self.robot.max_speed * (dt - resting) + self.robot.rest_speed * resting
                     + CONTINUITY_SIGMAS * sigma + CONTINUITY_FLOOR_POSITION)
            if distance > reach:
                at_rest = f", {resting:.2f} s of it at rest by the IMU" if resting else ""
                return (f"implausible motion: {1e3 * distance:.1f} mm in {dt:.2f} s since the last ok estimate{at_rest} "
                        f"(the robot moves at most {1e3 * self.robot.max_speed:g} mm/s, "
                        f"{1e3 * self.robot.rest_speed:g} mm/s at rest)")
        turn = np.linalg.norm(so3_log(np.asarray(previous.rotation).T @ estimate.rotation))
        sigma = np.hypot(_rotation_sigma(previous), _rotation_sigma(estimate))
        reach = self.robot.max_angular_speed * dt + CONTINUITY_SIGMAS * sigma + CONTINUITY_FLOOR_ROTATION
        if turn > reach:
            return (f"implausible motion: {np.degrees(turn):.1f}° in {dt:.2f} s since the last ok estimate "
                    f"(the robot turns at most {np.degrees(self.robot.max_angular_speed):g} °/s)")
        return None
