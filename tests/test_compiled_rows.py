"""The compiled field kernel and the compiled moving-block rows give the numpy models' numbers."""

import gtsam
import numpy as np
import pytest

from factors.compiled_rows import CYLINDER, DIPOLE, kernel_spec, raise_for_status, summed_field_gradient
from factors.cylinder import CylinderField
from factors.dipole import SingularFieldError, summed_field_world
from magfg.estimators.motion import moving_block_factor
from magfg.estimators.blocks import Block

CYLINDER_MODEL = CylinderField(0.0508, 0.1016, inside="dipole")


def random_configurations(rng, k, m):
    epm_position = rng.uniform(0.15, 0.3, size=(k, m, 3)) * rng.choice([-1.0, 1.0], size=(k, m, 3))
    epm_axis = rng.normal(size=(k, m, 3))
    epm_axis /= np.linalg.norm(epm_axis, axis=-1, keepdims=True)
    return rng.uniform(-0.1, 0.1, size=(k, 3)), epm_position, epm_axis, rng.uniform(500.0, 1000.0, size=m)


@pytest.mark.parametrize("model, kind", [(summed_field_world, DIPOLE), (CYLINDER_MODEL, CYLINDER)])
def test_the_kernel_matches_the_numpy_field_model(rng, model, kind):
    points, epm_position, epm_axis, epm_moment = random_configurations(rng, 7, 3)
    points[0] = epm_position[0, 1] + 0.01 * epm_axis[0, 1]  # inside the second magnet: the dipole stands in
    field, gradient, status = summed_field_gradient(points, epm_position, epm_axis, epm_moment, *kernel_spec(model))
    assert status == 0 and kernel_spec(model)[0] == kind
    expected_field, expected_gradient = model(points, epm_position, epm_axis, epm_moment)
    np.testing.assert_allclose(field, expected_field, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(gradient, expected_gradient, rtol=1e-12, atol=1e-15)


def test_models_the_kernel_does_not_compute_keep_the_numpy_path():
    assert kernel_spec(CylinderField(0.05, 0.1)) is None  # "raise" inside: only numpy names the point
    assert kernel_spec(lambda *args: summed_field_world(*args)) is None


def test_bad_points_give_the_numpy_models_errors(rng):
    points, epm_position, epm_axis, epm_moment = random_configurations(rng, 2, 1)
    points[1] = epm_position[1, 0]
    *_, status = summed_field_gradient(points, epm_position, epm_axis, epm_moment, DIPOLE, 1.0, 1.0)
    with pytest.raises(SingularFieldError, match="singular"):
        raise_for_status(status)
    points[1] = np.nan
    *_, status = summed_field_gradient(points, epm_position, epm_axis, epm_moment, CYLINDER, 0.05, 0.1)
    with pytest.raises(ValueError, match="non-finite"):
        raise_for_status(status)


@pytest.mark.parametrize("model", [summed_field_world, CYLINDER_MODEL], ids=["dipole", "cylinder"])
def test_the_compiled_moving_block_factor_linearizes_as_the_numpy_one(rng, model):
    k, m = 5, 2
    _, epm_position, epm_axis, epm_moment = random_configurations(rng, k, m)
    block = Block(t=1.0, mag=rng.normal(scale=1e-3, size=(k, 3)), epm_position=epm_position, epm_axis=epm_axis,
                  up_sensor=None, accel_count=0)
    tau = np.linspace(0.3, 0.0, k)
    D = np.array([gtsam.Rot3.Expmap(0.02 * rng.normal(size=3)).matrix() for _ in range(k)])
    offsets = (tau, D, 1e-3 * rng.normal(size=(k, 3)), 1e-3 * rng.normal(size=(k, 3)))
    noise = gtsam.noiseModel.Unit.Create(3 * k)
    compiled = moving_block_factor(1, 2, block, offsets, epm_moment, noise, model)
    numpy_path = moving_block_factor(1, 2, block, offsets, epm_moment, noise, lambda *args: model(*args))
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.uniform(-0.05, 0.05, size=3)))
    values.insert(2, rng.normal(scale=0.01, size=3))
    np.testing.assert_allclose(compiled.unwhitenedError(values), numpy_path.unwhitenedError(values), rtol=1e-12, atol=1e-18)
    (A, b), (A_numpy, b_numpy) = compiled.linearize(values).jacobian(), numpy_path.linearize(values).jacobian()
    np.testing.assert_allclose(A, A_numpy, rtol=1e-10, atol=1e-15)  # both keys: pose (6 columns), velocity (3)
    np.testing.assert_allclose(b, b_numpy, rtol=1e-10, atol=1e-18)
