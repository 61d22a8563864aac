"""A magfg recording as a ROS bag (``rosbags``; no ROS install): ROS 1 ``.bag`` or a ROS 2 bag (MCAP or sqlite3).

Topics (frames named in ``header.frame_id``), each message stamped with the sample's time:

- ``/imu`` ``sensor_msgs/Imu``: specific force (m/s²) and angular velocity (rad/s), sensor
  frame; orientation unknown (``orientation_covariance[0] = -1``), and so is the angular
  velocity of a recording without gyroscope (``angular_velocity_covariance[0] = -1``).
- ``/mag`` ``sensor_msgs/MagneticField``: field in T, sensor frame.
- ``/epmJ/pose`` ``geometry_msgs/PoseStamped`` (J = 1..m): EPM centre (m) and an orientation
  whose z axis is the magnetisation axis, world frame.
- ``/tracker/pose`` ``geometry_msgs/PoseStamped``: the truth pose, world from sensor, when present.

Saturation flags have no field in these messages and are not written (the count is returned).
``default_topic_map`` is the map that imports such a bag back.
"""

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from magfg.io.rosbag_topics import TopicMap

FORMATS = ("ros1", "ros2-mcap", "ros2-sqlite3")
IMU_TOPIC, MAG_TOPIC, TRUTH_TOPIC = "/imu", "/mag", "/tracker/pose"
WORLD_FRAME, SENSOR_FRAME = "world", "sensor"


def epm_topic(j):
    """The pose topic of EPM j (0-based)."""
    return f"/epm{j + 1}/pose"


def default_topic_map(n_epms, has_truth):
    """The topic map of a bag written by ``write_bag``."""
    return TopicMap(imu_topic=IMU_TOPIC, mag_topic=MAG_TOPIC, epm_topics=tuple(epm_topic(j) for j in range(n_epms)),
                    truth_topic=TRUTH_TOPIC if has_truth else None)


def format_for(path):
    """The bag format a path names by default: ``.bag`` is ROS 1, anything else a ROS 2 MCAP bag folder."""
    return "ros1" if str(path).endswith(".bag") else "ros2-mcap"


def axis_orientations(axis):
    """Quaternions (…, 4) x, y, z, w of the shortest rotations taking the z axis to unit ``axis`` (…, 3)."""
    axis = np.asarray(axis, dtype=float)
    z = np.broadcast_to([0.0, 0.0, 1.0], axis.shape)
    half = z + axis
    norm = np.linalg.norm(half, axis=-1, keepdims=True)
    opposite = norm[..., 0] < 1e-9  # axis = −z: half a turn about x
    half = np.where(opposite[..., None], [1.0, 0.0, 0.0], half / np.where(norm == 0, 1.0, norm))
    xyz = np.cross(z, half)
    w = np.sum(z * half, axis=-1, keepdims=True)
    q = np.concatenate([np.where(opposite[..., None], [1.0, 0.0, 0.0], xyz), np.where(opposite[..., None], 0.0, w)], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def stamps_ns(t):
    """Sample times (s) as integer nanoseconds; negative times cannot be bag stamps."""
    t = np.asarray(t, dtype=float)
    if np.any(t < 0):
        raise ValueError(f"the recording starts at t = {t[0]:g} s: bag stamps cannot be negative")
    return np.round(t * 1e9).astype(np.int64)


class _Messages:
    """Builds the messages of one typestore (ROS 1 headers carry a sequence number)."""

    def __init__(self, typestore, ros1):
        self.types, self.ros1 = typestore.types, ros1

    def header(self, ns, frame, seq):
        stamp = self.types["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))
        Header = self.types["std_msgs/msg/Header"]
        return Header(seq=seq, stamp=stamp, frame_id=frame) if self.ros1 else Header(stamp=stamp, frame_id=frame)

    def vector(self, v):
        return self.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def pose(self, header, position, quaternion_xyzw):
        g = self.types
        point = g["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2]))
        x, y, z, w = (float(c) for c in quaternion_xyzw)
        quaternion = g["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)
        return g["geometry_msgs/msg/PoseStamped"](header=header, pose=g["geometry_msgs/msg/Pose"](position=point,
                                                                                              orientation=quaternion))

    def imu(self, header, accel, gyro):
        unknown = np.zeros(9)
        unknown[0] = -1.0
        return self.types["sensor_msgs/msg/Imu"](
            header=header, orientation=self.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=unknown, angular_velocity=self.vector(np.zeros(3) if gyro is None else gyro),
            angular_velocity_covariance=unknown.copy() if gyro is None else np.zeros(9),
            linear_acceleration=self.vector(accel), linear_acceleration_covariance=np.zeros(9))

    def magnetic_field(self, header, field):
        return self.types["sensor_msgs/msg/MagneticField"](header=header, magnetic_field=self.vector(field),
                                                           magnetic_field_covariance=np.zeros(9))


def _open_writer(path, fmt):
    from rosbags.typesys import Stores, get_typestore

    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        return Writer(Path(path)), get_typestore(Stores.ROS1_NOETIC), True
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
    return Writer(Path(path), version=9, storage_plugin=plugin), get_typestore(Stores.ROS2_HUMBLE), False


def write_bag(path, recording, fmt=None):
    """Write ``recording`` to a bag at ``path`` in ``fmt`` (``FORMATS``; default by ``format_for``).

    Returns the number of saturation flags set in the recording, which the bag cannot carry.
    """
    fmt = fmt or format_for(path)
    if fmt not in FORMATS:
        raise ValueError(f"unknown bag format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if Path(path).exists():
        raise ValueError(f"{path} exists; a bag is never overwritten: remove it or write elsewhere")
    ns = stamps_ns(recording.t)
    writer, typestore, ros1 = _open_writer(path, fmt)
    build = _Messages(typestore, ros1)
    serialize = typestore.serialize_ros1 if ros1 else typestore.serialize_cdr
    epm_q = axis_orientations(recording.epm_axis)
    truth_q = (Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_quat()
               if recording.has_truth else None)
    with writer:
        def connection(topic, msgtype):
            return writer.add_connection(topic, msgtype, typestore=typestore)

        imu = connection(IMU_TOPIC, "sensor_msgs/msg/Imu")
        mag = connection(MAG_TOPIC, "sensor_msgs/msg/MagneticField")
        epms = [connection(epm_topic(j), "geometry_msgs/msg/PoseStamped") for j in range(recording.n_epms)]
        truth = connection(TRUTH_TOPIC, "geometry_msgs/msg/PoseStamped") if truth_q is not None else None
        for i, stamp in enumerate(ns):
            stamp = int(stamp)
            gyro = None if recording.gyro is None else recording.gyro[i]
            messages = [(imu, build.imu(build.header(stamp, SENSOR_FRAME, i), recording.accel[i], gyro)),
                        (mag, build.magnetic_field(build.header(stamp, SENSOR_FRAME, i), recording.mag[i]))]
            messages += [(c, build.pose(build.header(stamp, WORLD_FRAME, i), recording.epm_position[i, j], epm_q[i, j]))
                         for j, c in enumerate(epms)]
            if truth is not None:
                messages.append((truth, build.pose(build.header(stamp, WORLD_FRAME, i), recording.truth_position[i],
                                                   truth_q[i])))
            for conn, message in messages:
                writer.write(conn, stamp, serialize(message, conn.msgtype))
    flags = [recording.mag_saturated, recording.accel_saturated, recording.gyro_saturated]
    return int(sum(np.count_nonzero(f) for f in flags if f is not None))
