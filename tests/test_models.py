"""Measurement models: analytic SE(3) Jacobians against central differences; the dipole
against closed-form values and magpylib."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import (
    SingularFieldError,
    field_in_sensor,
    field_norm,
    gravity_direction,
    se3_retract,
    summed_field_world,
)
from factors.dipole import dipole_field_world
from factors.lie import so3_exp, so3_log

STEP = 1e-6  # rad and m


def random_configurations(rng, n_epms, n_configs, radius=0.25):
    """EPMs scattered on a sphere of ``radius`` m around the workspace, random axes."""
    direction = rng.normal(size=(n_configs, n_epms, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    axis = rng.normal(size=(n_configs, n_epms, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    moment = rng.uniform(500.0, 1000.0, size=n_epms)
    return radius * direction, axis, moment


def random_pose(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.1, 0.1, size=3)


def numeric_jacobian(model, R, p, rows):
    """Central differences of model(R, p) along T·Exp(ξ), ξ = [ω, v]."""
    J = np.zeros(np.shape(model(R, p)) + (6,))
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = STEP
        plus = model(*se3_retract(R, p, xi))
        minus = model(*se3_retract(R, p, -xi))
        J[..., k] = (plus - minus) / (2 * STEP)
    return J.reshape(np.shape(model(R, p))[:-1] + (rows, 6)) if rows == 1 else J


def assert_jacobian_close(analytic, numeric):
    scale = np.max(np.abs(numeric))
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * scale)


@pytest.mark.parametrize("n_epms", [1, 2, 3, 4, 5, 6])
def test_field_jacobian_matches_central_differences(rng, n_epms):
    epm_position, epm_axis, moment = random_configurations(rng, n_epms, n_configs=7)
    for _ in range(5):
        R, p = random_pose(rng)

        def model(R_, p_):
            return field_in_sensor(R_, p_[None], epm_position, epm_axis, moment)[0]

        value, J = field_in_sensor(R, p[None], epm_position, epm_axis, moment)
        assert value.shape == (7, 3) and J.shape == (7, 3, 6)
        assert_jacobian_close(J, numeric_jacobian(model, R, p, rows=3))


@pytest.mark.parametrize("n_epms", [1, 2, 6])
def test_norm_jacobian_matches_central_differences(rng, n_epms):
    epm_position, epm_axis, moment = random_configurations(rng, n_epms, n_configs=7)
    for _ in range(5):
        R, p = random_pose(rng)

        def model(R_, p_):
            return field_norm(R_, p_[None], epm_position, epm_axis, moment)[0][..., None]

        value, J = field_norm(R, p[None], epm_position, epm_axis, moment)
        assert value.shape == (7,) and J.shape == (7, 1, 6)
        np.testing.assert_array_equal(J[..., :3], 0.0)
        assert_jacobian_close(J, numeric_jacobian(model, R, p, rows=3)[..., None, :].reshape(J.shape))


def test_gravity_jacobian_matches_central_differences(rng):
    up = np.array([0.0, 0.0, 1.0])
    for _ in range(10):
        R, p = random_pose(rng)
        value, J = gravity_direction(R, up)
        np.testing.assert_allclose(value, R.T @ up)
        assert_jacobian_close(J, numeric_jacobian(lambda R_, p_: gravity_direction(R_, up)[0], R, p, rows=3))


def test_jacobians_near_degenerate_geometry(rng):
    """Two equal, opposite EPMs symmetric about the sensor: the field nearly cancels."""
    R, _ = random_pose(rng)
    p = np.array([0.0, 0.0, 1e-4])
    epm_position = np.array([[[0.25, 0.0, 0.0], [-0.25, 0.0, 0.0]]])
    epm_axis = np.array([[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]])
    moment = np.array([970.1, 970.1])
    value, J = field_in_sensor(R, p[None], epm_position, epm_axis, moment)
    single_epm_field = 970.1 * 1e-7 / 0.25**3
    assert np.linalg.norm(value) < 1e-2 * single_epm_field

    def model(R_, p_):
        return field_in_sensor(R_, p_[None], epm_position, epm_axis, moment)[0]

    assert_jacobian_close(J, numeric_jacobian(model, R, p, rows=3))
    # Sensor on the axis of a single EPM (r parallel to m): a special case of the gradient.
    on_axis = np.array([[[0.3, 0.0, 0.0]]]), np.array([[[1.0, 0.0, 0.0]]]), np.array([970.1])

    def model_axis(R_, p_):
        return field_in_sensor(R_, p_[None], *on_axis)[0]

    assert_jacobian_close(field_in_sensor(R, np.zeros((1, 3)), *on_axis)[1],
                          numeric_jacobian(model_axis, R, np.zeros(3), rows=3))


def test_vectorized_over_poses_and_configurations(rng):
    epm_position, epm_axis, moment = random_configurations(rng, 2, n_configs=4)
    Rs = Rotation.random(3, random_state=rng).as_matrix()
    ps = rng.uniform(-0.1, 0.1, size=(3, 3))
    batched, J = field_in_sensor(Rs[:, None], ps[:, None], epm_position[None], epm_axis[None], moment)
    assert batched.shape == (3, 4, 3) and J.shape == (3, 4, 3, 6)
    for i in range(3):
        single, J_single = field_in_sensor(Rs[i], ps[i][None], epm_position, epm_axis, moment)
        np.testing.assert_allclose(batched[i], single, rtol=1e-14)
        np.testing.assert_allclose(J[i], J_single, rtol=1e-14)


def test_dipole_closed_form_on_axis_and_equator():
    moment, r = 970.1, 0.2
    axis = np.array([0.0, 0.0, 1.0])
    on_axis, _ = dipole_field_world(np.array([0.0, 0.0, r]), moment * axis)
    equator, _ = dipole_field_world(np.array([r, 0.0, 0.0]), moment * axis)
    np.testing.assert_allclose(on_axis, [0.0, 0.0, 2e-7 * moment / r**3], rtol=1e-14)
    np.testing.assert_allclose(equator, [0.0, 0.0, -1e-7 * moment / r**3], rtol=1e-14)


def test_dipole_matches_magpylib(rng):
    magpy = pytest.importorskip("magpylib")
    epm_position, epm_axis, moment = random_configurations(rng, 3, n_configs=1)
    points = rng.uniform(-0.1, 0.1, size=(20, 3))
    ours, _ = summed_field_world(points, epm_position[0], epm_axis[0], moment)
    dipoles = [magpy.misc.Dipole(moment=moment[j] * epm_axis[0, j], position=epm_position[0, j]) for j in range(3)]
    theirs = sum(magpy.getB(d, points) for d in dipoles)
    np.testing.assert_allclose(ours, theirs, rtol=1e-9)


def test_gradient_is_symmetric_and_traceless(rng):
    epm_position, epm_axis, moment = random_configurations(rng, 4, n_configs=5)
    _, gradient = summed_field_world(np.zeros((1, 3)), epm_position, epm_axis, moment)
    np.testing.assert_allclose(gradient, np.swapaxes(gradient, -1, -2), atol=1e-15)
    np.testing.assert_allclose(np.trace(gradient, axis1=-2, axis2=-1), 0.0, atol=1e-12)


def test_sensor_at_epm_centre_is_a_clear_error():
    with pytest.raises(SingularFieldError, match="singular"):
        summed_field_world(np.zeros(3), np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([970.1]))


def test_so3_log_inverts_exp_including_near_pi(rng):
    w = rng.normal(size=(50, 3))
    w *= (rng.uniform(0, np.pi - 1e-3, size=50) / np.linalg.norm(w, axis=-1))[:, None]
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-9)
    axis = np.array([0.6, 0.0, 0.8])
    np.testing.assert_allclose(so3_exp(so3_log(so3_exp(np.pi * axis))), so3_exp(np.pi * axis), atol=1e-9)
