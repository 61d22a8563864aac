"""The exact cylinder field model: its elliptic integrals against Carlson's (scipy), the field
against magpylib and closed forms, the dipole limit far away, the gradient and SE(3) / GTSAM
Jacobians against finite differences, and the refusal of points inside or on a magnet."""

import pickle

import gtsam
import numba
import numpy as np
import pytest
import scipy.special as special
from scipy.spatial.transform import Rotation

from factors import (
    CylinderField,
    InsideMagnetError,
    SingularFieldError,
    field_and_norm_in_sensor,
    field_in_sensor,
    field_norm,
    make_field_model,
    se3_retract,
    summed_cylinder_field_world,
    summed_field_world,
)
from factors.cylinder import (SURFACE_MARGIN, THREADED_PAIRS, _cel, _cel_channels, _cel_pair, _field_kernel,
                              _field_kernel_threads)
from factors.gtsam_factors import field_factor, field_norm_factor, noise_model, stacked_block_factor
from pose_derivatives import numerical_jacobian

RADIUS, LENGTH, MOMENT = 0.0508, 0.1016, 970.1  # the rig's N52 EPMs: m, m, A·m²
CYLINDER = CylinderField(RADIUS, LENGTH)
MU0 = 4e-7 * np.pi
KEY = gtsam.symbol("x", 0)


def polarization(moment=MOMENT, radius=RADIUS, length=LENGTH):
    """J = μ0 m / volume in T, as magpylib takes it."""
    return MU0 * moment / (np.pi * radius**2 * length)


def random_axes(rng, shape):
    axis = rng.normal(size=shape + (3,))
    return axis / np.linalg.norm(axis, axis=-1, keepdims=True)


def rotation_to(axis):
    """A rotation taking +z to ``axis`` (magpylib's cylinders are magnetised along their z)."""
    return Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0]


def magpylib_field(points, centres, axes, moments, radii=None, lengths=None):
    magpy = pytest.importorskip("magpylib")
    radii = np.broadcast_to(RADIUS if radii is None else radii, len(centres))
    lengths = np.broadcast_to(LENGTH if lengths is None else lengths, len(centres))
    magnets = [magpy.magnet.Cylinder(polarization=(0.0, 0.0, polarization(m, r, l)), dimension=(2 * r, l),
                                     position=c, orientation=rotation_to(a))
               for c, a, m, r, l in zip(centres, axes, moments, radii, lengths)]
    return sum(np.atleast_2d(magpy.getB(magnet, points)) for magnet in magnets)


def relative_error(ours, theirs):
    return np.linalg.norm(ours - theirs, axis=-1) / np.linalg.norm(theirs, axis=-1)


def fd_gradient(model, point, step):
    """dB/dp by the fourth-order central difference (error O(step⁴))."""
    columns = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        f = [model(point + s * e) for s in (-2, -1, 1, 2)]
        columns.append((f[0] - 8 * f[1] + 8 * f[2] - f[3]) / (12 * step))
    return np.stack(columns, axis=-1)


def test_cel_matches_carlson_integrals_down_to_the_surface_margin():
    """P, Q and G of every (kc, |γ|) the model can meet, with the bounded step count, to double precision."""
    kc = np.repeat(np.geomspace(0.5 * SURFACE_MARGIN, 1.0, 80), 5)
    q = np.tile([0.0, 1e-12, 1e-3, 0.4, 1.0], 80)
    P, Q, G, steps = _cel_channels(kc, q)
    m = 1.0 - kc**2
    Q_ref = kc**2 * special.elliprd(0.0, 1.0, kc**2) / 3.0
    S_ref = special.elliprd(0.0, kc**2, 1.0) / 3.0
    P_ref = np.where(m < 0.5, -np.pi / 16 * special.hyp2f1(1.5, 1.5, 3.0, m), (Q_ref - S_ref) / np.maximum(m, 0.5))
    G_ref = np.where(q > 0, q * special.elliprj(0.0, kc**2, 1.0, np.maximum(q, 1e-300) ** 2) / 3.0, np.pi / (2 * kc))
    np.testing.assert_allclose(P, P_ref, rtol=4e-15)
    np.testing.assert_allclose(Q, Q_ref, rtol=4e-15)
    np.testing.assert_allclose(G, G_ref, rtol=5e-14)  # scipy's R_J itself is good to ~2e-14 at kc << |γ|
    assert steps[kc == 1.0].max() == 1 and steps.max() <= 8


