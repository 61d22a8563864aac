"""A ROS 1 bag or a ROS 2 bag (sqlite3 or MCAP) as a magfg recording (``rosbags``; no ROS install).

Each magnetometer message is a sample, at its header stamp. Its IMU reading is the nearest
one within the map's tolerance; each EPM's pose and the tracker's are interpolated on
SE(3) at the stamp (``magfg.io.rosbag_align``). A sample without one of them is dropped
and counted by reason; so are messages with non-finite values or a non-unit quaternion.
Streams whose stamps are out of order are sorted (counted); repeated stamps keep the
first message (counted). A bag carries no saturation flags: a reading with an axis at its
sensor's rail (``at_rail``) is flagged saturated again, and counted in the report. Units are
checked: a ``MagneticField`` beyond twice the magnetometer's range is not in tesla (µT and
Gauss bags are refused, with words), and the recording's own checks refuse an accelerometer in
g and positions in mm.
"""

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from magfg.io.recording import Recording, RecordingError, validate
from magfg.io.rosbag_decode import decode
from magfg.io.rosbag_align import bracket, interpolate_se3, nearest, sort_stream
from magfg.io.rosbag_topics import AXES, split_tf

IMU, MAG = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped")
TF = "tf2_msgs/msg/TFMessage"
UNIT_QUATERNION_TOLERANCE = 1e-3


class BagError(ValueError):
    """A bag that cannot be read as the topic map says (missing topic, wrong type, wrong units, ...)."""


@dataclass
class ImportReport:
    """What became of the bag's messages: samples kept, drops by reason, stream notes."""

    samples: int = 0
    drops: Counter = field(default_factory=Counter)  # reason -> magnetometer samples dropped
    notes: list = field(default_factory=list)  # lines about the streams (sorted, repeated, invalid messages)

    def lines(self):
        lines = [f"{self.samples} samples kept, {sum(self.drops.values())} dropped"]
        lines += [f"  {count} dropped: {reason}" for reason, count in sorted(self.drops.items())]
        return lines + [f"  {note}" for note in self.notes]


@dataclass
class _Stream:
    """One topic's messages as arrays: stamps (K,) ns and values {name: (K, ...)}."""

    topic: str
    stamps: np.ndarray
    values: dict


