"""Receding-horizon D-optimal planning of the next block's EPM path.

Every block, ``BlockPlanner.plan`` draws ``candidates`` rollouts of the arms from their current
state over ``horizon`` blocks (a target in-plane velocity and angular velocity per EPM and block,
approached within the acceleration limits; see ``arms.rollout``), drops those that leave the
reachable set (or, with an ``ActuationConstraint``, move the field at the estimated robot position
out of tolerance during the executed block), scores each by the D-optimal gain
log det(Λ0 + Λ) − log det(Λ0) of the pose information its configurations give (``information``),
averaged over the pose hypotheses, and returns the best rollout's first block. The next block is
planned again from the new posterior: a smooth, limit-respecting path through informative
configurations. All candidates (and a leading batch of independent problems, e.g. one per
simulated pose) are evaluated at once in numpy.

Pose hypotheses: the posterior mean (S = 1) with its information, or, before any estimate,
``prior_hypotheses`` spread over the workspace (the expected gain under the prior).
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from factors.dipole import summed_field_world
from magfg.planning.arms import ArmLimits, ArmState, rollout
from magfg.planning.information import InformationWeights, field_information, gravity_information, log_det_gain

PRIOR_POSITION_SIGMA = 0.05  # m: σ of the weak prior that goes with ``prior_hypotheses``
PRIOR_ROTATION_SIGMA = 1.0  # rad


@dataclass(frozen=True)
class PlannerSettings:
    """candidates per plan; horizon in blocks; every ``stride``-th sample scored (each standing for
    ``stride`` samples); ``full_speed`` the share of candidates whose targets are at the speed limits."""

    candidates: int = 1024
    horizon: int = 2
    stride: int = 4
    full_speed: float = 0.75

    def __post_init__(self):
        if self.candidates < 2 or self.horizon < 1 or self.stride < 1 or not 0 <= self.full_speed <= 1:
            raise ValueError(f"planner needs candidates ≥ 2, horizon ≥ 1, stride ≥ 1 and 0 ≤ full_speed ≤ 1, got {self}")


@dataclass(frozen=True)
class BlockPlan:
    """The next block of n samples: epm_position (..., n, m, 3) m and epm_axis (..., n, m, 3), world;
    the in-plane velocity (..., n, m, 2) m/s and angular velocity (..., n, m, 3) rad/s reaching each
    sample; the arms' state after it; ``gain`` (...,) nats, the chosen rollout's D-optimal gain over the
    horizon; ``feasible`` (...,) False where no candidate met every constraint (the least-violating
    one, or braking, was taken)."""

    epm_position: np.ndarray
    epm_axis: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    end: ArmState
    gain: np.ndarray
    feasible: np.ndarray


def prior_hypotheses(rig, count, rng):
    """``count`` poses spread over the workspace (rotation (S, 3, 3), position (S, 3) m) and the weak
    prior information (S, 6, 6) that goes with them."""
    half = rig.workspace_side / 2.0
    position = rng.uniform(-half, half, size=(count, 3))
    rotation = Rotation.random(count, random_state=rng).as_matrix()
    information = np.diag([PRIOR_ROTATION_SIGMA**-2] * 3 + [PRIOR_POSITION_SIGMA**-2] * 3)
    return rotation, position, np.broadcast_to(information, (count, 6, 6)).copy()


def _in_ball(rng, shape, radius, full_share):
    """Vectors (shape) uniform in a ball of ``radius`` (last axis the dimension), a share on its surface."""
    direction = rng.normal(size=shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    dimension = shape[-1]
    length = np.where(rng.random(shape[:-1] + (1,)) < full_share, 1.0, rng.random(shape[:-1] + (1,)) ** (1.0 / dimension))
    return radius * length * direction


class BlockPlanner:
    """Plans blocks of ``block`` samples at the rig's rate for ``n_epms`` arms (see the module docstring).

    ``weights``: the information weights (default: the sensors' own noise); ``field_model``: the field
    model that scores candidates and steers the actuation constraint (default: the point dipole, 2-6 %
    off the exact cylinder out here, which ranks candidates alike at a fifth of the cost). The
    constraint itself is always checked with the rig's model."""

    def __init__(self, rig, n_epms, block=None, settings=None, weights=None, field_model=None):
        self.rig = rig
        self.limits = ArmLimits.from_rig(rig, n_epms)
        self.block = rig.block if block is None else int(block)
        if self.block < 1:
            raise ValueError(f"block must be at least 1 sample, got {self.block}")
        self.dt = 1.0 / rig.rate
        self.settings = settings or PlannerSettings()
        self.weights = weights or InformationWeights.sensor(rig)
        self.field_model = field_model or summed_field_world
        self.check_model = rig.field_model
        self.epm_moment = np.full(n_epms, rig.epm.moment)

    def targets(self, state, rng):
        """Candidate targets (..., C, H, m, 2) m/s and (..., C, H, m, 3) rad/s; candidate 0 brakes to rest,
        candidate 1 keeps the current rates."""
        s, lim = self.settings, self.limits
        batch = state.uv.shape[:-2]
        shape = batch + (s.candidates, s.horizon, lim.n_epms)
        v = _in_ball(rng, shape + (2,), lim.max_speed, s.full_speed)
        w = _in_ball(rng, shape + (3,), lim.max_angular_speed, s.full_speed)
        v[..., 0, :, :, :], w[..., 0, :, :, :] = 0.0, 0.0
        v[..., 1, :, :, :] = state.velocity[..., None, :, :]
        w[..., 1, :, :, :] = state.angular_velocity[..., None, :, :]
        return v, w

    def information(self, rotation, position, uv, epm_axis):
        """Λ (..., S, C, 6, 6) at hypotheses rotation (..., S, 3, 3), position (..., S, 3) of rollouts'
        configurations (uv (..., C, N, m, 2), axes (..., C, N, m, 3)), every ``stride``-th scored, and one
        up-direction row set per block."""
        stride = self.settings.stride
        scored = slice(stride - 1, None, stride)
        picked = (self.limits.world(uv[..., None, :, scored, :, :]), epm_axis[..., None, :, scored, :, :])
        blocks = uv.shape[-3] // self.block
        R, p = rotation[..., :, None, :, :], position[..., :, None, :]
        field = field_information(R, p, *picked, self.epm_moment, self.weights, self.field_model)
        return stride * field + gravity_information(R, self.rig.up_world, self.weights, blocks)

    def plan(self, state, rotation, position, prior_information, rng, constraint=None):
        """The next block for arms in ``state`` (leading batch ...) given pose hypotheses rotation
        (..., S, 3, 3), position (..., S, 3) m (world) and their information (..., S, 6, 6); with an
        ``ActuationConstraint`` the field at ``position[..., 0, :]`` is held near the command."""
        v, w = self.targets(state, rng)
        steer = None
        robot = np.asarray(position, dtype=float)[..., 0, :]
        if constraint is not None:
            steer = constraint.steer(self.limits, robot[..., None, :], self.epm_moment, self.field_model)
        paths = rollout(self.limits, state, v, w, self.block, self.dt, steer)
        feasible = paths.feasible
        violation = None
        if constraint is not None:
            first = slice(0, self.block)
            field = constraint.field_at(robot[..., None, None, :], self.limits.world(paths.uv[..., first, :, :]),
                                        paths.epm_axis[..., first, :, :], self.epm_moment, self.check_model)
            violation = constraint.violation(field, extra=2).max(axis=-1)  # (..., C)
            feasible = feasible & (violation <= 1.0)
        information = self.information(rotation, position, paths.uv, paths.epm_axis)
        gain = log_det_gain(np.asarray(prior_information)[..., :, None, :, :], information).mean(axis=-2)  # (..., C)
        score = np.where(feasible, gain, -np.inf)
        best = np.argmax(score, axis=-1)
        any_feasible = feasible.any(axis=-1)
        if not np.all(any_feasible):
            fallback = np.argmin(violation, axis=-1) if violation is not None else np.zeros_like(best)
            best = np.where(any_feasible, best, fallback)
        return self._chosen(paths, best, gain, any_feasible)

    def _chosen(self, paths, best, gain, feasible):
        n = self.block

        def pick(a):
            return np.take_along_axis(a, best[..., None, None, None, None], axis=-4)[..., 0, :n, :, :]

        position, axis = self.limits.world(pick(paths.uv)), pick(paths.epm_axis)
        velocity, omega = pick(paths.velocity), pick(paths.angular_velocity)
        end = ArmState(uv=self.limits.plane_coordinates(position[..., -1, :, :]), velocity=velocity[..., -1, :, :],
                       axis=axis[..., -1, :, :], angular_velocity=omega[..., -1, :, :])
        return BlockPlan(epm_position=position, epm_axis=axis, velocity=velocity, angular_velocity=omega, end=end,
                         gain=np.take_along_axis(gain, best[..., None], axis=-1)[..., 0], feasible=feasible)
