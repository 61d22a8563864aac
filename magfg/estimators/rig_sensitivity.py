"""How the sensor-frame field of a block moves with its pose and with the rig's unknown errors.

``rig_error_rows(R, p, epm_position, epm_axis, epm_moment)`` gives, for k EPM configurations at
one sensor pose (R world from sensor, p m world), the pose Jacobian (k, 3, 6) of Rᵀ Σ_j B_j(p)
(right perturbation [ω, v], as ``factors.models``) and its derivatives (k, 3, 6m + 9) with
respect to the rig's errors, in the order of ``magfg.estimators.noise.rig_error_sigmas``:

- per EPM j: its position offset (3, world: the magnet sits at the reported centre + δ, so
  the field moves with it, −Rᵀ∇B_j), its moment scale (Rᵀ B_j), and two tilts of its axis
  toward the unit vectors e₁, e₂ perpendicular to it (Rᵀ B_j for a moment |m_j| e: the
  dipole field is linear in the moment, so this is the exact derivative);
- per Hall axis c: gain (B_c e_c), misalignment (e_c × B: column c of −[B]×), offset (e_c).

These are a σ, not a mean, so the point dipole stands for the EPMs (a few % from the exact
cylinder). One numba kernel loops over configurations and EPMs: the block's numpy version
cost about 1 ms in every smoother update, mostly in the overhead of small-array calls.
"""

import numba
import numpy as np

from factors.compiled_rows import dipole_into
from factors.dipole import MU0_OVER_4PI


@numba.njit(cache=True)
def _perpendiculars(axis, first, second):
    """Two unit vectors perpendicular to the unit ``axis`` and to each other, into first, second (3,)."""
    h0, h1 = (1.0, 0.0) if abs(axis[0]) < 0.9 else (0.0, 1.0)  # the helper (h0, h1, 0)
    first[0], first[1], first[2] = axis[1] * 0.0 - axis[2] * h1, axis[2] * h0 - axis[0] * 0.0, axis[0] * h1 - axis[1] * h0
    norm = np.sqrt(first[0] * first[0] + first[1] * first[1] + first[2] * first[2])
    for a in range(3):
        first[a] /= norm
    second[0] = axis[1] * first[2] - axis[2] * first[1]
    second[1] = axis[2] * first[0] - axis[0] * first[2]
    second[2] = axis[0] * first[1] - axis[1] * first[0]


@numba.njit(cache=True)
def _sensor_frame(R, vector, out, sign=1.0):
    """out (3,) = sign · Rᵀ vector."""
    for x in range(3):
        out[x] = sign * (R[0, x] * vector[0] + R[1, x] * vector[1] + R[2, x] * vector[2])


