"""Rig calibration from a session (``magfg calibrate --rig-session``), the rig file's [calibration],
and the estimators seeing the calibrated rig."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2 as chi_square

from factors.lie import so3_exp, so3_log
from magfg.core.rig_calibration import RigCalibration
from magfg.calibration.rig_session import (CalibrationRefused, Segment, _Model, _quaternion_matrices, calibrate_rig,
                                           parameter_vector)
from magfg.cli import main
from magfg.core.rig import RigFileError, load_rig, rig_file
from magfg.estimators.batch import batch_refine
from magfg.estimators.online import make_online_estimator
from magfg.io.estimates import read_estimates_csv
from magfg.io.recording import read_recording, write_recording
from magfg.io.rig_file import calibration_section, with_calibration
from magfg.sim.sensor_model import draw_errors, read_sensors
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate

PARAMETERS = 29  # m = 2: 2 × (3 offset + 3 axis rotation + 1 scale) + 9 Hall matrix + 3 Hall offset + 3 accel bias


def session(rig_seed, seconds=12.0, poses=8, seed=None):
    return simulate(SimulationSpec(seconds=seconds, errors="realistic", rig_seed=rig_seed,
                                   seed=700 + rig_seed if seed is None else seed, motion=MotionSpec("poses", poses=poses)))


def normalized_chi2(result, recording):
    """χ² of the calibration's errors against the simulation's true rig, in its posterior covariance."""
    truth = recording.truth_rig
    error = parameter_vector(result.calibration, result.axis_rotation_vectors) - parameter_vector(
        truth, so3_log(truth.epm_axis_rotation))
    return float(error @ np.linalg.solve(result.covariance, error))


def consistent(total, dof):
    """χ² within the central 99.8 % of its distribution."""
    return chi_square.ppf(0.001, dof) < total < chi_square.ppf(0.999, dof)


def test_tracked_calibration_recovers_the_rig_within_its_posterior_sigma(rig):
    seeds = (1, 2, 3, 4)
    results = [(calibrate_rig([rec], rig), rec) for rec in (session(s) for s in seeds)]
    total = sum(normalized_chi2(result, rec) for result, rec in results)
    assert consistent(total, PARAMETERS * len(seeds)), total
    for result, rec in results:
        # Far better than the prior where the data determine it: registration to tens of µm (prior 0.5 mm).
        offset_error = result.calibration.epm_position - rec.truth_rig.epm_position
        offset_sigma = np.array([p.sigma for p in result.parameters if "offset" in p.name and "EPM" in p.name])
        assert np.all(offset_sigma < 0.02) and np.abs(offset_error).max() < 5 * offset_sigma.max() * 1e-3  # mm, m
        assert result.determined_directions == PARAMETERS - 1  # all but the common Hall-gain/moment scale
        assert {"Hall matrix (1,1) − I", "Hall matrix (2,2) − I", "Hall matrix (3,3) − I"} == set(result.undetermined)
        assert result.field_relative_error < 1e-3  # the model is exact here: residuals are noise


def test_self_calibration_recovers_the_rig_from_eight_poses_and_refuses_two(rig):
    rec = session(5, seconds=16.0)
    untracked = replace(rec, truth_position=None, truth_orientation=None)
    result = calibrate_rig([untracked], rig, poses=8)
    assert consistent(normalized_chi2(result, rec), PARAMETERS)
    # The common shift of both EPM centres (the poses shift with it) stays at its prior.
    assert all(f"EPM {j} offset {a}" in result.undetermined for j in (1, 2) for a in "xyz")
    two = replace(session(5, seconds=8.0, poses=2), truth_position=None, truth_orientation=None)
    with pytest.raises(CalibrationRefused, match="at least 3 static poses"):
        calibrate_rig([two], rig, poses=2)
    with pytest.raises(CalibrationRefused, match="cannot be found from its data|no rig calibration explains"):
        calibrate_rig([two], rig, poses=3)  # not the tour's pose count: the middle "pose" straddles two


def frozen_epms(rig):
    """One static pose, EPMs frozen at their first configuration: three field numbers, repeated."""
    rec = simulate(SimulationSpec(seconds=4.0, errors="realistic", rig_seed=1, seed=3))
    position, axis = (np.broadcast_to(x[:1], x.shape).copy() for x in (rec.epm_position, rec.epm_axis))
    readings = read_sensors(rig, _quaternion_matrices(rec.truth_orientation), rec.truth_position, position, axis,
                            rec.epm_moment, rec.truth_rig, np.random.default_rng(0))
    return replace(rec, epm_position=position, epm_axis=axis, **readings)


def test_a_session_that_cannot_determine_the_rig_is_refused_saying_how_many_poses(rig):
    with pytest.raises(CalibrationRefused, match=r"determines \d+ of the 29 .* from 1 pose\(s\).*"
                                                 r"at least \d+ poses like these would be needed"):
        calibrate_rig([frozen_epms(rig)], rig)
    short = session(1, seconds=0.4, poses=1)  # 20 samples for 29 parameters
    with pytest.raises(CalibrationRefused, match="fewer than the 29 rig parameters"):
        calibrate_rig([short], rig)


def test_field_jacobians_match_central_differences(rig):
    """Every analytic Jacobian of the field residuals (the axis rotation's included) against a central
    difference on the parameter's own retraction, to 1e-6 relative."""
    rec = session(2, seconds=1.0, poses=1)
    rng = np.random.default_rng(4)
    cal = draw_errors(rig.error_budget("realistic"), 2, rng)
    R = _quaternion_matrices(rec.truth_orientation)
    segment = Segment(rec.mag, rec.epm_position, rec.epm_axis, rec.accel, rec.gravity, R, rec.truth_position, R)
    model = _Model(rig, rec.epm_moment)
    state = (cal.epm_position, cal.epm_axis_rotation, cal.moment_scale, cal.hall_matrix, cal.hall_offset, cal.accel_bias)
    pose = gtsam.Pose3(gtsam.Rot3(R[0]), rec.truth_position[0])
    for unknown_pose in (None, pose):
        _, J = model.field_residuals(segment, state, unknown_pose, jacobians=True)

        def residual(s, p=unknown_pose):
            return model.field_residuals(segment, s, p)[0]

        checks = []
        for j in range(2):
            for name, index, step in (("offset", 0, 1e-6), ("scale", 2, 1e-6), ("axis", 1, 1e-6)):
                numeric = []
                for k in range(1 if name == "scale" else 3):
                    shifted = [list(map(np.copy, state)), list(map(np.copy, state))]
                    for sign, s in zip((1, -1), shifted):
                        if name == "axis":
                            s[1][j] = s[1][j] @ so3_exp(sign * step * np.eye(3)[k])
                        elif name == "scale":
                            s[2][j] += sign * step
                        else:
                            s[0][j][k] += sign * step
                    numeric.append((residual(tuple(shifted[0])) - residual(tuple(shifted[1]))) / (2 * step))
                checks.append((J[name][j], np.array(numeric).T))
        if unknown_pose is not None:
            numeric = [(residual(state, pose.retract(1e-6 * e)) - residual(state, pose.retract(-1e-6 * e))) / 2e-6
                       for e in np.eye(6)]
            checks.append((J["pose"], np.array(numeric).T))
        for analytic, numeric in checks:
            assert np.abs(analytic - numeric).max() <= 1e-6 * np.abs(numeric).max()


@pytest.fixture(scope="module")
def calibrated_rig_file(tmp_path_factory):
    """A tracked 8-pose session of rig seed 6, calibrated by the command line."""
    folder = tmp_path_factory.mktemp("rigcal")
    cal_path, out = folder / "cal.h5", folder / "cal_rig.toml"
    write_recording(cal_path, session(6))
    assert main(["calibrate", "--rig-session", str(cal_path), "--out", str(out), "--rig", str(rig_file()),
                 "--budget", "realistic"]) == 0
    return cal_path, out


def test_the_written_rig_file_round_trips_the_calibration_exactly(calibrated_rig_file, rig):
    cal_path, out = calibrated_rig_file
    result = calibrate_rig([read_recording(cal_path)], rig)
    loaded = load_rig(out)
    for name in ("epm_position", "epm_axis_rotation", "moment_scale", "hall_matrix", "hall_offset", "accel_bias"):
        assert np.array_equal(getattr(loaded.calibration, name), getattr(result.calibration, name)), name
    assert loaded.calibration_field_relative_error == result.field_relative_error
    assert str(cal_path.resolve()) in out.read_text()
    # Everything else is the input rig file's; calibrating again replaces the section.
    assert out.read_text().startswith(rig_file().read_text().rstrip("\n"))
    again = with_calibration(out.read_text(), calibration_section(result.calibration, 0.5))
    headers = [line.split("#")[0].strip() for line in again.splitlines()]
    assert headers.count("[calibration]") == 1 and headers.count("[[calibration.epm]]") == 2
    assert again.startswith(rig_file().read_text().rstrip("\n"))


def test_localizing_with_the_calibrated_rig_beats_the_nominal_rig(calibrated_rig_file, tmp_path):
    _, rig_path = calibrated_rig_file
    rec = tmp_path / "new.h5"
    assert main(["simulate", str(rec), "--seconds", "6", "--errors", "realistic", "--rig-seed", "6", "--seed", "77"]) == 0
    truth = read_recording(rec).truth_position[-1]
    errors = {}
    for name, extra in (("nominal", []), ("calibrated", ["--rig", str(rig_path)])):
        out = tmp_path / f"{name}.csv"
        assert main(["localize", str(rec), "--method", "batch", "--static", "--quiet", "--out", str(out), *extra]) == 0
        errors[name] = np.linalg.norm(read_estimates_csv(out)[1][-1] - truth)
    assert errors["calibrated"] < 0.2 * errors["nominal"], errors


def test_the_oracle_rig_and_a_calibration_for_another_epm_count(rig):
    rec = simulate(SimulationSpec(seconds=4.0, errors="realistic", rig_seed=3, seed=8))
    oracle = rig.with_calibration(rec.truth_rig)
    nominal_error, oracle_error = (
        np.linalg.norm(batch_refine(rec, r, static=True).estimates[-1].position - rec.truth_position[-1])
        for r in (rig, oracle))
    assert oracle_error < 0.1 * nominal_error
    three = rig.with_calibration(draw_errors(rig.error_budget("realistic"), 3, np.random.default_rng(1)))
    with pytest.raises(ValueError, match="calibration is for 3 EPM"):
        batch_refine(rec, three, static=True)
    with pytest.raises(ValueError, match="calibration is for 3 EPM"):
        make_online_estimator("smoother", three, rec.epm_moment)


def test_the_online_estimators_see_the_calibrated_samples(rig):
    """The smoother with the oracle rig on raw readings ends where it ends with the nominal rig on
    readings corrected by hand."""
    from magfg.estimators.calibrated import corrected_recording
    from magfg.estimators.online import run_online

    rec = simulate(SimulationSpec(seconds=3.0, errors="realistic", rig_seed=4, seed=9))
    corrected = corrected_recording(rec, rec.truth_rig)
    by_rig = run_online(make_online_estimator("smoother", rig.with_calibration(rec.truth_rig), rec.epm_moment), rec,
                        progress=False)
    exact = rig.with_calibration(RigCalibration.identity(rec.n_epms))  # the same field noise as the oracle's
    by_hand = run_online(make_online_estimator("smoother", exact, corrected.epm_moment), corrected, progress=False)
    assert len(by_rig) == len(by_hand)
    assert np.allclose(by_rig[-1].position, by_hand[-1].position, atol=1e-9)


def test_bad_calibration_sections_are_refused_naming_the_entry(tmp_path, rig):
    good = calibration_section(draw_errors(rig.error_budget("realistic"), 2, np.random.default_rng(2)), 0.001)
    base = rig_file().read_text()
    cases = [(good.replace("hall_offset", "hall_ofset"), "unknown entry hall_ofset"),
             ("\n".join(line for line in good.splitlines() if not line.startswith("accel_bias")), "lacks entry 'accel_bias'"),
             (good.replace("moment_scale = ", "moment_scale = -", 1), "moment_scale must be positive"),
             (good.replace("field_relative_error = ", "field_relative_error = -", 1), "field_relative_error must be"),
             (good.replace("axis_rotation = [", "axis_rotation = [0.0, ", 1), r"\[\[calibration.epm\]\] 1 axis_rotation must be 3 numbers")]
    for k, (section, message) in enumerate(cases):
        path = tmp_path / f"bad{k}.toml"
        path.write_text(with_calibration(base, section))
        with pytest.raises(RigFileError, match=message):
            load_rig(path)
    assert load_rig(rig_file()).calibration is None


def test_calibrate_mode_errors_are_clear(tmp_path, capsys):
    rec = tmp_path / "r.h5"
    cases = [
        (["calibrate", "--rig-session", str(rec), "--mag-pairs", "p.csv", "--out", str(tmp_path / "o.toml")],
         "--mag-pairs calibrate the sensors from bench data, --rig-session the whole rig from recordings: choose one"),
        (["calibrate", "--mag-pairs", "p.csv", "--accel-static", "s.csv", "--poses", "3", "--out", "o.toml"],
         "--poses applies to --rig-session only"),
        (["calibrate", "--out", "o.toml"], "give --mag-pairs and --accel-static"),
        (["calibrate", "--rig-session", str(rec), "--out", str(rec)], "is also an input"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    write_recording(rec, replace(session(1, seconds=2.0, poses=2), truth_position=None, truth_orientation=None))
    assert main(["calibrate", "--rig-session", str(rec), "--out", str(tmp_path / "o.toml")]) == 2
    assert "no truth/ poses: give the tour's pose count (--poses K)" in capsys.readouterr().err
    assert main(["calibrate", "--rig-session", str(rec), "--out", str(tmp_path / "o.toml"), "--budget", "none"]) == 2
    assert "gives no prior σ" in capsys.readouterr().err
