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

Implementation: one numba kernel (compiled on first use, cached on disk) loops over the
(point, EPM) pairs, each cel stopping at its own kc's step count (a magnet's two ends in
step) and sums each point's field and gradient in scalars, not in scratch arrays; numpy
only broadcasts the inputs before it (as views: EPM states shared by many points are not
copied, and the kernel works out their constants once) and Python raises the errors after
it. Calls of THREADED_PAIRS pairs or more split the points over numba's threads (the same
numbers: each point is computed alone). The kernels use numba's numpy error model (no
zero-divisor checks): outside the magnet no divisor is zero.
"""

import math
from dataclasses import dataclass, field as dataclass_field

import numba
import numpy as np

from factors.dipole import MU0_OVER_4PI, SingularFieldError, summed_field_world

SURFACE_MARGIN = 1e-9  # radii; closer than this to a magnet's surface (or inside) the field is refused
# Bulirsch's stopping test on the arithmetic-geometric mean (AGM) of (1, kc) that cel runs:
# once the AGM's relative gap is below this, the error of cel is about its square (1e-16).
CEL_TOLERANCE = 1e-8
# Kernel status codes (the kernel cannot raise with a message; Python does, from these).
_OK, _ZERO_AXIS, _NON_FINITE = 0, 1, 2
_COPY_LIMIT = 10_000  # entries: inputs broadcast to at most this size are copied, larger ones viewed
# Calls of at least this many (point, EPM) pairs (~15 ms) run on numba's threads (the same numbers;
# numba.set_num_threads(1) keeps them on one, as the studies' workers do); smaller ones on the caller's.
THREADED_PAIRS = 100_000


class InsideMagnetError(SingularFieldError):
    """The field was asked for inside, on or within SURFACE_MARGIN of a cylindrical magnet."""


@numba.njit(cache=True, error_model="numpy")
def _cel_start(kc, q2):
    """Bulirsch's cel (1969) after its first step, done analytically: the state that ``_cel_step``
    advances, (more steps?, em, qc, e, the P and Q channels' shared p, a_P, b_P, a_Q, b_Q, a_G,
    b_G, p_G, steps taken), for one kc and q2 = q² (see ``_cel``)."""
    em = 1.0 + kc
    qc = 2.0 * math.sqrt(kc)
    more = abs(1.0 - kc) > CEL_TOLERANCE  # the first step's test, on the AGM's start (1, kc)
    return more, em, qc, qc * em, em, 0.0, -2.0 / em, 1.0, 2.0 * kc, 1.0, 2.0, kc + q2, 1


@numba.njit(cache=True, error_model="numpy")
def _cel_step(state, q2):
    """One more Bulirsch step of the three channels and their shared AGM of (1, kc); it is the last
    one (more = False) if the AGM's relative gap before it was below CEL_TOLERANCE."""
    _, em, qc, e, p, a_p, b_p, a_q, b_q, a_g, b_g, p_g, steps = state
    ratio = e / p
    a_p, b_p = a_p + b_p / p, 2.0 * (b_p + a_p * ratio)
    a_q, b_q = a_q + b_q / p, 2.0 * (b_q + a_q * ratio)
    p += ratio
    ratio = e / p_g
    a_g, b_g, p_g = a_g + q2 * b_g / p_g, 2.0 * (b_g + a_g * ratio), p_g + q2 * ratio
    more = abs(em - qc) > em * CEL_TOLERANCE
    em += qc
    if more:
        qc = 2.0 * math.sqrt(e)
        e = qc * em
    return more, em, qc, e, p, a_p, b_p, a_q, b_q, a_g, b_g, p_g, steps + 1


