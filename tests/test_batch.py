"""The batch solve: its numpy linearization, its motion density, its accuracy against truth and its quality marks."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.lie import so3_exp
from magfg.core.estimate import NO_DATA, OK, POOR_FIT, UNOBSERVABLE
from magfg.core.evaluation import evaluate, truth_at
from magfg.estimators.batch import batch_refine, determined, motion_density
from magfg.estimators.blocks import blocks_of
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.noise import graph_noise
from magfg.estimators.quality import QualityGate, worst_sigmas
from magfg.estimators.solve import StackedBlocks
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.sensor_model import draw_errors, read_sensors
from magfg.sim.simulator import SimulationSpec, simulate


def max_axis_error(recording, estimates):
    _, p = truth_at(recording, np.array([e.t for e in estimates]))
    return np.abs(np.array([e.position for e in estimates]) - p).max(axis=1)


def test_stacked_blocks_linearize_as_the_gtsam_block_factors(rig):
    """Same cost, information and gradient as the CustomFactors, with saturated samples and a
    block without accelerometer readings (padding rows must not count)."""
    recording = simulate(SimulationSpec(seconds=1.2, seed=4))
    mag_saturated = recording.mag_saturated.copy()
    mag_saturated[3:9] = True
    accel_saturated = recording.accel_saturated.copy()
    accel_saturated[40:60] = True
    recording = replace(recording, mag_saturated=mag_saturated, accel_saturated=accel_saturated)
    blocks = blocks_of(recording, 20)
    assert [b.n_configurations for b in blocks] == [14, 20, 20] and blocks[2].accel_count == 0
    noise = graph_noise(rig)
    keys = [gtsam.symbol("x", i) for i in range(3)]
    stack = StackedBlocks(blocks, keys, recording.epm_moment, noise, rig.up_world, field_model=rig.field_model)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    R0, p0 = truth_at(recording, np.array([b.t for b in blocks]))
    for i, (key, b) in enumerate(zip(keys, blocks)):
        for factor in block_factors(key, b, recording.epm_moment, noise, rig.up_world, field_model=rig.field_model):
            graph.add(factor)
        values.insert(key, gtsam.Pose3(gtsam.Rot3(R0[i] @ so3_exp([0.02, -0.01, 0.03 * i])), p0[i] + [2e-3, -1e-3, 1e-3]))
    ours, theirs = stack.linearize(values), graph.linearize(values)
    zero = gtsam.VectorValues()
    for key in keys:
        zero.insert(key, np.zeros(6))
    np.testing.assert_allclose(ours.error(zero), graph.error(values), rtol=1e-9)
    H_ours, g_ours = ours.hessian()
    H_theirs, g_theirs = theirs.hessian()
    np.testing.assert_allclose(H_ours, H_theirs, rtol=1e-9, atol=1e-9 * np.abs(H_theirs).max())
    np.testing.assert_allclose(g_ours, g_theirs, rtol=1e-9, atol=1e-9 * np.abs(g_theirs).max())
    assert list(stack.rows) == [14 * 3 + 3, 63, 60]


def random_walk_poses(rng, count, dt, walk, scatter):
    """Positions: a random walk (walk m/√s) seen with white scatter (m); rotations static with no scatter."""
    truth = np.cumsum(rng.normal(scale=walk * np.sqrt(dt), size=(count, 3)), axis=0)
    rotation = np.repeat(np.eye(3)[None], count, axis=0)
    return rotation, truth + rng.normal(scale=scatter, size=(count, 3))


@pytest.mark.parametrize("walk", [0.0, 2e-4])
def test_motion_density_recovers_the_walk_in_the_ratio_of_claimed_to_actual_scatter(rng, walk):
    """Estimates scattered 10× more than their information claims: the chain's density is the
    true walk × claimed / actual σ; with no walk, the floor σ/√duration (scaled alike)."""
    count, dt, scatter, claimed = 3000, 0.4, 1e-3, 1e-4
    rotation, position = random_walk_poses(rng, count, dt, walk, scatter)
    information = np.repeat(np.diag([1e8] * 3 + [claimed**-2] * 3)[None], count, axis=0)
    density = motion_density(rotation, position, information, dt * np.arange(count))
    duration = dt * (count - 1)
    expected = walk * claimed / scatter if walk else claimed / np.sqrt(duration)
    assert density.position == pytest.approx(expected, rel=0.3)


@pytest.mark.parametrize("motion", ["static", "drift"])
@pytest.mark.parametrize("errors", ["none", "realistic"])
def test_chain_stays_in_tolerance_with_every_estimate_ok(rig, motion, errors):
    recording = simulate(SimulationSpec(seconds=60, seed=11, errors=errors, motion=MotionSpec(motion)))
    result = batch_refine(recording, rig)
    errors_mm = max_axis_error(recording, result.estimates) * 1e3
    assert len(result.estimates) == recording.n_samples // rig.block
    # Noise only and static, the chain is as good as one pose; otherwise within the paper's 5 mm.
    assert errors_mm.max() < (0.05 if (errors, motion) == ("none", "static") else 3.0)
    assert evaluate(recording, result.estimates).angle_error_deg.max() < 3.0
    assert all(e.quality == OK for e in result.estimates), {e.reason for e in result.estimates}
    assert result.iterations <= 6


def test_static_solve_of_a_realistic_recording_is_ok_and_within_a_millimetre(rig):
    recording = simulate(SimulationSpec(seconds=60, seed=12, errors="realistic"))
    result = batch_refine(recording, rig, static=True)
    assert max_axis_error(recording, result.estimates[-1:])[0] < 1e-3
    assert {e.quality for e in result.estimates} == {OK}


def test_static_solve_of_a_rotating_sensor_is_a_poor_fit(rig):
    """Claiming 'static' for a sensor that turned 60° is refuted by the whole solve's χ²."""
    recording = simulate(SimulationSpec(seconds=30, seed=13, motion=MotionSpec("drift")))
    result = batch_refine(recording, rig, static=True)
    assert {e.quality for e in result.estimates} == {POOR_FIT}
    assert result.estimates[0].reason.startswith("poor fit")


