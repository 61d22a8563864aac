"""The model-error-aware field noise (issue 9, item 4): ε from the rig file, σ² = σ_sensor² + (ε·|B|)²,
the rig errors' share of the covariance, and a sensor near an EPM localized instead of refused."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.core.rig_calibration import RigCalibration
from magfg.io.rig_file import calibration_section
from magfg.core.rig import RigFileError, load_rig, rig_file
from magfg.estimators.batch import batch_refine
from magfg.estimators.blocks import blocks_of
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.noise import budget_relative_error, graph_noise, typical_distance
from magfg.estimators.smoother import FixedLagLocalizer
from magfg.sim.epm_paths import random_epm_paths
from magfg.sim.sensor_model import draw_errors, read_sensors
from magfg.sim.simulator import SimulationSpec, simulate

CORNER = np.array([0.1, 0.1, 0.1])  # m, the workspace corner nearest EPM 1's plane (x = 0.25 m)
TOLERANCE = 5e-3  # m per axis, the paper's


def rig_with(tmp_path, replacements, extra=""):
    """The shipped rig file with text ``replacements`` {old: new} and ``extra`` appended, loaded
    (each under its own name: ``load_rig`` caches by path)."""
    text = rig_file().read_text()
    for old, new in replacements.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / f"rig{len(list(tmp_path.iterdir()))}.toml"
    path.write_text(text + extra)
    return load_rig(path)


def sensor_sigma(rig, *offsets):
    """Per-axis σ of one reading from the datasheet numbers: noise ⊕ LSB/√12 ⊕ ``offsets``."""
    return np.sqrt(rig.magnetometer.noise**2 + rig.magnetometer.lsb**2 / 12.0 + sum(o**2 for o in offsets))


# --- ε from the rig file ---------------------------------------------------------------


def test_the_field_sigma_follows_the_rig_files_model_and_calibration_errors(tmp_path, rng):
    field = rng.normal(size=(50, 3)) * 10.0 ** rng.uniform(-5, -1.5, size=(50, 1))  # 10 µT to 30 mT
    magnitude = np.linalg.norm(field, axis=1, keepdims=True)
    dipole = rig_with(tmp_path, {'field_model = "cylinder"': 'field_model = "dipole"',
                                 "dipole = 0.014": "dipole = 0.02"},
                      "\n" + calibration_section(RigCalibration.identity(2), 0.003))
    expected = np.hypot(sensor_sigma(dipole), np.hypot(0.02, 0.003) * magnitude)
    np.testing.assert_allclose(graph_noise(dipole).field_sigmas(field), np.broadcast_to(expected, field.shape), rtol=1e-12)
    cylinder = rig_with(tmp_path, {'assumed_errors = "realistic"': 'assumed_errors = "none"'})
    np.testing.assert_allclose(graph_noise(cylinder).field_sigmas(field),
                               np.broadcast_to(sensor_sigma(cylinder), field.shape), rtol=1e-12)


def test_without_a_calibration_the_assumed_budget_sets_epsilon_and_the_offset(rig):
    budget = rig.error_budget(rig.factor_graph.assumed_errors)
    noise = graph_noise(rig)
    assert rig.calibration_field_relative_error is None and rig.epm.field_model == "cylinder"
    assert noise.field == pytest.approx(sensor_sigma(rig, budget.hall_offset), rel=1e-12)
    assert noise.field_relative == pytest.approx(budget_relative_error(budget, typical_distance(rig)), rel=1e-12)
    assert noise.rig_errors == budget


def test_the_budgets_relative_error_matches_a_monte_carlo_over_the_workspace(rig, rng):
    """The first-order formula against drawn rigs: exact cylinder fields at random points and EPM
    configurations, (field of the drawn rig − nominal field) / |B| per axis, rms."""
    budget = rig.error_budget("realistic")
    count, per_rig = 3000, 20
    half = rig.workspace_side / 2.0
    points = rng.uniform(-half, half, size=(count, 3))
    epm_position, epm_axis = random_epm_paths(rig, 2, count, rig.rate, rng)
    order = rng.permutation(count)
    epm_position, epm_axis, moment = epm_position[order], epm_axis[order], np.full(2, rig.epm.moment)
    field = rig.true_field_model
    relative = []
    for start in range(0, count, per_rig):
        part = slice(start, start + per_rig)
        errors = draw_errors(budget, 2, rng)
        nominal, _ = field(points[part], epm_position[part], epm_axis[part], moment)
        true, _ = field(points[part], epm_position[part] + errors.epm_position,
                        np.einsum("mij,nmj->nmi", errors.epm_axis_rotation, epm_axis[part]), moment * errors.moment_scale)
        relative.append((true @ errors.hall_matrix.T - nominal) / np.linalg.norm(nominal, axis=1, keepdims=True))
    measured = np.sqrt(np.mean(np.concatenate(relative) ** 2))
    assert budget_relative_error(budget, typical_distance(rig)) == pytest.approx(measured, rel=0.2)


@pytest.mark.parametrize("replacements, extra, named", [
    ({'assumed_errors = "realistic"': 'assumed_errors = "perfect"'}, "", "assumed_errors = 'perfect'"),
    ({"dipole = 0.014": "dipole = -0.01"}, "", "model_relative_error"),
    ({"model_relative_error = { cylinder = 0.0, dipole = 0.014 }": "model_relative_error = { cylinder = 0.0 }"}, "",
     "model_relative_error"),
    ({}, "\n" + calibration_section(RigCalibration.identity(2), -1.0), "[calibration] field_relative_error"),
])
def test_a_bad_factor_graph_entry_is_refused_by_name(tmp_path, replacements, extra, named):
    with pytest.raises(RigFileError, match=r"rig0\.toml") as error:
        rig_with(tmp_path, replacements, extra)
    assert named in str(error.value)


# --- a sensor near an EPM --------------------------------------------------------------


def near_epm(rig, seconds=10.0, seed=0, closest=None):
    """A static sensor at ``CORNER`` while EPM 1 sweeps the quarter of its plane nearest to it
    (the other EPM anywhere), exact-cylinder truth, realistic rig errors. ``closest`` (start, stop)
    samples: EPM 1 held at its closest point with its axis on the sensor, whose x axis is world x
    (60 mT along it, beyond the ±50 mT range)."""
    rotation = None if closest is None else np.eye(3)
    recording = simulate(SimulationSpec(seconds=seconds, seed=seed, errors="realistic", position=CORNER,
                                        rotation=rotation), rig)
    rng = np.random.default_rng(seed)
    position, axis = random_epm_paths(rig, 2, recording.n_samples, rig.rate, rng)
    position[:, 0, 1:] = 0.05 + 0.5 * position[:, 0, 1:]  # y, z in [0, 0.1] m: within 21 cm of the corner
    if closest is not None:
        position[slice(*closest), 0] = [0.25, CORNER[1], CORNER[2]]
        axis[slice(*closest), 0] = [-1.0, 0.0, 0.0]
    rotation = Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()
    readings = read_sensors(rig, rotation, recording.truth_position, position, axis, recording.epm_moment,
                            recording.truth_rig, rng)
    return replace(recording, epm_position=position, epm_axis=axis, **readings)


def smoother_estimates(rig, recording):
    smoother = FixedLagLocalizer(rig, recording.epm_moment)
    return smoother, [e for s in recording.samples() if (e := smoother.push(s)) is not None]


def axis_errors(recording, estimates):
    return np.array([np.abs(e.position - recording.truth_position[-1]) for e in estimates]).reshape(-1, 3)


@pytest.fixture(scope="module")
def corner(rig):
    return near_epm(rig)


def test_the_field_at_the_corner_is_tens_of_millitesla(corner):
    assert np.median(np.linalg.norm(corner.mag, axis=1)) > 20e-3


def test_a_sensor_next_to_an_epm_is_localized_by_the_smoother_and_the_batch(rig, corner):
    _, estimates = smoother_estimates(rig, corner)
    ok = [e for e in estimates if e.ok]
    assert len(ok) >= 0.8 * len(estimates)
    assert np.all(axis_errors(corner, ok) < TOLERANCE)
    static = batch_refine(corner, rig, static=True).estimates[0]
    assert static.ok and np.all(axis_errors(corner, [static]) < TOLERANCE)


def test_with_epsilon_zero_the_same_sensor_is_refused(rig, corner):
    """The contrast: trusting the model exactly, tens of mT of field with ~1 % rig error are
    hundreds of σ of residual, so the initializer refuses the window that gives a fix with ε."""
    window = blocks_of(corner, rig.block, rig=rig)[:10]  # 4 s, the smoother's search window
    assert GlobalInitializer(rig, corner.epm_moment).solve(window).ok
    refused = GlobalInitializer(rig.assuming_errors("none"), corner.epm_moment).solve(window)
    assert not refused.ok and refused.reason.startswith("poor fit")


def test_readings_beyond_the_range_are_named_as_saturated(rig):
    recording = near_epm(rig, seconds=8.0, closest=(200, 300))
    assert recording.mag_saturated[200:300].all()
    smoother, estimates = smoother_estimates(rig, recording)
    saturated = smoother.account.dropped["magnetometer saturated"]
    assert saturated >= 80  # the rest of the 100: the arm's jump to the closest point, an outlier
    held = [e for e in estimates if recording.t[239] <= e.t <= recording.t[299]]  # blocks of samples 220-299
    assert len(held) == 4
    assert all(e.quality == "no_data" and "20 magnetometer saturated" in e.reason for e in held)
    assert batch_refine(recording, rig, static=True).account.dropped["magnetometer saturated"] == saturated


# --- honest covariance -----------------------------------------------------------------


def mahalanobis(recording, estimate):
    """d² of the estimate's position error under its own covariance (Pose3 tangent, sensor frame)."""
    offset = estimate.rotation.T @ (estimate.position - recording.truth_position[-1])
    return float(offset @ np.linalg.solve(estimate.covariance[3:, 3:], offset))


BEYOND_3_SIGMA = 14.16  # χ²₃ at 99.73 %: a 3-D position 3σ off


def test_ok_estimates_on_realistic_recordings_are_within_their_covariance(rig):
    """Over several rigs (realistic errors, exact cylinder), ≥ 90 % of the smoother's ok estimates
    and of the static batch poses are within 3σ of the truth, and the mean d²/3 (NEES) is O(1)."""
    smoother, static = [], []
    for seed in range(4):
        recording = simulate(SimulationSpec(seconds=10, seed=seed, errors="realistic"), rig)
        _, estimates = smoother_estimates(rig, recording)
        smoother += [mahalanobis(recording, e) for e in estimates if e.ok]
        pose = batch_refine(recording, rig, static=True).estimates[0]
        static += [mahalanobis(recording, pose)] if pose.ok else []
    for d2 in (np.array(smoother), np.array(static)):
        assert len(d2) and np.mean(d2 <= BEYOND_3_SIGMA) >= 0.9
        assert np.mean(d2) / 3.0 < 3.0