def test_a_magnets_two_ends_in_step_give_each_ends_cel_bit_for_bit(rng):
    """The kernel runs the two ends' cel interleaved, each stopping at its own step count."""
    kc = np.geomspace(0.5 * SURFACE_MARGIN, 1.0, 40)
    for top, bottom, q in zip(kc, rng.permutation(kc), rng.uniform(0.0, 1.0, kc.size)):
        assert _cel_pair(top, bottom, q) == (_cel(top, q)[:3], _cel(bottom, q)[:3])


def test_matches_magpylib_over_the_workspace(rng):
    """EPMs 15 cm outside each workspace face (centres 0.25 m out) in any orientation, and at
    random placements around the 20 cm cube; points anywhere in the cube."""
    points = rng.uniform(-0.1, 0.1, size=(200, 3))
    faces = np.concatenate([np.eye(3), -np.eye(3)]) * 0.25
    directions = rng.normal(size=(24, 3))
    random_centres = 0.25 * directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    for centre in np.concatenate([faces, faces, random_centres]):
        axis = random_axes(rng, ())
        ours, _ = CYLINDER(points, centre[None], axis[None], np.array([MOMENT]))
        theirs = magpylib_field(points, [centre], [axis], [MOMENT])
        assert relative_error(ours, theirs).max() < 1e-9


def test_matches_magpylib_at_special_places_and_for_unequal_magnets(rng):
    """On the axis, on the cylinder ρ = R beyond the faces, in the face planes, just outside every
    surface and edge; and two EPMs of different sizes and moments summed."""
    h = LENGTH / 2
    eps = 1e-6 * RADIUS
    local = np.array([
        [0, 0, h + 0.001], [0, 0, 0.3], [1e-9, 0, 0.2], [RADIUS, 0, 0.1], [RADIUS, 0, h + eps],
        [RADIUS * (1 + 1e-12), 0, 0.08], [0.02, 0.01, h + eps], [0.02, 0.03, -h - eps], [RADIUS + eps, 0, 0.0],
        [0, RADIUS + eps, 0.7 * h], [RADIUS + eps, 0, h + eps], [0.1, 0, h], [0.1, 0.05, -h], [0.3, 0, 0],
    ])
    for _ in range(5):
        centre, axis = rng.normal(size=3) * 0.1, random_axes(rng, ())
        points = centre + rotation_to(axis).apply(local)
        ours, _ = CYLINDER(points, centre[None], axis[None], np.array([MOMENT]))
        assert relative_error(ours, magpylib_field(points, [centre], [axis], [MOMENT])).max() < 1e-9
    centres, axes = np.array([[0.25, 0, 0], [0, -0.2, 0.05]]), random_axes(rng, (2,))
    radii, lengths, moments = np.array([0.0508, 0.03]), np.array([0.1016, 0.04]), np.array([970.1, 120.0])
    points = rng.uniform(-0.1, 0.1, size=(50, 3))
    ours, _ = summed_cylinder_field_world(points, centres, axes, moments, radii, lengths)
    assert relative_error(ours, magpylib_field(points, centres, axes, moments, radii, lengths)).max() < 1e-9


def test_on_axis_field_and_gradient_equal_the_closed_forms():
    h = LENGTH / 2
    z = np.linspace(h + 1e-3, 20 * RADIUS, 40)
    field, gradient = CYLINDER(np.stack([0 * z, 0 * z, z], -1), np.zeros((1, 3)), np.array([[0.0, 0, 1]]),
                               np.array([MOMENT]))
    upper, lower = z + h, z - h
    # B_z = J/2 [u/√(u²+R²)]_{z−h}^{z+h}, written without the cancellation of the two terms.
    bz = polarization() / 2 * (RADIUS**2 * (upper + lower) * (upper - lower)
                               / (np.hypot(upper, RADIUS) * np.hypot(lower, RADIUS)
                                  * (upper * np.hypot(lower, RADIUS) + lower * np.hypot(upper, RADIUS))))
    dbz = polarization() / 2 * RADIUS**2 * (np.hypot(upper, RADIUS) ** -3 - np.hypot(lower, RADIUS) ** -3)
    np.testing.assert_allclose(field[:, 2], bz, rtol=1e-12)
    np.testing.assert_array_equal(field[:, :2], 0.0)
    np.testing.assert_allclose(gradient[:, 2, 2], dbz, rtol=1e-12)
    np.testing.assert_allclose(gradient[:, 0, 0], -dbz / 2, rtol=1e-12)


