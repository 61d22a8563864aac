"""The self-calibrating smoother: its factor's Jacobians, drift recovery, no cost without drift, the options."""

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.field_model import make_field_model
from factors.gtsam_factors import calibrated_block_factor, noise_model, stacked_block_factor
from factors.models import per_epm_fields
from magfg.cli import main
from magfg.core.rig import RigFileError, load_rig, rig_file
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.io.recording import read_recording
from magfg.sim.sensor_model import RigDrift
from magfg.sim.simulator import SimulationSpec, simulate

POSE, OFFSET, SCALE = gtsam.symbol("x", 0), gtsam.symbol("o", 0), gtsam.symbol("s", 0)


def field_models(rig):
    radius, length = rig.epm.diameter / 2, rig.epm.length
    return {"dipole": make_field_model("dipole"), "cylinder": make_field_model("cylinder", radius, length)}


@pytest.fixture
def scene(rng):
    n, m = 6, 2
    direction = rng.normal(size=(n, m, 3))
    epm_position = 0.22 * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    epm_axis = rng.normal(size=(n, m, 3))
    epm_axis /= np.linalg.norm(epm_axis, axis=-1, keepdims=True)
    pose = gtsam.Pose3(gtsam.Rot3(Rotation.random(random_state=rng).as_matrix()), rng.uniform(-0.05, 0.05, 3))
    offset, scale = 2e-5 * rng.normal(size=3), 1.0 + 0.01 * rng.normal(size=m)
    return dict(epm_position=epm_position, epm_axis=epm_axis, moment=np.array([970.1, 900.0]), pose=pose,
                offset=offset, scale=scale, mag=1e-3 * rng.normal(size=(n, 3)))


def values_of(pose, offset, scale):
    values = gtsam.Values()
    values.insert(POSE, pose)
    values.insert(OFFSET, offset)
    values.insert(SCALE, scale)
    return values


def numerical_jacobians(factor, pose, offset, scale, step=1e-6):
    """Central differences along Pose3.retract and the two vectors (offset steps in T, scale steps)."""
    def error(dxi=np.zeros(6), doffset=np.zeros(3), dscale=np.zeros(len(scale))):
        return factor.unwhitenedError(values_of(pose.retract(dxi), offset + doffset, scale + dscale))

    def columns(dim, make, h):
        return np.stack([(error(**make(h * e)) - error(**make(-h * e))) / (2 * h) for e in np.eye(dim)], axis=-1)

    return (columns(6, lambda d: {"dxi": d}, step), columns(3, lambda d: {"doffset": d}, 1e-7),
            columns(len(scale), lambda d: {"dscale": d}, step))


