"""Exact field of uniformly, axially magnetised solid cylinders (the EPMs), world frame.

A cylinder of radius R, length L = 2h and moment m (A·m²) along the unit axis a has the
polarization J = μ0 m / (π R² L) (T). Lengths are made dimensionless by R; in the magnet's
frame (ρ radial, z along a) each end ζ_± = z ± h contributes, with s_± = ±1,
D = (1 + ρ)² + ζ², D' = (1 − ρ)² + ζ², kc = √(D'/D), γ = (1 − ρ)/(1 + ρ):

    B_ρ/ρ   = (4/π)   Σ s P / D^{3/2}                                  (Derby & Olbert 2010)
    B_z     = 1/(π(1+ρ)) Σ s ζ (K + (1 − γ) G) / √D
    ∂_z B_ρ = (4ρ/π)  Σ s ζ (P/D + Q/D') / D^{3/2}                      (edge loops, below)
    ∂_z B_z = (1/π)   Σ s ((1 − ρ) Q/D' + (1 + ρ) S/D) / √D

in units of J (field) and J/R (gradient), with Bulirsch's cel(kc, p, a, b) in
Q = cel(kc, 1, 1, 0), S = cel(kc, 1, 0, 1) = Q − k² P, K = Q + S, P = cel(kc, 1, 1, −1)/k²
(k² = 4ρ/D) and G = cel(kc, γ², 0, γ). The z-derivatives are the fields of the two edge
current loops (the magnet is a solenoid of surface current M, so ∂_z B = M (B_loop(ζ_+) −
B_loop(ζ_−))); the rest of the gradient follows from div B = 0 and curl B = 0 outside the
magnet: ∂_ρ B_z = ∂_z B_ρ and ∂_ρ B_ρ = −∂_z B_z − B_ρ/ρ.

Numerics: P and G are cancellation-prone as written (P ~ k² on the axis; γ → 0 on the
cylinder ρ = 1); both start from Bulirsch's first step done analytically, P divided by k²
and G scaled by |γ|, so neither has a cancellation or a division by zero anywhere outside
the magnet. Beyond the faces (ρ < 1) B_z sums O(1) end terms into an O((R/r)³) field and
so loses about log10((r/R)³) digits far away (against 50-digit arithmetic on the axis:
2e-12 relative at 20 radii, 4e-11 at 100); everything else is good to a few 1e-16
(1e-14 at 20 radii). Points inside, on or within SURFACE_MARGIN radii of a magnet raise
``InsideMagnetError``.
"""

import math
from dataclasses import dataclass, field as dataclass_field

import numpy as np

from factors.dipole import MU0_OVER_4PI, SingularFieldError, summed_field_world

SURFACE_MARGIN = 1e-9  # radii; closer than this to a magnet's surface (or inside) the field is refused
# Bulirsch's stopping test on the arithmetic-geometric mean (AGM) of (1, kc) that cel runs:
# once the AGM's relative gap is below this, the error of cel is about its square (1e-16).
CEL_TOLERANCE = 1e-8


class InsideMagnetError(SingularFieldError):
    """The field was asked for inside, on or within SURFACE_MARGIN of a cylindrical magnet."""


def cel_steps(kc_min):
    """Number of Bulirsch steps that bring cel(kc, p, a, b) to double precision for all kc ≥ kc_min.

    The AGM gap shrinks faster for larger kc, so the smallest kc of a batch sets one fixed
    count for the whole batch: 1 step at kc = 1, 4-5 in the rig's workspace, 8 at kc = 1e-9
    (outside SURFACE_MARGIN, kc > 4e-10: kc is about half the distance to the edge ring).
    """
    em, qc, e = 1.0, kc_min, kc_min
    steps = 1
    while abs(em - qc) > em * CEL_TOLERANCE:
        em += qc
        qc = 2.0 * math.sqrt(e)
        e = qc * em
        steps += 1
    return steps


def _cel_channels(kc, q):
    """P = cel(kc, 1, 1, −1)/k², Q = cel(kc, 1, 1, 0) and G = q·cel(kc, q², 0, 1), flat kc and q.

    Bulirsch's iteration (1969) on three (a, b, p) channels sharing kc, laid end to end in
    one flat array so that each step is a few same-shape numpy operations. After the
    analytic first step the P channel is divided by k² = 1 − kc² and the G channel's a and p
    are multiplied by q, so neither cancels nor divides by zero (q = 0 gives π/(2 kc)).
    """
    kc_min = kc.min()
    if not np.isfinite(kc_min):
        raise ValueError("field requested at a non-finite position")
    n = kc.size
    kc3 = np.concatenate([kc, kc, kc])
    em = 1.0 + kc3
    qc = 2.0 * np.sqrt(kc3)
    e = qc * em
    ones = np.ones(2 * n)
    q3 = np.concatenate([ones, q])
    q2 = q3 * q3
    a = np.concatenate([np.zeros(n), ones])
    b = np.concatenate([-2.0 / em[:n], 2.0 * kc, ones[:n] + 1.0])
    p = np.concatenate([em[: 2 * n], kc + q2[2 * n :]])
    for _ in range(cel_steps(kc_min) - 1):
        ratio = e / p
        a, b, p = a + q2 * b / p, 2.0 * (b + a * ratio), p + q2 * ratio
        em += qc
        qc = 2.0 * np.sqrt(e)
        e = qc * em
    result = (0.5 * np.pi) * (q3 * b + a * em) / (em * (q3 * em + p))
    return result[:n], result[n : 2 * n], result[2 * n :]