def test_far_field_approaches_the_dipole_as_size_over_distance_squared(rng):
    """The quadrupole vanishes by symmetry, so B_cyl/B_dip − 1 = O((R/r)²); on the axis its
    coefficient is (2h² − 3R²/2)/R² = 1/2 for L = D."""
    directions = rng.normal(size=(30, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    axis = random_axes(rng, (1,))
    errors = []
    for distance in (10 * RADIUS, 20 * RADIUS, 40 * RADIUS):
        points = distance * directions
        cylinder, cylinder_gradient = CYLINDER(points, np.zeros((1, 3)), axis, np.array([MOMENT]))
        dipole, dipole_gradient = summed_field_world(points, np.zeros((1, 3)), axis, np.array([MOMENT]))
        errors.append(relative_error(cylinder, dipole))
        assert errors[-1].max() < (RADIUS / distance) ** 2
        gradient_error = np.linalg.norm(cylinder_gradient - dipole_gradient, axis=(-2, -1))
        assert (gradient_error / np.linalg.norm(dipole_gradient, axis=(-2, -1))).max() < 3 * (RADIUS / distance) ** 2
    np.testing.assert_allclose(errors[0] / errors[1], 4.0, rtol=0.05)
    np.testing.assert_allclose(errors[1] / errors[2], 4.0, rtol=0.02)
    z = 100 * RADIUS
    on_axis, _ = CYLINDER(np.array([0.0, 0.0, z]), np.zeros((1, 3)), np.array([[0.0, 0, 1]]), np.array([MOMENT]))
    dipole, _ = summed_field_world(np.array([0.0, 0.0, z]), np.zeros((1, 3)), np.array([[0.0, 0, 1]]),
                                   np.array([MOMENT]))
    assert (on_axis[2] / dipole[2] - 1) * (z / RADIUS) ** 2 == pytest.approx(0.5, rel=1e-3)


def test_gradient_matches_finite_differences_and_is_symmetric_and_traceless(rng):
    """Workspace points with two EPMs, and points within 1e-3 radii of the axis, the faces,
    the side and the edge ring of one magnet (step scaled to the distance)."""
    centres = 0.25 * random_axes(rng, (2,))
    axes, moments = random_axes(rng, (2,)), np.array([970.1, 700.0])
    for point in rng.uniform(-0.1, 0.1, size=(20, 3)):
        def model(p):
            return CYLINDER(p, centres, axes, moments)[0]

        _, gradient = CYLINDER(point, centres, axes, moments)
        numeric = fd_gradient(model, point, step=1e-4)
        assert np.abs(gradient - numeric).max() < 1e-8 * np.abs(gradient).max()
        np.testing.assert_array_equal(gradient, gradient.T)
        assert abs(np.trace(gradient)) < 1e-13 * np.abs(gradient).max()
    h, d = LENGTH / 2, 1e-3 * RADIUS
    axis = np.array([[0.0, 0.0, 1.0]])
    for local in ([1e-12, 0, 0.1], [0, 0, h + d], [0.5 * RADIUS, 0, h + d], [RADIUS + d, 0, 0.02],
                  [RADIUS + d, 0, h + d], [RADIUS, 0, h + 2 * d]):
        point = np.array(local)
        _, gradient = CYLINDER(point, np.zeros((1, 3)), axis, np.array([MOMENT]))
        numeric = fd_gradient(lambda p: CYLINDER(p, np.zeros((1, 3)), axis, np.array([MOMENT]))[0], point,
                              step=0.005 * d if local[2] > h or local[0] > RADIUS else 1e-4)
        assert np.abs(gradient - numeric).max() < 1e-8 * np.abs(gradient).max()
        assert abs(np.trace(gradient)) < 1e-12 * np.abs(gradient).max()


def test_rotating_the_scene_rotates_field_and_gradient(rng):
    """Any magnetisation axis: B(Q p; Q c, Q a) = Q B and dB/dp → Q (dB/dp) Qᵀ; flipping a flips B."""
    centres, axes = 0.25 * random_axes(rng, (2,)), random_axes(rng, (2,))
    points, moments = rng.uniform(-0.1, 0.1, size=(10, 3)), np.array([970.1, 970.1])
    field, gradient = CYLINDER(points, centres, axes, moments)
    Q = Rotation.random(random_state=rng).as_matrix()
    rotated, rotated_gradient = CYLINDER(points @ Q.T, centres @ Q.T, axes @ Q.T, moments)
    np.testing.assert_allclose(rotated, field @ Q.T, rtol=1e-12, atol=1e-14 * np.abs(field).max())
    np.testing.assert_allclose(rotated_gradient, Q @ gradient @ Q.T, atol=1e-12 * np.abs(gradient).max())
    flipped, _ = CYLINDER(points, centres, -axes, moments)
    np.testing.assert_allclose(flipped, -field, rtol=1e-14)
    scaled, _ = CYLINDER(points, centres, 2.0 * axes, moments)  # a non-unit axis scales the moment
    np.testing.assert_allclose(scaled, 2.0 * field, rtol=1e-14)


def test_batched_over_poses_configurations_and_epms(rng):
    n, m, poses = 4, 3, 5
    centres, axes = 0.25 * random_axes(rng, (n, m)), random_axes(rng, (n, m))
    moments = np.array([970.1, 800.0, 600.0])
    points = rng.uniform(-0.1, 0.1, size=(poses, 3))
    field, gradient = CYLINDER(points[:, None, :], centres, axes, moments)
    assert field.shape == (poses, n, 3) and gradient.shape == (poses, n, 3, 3)
    for i in range(poses):
        for k in range(n):
            single, single_gradient = CYLINDER(points[i], centres[k], axes[k], moments)
            # equal to rounding
            np.testing.assert_allclose(field[i, k], single, atol=1e-13 * np.abs(single).max())
            np.testing.assert_allclose(gradient[i, k], single_gradient, atol=1e-13 * np.abs(single_gradient).max())


def test_points_inside_or_on_a_magnet_are_a_clear_error():
    h = LENGTH / 2
    centre, axis, moment = np.array([[0.1, 0.2, 0.0]]), np.array([[0.0, 1.0, 0.0]]), np.array([MOMENT])
    local = [[0, 0, 0], [0.9 * RADIUS, 0.9 * h, 0], [RADIUS, 0, 0], [0, h, 0], [0, -h, 0.3 * RADIUS],
             [RADIUS, h, 0], [0, h + 0.5 * SURFACE_MARGIN * RADIUS, 0]]  # (x, y along the axis, z)
    for offset in local:
        with pytest.raises(InsideMagnetError, match="inside or on the surface"):
            CYLINDER(centre[0] + np.array(offset), centre, axis, moment)
    with pytest.raises(SingularFieldError):  # the dipole's error type catches it too
        CYLINDER(np.array([[0.0, 0.0, 0.3], centre[0]]), centre, axis, moment)
    outside, gradient = CYLINDER(centre[0] + np.array([RADIUS, h, 0]) * (1 + 10 * SURFACE_MARGIN), centre, axis,
                                 moment)
    assert np.all(np.isfinite(outside)) and np.all(np.isfinite(gradient))


def test_bad_inputs_are_refused_with_a_reason():
    centre, axis, moment = np.array([[0.25, 0, 0]]), np.array([[0.0, 0, 1]]), np.array([MOMENT])
    with pytest.raises(ValueError, match="non-finite position"):
        CYLINDER(np.array([np.nan, 0, 0]), centre, axis, moment)
    with pytest.raises(ValueError, match="zero vector"):
        CYLINDER(np.zeros(3), centre, np.zeros((1, 3)), moment)
    axes = np.tile(axis, (3, 1, 1))
    axes[2] = 0.0  # the last of 3 configurations, shared by 5000 points (as broadcast views)
    with pytest.raises(ValueError, match="zero vector"):
        CYLINDER(np.zeros((5000, 1, 3)), centre, axes, moment)
    for radius, length in ((0.0, 0.1), (0.05, -1.0), (np.inf, 0.1)):
        with pytest.raises(ValueError, match="positive and finite"):
            CylinderField(radius, length)
    with pytest.raises(ValueError, match="unknown field model"):
        make_field_model("sphere")
    with pytest.raises(ValueError, match="radius and length"):
        make_field_model("cylinder")


def test_make_field_model_selects_the_model_by_name(rng):
    assert make_field_model("dipole") is summed_field_world
    model = make_field_model("cylinder", radius=RADIUS, length=LENGTH)
    assert model == CYLINDER and pickle.loads(pickle.dumps(model)) == model
    point, centre, axis = rng.uniform(-0.1, 0.1, size=3), np.array([[0.25, 0, 0]]), random_axes(rng, (1,))
    np.testing.assert_array_equal(model(point, centre, axis, [MOMENT])[0],
                                  summed_cylinder_field_world(point, centre, axis, [MOMENT], RADIUS, LENGTH)[0])


def numeric_pose_jacobian(model, R, p, step=1e-6):
    """Central differences of model(R, p) (..., rows) along T·Exp(ξ), ξ = [ω, v]: (..., rows, 6)."""
    columns = []
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = step
        columns.append((model(*se3_retract(R, p, xi)) - model(*se3_retract(R, p, -xi))) / (2 * step))
    return np.stack(columns, axis=-1)


def test_sensor_models_jacobians_with_the_cylinder_match_central_differences(rng):
    centres, axes = 0.25 * random_axes(rng, (6, 2)), random_axes(rng, (6, 2))
    moments = np.array([970.1, 970.1])
    for _ in range(5):
        R, p = Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.1, 0.1, size=3)
        field, J_field = field_in_sensor(R, p, centres, axes, moments, CYLINDER)
        norm, J_norm = field_norm(R, p, centres, axes, moments, CYLINDER)
        numeric_field = numeric_pose_jacobian(lambda R_, p_: field_in_sensor(R_, p_, centres, axes, moments,
                                                                               CYLINDER)[0], R, p)
        numeric_norm = numeric_pose_jacobian(lambda R_, p_: field_norm(R_, p_, centres, axes, moments,
                                                                         CYLINDER)[0][..., None], R, p)
        np.testing.assert_allclose(J_field, numeric_field, rtol=1e-6, atol=1e-6 * np.abs(numeric_field).max())
        np.testing.assert_allclose(J_norm, numeric_norm, rtol=1e-6, atol=1e-6 * np.abs(numeric_norm).max())
        np.testing.assert_allclose(field, CYLINDER(p, centres, axes, moments)[0] @ R, rtol=1e-14)  # Rᵀ B
        both = field_and_norm_in_sensor(R, p, centres, axes, moments, CYLINDER)
        for ours, separate in zip(both, (field, J_field, norm, J_norm)):
            np.testing.assert_array_equal(ours, separate)


def factor_jacobian(factor, values):
    return factor.linearize(values).jacobian()[0] * factor.noiseModel().sigmas()[:, None]


def test_gtsam_factors_with_the_cylinder_match_the_models_and_numerical_derivatives(rng):
    n = 5
    centres, axes = 0.25 * random_axes(rng, (n, 2)), random_axes(rng, (n, 2))
    moments = np.array([970.1, 970.1])
    R, p = Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.1, 0.1, size=3)
    pose = gtsam.Pose3(gtsam.Rot3(R), p)
    values = gtsam.Values()
    values.insert(KEY, pose)
    mag = field_in_sensor(R, p, centres, axes, moments, CYLINDER)[0] + 1e-5 * rng.normal(size=(n, 3))
    factors = [field_factor(KEY, mag[0], centres[0], axes[0], moments, noise_model([3e-6] * 3), CYLINDER),
               field_norm_factor(KEY, np.linalg.norm(mag[1]), centres[1], axes[1], moments, noise_model([3e-6]),
                                 CYLINDER)]
    for with_norm in (False, True):
        rows = 4 * n if with_norm else 3 * n
        factors.append(stacked_block_factor(KEY, mag, centres, axes, moments, noise_model([3e-6] * rows), with_norm,
                                            field_model=CYLINDER))
    field, _ = field_in_sensor(R, p, centres, axes, moments, CYLINDER)
    norm, _ = field_norm(R, p, centres, axes, moments, CYLINDER)
    expected = [field[0] - mag[0], [norm[1] - np.linalg.norm(mag[1])], (field - mag).ravel(),
                np.concatenate([norm - np.linalg.norm(mag, axis=-1), (field - mag).ravel()])]
    for factor, error in zip(factors, expected):
        np.testing.assert_allclose(factor.unwhitenedError(values), error, rtol=1e-12, atol=1e-18)
        numeric = numerical_jacobian(factor, pose)
        np.testing.assert_allclose(factor_jacobian(factor, values), numeric, rtol=1e-6,
                                   atol=1e-6 * np.abs(numeric).max())
    dipole_factor = field_factor(KEY, mag[0], centres[0], axes[0], moments, noise_model([3e-6] * 3))
    dipole_field, _ = field_in_sensor(R, p, centres[0], axes[0], moments)
    np.testing.assert_allclose(dipole_factor.unwhitenedError(values), dipole_field - mag[0], rtol=1e-12)