@numba.njit(cache=True, error_model="numpy")
def _cel_values(state, q):
    """P, Q and G from the state of the last step."""
    _, em, _, _, p, a_p, b_p, a_q, b_q, a_g, b_g, p_g, _ = state
    half_pi = 0.5 * math.pi
    pq_denominator = em * (em + p)
    return (half_pi * (b_p + a_p * em) / pq_denominator, half_pi * (b_q + a_q * em) / pq_denominator,
            half_pi * (q * b_g + a_g * em) / (em * (q * em + p_g)))


@numba.njit(cache=True, error_model="numpy")
def _cel(kc, q):
    """P = cel(kc, 1, 1, −1)/k², Q = cel(kc, 1, 1, 0) and G = q·cel(kc, q², 0, 1) at one kc and q ≥ 0,
    and the number of Bulirsch steps taken.

    Bulirsch's iteration (1969) on three (a, b, p) channels sharing kc and its AGM of (1, kc),
    stopped by his test: the step after which the AGM's relative gap was below CEL_TOLERANCE
    is the last. That is 1 step at kc = 1, 4-5 in the rig's workspace, 8 at kc = 1e-9
    (outside SURFACE_MARGIN, kc > 4e-10: kc is about half the distance to the edge ring).
    After the analytic first step the P channel is divided by k² = 1 − kc² and the G
    channel's a and p are multiplied by q, so neither cancels nor divides by zero (q = 0
    gives π/(2 kc)). P and Q (p = 1 in both) share their p. A non-finite kc takes 1 step.
    """
    q2 = q * q
    state = _cel_start(kc, q2)
    while state[0]:
        state = _cel_step(state, q2)
    return _cel_values(state, q) + (state[-1],)


@numba.njit(cache=True, error_model="numpy")
def _cel_pair(kc_top, kc_bottom, q):
    """P, Q and G of ``_cel`` at two kc sharing q (a magnet's two ends), bit for bit, their steps
    interleaved so that the two chains of dependent divisions and square roots overlap."""
    q2 = q * q
    top, bottom = _cel_start(kc_top, q2), _cel_start(kc_bottom, q2)
    while top[0] or bottom[0]:
        if top[0]:
            top = _cel_step(top, q2)
        if bottom[0]:
            bottom = _cel_step(bottom, q2)
    return _cel_values(top, q), _cel_values(bottom, q)


@numba.njit(cache=True, error_model="numpy")
def _cel_channels(kc, q):
    """P, Q, G and the step count of ``_cel`` over flat arrays kc and q (four flat arrays)."""
    P, Q, G = np.empty(kc.size), np.empty(kc.size), np.empty(kc.size)
    steps = np.empty(kc.size, dtype=np.int64)
    for i in range(kc.size):
        P[i], Q[i], G[i], steps[i] = _cel(kc[i], q[i])
    return P, Q, G, steps


@numba.njit(cache=True, error_model="numpy")
def _end(rho, zeta):
    """One end's ζ, D = (1 + ρ)² + ζ², D' = (1 − ρ)² + ζ², √D and kc = √(D'/D) (lengths in radii)."""
    zeta2 = zeta * zeta
    d_plus = (1.0 + rho) ** 2 + zeta2
    d_minus = (1.0 - rho) ** 2 + zeta2
    root = math.sqrt(d_plus)
    return zeta, d_plus, d_minus, root, math.sqrt(d_minus) / root


