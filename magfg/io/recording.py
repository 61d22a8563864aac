"""magfg recordings: HDF5 files, format "magfg-recording" version 1 (see docs/recording-format.md).

``read_recording`` validates everything and raises ``RecordingError`` naming the dataset
and the problem; a file that loads is safe to feed to the estimators.
"""

from dataclasses import dataclass, field

import h5py
import numpy as np

FORMAT = "magfg-recording"
VERSION = 1

# Plausibility bounds that catch wrong units (mT for T, g for m/s², mm for m).
MAX_FIELD = 1.0  # T: larger readings are not in tesla
GRAVITY_NORM_RANGE = (9.0, 10.5)  # m/s²
MEDIAN_ACCEL_RANGE = (2.0, 40.0)  # m/s²: median specific force of a (quasi-)static sensor
MAX_EPM_DISTANCE = 10.0  # m from the world origin
MOMENT_RANGE = (1e-6, 1e6)  # A·m²
UNIT_TOLERANCE = 1e-3


class RecordingError(ValueError):
    """A recording is missing, malformed, or holds implausible values."""


@dataclass
class Recording:
    """A recording in memory; array shapes and frames as in the HDF5 schema."""

    t: np.ndarray  # (N,) s
    accel: np.ndarray  # (N, 3) m/s², sensor frame, specific force
    mag: np.ndarray  # (N, 3) T, sensor frame
    epm_position: np.ndarray  # (N, m, 3) m, world
    epm_axis: np.ndarray  # (N, m, 3) unit, world
    epm_moment: np.ndarray  # (m,) A·m²
    gravity: np.ndarray  # (3,) m/s², world
    gyro: np.ndarray | None = None  # (N, 3) rad/s, sensor frame
    truth_position: np.ndarray | None = None  # (N, 3) m, world
    truth_orientation: np.ndarray | None = None  # (N, 4) quaternion w, x, y, z, world from sensor
    mag_saturated: np.ndarray | None = None  # (N,) bool
    accel_saturated: np.ndarray | None = None  # (N,) bool
    gyro_saturated: np.ndarray | None = None  # (N,) bool
    # A simulated rig's hidden errors (``magfg.core.rig_calibration``), all six or none:
    truth_rig_epm_position: np.ndarray | None = None  # (m, 3) m, world: true − reported EPM centre
    truth_rig_epm_axis_rotation: np.ndarray | None = None  # (m, 3, 3): true axis = rotation @ reported
    truth_rig_moment_scale: np.ndarray | None = None  # (m,): true moment / reported
    truth_rig_hall_matrix: np.ndarray | None = None  # (3, 3): raw Hall = matrix @ B_sensor + offset
    truth_rig_hall_offset: np.ndarray | None = None  # (3,) T, sensor frame
    truth_rig_accel_bias: np.ndarray | None = None  # (3,) m/s², sensor frame
    attrs: dict = field(default_factory=dict)  # free-form metadata (simulation settings, ...)

    @property
    def n_samples(self):
        return len(self.t)

    @property
    def n_epms(self):
        return len(self.epm_moment)

    @property
    def has_truth(self):
        return self.truth_position is not None and self.truth_orientation is not None

    @property
    def truth_rig(self):
        """The rig's true errors as a ``RigCalibration`` (simulations), or None."""
        if self.truth_rig_moment_scale is None:
            return None
        from magfg.core.rig_calibration import RigCalibration

        return RigCalibration(**{f: getattr(self, f"truth_rig_{f}") for f in RIG_TRUTH_FIELDS})

    def with_truth_rig(self, calibration):
        """This recording with ``calibration`` (a ``RigCalibration``) stored as the rig's truth."""
        from dataclasses import replace

        return replace(self, **{f"truth_rig_{f}": getattr(calibration, f) for f in RIG_TRUTH_FIELDS})

    def flags(self, name):
        """Saturation flags (N,) bool, all False where the recording has none."""
        value = getattr(self, name)
        return np.zeros(self.n_samples, dtype=bool) if value is None else value

    def samples(self):
        """Iterate the recording as ``Sample`` objects, in time order."""
        from magfg.core.sample import Sample  # here, not at the top: it pulls in scipy, which `magfg info` need not load

        mag_sat, acc_sat, gyro_sat = (self.flags(name) for name in _FLAG_FIELDS)
        for i in range(self.n_samples):
            yield Sample(
                t=float(self.t[i]),
                accel=self.accel[i],
                mag=self.mag[i],
                epm_position=self.epm_position[i],
                epm_axis=self.epm_axis[i],
                gyro=None if self.gyro is None else self.gyro[i],
                mag_saturated=bool(mag_sat[i]),
                accel_saturated=bool(acc_sat[i]),
                gyro_saturated=bool(gyro_sat[i]),
            )


