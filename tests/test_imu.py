"""IMU preintegration (magfg.estimators.imu): GTSAM's CombinedImuFactor chain against simulated truth."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.lie import so3_log
from magfg.estimators.imu import (RunningPreintegration, add_imu_chain, bias_prior_sigmas, preintegrate,
                                  preintegration_params)
from magfg.sim.sensor_model import quantize_and_saturate, read_gyro
from magfg.sim.sensor_motion import MotionSpec, random_pose, sensor_kinematics

MOVE = MotionSpec("move", speed=0.01, turn=np.radians(20.0))
KEY_STEP = 10  # samples between pose keys (0.2 s at 50 Hz)


def moving_truth(rig, seconds, seed):
    """Sample times (N,) s at the rig's rate and the ``Kinematics`` of a 10 mm/s, 20 °/s move."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * rig.rate)) + 1) / rig.rate
    rotation0, position0 = random_pose(rig, rng)
    return t, sensor_kinematics(t, rotation0, position0, MOVE, rng, rig), rng


def specific_force(rig, k):
    return np.einsum("nji,nj->ni", k.rotation, k.acceleration - rig.gravity_world)


def pose(k, i):
    return gtsam.Pose3(gtsam.Rot3(k.rotation[i]), k.position[i])


def solve_chain(rig, t, k, gyro, accel, prior_every, pose_sigmas, first_velocity=True):
    """Chain over a pose key every KEY_STEP samples; pose priors (truth) every ``prior_every`` keys,
    a velocity prior at key 0, the turn-on bias prior at key 0. Initial values: the truth's poses
    shifted by 1 cm, zero velocity and bias. Returns (values, marginals, key sample indices)."""
    graph = gtsam.NonlinearFactorGraph()
    index = np.arange(0, len(t), KEY_STEP)
    add_imu_chain(graph, preintegration_params(rig), t[index], t, gyro, accel)
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas)
    for key in range(0, len(index), prior_every):
        graph.add(gtsam.PriorFactorPose3(X(key), pose(k, index[key]), pose_noise))
    if first_velocity:
        graph.add(gtsam.PriorFactorVector(V(0), k.velocity[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(bias_prior_sigmas(rig, 0.05))))
    initial = gtsam.Values()
    for key, i in enumerate(index):
        initial.insert(X(key), gtsam.Pose3(gtsam.Rot3(k.rotation[i]), k.position[i] + 0.01))
        initial.insert(V(key), np.zeros(3))
        initial.insert(B(key), gtsam.imuBias.ConstantBias())
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return values, gtsam.Marginals(graph, values), index


def pose_errors(values, k, index):
    """Position (m) and orientation (rad) error of every pose key against the truth."""
    position = np.array([np.linalg.norm(values.atPose3(X(key)).translation() - k.position[i]) for key, i in enumerate(index)])
    angle = np.array([np.linalg.norm(so3_log(k.rotation[i].T @ values.atPose3(X(key)).rotation().matrix()))
                      for key, i in enumerate(index)])
    return position, angle


def test_chain_reproduces_a_move_from_perfect_readings(rig):
    """Only the first pose and velocity are known: 6 s of IMU alone stay within 0.5 mm and 0.002°."""
    t, k, _ = moving_truth(rig, 6.0, seed=3)
    exact = 1e-6 * np.ones(6)
    values, _, index = solve_chain(rig, t, k, k.angular_rate, specific_force(rig, k), prior_every=len(t), pose_sigmas=exact)
    position, angle = pose_errors(values, k, index)
    assert np.linalg.norm(k.position[-1] - k.position[0]) > 0.03  # it travelled
    assert position.max() < 0.5e-3 and np.degrees(angle.max()) < 2e-3
    velocity = np.array([values.atVector(V(key)) for key in range(len(index))])
    np.testing.assert_allclose(velocity, k.velocity[index], atol=2e-4)


def test_constant_biases_are_recovered_from_pose_fixes_every_second(rig):
    """Realistic noise, gyro bias (0.3, −0.4, 0.2) °/s and accelerometer bias (30, −20, 25) mm/s²,
    a 1 mm / 0.5° pose fix each second for 10 s: the bias is found within 3σ on every axis (χ² of
    the six), with σ a small fraction of the bias."""
    t, k, rng = moving_truth(rig, 10.0, seed=0)
    gyro_bias, accel_bias = np.radians([0.3, -0.4, 0.2]), np.array([0.03, -0.02, 0.025])
    accel = specific_force(rig, k) + accel_bias + rig.imu.accel_noise * rng.normal(size=k.position.shape)
    accel, _ = quantize_and_saturate(accel, rig.imu.accel_lsb, rig.imu.accel_range)
    gyro, _ = read_gyro(rig, k.angular_rate, gyro_bias, rng)
    fixes = np.r_[np.full(3, np.radians(0.5)), np.full(3, 1e-3)]
    values, marginals, index = solve_chain(rig, t, k, gyro, accel, prior_every=int(rig.rate) // KEY_STEP,
                                           pose_sigmas=fixes, first_velocity=False)
    middle = len(index) // 2
    bias = values.atConstantBias(B(middle))
    covariance = marginals.marginalCovariance(B(middle))
    error = np.r_[bias.accelerometer() - accel_bias, bias.gyroscope() - gyro_bias]
    sigma = np.sqrt(np.diag(covariance))
    assert np.all(np.abs(error) < 3 * sigma)
    assert error @ np.linalg.solve(covariance, error) < 22.5  # χ²(6) at 99.9 %
    assert np.all(sigma[:3] < 0.5 * np.abs(accel_bias)) and np.all(sigma[3:] < 0.1 * np.abs(gyro_bias))


def test_preintegrated_noise_covariance_matches_the_simulated_scatter(rig):
    """1 s of static readings with the rig's noise, 300 times: the spread of the preintegrated
    rotation and velocity is the covariance GTSAM computes from preintegration_params."""
    rng = np.random.default_rng(5)
    t = np.arange(int(rig.rate) + 1) / rig.rate
    params = preintegration_params(rig)
    still = np.tile(-rig.gravity_world, (len(t), 1))
    quiet = replace(rig, imu=replace(rig.imu, gyro_lsb=1e-12))
    draws = []
    for _ in range(300):
        gyro, _ = read_gyro(quiet, np.zeros((len(t), 3)), np.zeros(3), rng)
        accel = still + rig.imu.accel_noise * rng.normal(size=still.shape)
        pim = preintegrate(params, t, gyro, accel, t[0], t[-1])
        draws.append(np.r_[so3_log(pim.deltaRij().matrix()), pim.deltaVij() - pim.deltaTij() * -rig.gravity_world])
    covariance = pim.preintMeasCov()
    predicted = np.sqrt(np.diag(covariance)[[0, 1, 2, 6, 7, 8]])  # GTSAM's order: rotation, position, velocity, ...
    np.testing.assert_allclose(np.std(draws, axis=0), predicted, rtol=0.2)


def test_preintegration_runs_between_sample_times_only(rig):
    t = np.arange(11) / rig.rate
    zeros = np.zeros((11, 3))
    with pytest.raises(ValueError, match="between two sample times"):
        preintegrate(preintegration_params(rig), t, zeros, zeros, t[0], 0.5 * (t[3] + t[4]))
    with pytest.raises(ValueError, match="between two sample times"):
        preintegrate(preintegration_params(rig), t, zeros, zeros, t[5], t[5])


def _same_preintegration(a, b):
    for name in ("deltaRij", "deltaPij", "deltaVij", "preintMeasCov"):
        left, right = getattr(a, name)(), getattr(b, name)()
        left, right = (x.matrix() if hasattr(x, "matrix") else np.asarray(x) for x in (left, right))
        np.testing.assert_array_equal(left, right, err_msg=name)


def test_running_preintegration_is_the_blocks_preintegration(rig):
    """Samples integrated one by one as they arrive give the block's preintegration to the bit;
    asked for another span or bias, or after a non-finite reading, it gives none."""
    t, k, _ = moving_truth(rig, 1.0, seed=4)
    gyro, accel = k.angular_rate, specific_force(rig, k)
    params = preintegration_params(rig)
    bias = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]), np.radians([0.3, -0.2, 0.1]))
    running = RunningPreintegration(params)
    first, last = 3, 23
    running.start((t[first], gyro[first], accel[first]), bias)
    for i in range(first + 1, last + 1):
        running.add(t[i], gyro[i], accel[i])
    _same_preintegration(running.take(t[first], t[last], bias), preintegrate(params, t, gyro, accel, t[first], t[last], bias))
    assert running.take(t[first], t[last], bias) is None  # taken once

    def integrated(readings, t_to=t[last], asked_bias=bias):
        running.start((t[first], gyro[first], accel[first]), bias)
        for i, g, a in readings:
            running.add(t[i], g, a)
        return running.take(t[first], t_to, asked_bias)

    steps = [(i, gyro[i], accel[i]) for i in range(first + 1, last + 1)]
    assert integrated(steps, t_to=t[last - 1]) is None
    assert integrated(steps, asked_bias=gtsam.imuBias.ConstantBias()) is None
    broken = list(steps)
    broken[5] = (broken[5][0], np.array([np.nan, 0.0, 0.0]), broken[5][2])
    assert integrated(broken) is None
    assert integrated([s if j != 7 else (s[0], None, s[2]) for j, s in enumerate(steps)]) is None
