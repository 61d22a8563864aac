"""Which bag topics hold what: the topic map of ``magfg import`` (flags or a small TOML file).

A map names the ``sensor_msgs/Imu`` topic (accelerometer, gyroscope), the
``sensor_msgs/MagneticField`` topic, one pose topic per EPM (in EPM order) and optionally
the tracker's pose topic (the recording's ``truth/``). A pose topic carries
``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped`` or ``TransformStamped``, or is a
tf frame written ``/tf:CHILD_FRAME`` (a ``tf2_msgs/TFMessage`` topic and the child frame
whose transforms to take). Each EPM's magnetisation axis is the named body axis (x, y or z)
of its pose's frame. The TOML file holds the same keys as the flags::

    imu_topic = "/imu"
    mag_topic = "/mag"
    epm_topics = ["/epm1/pose", "/epm2/pose"]
    epm_axis = "z"
    moments = [50.0, 50.0]      # A·m², optional (default: the rig file's)
    truth_topic = "/tracker/pose"   # optional
    tolerance = 0.02            # s, optional
"""

import tomllib
from dataclasses import dataclass

AXES = ("x", "y", "z")
DEFAULT_TOLERANCE = 0.02  # s: one period of a 50 Hz stream
_KEYS = {"imu_topic": str, "mag_topic": str, "epm_topics": list, "epm_axis": str, "moments": list,
         "truth_topic": str, "tolerance": (int, float)}


@dataclass(frozen=True)
class TopicMap:
    """Topics of one bag, each EPM's axis (body axis of its pose frame) and moments (A·m², None: the rig's)."""

    imu_topic: str
    mag_topic: str
    epm_topics: tuple
    epm_axis: str = "z"
    moments: tuple | None = None
    truth_topic: str | None = None
    tolerance: float = DEFAULT_TOLERANCE  # s: largest time from a magnetometer stamp to the IMU and pose stamps used

    def __post_init__(self):
        if not self.epm_topics:
            raise ValueError("no EPM pose topic: give --epm-topic once per EPM (in EPM order)")
        if self.epm_axis not in AXES:
            raise ValueError(f"EPM axis {self.epm_axis!r} is not one of x, y, z")
        if self.moments is not None:
            if len(self.moments) != len(self.epm_topics):
                raise ValueError(f"{len(self.moments)} moment(s) for {len(self.epm_topics)} EPM topic(s): "
                                 "give --moment once per EPM or not at all")
            if not all(m > 0 for m in self.moments):
                raise ValueError(f"EPM moments must be positive A·m², got {list(self.moments)}")
        if not self.tolerance > 0:
            raise ValueError(f"the time tolerance must be positive seconds, got {self.tolerance}")
        topics = [self.imu_topic, self.mag_topic, *self.epm_topics] + ([self.truth_topic] if self.truth_topic else [])
        repeated = sorted({t for t in topics if topics.count(t) > 1})
        if repeated:
            raise ValueError(f"topic(s) {', '.join(repeated)} named for more than one role")


def split_tf(topic):
    """(bag topic, child frame or None) of a pose topic spec: ``/tf:epm1`` → ("/tf", "epm1")."""
    name, _, frame = topic.partition(":")
    return name, (frame or None)


def read_topic_file(path):
    """The keys of a topic-map TOML file, checked for name and type; ValueError naming the file."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such topic-map file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(_KEYS)}")
    for key, value in data.items():
        if not isinstance(value, _KEYS[key]) or isinstance(value, bool):
            raise ValueError(f"{path}: {key} = {value!r} has the wrong type")
    if not all(isinstance(t, str) for t in data.get("epm_topics", [])):
        raise ValueError(f"{path}: epm_topics must be a list of topic names")
    if not all(isinstance(m, (int, float)) and not isinstance(m, bool) for m in data.get("moments", [])):
        raise ValueError(f"{path}: moments must be a list of numbers (A·m²)")
    return data


def topic_map(file_keys, **flags):
    """The map from a file's keys overridden by the flags that were given (not None)."""
    keys = dict(file_keys)
    keys.update({k: v for k, v in flags.items() if v is not None and v != []})
    for required, flag in (("imu_topic", "--imu-topic"), ("mag_topic", "--mag-topic")):
        if required not in keys:
            raise ValueError(f"no {required.replace('_', ' ')}: give {flag} or {required} in --config")
    keys["epm_topics"] = tuple(keys.get("epm_topics", ()))
    if "moments" in keys:
        keys["moments"] = tuple(float(m) for m in keys["moments"])
    if "tolerance" in keys:
        keys["tolerance"] = float(keys["tolerance"])
    return TopicMap(**keys)