def _axial_field(rho, z, h):
    """B_ρ/ρ, B_z, ∂_z B_ρ, ∂_z B_z, flat, at ρ and z (radii, any shape; h the half-length
    in radii, broadcastable), in units J and J/R.

    The two ends are laid end to end ([ζ_+, ζ_−]), so Σ s f is f[:n] − f[n:].
    """
    n = rho.size
    zeta = np.concatenate([(z + h).ravel(), (z - h).ravel()])
    rho = rho.ravel()
    rho2 = np.concatenate([rho, rho])
    zeta2 = zeta * zeta
    d_plus = (1.0 + rho2) ** 2 + zeta2
    d_minus = (1.0 - rho2) ** 2 + zeta2
    root = np.sqrt(d_plus)
    kc = np.sqrt(d_minus) / root
    gamma = (1.0 - rho) / (1.0 + rho)
    abs_gamma = np.abs(gamma)
    P, Q, G = _cel_channels(kc, np.concatenate([abs_gamma, abs_gamma]))
    S = Q - (4.0 * rho2 / d_plus) * P
    P_over_root3 = P / (root * d_plus)
    Q_over_d_minus = Q / d_minus
    signed_gamma = np.sign(gamma) * (1.0 - gamma)

    def ends(f):
        return f[:n] - f[n:]

    br_over_rho = (4.0 / np.pi) * ends(P_over_root3)
    bz = ends(zeta * (Q + S + np.concatenate([signed_gamma, signed_gamma]) * G) / root) / (np.pi * (1.0 + rho))
    dz_br = (4.0 / np.pi) * rho * ends(zeta * (P_over_root3 / d_plus + Q_over_d_minus / (root * d_plus)))
    dz_bz = ends(((1.0 - rho2) * Q_over_d_minus + (1.0 + rho2) * S / d_plus) / root) / np.pi
    return br_over_rho, bz, dz_br, dz_bz


def _inside(rho, z, h):
    """Which (point, EPM) pairs (ρ, z in radii; h the half-length) are inside or on a magnet."""
    return (rho <= 1.0 + SURFACE_MARGIN) & (np.abs(z) <= h + SURFACE_MARGIN)


def _refuse_inside(rho, z, h):
    """Raise InsideMagnetError if any point (ρ, z in radii; h the half-length) is inside or on a magnet."""
    inside = _inside(rho, z, h)
    if inside.any():
        i = np.unravel_index(np.flatnonzero(inside)[0], inside.shape)
        raise InsideMagnetError(
            f"field requested inside or on the surface of a cylindrical magnet ({inside.sum()} point(s); "
            f"e.g. ρ = {rho[i]:.6g} radii, z = {z[i]:.6g} radii from its centre, half-length "
            f"{np.broadcast_to(h, z.shape)[i]:.6g} radii): the exterior field model does not apply there"
        )


def _check_geometry(radius, length):
    """radius and length (m) as float arrays, refused unless positive and finite."""
    radius = np.asarray(radius, dtype=float)
    length = np.asarray(length, dtype=float)
    if not (np.isfinite(radius).all() and np.isfinite(length).all() and radius.min() > 0 and length.min() > 0):
        raise ValueError(f"cylinder radius and length must be positive and finite (m), got {radius} and {length}")
    return radius, length


def summed_cylinder_field_world(position, epm_position, epm_axis, epm_moment, radius, length):
    """Total field of m cylindrical EPMs at ``position`` and its gradient, world frame.

    position (..., 3) m; epm_position (..., m, 3) m, each magnet's centre; epm_axis
    (..., m, 3) unit magnetisation axes (a non-unit axis scales the moment, as for the
    dipole); epm_moment (..., m) or (m,) moment magnitudes in A·m²; radius and length in m,
    scalars or per EPM (m,). Returns field (..., 3) in T and gradient dB/dp (..., 3, 3) in
    T/m, symmetric and traceless. Raises InsideMagnetError at points inside or on a magnet.
    """
    return _summed_field(position, epm_position, epm_axis, epm_moment, *_check_geometry(radius, length))


def _magnet_coordinates(position, epm_position, epm_axis, radius):
    """Offsets r (..., m, 3) in radii and unit axes of each point from each EPM, the axes' norms."""
    r = np.asarray(position, dtype=float)[..., None, :] - np.asarray(epm_position, dtype=float)
    axis = np.asarray(epm_axis, dtype=float)
    if axis.shape != r.shape:
        shape = np.broadcast_shapes(axis.shape, r.shape)
        axis, r = np.broadcast_to(axis, shape), np.broadcast_to(r, shape)
    axis_norm = np.sqrt(np.einsum("...i,...i->...", axis, axis))
    if axis_norm.min() == 0.0:
        raise ValueError("an EPM magnetisation axis is the zero vector")
    return r / radius[..., None], axis / axis_norm[..., None], axis_norm


