"""Vectorized decoding of the fixed-layout stamped messages magfg imports, straight from serialized bytes.

A stamped ``Imu``, ``MagneticField``, ``PoseStamped``, ``PoseWithCovarianceStamped`` or
``TransformStamped`` is a header (stamp at bytes 4..12 in both ROS 1 and little-endian
CDR: after the ROS 1 sequence number or the CDR encapsulation), strings, then only
float64s, which therefore are the message's last 8·n bytes. Messages of one connection
and one length are decoded together with numpy; each such group is checked against the
general deserializer on its first message, and ``decode`` returns None for a group it
cannot vouch for (the caller then deserializes those messages one by one).
"""

import numpy as np

# msgtype -> number of trailing float64s
TRAILING_DOUBLES = {
    "sensor_msgs/msg/Imu": 37,
    "sensor_msgs/msg/MagneticField": 12,
    "geometry_msgs/msg/PoseStamped": 7,
    "geometry_msgs/msg/PoseWithCovarianceStamped": 43,
    "geometry_msgs/msg/TransformStamped": 7,
}
# msgtype -> {value name: slice or index into the trailing float64s}
_FIELDS = {
    "sensor_msgs/msg/Imu": {"gyro": slice(13, 16), "gyro_covariance0": 16, "accel": slice(25, 28)},
    "sensor_msgs/msg/MagneticField": {"field": slice(0, 3)},
    "geometry_msgs/msg/PoseStamped": {"position": slice(0, 3), "quaternion": slice(3, 7)},
    "geometry_msgs/msg/PoseWithCovarianceStamped": {"position": slice(0, 3), "quaternion": slice(3, 7)},
    "geometry_msgs/msg/TransformStamped": {"position": slice(0, 3), "quaternion": slice(3, 7)},
}


def _decode_group(raws, msgtype, ros1):
    """(stamps (K,) int64 ns, {name: array}) of equal-length messages, or None if the layout does not hold."""
    n = TRAILING_DOUBLES[msgtype]
    data = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), -1)
    if data.shape[1] < 16 + 8 * n or (not ros1 and np.any(data[:, 1] != 1)):  # CDR little-endian only
        return None
    stamp = np.ascontiguousarray(data[:, 4:12]).view("<u4").astype(np.int64)
    doubles = np.ascontiguousarray(data[:, -8 * n:]).view("<f8")
    values = {name: doubles[:, where] for name, where in _FIELDS[msgtype].items()}
    if msgtype.endswith("Imu"):
        values["gyro_known"] = values.pop("gyro_covariance0") != -1.0
    return stamp[:, 0] * 1_000_000_000 + stamp[:, 1], values


def decode(raws, msgtype, ros1, reference):
    """Decode ``raws`` (serialized messages of one connection and length) of ``msgtype``.

    ``reference(raw)`` is the general path: (stamp ns, {name: value}) of one message; the
    group is accepted only if its first message decodes to exactly that. None if not.
    """
    if msgtype not in TRAILING_DOUBLES:
        return None
    decoded = _decode_group(raws, msgtype, ros1)
    if decoded is None:
        return None
    stamps, values = decoded
    stamp, expected = reference(raws[0])
    if stamp != stamps[0] or set(expected) != set(values):
        return None
    if not all(np.array_equal(np.asarray(expected[k]), values[k][0]) for k in values):
        return None
    return stamps, values
