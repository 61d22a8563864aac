"""No confident wrong answer: the quality gate and the outlier screen on the hostile cases of
issue 8, and on clean data (ok and accurate against the truth)."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from factors.lie import so3_exp
from magfg.core.estimate import NO_DATA, OK, OUTLIER_REJECTED, POOR_FIT, UNOBSERVABLE
from magfg.core.evaluation import evaluate
from magfg.estimators import outliers
from magfg.estimators.batch import batch_refine
from magfg.estimators.ekf import PaperEKF
from magfg.estimators.quality import QualityGate, assess, worst_sigmas
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.sim.sensor_model import draw_errors, read_sensors
from magfg.sim.simulator import SimulationSpec, simulate

ESTIMATORS = {"ekf": PaperEKF, "smoother": FixedLagLocalizer}


def run(rig, recording, method):
    estimator = ESTIMATORS[method](rig, recording.epm_moment)
    return estimator, [e for s in recording.samples() if (e := estimator.push(s)) is not None]


def position_errors(recording, estimates):
    return np.array([np.linalg.norm(e.position - recording.truth_position[-1]) for e in estimates])


def assert_no_confident_wrong_answer(recording, estimates, tolerance=5e-3):
    ok = [e for e in estimates if e.ok]
    assert np.all(position_errors(recording, ok) < tolerance), [e.reason for e in ok]


def frozen_epms(recording, start, rig):
    """``recording`` re-simulated with every EPM held still from sample ``start`` on."""
    position, axis = recording.epm_position.copy(), recording.epm_axis.copy()
    position[start:], axis[start:] = position[start], axis[start]
    rotation = Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()
    rng = np.random.default_rng(0)
    readings = read_sensors(rig, rotation, recording.truth_position, position, axis, recording.epm_moment,
                            draw_errors(rig.error_budget("none"), recording.n_epms, rng), rng)
    return replace(recording, epm_position=position, epm_axis=axis, **readings)


@pytest.fixture(scope="module")
def clean():
    return simulate(SimulationSpec(seconds=12, seed=3))


@pytest.fixture(scope="module")
def short():
    return simulate(SimulationSpec(seconds=3, seed=3))


# --- the gate itself ------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(-6, 2))
def test_worst_sigmas_are_those_of_the_inverse_information(seed, scale):
    rng = np.random.default_rng(seed)
    # singular values 10²…10⁵ in random directions: condition numbers up to 10⁶, so that the oracle's
    # own inverse is exact to far better than the tolerance (a random normal A can be near singular)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    A = (Q * 10.0 ** rng.uniform(2, 5, size=6)) @ np.linalg.qr(rng.normal(size=(6, 6)))[0].T
    information = 10.0**scale * (A.T @ A)
    rotation, position = worst_sigmas(information, QualityGate())
    covariance = np.linalg.inv(information)
    np.testing.assert_allclose(rotation, np.sqrt(np.linalg.eigvalsh(covariance[:3, :3]).max()), rtol=1e-6)
    np.testing.assert_allclose(position, np.sqrt(np.linalg.eigvalsh(covariance[3:, 3:]).max()), rtol=1e-6)


def test_the_gate_names_a_poor_fit_and_an_unobservable_direction():
    information = np.diag([1e6] * 6)  # σ = 1 mrad and 1 mm
    assert assess(60.0, 66, information) == (OK, "")
    assert assess(1e9, 66, information)[0] == POOR_FIT
    assert assess(np.nan, 66, information)[0] == POOR_FIT
    singular = information.copy()
    singular[2, 2] = 0.0
    assert assess(60.0, 66, singular)[0] == UNOBSERVABLE
    loose = information.copy()
    loose[4, 4] = 1.0 / (6e-3) ** 2  # σ_y = 6 mm > 5 mm
    quality, reason = assess(60.0, 66, loose)
    assert quality == UNOBSERVABLE and "σ_position = 6 mm" in reason


# --- clean data: ok and accurate -------------------------------------------------------


@pytest.mark.parametrize("errors", ["none", "realistic"])
def test_smoother_estimates_on_clean_data_are_ok_and_accurate(rig, errors):
    """The rig file says which errors the rig has (a simulated ideal rig: none)."""
    recording = simulate(SimulationSpec(seconds=12, seed=4, errors=errors))
    _, estimates = run(rig.assuming_errors(errors), recording, "smoother")
    ok = [e for e in estimates if e.ok]
    if errors == "none":
        assert len(ok) == len(estimates)
    else:  # the rig errors' bias (σ 3-4 mm) leaves the first seconds' few configurations unobservable
        assert len(ok) >= 0.75 * len(estimates)
    assert position_errors(recording, ok).max() < (1e-3 if errors == "none" else 10e-3)


@pytest.mark.parametrize("errors", ["none", "realistic"])
def test_ekf_is_ok_once_converged_and_never_ok_far_off(rig, errors):
    # Near the workspace centre, 15° from T0 = I: where the paper's EKF converges (as in test_ekf).
    recording = simulate(SimulationSpec(seconds=20, seed=1, errors=errors, position=[0.01, -0.015, 0.005],
                                        rotation=so3_exp(np.radians(15.0) * np.array([0.6, 0.0, 0.8]))))
    _, estimates = run(rig, recording, "ekf")
    error = position_errors(recording, estimates)
    assert estimates[0].quality == POOR_FIT  # T0 = I is far from the truth: its innovation says so
    converged = error < 2e-3
    assert converged[-20:].all()
    assert [e.quality for e in estimates[-20:]] == [OK] * 20
    assert_no_confident_wrong_answer(recording, estimates, tolerance=10e-3)


# --- the hostile cases of issue 8 ------------------------------------------------------


def test_an_arm_dropout_to_zeros_is_rejected_and_the_static_batch_stays_right(rig, clean):
    position = clean.epm_position.copy()
    position[200:220] = 0.0
    recording = replace(clean, epm_position=position)
    result = batch_refine(recording, rig, static=True)
    assert result.account.dropped == {outliers.EPM_IN_WORKSPACE: 20}
    assert position_errors(recording, result.estimates[:1])[0] < 2e-4  # as on clean data
    for method in ESTIMATORS:
        estimator, estimates = run(rig, recording, method)
        assert estimator.account.dropped == {outliers.EPM_IN_WORKSPACE: 20}
        assert {e.quality for e in estimates if e.t == recording.t[219]} == {OUTLIER_REJECTED}
        assert_no_confident_wrong_answer(recording, estimates)


@pytest.mark.parametrize("reading", [[0.9, 0.0, 0.0], [0.0, 0.03, -0.02]])
def test_one_wild_field_reading_never_gives_a_confident_wrong_pose(rig, clean, reading):
    """0.9 T (beyond the MLX90395's ±50 mT) and 36 mT (in range, far from its neighbours)."""
    mag = clean.mag.copy()
    mag[300] = reading
    recording = replace(clean, mag=mag)
    for method in ESTIMATORS:
        estimator, estimates = run(rig, recording, method)
        assert estimator.account.dropped_total == 1
        assert_no_confident_wrong_answer(recording, estimates)
    assert evaluate(recording, estimates).position_error.max() < 1e-3  # the smoother never lost track


def test_the_ekf_writes_no_pose_as_measured_when_every_sample_is_saturated(rig, clean):
    recording = replace(clean, mag_saturated=np.ones(clean.n_samples, dtype=bool))
    estimator, estimates = run(rig, recording, "ekf")
    assert len(estimates) == recording.n_samples // rig.block
    assert {e.quality for e in estimates} == {NO_DATA}
    assert estimator.account.used == 0
    smoother, estimates = run(rig, recording, "smoother")
    assert estimates == [] and smoother.fixes == 0


def _static_epms(recording, rig):
    return frozen_epms(recording, 0, rig)


MUTATIONS = {
    "EPMs that never move": _static_epms,
    "field all zero": lambda r, rig: replace(r, mag=np.zeros_like(r.mag)),
    "field sign-flipped": lambda r, rig: replace(r, mag=-r.mag),
    "moments 1000 × too small": lambda r, rig: replace(r, epm_moment=r.epm_moment / 1000.0),
}


@pytest.mark.parametrize("mutation", MUTATIONS)
@pytest.mark.parametrize("method", ESTIMATORS)
def test_data_that_cannot_determine_the_pose_give_no_ok_estimate(rig, clean, short, mutation, method):
    # The smoother's search tries every block on such data (about 0.1-1 s each): 3 s of it suffice.
    recording = MUTATIONS[mutation](short if method == "smoother" else clean, rig)
    _, estimates = run(rig, recording, method)
    assert not any(e.ok for e in estimates)


def test_the_ekf_calls_a_window_of_still_epms_unobservable(rig, clean):
    _, estimates = run(rig, _static_epms(clean, rig), "ekf")
    assert estimates[-1].quality == UNOBSERVABLE


def test_epms_that_stop_make_the_smoother_unobservable_about_gravity(rig, clean):
    """After a fix the EPMs stop: one configuration leaves rotation about gravity undetermined,
    so the marginal σ of that rotation grows with the random walk until the gate says so (the
    random-walk model: with the gyro's IMU chain the heading is carried by the gyro)."""
    recording = frozen_epms(clean, 200, rig)
    estimator = FixedLagLocalizer(rig, recording.epm_moment, settings=SmootherSettings(motion_model="random_walk"))
    estimates = [e for s in recording.samples() if (e := estimator.push(s)) is not None]
    moving = [e for e in estimates if e.t < recording.t[200]]
    assert moving and all(e.ok for e in moving)
    last = estimates[-1]
    assert last.quality == UNOBSERVABLE and "σ_rotation" in last.reason
    values, vectors = np.linalg.eigh(last.covariance[:3, :3])
    up_sensor = last.rotation.T @ rig.up_world
    assert abs(vectors[:, -1] @ up_sensor) > 0.99  # the loose rotation is about gravity


@pytest.mark.parametrize("method", ["smoother", "batch"])
def test_an_all_zero_accelerometer_block_is_left_out_not_a_traceback(rig, clean, method):
    accel = clean.accel.copy()
    accel[100:120] = 0.0
    recording = replace(clean, accel=accel)
    if method == "batch":
        result = batch_refine(recording, rig)
        estimates, account = result.estimates, result.account
    else:
        estimator, estimates = run(rig, recording, method)
        account = estimator.account
    assert account.degraded == {outliers.ACCEL_NOT_GRAVITY: 20}
    assert account.used == recording.n_samples
    assert position_errors(recording, estimates).max() < 1e-3


@pytest.mark.parametrize("method", ESTIMATORS)
def test_the_gate_alone_flags_a_wild_reading_the_screen_let_through(rig, clean, method):
    """Defence in depth: with the screen switched off, the 0.9 T reading reaches the factors;
    every estimate it pulls off is marked, none is a confident wrong answer."""
    mag = clean.mag.copy()
    mag[300] = [0.9, 0.0, 0.0]
    recording = replace(clean, mag=mag)
    estimator = ESTIMATORS[method](rig, recording.epm_moment)
    estimator.screen.check = lambda sample, epm_reverted=False: outliers.Verdict()
    estimates = [e for s in recording.samples() if (e := estimator.push(s)) is not None]
    hit = [e for e in estimates if e.t == recording.t[319]]
    assert hit and not hit[0].ok
    assert_no_confident_wrong_answer(recording, estimates)
