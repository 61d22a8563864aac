"""Minimal, exact SO(3)/SE(3) helpers in numpy, batched over leading axes.

Conventions match GTSAM: a pose is (R, p) with R the world-from-sensor rotation and p
the sensor position in the world frame; tangent vectors are ξ = [ω, v] (rad, m), and
``se3_retract`` is GTSAM's Pose3 Expmap applied on the right, T·Exp(ξ).

These run once per filter step on tiny arrays, where each numpy call costs microseconds,
so constants are built once and the formulas use as few calls as they can.
"""

import numpy as np

_SMALL_ANGLE = 1e-8  # rad; below this, second-order Taylor expansions are exact to double precision
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False

# [w]× flattened row-major is w @ _HAT_BASIS: entry (i, j) is −ε_ijk w_k. Every column holds
# at most one ±1, so the product is exact (each entry is ±w_k or 0).
_HAT_BASIS = np.zeros((3, 9))
for _k, (_i, _j) in enumerate([(2, 1), (0, 2), (1, 0)]):
    _HAT_BASIS[_k, 3 * _i + _j], _HAT_BASIS[_k, 3 * _j + _i] = 1.0, -1.0
del _k, _i, _j
_HAT_BASIS_OMEGA = np.concatenate([_HAT_BASIS, np.zeros((3, 9))])  # [ω]× from ξ = [ω, v]: ξ @ this
_HAT_BASIS.flags.writeable = _HAT_BASIS_OMEGA.flags.writeable = False


def hat(w):
    """Skew-symmetric matrices [w]× of shape (..., 3, 3) from vectors w of shape (..., 3)."""
    w = np.asarray(w, dtype=float)
    return (w @ _HAT_BASIS).reshape(w.shape[:-1] + (3, 3))


def _rodrigues_coefficients(theta):
    """Return a = sin θ / θ, b = (1 − cos θ) / θ², c = (θ − sin θ) / θ³, safe at θ → 0."""
    small = theta < _SMALL_ANGLE
    any_small = np.count_nonzero(small) > 0  # cheaper than small.any() on tiny arrays
    t = np.where(small, 1.0, theta) if any_small else theta
    sin, cos, t2 = np.sin(t), np.cos(t), t * t
    a, b, c = sin / t, (1.0 - cos) / t2, (t - sin) / (t2 * t)
    if any_small:
        theta2 = theta**2
        a = np.where(small, 1.0 - theta2 / 6.0, a)
        b = np.where(small, 0.5 - theta2 / 24.0, b)
        c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, c)
    return a, b, c


def so3_exp(w):
    """Rotation matrices Exp(w), shape (..., 3, 3), from rotation vectors w (..., 3) in rad."""
    w = np.asarray(w, dtype=float)
    a, b, _ = _rodrigues_coefficients(np.linalg.norm(w, axis=-1))
    W = hat(w)
    return _EYE3 + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R):
    """Rotation vectors (..., 3) in rad of rotation matrices R (..., 3, 3); angle in [0, π]."""
    R = np.asarray(R, dtype=float)
    cos_theta = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin_theta = np.linalg.norm(vee, axis=-1) / 2.0
    theta = np.arctan2(sin_theta, cos_theta)
    small = theta < _SMALL_ANGLE
    near_pi = theta > np.pi - 1e-3
    safe_sin = np.where(small | near_pi, 1.0, sin_theta)
    w = np.where(small, 0.5, theta / (2.0 * safe_sin))[..., None] * vee
    if np.any(near_pi):
        # Near π, sin θ is tiny; the axis a comes from (sym(R) − cos θ I) / (1 − cos θ) = a aᵀ.
        sym = 0.5 * (R + np.swapaxes(R, -1, -2)) - cos_theta[..., None, None] * _EYE3
        outer = sym / (1.0 - cos_theta)[..., None, None]
        k = np.argmax(np.diagonal(outer, axis1=-2, axis2=-1), axis=-1)
        column = np.take_along_axis(outer, k[..., None, None], axis=-1)[..., 0]
        axis = column / np.linalg.norm(column, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * vee, axis=-1) < 0.0, -1.0, 1.0)
        w = np.where(near_pi[..., None], (sign * theta)[..., None] * axis, w)
    return w


def se3_retract(R, p, xi):
    """T·Exp(ξ) for poses (R (..., 3, 3), p (..., 3)) and tangents ξ = [ω, v] (..., 6).

    Returns the new (R, p). Identical to GTSAM's ``Pose3.retract`` with its Expmap
    retraction: R' = R Exp(ω), p' = p + R J_l(ω) v with J_l the SO(3) left Jacobian.
    """
    xi = np.asarray(xi, dtype=float)
    w, v = xi[..., :3], xi[..., 3:]
    _, b, c = _rodrigues_coefficients(np.sqrt(np.einsum("...i,...i->...", w, w)))
    W = (xi @ _HAT_BASIS_OMEGA).reshape(xi.shape[:-1] + (3, 3))  # [ω]×
    left_jacobian = _EYE3 + b[..., None, None] * W + c[..., None, None] * (W @ W)
    # Exp(ω) = I + a W + b W² = I + J_l(ω) W (as W³ = −θ² W), so R' = R + (R J_l) W.
    RJ = R @ left_jacobian
    return R + RJ @ W, p + (RJ @ v[..., None])[..., 0]
