"""The appendable recording writer: flushed chunks that read back exactly, and a readable prefix after SIGKILL."""

import dataclasses
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.core.sample import Sample
from magfg.io.recording import RecordingError, read_recording
from magfg.io.recording_writer import RecordingWriter

GRAVITY = np.array([0.0, 0.0, -9.81])
MOMENT = np.array([10.0, 12.0])


def sample(i):
    """Sample i of a deterministic sequence: t = 0.02 i s, values that encode i."""
    return Sample(t=0.02 * i, accel=np.array([0.0, 0.1 * (i % 7), 9.81]), mag=np.array([1e-3, -1e-6 * i, 2e-4]),
                  epm_position=np.array([[0.25, 0.001 * (i % 100), 0.0], [-0.25, 0.0, 0.02]]),
                  epm_axis=np.array([[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]]), gyro=np.array([0.0, 0.0, 1e-3 * (i % 5)]),
                  mag_saturated=i % 11 == 0, accel_saturated=i % 13 == 0, gyro_saturated=i % 17 == 3)


def check_prefix(recording, n):
    expected = [sample(i) for i in range(n)]
    assert recording.n_samples == n
    np.testing.assert_array_equal(recording.t, [s.t for s in expected])
    np.testing.assert_array_equal(recording.mag, [s.mag for s in expected])
    np.testing.assert_array_equal(recording.epm_position, [s.epm_position for s in expected])
    np.testing.assert_array_equal(recording.gyro, [s.gyro for s in expected])
    np.testing.assert_array_equal(recording.mag_saturated, [s.mag_saturated for s in expected])
    np.testing.assert_array_equal(recording.accel_saturated, [s.accel_saturated for s in expected])
    np.testing.assert_array_equal(recording.flags("gyro_saturated"), [s.gyro_saturated for s in expected])


def test_chunks_append_and_read_back_exactly_with_truth_and_attributes(tmp_path):
    path = tmp_path / "rec.h5"
    rotation = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    with RecordingWriter(path, MOMENT, GRAVITY, {"source": "test", "seed": 4}, (rotation, [0.01, 0.02, -0.03]),
                         chunk=7) as writer:
        for i in range(6):
            writer.append(sample(i))
        assert writer.written == 0 and not path.exists()  # no file before the first full chunk
        for i in range(6, 30):
            writer.append(sample(i))
        assert writer.written == 28  # four chunks of 7 on disk, 2 samples pending
    assert writer.written == 30
    recording = read_recording(path)
    check_prefix(recording, 30)
    np.testing.assert_array_equal(recording.epm_moment, MOMENT)
    np.testing.assert_array_equal(recording.gravity, GRAVITY)
    assert recording.attrs["source"] == "test" and recording.attrs["seed"] == 4
    np.testing.assert_allclose(recording.truth_position, np.tile([0.01, 0.02, -0.03], (30, 1)))
    back = Rotation.from_quat(recording.truth_orientation[-1], scalar_first=True).as_matrix()
    np.testing.assert_allclose(back, rotation, atol=1e-12)


def test_invalid_samples_are_refused_before_they_reach_the_file(tmp_path):
    writer = RecordingWriter(tmp_path / "rec.h5", MOMENT, GRAVITY, chunk=2)
    writer.append(sample(0))
    writer.append(sample(1))
    writer.append(sample(1))  # not after the last written
    with pytest.raises(RecordingError, match="not after the last written"):
        writer.append(sample(2))
    bad = sample(3)
    bad.mag = np.array([np.nan, 0.0, 0.0])
    writer.append(bad)
    with pytest.raises(RecordingError, match="NaN"):
        writer.close()
    check_prefix(read_recording(tmp_path / "rec.h5"), 2)
    with pytest.raises(ValueError, match="at least 1"):
        RecordingWriter(tmp_path / "x.h5", MOMENT, GRAVITY, chunk=0)


def test_samples_without_gyro_write_no_gyro_dataset_and_a_mix_is_refused(tmp_path):
    """A session without a gyroscope reads back without one (not as a sensor reading zero rate);
    a gyro reading that appears or vanishes mid-session is an error naming the sample."""
    path = tmp_path / "rec.h5"
    with RecordingWriter(path, MOMENT, GRAVITY, chunk=3) as writer:
        for i in range(5):
            writer.append(dataclasses.replace(sample(i), gyro=None))
        with pytest.raises(RecordingError, match=r"t = 0\.1 s has a gyro reading and the first sample did not"):
            writer.append(sample(5))
    recording = read_recording(path)
    assert recording.gyro is None and recording.n_samples == 5
    writer = RecordingWriter(tmp_path / "other.h5", MOMENT, GRAVITY)
    writer.append(sample(0))
    with pytest.raises(RecordingError, match="lacks a gyro reading and the first sample had one"):
        writer.append(dataclasses.replace(sample(1), gyro=None))


WRITER = """
import sys
sys.path.insert(0, {tests!r})
from test_recording_writer import GRAVITY, MOMENT, sample
from magfg.io.recording_writer import RecordingWriter
writer = RecordingWriter({path!r}, MOMENT, GRAVITY, chunk=25)
i = 0
while True:
    writer.append(sample(i))
    i += 1
    if i % 25 == 0:
        print(i, flush=True)
"""


@pytest.mark.parametrize("kill_after", [50, 125, 400])
def test_sigkill_while_writing_leaves_a_readable_prefix(tmp_path, kill_after):
    path = tmp_path / "rec.h5"
    code = WRITER.format(tests=os.path.dirname(__file__), path=str(path))
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        while int(process.stdout.readline() or 0) < kill_after:  # flushed this many; it goes on writing
            assert process.poll() is None
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        process.stdout.close()
    recording = read_recording(path)  # killed at some point in a later chunk: the flushed prefix reads back
    assert recording.n_samples >= kill_after and recording.n_samples % 25 == 0
    check_prefix(recording, recording.n_samples)
