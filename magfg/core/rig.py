"""The rig description (data/rig.toml) as typed, read-only objects.

Every physical constant magfg uses — workspace, EPMs, sensor ranges, noise, the paper's
EKF covariances, error budgets — is read from that file; code holds no copies.
"""

import tomllib
from dataclasses import dataclass, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from factors.field_model import FIELD_MODELS, make_field_model
from factors.lie import so3_exp
from magfg.core.rig_calibration import RigCalibration


@dataclass(frozen=True)
class EPMMotionLimits:
    """Bounds on a random EPM path (an arm at 30 % speed)."""

    max_speed: float  # m/s
    max_acceleration: float  # m/s²
    max_angular_speed: float  # rad/s
    max_angular_acceleration: float  # rad/s²


@dataclass(frozen=True)
class EPMSpec:
    """External permanent magnets: moment, size and the planes they move on."""

    moment: float  # A·m²
    field_model: str  # "cylinder" (exact) or "dipole" (the paper's point dipole)
    diameter: float  # m
    length: float  # m
    plane_offset: float  # m outside the workspace face
    plane_half_side: float  # m
    faces: np.ndarray  # (6, 3) outward face normals, world frame, EPM j uses faces[j - 1]
    motion: EPMMotionLimits


@dataclass(frozen=True)
class IMUSpec:
    """The LSM6DS3: ranges, LSBs, white-noise densities, gyro turn-on bias, bias random walks."""

    part: str
    accel_range: float  # m/s²
    accel_lsb: float  # m/s² per LSB
    gyro_range: float  # rad/s
    gyro_lsb: float  # rad/s per LSB
    accel_noise_density: float  # m/s²/√Hz
    gyro_noise_density: float  # rad/s/√Hz
    noise_bandwidth: float  # Hz
    gyro_turn_on_bias: float  # rad/s, bound of the per-power-up offset per axis
    gyro_bias_random_walk: float  # rad/s/√s
    accel_bias_random_walk: float  # m/s²/√s

    @property
    def accel_noise(self):
        """m/s² standard deviation per sample and axis: density × √bandwidth."""
        return self.accel_noise_density * np.sqrt(self.noise_bandwidth)

    @property
    def gyro_noise(self):
        """rad/s standard deviation per sample and axis: density × √bandwidth."""
        return self.gyro_noise_density * np.sqrt(self.noise_bandwidth)


@dataclass(frozen=True)
class MagnetometerSpec:
    part: str
    range: float  # T
    lsb: float  # T per LSB
    noise: float  # T standard deviation


@dataclass(frozen=True)
class EKFParams:
    """The paper's Table I, by name (variances, SI units)."""

    p0_position: float
    p0_orientation: float
    qn_position: float
    qn_orientation: float
    r_field_norm: float
    r_field: np.ndarray  # (3,) sensor x, y, z
    r_gravity: float


@dataclass(frozen=True)
class ErrorBudget:
    """Standard deviations of fixed errors the estimator does not model (see rig.toml)."""

    name: str
    epm_position: float  # m
    epm_axis: float  # rad
    moment_spread: float  # relative
    hall_gain: float  # relative
    hall_offset: float  # T
    hall_misalignment: float  # rad
    accel_bias: float  # m/s²


@dataclass(frozen=True)
class FactorGraphNoise:
    """What the factor graph's field noise allows for beyond the sensor (rig.toml [factor_graph])."""

    model_relative_error: dict  # field model name -> per-axis σ of its error, relative to |B|
    assumed_errors: str  # the error budget that stands for an uncalibrated rig's unknown errors


@dataclass(frozen=True)
class RobotLimits:
    """How fast the localized robot can move (rig.toml [robot])."""

    max_speed: float  # m/s
    max_angular_speed: float  # rad/s
    max_acceleration: float = 0.1  # m/s²: what the accelerometer may read beside gravity while it moves
    rest_speed: float = 0.002  # m/s: the fastest steady drift the IMU's rest test cannot tell from rest


