"""An appendable magfg recording (format version 1, docs/recording-format.md), written in flushed chunks.

``RecordingWriter`` collects samples and, every ``chunk`` samples, appends them to
resizable chunked HDF5 datasets and flushes the file, so that a process killed at any
moment (SIGKILL included) leaves a file that ``read_recording`` accepts, holding every
sample up to the last flushed chunk. The file is created at the first flush (a run
killed before it leaves no file). Plain HDF5 (not SWMR, whose writer-open flag would
make a killed writer's file unopenable without h5clear); HDF5 writes its metadata only
when flushed, so between flushes the file on disk is the one of the last flush plus
unreferenced bytes at its end. Each chunk is validated before it is written (shapes,
finiteness, time order, units), so no invalid sample reaches the file. The optional ``gyro``
dataset and its saturation flags are written when the samples carry gyro readings (the first
sample decides); a sample that differs from the first in that is refused, since a missing
reading written as zero would read back as a sensor that does not turn.
"""

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from magfg.io.recording import FORMAT, VERSION, Recording, RecordingError, validate

DEFAULT_CHUNK = 50  # samples: 1 s at 50 Hz


class RecordingWriter:
    """Append ``magfg.core.sample.Sample`` objects to the recording at ``path`` (a context manager).

    epm_moment (m,) A·m²; gravity (3,) m/s², world; truth (rotation (3, 3) world from
    sensor, position (3,) m) of a static pose, written for every sample, or a callable of the
    sample times (n,) s giving (rotation (n, 3, 3), position (n, 3)), or None.
    """

    def __init__(self, path, epm_moment, gravity, attrs=None, truth=None, chunk=DEFAULT_CHUNK):
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1 sample, got {chunk}")
        self.path = path
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        self.gravity = np.asarray(gravity, dtype=float)
        self.attrs = dict(attrs or {})
        self.truth = truth if truth is None or callable(truth) else (lambda t, static=truth: static)
        self.chunk = chunk
        self.written = 0  # samples on disk
        self._pending = []
        self._file = None
        self._last_t = -np.inf
        self._has_gyro = None  # whether the samples carry gyro readings (set by the first sample)

    def append(self, sample):
        """Add one sample; a full chunk is written and flushed. RecordingError if the chunk is invalid,
        or if the sample has a gyro reading where the first had none, or the other way round."""
        has_gyro = sample.gyro is not None
        if self._has_gyro is None:
            self._has_gyro = has_gyro
        elif has_gyro != self._has_gyro:
            raise RecordingError(f"{self.path}: the sample at t = {sample.t!r} s {'has' if has_gyro else 'lacks'} a gyro "
                                 f"reading and the first sample {'did not' if has_gyro else 'had one'}; a recording's "
                                 f"samples all carry one or none")
        self._pending.append(sample)
        if len(self._pending) >= self.chunk:
            self.flush()

    def _chunk_recording(self, samples):
        n = len(samples)
        rec = Recording(
            t=np.array([s.t for s in samples], dtype=float),
            accel=np.array([s.accel for s in samples], dtype=float),
            mag=np.array([s.mag for s in samples], dtype=float),
            epm_position=np.array([s.epm_position for s in samples], dtype=float),
            epm_axis=np.array([s.epm_axis for s in samples], dtype=float),
            epm_moment=self.epm_moment, gravity=self.gravity,
            gyro=np.array([s.gyro for s in samples], dtype=float) if self._has_gyro else None,
            mag_saturated=np.array([bool(s.mag_saturated) for s in samples]),
            accel_saturated=np.array([bool(s.accel_saturated) for s in samples]),
            gyro_saturated=np.array([bool(s.gyro_saturated) for s in samples]) if self._has_gyro else None,
        )
        if self.truth is not None:
            rotation, position = self.truth(rec.t)
            rec.truth_position = np.broadcast_to(np.asarray(position, dtype=float), (n, 3)).copy()
            rec.truth_orientation = np.broadcast_to(Rotation.from_matrix(rotation).as_quat(scalar_first=True), (n, 4)).copy()
        validate(rec, source=f"{self.path} (samples {self.written}..{self.written + n - 1})")
        if rec.t[0] <= self._last_t:
            raise RecordingError(f"{self.path}: sample time {rec.t[0]!r} s is not after the last written {self._last_t!r} s")
        return rec

    def _datasets(self, rec):
        gyro = {} if rec.gyro is None else {"gyro": rec.gyro, "flags/gyro_saturated": rec.gyro_saturated}
        return {"t": rec.t, "accel": rec.accel, "mag": rec.mag, **gyro,
                "epm/position": rec.epm_position, "epm/axis": rec.epm_axis,
                "flags/mag_saturated": rec.mag_saturated, "flags/accel_saturated": rec.accel_saturated,
                **({} if rec.truth_position is None else
                   {"truth/position": rec.truth_position, "truth/orientation": rec.truth_orientation})}

    def _create(self, datasets):
        f = h5py.File(self.path, "w")
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["gravity"] = self.gravity
        for key, value in self.attrs.items():
            f.attrs[key] = value
        f.create_dataset("epm/moment", data=self.epm_moment)
        for name, value in datasets.items():
            f.create_dataset(name, shape=(0, *value.shape[1:]), maxshape=(None, *value.shape[1:]),
                             chunks=(self.chunk, *value.shape[1:]), dtype=value.dtype)
        return f

    def flush(self):
        """Write the samples collected since the last flush and flush the file."""
        if not self._pending:
            return
        samples, self._pending = self._pending, []
        rec = self._chunk_recording(samples)
        datasets = self._datasets(rec)
        if self._file is None:
            self._file = self._create(datasets)
        n = self.written + len(samples)
        for name, value in datasets.items():
            dataset = self._file[name]
            dataset.resize(n, axis=0)
            dataset[self.written:n] = value
        self._file.flush()
        self.written, self._last_t = n, float(rec.t[-1])

    def close(self):
        """Write what is left and close the file; safe to call twice."""
        try:
            self.flush()
        finally:
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
