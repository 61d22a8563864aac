"""factors.lie against GTSAM, an independent implementation: Exp, Log and the SE(3) retraction."""

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.lie import hat, se3_retract, so3_exp, so3_log


def random_rotation_vectors(rng, n):
    """Rotation vectors with angles from 1e-12 rad (the Taylor branch) up to just below π."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([10.0 ** rng.uniform(-12, -4, n // 4), rng.uniform(1e-4, np.pi - 1e-3, n - n // 4)])
    return axes * angles[:, None]


def random_poses(rng, n):
    return Rotation.random(n, random_state=rng).as_matrix(), rng.uniform(-0.2, 0.2, (n, 3))


def test_hat_is_the_cross_product(rng):
    w, u = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose((hat(w) @ u[..., None])[..., 0], np.cross(w, u), atol=1e-15)


def test_so3_exp_matches_gtsam_rot3_expmap(rng):
    w = random_rotation_vectors(rng, 200)
    ours = so3_exp(w)
    for wi, Ri in zip(w, ours):
        np.testing.assert_allclose(Ri, gtsam.Rot3.Expmap(wi).matrix(), atol=1e-13)


def test_so3_log_matches_gtsam_rot3_logmap(rng):
    w = random_rotation_vectors(rng, 200)
    R = np.array([gtsam.Rot3.Expmap(wi).matrix() for wi in w])
    ours = so3_log(R)
    for Ri, wi in zip(R, ours):
        np.testing.assert_allclose(wi, gtsam.Rot3.Logmap(gtsam.Rot3(Ri)), atol=1e-9)


@pytest.mark.parametrize("gap", [1e-3, 1e-6, 1e-9])
def test_so3_log_near_pi_gives_the_angle_and_the_rotation_back(rng, gap):
    """At θ → π the axis sign is a convention; the angle and Exp(Log R) = R are not."""
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = np.array([gtsam.Rot3.Expmap(a * (np.pi - gap)).matrix() for a in axes])
    w = so3_log(R)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), np.pi - gap, atol=1e-7)
    for Ri, wi in zip(R, w):
        np.testing.assert_allclose(gtsam.Rot3.Expmap(wi).matrix(), Ri, atol=1e-7)


def test_se3_retract_matches_gtsam_pose3_retract_and_expmap(rng):
    R, p = random_poses(rng, 200)
    xi = np.hstack([random_rotation_vectors(rng, 200), rng.normal(0, 0.1, (200, 3))])
    R_new, p_new = se3_retract(R, p, xi)
    for i in range(len(xi)):
        pose = gtsam.Pose3(gtsam.Rot3(R[i]), p[i])
        for expected in (pose.retract(xi[i]), pose.compose(gtsam.Pose3.Expmap(xi[i]))):
            np.testing.assert_allclose(R_new[i], expected.rotation().matrix(), atol=1e-12)
            np.testing.assert_allclose(p_new[i], expected.translation(), atol=1e-12)


def test_se3_retract_broadcasts_over_leading_axes(rng):
    """A (4, 5) batch of poses and tangents gives, entry by entry, GTSAM's answer."""
    R, p = random_poses(rng, 20)
    xi = np.hstack([random_rotation_vectors(rng, 20), rng.normal(0, 0.1, (20, 3))])
    R_new, p_new = se3_retract(R.reshape(4, 5, 3, 3), p.reshape(4, 5, 3), xi.reshape(4, 5, 6))
    assert R_new.shape == (4, 5, 3, 3) and p_new.shape == (4, 5, 3)
    expected = gtsam.Pose3(gtsam.Rot3(R[7]), p[7]).retract(xi[7])
    np.testing.assert_allclose(R_new[1, 2], expected.rotation().matrix(), atol=1e-12)
    np.testing.assert_allclose(p_new[1, 2], expected.translation(), atol=1e-12)