_DATASETS = {
    # attribute name -> HDF5 path, required
    "t": ("t", True),
    "accel": ("accel", True),
    "mag": ("mag", True),
    "epm_position": ("epm/position", True),
    "epm_axis": ("epm/axis", True),
    "epm_moment": ("epm/moment", True),
    "gyro": ("gyro", False),
    "truth_position": ("truth/position", False),
    "truth_orientation": ("truth/orientation", False),
    "mag_saturated": ("flags/mag_saturated", False),
    "accel_saturated": ("flags/accel_saturated", False),
    "gyro_saturated": ("flags/gyro_saturated", False),
}
RIG_TRUTH_FIELDS = ("epm_position", "epm_axis_rotation", "moment_scale", "hall_matrix", "hall_offset", "accel_bias")
_DATASETS.update({f"truth_rig_{f}": (f"truth/rig/{f}", False) for f in RIG_TRUTH_FIELDS})


_FLAG_FIELDS = ("mag_saturated", "accel_saturated", "gyro_saturated")
_NUMERIC_KINDS = "fiu"  # float, signed and unsigned integer dtypes


def write_recording(path, recording):
    """Write ``recording`` to ``path`` (validated first, so no invalid file is written)."""
    validate(recording)
    with h5py.File(path, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["gravity"] = np.asarray(recording.gravity, dtype=float)
        for key, value in recording.attrs.items():
            f.attrs[key] = value
        for name, (h5path, _) in _DATASETS.items():
            value = getattr(recording, name)
            if value is not None:
                f.create_dataset(h5path, data=value)


def read_recording(path):
    """Load and validate a recording; raises ``RecordingError`` on any problem.

    Values are read as what they are: numeric datasets must hold numbers (not strings),
    flags bool or 0/1 integers, ``format`` a string and ``version`` an integer scalar.
    """
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: not a readable HDF5 file ({exc})") from None
    try:
        with f:
            values, attrs = _read_contents(f, path)
    except RecordingError:
        raise
    except (OSError, KeyError, TypeError, ValueError, RuntimeError) as exc:  # h5py on a damaged file
        raise RecordingError(f"{path}: damaged HDF5 file ({exc})") from None
    recording = Recording(attrs=attrs, **values)
    validate(recording, source=str(path))
    return recording


def _read_contents(f, path):
    """({Recording field: array}, free-form attributes) from an open file, checked for type."""
    attrs = {}
    for key in f.attrs:
        try:
            attrs[key] = f.attrs[key]
        except (OSError, TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: attribute '{key}' cannot be read ({exc})") from None
    _check_format(path, attrs.get("format"))
    _check_version(path, attrs.get("version"))
    if "gravity" not in attrs:
        raise RecordingError(f"{path}: attribute 'gravity' (world gravity vector, m/s²) is missing")
    gravity = np.asarray(attrs["gravity"])
    if gravity.dtype.kind not in _NUMERIC_KINDS:
        raise RecordingError(f"{path}: attribute 'gravity' must be a finite 3-vector in m/s², got {attrs['gravity']!r}")
    values = {"gravity": gravity.astype(float)}
    for name, (h5path, required) in _DATASETS.items():
        if h5path not in f:
            if required:
                raise RecordingError(f"{path}: dataset '{h5path}' is missing")
            continue
        values[name] = _read_dataset(f[h5path], path, h5path, flags=name in _FLAG_FIELDS)
    free = {k: v for k, v in attrs.items() if k not in ("format", "version", "gravity")}
    return values, free


def _check_format(path, fmt):
    if isinstance(fmt, (bytes, np.bytes_)):
        fmt = fmt.decode("utf-8", errors="replace")
    if not isinstance(fmt, str) or fmt != FORMAT:
        raise RecordingError(f"{path}: attribute 'format' is {fmt!r}, expected {FORMAT!r}")


def _check_version(path, version):
    is_integer = isinstance(version, (int, np.integer)) and not isinstance(version, (bool, np.bool_))
    if not is_integer or version != VERSION:
        shown = f"an array of shape {version.shape}: {version!r}" if isinstance(version, np.ndarray) else repr(version)
        raise RecordingError(f"{path}: attribute 'version' is {shown}; this magfg reads version {VERSION}, "
                             "an integer scalar")


def _read_dataset(node, path, h5path, flags):
    """A dataset's values: float64, or bool for flags (stored as bool or 0/1 integers)."""
    if not isinstance(node, h5py.Dataset):
        raise RecordingError(f"{path}: '{h5path}' is a group, expected a dataset")
    if node.shape is None:
        raise RecordingError(f"{path}: dataset '{h5path}' is empty (no dataspace)")
    kind = node.dtype.kind
    if flags:
        if kind not in "biu":
            raise RecordingError(f"{path}: dataset '{h5path}' has dtype {node.dtype}; flags must be bool or 0/1 integers")
        value = node[()]
        if kind != "b":
            stray = (value != 0) & (value != 1)
            if np.any(stray):
                raise RecordingError(f"{path}: dataset '{h5path}' holds {np.count_nonzero(stray)} value(s) other "
                                     f"than 0 and 1, first {value[stray][0]!r}; flags must be bool or 0/1 integers")
        return np.asarray(value).astype(bool)
    if kind not in _NUMERIC_KINDS:
        raise RecordingError(f"{path}: dataset '{h5path}' has dtype {node.dtype}, expected real numbers")
    return np.asarray(node[()], dtype=float)


def _fail(source, h5path, problem):
    raise RecordingError(f"{source}: dataset '{h5path}' {problem}")


def _check_shape(source, h5path, value, shape):
    if value.shape != shape:
        _fail(source, h5path, f"has shape {value.shape}, expected {shape}")


def _check_finite(source, h5path, value):
    bad = ~np.isfinite(value)
    if np.any(bad):
        index = np.argwhere(bad)[0]
        _fail(source, h5path, f"holds {np.count_nonzero(bad)} NaN/inf value(s), first at index {tuple(int(i) for i in index)}")


def validate(rec, source="recording"):
    """Check types, shapes, finiteness, time order and unit plausibility; raise ``RecordingError``."""
    with np.errstate(over="ignore", invalid="ignore"):  # huge values overflow to inf and fail the bounds
        _validate(rec, source)


def _validate(rec, source):
    g = np.asarray(rec.gravity)
    if g.dtype.kind not in _NUMERIC_KINDS or g.shape != (3,) or not np.all(np.isfinite(g)):
        raise RecordingError(f"{source}: attribute 'gravity' must be a finite 3-vector in m/s², got {g!r}")
    if not GRAVITY_NORM_RANGE[0] <= np.linalg.norm(g) <= GRAVITY_NORM_RANGE[1]:
        raise RecordingError(f"{source}: attribute 'gravity' has norm {np.linalg.norm(g):.3g}, expected about 9.81 m/s²")
    for name, (h5path, _) in _DATASETS.items():
        value = getattr(rec, name)
        if value is None:
            continue
        kind = np.asarray(value).dtype.kind
        if name in _FLAG_FIELDS and kind != "b":
            _fail(source, h5path, f"has dtype {np.asarray(value).dtype}, expected bool flags")
        if name not in _FLAG_FIELDS and kind not in _NUMERIC_KINDS:
            _fail(source, h5path, f"has dtype {np.asarray(value).dtype}, expected real numbers")
    t = np.asarray(rec.t)
    if t.ndim != 1 or len(t) == 0:
        _fail(source, "t", f"must be a non-empty 1-D array of seconds, got shape {t.shape}")
    n = len(t)
    _check_finite(source, "t", t)
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        _fail(source, "t", f"is not strictly increasing: t[{i + 1}] = {t[i + 1]!r} after t[{i}] = {t[i]!r}")
    m = np.asarray(rec.epm_moment).shape[0] if np.asarray(rec.epm_moment).ndim == 1 else None
    if m is None or m == 0:
        _fail(source, "epm/moment", f"must be a non-empty 1-D array (one moment per EPM), got shape {np.shape(rec.epm_moment)}")
    expected = {
        "accel": (n, 3), "mag": (n, 3), "epm/position": (n, m, 3), "epm/axis": (n, m, 3),
        "gyro": (n, 3), "truth/position": (n, 3), "truth/orientation": (n, 4),
        "flags/mag_saturated": (n,), "flags/accel_saturated": (n,), "flags/gyro_saturated": (n,),
        "truth/rig/epm_position": (m, 3), "truth/rig/epm_axis_rotation": (m, 3, 3), "truth/rig/moment_scale": (m,),
        "truth/rig/hall_matrix": (3, 3), "truth/rig/hall_offset": (3,), "truth/rig/accel_bias": (3,),
    }
    present = [f for f in RIG_TRUTH_FIELDS if getattr(rec, f"truth_rig_{f}") is not None]
    if present and len(present) != len(RIG_TRUTH_FIELDS):
        missing = [f"truth/rig/{f}" for f in RIG_TRUTH_FIELDS if f not in present]
        _fail(source, missing[0], f"is missing while truth/rig/{present[0]} is present: the rig truth is all six or none")
    if rec.gyro_saturated is not None and rec.gyro is None:
        _fail(source, "flags/gyro_saturated", "is present without the dataset 'gyro' it flags")
    for name, (h5path, _) in _DATASETS.items():
        value = getattr(rec, name)
        if value is None or h5path in ("t", "epm/moment"):
            continue
        value = np.asarray(value)
        _check_shape(source, h5path, value, expected[h5path])
        if not h5path.startswith("flags/"):
            _check_finite(source, h5path, value)
    _check_finite(source, "epm/moment", rec.epm_moment)
    if np.any(rec.epm_moment < MOMENT_RANGE[0]) or np.any(rec.epm_moment > MOMENT_RANGE[1]):
        _fail(source, "epm/moment", f"values {rec.epm_moment} are outside {MOMENT_RANGE} A·m²")
    field_max = float(np.max(np.abs(rec.mag)))
    if field_max > MAX_FIELD:
        _fail(source, "mag", f"reaches {field_max:.3g}, implausible in tesla (was it written in mT or µT?)")
    median_accel = float(np.median(np.linalg.norm(rec.accel, axis=1)))
    if not MEDIAN_ACCEL_RANGE[0] <= median_accel <= MEDIAN_ACCEL_RANGE[1]:
        _fail(source, "accel", f"has median norm {median_accel:.3g}, implausible in m/s² (was it written in g?)")
    epm_far = float(np.max(np.linalg.norm(rec.epm_position, axis=-1)))
    if epm_far > MAX_EPM_DISTANCE:
        _fail(source, "epm/position", f"reaches {epm_far:.3g} from the origin, implausible in m (was it written in mm?)")
    axis_norm = np.linalg.norm(rec.epm_axis, axis=-1)
    if np.any(np.abs(axis_norm - 1.0) > UNIT_TOLERANCE):
        _fail(source, "epm/axis", f"holds vectors of norm {axis_norm.min():.3g}..{axis_norm.max():.3g}, expected unit axes")
    if rec.truth_orientation is not None:
        q_norm = np.linalg.norm(rec.truth_orientation, axis=-1)
        if np.any(np.abs(q_norm - 1.0) > UNIT_TOLERANCE):
            _fail(source, "truth/orientation", "holds quaternions that are not unit (w, x, y, z)")
    if rec.truth_position is not None and np.max(np.abs(rec.truth_position)) > MAX_EPM_DISTANCE:
        _fail(source, "truth/position", "is implausibly far from the origin for metres")
