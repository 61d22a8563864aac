"""The HDF5 recording format: round trip, files from other tools, and one clear error per defect."""

from dataclasses import replace

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.core.estimate import Estimate
from magfg.core.evaluation import evaluate
from magfg.io.recording import RecordingError, read_recording, write_recording
from magfg.sim.simulator import SimulationSpec, simulate


@pytest.fixture(scope="module")
def recording():
    return simulate(SimulationSpec(seconds=2, seed=11))


@pytest.fixture
def good_file(tmp_path, recording):
    path = tmp_path / "good.h5"
    write_recording(path, recording)
    return path


def test_round_trip_preserves_every_dataset(good_file, recording):
    loaded = read_recording(good_file)
    for name in ("t", "accel", "mag", "epm_position", "epm_axis", "epm_moment", "gravity",
                 "truth_position", "truth_orientation", "mag_saturated", "accel_saturated", "gyro", "gyro_saturated"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(recording, name), err_msg=name)
    assert loaded.attrs["seed"] == 11


def test_minimal_file_written_by_another_tool_loads(tmp_path, recording):
    """Only the required datasets, float32, written with plain h5py."""
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "magfg-recording"
        f.attrs["version"] = 1
        f.attrs["gravity"] = [0.0, 0.0, -9.81]
        f["t"] = recording.t.astype(np.float32)
        f["accel"] = recording.accel.astype(np.float32)
        f["mag"] = recording.mag.astype(np.float32)
        f["epm/position"] = recording.epm_position
        f["epm/axis"] = recording.epm_axis
        f["epm/moment"] = recording.epm_moment
    loaded = read_recording(path)
    assert loaded.n_samples == recording.n_samples and not loaded.has_truth
    assert not loaded.flags("mag_saturated").any()


def rewrite(path, dataset, value=None, delete=False, attr=None):
    with h5py.File(path, "a") as f:
        if attr is not None:
            if value is None:
                del f.attrs[attr]
            else:
                f.attrs[attr] = value
            return
        del f[dataset]
        if not delete:
            f[dataset] = value


def with_nan(array, index):
    array = array.copy()
    array[index] = np.nan
    return array


MALFORMATIONS = {
    "missing mag": (dict(dataset="mag", delete=True), r"dataset 'mag' is missing"),
    "missing epm axis": (dict(dataset="epm/axis", delete=True), r"dataset 'epm/axis' is missing"),
    "wrong format": (dict(dataset=None, attr="format", value="other"), r"attribute 'format'"),
    "no format": (dict(dataset=None, attr="format", value=None), r"attribute 'format'"),
    "future version": (dict(dataset=None, attr="version", value=2), r"attribute 'version'"),
    "no gravity": (dict(dataset=None, attr="gravity", value=None), r"attribute 'gravity'"),
    "gravity in g": (dict(dataset=None, attr="gravity", value=[0, 0, -1.0]), r"'gravity' has norm"),
    "accel shape": (dict(dataset="accel", value=np.zeros((100, 2))), r"'accel' has shape \(100, 2\), expected \(100, 3\)"),
    "epm shape": (dict(dataset="epm/position", value=np.zeros((100, 3))), r"'epm/position' has shape"),
    "time not monotonic": (dict(dataset="t", value=np.r_[np.arange(50), np.arange(50)] / 50.0), r"'t' is not strictly increasing"),
    "nan in mag": ("mag", r"'mag' holds 1 NaN/inf value\(s\), first at index \(7, 1\)"),
    "mag in mT": ("mag_mT", r"'mag' reaches .* implausible in tesla"),
    "accel in g": ("accel_g", r"'accel' has median norm .* implausible in m/s²"),
    "epm in mm": ("epm_mm", r"'epm/position' reaches .* implausible in m"),
    "axis not unit": ("axis_scaled", r"'epm/axis' holds vectors of norm"),
    "truth quaternion": ("quat_scaled", r"'truth/orientation' holds quaternions that are not unit"),
    "moment shape": (dict(dataset="epm/moment", value=np.array([[970.1, 970.1]])), r"'epm/moment' must be a non-empty 1-D"),
    "version array": (dict(dataset=None, attr="version", value=[1, 1]), r"'version' is an array of shape \(2,\)"),
    "version one-element array": (dict(dataset=None, attr="version", value=[1]), r"'version' is an array of shape \(1,\)"),
    "version float": (dict(dataset=None, attr="version", value=1.0), r"'version' is .*an integer scalar"),
    "version string": (dict(dataset=None, attr="version", value="1"), r"'version' is '1'"),
    "format array": (dict(dataset=None, attr="format", value=np.array([b"magfg-recording"])), r"attribute 'format'"),
    "gravity string": (dict(dataset=None, attr="gravity", value="0,0,-9.81"), r"'gravity' must be a finite 3-vector"),
    "flags NaN": (dict(dataset="flags/mag_saturated", value=np.full(100, np.nan)),
                  r"'flags/mag_saturated' has dtype float64; flags must be bool or 0/1 integers"),
    "flags 0.0/1.0": (dict(dataset="flags/accel_saturated", value=np.zeros(100)), r"flags must be bool or 0/1 integers"),
    "flags strings": (dict(dataset="flags/mag_saturated", value=np.array([b"False"] * 100)),
                      r"'flags/mag_saturated' has dtype \|S5; flags must be bool"),
    "flags 2": (dict(dataset="flags/mag_saturated", value=np.full(100, 2, dtype=np.int8)),
                r"holds 100 value\(s\) other than 0 and 1, first np.int8\(2\)|first 2"),
    "mag as strings": ("mag_text", r"dataset 'mag' has dtype \|S\d+, expected real numbers"),
    "accel as bool": (dict(dataset="accel", value=np.ones((100, 3), dtype=bool)), r"'accel' has dtype bool, expected real"),
    "t complex": (dict(dataset="t", value=np.arange(100) + 0j), r"'t' has dtype complex128, expected real numbers"),
    "empty dataspace": (dict(dataset="mag", value=h5py.Empty("f8")), r"'mag' is empty"),
}