@dataclass(frozen=True)
class SelfCalibrationParams:
    """Priors and random-walk densities of the self-calibrating smoother (rig.toml [self_calibration])."""

    moment_scale_prior: float  # relative σ of each EPM's moment scale at the start
    hall_offset_prior: float  # T, σ per sensor axis of the Hall offset at the start
    moment_scale_drift: float  # per √s, random walk of each moment scale
    hall_offset_drift: float  # T/√s, random walk of the Hall offset per axis

    def __post_init__(self):
        for name, value in vars(self).items():
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"[self_calibration] {name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Rig:
    workspace_side: float  # m, cube centred on the world origin
    epm: EPMSpec
    rate: float  # Hz
    block: int  # samples per EKF update
    gravity_world: np.ndarray  # (3,) m/s², world frame
    imu: IMUSpec
    magnetometer: MagnetometerSpec
    ekf: EKFParams
    error_budgets: dict  # name -> ErrorBudget
    factor_graph: FactorGraphNoise
    robot: RobotLimits
    self_calibration: SelfCalibrationParams | None  # None: the rig file has no [self_calibration]
    calibration: RigCalibration | None = None  # [calibration]: what the estimators undo (None: nominal rig)
    # [calibration] field_relative_error: the calibration's residual relative field error, per
    # axis (None without a [calibration] section: the error budget ``factor_graph.assumed_errors`` applies)
    calibration_field_relative_error: float | None = None

    @property
    def up_world(self):
        """Unit up direction (3,), world frame: −g/|g|."""
        return -self.gravity_world / np.linalg.norm(self.gravity_world)

    @property
    def field_model(self):
        """The EPMs' world-frame field model the estimators use (``factors.field_model``); an
        optimizer's trial point inside a magnet gets the dipole's field (``CylinderField``)."""
        return _field_model(self.epm.field_model, self.epm.diameter / 2.0, self.epm.length, "dipole")

    @property
    def true_field_model(self):
        """The same model refusing points inside a magnet: the physics a simulator draws from."""
        return _field_model(self.epm.field_model, self.epm.diameter / 2.0, self.epm.length, "raise")

    def with_field_model(self, name):
        """This rig with the EPMs' field model replaced by ``name`` ("cylinder" or "dipole")."""
        if name not in FIELD_MODELS:
            raise ValueError(f"unknown field model {name!r}; choose one of {', '.join(FIELD_MODELS)}")
        return replace(self, epm=replace(self.epm, field_model=name))

    def with_calibration(self, calibration, field_relative_error=0.0):
        """This rig with ``calibration`` (a ``RigCalibration``, or None for the nominal rig) as its
        [calibration], leaving ``field_relative_error`` of the field unexplained (default 0: exact,
        e.g. a simulation's true rig errors handed to the estimators, an oracle)."""
        return replace(self, calibration=calibration,
                       calibration_field_relative_error=None if calibration is None else float(field_relative_error))

    def assuming_errors(self, name):
        """This rig with its uncalibrated errors assumed to be those of budget ``name`` (e.g. "none":
        a simulated ideal rig, whose field noise is then the sensor's alone with an exact model)."""
        self.error_budget(name)
        return replace(self, factor_graph=replace(self.factor_graph, assumed_errors=name))

    def plane_frames(self, n_epms):
        """Centre (m, 3) and in-plane unit axes (m, 2, 3) of each of ``n_epms`` EPMs' motion planes, world frame."""
        if not 1 <= n_epms <= len(self.epm.faces):
            raise ValueError(f"the rig defines planes for 1..{len(self.epm.faces)} EPMs, got {n_epms}")
        normals = self.epm.faces[:n_epms]
        centres = normals * (self.workspace_side / 2.0 + self.epm.plane_offset)
        axes = []
        for normal in normals:
            helper = np.array([0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            u = np.cross(normal, helper)
            u /= np.linalg.norm(u)
            axes.append([u, np.cross(normal, u)])
        return centres, np.array(axes)

    def error_budget(self, name):
        try:
            return self.error_budgets[name]
        except KeyError:
            raise ValueError(
                f"unknown error budget {name!r}; rig.toml defines {sorted(self.error_budgets)}"
            ) from None


@lru_cache(maxsize=16)
def _field_model(name, radius, length, inside):
    """``make_field_model``, made once per geometry: a ``CylinderField`` costs 60 µs to make, and a
    smoother asks its rig for the model at every block. (A cache on the rig itself would change
    its pickle, and with it the studies' cache keys, once the model had been asked for.)"""
    return make_field_model(name, radius, length, inside=inside)


class RigFileError(ValueError):
    """A rig file is missing, not TOML, or lacks or mistypes an entry."""


def _field_model_name(name):
    if name not in FIELD_MODELS:
        raise RigFileError(f"[epm] field_model = {name!r}; choose one of {', '.join(FIELD_MODELS)}")
    return name


CALIBRATION_KEYS = {"field_relative_error", "hall_matrix", "hall_offset", "accel_bias", "epm"}
CALIBRATION_EPM_KEYS = {"position_offset", "axis_rotation", "moment_scale"}


def _unexpected(table, allowed, where):
    extra = sorted(set(table) - allowed)
    if extra:
        raise RigFileError(f"{where} has unknown entr{'y' if len(extra) == 1 else 'ies'} {', '.join(extra)}; "
                           f"expected {', '.join(sorted(allowed))}")


def _read_calibration(table):
    """(RigCalibration, field_relative_error) from a [calibration] table (see data/README.md)."""
    try:
        return _calibration_entries(table)
    except KeyError as exc:
        raise RigFileError(f"[calibration] lacks entry {exc.args[0]!r}") from None


def _array(value, shape, where):
    """``value`` as a float array of ``shape``, or a RigFileError naming ``where``."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is None or array.shape != shape:
        raise RigFileError(f"{where} must be {'a number' if not shape else ' × '.join(map(str, shape)) + ' numbers'}, "
                           f"got {value!r}")
    return array


def _calibration_entries(table):
    _unexpected(table, CALIBRATION_KEYS, "[calibration]")
    epms = table["epm"]
    if not isinstance(epms, list) or not epms:
        raise RigFileError("[calibration] needs one [[calibration.epm]] table per EPM")
    for j, epm in enumerate(epms, start=1):
        _unexpected(epm, CALIBRATION_EPM_KEYS, f"[[calibration.epm]] {j}")
    entry = {key: np.array([_array(e[key], shape, f"[[calibration.epm]] {j} {key}") for j, e in enumerate(epms, 1)])
             for key, shape in (("position_offset", (3,)), ("axis_rotation", (3,)), ("moment_scale", ()))}
    error = float(_array(table["field_relative_error"], (), "[calibration] field_relative_error"))
    if not (np.isfinite(error) and error >= 0):
        raise RigFileError(f"[calibration] field_relative_error must be a finite number ≥ 0, got {error}")
    calibration = RigCalibration(
        epm_position=entry["position_offset"],
        epm_axis_rotation=so3_exp(entry["axis_rotation"]),  # a rotation vector, rad
        moment_scale=entry["moment_scale"],
        hall_matrix=_array(table["hall_matrix"], (3, 3), "[calibration] hall_matrix"),
        hall_offset=_array(table["hall_offset"], (3,), "[calibration] hall_offset"),
        accel_bias=_array(table["accel_bias"], (3,), "[calibration] accel_bias"),
    )
    return calibration, error


def _factor_graph(raw, budgets):
    models = dict(raw["model_relative_error"])
    if sorted(models) != sorted(FIELD_MODELS) or not all(isinstance(v, (int, float)) and v >= 0 for v in models.values()):
        raise RigFileError(f"[factor_graph] model_relative_error = {models!r}; give a relative error ≥ 0 "
                           f"for each of {', '.join(FIELD_MODELS)}")
    if raw["assumed_errors"] not in budgets:
        raise RigFileError(f"[factor_graph] assumed_errors = {raw['assumed_errors']!r}; choose one of the "
                           f"error budgets {', '.join(sorted(budgets))}")
    return FactorGraphNoise(model_relative_error={k: float(v) for k, v in models.items()},
                            assumed_errors=raw["assumed_errors"])


def _read_rig(text):
    raw = tomllib.loads(text)
    e = raw["epm"]
    epm = EPMSpec(
        moment=e["moment"],
        field_model=_field_model_name(e["field_model"]),
        diameter=e["diameter"],
        length=e["length"],
        plane_offset=e["plane_offset"],
        plane_half_side=e["plane_half_side"],
        faces=np.array(e["faces"], dtype=float),
        motion=EPMMotionLimits(**e["motion"]),
    )
    imu = {k: v for k, v in raw["imu"].items()}
    ekf = dict(raw["ekf"])
    ekf["r_field"] = np.array(ekf["r_field"], dtype=float)
    budgets = {name: ErrorBudget(name=name, **v) for name, v in raw["errors"].items()}
    calibration, calibration_error = _read_calibration(raw["calibration"]) if "calibration" in raw else (None, None)
    return Rig(
        workspace_side=raw["workspace"]["side"],
        epm=epm,
        rate=raw["sampling"]["rate"],
        block=raw["sampling"]["block"],
        gravity_world=np.array(raw["gravity"]["world"], dtype=float),
        imu=IMUSpec(**imu),
        magnetometer=MagnetometerSpec(**raw["magnetometer"]),
        ekf=EKFParams(**ekf),
        error_budgets=budgets,
        factor_graph=_factor_graph(raw["factor_graph"], budgets),
        robot=RobotLimits(**raw["robot"]),
        calibration=calibration,
        calibration_field_relative_error=calibration_error,
        self_calibration=SelfCalibrationParams(**raw["self_calibration"]) if "self_calibration" in raw else None,
    )


def rig_file():
    """Path of the rig description shipped with the package."""
    return Path(str(resources.files("magfg.data") / "rig.toml"))


@lru_cache(maxsize=None)
def load_rig(path=None):
    """Read a rig description; the shipped data/rig.toml by default. Raises ``RigFileError``
    naming the file and the problem."""
    path = Path(path) if path is not None else rig_file()
    try:
        text = path.read_text()
    except OSError as exc:
        raise RigFileError(f"rig file {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        return _read_rig(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"rig file {path}: not valid TOML ({exc})") from None
    except KeyError as exc:
        raise RigFileError(f"rig file {path}: missing entry {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise RigFileError(f"rig file {path}: {exc}") from None
