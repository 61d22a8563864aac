"""The global initializer, the fixed-lag smoother and the batch solve against ground truth."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.lie import so3_exp
from magfg.estimators.batch import batch_refine
from magfg.estimators.blocks import blocks_of
from magfg.core.evaluation import evaluate
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.quality import MAX_REDUCED_CHI2
from magfg.core.metrics import angle_error_deg, position_error
from magfg.sim.simulator import SimulationSpec, simulate
from magfg.estimators.smoother import FixedLagLocalizer
from magfg.estimators.solve import levenberg_marquardt


def truth(recording, i=0):
    R = Rotation.from_quat(recording.truth_orientation[i], scalar_first=True).as_matrix()
    return R, recording.truth_position[i]


def run_smoother(rig, recording, **kwargs):
    smoother = FixedLagLocalizer(rig, recording.epm_moment, **kwargs)
    estimates = [e for s in recording.samples() if (e := smoother.push(s)) is not None]
    return smoother, estimates


UPSIDE_DOWN = so3_exp(np.array([np.pi, 0.0, 0.0]))
CORNERS = [np.array([0.095, -0.095, 0.095]), np.array([-0.095, 0.095, -0.095])]


@pytest.mark.parametrize("case", range(8))
def test_initializer_finds_poses_anywhere_at_any_orientation(rig, case):
    rotation = UPSIDE_DOWN if case < 2 else None  # two upside-down cases, at opposite corners
    position = CORNERS[case] if case < 2 else None
    recording = simulate(SimulationSpec(seconds=0.8, seed=100 + case, rotation=rotation, position=position))
    result = GlobalInitializer(rig, recording.epm_moment).solve(blocks_of(recording, 20))
    R, p = truth(recording)
    assert result.ok, result.reason
    assert position_error(p, result.position) < 1e-3
    assert angle_error_deg(R, result.rotation) < 0.5


def repeated_configuration(recording):
    """The same recording with the EPMs frozen at their first configuration."""
    frozen = replace(recording,
                     epm_position=np.repeat(recording.epm_position[:1], recording.n_samples, axis=0),
                     epm_axis=np.repeat(recording.epm_axis[:1], recording.n_samples, axis=0))
    return frozen


def test_unobservable_window_is_reported_not_crashed(rig):
    recording = repeated_configuration(simulate(SimulationSpec(seconds=4, seed=3)))
    result = GlobalInitializer(rig, recording.epm_moment).solve(blocks_of(recording, 20))
    assert not result.ok and result.reason.startswith("unobservable")
    smoother, estimates = run_smoother(rig, recording)
    assert estimates == [] and smoother.status == "searching"
    assert smoother.last_init.reason.startswith("unobservable")
    with pytest.raises(ValueError, match="unobservable"):
        batch_refine(recording, rig)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smoother_fixes_within_a_second_and_tracks(rig, seed):
    recording = simulate(SimulationSpec(seconds=10, seed=seed))
    smoother, estimates = run_smoother(rig, recording)
    evaluation = evaluate(recording, estimates)
    assert estimates[0].t < 1.0
    assert evaluation.position_error.max() < 2e-3
    assert evaluation.position_error[-1] < 5e-4
    assert evaluation.angle_error_deg[-1] < 0.2
    P = estimates[-1].covariance
    np.testing.assert_allclose(P, P.T, atol=1e-15)
    assert np.linalg.eigvalsh(P).min() > 0


def test_smoother_survives_keys_leaving_a_short_window_with_one_sample_blocks(rig):
    recording = simulate(SimulationSpec(seconds=6, seed=5))
    smoother, estimates = run_smoother(rig, recording, block=1, lag=0.3)
    # A 20 ms block gives the real-time search a 20 ms budget: the first fix takes ~2 s of data.
    assert len(estimates) > 0.6 * recording.n_samples
    assert evaluate(recording, estimates).position_error[-1] < 1e-3


def test_smoother_estimate_covers_the_truth(rig):
    """Errors normalized by the reported marginal covariance are O(1), not ≫ 1."""
    recording = simulate(SimulationSpec(seconds=6, seed=8))
    _, estimates = run_smoother(rig, recording)
    R, p = truth(recording)
    last = estimates[-1]
    error = np.concatenate([Rotation.from_matrix(last.rotation.T @ R).as_rotvec(), last.rotation.T @ (p - last.position)])
    mahalanobis2 = error @ np.linalg.solve(last.covariance, error)
    assert mahalanobis2 < 30.0  # χ²(6) 99.9 % quantile is 22.5


def test_smoother_recovers_after_a_large_spike(rig):
    """A 10 cm, 2 s excursion breaks the static model; the track is regained afterwards."""
    from magfg.sim.sensor_motion import MotionSpec

    recording = simulate(SimulationSpec(seconds=14, seed=2, motion=MotionSpec("spike", spike_size=0.10,
                                                                               spike_duration=2.0, spike_start=4.0)))
    smoother, estimates = run_smoother(rig, recording)
    evaluation = evaluate(recording, estimates)
    assert evaluation.position_error[-1] < 1e-3
    assert evaluation.angle_error_deg[-1] < 0.5


@pytest.mark.parametrize("static", [False, True])
def test_batch_recovers_the_pose(rig, static):
    recording = simulate(SimulationSpec(seconds=20, seed=6))
    result = batch_refine(recording, rig, static=static)
    evaluation = evaluate(recording, result.estimates)
    assert len(result.estimates) == recording.n_samples // rig.block
    assert evaluation.position_error.max() < (2e-4 if static else 1e-3)
    assert evaluation.angle_error_deg.max() < (0.05 if static else 0.3)
    assert result.init_blocks <= 3  # a fix from about one second of data


def test_python_driven_lm_converges_from_a_random_start(rig):
    """From a start 3 cm and 20° off, the batch's LM reaches the same optimum as from the truth."""
    from magfg.estimators.graph_factors import block_factors
    from magfg.estimators.noise import graph_noise

    recording = simulate(SimulationSpec(seconds=2, seed=9))
    blocks = blocks_of(recording, 20)
    graph = gtsam.NonlinearFactorGraph()
    for b in blocks:
        for f in block_factors(0, b, recording.epm_moment, graph_noise(rig), rig.up_world, field_model=rig.field_model):
            graph.add(f)
    R, p = truth(recording)
    start = gtsam.Values()
    start.insert(0, gtsam.Pose3(gtsam.Rot3(R @ so3_exp(np.radians(20) * np.array([0.6, 0.0, 0.8]))),
                                p + np.array([0.03, -0.01, 0.01])))
    solved = levenberg_marquardt(graph, start)
    pose = solved.values.atPose3(0)
    assert position_error(p, pose.translation()) < 1e-4
    assert angle_error_deg(R, pose.rotation().matrix()) < 0.05