def reference_field(position, epm_position, epm_axis, epm_moment, radius, length):
    """The pre-numba numpy implementation of the same formulas, as the kernel's oracle: one
    Bulirsch step count for the whole batch, everything broadcast over (..., m) pairs."""
    r = (position[..., None, :] - epm_position) / radius[..., None]
    axis_norm = np.linalg.norm(epm_axis, axis=-1)
    axis = epm_axis / axis_norm[..., None]
    r, axis = np.broadcast_arrays(r, axis)
    J = MU0 * epm_moment * axis_norm / (np.pi * radius**2 * length)
    z = np.sum(r * axis, axis=-1)
    rho_vector = r - z[..., None] * axis
    rho = np.linalg.norm(rho_vector, axis=-1)
    h = 0.5 * length / radius
    assert not ((rho <= 1 + SURFACE_MARGIN) & (np.abs(z) <= h + SURFACE_MARGIN)).any()
    zeta = np.stack(np.broadcast_arrays(z + h, z - h))  # the ends, s = +1, −1
    d_plus, d_minus = (1 + rho) ** 2 + zeta**2, (1 - rho) ** 2 + zeta**2
    root = np.sqrt(d_plus)
    kc = np.sqrt(d_minus) / root
    gamma = (1 - rho) / (1 + rho)
    q = np.broadcast_to(np.abs(gamma), kc.shape).ravel()
    # Bulirsch's cel on flat channels P, Q, G, as many steps as the smallest kc needs
    kcf = kc.ravel()
    em, qc = 1 + kcf, 2 * np.sqrt(kcf)
    e = qc * em
    ones = np.ones_like(kcf)
    qs, a = [ones, ones, q], [0 * ones, ones, ones]
    b, p = [-2 / em, 2 * kcf, 2 * ones], [em, em, kcf + q**2]
    for _ in range(_cel_channels(kcf.min(keepdims=True), np.zeros(1))[3][0] - 1):
        for c in range(3):
            ratio = e / p[c]
            a[c], b[c], p[c] = a[c] + qs[c] ** 2 * b[c] / p[c], 2 * (b[c] + a[c] * ratio), p[c] + qs[c] ** 2 * ratio
        em, qc, e = em + qc, 2 * np.sqrt(e), 2 * np.sqrt(e) * (em + qc)
    P, Q, G = (np.pi / 2 * (qs[c] * b[c] + a[c] * em) / (em * (qs[c] * em + p[c])) for c in range(3))
    P, Q, G = (x.reshape(kc.shape) for x in (P, Q, G))
    S = Q - 4 * rho / d_plus * P
    br_over_rho = 4 / np.pi * (P / (root * d_plus))
    bz = zeta * (Q + S + np.sign(gamma) * (1 - gamma) * G) / root / (np.pi * (1 + rho))
    dz_br = 4 / np.pi * rho * zeta * (P / d_plus + Q / d_minus) / (root * d_plus)
    dz_bz = ((1 - rho) * Q / d_minus + (1 + rho) * S / d_plus) / root / np.pi
    br_over_rho, bz, dz_br, dz_bz = (x[0] - x[1] for x in (br_over_rho, bz, dz_br, dz_bz))
    field = (J[..., None] * (br_over_rho[..., None] * rho_vector + bz[..., None] * axis)).sum(axis=-2)
    w = rho_vector / np.maximum(rho, 1e-300)[..., None]
    aa, ww, aw = (np.einsum("...i,...j->...ij", x, y) for x, y in ((axis, axis), (w, w), (axis, w)))
    d_rho_br = -dz_bz - br_over_rho
    terms = (br_over_rho[..., None, None] * np.eye(3) + (dz_bz - br_over_rho)[..., None, None] * aa
             + (d_rho_br - br_over_rho)[..., None, None] * ww + dz_br[..., None, None] * (aw + aw.swapaxes(-1, -2)))
    return field, ((J / radius)[..., None, None] * terms).sum(axis=-3)