def _stamp(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _xyz(v):
    return (v.x, v.y, v.z)


def _xyzw(q):
    return (q.x, q.y, q.z, q.w)


def _extract_imu(message):
    gyro_known = message.angular_velocity_covariance[0] != -1.0
    return _stamp(message.header), {"accel": _xyz(message.linear_acceleration),
                                    "gyro": _xyz(message.angular_velocity), "gyro_known": gyro_known}


def _extract_mag(message):
    return _stamp(message.header), {"field": _xyz(message.magnetic_field)}


def _extract_pose(message):
    msgtype = message.__msgtype__
    if msgtype.endswith("TransformStamped"):
        t = message.transform
        return _stamp(message.header), {"position": _xyz(t.translation), "quaternion": _xyzw(t.rotation)}
    pose = message.pose.pose if msgtype.endswith("WithCovarianceStamped") else message.pose
    return _stamp(message.header), {"position": _xyz(pose.position), "quaternion": _xyzw(pose.orientation)}


def _rosbags_errors():
    """The exception classes rosbags raises on a damaged bag or message."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Rosbag1Error
    from rosbags.rosbag2 import ReaderError as Rosbag2Error
    from rosbags.serde import SerdeError

    return (AnyReaderError, Rosbag1Error, Rosbag2Error, SerdeError)


class BagReader:
    """An open bag (a context manager): its topics, and the messages of the topics asked for as ``_Stream`` s."""

    def __init__(self, path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
        self._reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    def __enter__(self):
        try:
            self._reader.open()
        except _rosbags_errors() + (OSError, ValueError, KeyError) as exc:
            raise BagError(f"{self.path}: not a readable ROS bag ({exc})") from None
        self.topics = {c.topic: c.msgtype for c in self._reader.connections}
        self.ros1 = not self._reader.is2
        return self

    def __exit__(self, *exc):
        self._reader.close()

    def _connections(self, topic, expected, role):
        if topic not in self.topics:
            known = ", ".join(f"{t} ({m})" for t, m in sorted(self.topics.items())) or "none"
            raise BagError(f"{self.path}: no topic {topic} ({role}); the bag has: {known}")
        if self.topics[topic] not in expected:
            raise BagError(f"{self.path}: topic {topic} ({role}) carries {self.topics[topic]}, "
                           f"expected {' or '.join(expected)}")
        return [c for c in self._reader.connections if c.topic == topic]

    def streams(self, requests):
        """One ``_Stream`` per request (topic spec, role, kind: "imu", "mag" or "pose"; ``/tf:FRAME`` allowed), read in one pass."""
        plans = []  # per request: (connections, child frame or None, extract)
        for spec, role, kind in requests:
            topic, frame = split_tf(spec) if kind == "pose" else (spec, None)
            expected = {"imu": (IMU,), "mag": (MAG,), "pose": (TF,) if frame else POSE_TYPES}[kind]
            extract = {"imu": _extract_imu, "mag": _extract_mag, "pose": _extract_pose}[kind]
            plans.append((self._connections(topic, expected, role), frame, extract))
        raws = {c.id: [] for plan in plans for c in plan[0]}
        connections = {c.id: c for plan in plans for c in plan[0]}
        try:
            for connection, _, raw in self._reader.messages(connections=list(connections.values())):
                raws[connection.id].append(raw)
            return [self._stream(request, *self._decoded(plan, raws)) for request, plan in zip(requests, plans)]
        except _rosbags_errors() as exc:
            raise BagError(f"{self.path}: damaged bag or message ({type(exc).__name__}: {exc})") from None

    def _reference(self, msgtype, frame, extract):
        """The general path: serialized message -> [(stamp ns, {name: value})]."""
        def read(raw):
            message = self._reader.deserialize(raw, msgtype)
            items = [tf for tf in message.transforms if tf.child_frame_id == frame] if frame else [message]
            return [extract(item) for item in items]
        return read

    def _decoded(self, plan, raws):
        """(stamps (K,) ns, {name: (K, ...)}) of a request's messages in bag order."""
        connections, frame, extract = plan
        pieces = []  # (bag order key, stamps, values)
        for connection in connections:
            read = self._reference(connection.msgtype, frame, extract)
            messages = list(raws[connection.id])  # entries decoded in groups are set to None
            lengths = np.array([len(r) for r in messages])
            for length in ([] if frame else np.unique(lengths)):
                index = np.flatnonzero(lengths == length)
                group = [messages[i] for i in index]
                decoded = decode(group, connection.msgtype, self.ros1, lambda raw: read(raw)[0])
                if decoded is not None:
                    pieces.append((index, *decoded))
                    for i in index:
                        messages[i] = None
            for i, raw in enumerate(messages):
                if raw is not None:
                    for stamp, values in read(raw):
                        pieces.append((np.array([i]), np.array([stamp]),
                                       {k: np.asarray(v)[None] for k, v in values.items()}))
        if not pieces:
            return np.zeros(0, dtype=np.int64), None
        order = np.argsort(np.concatenate([p[0] for p in pieces]), kind="stable")
        stamps = np.concatenate([p[1] for p in pieces]).astype(np.int64)[order]
        values = {k: np.concatenate([p[2][k] for p in pieces])[order] for k in pieces[0][2]}
        return stamps, values

    def _stream(self, request, stamps, values):
        spec, role, kind = request
        if values is None:
            topic, frame = split_tf(spec) if kind == "pose" else (spec, None)
            where = f"transforms to frame {frame} on {topic}" if frame else f"messages on {topic}"
            raise BagError(f"{self.path}: no {where} ({role})")
        return _Stream(spec, stamps, values)


def _clean(stream, report, role):
    """The stream sorted by stamp, without repeated stamps and invalid messages (each counted in notes)."""
    finite = np.all([np.all(np.isfinite(v.reshape(len(v), -1)), axis=1) for v in stream.values.values()
                     if v.dtype.kind == "f"], axis=0)
    valid = finite
    if "quaternion" in stream.values:
        norm = np.linalg.norm(np.where(finite[:, None], stream.values["quaternion"], 0.0), axis=1)
        unit = np.abs(norm - 1.0) <= UNIT_QUATERNION_TOLERANCE
        if np.count_nonzero(finite & ~unit):
            report.notes.append(f"{role} ({stream.topic}): {np.count_nonzero(finite & ~unit)} message(s) with a "
                                "non-unit quaternion left out")
        valid = finite & unit
    if np.count_nonzero(~finite):
        report.notes.append(f"{role} ({stream.topic}): {np.count_nonzero(~finite)} message(s) with NaN/inf left out")
    stamps = stream.stamps[valid]
    order, out_of_order, repeated = sort_stream(stamps)
    if out_of_order:
        report.notes.append(f"{role} ({stream.topic}): stamps out of order {out_of_order} time(s); sorted by stamp")
    if repeated:
        report.notes.append(f"{role} ({stream.topic}): {repeated} message(s) repeating an earlier stamp left out")
    index = np.flatnonzero(valid)[order]
    if len(index) == 0:
        raise BagError(f"{role} ({stream.topic}): no valid message")
    return _Stream(stream.topic, stream.stamps[index], {k: v[index] for k, v in stream.values.items()})


def _rotations(quaternion_xyzw):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(quaternion_xyzw).as_matrix()


def _check_field_units(field, topic, field_range):
    peak = float(np.max(np.abs(field)))
    if peak > 2.0 * field_range:
        raise BagError(f"MagneticField on {topic} reaches {peak:.4g}, beyond twice the magnetometer's "
                       f"{field_range:g} T range: sensor_msgs/MagneticField is in tesla, and this bag looks like "
                       "µT (multiply by 1e-6) or Gauss (multiply by 1e-4); convert it before importing")


def at_rail(values, full_range, lsb):
    """(N,) bool: readings (N, 3) with an axis at the sensor's rail, the smaller of its range and
    the int16 output's reach (e.g. the LSM6DS3's ±2 g ends at 32767 × 0.061 mg), within half an
    LSB. A bag carries no saturation flags, and a clipped reading would otherwise pass as a good one."""
    rail = min(float(full_range), np.iinfo(np.int16).max * float(lsb)) - 0.5 * float(lsb)  # int16 registers
    return np.any(np.abs(values) >= rail, axis=-1)


def _pose_at(stream, anchor, tolerance_ns):
    i0, i1, w, ok = bracket(anchor, stream.stamps, tolerance_ns)
    R, p = interpolate_se3(_rotations(stream.values["quaternion"]), stream.values["position"], i0, i1, w)
    return R, p, ok


def import_bag(path, topics, rig):
    """(``Recording``, ``ImportReport``) of the bag at ``path`` read with ``topics`` (a ``TopicMap``) on ``rig``.

    The EPM moments are the map's, or the rig file's moment for every EPM.
    """
    report = ImportReport()
    tolerance_ns = int(round(topics.tolerance * 1e9))
    requests = [(topics.mag_topic, "magnetometer", "mag"), (topics.imu_topic, "IMU", "imu")]
    requests += [(t, f"EPM {j + 1} pose", "pose") for j, t in enumerate(topics.epm_topics)]
    requests += [(topics.truth_topic, "tracker pose", "pose")] if topics.truth_topic else []
    with BagReader(path) as bag:
        streams = bag.streams(requests)
    mag, imu, epms = streams[0], streams[1], streams[2:2 + len(topics.epm_topics)]
    truth = streams[-1] if topics.truth_topic else None
    mag = _clean(mag, report, "magnetometer")
    _check_field_units(mag.values["field"], topics.mag_topic, rig.magnetometer.range)
    imu = _clean(imu, report, "IMU")
    epms = [_clean(s, report, f"EPM {j + 1} pose") for j, s in enumerate(epms)]
    truth = _clean(truth, report, "tracker pose") if truth is not None else None

    anchor = mag.stamps
    keep = np.ones(len(anchor), dtype=bool)

    def require(ok, reason):
        report.drops[reason] += int(np.count_nonzero(keep & ~ok))
        keep[:] = keep & ok

    imu_index, imu_ok = nearest(anchor, imu.stamps, tolerance_ns)
    require(imu_ok, f"no IMU reading within {topics.tolerance:g} s")
    axis_column = AXES.index(topics.epm_axis)
    epm_position, epm_axis = [], []
    for j, stream in enumerate(epms):
        R, p, ok = _pose_at(stream, anchor, tolerance_ns)
        require(ok, f"no EPM {j + 1} pose before and after within {topics.tolerance:g} s")
        epm_position.append(p)
        epm_axis.append(R[:, :, axis_column])
    if truth is not None:
        R_truth, p_truth, ok = _pose_at(truth, anchor, tolerance_ns)
        require(ok, f"no tracker pose before and after within {topics.tolerance:g} s")
    report.drops = Counter({r: c for r, c in report.drops.items() if c})
    if not np.any(keep):
        raise BagError(f"{path}: no magnetometer sample has an IMU reading and every pose within "
                       f"{topics.tolerance:g} s: " + "; ".join(f"{c} {r}" for r, c in report.drops.items()))
    report.samples = int(np.count_nonzero(keep))
    recording = _recording(path, topics, rig, anchor[keep], mag.values["field"][keep],
                           {k: v[imu_index[keep]] for k, v in imu.values.items()},
                           np.stack(epm_position, axis=1)[keep], np.stack(epm_axis, axis=1)[keep],
                           None if truth is None else (R_truth[keep], p_truth[keep]), report)
    return recording, report


def _recording(path, topics, rig, stamps, field, imu, epm_position, epm_axis, truth, report):
    from scipy.spatial.transform import Rotation

    gyro = imu["gyro"] if np.all(imu["gyro_known"]) else None
    if gyro is None and np.any(imu["gyro_known"]):
        report.notes.append("IMU: angular velocity unknown (covariance[0] = -1) on some readings: written without gyro")
    m = epm_position.shape[1]
    moment = np.full(m, rig.epm.moment) if topics.moments is None else np.asarray(topics.moments, dtype=float)
    flags = {"mag_saturated": at_rail(field, rig.magnetometer.range, rig.magnetometer.lsb),
             "accel_saturated": at_rail(imu["accel"], rig.imu.accel_range, rig.imu.accel_lsb),
             "gyro_saturated": None if gyro is None else at_rail(gyro, rig.imu.gyro_range, rig.imu.gyro_lsb)}
    for sensor, flagged in zip(("magnetometer", "accelerometer", "gyroscope"), flags.values()):
        if flagged is not None and flagged.any():
            report.notes.append(f"{sensor}: {np.count_nonzero(flagged)} reading(s) at the range's rail, flagged saturated")
    recording = Recording(
        t=stamps / 1e9, accel=imu["accel"], mag=field, epm_position=epm_position, epm_axis=epm_axis,
        epm_moment=moment, gravity=np.asarray(rig.gravity_world, dtype=float), gyro=gyro, **flags,
        truth_position=None if truth is None else truth[1],
        truth_orientation=None if truth is None else Rotation.from_matrix(truth[0]).as_quat(scalar_first=True),
        attrs={"source": "magfg import", "bag": str(path), "epm_axis": topics.epm_axis})
    try:
        validate(recording, source=f"bag {path}")
    except RecordingError as exc:
        raise BagError(str(exc)) from None
    return recording
