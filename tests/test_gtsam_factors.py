"""GTSAM custom factors: errors and Jacobians equal the numpy models and numerical
derivatives; the stacked and per-configuration factors linearize identically."""

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, field_norm, gravity_direction
from factors.gtsam_factors import (
    _fill_jacobian,
    field_factor,
    field_norm_factor,
    gravity_factor,
    noise_model,
    stacked_block_factor,
)
from magfg.estimators.blocks import Block
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.noise import graph_noise
from pose_derivatives import numerical_jacobian

KEY = gtsam.symbol("x", 0)


@pytest.fixture
def scene(rng):
    n, m = 5, 2
    epm_position = rng.normal(size=(n, m, 3))
    epm_position *= 0.25 / np.linalg.norm(epm_position, axis=-1, keepdims=True)
    epm_axis = rng.normal(size=(n, m, 3))
    epm_axis /= np.linalg.norm(epm_axis, axis=-1, keepdims=True)
    moment = np.array([970.1, 970.1])
    R = Rotation.random(random_state=rng).as_matrix()
    p = rng.uniform(-0.1, 0.1, size=3)
    mag = field_in_sensor(R, p, epm_position, epm_axis, moment)[0] + 1e-5 * rng.normal(size=(n, 3))
    pose = gtsam.Pose3(gtsam.Rot3(R), p)
    values = gtsam.Values()
    values.insert(KEY, pose)
    return dict(epm_position=epm_position, epm_axis=epm_axis, moment=moment, R=R, p=p, mag=mag,
                pose=pose, values=values)


def analytic_jacobian(factor, values):
    linear = factor.linearize(values)
    A = linear.jacobian()[0]
    sigmas = factor.noiseModel().sigmas()
    return A * sigmas[:, None]  # undo whitening


def test_field_factor_error_and_jacobian(scene):
    s = scene
    for i in range(len(s["mag"])):
        factor = field_factor(KEY, s["mag"][i], s["epm_position"][i], s["epm_axis"][i], s["moment"],
                              noise_model([3e-6] * 3))
        predicted, J = field_in_sensor(s["R"], s["p"], s["epm_position"][i], s["epm_axis"][i], s["moment"])
        np.testing.assert_allclose(factor.unwhitenedError(s["values"]), predicted - s["mag"][i], rtol=1e-12)
        np.testing.assert_allclose(analytic_jacobian(factor, s["values"]), J, rtol=1e-9, atol=1e-15)
        numeric = numerical_jacobian(factor, s["pose"])
        np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


def test_norm_and_gravity_factors_error_and_jacobian(scene):
    s = scene
    norm_factor = field_norm_factor(KEY, np.linalg.norm(s["mag"][0]), s["epm_position"][0], s["epm_axis"][0],
                                    s["moment"], noise_model([3e-6]))
    norm, J_norm = field_norm(s["R"], s["p"], s["epm_position"][0], s["epm_axis"][0], s["moment"])
    np.testing.assert_allclose(norm_factor.unwhitenedError(s["values"]), [norm - np.linalg.norm(s["mag"][0])])
    numeric = numerical_jacobian(norm_factor, s["pose"])
    np.testing.assert_allclose(J_norm, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    up_world = np.array([0.0, 0.0, 1.0])
    measured = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])
    g_factor = gravity_factor(KEY, measured, up_world, noise_model([1e-3] * 3))
    up, J_up = gravity_direction(s["R"], up_world)
    np.testing.assert_allclose(g_factor.unwhitenedError(s["values"]), up - measured, rtol=1e-12)
    np.testing.assert_allclose(J_up, numerical_jacobian(g_factor, s["pose"]), atol=1e-8)