def _exact_rig(rig):
    """``rig`` with no error budget and no model error: the graph's noise is the sensor's alone."""
    rig = rig.assuming_errors("none")
    return replace(rig, calibration_field_relative_error=None, factor_graph=replace(
        rig.factor_graph, model_relative_error={k: 0.0 for k in rig.factor_graph.model_relative_error}))


def test_a_fix_passes_the_noise_models_chi2_test(rig):
    """Readings twice as noisy as the noise model says fit the true pose at χ²/dof ≈ 4: within the
    plain gate of 5, but no fix, since a claim with no prior must pass the χ² test of its window's
    degrees of freedom; at the modelled noise the same window is a fix."""
    exact = _exact_rig(rig)
    noisy = replace(exact, magnetometer=replace(exact.magnetometer, noise=2.0 * exact.magnetometer.noise))
    results = {}
    for label, truth_rig in (("modelled", exact), ("twice as noisy", noisy)):
        recording = simulate(SimulationSpec(seconds=0.8, seed=21), truth_rig)
        results[label] = GlobalInitializer(exact, recording.epm_moment).solve(blocks_of(recording, 20))
    assert results["modelled"].ok, results["modelled"].reason
    refused = results["twice as noisy"]
    assert not refused.ok and refused.reason.startswith("poor fit")
    assert 2.0 < refused.reduced_chi2 < MAX_REDUCED_CHI2


def test_initializer_refuses_data_no_pose_explains(rig):
    """Field readings unrelated to the EPMs (shuffled in time) fit no pose: no fix, and why."""
    recording = simulate(SimulationSpec(seconds=2, seed=12))
    shuffled = replace(recording, mag=np.random.default_rng(0).permutation(recording.mag))
    result = GlobalInitializer(rig, recording.epm_moment).solve(blocks_of(shuffled, 20))
    assert not result.ok
    assert result.reason.startswith("poor fit")
    smoother, estimates = run_smoother(rig, shuffled)
    assert estimates == [] and smoother.fixes == 0