@pytest.mark.parametrize("case", sorted(MALFORMATIONS))
def test_each_malformed_file_gets_its_own_clear_error(good_file, recording, case):
    change, message = MALFORMATIONS[case]
    derived = {
        "mag": dict(dataset="mag", value=with_nan(recording.mag, (7, 1))),
        "mag_mT": dict(dataset="mag", value=recording.mag * 1e3),
        "accel_g": dict(dataset="accel", value=recording.accel / 9.81),
        "epm_mm": dict(dataset="epm/position", value=recording.epm_position * 1e3),
        "axis_scaled": dict(dataset="epm/axis", value=recording.epm_axis * 1.1),
        "quat_scaled": dict(dataset="truth/orientation", value=recording.truth_orientation * 2),
        "mag_text": dict(dataset="mag", value=np.char.mod("%.9g", recording.mag).astype("S")),
    }
    rewrite(good_file, **(derived[change] if isinstance(change, str) else change))
    with pytest.raises(RecordingError, match=message):
        read_recording(good_file)


def test_integer_flags_read_as_the_same_bools(good_file, recording):
    flags = np.zeros(recording.n_samples, dtype=np.uint8)
    flags[[3, 50]] = 1
    rewrite(good_file, "flags/mag_saturated", flags)
    loaded = read_recording(good_file).mag_saturated
    assert loaded.dtype == bool and np.flatnonzero(loaded).tolist() == [3, 50]


def test_a_group_where_a_dataset_belongs_is_a_clear_error(good_file):
    with h5py.File(good_file, "a") as f:
        del f["mag"]
        f.create_group("mag")
    with pytest.raises(RecordingError, match="'mag' is a group, expected a dataset"):
        read_recording(good_file)


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9])
def test_a_truncated_file_is_a_clear_error(good_file, keep):
    content = good_file.read_bytes()
    good_file.write_bytes(content[: int(keep * len(content))])
    with pytest.raises(RecordingError, match="good.h5: (not a readable HDF5 file|damaged HDF5 file)"):
        read_recording(good_file)


def test_not_hdf5_and_missing_file_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(RecordingError, match="not a readable HDF5 file"):
        read_recording(junk)
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "absent.h5")


def test_writer_refuses_invalid_recordings(tmp_path, recording):
    with pytest.raises(RecordingError, match="'mag'"):
        write_recording(tmp_path / "bad.h5", replace(recording, mag=recording.mag[:10]))
    with pytest.raises(RecordingError, match="'flags/mag_saturated' has dtype float64, expected bool"):
        write_recording(tmp_path / "bad.h5", replace(recording, mag_saturated=np.zeros(recording.n_samples)))
    assert not (tmp_path / "bad.h5").exists()


def matrix_from_wxyz(q):
    """Rotation matrix of a unit quaternion (w, x, y, z), written out (Hamilton convention)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_magfg_writes_quaternions_w_first(tmp_path):
    """Raw h5py reads truth/orientation as (w, x, y, z) of the simulated world-from-sensor rotation."""
    rotation = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    path = tmp_path / "sim.h5"
    write_recording(path, simulate(SimulationSpec(seconds=1, seed=5, rotation=rotation)))
    with h5py.File(path, "r") as f:
        q = f["truth/orientation"][0]
        accel = f["accel"][()].mean(axis=0)
    np.testing.assert_allclose(matrix_from_wxyz(q), rotation, atol=1e-12)
    # and the physics agrees: at rest the accelerometer reads +|g| along world up, in the sensor frame
    up_in_sensor = matrix_from_wxyz(q).T @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(accel / np.linalg.norm(accel), up_in_sensor, atol=2e-3)


def test_a_file_written_with_h5py_alone_is_read_with_w_first_quaternions(tmp_path):
    """A file laid out by docs/recording-format.md: magfg's truth is the rotation the quaternion (w, x, y, z) names."""
    half = np.radians(50.0) / 2  # 50° about the unit axis (2, -1, 2) / 3
    q = np.r_[np.cos(half), np.sin(half) * np.array([2.0, -1.0, 2.0]) / 3.0]
    rotation, position = matrix_from_wxyz(q), np.array([0.01, -0.02, 0.03])
    n = 30
    path = tmp_path / "plain.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "magfg-recording"
        f.attrs["version"] = 1
        f.attrs["gravity"] = [0.0, 0.0, -9.81]
        f["t"] = np.arange(n) / 50.0
        f["accel"] = np.tile(rotation.T @ [0.0, 0.0, 9.81], (n, 1))
        f["mag"] = np.full((n, 3), 1e-3)
        f["epm/position"] = np.tile([[0.25, 0.0, 0.0]], (n, 1, 1))
        f["epm/axis"] = np.tile([[0.0, 0.0, 1.0]], (n, 1, 1))
        f["epm/moment"] = [970.1]
        f["truth/position"] = np.tile(position, (n, 1))
        f["truth/orientation"] = np.tile(q, (n, 1))
    recording = read_recording(path)
    right = evaluate(recording, [Estimate(t=recording.t[-1], rotation=rotation, position=position)])
    assert right.angle_error_deg[-1] < 1e-6 and right.position_error[-1] < 1e-12
    x_first = matrix_from_wxyz(np.roll(q, -1))  # the same four numbers read as (x, y, z, w)
    wrong = evaluate(recording, [Estimate(t=recording.t[-1], rotation=x_first, position=position)])
    assert wrong.angle_error_deg[-1] > 10.0
