"""An estimate is a claim the robot's own motion must allow: the continuity gate, and the
covariance that owns up to model error (issue 8)."""

from dataclasses import replace

import numpy as np
import pytest

from factors.lie import so3_exp
from magfg.core.estimate import OK, POOR_FIT, Estimate
from magfg.estimators.batch import batch_refine
from magfg.estimators.online import make_online_estimator, run_online
from magfg.estimators.quality import ContinuityGate, inflated
from magfg.sim.simulator import SimulationSpec, simulate


def estimate(t, position_mm, sigma_mm=0.1, angle_deg=0.0):
    covariance = np.diag(np.r_[np.full(3, np.radians(0.1) ** 2), np.full(3, (1e-3 * sigma_mm) ** 2)])
    rotation = so3_exp(np.radians(angle_deg) * np.array([0.0, 0.0, 1.0]))
    return Estimate(t=t, rotation=rotation, position=1e-3 * np.asarray(position_mm, float), covariance=covariance)


def test_a_pose_beyond_the_robots_reach_is_poor_fit_and_does_not_become_the_reference(rig):
    gate = ContinuityGate(rig.robot)  # 50 mm/s, 90 °/s
    assert gate.judge(estimate(0.0, [0, 0, 0])).quality == OK
    jumped = gate.judge(estimate(0.4, [89, 0, 0]))  # 222 mm/s
    assert jumped.quality == POOR_FIT and "implausible motion" in jumped.reason
    assert gate.judge(estimate(0.8, [0.5, 0, 0])).quality == OK  # back in line with the last ok one
    assert gate.judge(estimate(1.2, [15, 0, 0])).quality == OK  # 14.5 mm in 0.4 s: within 50 mm/s
    turned = gate.judge(estimate(1.6, [15, 0, 0], angle_deg=60.0))  # 150 °/s
    assert turned.quality == POOR_FIT and "°" in turned.reason
    assert gate.rejected == 2


def test_the_reach_grows_with_time_and_with_the_estimates_own_uncertainty(rig):
    gate = ContinuityGate(rig.robot)
    gate.judge(estimate(0.0, [0, 0, 0]))
    assert gate.judge(estimate(2.0, [89, 0, 0])).quality == OK  # 44.5 mm/s
    gate = ContinuityGate(rig.robot)
    gate.judge(estimate(0.0, [0, 0, 0], sigma_mm=10.0))
    assert gate.judge(estimate(0.4, [60, 0, 0], sigma_mm=10.0)).quality == OK  # 60 mm < 20 + 5 · 14 mm


def test_only_ok_estimates_are_judged_and_referenced(rig):
    gate = ContinuityGate(rig.robot)
    poor = replace(estimate(0.0, [500, 0, 0]), quality=POOR_FIT, reason="poor fit")
    assert gate.judge(poor) is poor and gate.reference is None
    assert gate.judge(estimate(0.4, [0, 0, 0])).quality == OK


def test_the_covariance_is_scaled_by_the_reduced_chi2_only_when_it_exceeds_one():
    covariance = np.eye(6)
    np.testing.assert_allclose(inflated(covariance, chi2=106.0, rows=16), 10.6 * covariance)
    np.testing.assert_allclose(inflated(covariance, chi2=5.0, rows=16), covariance)
    assert inflated(None, 1.0, 10) is None


def with_shifted_arm(recording, start, stop, offset_m):
    """EPM 1 reported ``offset_m`` (3,) away from where it is, for samples start..stop-1."""
    position = recording.epm_position.copy()
    position[start:stop, 0] += offset_m
    return replace(recording, epm_position=position)


@pytest.mark.parametrize("method", ["smoother", "batch"])
def test_a_mis_registered_single_epm_never_gives_an_ok_pose_far_off(rig, method):
    """With one EPM, shifting the magnet shifts the best pose by the same amount at a perfect
    fit: only the robot's reach can tell. The arm reports 89 mm off for 1.2 s."""
    rig = rig.assuming_errors("none")  # a noise-only simulation: an ideal rig
    recording = simulate(SimulationSpec(n_epms=1, seconds=12, seed=21))
    recording = with_shifted_arm(recording, 200, 260, np.array([0.0, 0.089, 0.0]))
    if method == "batch":
        estimates = batch_refine(recording, rig).estimates
    else:
        estimates = run_online(make_online_estimator("smoother", rig, recording.epm_moment), recording, progress=False)
    ok = [e for e in estimates if e.ok]
    errors = np.array([np.linalg.norm(e.position - recording.truth_position[-1]) for e in ok])
    assert len(ok) > len(estimates) // 2
    assert errors.max() < 5e-3, errors.max()


def test_time_the_imu_saw_at_rest_counts_at_the_robots_rest_speed(rig):
    """89 mm in 2 s is within 50 mm/s, but not for a sensor the IMU saw standing still."""
    gate = ContinuityGate(rig.robot)
    gate.judge(estimate(0.0, [0, 0, 0]))
    gate.note_rest(2.0)
    jumped = gate.judge(estimate(2.0, [89, 0, 0]))
    assert jumped.quality == POOR_FIT and "at rest by the IMU" in jumped.reason
    # a slow drift (1 mm/s, under rig.robot.rest_speed) the rest test cannot see stays ok
    gate.note_rest(2.0)
    assert gate.judge(estimate(4.0, [4, 0, 0])).quality == OK
    gate.note_rest(1.0)  # once ok, the reference is new and the time at rest starts again
    assert gate.judge(estimate(5.0, [5, 0, 0])).quality == OK


@pytest.mark.parametrize("n_epms", [1, 2])
def test_a_mis_registered_arm_cannot_drag_the_batch_chain_of_a_sensor_at_rest(rig, n_epms):
    """Arm 1 reports 100 mm off for samples 113..179 of a static 4 s recording (blocks 6..8 wholly,
    and block 5's last 7 samples, which the EPM-jump screen drops): the IMU says the sensor stood
    still, so the chain's poses stay put, the wholly wrong blocks are not ok and no ok pose is off."""
    rig = rig.assuming_errors("none")
    recording = simulate(SimulationSpec(n_epms=n_epms, seconds=4, seed=22))
    recording = with_shifted_arm(recording, 113, 180, np.array([0.06, 0.0, 0.08]))
    estimates = batch_refine(recording, rig).estimates
    ok = np.array([e.ok for e in estimates])
    assert not ok[6:9].any()
    assert ok.sum() >= 6
    errors = [np.linalg.norm(e.position - recording.truth_position[-1]) for e, good in zip(estimates, ok) if good]
    assert max(errors) < 1e-3
