"""The HDF5 recording format: round trip, files from other tools, and one clear error per defect."""

import h5py
import numpy as np
import pytest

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
                 "truth_position", "truth_orientation", "mag_saturated", "accel_saturated"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(recording, name), err_msg=name)
    assert loaded.attrs["seed"] == 11
    assert loaded.gyro is None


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
    }
    rewrite(good_file, **(derived[change] if isinstance(change, str) else change))
    with pytest.raises(RecordingError, match=message):
        read_recording(good_file)


def test_not_hdf5_and_missing_file_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(RecordingError, match="not a readable HDF5 file"):
        read_recording(junk)
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "absent.h5")


def test_writer_refuses_invalid_recordings(tmp_path, recording):
    from dataclasses import replace

    with pytest.raises(RecordingError, match="'mag'"):
        write_recording(tmp_path / "bad.h5", replace(recording, mag=recording.mag[:10]))
