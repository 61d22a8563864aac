"""Sensor calibration: Hall offset and gain matrix, accelerometer offset and scale, in a TOML file.

Hall sensor (sensor frame, T): ``reading = gain @ B_applied + offset`` fitted by linear
least squares from known applied fields; applied as ``B = gain⁻¹ (reading − offset)``.
Accelerometer (sensor frame, m/s²): ``reading = scale * a + offset`` per axis, fitted
from static poses, where ``|a| = |g|``: an algebraic fit of the axis-aligned ellipsoid,
refined by nonlinear least squares on ``|a| − |g|``; applied as
``a = (reading − offset) / scale``.

Both fits check their input before fitting and their answer after: fields within the
magnetometer's range and spread well above its noise, specific force near |g|, a gain,
scale and offset that a working sensor can have. Readings in other units (mT, gauss, g),
all zero, or from a dead sensor are refused with a message saying which check failed.
"""

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from magfg.core.rig import load_rig


# Plausibility bounds: a sensor outside them is miswired, or its data are in other units.
MIN_SPREAD_IN_NOISE = 10.0  # applied fields must span ≥ this × the Hall noise along every direction
HALL_GAIN_RANGE = (0.5, 2.0)  # singular values of the fitted Hall gain matrix
SINGULAR = 1e-6  # smallest / largest singular value below which a fitted gain is singular
STATIC_FORCE_RANGE = (0.5, 1.5)  # |reading| of a static accelerometer, in units of |g|
ACCEL_SCALE_RANGE = (0.9, 1.1)  # fitted accelerometer scale per axis
ACCEL_OFFSET_MAX = 0.1  # fitted accelerometer offset per axis, in units of |g|
GRAVITY_RANGE = (9.7, 9.9)  # m/s²: |g| on Earth's surface is 9.78–9.83


class CalibrationError(ValueError):
    """Calibration data that cannot be fitted, or a calibration file that cannot be read."""


@dataclass(frozen=True)
class MagCalibration:
    """Hall sensor model ``reading = gain @ B + offset_T`` (sensor frame)."""

    offset_T: np.ndarray  # (3,) T
    gain: np.ndarray  # (3, 3), dimensionless (gain and misalignment)
    rms_residual_T: float  # T, per component, of the fit
    samples: int

    def apply(self, reading_T):
        """Field (..., 3) T, sensor frame, from raw readings (..., 3) T."""
        centred = np.asarray(reading_T, dtype=float) - self.offset_T
        return np.linalg.solve(self.gain, centred[..., None])[..., 0]


@dataclass(frozen=True)
class AccelCalibration:
    """Accelerometer model ``reading = scale * a + offset_mps2`` per axis (sensor frame)."""

    offset_mps2: np.ndarray  # (3,) m/s²
    scale: np.ndarray  # (3,), dimensionless
    gravity_mps2: float  # |g| the fit assumed, m/s²
    rms_residual_mps2: float  # m/s², of |a| − |g| over the poses
    samples: int

    def apply(self, reading_mps2):
        """Specific force (..., 3) m/s², sensor frame, from raw readings (..., 3) m/s²."""
        return (np.asarray(reading_mps2, dtype=float) - self.offset_mps2) / self.scale


@dataclass(frozen=True)
class Calibration:
    mag: MagCalibration
    accel: AccelCalibration

    def apply_mag(self, reading_T):
        return self.mag.apply(reading_T)

    def apply_accel(self, reading_mps2):
        return self.accel.apply(reading_mps2)