@pytest.mark.parametrize("with_norm", [False, True])
def test_stacked_and_per_configuration_factors_linearize_identically(rig, scene, with_norm):
    s = scene
    noise = graph_noise(rig)
    block = Block(t=0.0, mag=s["mag"], epm_position=s["epm_position"], epm_axis=s["epm_axis"],
                  up_sensor=s["R"].T @ rig.up_world, accel_count=5)
    stacked = gtsam.NonlinearFactorGraph()
    single = gtsam.NonlinearFactorGraph()
    for f in block_factors(KEY, block, s["moment"], noise, rig.up_world, field_model=rig.field_model, stacked=True, with_norm=with_norm):
        stacked.add(f)
    for f in block_factors(KEY, block, s["moment"], noise, rig.up_world, field_model=rig.field_model, stacked=False, with_norm=with_norm):
        single.add(f)
    assert stacked.size() == 2 and single.size() == (10 if with_norm else 5) + 1
    H_stacked = stacked.linearize(s["values"]).hessian()
    H_single = single.linearize(s["values"]).hessian()
    np.testing.assert_allclose(H_stacked[0], H_single[0], rtol=1e-9)  # information matrix
    np.testing.assert_allclose(H_stacked[1], H_single[1], rtol=1e-9)  # information vector
    assert stacked.error(s["values"]) == pytest.approx(single.error(s["values"]), rel=1e-12)


def test_stacked_factor_matches_models_row_for_row(scene):
    s = scene
    n = len(s["mag"])
    factor = stacked_block_factor(KEY, s["mag"], s["epm_position"], s["epm_axis"], s["moment"],
                                  noise_model([3e-6] * (4 * n)), with_norm=True)
    norm, _ = field_norm(s["R"], s["p"], s["epm_position"], s["epm_axis"], s["moment"])
    field, _ = field_in_sensor(s["R"], s["p"], s["epm_position"], s["epm_axis"], s["moment"])
    expected = np.concatenate([norm - np.linalg.norm(s["mag"], axis=-1), (field - s["mag"]).ravel()])
    np.testing.assert_allclose(factor.unwhitenedError(s["values"]), expected, rtol=1e-12)
    numeric = numerical_jacobian(factor, s["pose"])
    np.testing.assert_allclose(analytic_jacobian(factor, s["values"]), numeric, rtol=1e-6,
                               atol=1e-6 * np.abs(numeric).max())


def test_robust_loss_downweights_an_outlier(scene):
    s = scene
    bad = s["mag"][0] + 1e-3  # 1 mT off: hundreds of σ
    gaussian = field_factor(KEY, bad, s["epm_position"][0], s["epm_axis"][0], s["moment"], noise_model([3e-6] * 3))
    huber = field_factor(KEY, bad, s["epm_position"][0], s["epm_axis"][0], s["moment"],
                         noise_model([3e-6] * 3, robust="huber"))
    assert huber.error(s["values"]) < 0.05 * gaussian.error(s["values"])
    with pytest.raises(ValueError, match="robust loss"):
        noise_model([1.0], robust="tukey-ish")


def test_jacobian_of_wrong_shape_is_refused_before_gtsam_sees_it():
    H = [None]
    with pytest.raises(ValueError, match=r"shape \(3, 5\), expected \(3, 6\)"):
        _fill_jacobian(H, np.zeros((3, 5)), 3)
    with pytest.raises(ValueError, match="not finite"):
        _fill_jacobian(H, np.full((3, 6), np.nan), 3)
    assert H[0] is None


def test_a_remembered_linearization_is_never_stale(scene, rng):
    """Linearized at A, then B, then A again: each time the rows of a fresh factor at that point."""
    s = scene

    def fresh():
        return [stacked_block_factor(KEY, s["mag"], s["epm_position"], s["epm_axis"], s["moment"],
                                     noise_model([3e-6] * 15), False),
                gravity_factor(KEY, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), noise_model([1e-3] * 3))]

    moved = gtsam.Values()
    moved.insert(KEY, s["pose"].retract(1e-3 * rng.normal(size=6)))
    remembering = fresh()
    for values in (s["values"], moved, s["values"], s["values"], moved):
        for factor, reference in zip(remembering, fresh()):
            (A, b), (A_fresh, b_fresh) = factor.linearize(values).jacobian(), reference.linearize(values).jacobian()
            np.testing.assert_array_equal(A, A_fresh)
            np.testing.assert_array_equal(b, b_fresh)
            np.testing.assert_array_equal(factor.unwhitenedError(values), reference.unwhitenedError(values))
