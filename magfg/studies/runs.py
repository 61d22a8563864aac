"""Estimators over a ``Scenario``: the batched paper EKF, and the fixed-lag smoother if present.

``run_ekf`` advances one ``magfg.estimators.ekf.BatchedEKF`` for all P sensors of a scenario, block
by block (no loop over poses). Filters the EKF marks diverged are frozen by the EKF
itself; the run drops them from the batch (they would only be recomputed unchanged) and
keeps scoring their frozen estimates, so the result is the same with or without it.
``run_smoother`` pushes one sensor's samples through ``magfg.estimators.smoother.FixedLagLocalizer``.
Both return ``Traces``: per-step errors against the truth at the step's last sample.
"""

import importlib
import math
from dataclasses import dataclass

import numpy as np

from magfg.estimators.ekf import BatchedEKF
from magfg.core.metrics import (
    CONVERGED_AXIS_ERROR,
    CONVERGED_STEPS,
    CONVERGED_TRACE_ERROR,
    convergence_step,
    position_error,
    trace_error,
)

SMOOTHER_PATIENCE = 12.0  # s without an estimate after which a smoother run is given up (longest spike + 4 s search)


@dataclass
class Traces:
    """Errors of P estimators over K steps, and the paper's convergence steps.

    position_error (P, K) m and trace_error (P, K) (tr(I − R̂ᵀR)) as float32; position_ok /
    rotation_ok (P, K): every axis within 5 mm / e_R < 0.1 at that step; diverged (P,):
    the EKF gave the filter up (its estimate is frozen from then on).
    """

    position_error: np.ndarray
    trace_error: np.ndarray
    position_ok: np.ndarray
    rotation_ok: np.ndarray
    diverged: np.ndarray

    @property
    def n_steps(self):
        return self.position_error.shape[-1]

    def convergence(self):
        """Steps k to convergence (−1: never) by the paper's criterion: both, position, orientation."""
        return {
            "both": convergence_step(self.position_ok & self.rotation_ok),
            "position": convergence_step(self.position_ok),
            "orientation": convergence_step(self.rotation_ok),
        }

    def outcome(self):
        """Per-sensor results, arrays (P,): convergence steps (−1: never), final errors (m, e_R),
        ``settled`` (in tolerance over the last 150 steps: converged at the finish), ``diverged``."""
        steps = self.convergence()
        ok = self.position_ok & self.rotation_ok
        return {
            "converged_step": steps["both"], "position_step": steps["position"], "orientation_step": steps["orientation"],
            "final_position_error": self.position_error[:, -1], "final_trace_error": self.trace_error[:, -1],
            "settled": ok[:, -CONVERGED_STEPS:].all(axis=1) & (self.n_steps >= CONVERGED_STEPS),
            "diverged": self.diverged,
        }

    @staticmethod
    def concatenate(traces):
        return Traces(*(np.concatenate([getattr(t, name) for t in traces]) for name in Traces.__dataclass_fields__))


class _Recorder:
    """Fills ``Traces`` step by step from estimates of all P sensors."""

    def __init__(self, n_poses, n_steps):
        self.position_error = np.zeros((n_poses, n_steps), dtype=np.float32)
        self.trace_error = np.zeros((n_poses, n_steps), dtype=np.float32)
        self.position_ok = np.zeros((n_poses, n_steps), dtype=bool)
        self.rotation_ok = np.zeros((n_poses, n_steps), dtype=bool)

    def record(self, k, true_rotation, true_position, rotation, position):
        self.position_error[:, k] = position_error(true_position, position)
        e_R = trace_error(true_rotation, rotation)
        self.trace_error[:, k] = e_R
        self.position_ok[:, k] = np.all(np.abs(true_position - position) < CONVERGED_AXIS_ERROR, axis=-1)
        self.rotation_ok[:, k] = e_R < CONVERGED_TRACE_ERROR

    def missing(self, k):
        """No estimate at step k: errors NaN, out of tolerance."""
        self.position_error[:, k] = np.nan
        self.trace_error[:, k] = np.nan

    def traces(self, diverged):
        return Traces(self.position_error, self.trace_error, self.position_ok, self.rotation_ok, diverged)


def _keep(rig, ekf, keep):
    """A BatchedEKF holding only the filters ``keep`` (bool) of ``ekf``, state unchanged."""
    kept = BatchedEKF(rig, int(keep.sum()), ekf.epm_moment, ekf.rotation[keep], ekf.position[keep])
    kept.covariance = ekf.covariance[keep]
    return kept


