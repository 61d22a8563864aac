"""Compiled (numba) field and gradient of the EPMs at a few points, for factor callbacks.

A GTSAM ``CustomFactor`` calls back into Python at every linearization. For the few
configurations of one block, numpy's per-call overhead (dozens of small-array calls through
``factors.models``) costs about ten times the arithmetic; a callback that runs this kernel
instead gives the same numbers (to rounding) in a fraction of the time.

``summed_field_gradient(points, epm_position, epm_axis, epm_moment, kind, radius, length)``:
the summed field (k, 3) T and gradient (k, 3, 3) T/m, world frame, of the EPMs at k points,
for the point dipole (``DIPOLE``) or the exact cylinder of ``factors.cylinder`` (``CYLINDER``),
where, as in the estimators' ``CylinderField(inside="dipole")``, a point inside a magnet gets the
dipole field of all EPMs. ``kernel_spec(field_model)`` maps a field model to (kind, radius,
length), or None for one this kernel does not compute (then callers keep the numpy path).
"""

import math

import numba
import numpy as np

from factors.cylinder import _ZERO_AXIS as _CYLINDER_ZERO_AXIS
from factors.cylinder import CylinderField, _field_kernel
from factors.dipole import MU0_OVER_4PI, SINGULAR_DISTANCE, SingularFieldError, summed_field_world

DIPOLE, CYLINDER = 0, 1
_OK, _SINGULAR, _ZERO_AXIS, _NON_FINITE = 0, 1, 2, 3


def warm_up_configuration(n_epms):
    """(epm_position, epm_axis) (1, m, 3), world: EPM j at j + 1 m along x, axes along z, metres from
    any sensor near the origin; the configuration on which estimators run their kernels once when
    built, so that numba compiles them then and not in a live session's first block."""
    epm_position = np.tile([[1.0, 0.0, 0.0]], (1, n_epms, 1)) * (1.0 + np.arange(n_epms))[None, :, None]
    return epm_position, np.tile([[0.0, 0.0, 1.0]], (1, n_epms, 1))


def kernel_spec(field_model):
    """(kind, radius m, length m) of a field model this module computes, else None."""
    if field_model is summed_field_world:
        return DIPOLE, 1.0, 1.0
    if isinstance(field_model, CylinderField) and field_model.inside == "dipole":
        return CYLINDER, float(field_model.radius), float(field_model.length)
    return None


@numba.njit(cache=True)
def so3_exp_into(phi, out):
    """out (3, 3) = Exp(φ) of a rotation vector (rad): Rodrigues, with ``factors.lie.so3_exp``'s series
    below 1e-8 rad; no allocation (kernels run it at every IMU sample)."""
    theta = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if theta < 1e-8:
        a, b = 1.0 - theta * theta / 6.0, 0.5 - theta * theta / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    x, y, z = phi[0], phi[1], phi[2]
    W = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
    for i in range(3):
        for j in range(3):
            WW = W[i][0] * W[0][j] + W[i][1] * W[1][j] + W[i][2] * W[2][j]
            out[i, j] = (1.0 if i == j else 0.0) + a * W[i][j] + b * WW


@numba.njit(cache=True)
def mat3_into(a, b, out):
    """out = a b of 3 × 3 matrices (out must not alias a or b), as plain loops (numba's @ calls BLAS:
    microseconds on 3 × 3)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@numba.njit(cache=True)
def dipole_into(r, moment_vector, field, gradient):
    """Field (3,) T and gradient (3, 3) T/m of a dipole of moment vector μ0/4π·m (T·m³) at offset r (m),
    into the given ``field`` and ``gradient``."""
    d2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    inv_d2 = 1.0 / d2
    inv_d3 = inv_d2 * np.sqrt(inv_d2)
    r_dot_m = r[0] * moment_vector[0] + r[1] * moment_vector[1] + r[2] * moment_vector[2]
    for a in range(3):
        field[a] = inv_d3 * (3.0 * r_dot_m * inv_d2 * r[a] - moment_vector[a])
    k5 = 3.0 * inv_d3 * inv_d2
    for a in range(3):
        h_a = moment_vector[a] - 2.5 * r_dot_m * inv_d2 * r[a]
        for b in range(3):
            h_b = moment_vector[b] - 2.5 * r_dot_m * inv_d2 * r[b]
            gradient[a, b] = k5 * (r[a] * h_b + h_a * r[b])
        gradient[a, a] += k5 * r_dot_m


@numba.njit(cache=True)
def _dipole_sum(point, epm_position, epm_axis, scaled_moment, field, gradient):
    """Add the dipole field and gradient of every EPM at ``point`` into field (3,), gradient (3, 3);
    False if the point is (numerically) at a dipole centre."""
    r, moment_vector, f, g = np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3))
    for j in range(epm_position.shape[0]):
        for a in range(3):
            r[a] = point[a] - epm_position[j, a]
            moment_vector[a] = scaled_moment[j] * epm_axis[j, a]
        if r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < SINGULAR_DISTANCE * SINGULAR_DISTANCE:
            return False
        dipole_into(r, moment_vector, f, g)
        field += f
        gradient += g
    return True


@numba.njit(cache=True)
def summed_field_gradient(points, epm_position, epm_axis, epm_moment, kind, radius, length):
    """Field (k, 3) T, gradient (k, 3, 3) T/m and a status code of the EPMs at points (k, 3) m;
    epm_position, epm_axis (k, m, 3) world, epm_moment (m,) A·m² (module docstring)."""
    k, m = epm_position.shape[0], epm_position.shape[1]
    field, gradient = np.zeros((k, 3)), np.zeros((k, 3, 3))
    for i in range(k):
        for a in range(3):
            if not np.isfinite(points[i, a]):
                return field, gradient, _NON_FINITE
    scaled_moment = MU0_OVER_4PI * epm_moment
    if kind == DIPOLE:
        for i in range(k):
            if not _dipole_sum(points[i], epm_position[i], epm_axis[i], scaled_moment, field[i], gradient[i]):
                return field, gradient, _SINGULAR
        return field, gradient, _OK
    moment = np.empty((1, k, m))
    for i in range(k):
        moment[0, i, :] = epm_moment
    size = np.full((1, k, m), radius)
    long = np.full((1, k, m), length)
    cylinder_field, cylinder_gradient, inside, _, status = _field_kernel(
        points.reshape(1, k, 3), epm_position.reshape(1, k, m, 3), epm_axis.reshape(1, k, m, 3), moment, size, long)
    if status == _CYLINDER_ZERO_AXIS:
        return field, gradient, _ZERO_AXIS
    for i in range(k):
        if inside[0, i]:
            if not _dipole_sum(points[i], epm_position[i], epm_axis[i], scaled_moment, field[i], gradient[i]):
                return field, gradient, _SINGULAR
        else:
            field[i] = cylinder_field[0, i]
            gradient[i] = cylinder_gradient[0, i]
    return field, gradient, _OK


def raise_for_status(status):
    """The error the numpy models raise for a kernel status code (nothing for ``_OK``)."""
    if status == _SINGULAR:
        raise SingularFieldError(f"field requested within {SINGULAR_DISTANCE} m of a dipole centre: "
                                 "the point-dipole model is singular there")
    if status == _ZERO_AXIS:
        raise ValueError("an EPM magnetisation axis is the zero vector")
    if status == _NON_FINITE:
        raise ValueError("field requested at a non-finite position")
