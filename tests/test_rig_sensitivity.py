"""The field's sensitivities to the rig's errors (magfg.estimators.rig_sensitivity) against central
differences of the point-dipole field with each error applied, and its pose Jacobian against the
measurement model's."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.dipole import summed_field_world
from factors.models import field_in_sensor
from magfg.estimators.rig_sensitivity import rig_error_information, rig_error_rows

STEP = 1e-6  # relative or absolute (m, rad) perturbation of the central differences


def scene(rng, k=4, m=2):
    """A pose and k configurations of m EPMs 0.2-0.3 m away, random axes (one along ±x, where
    the perpendicular basis switches its helper)."""
    rotation = Rotation.random(random_state=rng).as_matrix()
    position = rng.uniform(-0.05, 0.05, 3)
    direction = rng.normal(size=(k, m, 3))
    epm_position = position + rng.uniform(0.2, 0.3, (k, m, 1)) * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    axis = rng.normal(size=(k, m, 3))
    axis[0, 0] = [0.95, 0.1, 0.0]
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return rotation, position, epm_position, axis, rng.uniform(800.0, 1000.0, m)


def sensor_field(rotation, position, epm_position, axis, moment):
    return summed_field_world(position, epm_position, axis, moment)[0] @ rotation  # Rᵀ B (k, 3)


def perpendiculars(axis):
    """The documented basis: e₁ = a × x̂ (a × ŷ when |a_x| ≥ 0.9), normalized; e₂ = a × e₁."""
    helper = np.where(np.abs(axis[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    first = np.cross(axis, helper)
    first /= np.linalg.norm(first, axis=-1, keepdims=True)
    return first, np.cross(axis, first)


@pytest.mark.parametrize("seed", range(3))
def test_the_sensitivities_match_central_differences_of_the_perturbed_rig(seed):
    rng = np.random.default_rng(seed)
    rotation, position, epm_position, axis, moment = scene(rng)
    k, m = axis.shape[:2]
    J_pose, J_errors = rig_error_rows(rotation, position, epm_position, axis, moment)
    assert J_errors.shape == (k, 3, 6 * m + 9)

    def difference(perturb):
        plus, minus = (sensor_field(rotation, position, *perturb(sign * STEP)) for sign in (1.0, -1.0))
        return (plus - minus) / (2.0 * STEP)

    for j in range(m):
        for a in range(3):  # the magnet sits at the reported centre + δ
            def shifted(d, j=j, a=a):
                moved = epm_position.copy()
                moved[:, j, a] += d
                return moved, axis, moment
            np.testing.assert_allclose(J_errors[:, :, 6 * j + a], difference(shifted), rtol=1e-6, atol=1e-9)

        def scaled(d, j=j):
            return epm_position, axis, moment * np.where(np.arange(m) == j, 1.0 + d, 1.0)
        np.testing.assert_allclose(J_errors[:, :, 6 * j + 3], difference(scaled), rtol=1e-6, atol=1e-12)
        for t, direction in enumerate(perpendiculars(axis[:, j])):  # each configuration's axis tilted toward e_t
            def tilted(d, j=j, direction=direction):
                turned = axis.copy()
                turned[:, j] = np.cos(d) * axis[:, j] + np.sin(d) * direction
                return epm_position, turned, moment
            np.testing.assert_allclose(J_errors[:, :, 6 * j + 4 + t], difference(tilted), rtol=1e-6, atol=1e-12)

    # Hall: raw = (I + diag(g)) B + μ × B + o, per axis c the columns (gain, misalignment, offset)
    field = sensor_field(rotation, position, epm_position, axis, moment)
    for c in range(3):
        unit = np.eye(3)[c]
        np.testing.assert_allclose(J_errors[:, :, 6 * m + 3 * c], field * unit, rtol=1e-12)
        np.testing.assert_allclose(J_errors[:, :, 6 * m + 3 * c + 1], np.cross(unit, field), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(J_errors[:, :, 6 * m + 3 * c + 2], np.broadcast_to(unit, (k, 3)))

    _, expected_pose = field_in_sensor(rotation, position, epm_position, axis, moment)
    np.testing.assert_allclose(J_pose, expected_pose, rtol=1e-10, atol=1e-15)


def test_the_weighted_information_is_the_products_of_the_weighted_rows(rng):
    rotation, position, epm_position, axis, moment = scene(rng)
    weight = rng.uniform(1e3, 1e4, size=(len(epm_position), 3))
    J_pose, J_errors = rig_error_rows(rotation, position, epm_position, axis, moment)
    A, B = (J_pose * weight[..., None]).reshape(-1, 6), (J_errors * weight[..., None]).reshape(-1, J_errors.shape[-1])
    information, cross = rig_error_information(rotation, position, epm_position, axis, moment, weight)
    np.testing.assert_allclose(information, A.T @ A, rtol=1e-12)
    np.testing.assert_allclose(cross, A.T @ B, rtol=1e-11, atol=1e-12 * np.abs(A.T @ B).max())
