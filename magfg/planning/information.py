"""Pose information of EPM configurations and the D-optimal gain.

A configuration (EPM positions and axes, world frame) read at pose T = (R, p) gives the rows of
the paper's measurement h: the sensor-frame field B (3 rows), its norm |B| (1 row) and, once per
block, the sensor-frame up direction G (3 rows). Their Jacobians with respect to the right
perturbation ξ = [ω, v] come from ``factors.models`` (analytic, vectorized over poses ×
candidates × configurations); the information is Λ = Σ Jᵀ W J with W the inverse noise
variances. The D-optimal gain of a candidate is log det(Λ0 + Λ) − log det(Λ0), with Λ0 the
current posterior information (inverse covariance, tangent order [ω, v], 1/rad² and 1/m²).
"""

from dataclasses import dataclass

import numpy as np

from factors.models import field_and_norm_in_sensor, field_in_sensor, gravity_direction


@dataclass(frozen=True)
class InformationWeights:
    """Inverse noise variances of h's rows: field (3,) 1/T² per sensor axis, norm 1/T², up direction 1/(unit)²;
    ``field_range`` T: a configuration whose field reaches it on any sensor axis saturates the Hall sensor
    and gives no field information (None: no range)."""

    field: np.ndarray
    norm: float
    gravity: float
    field_range: float | None = None

    @classmethod
    def paper(cls, rig):
        """The paper's Table I R (rig.toml [ekf]), as the EKF weighs its rows."""
        return cls(field=1.0 / np.asarray(rig.ekf.r_field, dtype=float), norm=1.0 / rig.ekf.r_field_norm,
                   gravity=1.0 / rig.ekf.r_gravity, field_range=rig.magnetometer.range)

    @classmethod
    def sensor(cls, rig):
        """The sensors' own noise: the Hall σ per axis (and on the norm), the accelerometer's σ / |g| on
        the up direction; no norm row counted twice (``norm`` 0: it repeats the field's information)."""
        sigma_up = rig.imu.accel_noise / np.linalg.norm(rig.gravity_world)
        return cls(field=np.full(3, 1.0 / rig.magnetometer.noise**2), norm=0.0, gravity=1.0 / sigma_up**2,
                   field_range=rig.magnetometer.range)


def field_information(rotation, position, epm_position, epm_axis, epm_moment, weights, field_model):
    """Λ (..., 6, 6) of the field and norm rows of the configurations along axis −3 of ``epm_position``.

    rotation (..., 3, 3) world from sensor and position (..., 3) m broadcast against the
    configurations' leading axes: epm_position, epm_axis (..., L, m, 3) world, epm_moment (m,)
    A·m². Units 1/rad², 1/(rad·m), 1/m² in the tangent order [ω, v].
    """
    R = np.asarray(rotation, dtype=float)[..., None, :, :]
    p = np.asarray(position, dtype=float)[..., None, :]
    if not weights.norm:
        field, J_field = field_in_sensor(R, p, epm_position, epm_axis, epm_moment, field_model)
    else:
        field, J_field, _, J_norm = field_and_norm_in_sensor(R, p, epm_position, epm_axis, epm_moment, field_model)
    if weights.field_range is not None:  # saturated configurations: rows of zero weight
        J_field = J_field * (np.abs(field).max(axis=-1) < weights.field_range)[..., None, None]
    information = np.einsum("...lri,r,...lrj->...ij", J_field, weights.field, J_field, optimize=True)
    if weights.norm:
        if weights.field_range is not None:
            J_norm = J_norm * (np.abs(field).max(axis=-1) < weights.field_range)[..., None, None]
        information = information + weights.norm * np.einsum("...lri,...lrj->...ij", J_norm, J_norm, optimize=True)
    return information


def gravity_information(rotation, up_world, weights, blocks=1):
    """Λ (..., 6, 6) of ``blocks`` up-direction row sets (one per block, as in the paper's h) at
    rotations (..., 3, 3); ``up_world`` (3,) the world up direction."""
    _, J_up = gravity_direction(np.asarray(rotation, dtype=float), up_world)
    return (blocks * weights.gravity) * np.einsum("...ri,...rj->...ij", J_up, J_up)


def pose_information(rotation, position, epm_position, epm_axis, epm_moment, weights, field_model, up_world,
                     blocks=1):
    """``field_information`` plus ``gravity_information`` of ``blocks`` blocks: a block's whole Λ."""
    return (field_information(rotation, position, epm_position, epm_axis, epm_moment, weights, field_model)
            + gravity_information(rotation, up_world, weights, blocks))


def log_det_gain(prior_information, information):
    """log det(Λ0 + Λ) − log det(Λ0) (nats), batched; Λ0 must be positive definite."""
    sign0, logdet0 = np.linalg.slogdet(prior_information)
    if np.any(sign0 <= 0):
        raise ValueError("the prior information must be positive definite (a finite posterior covariance)")
    return np.linalg.slogdet(prior_information + information)[1] - logdet0
