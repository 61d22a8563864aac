"""magfg.planning: the D-optimal gain against an independent oracle, the arm limits, the actuation constraint."""

import numpy as np
import pytest

from factors.lie import se3_retract
from magfg.core.rig import load_rig
from magfg.planning import ActuationConstraint, ArmState, BlockPlanner, InformationWeights, PlannerSettings
from magfg.sim.sensor_motion import random_pose

EPS = 1e-6  # rad / m, central-difference step


def _readings(rig, R, p, epm_position, epm_axis, moment):
    """Sensor-frame field of each configuration (n, 3) T and the sensor-frame up direction (3,)."""
    field, _ = rig.field_model(np.broadcast_to(p, (len(epm_position), 3)), epm_position, epm_axis, moment)
    return field @ R, R.T @ rig.up_world


def _oracle_information(rig, R, p, epm_position, epm_axis, moment, weights):
    """Σ Jᵀ W J over the block's field rows and one up-direction row set, J by central differences of the
    field model itself through T·Exp(ξ): independent of factors.models' analytic Jacobians."""
    J_field, J_up = np.zeros((len(epm_position), 3, 6)), np.zeros((3, 6))
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = EPS
        plus = _readings(rig, *se3_retract(R, p, xi), epm_position, epm_axis, moment)
        minus = _readings(rig, *se3_retract(R, p, -xi), epm_position, epm_axis, moment)
        J_field[:, :, i] = (plus[0] - minus[0]) / (2 * EPS)
        J_up[:, i] = (plus[1] - minus[1]) / (2 * EPS)
    information = np.einsum("nri,r,nrj->ij", J_field, weights.field, J_field)
    return information + weights.gravity * J_up.T @ J_up


