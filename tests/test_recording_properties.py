"""Property-based tests of the recording reader: any file gives a valid Recording or a RecordingError.

Files are written with plain h5py (docs/recording-format.md), then mutated: datasets
deleted, retyped (strings, bools, complex, floats for flags), reshaped, given NaN or turned
into groups; root attributes replaced by arrays, strings, floats or bools; files truncated
or overwritten with junk. Whatever loads must be exactly what is on disk, read as numbers.
"""

import h5py
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magfg.io.recording import Recording, RecordingError, read_recording, validate

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
NUMERIC = ("t", "accel", "mag", "epm/position", "epm/axis", "epm/moment", "gyro", "truth/position", "truth/orientation")
FLAGS = ("flags/mag_saturated", "flags/accel_saturated")
DTYPES = [np.float64, np.float32, np.int32, np.uint8, np.bool_, np.complex128, "S8", "U8"]


@pytest.fixture(scope="module")
def path(tmp_path_factory):
    return tmp_path_factory.mktemp("properties") / "rec.h5"


@st.composite
def valid_contents(draw):
    """(datasets {path: array}, root attributes) of a small valid recording."""
    n, m = draw(st.integers(1, 12)), draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    axis = rng.normal(size=(n, m, 3))
    quaternion = rng.normal(size=(n, 4))
    data = {
        "t": np.arange(n) / 50.0 + rng.uniform(0, 100),
        "accel": np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.05, (n, 3)),
        "mag": rng.normal(0, 5e-3, (n, 3)),
        "epm/position": rng.uniform(-0.3, 0.3, (n, m, 3)),
        "epm/axis": axis / np.linalg.norm(axis, axis=-1, keepdims=True),
        "epm/moment": rng.uniform(100, 1000, m),
        "truth/position": rng.uniform(-0.1, 0.1, (n, 3)),
        "truth/orientation": quaternion / np.linalg.norm(quaternion, axis=1, keepdims=True),
        "flags/mag_saturated": rng.random(n) < 0.3,
        "flags/accel_saturated": rng.integers(0, 2, n).astype(draw(st.sampled_from([np.bool_, np.int8, np.uint16]))),
    }
    if draw(st.booleans()):
        data["gyro"] = rng.normal(0, 0.01, (n, 3))
    for optional in ("truth/position", "truth/orientation", "flags/mag_saturated"):
        if draw(st.booleans()):
            del data[optional]
    attrs = {"format": "magfg-recording", "version": 1, "gravity": [0.0, 0.0, -9.81], "seed": 3}
    return data, attrs


def write(path, data, attrs, groups=()):
    with h5py.File(path, "w") as f:
        for key, value in attrs.items():
            f.attrs[key] = value
        for name, value in data.items():
            f[name] = value
        for name in groups:
            f.create_group(name)


def raw_datasets(path):
    with h5py.File(path, "r") as f:
        return {name: f[name][()] for name in NUMERIC + FLAGS if name in f}


def assert_read_as_on_disk(recording, raw):
    """A loaded recording is valid and holds exactly the numbers (and 0/1 flags) that are on disk."""
    assert isinstance(recording, Recording)
    validate(recording)
    fields = {"epm/position": "epm_position", "epm/axis": "epm_axis", "epm/moment": "epm_moment",
              "truth/position": "truth_position", "truth/orientation": "truth_orientation",
              "flags/mag_saturated": "mag_saturated", "flags/accel_saturated": "accel_saturated"}
    for name, value in raw.items():
        loaded = getattr(recording, fields.get(name, name))
        if name in FLAGS:
            assert value.dtype.kind in "biu" and set(np.unique(value).tolist()) <= {0, 1}
            assert loaded.dtype == bool and np.array_equal(loaded, value.astype(bool)), name
        else:
            assert value.dtype.kind in "fiu"
            assert loaded.dtype == np.float64 and np.array_equal(loaded, value.astype(float)), name


def read_or_refuse(path):
    """The reader's answer: a Recording or a RecordingError, and nothing else."""
    try:
        return read_recording(path)
    except RecordingError as exc:
        assert str(path) in str(exc)  # the message names the file
        return None


@SETTINGS
@given(valid_contents())
def test_every_valid_file_loads_exactly(path, contents):
    write(path, *contents)
    recording = read_recording(path)
    assert_read_as_on_disk(recording, raw_datasets(path))


def replacement_arrays():
    """Arrays of any of DTYPES and small shapes, NaN and infinities included."""
    return st.sampled_from(DTYPES).flatmap(
        lambda dtype: hnp.arrays(dtype, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=13)))


ATTRIBUTE_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.floats(allow_nan=True), st.text(max_size=20),
    st.lists(st.integers(0, 2), min_size=1, max_size=3), st.lists(st.floats(allow_nan=True), min_size=1, max_size=4),
    st.sampled_from(["magfg-recording", b"magfg-recording", np.int8(1), np.float64(1.0), np.array([1]),
                     np.array(["magfg-recording"]), "0,0,-9.81"]),
)


@st.composite
def mutated(draw):
    """(datasets, attributes, groups) of a valid recording with one to three defects."""
    data, attrs = draw(valid_contents())
    groups = []
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["delete", "replace", "nan", "flag values", "group", "attribute"]))
        name = draw(st.sampled_from(sorted(set(NUMERIC + FLAGS))))
        if kind == "delete":
            data.pop(name, None)
        elif kind == "replace":
            data[name] = draw(replacement_arrays())
        elif kind == "nan" and name in data and data[name].size and data[name].dtype.kind in "fc":
            index = draw(st.integers(0, data[name].size - 1))
            data[name] = data[name].astype(float).copy()
            data[name].flat[index] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        elif kind == "flag values":
            n = len(data["t"])
            data[draw(st.sampled_from(FLAGS))] = draw(st.sampled_from([
                np.full(n, np.nan), np.zeros(n) + 0.5, np.ones(n), np.array(["True"] * n, dtype="S5"),
                np.full(n, 2, dtype=np.int64), -np.ones(n, dtype=np.int16)]))
        elif kind == "group":
            data.pop(name, None)
            if name.count("/") == 0 or name.split("/")[0] not in {k.split("/")[0] for k in data if "/" in k}:
                groups.append(name)
        else:
            key = draw(st.sampled_from(["format", "version", "gravity"]))
            value = draw(ATTRIBUTE_VALUES)
            if value is None:
                attrs.pop(key, None)
            else:
                attrs[key] = value
    return data, attrs, groups


@SETTINGS
@given(mutated())
def test_a_mutated_file_is_read_as_it_is_or_refused(path, contents):
    data, attrs, groups = contents
    try:
        write(path, data, attrs, groups)
    except (TypeError, ValueError):  # h5py cannot store this combination at all: nothing to read
        return
    recording = read_or_refuse(path)
    if recording is not None:
        assert_read_as_on_disk(recording, raw_datasets(path))


@SETTINGS
@given(valid_contents(), st.floats(0.0, 0.99), st.binary(min_size=1, max_size=64), st.booleans())
def test_a_truncated_or_overwritten_file_is_refused_or_read_as_it_is(path, contents, keep, junk, truncate):
    write(path, *contents)
    content = path.read_bytes()
    cut = int(keep * len(content))
    if truncate:
        path.write_bytes(content[:cut])
    else:
        path.write_bytes(content[:cut] + junk + content[cut + len(junk):])
    recording = read_or_refuse(path)
    if recording is not None:
        assert_read_as_on_disk(recording, raw_datasets(path))