def with_frozen_epms(recording, start, stop):
    """The EPMs reported at their configuration at sample ``start`` until sample ``stop``."""
    position, axis = recording.epm_position.copy(), recording.epm_axis.copy()
    position[start:stop], axis[start:stop] = position[start], axis[start]
    return replace(recording, epm_position=position, epm_axis=axis)


def test_blocks_with_wrong_epm_poses_are_left_out_and_do_not_pull_their_neighbours(rig):
    """The arms report a frozen pose for 12 s while the EPMs keep moving: those blocks are
    poor fits, left out of the chain; every ok pose stays within 2 mm (the drifting sensor
    turns 2°/s inside each block, which alone costs about 1.2 mm, see bench_batch; the
    block where the arms resume loses half its samples to the EPM-jump screen)."""
    recording = with_frozen_epms(simulate(SimulationSpec(seconds=50, seed=14, motion=MotionSpec("drift"))), 1000, 1600)
    result = batch_refine(recording, rig)
    quality = np.array([e.quality for e in result.estimates])
    t = np.array([e.t for e in result.estimates])
    wrong = (t > 20.5) & (t < 32.0)
    assert np.all(quality[wrong] == POOR_FIT)
    assert all("left out of the chain" in e.reason for e, w in zip(result.estimates, wrong) if w)
    assert np.mean(quality[~wrong] == OK) > 0.9
    assert max_axis_error(recording, [e for e in result.estimates if e.ok]).max() < 2e-3


def resimulated(rig, recording, epm_position, epm_axis, seed=0):
    """``recording`` with these EPM states and noise-only readings simulated for them at its true poses."""
    rng = np.random.default_rng(seed)
    rotation = Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()
    errors = draw_errors(rig.error_budget("none"), len(recording.epm_moment), rng)
    readings = read_sensors(rig, rotation, recording.truth_position, epm_position, epm_axis, recording.epm_moment,
                            errors, rng)
    return replace(recording, epm_position=epm_position, epm_axis=epm_axis, **readings)


