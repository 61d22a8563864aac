"""The recorded session: the paired samples of a live run as a magfg recording (docs/recording-format.md)."""

import numpy as np
from scipy.spatial.transform import Rotation

from magfg.io.recording import Recording


def session_recording(samples, epm_moment, gravity, truth=None, attrs=None):
    """A ``Recording`` of ``samples`` (run-time s), with truth if given: (rotation (3, 3), position (3,)) of a
    static pose, or a callable of the sample times (n,) giving (rotation (n, 3, 3), position (n, 3))."""
    if not samples:
        raise ValueError("no samples were paired, so there is no session to record")
    n = len(samples)
    rec = Recording(
        t=np.array([s.t for s in samples]),
        accel=np.array([s.accel for s in samples]),
        mag=np.array([s.mag for s in samples]),
        epm_position=np.array([s.epm_position for s in samples]),
        epm_axis=np.array([s.epm_axis for s in samples]),
        epm_moment=np.asarray(epm_moment, dtype=float),
        gravity=np.asarray(gravity, dtype=float),
        gyro=None if any(s.gyro is None for s in samples) else np.array([s.gyro for s in samples]),
        mag_saturated=np.array([s.mag_saturated for s in samples]),
        accel_saturated=np.array([s.accel_saturated for s in samples]),
        attrs=dict(attrs or {}),
    )
    if truth is not None:
        rotation, position = truth(rec.t) if callable(truth) else truth
        rec.truth_position = np.broadcast_to(np.asarray(position, dtype=float), (n, 3)).copy()
        quaternion = Rotation.from_matrix(rotation).as_quat(scalar_first=True)
        rec.truth_orientation = np.broadcast_to(quaternion, (n, 4)).copy()
    return rec
