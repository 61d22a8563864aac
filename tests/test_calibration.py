"""Calibration fits recover known sensor errors; the TOML file round-trips; bad input fails clearly."""

import argparse

import numpy as np
import pytest

from magfg.calibration.sensors import (
    AccelCalibration,
    Calibration,
    CalibrationError,
    MagCalibration,
    fit_accel,
    fit_mag,
    load_calibration,
    save_calibration,
)
from magfg.cli import main
from magfg.commands import calibrate


def unit_vectors(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def hall_pairs(rng, rig, n=300):
    """Known gain matrix (gain + misalignment at the rig's budget, magnified) and offset."""
    budget = rig.error_budget("realistic")
    gain = np.diag(1 + rng.normal(0, 10 * budget.hall_gain, 3)) + rng.normal(0, 10 * budget.hall_misalignment, (3, 3))
    offset = rng.normal(0, 10 * budget.hall_offset, 3)
    applied = 5e-3 * unit_vectors(rng, n) * rng.uniform(0.5, 1.0, (n, 1))
    reading = applied @ gain.T + offset + rng.normal(0, rig.magnetometer.noise, (n, 3))
    return gain, offset, applied, reading


def static_poses(rng, g, scale, offset, noise, n_extra=30):
    directions = np.vstack([np.eye(3), -np.eye(3), unit_vectors(rng, n_extra)])
    return scale * g * directions + offset + rng.normal(0, noise, directions.shape)


def test_mag_fit_recovers_gain_matrix_and_offset(rng, rig):
    gain, offset, applied, reading = hall_pairs(rng, rig)
    cal = fit_mag(applied, reading)
    # noise / (field * sqrt(n)) is ~2e-5 relative here; allow a few sigma
    assert np.abs(cal.gain - gain).max() < 2e-4
    assert np.abs(cal.offset_T - offset).max() < 1e-6
    assert cal.rms_residual_T == pytest.approx(rig.magnetometer.noise, rel=0.1)
    recovered = cal.apply(reading)
    assert np.sqrt(np.mean((recovered - applied) ** 2)) < 1.2 * rig.magnetometer.noise
    assert np.sqrt(np.mean((reading - applied) ** 2)) > 3 * rig.magnetometer.noise  # the errors were real


def test_mag_fit_refuses_fields_along_one_axis(rng):
    applied = np.outer(np.linspace(-5e-3, 5e-3, 20), [0, 0, 1])
    with pytest.raises(CalibrationError, match="span three dimensions"):
        fit_mag(applied, applied)


def test_accel_fit_recovers_offset_and_scale(rng, rig):
    g = float(np.linalg.norm(rig.gravity_world))
    scale, offset = np.array([1.012, 0.994, 1.004]), np.array([0.06, -0.04, 0.11])
    readings = static_poses(rng, g, scale, offset, noise=rig.imu.accel_noise)
    cal = fit_accel(readings)
    assert cal.gravity_mps2 == g
    assert np.abs(cal.offset_mps2 - offset).max() < 5e-3
    assert np.abs(cal.scale - scale).max() < 5e-4
    corrected = np.linalg.norm(cal.apply(readings), axis=1)
    assert np.sqrt(np.mean((corrected - g) ** 2)) < 1.5 * rig.imu.accel_noise


def test_six_position_calibration_is_exact_without_noise(rng):
    scale, offset = np.array([0.98, 1.03, 1.001]), np.array([-0.2, 0.15, 0.05])
    readings = static_poses(rng, 9.80665, scale, offset, noise=0.0, n_extra=0)
    cal = fit_accel(readings, gravity_mps2=9.80665)
    assert np.allclose(cal.scale, scale, atol=1e-9) and np.allclose(cal.offset_mps2, offset, atol=1e-8)


def test_accel_fit_refuses_poses_that_do_not_turn_every_axis():
    readings = np.array([[0.0, 0.0, 9.81], [0.1, 0.0, 9.8], [0.0, 0.1, 9.8], [0.1, 0.1, 9.79]] * 3)
    with pytest.raises(CalibrationError, match="each axis up and down"):
        fit_accel(readings)


def example_calibration(rng):
    mag = MagCalibration(rng.normal(0, 1e-5, 3), np.eye(3) + rng.normal(0, 1e-3, (3, 3)), 3.1e-6, 120)
    accel = AccelCalibration(rng.normal(0, 0.05, 3), 1 + rng.normal(0, 0.01, 3), 9.81, 4.4e-3, 36)
    return Calibration(mag, accel)


def test_calibration_file_round_trips_exactly(rng, tmp_path):
    cal = example_calibration(rng)
    path = tmp_path / "cal.toml"
    save_calibration(path, cal)
    text = path.read_text()
    assert "[mag]" in text and "[accel]" in text and "offset_T" in text
    back = load_calibration(path)
    assert np.array_equal(back.mag.gain, cal.mag.gain) and np.array_equal(back.mag.offset_T, cal.mag.offset_T)
    assert np.array_equal(back.accel.scale, cal.accel.scale)
    assert np.array_equal(back.accel.offset_mps2, cal.accel.offset_mps2)
    assert (back.mag.samples, back.accel.samples, back.accel.gravity_mps2) == (120, 36, 9.81)
    reading = rng.normal(0, 1e-3, (4, 3))
    assert np.allclose(back.apply_mag(reading), np.linalg.solve(cal.mag.gain, (reading - cal.mag.offset_T).T).T)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("[accel]", "[acel]"), r"missing \[accel\] section"),
        (lambda t: t.replace("offset_T = [", "offset_T = [1.0, "), r"\[mag\] offset_T must be finite with shape \(3,\)"),
        (lambda t: t.replace("samples = 120", 'samples = "many"'), "samples must be a positive integer"),
        (lambda t: t.replace("scale = [", "scale = [-1.0, "), "scale"),
        (lambda t: t + "\n[mag\n", "not valid TOML"),
        (lambda t: t.replace("gravity_mps2", "g"), r"\[accel\] has no 'gravity_mps2'"),
    ],
)
def test_malformed_files_fail_with_a_clear_message(rng, tmp_path, edit, message):
    path = tmp_path / "cal.toml"
    save_calibration(path, example_calibration(rng))
    path.write_text(edit(path.read_text()))
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)