def test_poses_only_the_motion_model_carries_are_unobservable(rig):
    """A sensor turning 2°/s while the EPMs stand still and no accelerometer reading is usable
    for 12 s: rotation about the field is carried by the motion model alone, which the data
    show to be loose, so those poses are unobservable; the poses with data are ok."""
    recording = simulate(SimulationSpec(seconds=50, seed=14, motion=MotionSpec("drift")))
    frozen = with_frozen_epms(recording, 1000, 1600)
    recording = resimulated(rig, recording, frozen.epm_position, frozen.epm_axis)
    flags = recording.accel_saturated.copy()
    flags[1000:1600] = True
    recording = replace(recording, accel_saturated=flags)
    result = batch_refine(recording, rig)
    quality = np.array([e.quality for e in result.estimates])
    t = np.array([e.t for e in result.estimates])
    assert np.all(quality[(t > 23.0) & (t < 29.0)] == UNOBSERVABLE)
    assert np.all(quality[(t < 19.0) | (t > 33.0)] == OK)
    assert max_axis_error(recording, [e for e in result.estimates if e.ok]).max() < 1e-3


def test_blocks_without_any_usable_sample_are_no_data(rig):
    recording = simulate(SimulationSpec(seconds=20, seed=15))
    flags = recording.mag_saturated.copy()
    flags[400:600] = True
    recording = replace(recording, mag_saturated=flags, accel_saturated=flags.copy())
    result = batch_refine(recording, rig)
    quality = np.array([e.quality for e in result.estimates])
    assert np.all(quality[20:30] == NO_DATA)
    assert np.all(np.delete(quality, range(20, 30)) == OK)
    assert result.account.dropped_total == 200


def test_block_size_must_be_positive(rig):
    recording = simulate(SimulationSpec(seconds=2, seed=16))
    with pytest.raises(ValueError, match="block must be at least 1"):
        batch_refine(recording, rig, block=0)


def test_determined_agrees_with_the_quality_gate(rng):
    """The batched observability test against ``worst_sigmas`` one pose at a time, around the limits."""
    gate = QualityGate()
    scale = np.repeat([gate.max_rotation_sigma, gate.max_position_sigma], 3)
    information = []
    for spread in rng.uniform(0.3, 3.0, size=200):
        basis = np.linalg.qr(rng.normal(size=(6, 6)))[0]
        scaled = basis @ np.diag(spread * rng.uniform(0.5, 2.0, size=6)) @ basis.T
        information.append(scaled / scale[:, None] / scale[None, :])
    information.append(np.zeros((6, 6)))
    information.append(np.full((6, 6), np.nan))
    expected = [rot <= gate.max_rotation_sigma and pos <= gate.max_position_sigma
                for rot, pos in (worst_sigmas(H, gate) for H in information)]
    got = determined(np.array(information), gate)
    assert 20 < sum(expected) < 180
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("seed", [0, 1])
def test_without_static_a_still_sensor_is_solved_as_well_as_with_it(rig, seed):
    """The IMU's rest test joins the chain's blocks as tightly as the smoother does, so ``--static``
    is a hint: exact cylinder, realistic rig errors, 30 s; median error within 1.3 × the one-pose solve's."""
    recording = simulate(SimulationSpec(n_epms=2, seconds=30, seed=300 + seed, rig_seed=seed, errors="realistic",
                                        field_model="cylinder"))
    median = {}
    for static in (True, False):
        estimates = [e for e in batch_refine(recording, rig, static=static).estimates if e.ok]
        assert len(estimates) > 70
        median[static] = np.median([np.linalg.norm(e.position - recording.truth_position[-1]) for e in estimates])
    assert median[False] < 1.3 * median[True]
