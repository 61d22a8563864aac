"""Levenberg–Marquardt driven from Python, with every block's factors linearized in numpy at once.

GTSAM 4.3's own optimizers (and ``Marginals`` built from a nonlinear graph) hand each
Python ``CustomFactor`` callback a copy of the whole ``Values``, so one iteration over a
recording of N blocks costs O(N²) (1,500 blocks: seconds instead of a fraction of one).
Linearizing from Python avoids that: ``levenberg_marquardt`` asks its problem for the
linearized graph — linearize, damp, solve with GTSAM's sparse elimination, retract — and
stays O(N). ``StackedBlocks`` is the batch's problem: the field and gravity factors of all
blocks (those of ``magfg.estimators.graph_factors.block_factors``, stacked, without the norm
rows) evaluated in one vectorized call over every block and configuration, handed to GTSAM
as whitened ``JacobianFactor``s, plus any GTSAM-native factors (the motion chain).
"""

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.models import field_in_sensor, gravity_direction


@dataclass
class SolveResult:
    values: gtsam.Values
    linearized: gtsam.GaussianFactorGraph  # at the solution, for marginal covariances
    error: float  # 0.5 Σ whitened residual² at the solution
    iterations: int


_I6, _ZERO6, _UNIT6 = np.eye(6), np.zeros(6), gtsam.noiseModel.Unit.Create(6)
_FAR = 10.0  # m: where padding configurations put their (zero-weight) EPMs, far from any sensor


def levenberg_marquardt(graph, values, max_iterations=100, relative_tolerance=1e-6, initial_lambda=1e-5):
    """Minimize ``graph`` from ``values`` (every variable a Pose3) with LM damping λ·I.

    ``graph`` is anything with ``linearize(values)`` returning a ``GaussianFactorGraph`` whose
    error at zero is the cost (a ``NonlinearFactorGraph``, or ``StackedBlocks``). Each
    candidate step is linearized once; its error is read from that linearization, so an
    accepted step costs one pass over the factors. (For robust noise models this is the
    reweighted error, which is what the step acceptance needs.)
    """
    keys = list(values.keys())
    zero = gtsam.VectorValues()
    for key in keys:
        zero.insert(key, _ZERO6)
    linearized = graph.linearize(values)
    error = linearized.error(zero)  # 0.5 Σ whitened residual² at the point itself
    lam = initial_lambda
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        while True:
            damped = linearized.clone()
            for key in keys:
                damped.add(key, np.sqrt(lam) * _I6, _ZERO6, _UNIT6)
            candidate = values.retract(damped.optimize())
            candidate_linearized = graph.linearize(candidate)
            candidate_error = candidate_linearized.error(zero)
            if candidate_error <= error:
                break
            lam *= 10.0
            if lam > 1e10:
                return SolveResult(values, linearized, error, iterations)
        decrease = error - candidate_error
        values, error, linearized = candidate, candidate_error, candidate_linearized
        lam = max(lam / 10.0, 1e-12)
        if decrease <= relative_tolerance * max(error, 1e-300):
            break
    return SolveResult(values, linearized, error, iterations)


def pose_arrays(values, keys):
    """Rotations (K, 3, 3) and positions (K, 3) of the Pose3s ``keys`` in ``values``."""
    matrices = np.array([values.atPose3(key).matrix() for key in keys])
    return matrices[:, :3, :3], matrices[:, :3, 3]