def test_singular_gain_is_refused(rng, tmp_path):
    cal = example_calibration(rng)
    singular = Calibration(MagCalibration(cal.mag.offset_T, np.ones((3, 3)), 1e-6, 10), cal.accel)
    save_calibration(tmp_path / "cal.toml", singular)
    with pytest.raises(CalibrationError, match="singular"):
        load_calibration(tmp_path / "cal.toml")


def write_csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in rows) + "\n")


def test_calibrate_command_fits_both_sensors_into_one_file(rng, rig, tmp_path, capsys):
    gain, offset, applied, reading = hall_pairs(rng, rig)
    g = float(np.linalg.norm(rig.gravity_world))
    scale, accel_offset = np.array([1.01, 0.99, 1.0]), np.array([0.05, 0.0, -0.05])
    static = static_poses(rng, g, scale, accel_offset, noise=rig.imu.accel_noise)
    write_csv(tmp_path / "pairs.csv", calibrate.MAG_COLUMNS, np.hstack([applied, reading]))
    write_csv(tmp_path / "static.csv", calibrate.ACCEL_COLUMNS, static)
    parser = argparse.ArgumentParser()
    calibrate.configure(parser)
    args = parser.parse_args(
        ["--mag-pairs", str(tmp_path / "pairs.csv"), "--accel-static", str(tmp_path / "static.csv"),
         "--out", str(tmp_path / "cal.toml")]
    )
    assert calibrate.run(args) == 0
    cal = load_calibration(tmp_path / "cal.toml")
    assert np.abs(cal.mag.gain - gain).max() < 2e-4 and np.abs(cal.accel.scale - scale).max() < 5e-4
    assert "wrote" in capsys.readouterr().out


def test_calibrate_command_names_missing_columns(tmp_path):
    write_csv(tmp_path / "pairs.csv", ("bx", "by", "bz"), [[0, 0, 0]])
    with pytest.raises(ValueError, match="missing column"):
        calibrate.read_columns(tmp_path / "pairs.csv", calibrate.MAG_COLUMNS)


def unit_mistakes(rng, rig):
    """Hall pairs and static readings of a good sensor, and the same data in the wrong units."""
    _, _, applied, reading = hall_pairs(rng, rig)
    g = float(np.linalg.norm(rig.gravity_world))
    static = static_poses(rng, g, np.array([1.01, 0.99, 1.0]), np.array([0.05, 0.0, -0.05]), rig.imu.accel_noise)
    return applied, reading, static


