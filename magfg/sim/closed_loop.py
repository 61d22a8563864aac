"""Simulation with the EPM path planned in the loop: estimator → planner → arms → sensors → estimator.

``closed_loop`` runs P independent simulated sensors, each with its own arms: every block, the
estimator's posterior (``EkfLoop``: the paper's EKF from T0 = I, batched; ``SmootherLoop``: the
fixed-lag smoother of one sensor, whose planner uses prior pose hypotheses until its first
estimate) goes to a ``magfg.planning.BlockPlanner``, the arms follow the planned block, the
sensors read it (``sensor_model.read_sensors``, the rig's true field model and hidden errors),
and the estimator consumes the readings. Truth poses are static (P, 3, 3), (P, 3) or per sample
(P, N, 3, 3), (P, N, 3) m, world from sensor; the arms start as at the second of two path samples
epm_position, epm_axis ((P,) 2, m, 3), world (``ArmState.from_path``: the same sample and velocity).
"""

from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from magfg.core.sample import Sample
from magfg.estimators.ekf import BatchedEKF
from magfg.planning.arms import ArmState
from magfg.planning.planner import BlockPlan, prior_hypotheses
from magfg.sim.sensor_model import read_sensors

PRIOR_HYPOTHESES = 8  # pose hypotheses the planner averages over before an estimator has an estimate


@dataclass
class ClosedLoopRun:
    """What a closed-loop run produced: the executed EPM path (P, N, m, 3) m and axes, world; the
    readings (accel, mag (P, N, 3) sensor frame, m/s² and T, saturation flags (P, N)); the estimate
    after each block, rotation (P, K, 3, 3) and position (P, K, 3) m (NaN: none yet); the planner's
    gain (P, K) nats and whether its constraints were met (P, K)."""

    epm_position: np.ndarray
    epm_axis: np.ndarray
    readings: dict
    rotation: np.ndarray
    position: np.ndarray
    gain: np.ndarray
    feasible: np.ndarray


class EkfLoop:
    """The paper's EKF from T0 = I for P sensors; the planner sees its mean and P + Qn (a frozen,
    diverged filter: T0 = I with P0 + Qn, a stand-in)."""

    def __init__(self, rig, n_poses, epm_moment):
        self.ekf = BatchedEKF(rig, n_poses, epm_moment)
        self.p0 = np.linalg.inv(self.ekf.covariance[0] + self.ekf.process_noise)

    def hypotheses(self, rng):
        f = self.ekf
        rotation = np.where(f.diverged[:, None, None], np.eye(3), f.rotation)
        position = np.where(f.diverged[:, None], 0.0, f.position)
        information = np.where(f.diverged[:, None, None], self.p0, np.linalg.inv(f.covariance + f.process_noise))
        return rotation[:, None], position[:, None], information[:, None]

    def update(self, t, readings, epm_position, epm_axis):
        self.ekf.update(readings["accel"], readings["mag"], epm_position, epm_axis,
                        mag_valid=~readings["mag_saturated"], accel_valid=~readings["accel_saturated"])

    def estimate(self):
        return self.ekf.rotation, self.ekf.position


class SmootherLoop:
    """The fixed-lag smoother of one sensor (P = 1); before its first estimate, and after losing track,
    the planner averages over ``PRIOR_HYPOTHESES`` poses spread over the workspace (the first at its centre,
    upright, where an actuation constraint then holds the field). ``first_attempt_ok``:
    whether the initializer's first attempt, on the first block alone, found a pose (None: undecided)."""

    def __init__(self, rig, epm_moment, block, lag=None):
        from magfg.estimators.smoother import FixedLagLocalizer

        self.rig = rig
        self.localizer = FixedLagLocalizer(rig, epm_moment, block=block, lag=lag)
        self.last = None
        self.first_attempt_ok = None

    def hypotheses(self, rng):
        e = self.last
        if e is None or not np.all(np.isfinite(e.covariance)):
            rotation, position, information = prior_hypotheses(self.rig, PRIOR_HYPOTHESES, rng)
            rotation[0], position[0] = np.eye(3), 0.0  # the first: the workspace centre (an actuation target)
            return rotation[None], position[None], information[None]
        information = np.linalg.inv(e.covariance + 1e-12 * np.eye(6))
        return e.rotation[None, None], e.position[None, None], information[None, None]

    def update(self, t, readings, epm_position, epm_axis):
        estimate = None
        for i in range(len(t)):
            estimate = self.localizer.push(Sample(
                t=float(t[i]), accel=readings["accel"][0, i], mag=readings["mag"][0, i],
                epm_position=epm_position[0, i], epm_axis=epm_axis[0, i],
                mag_saturated=bool(readings["mag_saturated"][0, i]),
                accel_saturated=bool(readings["accel_saturated"][0, i])))
        self.last = estimate
        if self.first_attempt_ok is None and self.localizer.last_init is not None:
            self.first_attempt_ok = bool(self.localizer.last_init.ok)

    def estimate(self):
        if self.last is None:
            return np.full((1, 3, 3), np.nan), np.full((1, 3), np.nan)
        return self.last.rotation[None], self.last.position[None]


