"""Sensor-frame measurement models with analytic Jacobians on SE(3).

Pose T = (R, p): R (..., 3, 3) world-from-sensor rotation, p (..., 3) sensor position in
the world frame (m). Jacobians are with respect to the right perturbation T·Exp(ξ),
ξ = [ω, v] (rad, m), so they have 6 columns: d/dω then d/dv. To first order the
perturbation moves R → R (I + [ω]×) and p → p + R v.

``field_model`` is the EPMs' world-frame field model (see ``factors.field_model``); the
default is the point dipole.
"""

import numpy as np

from factors.dipole import summed_field_world
from factors.lie import hat


def _rotate_to_sensor(R, vector_world):
    return np.einsum("...ji,...j->...i", R, vector_world)


def _field_rows(R, field_world, gradient_world):
    """Rᵀ B and its Jacobian (..., 3, 6) from the world field and gradient at p."""
    field_sensor = _rotate_to_sensor(R, field_world)
    d_translation = np.swapaxes(R, -1, -2) @ gradient_world @ R
    return field_sensor, np.concatenate([hat(field_sensor), d_translation], axis=-1)


def _norm_rows(R, field_world, gradient_world):
    """|B| and its Jacobian (..., 1, 6) from the world field and gradient at p."""
    norm = np.linalg.norm(field_world, axis=-1)
    unit = field_world / norm[..., None]
    d_translation = np.einsum("...i,...ij,...jk->...k", unit, gradient_world, R)
    jacobian = np.concatenate([np.zeros_like(d_translation), d_translation], axis=-1)
    return norm, jacobian[..., None, :]


def field_in_sensor(R, p, epm_position, epm_axis, epm_moment, field_model=summed_field_world):
    """Summed EPM field in the sensor frame, Rᵀ Σ_j B_j(p), and its Jacobian.

    EPM arrays as in ``factors.dipole.summed_field_world`` (world frame). Returns the
    field (..., 3) in T and the Jacobian (..., 3, 6) in T/rad and T/m.
    """
    R = np.asarray(R, dtype=float)
    return _field_rows(R, *field_model(p, epm_position, epm_axis, epm_moment))


def field_norm(R, p, epm_position, epm_axis, epm_moment, field_model=summed_field_world):
    """Norm of the summed EPM field |Σ_j B_j(p)| in T and its Jacobian (..., 1, 6).

    Frame-independent: the rotation columns are zero; R is needed only to express the
    translation perturbation, which is along the sensor axes.
    """
    R = np.asarray(R, dtype=float)
    return _norm_rows(R, *field_model(p, epm_position, epm_axis, epm_moment))


def field_and_norm_in_sensor(R, p, epm_position, epm_axis, epm_moment, field_model=summed_field_world):
    """``field_in_sensor`` and ``field_norm`` from one evaluation of the field model:
    field (..., 3), its Jacobian (..., 3, 6), norm (...,), its Jacobian (..., 1, 6)."""
    R = np.asarray(R, dtype=float)
    field_world, gradient_world = field_model(p, epm_position, epm_axis, epm_moment)
    return _field_rows(R, field_world, gradient_world) + _norm_rows(R, field_world, gradient_world)


def gravity_direction(R, up_world):
    """Unit 'up' direction in the sensor frame, Rᵀ û, and its Jacobian (..., 3, 6).

    ``up_world`` (..., 3) is the world up direction, û = −g/|g|. An accelerometer at rest
    reads specific force along +û, so the model is compared with accel/|accel|.
    """
    R = np.asarray(R, dtype=float)
    up_world = np.asarray(up_world, dtype=float)
    up_world = up_world / np.sqrt(np.sum(up_world * up_world, axis=-1, keepdims=True))
    up_sensor = _rotate_to_sensor(R, up_world)
    jacobian = np.zeros(up_sensor.shape + (6,))
    jacobian[..., :3] = hat(up_sensor)
    return up_sensor, jacobian


def per_epm_fields(position, epm_position, epm_axis, epm_moment, field_model=summed_field_world):
    """Each EPM's own world-frame field at ``position`` and its gradient, in one model call.

    EPM arrays as in ``factors.dipole.summed_field_world``; every EPM is handed to the model
    as a one-magnet rig on its own axis. Returns fields (..., m, 3) T and gradients
    (..., m, 3, 3) T/m; their sums over the EPM axis are the summed model's field and gradient.
    """
    position = np.asarray(position, dtype=float)[..., None, :]
    moment = np.asarray(epm_moment, dtype=float)[..., None]
    return field_model(position, np.asarray(epm_position, dtype=float)[..., None, :],
                       np.asarray(epm_axis, dtype=float)[..., None, :], moment)


def calibrated_field_in_sensor(R, p, epm_position, epm_axis, epm_moment, moment_scale, hall_offset,
                               field_model=summed_field_world):
    """Hall reading model with a self-calibrated rig, Rᵀ Σ_j s_j B_j(p) + o, and its Jacobians.

    moment_scale s (m,) multiplies each EPM's reported moment (dimensionless); hall_offset o
    (3,) T is added in the sensor frame. Returns the field (..., 3) T and the Jacobians with
    respect to the pose (..., 3, 6), the offset (3, 3) (the identity) and the scales
    (..., 3, m): column j is Rᵀ B_j(p), the EPM's own field at its reported moment.
    """
    R = np.asarray(R, dtype=float)
    fields, gradients = per_epm_fields(p, epm_position, epm_axis, epm_moment, field_model)
    scale = np.asarray(moment_scale, dtype=float)
    field_world = scale @ fields  # Σ_j s_j B_j
    gradient_world = np.tensordot(gradients, scale, axes=([-3], [0]))
    field_sensor, J_pose = _field_rows(R, field_world, gradient_world)
    J_scale = np.swapaxes(fields @ R, -1, -2)  # column j: Rᵀ B_j
    return field_sensor + np.asarray(hall_offset, dtype=float), J_pose, np.eye(3), J_scale