@pytest.mark.parametrize("model", ["dipole", "cylinder"])
def test_calibrated_factor_jacobians_match_finite_differences(scene, rig, model):
    s = scene
    factor = calibrated_block_factor(POSE, OFFSET, SCALE, s["mag"], s["epm_position"], s["epm_axis"], s["moment"],
                                     noise_model(np.full(3 * len(s["mag"]), 3e-6)), field_models(rig)[model])
    values = values_of(s["pose"], s["offset"], s["scale"])
    linear = factor.linearize(values)
    sigmas = factor.noiseModel().sigmas()[:, None]
    analytic = [linear.jacobian()[0][:, columns] * sigmas for columns in (slice(0, 6), slice(6, 9), slice(9, 11))]
    for A, numeric in zip(analytic, numerical_jacobians(factor, s["pose"], s["offset"], s["scale"])):
        np.testing.assert_allclose(A, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    np.testing.assert_array_equal(analytic[1], np.tile(np.eye(3), (len(s["mag"]), 1)))


@pytest.mark.parametrize("model", ["dipole", "cylinder"])
def test_calibrated_factor_is_the_stacked_factor_at_the_reported_rig(scene, rig, model):
    """Offset 0 and unit scales: the same residual and pose Jacobian as the plain stacked block factor."""
    s, field_model = scene, field_models(rig)[model]
    noise = noise_model(np.full(3 * len(s["mag"]), 3e-6))
    calibrated = calibrated_block_factor(POSE, OFFSET, SCALE, s["mag"], s["epm_position"], s["epm_axis"], s["moment"],
                                         noise, field_model)
    plain = stacked_block_factor(POSE, s["mag"], s["epm_position"], s["epm_axis"], s["moment"], noise, False, field_model)
    values = values_of(s["pose"], np.zeros(3), np.ones(2))
    np.testing.assert_allclose(calibrated.unwhitenedError(values), plain.unwhitenedError(values), rtol=1e-12)
    np.testing.assert_allclose(calibrated.linearize(values).jacobian()[0][:, :6], plain.linearize(values).jacobian()[0],
                               rtol=1e-12, atol=1e-9)


def test_per_epm_fields_are_each_magnet_alone(scene, rig):
    s = scene
    p = np.asarray(s["pose"].translation())
    for field_model in field_models(rig).values():
        fields, gradients = per_epm_fields(p, s["epm_position"], s["epm_axis"], s["moment"], field_model)
        for j in range(2):
            alone = field_model(p, s["epm_position"][:, j:j + 1], s["epm_axis"][:, j:j + 1], s["moment"][j:j + 1])
            np.testing.assert_allclose(fields[:, j], alone[0], rtol=1e-13, atol=1e-20)
            np.testing.assert_allclose(gradients[:, j], alone[1], rtol=1e-13, atol=1e-18)


def run_smoother(recording, rig, self_calibrate, states_at=()):
    """Position errors (m) of the estimates after t = 4 s, and the calibration state at each time in ``states_at``.

    Both run without the fixed rig errors as a key (``estimate_rig_errors``), which a self-calibrating
    graph does not have: what is compared is the calibration keys alone."""
    settings = SmootherSettings(self_calibrate=self_calibrate, estimate_rig_errors=False)
    localizer = FixedLagLocalizer(rig, recording.epm_moment, settings=settings)
    errors, states, pending = [], {}, list(states_at)
    for i, sample in enumerate(recording.samples()):
        estimate = localizer.push(sample)
        if estimate is None:
            continue
        if estimate.t > 4.0:
            errors.append(np.linalg.norm(estimate.position - recording.truth_position[i]))
        if pending and estimate.t >= pending[0]:
            states[pending.pop(0)] = localizer.calibration_state()
    return np.array(errors), states


def test_smoother_follows_a_moment_step_and_a_hall_offset_step(rig):
    """Noise only: before the steps the estimate holds the truth, 35 s after them the new truth, each
    within 4 σ; the old value is then many σ away, so the estimate really moved."""
    rig = rig.assuming_errors("none")  # the drift is the rig's only error
    drift = RigDrift(moment_step=-0.01, hall_step=(30e-6, -10e-6, 5e-6), step_time=6.0)
    recording = simulate(SimulationSpec(seconds=42, seed=1, drift=drift), rig)
    _, states = run_smoother(recording, rig, True, states_at=(5.9, 41.5))
    before, after = states[5.9], states[41.5]
    hall_step = np.array(drift.hall_step)
    for state, offset, scale in ((before, np.zeros(3), np.ones(2)), (after, hall_step, np.full(2, 0.99))):
        assert np.all(np.abs(state.hall_offset - offset) < 4 * state.hall_offset_sigma), (state, offset)
        assert np.all(np.abs(state.moment_scale - scale) < 4 * state.moment_scale_sigma), (state, scale)
    assert np.linalg.norm(after.hall_offset / after.hall_offset_sigma) > 5
    assert np.all(np.abs(after.moment_scale - 1.0) > 10 * after.moment_scale_sigma)


@pytest.mark.parametrize("errors, seed", [("none", 2), ("realistic", 0), ("realistic", 3)])
def test_self_calibration_without_drift_keeps_the_pose(rig, errors, seed):
    """No drift: the median position error with the switch is within 0.1 mm (noise only: the price of five
    more unknowns) or 10 % (realistic errors, which the calibration partly absorbs) of the plain smoother's."""
    rig = rig.assuming_errors(errors)
    recording = simulate(SimulationSpec(seconds=16, seed=seed, errors=errors), rig)
    plain = np.median(run_smoother(recording, rig, False)[0])
    calibrated = np.median(run_smoother(recording, rig, True)[0])
    assert calibrated <= (plain + 1e-4 if errors == "none" else 1.1 * plain), (plain, calibrated)


def test_a_rig_without_the_section_refuses_self_calibration(tmp_path, rig):
    text = rig_file().read_text().split("[self_calibration]")[0]
    (tmp_path / "bare.toml").write_text(text)
    bare = load_rig(tmp_path / "bare.toml")
    assert bare.self_calibration is None
    with pytest.raises(ValueError, match=r"\[self_calibration\]"):
        FixedLagLocalizer(bare, np.full(2, 970.1), settings=SmootherSettings(self_calibrate=True))
    (tmp_path / "bad.toml").write_text(rig_file().read_text().replace("hall_offset_drift = 2.0e-6", "hall_offset_drift = -1"))
    with pytest.raises(RigFileError, match="hall_offset_drift"):
        load_rig(tmp_path / "bad.toml")


def test_self_calibration_refuses_norm_rows(rig):
    with pytest.raises(ValueError, match="stacked"):
        FixedLagLocalizer(rig, np.full(2, 970.1), settings=SmootherSettings(self_calibrate=True, with_norm=True))


def test_simulate_drift_options_reach_the_readings(tmp_path, rig):
    """Same seed with and without drift: readings differ by the Hall step after --drift-time only, and by the
    moment ramp in proportion to the field."""
    base, stepped, ramped = (tmp_path / f"{name}.h5" for name in ("base", "step", "ramp"))
    assert main(["simulate", str(base), "--seconds", "4", "--seed", "5"]) == 0
    assert main(["simulate", str(stepped), "--seconds", "4", "--seed", "5", "--hall-step", "30", "0", "-20",
                 "--drift-time", "1.5"]) == 0
    assert main(["simulate", str(ramped), "--seconds", "4", "--seed", "5", "--moment-drift", "-2", "--moment-step", "1"]) == 0
    base, stepped, ramped = (read_recording(p) for p in (base, stepped, ramped))
    difference = stepped.mag - base.mag
    lsb = rig.magnetometer.lsb
    assert np.all(np.abs(difference[base.t < 1.5]) == 0)
    np.testing.assert_allclose(difference[base.t >= 1.5], np.broadcast_to([30e-6, 0, -20e-6], difference[base.t >= 1.5].shape),
                               atol=lsb)
    assert stepped.attrs["drift_hall_step_x"] == pytest.approx(30e-6) and stepped.attrs["drift_step_time"] == 1.5
    factor = (1 - 0.02 * (base.t - base.t[0]) / (base.t[-1] - base.t[0])) * np.where(base.t >= 2.0, 1.01, 1.0)
    np.testing.assert_allclose(ramped.mag, factor[:, None] * base.mag, atol=2 * lsb)  # quantization
    assert main(["simulate", str(tmp_path / "x.h5"), "--drift-time", "1"]) == 2
    assert main(["simulate", str(tmp_path / "x.h5"), "--moment-step", "-100"]) == 2


def test_localize_self_calibrate_reports_the_calibration(tmp_path, capsys):
    recording = tmp_path / "rec.h5"
    assert main(["simulate", str(recording), "--seconds", "6", "--seed", "4", "--hall-step", "0", "25", "0"]) == 0
    capsys.readouterr()
    assert main(["localize", str(recording), "--method", "smoother", "--self-calibrate", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "self-calibration at t = " in out and "EPM moment scale − 1" in out
    assert main(["localize", str(recording), "--method", "ekf", "--self-calibrate"]) == 2
    assert "--self-calibrate applies to --method smoother only" in capsys.readouterr().err
    text = rig_file().read_text().split("[self_calibration]")[0]
    (tmp_path / "bare.toml").write_text(text)
    assert main(["localize", str(recording), "--self-calibrate", "--rig", str(tmp_path / "bare.toml")]) == 2
    assert "[self_calibration]" in capsys.readouterr().err


def test_rig_drift_refuses_bad_values():
    with pytest.raises(ValueError, match="hall_step"):
        RigDrift(hall_step=(1.0, 2.0))
    with pytest.raises(ValueError, match="moment_step"):
        RigDrift(moment_step=float("nan"))
    with pytest.raises(ValueError, match="step_time"):
        RigDrift(step_time=-1.0)
