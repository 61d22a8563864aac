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
    part: str
    accel_range: float  # m/s²
    accel_lsb: float  # m/s² per LSB
    accel_noise: float  # m/s² standard deviation
    gyro_range: float  # rad/s
    gyro_lsb: float  # rad/s per LSB
    gyro_noise: float  # rad/s standard deviation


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
class RobotLimits:
    """How fast the localized robot can move (rig.toml [robot])."""

    max_speed: float  # m/s
    max_angular_speed: float  # rad/s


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
    factor_graph_field_relative_error: float  # relative field-model error the factor graph allows for
    robot: RobotLimits
    self_calibration: SelfCalibrationParams | None  # None: the rig file has no [self_calibration]

    @property
    def up_world(self):
        """Unit up direction (3,), world frame: −g/|g|."""
        return -self.gravity_world / np.linalg.norm(self.gravity_world)

    @property
    def field_model(self):
        """The EPMs' world-frame field model the estimators use (``factors.field_model``); an
        optimizer's trial point inside a magnet gets the dipole's field (``CylinderField``)."""
        return make_field_model(self.epm.field_model, self.epm.diameter / 2.0, self.epm.length, inside="dipole")

    @property
    def true_field_model(self):
        """The same model refusing points inside a magnet: the physics a simulator draws from."""
        return make_field_model(self.epm.field_model, self.epm.diameter / 2.0, self.epm.length)

    def with_field_model(self, name):
        """This rig with the EPMs' field model replaced by ``name`` ("cylinder" or "dipole")."""
        if name not in FIELD_MODELS:
            raise ValueError(f"unknown field model {name!r}; choose one of {', '.join(FIELD_MODELS)}")
        return replace(self, epm=replace(self.epm, field_model=name))

    def error_budget(self, name):
        try:
            return self.error_budgets[name]
        except KeyError:
            raise ValueError(
                f"unknown error budget {name!r}; rig.toml defines {sorted(self.error_budgets)}"
            ) from None


class RigFileError(ValueError):
    """A rig file is missing, not TOML, or lacks or mistypes an entry."""


def _field_model_name(name):
    if name not in FIELD_MODELS:
        raise RigFileError(f"[epm] field_model = {name!r}; choose one of {', '.join(FIELD_MODELS)}")
    return name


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
    return Rig(
        workspace_side=raw["workspace"]["side"],
        epm=epm,
        rate=raw["sampling"]["rate"],
        block=raw["sampling"]["block"],
        gravity_world=np.array(raw["gravity"]["world"], dtype=float),
        imu=IMUSpec(**imu),
        magnetometer=MagnetometerSpec(**raw["magnetometer"]),
        ekf=EKFParams(**ekf),
        error_budgets={name: ErrorBudget(name=name, **v) for name, v in raw["errors"].items()},
        factor_graph_field_relative_error=raw["factor_graph"]["field_relative_error"],
        robot=RobotLimits(**raw["robot"]),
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