@numba.njit(cache=True)
def _rows(R, p, epm_position, epm_axis, scaled_moment):
    k, m = epm_position.shape[0], epm_position.shape[1]
    J_pose = np.zeros((k, 3, 6))
    J_errors = np.zeros((k, 3, 6 * m + 9))
    r, moment, field, tilted, sensor = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    first, second, column_out = np.empty(3), np.empty(3), np.empty(3)
    gradient, unused, total_gradient, A = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    total = np.empty(3)
    for i in range(k):
        total[:] = 0.0
        total_gradient[:] = 0.0
        for j in range(m):
            axis = epm_axis[i, j]
            for a in range(3):
                r[a] = p[a] - epm_position[i, j, a]
                moment[a] = scaled_moment[j] * axis[a]
            dipole_into(r, moment, field, gradient)
            for a in range(3):
                total[a] += field[a]
                for b in range(3):
                    total_gradient[a, b] += gradient[a, b]
            column = 6 * j
            for y in range(3):  # −Rᵀ ∇B_j
                for a in range(3):
                    column_out[a] = gradient[a, y]
                _sensor_frame(R, column_out, sensor, -1.0)
                for x in range(3):
                    J_errors[i, x, column + y] = sensor[x]
            _sensor_frame(R, field, sensor)
            J_errors[i, :, column + 3] = sensor
            _perpendiculars(axis, first, second)
            for offset, direction in ((4, first), (5, second)):
                for a in range(3):
                    moment[a] = scaled_moment[j] * direction[a]
                dipole_into(r, moment, tilted, unused)
                _sensor_frame(R, tilted, sensor)
                J_errors[i, :, column + offset] = sensor
        _sensor_frame(R, total, sensor)
        hall = 6 * m
        for c in range(3):
            J_errors[i, c, hall + 3 * c] = sensor[c]  # gain
            J_errors[i, c, hall + 3 * c + 2] = 1.0  # offset
        # misalignment: column c of −[B]×
        J_errors[i, 1, hall + 1], J_errors[i, 2, hall + 1] = -sensor[2], sensor[1]
        J_errors[i, 0, hall + 4], J_errors[i, 2, hall + 4] = sensor[2], -sensor[0]
        J_errors[i, 0, hall + 7], J_errors[i, 1, hall + 7] = -sensor[1], sensor[0]
        # pose: [Rᵀ B]× (rotation), Rᵀ ∇B R (translation along the sensor axes)
        J_pose[i, 0, 1], J_pose[i, 0, 2] = -sensor[2], sensor[1]
        J_pose[i, 1, 0], J_pose[i, 1, 2] = sensor[2], -sensor[0]
        J_pose[i, 2, 0], J_pose[i, 2, 1] = -sensor[1], sensor[0]
        for x in range(3):
            for y in range(3):
                A[x, y] = R[0, x] * total_gradient[0, y] + R[1, x] * total_gradient[1, y] + R[2, x] * total_gradient[2, y]
        for x in range(3):
            for y in range(3):
                J_pose[i, x, 3 + y] = A[x, 0] * R[0, y] + A[x, 1] * R[1, y] + A[x, 2] * R[2, y]
    return J_pose, J_errors


@numba.njit(cache=True)
def _weighted_terms(R, p, epm_position, epm_axis, scaled_moment, weight):
    """(Aᵀ A (6, 6), Aᵀ B (6, 6m + 9)) of the rows A = w J_pose, B = w J_errors (weight w (k, 3) per row)."""
    J_pose, J_errors = _rows(R, p, epm_position, epm_axis, scaled_moment)
    information, cross = np.zeros((6, 6)), np.zeros((6, J_errors.shape[2]))
    for i in range(J_pose.shape[0]):
        for r in range(3):
            w2 = weight[i, r] * weight[i, r]
            for a in range(6):
                scaled = w2 * J_pose[i, r, a]
                for b in range(6):
                    information[a, b] += scaled * J_pose[i, r, b]
                for b in range(J_errors.shape[2]):
                    cross[a, b] += scaled * J_errors[i, r, b]
    return information, cross


def rig_error_information(rotation, position, epm_position, epm_axis, epm_moment, weight):
    """(Jᵀ W J (6, 6), Jᵀ W J_θ (6, 6m + 9)) of k configurations at one pose, with J the pose Jacobian
    and J_θ the rig-error derivatives of ``rig_error_rows`` and W = diag(weight²), weight (k, 3)
    per row (1/σ, 1/T)."""
    return _weighted_terms(*_fresh(rotation, position, epm_position, epm_axis),
                           MU0_OVER_4PI * np.array(epm_moment, dtype=float), *_fresh(weight))


def rig_error_rows(rotation, position, epm_position, epm_axis, epm_moment):
    """(pose Jacobian (k, 3, 6), rig-error derivatives (k, 3, 6m + 9)) of k configurations
    (epm_position, epm_axis (k, m, 3) world) at one pose; see the module docstring."""
    return _rows(*_fresh(rotation, position, epm_position, epm_axis), MU0_OVER_4PI * np.asarray(epm_moment, dtype=float))


def _fresh(*arrays):
    """Fresh, writeable C-order float copies: numba compiles a kernel anew for read-only or
    Fortran-order arrays (as GTSAM returns), which would land in a session's first blocks."""
    return tuple(np.array(a, dtype=float, order="C") for a in arrays)