@numba.njit(cache=True, error_model="numpy")
def _axial_field(rho, z, h, with_gradient):
    """B_ρ/ρ, B_z, ∂_z B_ρ, ∂_z B_z at one ρ ≥ 0 and z (radii; h the half-length in radii),
    in units J and J/R (the last two 0 unless ``with_gradient``), and whether cel met a
    non-finite kc."""
    gamma = (1.0 - rho) / (1.0 + rho)
    signed_gamma = (1.0 - gamma) * (1.0 if gamma > 0.0 else (-1.0 if gamma < 0.0 else 0.0))
    top, bottom = _end(rho, z + h), _end(rho, z - h)
    cel_top, cel_bottom = _cel_pair(top[4], bottom[4], abs(gamma))
    br_over_rho = bz = dz_br = dz_bz = 0.0
    ends = ((top, cel_top, 1.0), (bottom, cel_bottom, -1.0))
    for (zeta, d_plus, d_minus, root, _), (P, Q, G), s in ends:  # Σ s f
        S = Q - (4.0 * rho / d_plus) * P
        P_over_root3 = P / (root * d_plus)
        br_over_rho += s * P_over_root3
        bz += s * zeta * (Q + S + signed_gamma * G) / root
        if with_gradient:
            Q_over_d_minus = Q / d_minus
            dz_br += s * zeta * (P_over_root3 / d_plus + Q_over_d_minus / (root * d_plus))
            dz_bz += s * ((1.0 - rho) * Q_over_d_minus + (1.0 + rho) * S / d_plus) / root
    return ((4.0 / math.pi) * br_over_rho, bz / (math.pi * (1.0 + rho)), (4.0 / math.pi) * rho * dz_br,
            dz_bz / math.pi, math.isfinite(top[4]) and math.isfinite(bottom[4]))


@numba.njit(cache=True, error_model="numpy")
def _magnet_table(epm_axis, epm_moment, radius, length):
    """Per magnet: unit axis, R (m), h = L/(2R) (radii), J = μ0 m / (π R² L) (T) and J/R (T/m), as
    (A or 1, B or 1, m, 7), and whether every axis is non-zero (arguments as ``_field_kernel``).

    A batch axis along which all four inputs are broadcast (stride 0) has length 1: magnets
    shared by many points are worked out once, not once per point.
    """
    n_a, n_b, m = epm_moment.shape
    shared_a = (epm_axis.strides[0] == 0 and epm_moment.strides[0] == 0 and radius.strides[0] == 0
                and length.strides[0] == 0)
    shared_b = (epm_axis.strides[1] == 0 and epm_moment.strides[1] == 0 and radius.strides[1] == 0
                and length.strides[1] == 0)
    table = np.empty((1 if shared_a else n_a, 1 if shared_b else n_b, m, 7))
    for a in range(table.shape[0]):
        for b in range(table.shape[1]):
            for j in range(m):
                axis_norm = math.sqrt(epm_axis[a, b, j, 0] ** 2 + epm_axis[a, b, j, 1] ** 2 + epm_axis[a, b, j, 2] ** 2)
                if axis_norm == 0.0:
                    return table, False
                t, R, L = table[a, b, j], radius[a, b, j], length[a, b, j]
                for k in range(3):
                    t[k] = epm_axis[a, b, j, k] / axis_norm
                t[3], t[4] = R, 0.5 * L / R
                t[5] = (4.0 * MU0_OVER_4PI) * epm_moment[a, b, j] * axis_norm / (R * R * L)  # a non-unit axis scales m
                t[6] = t[5] / R
    return table, True