@pytest.mark.parametrize("case", range(6))
def test_kernel_matches_the_numpy_formulas_over_broadcast_shapes(rng, case):
    """Random batch shapes, moments (m,) or per configuration, radii scalar or per EPM, and the
    dipole standing in for points inside a magnet."""
    m = 1 + case % 3
    batch = [(), (4,), (2, 3), (3, 1), (5,), (2, 2)][case]
    epm_batch = batch[1:] if case % 2 else batch  # EPM arrays broadcast against the points
    radius = rng.uniform(0.02, 0.06, size=m) if case >= 3 else np.array(RADIUS)
    length = rng.uniform(0.03, 0.12, size=m) if case >= 3 else np.array(LENGTH)
    centres = 0.2 * random_axes(rng, epm_batch + (m,))
    axes = random_axes(rng, epm_batch + (m,)) * rng.uniform(0.5, 2.0, size=epm_batch + (m, 1))
    moments = rng.uniform(300, 1000, size=(batch + (m,)) if case % 2 == 0 else (m,))
    points = rng.uniform(-0.15, 0.15, size=batch + (3,))
    field, gradient = CylinderField(radius, length)(points, centres, axes, moments)
    want_field, want_gradient = reference_field(points, centres, axes, moments, radius, length)
    assert field.shape == want_field.shape and gradient.shape == want_gradient.shape
    for ours, theirs in ((field, want_field), (gradient, want_gradient)):
        scale = np.linalg.norm(theirs.reshape(batch + (-1,)), axis=-1)[..., None]
        assert np.all(np.abs(ours - theirs).reshape(batch + (-1,)) <= 1e-13 * scale)
    assert np.array_equal(gradient, gradient.swapaxes(-1, -2))
    # the first point moved inside the first magnet: with inside="dipole" it alone gets the dipole
    points_inside = points.copy()
    flat_centre = np.broadcast_to(centres, batch + (m, 3)).reshape(-1, m, 3)
    depth = 0.3 * min(np.broadcast_to(radius, (m,))[0], 0.5 * np.broadcast_to(length, (m,))[0])
    points_inside.reshape(-1, 3)[0] = flat_centre[0, 0] + depth * random_axes(rng, ())
    with pytest.raises(InsideMagnetError):
        CylinderField(radius, length)(points_inside, centres, axes, moments)
    stand_in, stand_in_gradient = CylinderField(radius, length, inside="dipole")(points_inside, centres, axes, moments)
    dipole, dipole_gradient = summed_field_world(points_inside, centres, axes, moments)
    np.testing.assert_allclose(stand_in.reshape(-1, 3)[0], dipole.reshape(-1, 3)[0], rtol=1e-14)
    np.testing.assert_allclose(stand_in_gradient.reshape(-1, 3, 3)[0], dipole_gradient.reshape(-1, 3, 3)[0],
                               rtol=1e-14, atol=1e-14 * np.abs(dipole_gradient).max())
    np.testing.assert_array_equal(stand_in.reshape(-1, 3)[1:], field.reshape(-1, 3)[1:])
    np.testing.assert_array_equal(stand_in_gradient.reshape(-1, 3, 3)[1:], gradient.reshape(-1, 3, 3)[1:])