def _points(array, name, min_rows):
    points = np.asarray(array, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CalibrationError(f"{name} must have shape (K, 3), got {points.shape}")
    if len(points) < min_rows:
        raise CalibrationError(f"{name}: need at least {min_rows} rows, got {len(points)}")
    if not np.all(np.isfinite(points)):
        raise CalibrationError(f"{name} holds non-finite values")
    return points


def _within_range(points, limit, unit, name):
    peak = float(np.max(np.abs(points)))
    if peak > limit:
        raise CalibrationError(f"{name} reach {peak:.3g}, beyond the sensor's ±{limit:g} {unit} range: "
                               f"are they in {unit}?")


def fit_mag(applied_T, reading_T, rig=None):
    """Least-squares Hall calibration from (K, 3) applied fields and (K, 3) readings, T, sensor frame."""
    sensor = (rig or load_rig()).magnetometer
    applied = _points(applied_T, "applied fields", 4)
    reading = _points(reading_T, "readings", 4)
    if len(applied) != len(reading):
        raise CalibrationError(f"{len(applied)} applied fields but {len(reading)} readings")
    _within_range(applied, sensor.range, "T", f"applied fields ({sensor.part})")
    _within_range(reading, sensor.range, "T", f"readings ({sensor.part})")
    spread = np.linalg.svd(applied - applied.mean(axis=0), compute_uv=False) / np.sqrt(len(applied))
    if spread[-1] <= 1e-9 * spread[0]:
        raise CalibrationError("applied fields do not span three dimensions: apply fields along all three axes")
    if spread[-1] < MIN_SPREAD_IN_NOISE * sensor.noise:
        raise CalibrationError(
            f"applied fields spread only {spread[-1] * 1e6:.3g} µT rms along their weakest direction, less than "
            f"{MIN_SPREAD_IN_NOISE:g} × the {sensor.part} noise ({sensor.noise * 1e6:g} µT): apply stronger fields "
            "(are they in tesla?)")
    design = np.column_stack([applied, np.ones(len(applied))])
    solution, *_ = np.linalg.lstsq(design, reading, rcond=None)
    residual = reading - design @ solution
    gain = solution[:3].T
    singular_values = np.linalg.svd(gain, compute_uv=False)
    if singular_values[-1] <= SINGULAR * singular_values[0]:
        raise CalibrationError("the fitted Hall gain is singular: the readings do not follow the applied fields "
                               "(a dead or stuck sensor, or mismatched pairs?)")
    if singular_values[-1] < HALL_GAIN_RANGE[0] or singular_values[0] > HALL_GAIN_RANGE[1]:
        raise CalibrationError(
            f"the fitted Hall gain has singular values {singular_values[-1]:.3g}..{singular_values[0]:.3g}, outside "
            f"{HALL_GAIN_RANGE[0]:g}..{HALL_GAIN_RANGE[1]:g} for a working sensor: are readings and applied fields "
            "in the same units?")
    return MagCalibration(
        offset_T=solution[3],
        gain=gain,
        rms_residual_T=float(np.sqrt(np.mean(residual**2))),
        samples=len(applied),
    )


def _check_static(readings, g, imu):
    _within_range(readings, imu.accel_range, "m/s²", f"static accelerometer readings ({imu.part})")
    ratio = np.linalg.norm(readings, axis=1) / g
    bad = (ratio < STATIC_FORCE_RANGE[0]) | (ratio > STATIC_FORCE_RANGE[1])
    if np.any(bad):
        first = int(np.argmax(bad))
        raise CalibrationError(
            f"{np.count_nonzero(bad)} of {len(readings)} static accelerometer readings have |a| outside "
            f"{STATIC_FORCE_RANGE[0]:g}..{STATIC_FORCE_RANGE[1]:g} × |g| = {g:g} m/s², first reading {first + 1} "
            f"with {ratio[first] * g:.3g} m/s²: a static sensor reads about |g| (are they in m/s², not g?)")


def _check_accel_fit(offset, scale, g):
    if np.any(scale < ACCEL_SCALE_RANGE[0]) or np.any(scale > ACCEL_SCALE_RANGE[1]):
        raise CalibrationError(f"the fitted accelerometer scale {np.round(scale, 4).tolist()} is outside "
                               f"{ACCEL_SCALE_RANGE[0]:g}..{ACCEL_SCALE_RANGE[1]:g} for a working sensor")
    if np.any(np.abs(offset) > ACCEL_OFFSET_MAX * g):
        raise CalibrationError(f"the fitted accelerometer offset {np.round(offset, 4).tolist()} m/s² exceeds "
                               f"{ACCEL_OFFSET_MAX:g} × |g| on some axis, implausible for a working sensor")


def fit_accel(readings_mps2, gravity_mps2=None, rig=None):
    """Per-axis offset and scale from (K, 3) static readings, m/s², sensor frame.

    The poses must show each axis both up and down (six-position or more); |g| defaults
    to the rig's gravity.
    """
    rig = rig or load_rig()
    readings = _points(readings_mps2, "static accelerometer readings", 6)
    g = float(np.linalg.norm(rig.gravity_world)) if gravity_mps2 is None else float(gravity_mps2)
    if not GRAVITY_RANGE[0] <= g <= GRAVITY_RANGE[1]:
        raise CalibrationError(f"|g| = {g:g} m/s² is not Earth's gravity ({GRAVITY_RANGE[0]:g}..{GRAVITY_RANGE[1]:g} m/s²)")
    _check_static(readings, g, rig.imu)
    # Algebraic fit: sum_i alpha_i r_i² + beta_i r_i = 1, alpha_i = 1 / (k s_i²), beta_i = -2 alpha_i b_i.
    design = np.column_stack([readings**2, readings])
    column_size = np.abs(design).max(axis=0)
    if np.any(column_size == 0) or np.linalg.matrix_rank(design / column_size) < 6:
        raise CalibrationError("static poses do not determine offset and scale: include each axis up and down")
    coefficients = np.linalg.lstsq(design, np.ones(len(readings)), rcond=None)[0]
    alpha, beta = coefficients[:3], coefficients[3:]
    if np.any(alpha <= 0):
        raise CalibrationError("static poses do not fit an ellipsoid: include each axis up and down")
    offset = -beta / (2 * alpha)
    k = g**2 / (1 + np.sum(alpha * offset**2))
    scale = 1 / np.sqrt(alpha * k)

    def residual(params):
        return np.linalg.norm((readings - params[:3]) / params[3:], axis=1) - g

    refined = least_squares(residual, np.concatenate([offset, scale]))
    _check_accel_fit(refined.x[:3], refined.x[3:], g)
    return AccelCalibration(
        offset_mps2=refined.x[:3],
        scale=refined.x[3:],
        gravity_mps2=g,
        rms_residual_mps2=float(np.sqrt(np.mean(refined.fun**2))),
        samples=len(readings),
    )


def _toml_value(value):
    array = np.asarray(value, dtype=float)
    if array.ndim == 0:
        return repr(float(array))
    return "[" + ", ".join(_toml_value(v) for v in array) + "]"


def save_calibration(path, cal):
    """Write ``cal`` to a small human-readable TOML file at ``path``."""
    m, a = cal.mag, cal.accel
    lines = [
        "# magfg sensor calibration. SI units, sensor frame.",
        "",
        "# Hall sensor: reading = gain @ B + offset_T, so B = gain^-1 (reading - offset_T).",
        "[mag]",
        f"offset_T = {_toml_value(m.offset_T)}",
        "gain = [",
        *(f"    {_toml_value(row)}," for row in m.gain),
        "]",
        f"rms_residual_T = {_toml_value(m.rms_residual_T)}",
        f"samples = {m.samples:d}",
        "",
        "# Accelerometer: reading = scale * a + offset_mps2 per axis, so a = (reading - offset_mps2) / scale.",
        "[accel]",
        f"offset_mps2 = {_toml_value(a.offset_mps2)}",
        f"scale = {_toml_value(a.scale)}",
        f"gravity_mps2 = {_toml_value(a.gravity_mps2)}",
        f"rms_residual_mps2 = {_toml_value(a.rms_residual_mps2)}",
        f"samples = {a.samples:d}",
        "",
    ]
    Path(path).write_text("\n".join(lines))


def _field(table, section, key, path, shape=()):
    if key not in table:
        raise CalibrationError(f"{path}: [{section}] has no '{key}'")
    try:
        value = np.array(table[key], dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: [{section}] {key} must be numbers, got {table[key]!r}") from None
    if value.shape != shape or not np.all(np.isfinite(value)):
        raise CalibrationError(f"{path}: [{section}] {key} must be finite with shape {shape}, got {table[key]!r}")
    return value


def _samples(table, section, path):
    value = table.get("samples")
    if not isinstance(value, int) or value < 1:
        raise CalibrationError(f"{path}: [{section}] samples must be a positive integer, got {value!r}")
    return value


def load_calibration(path):
    """Read a calibration written by :func:`save_calibration`; clear errors on malformed files."""
    try:
        raw = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from None
    for section in ("mag", "accel"):
        if not isinstance(raw.get(section), dict):
            raise CalibrationError(f"{path}: missing [{section}] section")
    m, a = raw["mag"], raw["accel"]
    mag = MagCalibration(
        offset_T=_field(m, "mag", "offset_T", path, (3,)),
        gain=_field(m, "mag", "gain", path, (3, 3)),
        rms_residual_T=float(_field(m, "mag", "rms_residual_T", path)),
        samples=_samples(m, "mag", path),
    )
    if np.linalg.cond(mag.gain) > 1e6:
        raise CalibrationError(f"{path}: [mag] gain is singular (condition number {np.linalg.cond(mag.gain):.3g})")
    accel = AccelCalibration(
        offset_mps2=_field(a, "accel", "offset_mps2", path, (3,)),
        scale=_field(a, "accel", "scale", path, (3,)),
        gravity_mps2=float(_field(a, "accel", "gravity_mps2", path)),
        rms_residual_mps2=float(_field(a, "accel", "rms_residual_mps2", path)),
        samples=_samples(a, "accel", path),
    )
    if np.any(accel.scale <= 0):
        raise CalibrationError(f"{path}: [accel] scale must be positive, got {accel.scale.tolist()}")
    return Calibration(mag=mag, accel=accel)