class FixedPath:
    """A path known in advance (e.g. a random one) in the planner's place: ``plan`` hands out its next
    block whatever the posterior. epm_position, epm_axis (N, m, 3) shared or (P, N, m, 3) per sensor."""

    def __init__(self, planner, epm_position, epm_axis):
        self.block, self.limits, self.epm_moment = planner.block, planner.limits, planner.epm_moment
        self.epm_position, self.epm_axis = np.asarray(epm_position, dtype=float), np.asarray(epm_axis, dtype=float)
        self._next = 0

    def plan(self, state, rotation, position, information, rng, constraint=None):
        s = slice(self._next, self._next + self.block)
        self._next += self.block
        batch = np.shape(rotation)[:-3]
        epm_position = np.broadcast_to(self.epm_position[..., s, :, :], batch + (self.block,) + self.epm_position.shape[-2:])
        epm_axis = np.broadcast_to(self.epm_axis[..., s, :, :], epm_position.shape)
        return BlockPlan(epm_position=epm_position, epm_axis=epm_axis, velocity=None, angular_velocity=None, end=state,
                         gain=np.full(batch, np.nan), feasible=np.ones(batch, dtype=bool))


def _block_truth(truth, s):
    """Truth (P, n, ...) of block slice s from static (P, ...) or per-sample (P, N, ...) arrays."""
    rotation, position = truth
    if rotation.ndim == 3:
        n = s.stop - s.start
        return np.repeat(rotation[:, None], n, axis=1), np.repeat(position[:, None], n, axis=1)
    return rotation[:, s], position[:, s]


def closed_loop(rig, estimator, planner, truth, epm_position, epm_axis, n_blocks, errors, rng, constraint=None,
                acceleration=None, progress=False):
    """Run ``n_blocks`` planned blocks (see the module docstring; ``planner`` a ``BlockPlanner`` or a
    ``FixedPath``); ``errors`` a ``RigCalibration`` (the
    hidden rig errors), ``acceleration`` (P, N, 3) m/s² world of moving sensors (None: at rest),
    ``constraint`` an ``ActuationConstraint`` (field per sensor (P, 3) or shared (3,))."""
    rotation, position = (np.asarray(a, dtype=float) for a in truth)
    n_poses, block = rotation.shape[0], planner.block
    state = ArmState.from_path(planner.limits, np.broadcast_to(epm_position, (n_poses,) + np.shape(epm_position)[-3:]),
                               np.broadcast_to(epm_axis, (n_poses,) + np.shape(epm_axis)[-3:]), 1.0 / rig.rate)
    m, N = planner.limits.n_epms, n_blocks * block
    path_position, path_axis = np.empty((n_poses, N, m, 3)), np.empty((n_poses, N, m, 3))
    readings = {"accel": np.empty((n_poses, N, 3)), "mag": np.empty((n_poses, N, 3)),
                "mag_saturated": np.empty((n_poses, N), dtype=bool), "accel_saturated": np.empty((n_poses, N), dtype=bool)}
    est_rotation, est_position = np.full((n_poses, n_blocks, 3, 3), np.nan), np.full((n_poses, n_blocks, 3), np.nan)
    gain, feasible = np.zeros((n_poses, n_blocks)), np.zeros((n_poses, n_blocks), dtype=bool)
    moment = planner.epm_moment
    for k in tqdm(range(n_blocks), desc="closed loop", unit="block", disable=not progress, leave=False):
        s = slice(k * block, (k + 1) * block)
        plan = planner.plan(state, *estimator.hypotheses(rng), rng, constraint)
        state = plan.end
        block_rotation, block_position = _block_truth((rotation, position), s)
        flat = n_poses * block
        got = read_sensors(rig, block_rotation.reshape(flat, 3, 3), block_position.reshape(flat, 3),
                           plan.epm_position.reshape(flat, m, 3), plan.epm_axis.reshape(flat, m, 3), moment, errors,
                           rng, acceleration=None if acceleration is None else acceleration[:, s].reshape(flat, 3))
        got = {key: value.reshape((n_poses, block) + value.shape[1:]) for key, value in got.items()}
        estimator.update(np.arange(s.start, s.stop) / rig.rate, got, plan.epm_position, plan.epm_axis)
        path_position[:, s], path_axis[:, s] = plan.epm_position, plan.epm_axis
        for key in readings:
            readings[key][:, s] = got[key]
        est_rotation[:, k], est_position[:, k] = estimator.estimate()
        gain[:, k], feasible[:, k] = plan.gain, plan.feasible
    return ClosedLoopRun(path_position, path_axis, readings, est_rotation, est_position, gain, feasible)