@numba.njit(cache=True, error_model="numpy")
def _field_points(first, last, position, epm_position, table, with_gradient, field, gradient, inside, first_inside):
    """Points first … last − 1 (flat index over the batch (A, B)) of ``_field_kernel``, written into its
    outputs (``table`` from ``_magnet_table``; ``first_inside`` as there, of these points); returns the
    status (_OK or _NON_FINITE)."""
    n_b, m = position.shape[1], epm_position.shape[2]
    status = _OK
    a_step, b_step = int(table.shape[0] > 1), int(table.shape[1] > 1)  # 0: that axis of the table is shared
    for i in range(first, last):
        a, b = divmod(i, n_b)
        f0 = f1 = f2 = 0.0  # the sums, in scalars: field, U (below) and the trace part
        u00 = u01 = u02 = u10 = u11 = u12 = u20 = u21 = u22 = trace_part = 0.0
        for j in range(m):
            ta, tb = a * a_step, b * b_step
            a0, a1, a2 = table[ta, tb, j, 0], table[ta, tb, j, 1], table[ta, tb, j, 2]  # unit axis
            R, h = table[ta, tb, j, 3], table[ta, tb, j, 4]
            r0 = (position[a, b, 0] - epm_position[a, b, j, 0]) / R
            r1 = (position[a, b, 1] - epm_position[a, b, j, 1]) / R
            r2 = (position[a, b, 2] - epm_position[a, b, j, 2]) / R
            z = 0.0 + r0 * a0 + r1 * a1 + r2 * a2
            w0, w1, w2 = r0 - z * a0, r1 - z * a1, r2 - z * a2  # the ρ vector (radii), made ρ̂ below
            rho = math.sqrt(0.0 + w0 * w0 + w1 * w1 + w2 * w2)
            if rho <= 1.0 + SURFACE_MARGIN and abs(z) <= h + SURFACE_MARGIN:
                if first_inside[0] == 0.0:
                    first_inside[1], first_inside[2], first_inside[3] = rho, z, h
                first_inside[0] += 1.0
                inside[a, b] = True
                continue
            br_over_rho, bz, dz_br, dz_bz, finite = _axial_field(rho, z, h, with_gradient)
            if not finite:
                status = _NON_FINITE
            polarization = table[ta, tb, j, 5]
            f0 += polarization * (br_over_rho * w0 + bz * a0)
            f1 += polarization * (br_over_rho * w1 + bz * a1)
            f2 += polarization * (br_over_rho * w2 + bz * a2)
            if not with_gradient:
                continue
            # dB/dp = (J/R) [B_ρ/ρ I + (∂zBz − B_ρ/ρ) a aᵀ + (∂ρBρ − B_ρ/ρ) w wᵀ + ∂zBρ (w aᵀ + a wᵀ)],
            # w = ρ̂, ∂ρBρ = −∂zBz − B_ρ/ρ; summed as U + Uᵀ + c I with
            # U = a (½α a + ∂zBρ w)ᵀ + w (½β w)ᵀ, exactly symmetric.
            scale = table[ta, tb, j, 6]
            inv_rho = 1.0 / max(rho, 1e-300)  # w = ρ̂, or a vector no longer than 1 on the axis
            w0, w1, w2 = w0 * inv_rho, w1 * inv_rho, w2 * inv_rho
            half_alpha = 0.5 * scale * (dz_bz - br_over_rho)
            half_beta = 0.5 * scale * (-dz_bz - 2.0 * br_over_rho)
            along = scale * dz_br
            c0, c1, c2 = half_alpha * a0 + along * w0, half_alpha * a1 + along * w1, half_alpha * a2 + along * w2
            v0, v1, v2 = w0 * half_beta, w1 * half_beta, w2 * half_beta
            u00 += a0 * c0 + v0 * w0
            u01 += a0 * c1 + v0 * w1
            u02 += a0 * c2 + v0 * w2
            u10 += a1 * c0 + v1 * w0
            u11 += a1 * c1 + v1 * w1
            u12 += a1 * c2 + v1 * w2
            u20 += a2 * c0 + v2 * w0
            u21 += a2 * c1 + v2 * w1
            u22 += a2 * c2 + v2 * w2
            trace_part += scale * br_over_rho
        field[a, b, 0], field[a, b, 1], field[a, b, 2] = f0, f1, f2
        if not with_gradient:
            continue
        gradient[a, b, 0, 0], gradient[a, b, 0, 1], gradient[a, b, 0, 2] = u00 + u00 + trace_part, u01 + u10, u02 + u20
        gradient[a, b, 1, 0], gradient[a, b, 1, 1], gradient[a, b, 1, 2] = u10 + u01, u11 + u11 + trace_part, u12 + u21
        gradient[a, b, 2, 0], gradient[a, b, 2, 1], gradient[a, b, 2, 2] = u20 + u02, u21 + u12, u22 + u22 + trace_part
    return status