def _summed_field(position, epm_position, epm_axis, epm_moment, radius, length):
    """``summed_cylinder_field_world`` with radius and length already checked."""
    r, axis, axis_norm = _magnet_coordinates(position, epm_position, epm_axis, radius)
    # J = μ0 m / (π R² L) in T, and J / R for the gradient.
    polarization = (4.0 * MU0_OVER_4PI) * np.asarray(epm_moment, dtype=float) * axis_norm / (radius * radius * length)
    z = np.einsum("...i,...i->...", r, axis)
    rho_vector = r - z[..., None] * axis
    rho = np.sqrt(np.einsum("...i,...i->...", rho_vector, rho_vector))
    h = 0.5 * length / radius
    _refuse_inside(rho, z, h)
    br_over_rho, bz, dz_br, dz_bz = (x.reshape(z.shape) for x in _axial_field(rho, z, h))
    field = polarization[..., None] * (br_over_rho[..., None] * rho_vector + bz[..., None] * axis)
    # dB/dp = (J/R) [B_ρ/ρ I + (∂zBz − B_ρ/ρ) a aᵀ + (∂ρBρ − B_ρ/ρ) w wᵀ + ∂zBρ (w aᵀ + a wᵀ)], w = ρ̂,
    # ∂ρBρ = −∂zBz − B_ρ/ρ; written U + Uᵀ + c I with U = a (½α a + ∂zBρ w)ᵀ + w (½β w)ᵀ, exactly symmetric.
    scale = polarization / radius
    w = rho_vector / np.maximum(rho, 1e-300)[..., None]  # ρ̂, or a vector no longer than 1 on the axis
    half_scale = 0.5 * scale
    half_alpha = half_scale * (dz_bz - br_over_rho)
    half_beta = half_scale * (-dz_bz - 2.0 * br_over_rho)
    vectors = np.concatenate([axis, w], axis=-2)  # (..., 2m, 3)
    partners = np.concatenate([half_alpha[..., None] * axis + (scale * dz_br)[..., None] * w,
                               half_beta[..., None] * w], axis=-2)
    uh = vectors.swapaxes(-1, -2) @ partners
    gradient = uh + uh.swapaxes(-1, -2)
    gradient.reshape(gradient.shape[:-2] + (9,))[..., ::4] += np.sum(scale * br_over_rho, axis=-1)[..., None]
    return field.sum(axis=-2), gradient


FAR_AWAY = 1e3  # m: where points inside a magnet are sent for the cylinder pass when the dipole stands in


def _inside_any_magnet(position, epm_position, epm_axis, radius, length):
    """(...,) bool: points inside or on at least one of the magnets."""
    r, axis, _ = _magnet_coordinates(position, epm_position, epm_axis, radius)
    z = np.einsum("...i,...i->...", r, axis)
    rho = np.linalg.norm(r - z[..., None] * axis, axis=-1)
    return _inside(rho, z, 0.5 * length / radius).any(axis=-1)


@dataclass(frozen=True)
class CylinderField:
    """Field model of EPMs as solid cylinders of ``radius`` and ``length`` (m), axially magnetised.

    Called like ``factors.dipole.summed_field_world``: (position, epm_position, epm_axis,
    epm_moment) → field (..., 3) T, gradient (..., 3, 3) T/m, world frame.

    inside: "raise" refuses points inside or on a magnet (``InsideMagnetError``); "dipole"
    gives them the point dipole's field instead. No sensor is ever inside a magnet, but an
    optimizer's trial step can be: the stand-in keeps its cost finite (and large, far from
    the data), so the step is rejected rather than the solve aborted. Estimators use "dipole".
    """

    radius: float
    length: float
    inside: str = "raise"
    _checked: tuple = dataclass_field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.inside not in ("raise", "dipole"):
            raise ValueError(f"inside must be 'raise' or 'dipole', got {self.inside!r}")
        object.__setattr__(self, "_checked", _check_geometry(self.radius, self.length))

    def __call__(self, position, epm_position, epm_axis, epm_moment):
        try:
            return _summed_field(position, epm_position, epm_axis, epm_moment, *self._checked)
        except InsideMagnetError:
            if self.inside == "raise":
                raise
        position = np.asarray(position, dtype=float)
        inside = _inside_any_magnet(position, epm_position, epm_axis, *self._checked)
        outside_position = np.where(inside[..., None], FAR_AWAY, position)
        field, gradient = _summed_field(outside_position, epm_position, epm_axis, epm_moment, *self._checked)
        dipole_field, dipole_gradient = summed_field_world(position, epm_position, epm_axis, epm_moment)
        return (np.where(inside[..., None], dipole_field, field),
                np.where(inside[..., None, None], dipole_gradient, gradient))