@pytest.mark.parametrize(
    "scale_applied, scale_reading, message",
    [
        (1e3, 1e3, r"applied fields \(MLX90395\) reach .*beyond the sensor's ±0.05 T range: are they in T\?"),  # mT
        (1e4, 1e4, r"beyond the sensor's ±0.05 T range"),  # gauss
        (1e30, 1e30, r"beyond the sensor's ±0.05 T range"),
        (1.0, 0.0, r"fitted Hall gain is singular"),  # a dead sensor reading zero
        (1.0, 3.0, r"has singular values 2\.\d+\.\.3\.\d+, outside 0\.5\.\.2"),  # readings in other units than fields
        (1e-3, 1e-3, r"spread only .* µT rms along their weakest direction"),  # fields in kT, or far too weak
    ],
)
def test_mag_fit_refuses_wrong_units_and_implausible_gains(rng, rig, scale_applied, scale_reading, message):
    applied, reading, _ = unit_mistakes(rng, rig)
    fit_mag(applied, reading)  # the same data in tesla fit
    with pytest.raises(CalibrationError, match=message):
        fit_mag(applied * scale_applied, reading * scale_reading)


@pytest.mark.parametrize(
    "transform, message",
    [
        (lambda r, g: r / g, r"36 of 36 static accelerometer readings have \|a\| outside 0.5\.\.1.5 × \|g\|"),  # in g
        (lambda r, g: 0 * r, r"first reading 1 with 0 m/s²"),  # all zero
        (lambda r, g: 1e30 * r, r"beyond the sensor's ±19.6133 m/s² range"),
        (lambda r, g: 1.3 * r, r"fitted accelerometer scale \[1.3\d*, 1.2\d*, 1.3\d*\] is outside 0.9\.\.1.1"),
        (lambda r, g: r + [1.5, 0.0, 0.0], r"fitted accelerometer offset \[1.5\d*, .*exceeds 0.1 × \|g\|"),
    ],
)
def test_accel_fit_refuses_wrong_units_and_implausible_fits(rng, rig, transform, message):
    _, _, static = unit_mistakes(rng, rig)
    g = float(np.linalg.norm(rig.gravity_world))
    fit_accel(static)  # the same data in m/s² fit
    with pytest.raises(CalibrationError, match=message):
        fit_accel(transform(static, g))


def test_accel_fit_refuses_a_gravity_that_is_not_earths(rng, rig):
    _, _, static = unit_mistakes(rng, rig)
    with pytest.raises(CalibrationError, match=r"\|g\| = 1 m/s² is not Earth's gravity"):
        fit_accel(static, gravity_mps2=1.0)


def test_accel_fit_refuses_poses_that_never_turn_an_axis(rig):
    """Readings in the y-z plane only: the x offset and scale are not determined (no NaN, a clear error)."""
    angle = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    readings = 9.81 * np.column_stack([np.zeros(12), np.cos(angle), np.sin(angle)])
    with pytest.raises(CalibrationError, match="do not determine offset and scale"):
        fit_accel(readings)


def test_calibrate_command_reads_csvs_with_a_byte_order_mark(rng, rig, tmp_path):
    applied, reading, static = unit_mistakes(rng, rig)
    write_csv(tmp_path / "pairs.csv", calibrate.MAG_COLUMNS, np.hstack([applied, reading]))
    write_csv(tmp_path / "static.csv", calibrate.ACCEL_COLUMNS, static)
    for name in ("pairs.csv", "static.csv"):
        path = tmp_path / name
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    pairs = calibrate.read_columns(tmp_path / "pairs.csv", calibrate.MAG_COLUMNS)
    np.testing.assert_allclose(pairs, np.hstack([applied, reading]), rtol=1e-15)
    assert main(["calibrate", "--mag-pairs", str(tmp_path / "pairs.csv"), "--accel-static", str(tmp_path / "static.csv"),
                 "--out", str(tmp_path / "cal.toml")]) == 0
    assert load_calibration(tmp_path / "cal.toml").accel.samples == len(static)


def test_calibrate_command_writes_nothing_from_readings_in_millitesla(rng, rig, tmp_path, capsys):
    applied, reading, static = unit_mistakes(rng, rig)
    write_csv(tmp_path / "pairs.csv", calibrate.MAG_COLUMNS, 1e3 * np.hstack([applied, reading]))
    write_csv(tmp_path / "static.csv", calibrate.ACCEL_COLUMNS, static)
    assert main(["calibrate", "--mag-pairs", str(tmp_path / "pairs.csv"), "--accel-static", str(tmp_path / "static.csv"),
                 "--out", str(tmp_path / "cal.toml")]) == 2
    assert "beyond the sensor's ±0.05 T range" in capsys.readouterr().err
    assert not (tmp_path / "cal.toml").exists()