@numba.njit(cache=True, error_model="numpy")
def _field_outputs(position, epm_axis, epm_moment, radius, length, with_gradient):
    """The magnets' table and whether their axes are non-zero (``_magnet_table``), and the outputs of
    ``_field_kernel``: field, gradient (zeros if an axis is zero, else to be filled), inside (all False)
    and first_inside (zeros)."""
    n_a, n_b = position.shape[0], position.shape[1]
    gradient_shape = (n_a, n_b, 3, 3) if with_gradient else (0, 0, 3, 3)
    table, axes_ok = _magnet_table(epm_axis, epm_moment, radius, length)
    if axes_ok:  # every point's entries are set by _field_points
        field, gradient = np.empty((n_a, n_b, 3)), np.empty(gradient_shape)
    else:
        field, gradient = np.zeros((n_a, n_b, 3)), np.zeros(gradient_shape)
    return table, axes_ok, field, gradient, np.zeros((n_a, n_b), dtype=np.bool_), np.zeros(4)


@numba.njit(cache=True, error_model="numpy")
def _field_kernel(position, epm_position, epm_axis, epm_moment, radius, length, with_gradient=True):
    """Summed field and gradient of (point, EPM) pairs over a 2-D batch (A, B), skipping pairs inside a magnet.

    position (A, B, 3) m; epm_position, epm_axis (A, B, m, 3); epm_moment, radius, length
    (A, B, m); any strides, so broadcast inputs need no copies. Returns field (A, B, 3) T,
    gradient (A, B, 3, 3) T/m (unless ``with_gradient``: (0, 0, 3, 3), not computed, and the
    field the same to the bit), inside (A, B) bool (the point is inside or on at least one
    magnet: its sums lack those magnets), the first inside pair as (count of inside pairs,
    ρ, z, h in radii), and a status code (_OK, _ZERO_AXIS, _NON_FINITE).
    """
    table, axes_ok, field, gradient, inside, first_inside = _field_outputs(position, epm_axis, epm_moment, radius,
                                                                          length, with_gradient)
    if not axes_ok:
        return field, gradient, inside, first_inside, _ZERO_AXIS
    status = _field_points(0, position.shape[0] * position.shape[1], position, epm_position, table, with_gradient,
                           field, gradient, inside, first_inside)
    return field, gradient, inside, first_inside, status