def test_broadcast_inputs_give_the_per_point_answer_bit_for_bit():
    """Points (P, 1, 3) against EPM states (n, m, 3) shared by all of them, large enough to be passed
    as broadcast views, small (copied), and a 3-D batch whose leading axes must be merged, all
    equal one call per point."""
    rng = np.random.default_rng(11)
    points = rng.uniform(-0.1, 0.1, size=(2000, 1, 3))
    centres = rng.uniform(0.2, 0.3, size=(5, 2, 3)) * rng.choice([-1.0, 1.0], size=(5, 2, 3))
    axes = random_axes(rng, (5, 2))
    moments = [MOMENT, 0.5 * MOMENT]
    field, gradient = CYLINDER(points, centres, axes, moments)  # 2000 × 5 × 2 × 3 entries: views
    small_field, small_gradient = CYLINDER(points[:3], centres, axes, moments)  # copies
    deep_field, deep_gradient = CYLINDER(np.broadcast_to(points[:, None], (2000, 3, 1, 3)), centres, axes, moments)
    assert field.shape == (2000, 5, 3) and gradient.shape == (2000, 5, 3, 3) and deep_field.shape == (2000, 3, 5, 3)
    np.testing.assert_array_equal(small_field, field[:3])
    np.testing.assert_array_equal(small_gradient, gradient[:3])
    for p in range(0, 2000, 97):
        for k in range(5):
            one_field, one_gradient = CYLINDER(points[p, 0], centres[k], axes[k], moments)
            np.testing.assert_array_equal(field[p, k], one_field)
            np.testing.assert_array_equal(gradient[p, k], one_gradient)
            np.testing.assert_array_equal(deep_field[p, :, k], np.broadcast_to(one_field, (3, 3)))
            np.testing.assert_array_equal(deep_gradient[p, :, k], np.broadcast_to(one_gradient, (3, 3, 3)))