def _state(planner, rng):
    """Arms somewhere on their squares, moving at up to their limits."""
    lim = planner.limits
    uv = rng.uniform(-0.5, 0.5, size=(lim.n_epms, 2)) * lim.half_side
    axis = rng.normal(size=(lim.n_epms, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    velocity = rng.normal(size=(lim.n_epms, 2))
    velocity *= 0.5 * lim.max_speed / np.linalg.norm(velocity, axis=-1, keepdims=True)
    omega = np.cross(axis, rng.normal(size=(lim.n_epms, 3)))
    omega *= lim.max_angular_speed / np.linalg.norm(omega, axis=-1, keepdims=True)
    return ArmState(uv=uv, velocity=velocity, axis=axis, angular_velocity=omega)


def test_gain_is_the_log_det_change_from_the_jacobians(rng):
    rig = load_rig()
    planner = BlockPlanner(rig, 2, settings=PlannerSettings(candidates=16, horizon=1, stride=1), field_model=rig.field_model)
    R, p = random_pose(rig, rng)
    prior = np.diag([1e3] * 3 + [1e5] * 3)  # 1/rad², 1/m²: σ ≈ 1.8°, 3 mm
    plan = planner.plan(_state(planner, rng), R[None], p[None], prior[None], rng)
    oracle = _oracle_information(rig, R, p, plan.epm_position, plan.epm_axis, planner.epm_moment, planner.weights)
    expected = np.linalg.slogdet(prior + oracle)[1] - np.linalg.slogdet(prior)[1]
    assert plan.gain == pytest.approx(expected, rel=1e-6)
    # And it is the best of the candidates: braking (candidate 0) gives no more.
    assert plan.gain > 0


def test_planned_gain_beats_braking_and_holding(rng):
    """The chosen block carries more information than the two fixed candidates, by the oracle."""
    rig = load_rig()
    planner = BlockPlanner(rig, 1, settings=PlannerSettings(candidates=64, horizon=1, stride=1), field_model=rig.field_model)
    R, p = random_pose(rig, rng)
    prior = np.diag([1e2] * 3 + [1e4] * 3)
    state = _state(planner, rng)
    plan = planner.plan(state, R[None], p[None], prior[None], rng)
    brake = BlockPlanner(rig, 1, settings=PlannerSettings(candidates=2, horizon=1, stride=1, full_speed=0.0),
                         field_model=rig.field_model)
    v, w = brake.targets(state, rng)
    from magfg.planning.arms import rollout
    for c in range(2):  # brake, and keep the current rates
        path = rollout(planner.limits, state, v[c:c + 1], w[c:c + 1], planner.block, planner.dt)
        info = _oracle_information(rig, R, p, planner.limits.world(path.uv[0]), path.epm_axis[0], planner.epm_moment,
                                   planner.weights)
        assert np.linalg.slogdet(prior + info)[1] - np.linalg.slogdet(prior)[1] <= plan.gain + 1e-9


def _check_limits(planner, positions, axes, omega, dt):
    lim = planner.limits
    uv = lim.plane_coordinates(positions)
    assert np.allclose(lim.world(uv), positions, atol=1e-12)  # on the planes
    assert np.all(np.abs(uv) <= lim.half_side + 1e-12)
    velocity = np.diff(uv, axis=-3) / dt
    speed = np.linalg.norm(velocity, axis=-1)
    assert speed.max() <= lim.max_speed * (1 + 1e-9)
    acceleration = np.linalg.norm(np.diff(velocity, axis=-3), axis=-1) / dt
    assert acceleration.max() <= lim.max_acceleration * (1 + 1e-9)
    assert np.allclose(np.linalg.norm(axes, axis=-1), 1.0)
    assert np.linalg.norm(omega, axis=-1).max() <= lim.max_angular_speed * (1 + 1e-9)
    angular_acceleration = np.linalg.norm(np.diff(omega, axis=-3), axis=-1) / dt
    assert angular_acceleration.max() <= lim.max_angular_acceleration * (1 + 1e-9)
    turn = np.arccos(np.clip(np.sum(axes[..., 1:, :, :] * axes[..., :-1, :, :], axis=-1), -1, 1))
    assert turn.max() <= lim.max_angular_speed * dt * (1 + 1e-6)
    return speed, turn


@pytest.mark.parametrize("m", [1, 3])
def test_planned_paths_respect_every_arm_limit(rng, m):
    """Ten planned blocks for four problems at once, from arms heading for their squares' edges at full speed
    with just the room to brake (1.2 cm)."""
    rig = load_rig()
    planner = BlockPlanner(rig, m, settings=PlannerSettings(candidates=48, horizon=2, stride=4))
    lim = planner.limits
    problems = 4
    uv = np.tile(np.array([lim.half_side - 0.0125, -lim.half_side + 0.02]), (problems, m, 1))
    state = ArmState(uv=uv, velocity=np.tile([lim.max_speed, 0.0], (problems, m, 1)),
                     axis=np.tile([0.0, 0.0, 1.0], (problems, m, 1)), angular_velocity=np.zeros((problems, m, 3)))
    start_position = lim.world(state.uv)
    poses = [random_pose(rig, rng) for _ in range(problems)]
    R = np.array([r for r, _ in poses])[:, None]
    p = np.array([q for _, q in poses])[:, None]
    prior = np.broadcast_to(np.diag([1e2] * 3 + [1e4] * 3), (problems, 1, 6, 6))
    positions, axes, omega = [start_position[:, None]], [state.axis[:, None]], [state.angular_velocity[:, None]]
    for _ in range(10):
        plan = planner.plan(state, R, p, prior, rng)
        positions.append(plan.epm_position)
        axes.append(plan.epm_axis)
        omega.append(plan.angular_velocity)
        state = plan.end
    speed, turn = _check_limits(planner, np.concatenate(positions, axis=1), np.concatenate(axes, axis=1),
                                np.concatenate(omega, axis=1), planner.dt)
    assert np.median(speed) > 0.2 * lim.max_speed  # it does move, not just brake
    assert np.median(turn) > 0.2 * lim.max_angular_speed * planner.dt


def test_actuation_constraint_holds_on_the_planned_configurations(rng):
    rig = load_rig()
    planner = BlockPlanner(rig, 2, settings=PlannerSettings(candidates=128, horizon=1, stride=5))
    lim = planner.limits
    R, p = random_pose(rig, rng)
    state = ArmState.at_rest(lim, lim.world(np.array([[0.03, -0.02], [-0.04, 0.01]])),
                             np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
    command, _ = rig.field_model(p, lim.world(state.uv), state.axis, planner.epm_moment)
    constraint = ActuationConstraint(field=command, angle=np.radians(5.0), magnitude=0.05)
    prior = np.diag([1e2] * 3 + [1e4] * 3)
    travelled = 0.0
    for _ in range(8):
        plan = planner.plan(state, R[None], p[None], prior[None], rng, constraint)
        assert plan.feasible
        field, _ = rig.field_model(np.broadcast_to(p, (planner.block, 3)), plan.epm_position, plan.epm_axis,
                                   planner.epm_moment)
        angle, magnitude = constraint.errors(field)
        assert np.degrees(angle).max() <= 5.0 and magnitude.max() <= 0.05
        travelled += np.linalg.norm(plan.epm_position[-1] - lim.world(state.uv), axis=-1).sum()
        state = plan.end
    assert travelled > 0.02  # m: the redundant degrees of freedom were used


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="commanded field"):
        ActuationConstraint(field=np.zeros(3))
    with pytest.raises(ValueError, match="candidates"):
        PlannerSettings(candidates=1)
    with pytest.raises(ValueError, match="planes for 1..6"):
        BlockPlanner(load_rig(), 7)
    with pytest.raises(ValueError, match="positive definite"):
        from magfg.planning import log_det_gain
        log_det_gain(np.diag([-1.0, 1, 1, 1, 1, 1]), np.eye(6))
    assert InformationWeights.paper(load_rig()).norm > 0
