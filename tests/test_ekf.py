"""The paper's EKF: converges from T0 = I on well-conditioned data, keeps P symmetric
positive definite, and its information-form update equals the paper's gain form."""

import numba
import numpy as np
import pytest

from factors import field_in_sensor, field_norm, gravity_direction, se3_retract
from factors.lie import so3_exp
from magfg.estimators import ekf as ekf_module
from magfg.estimators.ekf import BatchedEKF, PaperEKF, paper_covariances
from magfg.core.evaluation import evaluate
from magfg.sim.simulator import SimulationSpec, simulate
from magfg.studies.batched_sim import make_scenario


def run(rig, recording, **kwargs):
    ekf = PaperEKF(rig, recording.epm_moment, **kwargs)
    estimates = [e for s in recording.samples() if (e := ekf.push(s)) is not None]
    return ekf, estimates


@pytest.mark.parametrize("seed", range(6))
def test_converges_from_identity_near_the_workspace_centre(rig, seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    rotation = so3_exp(np.radians(15.0) * w / np.linalg.norm(w))
    recording = simulate(SimulationSpec(seconds=20, seed=seed, rotation=rotation,
                                        position=rng.uniform(-0.02, 0.02, size=3)))
    _, estimates = run(rig, recording)
    evaluation = evaluate(recording, estimates)
    assert evaluation.position_error[-1] < 5e-4
    assert evaluation.angle_error_deg[-1] < 0.2
    assert 0 < evaluation.settled_step <= 10


def test_covariance_stays_symmetric_positive_definite_and_position_shrinks(rig):
    recording = simulate(SimulationSpec(seconds=30, seed=4))
    ekf = PaperEKF(rig, recording.epm_moment)
    p0, _ = paper_covariances(rig.ekf)
    for sample in recording.samples():
        estimate = ekf.push(sample)
        if estimate is None:
            continue
        P = estimate.covariance
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0
    # Position information accumulates; orientation stays near the paper's large Qn (1e-3 rad²/step).
    assert np.trace(P[3:, 3:]) < 0.05 * np.trace(p0[3:, 3:])


def paper_gain_update(rig, R, p, P, accel, mag, epm_position, epm_axis, moment):
    """One update exactly as the paper writes it: S = HPHᵀ + R, K = PHᵀS⁻¹, P̄ = P − KSKᵀ."""
    _, Q = paper_covariances(rig.ekf)
    P = P + Q
    norm, J_norm = field_norm(R, p, epm_position, epm_axis, moment, rig.field_model)
    field, J_field = field_in_sensor(R, p, epm_position, epm_axis, moment, rig.field_model)
    up, J_up = gravity_direction(R, rig.up_world)
    g = accel.mean(axis=0)
    y = np.concatenate([np.linalg.norm(mag, axis=1), mag.ravel(), g / np.linalg.norm(g)])
    h = np.concatenate([norm, field.ravel(), up])
    H = np.concatenate([J_norm.reshape(-1, 6), J_field.reshape(-1, 6), J_up])
    n = len(mag)
    Rn = np.diag([rig.ekf.r_field_norm] * n + list(rig.ekf.r_field) * n + [rig.ekf.r_gravity] * 3)
    S = H @ P @ H.T + Rn
    K = P @ H.T @ np.linalg.inv(S)
    R_new, p_new = se3_retract(R, p, K @ (y - h))
    return R_new, p_new, P - K @ S @ K.T


def test_information_form_equals_the_papers_gain_form(rig):
    recording = simulate(SimulationSpec(seconds=2, seed=6))
    n = rig.block
    ekf = BatchedEKF(rig, 1, recording.epm_moment)
    R, p = np.eye(3), np.zeros(3)
    P = paper_covariances(rig.ekf)[0]
    for k in range(3):
        block = slice(k * n, (k + 1) * n)
        args = (recording.accel[block], recording.mag[block], recording.epm_position[block], recording.epm_axis[block])
        ekf.update(args[0][None], args[1][None], args[2], args[3])
        R, p, P = paper_gain_update(rig, R, p, P, *args, recording.epm_moment)
        np.testing.assert_allclose(ekf.rotation[0], R, atol=1e-9)
        np.testing.assert_allclose(ekf.position[0], p, atol=1e-9)
        np.testing.assert_allclose(ekf.covariance[0], P, rtol=1e-5, atol=1e-14)


def test_saturated_samples_are_left_out_and_counted(rig):
    recording = simulate(SimulationSpec(seconds=2, seed=1))
    recording.mag_saturated[[3, 4, 50]] = True
    clean = simulate(SimulationSpec(seconds=2, seed=1))
    ekf, estimates = run(rig, recording)
    assert ekf.account.dropped == {"magnetometer saturated": 3}
    assert ekf.account.used == recording.n_samples - 3
    _, reference = run(rig, clean)
    assert not np.allclose(estimates[0].position, reference[0].position)  # sample 3 really was left out
    np.testing.assert_allclose(estimates[0].t, reference[0].t)


def test_block_size_sets_the_update_rate(rig):
    recording = simulate(SimulationSpec(seconds=2, seed=1))
    for block in (1, 5, 20):
        _, estimates = run(rig, recording, block=block)
        assert len(estimates) == recording.n_samples // block
        np.testing.assert_allclose([e.t for e in estimates], recording.t[block - 1::block][: len(estimates)])
    with pytest.raises(ValueError, match="block"):
        PaperEKF(rig, recording.epm_moment, block=0)


def test_innovation_chi2_is_the_blocks_misfit_at_the_predicted_pose(rig):
    """ỹᵀR⁻¹ỹ against h evaluated independently with factors' models at the filter's pose."""
    recording = simulate(SimulationSpec(seconds=1.2, seed=7))
    n = rig.block
    ekf = BatchedEKF(rig, 1, recording.epm_moment)
    for k in range(3):
        R, p = ekf.rotation[0].copy(), ekf.position[0].copy()
        block = slice(k * n, (k + 1) * n)
        accel, mag = recording.accel[block], recording.mag[block]
        ekf.update(accel[None], mag[None], recording.epm_position[block], recording.epm_axis[block])
        norm, _ = field_norm(R, p, recording.epm_position[block], recording.epm_axis[block], recording.epm_moment,
                             rig.field_model)
        field, _ = field_in_sensor(R, p, recording.epm_position[block], recording.epm_axis[block], recording.epm_moment,
                                   rig.field_model)
        up, _ = gravity_direction(R, rig.up_world)
        g = accel.mean(axis=0)
        chi2 = (np.sum((np.linalg.norm(mag, axis=1) - norm) ** 2) / rig.ekf.r_field_norm
                + np.sum((mag - field) ** 2 / rig.ekf.r_field) + np.sum((g / np.linalg.norm(g) - up) ** 2) / rig.ekf.r_gravity)
        np.testing.assert_allclose(ekf.innovation_chi2[0], chi2, rtol=1e-9)
        assert ekf.innovation_rows[0] == 4 * n + 3


def test_the_quality_check_leaves_the_papers_filter_unchanged(rig):
    """PaperEKF's poses and covariances are BatchedEKF's, block for block, on clean data."""
    recording = simulate(SimulationSpec(seconds=4, seed=2))
    _, estimates = run(rig, recording)
    ekf = BatchedEKF(rig, 1, recording.epm_moment)
    n = rig.block
    for k, estimate in enumerate(estimates):
        block = slice(k * n, (k + 1) * n)
        ekf.update(recording.accel[block][None], recording.mag[block][None], recording.epm_position[block],
                   recording.epm_axis[block])
        np.testing.assert_array_equal(estimate.position, ekf.position[0])
        np.testing.assert_array_equal(estimate.covariance, ekf.covariance[0])


def reference_update(rig, R, p, P, accel, mag, epm_position, epm_axis, moment, mag_valid, accel_valid):
    """One pose's update in plain numpy, the paper's equations in information form.

    h stacks |B_i| and B_i of the valid samples and G from the valid accelerometer sum
    (factors' models and Jacobians), R is Table I's; P ← P + Qn, Λ = HᵀR⁻¹H,
    P̄ = P (I + Λ P)⁻¹, T ← T·Exp(P̄ HᵀR⁻¹ỹ). Returns R, p, P̄, ỹᵀR⁻¹ỹ, row count and Λ.
    """
    P = P + paper_covariances(rig.ekf)[1]
    norm, J_norm = field_norm(R, p, epm_position, epm_axis, moment, rig.field_model)
    field, J_field = field_in_sensor(R, p, epm_position, epm_axis, moment, rig.field_model)
    up, J_up = gravity_direction(R, rig.up_world)
    v = mag_valid
    residual = [np.linalg.norm(mag[v], axis=1) - norm[v], (mag[v] - field[v]).ravel()]
    H = [J_norm[v].reshape(-1, 6), J_field[v].reshape(-1, 6)]
    weight = [np.full(v.sum(), 1 / rig.ekf.r_field_norm), np.tile(1 / np.asarray(rig.ekf.r_field), v.sum())]
    g = accel[accel_valid].sum(axis=0)
    if np.linalg.norm(g) > 0:
        residual.append(g / np.linalg.norm(g) - up)
        H.append(J_up)
        weight.append(np.full(3, 1 / rig.ekf.r_gravity))
    residual, H, weight = np.concatenate(residual), np.concatenate(H), np.concatenate(weight)
    information = H.T @ (weight[:, None] * H)
    posterior = P @ np.linalg.inv(np.eye(6) + information @ P)
    posterior = 0.5 * (posterior + posterior.T)
    R_new, p_new = se3_retract(R, p, posterior @ H.T @ (weight * residual))
    return R_new, p_new, posterior, np.sum(weight * residual**2), len(residual), information


@pytest.mark.parametrize("field_model", ["cylinder", "dipole"])
def test_batched_update_matches_the_per_pose_reference(rig, field_model):
    """Every output of one BatchedEKF.update, pose by pose, to 1e-12 relative: from T0 = I (the
    first update) and from states near the truth (tracking), with samples left out, a pose that
    has no valid accelerometer sample and a frozen (diverged) filter that must stay unchanged."""
    rig = rig.with_field_model(field_model)
    scenario = make_scenario(rig, 2, rig.block, 1, 12, seed=8)
    readings = scenario.block_readings(rig, 0, np.random.default_rng(scenario.noise_seed))
    rng = np.random.default_rng(3)
    mag_valid, accel_valid = rng.random((2, 12, rig.block)) > 0.2
    accel_valid[1] = False
    epm_position, epm_axis = scenario.epm_position, scenario.epm_axis
    near_truth = (scenario.rotation @ so3_exp(rng.normal(scale=0.02, size=(12, 3))),
                  scenario.position + rng.normal(scale=2e-3, size=(12, 3)))
    for rotation, position in ((None, None), near_truth):
        ekf = BatchedEKF(rig, 12, scenario.epm_moment, rotation, position)
        ekf.covariance = ekf.covariance * rng.uniform(0.1, 1.0, size=(12, 1, 1))
        ekf.diverged[5] = True
        before = ekf.rotation.copy(), ekf.position.copy(), ekf.covariance.copy()
        ekf.update(readings["accel"], readings["mag"], epm_position, epm_axis, mag_valid, accel_valid)
        for pose in set(range(12)) - {5}:
            R, p, P, chi2, rows, information = reference_update(
                rig, before[0][pose], before[1][pose], before[2][pose], readings["accel"][pose], readings["mag"][pose],
                epm_position, epm_axis, scenario.epm_moment, mag_valid[pose], accel_valid[pose])
            np.testing.assert_allclose(ekf.rotation[pose], R, rtol=0, atol=1e-12)
            np.testing.assert_allclose(ekf.position[pose], p, rtol=0, atol=1e-12 * np.abs(p).max())
            np.testing.assert_allclose(ekf.covariance[pose], P, rtol=0, atol=1e-12 * np.abs(P).max())
            np.testing.assert_allclose(ekf.block_information[pose], information, rtol=0,
                                       atol=1e-12 * np.abs(information).max())
            np.testing.assert_allclose(ekf.innovation_chi2[pose], chi2, rtol=1e-12)
            assert ekf.innovation_rows[pose] == rows
        assert ekf.innovation_rows[1] == 4 * mag_valid[1].sum()  # no gravity rows without an accelerometer sample
        for state, old in zip((ekf.rotation, ekf.position, ekf.covariance), before):
            np.testing.assert_array_equal(state[5], old[5])


def test_threaded_update_gives_the_single_threads_numbers_bit_for_bit(rig, monkeypatch):
    """Batches of THREADED_POSES poses or more run on numba's threads: every output as on one thread,
    with samples left out, a pose without a valid accelerometer sample and a frozen filter."""
    monkeypatch.setattr(ekf_module, "THREADED_POSES", 1)
    scenario = make_scenario(rig, 2, rig.block, 1, 40, seed=9)
    readings = scenario.block_readings(rig, 0, np.random.default_rng(scenario.noise_seed))
    mag_valid, accel_valid = np.random.default_rng(4).random((2, 40, rig.block)) > 0.2
    accel_valid[3] = False
    runs = []
    for threads in (1, numba.get_num_threads()):
        ekf = BatchedEKF(rig, 40, scenario.epm_moment)
        ekf.diverged[5] = True
        default = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            ekf.update(readings["accel"], readings["mag"], scenario.epm_position, scenario.epm_axis, mag_valid,
                       accel_valid)
        finally:
            numba.set_num_threads(default)
        runs.append(ekf)
    for name in ("rotation", "position", "covariance", "innovation_chi2", "innovation_rows", "block_information",
                 "diverged"):
        np.testing.assert_array_equal(getattr(runs[1], name), getattr(runs[0], name), err_msg=name)