def run_ekf(rig, scenario, drop_diverged=True, keep_estimates=False):
    """The paper's EKF from T0 = I on every sensor of ``scenario``; returns ``Traces``.

    With ``keep_estimates`` also returns the estimates after each block, rotation
    (P, K, 3, 3) and position (P, K, 3) m, world frame.
    """
    n_poses, n_blocks = scenario.n_poses, scenario.n_blocks
    rng = np.random.default_rng(scenario.noise_seed)
    ekf = BatchedEKF(rig, n_poses, scenario.epm_moment)
    rows = np.arange(n_poses)  # the sensors ``ekf`` holds, in its order
    rotation, position = ekf.rotation.copy(), ekf.position.copy()  # estimates of all P sensors
    diverged = np.zeros(n_poses, dtype=bool)
    recorder = _Recorder(n_poses, n_blocks)
    if keep_estimates:
        kept_rotation = np.zeros((n_poses, n_blocks, 3, 3))
        kept_position = np.zeros((n_poses, n_blocks, 3))
    for k in range(n_blocks):
        s = scenario.block_slice(k)
        if len(rows):
            readings = scenario.block_readings(rig, k, rng, rows=None if len(rows) == n_poses else rows)
            ekf.update(readings["accel"], readings["mag"], scenario.epm_position[s], scenario.epm_axis[s],
                       mag_valid=~readings["mag_saturated"], accel_valid=~readings["accel_saturated"])
            rotation[rows], position[rows] = ekf.rotation, ekf.position
            diverged[rows] = ekf.diverged
        recorder.record(k, *scenario.truth(s.stop - 1), rotation, position)
        if keep_estimates:
            kept_rotation[:, k], kept_position[:, k] = rotation, position
        if drop_diverged and ekf.diverged.any():
            rows = rows[~ekf.diverged]
            ekf = _keep(rig, ekf, ~ekf.diverged)
    traces = recorder.traces(diverged)
    return (traces, kept_rotation, kept_position) if keep_estimates else traces


def smoother_class():
    """``magfg.estimators.smoother.FixedLagLocalizer`` if that module imports, else None."""
    try:
        return importlib.import_module("magfg.estimators.smoother").FixedLagLocalizer
    except ImportError:
        return None


def run_smoother(rig, scenario, pose, lag=None, n_blocks=None, patience=SMOOTHER_PATIENCE):
    """The fixed-lag smoother on sensor ``pose`` of ``scenario`` for its first ``n_blocks`` blocks.

    ``lag`` in s (None: the smoother's default). Returns ``Traces`` of one row, one step
    per block, scored against the truth at the block's last sample; a block after which
    the smoother gives no estimate (still searching, or lost) scores NaN and out of
    tolerance. After ``patience`` s of data in a row without an estimate the run stops
    and the remaining blocks score the same way: a search that has failed that long
    (e.g. a rotating sensor the static initializer cannot fit) costs the initializer's
    full search on every block and does not end.
    """
    localizer = smoother_class()(rig, scenario.epm_moment, block=scenario.block, lag=lag)
    n_blocks = scenario.n_blocks if n_blocks is None else min(n_blocks, scenario.n_blocks)
    hopeless = math.ceil(patience * scenario.rate / scenario.block)  # blocks in a row without an estimate
    recorder = _Recorder(1, n_blocks)
    samples = scenario.samples(rig, pose)
    without = 0
    for k in range(n_blocks):
        if without >= hopeless:
            recorder.missing(k)
            continue
        for _ in range(scenario.block):
            estimate = localizer.push(next(samples))
        true_rotation, true_position = scenario.truth(scenario.block_slice(k).stop - 1)
        if estimate is None:
            recorder.missing(k)
            without += 1
        else:
            recorder.record(k, true_rotation[pose:pose + 1], true_position[pose:pose + 1],
                            estimate.rotation[None], estimate.position[None])
            without = 0
    return recorder.traces(np.zeros(1, dtype=bool))


def finite_median(values):
    """Median of the finite values (e.g. skipping steps without an estimate), None if there are none."""
    values = np.asarray(values)[np.isfinite(values)]
    return float(np.median(values)) if len(values) else None


def summarize(outcome, block):
    """Headline numbers of one ``Traces.outcome()`` for blocks of ``block`` samples.

    configurations = n·k, the paper's speed; its mean and median run over converged
    sensors only (None if none converged); final errors are medians over all sensors.
    """
    converged = outcome["converged_step"] > 0
    configurations = block * outcome["converged_step"][converged]
    return {
        "poses": int(len(converged)),
        "converged_fraction": float(converged.mean()),
        "settled_fraction": float(outcome["settled"].mean()),
        "diverged_fraction": float(outcome["diverged"].mean()),
        "mean_configurations": float(configurations.mean()) if converged.any() else None,
        "median_configurations": float(np.median(configurations)) if converged.any() else None,
        "median_final_position_error": finite_median(outcome["final_position_error"]),
        "median_final_trace_error": finite_median(outcome["final_trace_error"]),
    }