@numba.njit(cache=True, error_model="numpy", parallel=True)
def _field_kernel_threads(position, epm_position, epm_axis, epm_moment, radius, length, with_gradient, slices):
    """``_field_kernel`` on numba's threads, which take the points in ``slices`` contiguous slices: the
    same numbers to the bit (each point is computed alone, by the same code), the same first inside pair."""
    table, axes_ok, field, gradient, inside, first_inside = _field_outputs(position, epm_axis, epm_moment, radius,
                                                                          length, with_gradient)
    if not axes_ok:
        return field, gradient, inside, first_inside, _ZERO_AXIS
    n_points = position.shape[0] * position.shape[1]
    slices = min(max(n_points, 1), slices)
    statuses, slice_inside = np.empty(slices, dtype=np.int64), np.zeros((slices, 4))
    for k in numba.prange(slices):
        statuses[k] = _field_points(k * n_points // slices, (k + 1) * n_points // slices, position, epm_position,
                                    table, with_gradient, field, gradient, inside, slice_inside[k])
    for k in range(slices):  # the first slice with an inside pair has the first one
        if slice_inside[k, 0] and not first_inside[0]:
            first_inside[1:] = slice_inside[k, 1:]
        first_inside[0] += slice_inside[k, 0]
    return field, gradient, inside, first_inside, statuses.max()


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
    (..., m, 3) magnetisation axes (a non-unit axis scales the moment, as for the
    dipole); epm_moment (..., m) or (m,) moment magnitudes in A·m²; radius and length in m,
    scalars or per EPM (m,). Returns field (..., 3) in T and gradient dB/dp (..., 3, 3) in
    T/m, symmetric and traceless. Raises InsideMagnetError at points inside or on a magnet.
    """
    return _summed_field(position, epm_position, epm_axis, epm_moment, *_check_geometry(radius, length))


def _summed_field(position, epm_position, epm_axis, epm_moment, radius, length, inside="raise",
                  with_gradient=True):
    """``summed_cylinder_field_world`` with radius and length already checked; ``inside`` as in
    ``CylinderField``. Without ``with_gradient`` returns the field alone, not computing the gradient."""
    position = np.asarray(position, dtype=float)
    epm_position = np.asarray(epm_position, dtype=float)
    epm_axis = np.asarray(epm_axis, dtype=float)
    epm_moment = np.asarray(epm_moment, dtype=float)
    shape = np.broadcast(position[..., None, 0], epm_position[..., 0], epm_axis[..., 0], epm_moment, radius,
                         length).shape  # (..., m)
    batch = shape[:-1]
    # The kernel's 2-D batch (all but the last batch axis, the last one), e.g. (poses, samples):
    # broadcast views, copied only where leading batch axes cannot merge, or where a copy is
    # cheaper than numpy's broadcast_to (~10 µs a call).
    rows, columns = (math.prod(batch[:-1]), batch[-1]) if batch else (1, 1)

    def view(array, full_shape):
        if math.prod(full_shape) <= _COPY_LIMIT:
            full = np.empty(full_shape)
            full[...] = array
        else:
            full = np.broadcast_to(array, full_shape)
        return full.reshape((rows, columns) + full_shape[len(batch):])

    batch_position = view(position, batch + (3,))
    batch_epm_position, batch_axis = view(epm_position, shape + (3,)), view(epm_axis, shape + (3,))
    batch_moment = view(epm_moment, shape)
    arguments = (batch_position, batch_epm_position, batch_axis, batch_moment, view(radius, shape), view(length, shape),
                 with_gradient)
    threads = numba.get_num_threads() if math.prod(shape) >= THREADED_PAIRS else 1
    if threads > 1:
        with numba.parallel_chunksize(1):  # slices handed out one at a time, to whichever thread is free
            field, gradient, inside_point, first_inside, status = _field_kernel_threads(*arguments, 8 * threads)
    else:
        field, gradient, inside_point, first_inside, status = _field_kernel(*arguments)
    if status == _ZERO_AXIS:
        raise ValueError("an EPM magnetisation axis is the zero vector")
    if first_inside[0] and inside == "raise":
        count, rho, z, h = first_inside
        raise InsideMagnetError(
            f"field requested inside or on the surface of a cylindrical magnet ({count:.0f} point(s); "
            f"e.g. ρ = {rho:.6g} radii, z = {z:.6g} radii from its centre, half-length "
            f"{h:.6g} radii): the exterior field model does not apply there"
        )
    if status == _NON_FINITE:
        raise ValueError("field requested at a non-finite position")
    if first_inside[0]:
        stand_in = summed_field_world(batch_position[inside_point], batch_epm_position[inside_point],
                                      batch_axis[inside_point], batch_moment[inside_point])
        field[inside_point] = stand_in[0]
        if with_gradient:
            gradient[inside_point] = stand_in[1]
    field = field.reshape(batch + (3,))
    return (field, gradient.reshape(batch + (3, 3))) if with_gradient else field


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
        return _summed_field(position, epm_position, epm_axis, epm_moment, *self._checked, inside=self.inside)

    def field(self, position, epm_position, epm_axis, epm_moment):
        """The field alone (..., 3) T, world frame: the call's first output to the bit, without the
        gradient's work (for simulators, which read the field only)."""
        return _summed_field(position, epm_position, epm_axis, epm_moment, *self._checked, inside=self.inside,
                             with_gradient=False)
