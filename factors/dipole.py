"""Point-dipole magnetic field of external permanent magnets, world frame.

B(r) = μ0 / (4π |r|³) (3 r̂ r̂ᵀ − I) m, with r = p − p_epm (m) and m the moment vector
(A·m²); fields in T, gradients in T/m.
"""

import numpy as np

MU0_OVER_4PI = 1e-7  # T·m/A
SINGULAR_DISTANCE = 1e-6  # m; closer than this to a dipole centre the model is undefined


class SingularFieldError(ValueError):
    """The field was asked for at (numerically) the centre of a dipole."""


def _dipole_terms(r, m):
    """Field (..., 3) in T of each dipole and the factors of its gradient (T/m).

    ``m`` is the moment vector scaled by μ0 / 4π (T·m³). With k = 3 / |r|⁵, u = k r,
    h = m − 5/2 (r·m) r / |r|² and c = k (r·m), the gradient
    k ((r·m) I + r mᵀ + m rᵀ − 5 (r·m) r rᵀ / |r|²) is c I + u hᵀ + h uᵀ (see ``_gradient``).
    Returns field, u, h (..., 3) and c (...,).
    """
    dist2 = np.einsum("...i,...i->...", r, r)
    if dist2.min() < SINGULAR_DISTANCE**2:
        closest = float(np.sqrt(dist2.min()))
        raise SingularFieldError(
            f"field requested {closest:.3g} m from a dipole centre (< {SINGULAR_DISTANCE} m): "
            "the point-dipole model is singular there"
        )
    inv_d2 = 1.0 / dist2
    inv_d3 = inv_d2 * np.sqrt(inv_d2)
    three_inv_d2 = 3.0 * inv_d2
    r_dot_m = np.einsum("...i,...i->...", r, m)
    along = (r_dot_m * three_inv_d2)[..., None] * r  # 3 (r·m) r / |r|²
    field = inv_d3[..., None] * (along - m)
    k5 = inv_d3 * three_inv_d2
    return field, k5[..., None] * r, m - (5.0 / 6.0) * along, k5 * r_dot_m


def _gradient(uh, c):
    """Gradient c I + U + Uᵀ (..., 3, 3) in T/m from U = u hᵀ (..., 3, 3) and c (...,), or their sums
    over dipoles; exactly symmetric."""
    gradient = uh + uh.swapaxes(-1, -2)
    # A fresh C-contiguous array, so this reshape is a view and [..., ::4] its diagonal.
    gradient.reshape(gradient.shape[:-2] + (9,))[..., ::4] += c[..., None]
    return gradient


def dipole_field_world(r, moment_vector):
    """Field (..., 3) in T and its gradient dB/dr (..., 3, 3) in T/m of dipoles.

    ``r`` (..., 3) is the offset from each dipole centre to the field point, world frame,
    in m; ``moment_vector`` (..., 3) is each dipole's moment in A·m², world frame.
    The gradient is symmetric (the field is curl-free) and traceless (divergence-free).
    """
    r = np.asarray(r, dtype=float)
    field, u, h, c = _dipole_terms(r, MU0_OVER_4PI * np.asarray(moment_vector, dtype=float))
    return field, _gradient(u[..., :, None] * h[..., None, :], c)


def summed_field_world(position, epm_position, epm_axis, epm_moment):
    """Total field of m EPMs at ``position`` and its gradient, world frame.

    position (..., 3) m; epm_position (..., m, 3) m; epm_axis (..., m, 3) unit
    magnetisation axes; epm_moment (..., m) or (m,) moment magnitudes in A·m².
    Returns field (..., 3) in T and gradient dB/dp (..., 3, 3) in T/m.
    """
    position = np.asarray(position, dtype=float)
    scaled_moment = MU0_OVER_4PI * np.asarray(epm_moment, dtype=float)  # T·m³
    r = position[..., None, :] - np.asarray(epm_position, dtype=float)
    field, u, h, c = _dipole_terms(r, scaled_moment[..., None] * np.asarray(epm_axis, dtype=float))
    # Σ_j u_j h_jᵀ over the EPMs is one (3 × m)(m × 3) product per field point.
    return field.sum(axis=-2), _gradient(u.swapaxes(-1, -2) @ h, c.sum(axis=-1))