class StackedBlocks:
    """The field and gravity factors of many blocks, one Pose3 key each, linearized at once.

    blocks: ``magfg.estimators.blocks.Block``s; keys: their pose keys (blocks may share one:
    the static solve); noise: ``GraphNoise``; field_model: the EPMs' world-frame field model
    (``Rig.field_model``); extra: a ``NonlinearFactorGraph`` of
    GTSAM-native factors on the same keys (linearized by GTSAM, no Python callbacks).
    Blocks with fewer configurations than the largest are padded with zero-weight rows.
    ``active`` (B,) says which blocks' factors enter ``linearize`` (all, unless a caller
    leaves some out); ``whitened`` and ``normal_equations`` evaluate every block.
    """

    def __init__(self, blocks, keys, epm_moment, noise, up_world, *, field_model, extra=None):
        count, n, m = len(blocks), max(b.n_configurations for b in blocks), len(epm_moment)
        self.keys = list(keys)
        self.unique_keys = list(dict.fromkeys(self.keys))
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        self.up_world = np.asarray(up_world, dtype=float)
        self.extra = extra
        self.field_model = field_model
        self.mag = np.zeros((count, n, 3))
        self.epm_position = np.zeros((count, n, m, 3))
        self.epm_position[..., 0] = _FAR
        self.epm_axis = np.zeros((count, n, m, 3))
        self.epm_axis[..., 2] = 1.0
        self.field_weight = np.zeros((count, n, 3))  # 1/σ per row, 0 for padding
        self.up_sensor = np.zeros((count, 3))
        self.gravity_weight = np.zeros(count)  # 1/σ per axis, 0 without accelerometer readings
        for i, b in enumerate(blocks):
            k = b.n_configurations
            if k:
                self.mag[i, :k], self.epm_position[i, :k], self.epm_axis[i, :k] = b.mag, b.epm_position, b.epm_axis
                self.field_weight[i, :k] = 1.0 / noise.field_sigmas(b.mag)
            if b.accel_count:
                self.up_sensor[i] = b.up_sensor
                self.gravity_weight[i] = np.sqrt(b.accel_count) / noise.gravity
        self.rows = np.count_nonzero(self.field_weight, axis=(1, 2)) + 3 * (self.gravity_weight > 0)
        self.active = np.ones(count, dtype=bool)

    def whitened(self, rotation, position, blocks=slice(None)):
        """Whitened residuals (B, r) and Jacobians (B, r, 6) of the blocks ``blocks`` (a slice or
        indices) at their poses (B, 3, 3), (B, 3)."""
        weight = self.field_weight[blocks]
        field, J_field = field_in_sensor(rotation[:, None], position[:, None], self.epm_position[blocks],
                                         self.epm_axis[blocks], self.epm_moment, self.field_model)
        count = len(rotation)
        residual = ((field - self.mag[blocks]) * weight).reshape(count, -1)
        jacobian = (J_field * weight[..., None]).reshape(count, -1, 6)
        up, J_up = gravity_direction(rotation, self.up_world)
        w = self.gravity_weight[blocks][:, None]
        return (np.concatenate([residual, (up - self.up_sensor[blocks]) * w], axis=1),
                np.concatenate([jacobian, J_up * w[..., None]], axis=1))

    def normal_equations(self, rotation, position, blocks=slice(None)):
        """Per block: χ² (B,), information JᵀJ (B, 6, 6) and gradient Jᵀr (B, 6) of its own factors."""
        residual, jacobian = self.whitened(rotation, position, blocks)
        transposed = jacobian.transpose(0, 2, 1)
        return (np.einsum("bk,bk->b", residual, residual), transposed @ jacobian,
                (transposed @ residual[..., None])[..., 0])

    def block_poses(self, values):
        """Rotations and positions of each block's key in ``values``."""
        rotation, position = pose_arrays(values, self.unique_keys)
        index = {key: i for i, key in enumerate(self.unique_keys)}
        rows = [index[key] for key in self.keys]
        return rotation[rows], position[rows]

    def linearize(self, values):
        """The ``GaussianFactorGraph`` of all factors at ``values``: error at zero = ½ χ²."""
        residual, jacobian = self.whitened(*self.block_poses(values))
        linear = self.extra.linearize(values) if self.extra is not None else gtsam.GaussianFactorGraph()
        unit = gtsam.noiseModel.Unit.Create(residual.shape[1])
        for key, r, J, active in zip(self.keys, residual, jacobian, self.active):
            if active:
                linear.add(gtsam.JacobianFactor(key, J, -r, unit))
        return linear