def test_the_field_alone_is_the_full_calls_field_bit_for_bit(rng):
    """``CylinderField.field`` skips the gradient's work, not a bit of the field: broadcast views,
    copies, non-unit axes, and a point inside a magnet (refused, or given the dipole's field)."""
    points = rng.uniform(-0.1, 0.1, size=(2000, 1, 3))
    centres = rng.uniform(0.2, 0.3, size=(5, 2, 3)) * rng.choice([-1.0, 1.0], size=(5, 2, 3))
    axes = random_axes(rng, (5, 2)) * rng.uniform(0.5, 2.0, size=(5, 2, 1))
    moments = [MOMENT, 0.5 * MOMENT]
    points[7, 0] = centres[3, 1] + 0.01 * random_axes(rng, ())  # inside the second magnet of configuration 3
    model = CylinderField(RADIUS, LENGTH, inside="dipole")
    for some in (points, points[:9]):  # views, copies
        field = model.field(some, centres, axes, moments)
        assert field.shape == some.shape[:1] + (5, 3)
        np.testing.assert_array_equal(field, model(some, centres, axes, moments)[0])
    with pytest.raises(InsideMagnetError):
        CYLINDER.field(points, centres, axes, moments)


@pytest.mark.parametrize("with_gradient", [True, False])
def test_the_threaded_kernel_gives_the_serial_kernels_answer_bit_for_bit(rng, with_gradient):
    """``_field_kernel_threads`` (calls of THREADED_PAIRS pairs or more) against ``_field_kernel``: every
    output, with points inside magnets in several slices (the same first inside pair and count) and a
    non-finite point; and a large call through ``CylinderField`` on one thread and on two."""
    points = rng.uniform(-0.1, 0.1, size=(300, 4, 3))
    centres = rng.uniform(0.2, 0.3, size=(300, 4, 2, 3)) * rng.choice([-1.0, 1.0], size=(300, 4, 2, 3))
    axes = random_axes(rng, (300, 4, 2))
    for p, k, j in ((17, 1, 0), (150, 3, 1), (151, 0, 1), (299, 2, 0)):
        points[p, k] = centres[p, k, j] + 0.01 * random_axes(rng, ())
    points[200, 2, 0] = np.nan
    moments = np.broadcast_to([MOMENT, 0.5 * MOMENT], (300, 4, 2))
    geometry = np.full((300, 4, 2), RADIUS), np.full((300, 4, 2), LENGTH)
    serial = _field_kernel(points, centres, axes, moments, *geometry, with_gradient)
    assert serial[3][0] == 4 and serial[4] == 2  # four inside pairs, a non-finite point
    for slices in (1, 7, 64):
        threaded = _field_kernel_threads(points, centres, axes, moments, *geometry, with_gradient, slices)
        for ours, theirs in zip(threaded, serial):
            np.testing.assert_array_equal(ours, theirs)
    points = rng.uniform(-0.1, 0.1, size=(THREADED_PAIRS // 40 + 1, 1, 3))
    centres = rng.uniform(0.2, 0.3, size=(20, 2, 3)) * rng.choice([-1.0, 1.0], size=(20, 2, 3))
    axes = random_axes(rng, (20, 2))
    model = CylinderField(RADIUS, LENGTH)
    call = (lambda: model(points, centres, axes, [MOMENT, MOMENT])) if with_gradient else (
        lambda: (model.field(points, centres, axes, [MOMENT, MOMENT]),))
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    one = call()
    numba.set_num_threads(threads)
    for ours, theirs in zip(call(), one):
        np.testing.assert_array_equal(ours, theirs)
