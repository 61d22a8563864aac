"""Point-dipole magnetic field of external permanent magnets, world frame.

B(r) = μ0 / (4π |r|³) (3 r̂ r̂ᵀ − I) m, with r = p − p_epm (m) and m the moment vector
(A·m²); fields in T, gradients in T/m.
"""

import numpy as np

MU0_OVER_4PI = 1e-7  # T·m/A
SINGULAR_DISTANCE = 1e-6  # m; closer than this to a dipole centre the model is undefined


class SingularFieldError(ValueError):
    """The field was asked for at (numerically) the centre of a dipole."""


def dipole_field_world(r, moment_vector):
    """Field (..., 3) in T and its gradient dB/dr (..., 3, 3) in T/m of dipoles.

    ``r`` (..., 3) is the offset from each dipole centre to the field point, world frame,
    in m; ``moment_vector`` (..., 3) is each dipole's moment in A·m², world frame.
    The gradient is symmetric (the field is curl-free) and traceless (divergence-free).
    """
    r = np.asarray(r, dtype=float)
    m = np.asarray(moment_vector, dtype=float)
    dist2 = np.einsum("...i,...i->...", r, r)
    if dist2.min() < SINGULAR_DISTANCE**2:
        closest = float(np.sqrt(dist2.min()))
        raise SingularFieldError(
            f"field requested {closest:.3g} m from a dipole centre (< {SINGULAR_DISTANCE} m): "
            "the point-dipole model is singular there"
        )
    inv_d2 = 1.0 / dist2
    inv_d3 = inv_d2 * np.sqrt(inv_d2)
    r_dot_m = np.einsum("...i,...i->...", r, m)
    field = MU0_OVER_4PI * inv_d3[..., None] * (3.0 * (r_dot_m * inv_d2)[..., None] * r - m)
    k5 = (3.0 * MU0_OVER_4PI * inv_d3 * inv_d2)[..., None, None]
    outer_rm = r[..., :, None] * m[..., None, :]
    outer_rr = r[..., :, None] * r[..., None, :]
    gradient = k5 * (
        r_dot_m[..., None, None] * (np.eye(3) - 5.0 * inv_d2[..., None, None] * outer_rr)
        + outer_rm
        + np.swapaxes(outer_rm, -1, -2)
    )
    return field, gradient


def summed_field_world(position, epm_position, epm_axis, epm_moment):
    """Total field of m EPMs at ``position`` and its gradient, world frame.

    position (..., 3) m; epm_position (..., m, 3) m; epm_axis (..., m, 3) unit
    magnetisation axes; epm_moment (..., m) or (m,) moment magnitudes in A·m².
    Returns field (..., 3) in T and gradient dB/dp (..., 3, 3) in T/m.
    """
    position = np.asarray(position, dtype=float)
    moment_vector = np.asarray(epm_moment, dtype=float)[..., None] * np.asarray(epm_axis, dtype=float)
    r = position[..., None, :] - np.asarray(epm_position, dtype=float)
    field, gradient = dipole_field_world(r, moment_vector)
    return field.sum(axis=-2), gradient.sum(axis=-3)
