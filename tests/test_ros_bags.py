"""ROS bags: magfg export / import round trips (ROS 1, ROS 2 MCAP and sqlite3), SE(3) interpolation of
unsynchronised pose streams, and bad bags (missing topic, wrong type, µT field, accel in g, unsorted
stamps, a gap in the arm poses) that give a clear error or a counted drop."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors.lie import se3_retract
from magfg.cli import main
from magfg.io.recording import read_recording, write_recording
from magfg.io.rosbag_import import import_bag
from magfg.io.rosbag_topics import TopicMap
from magfg.sim.simulator import SimulationSpec, simulate

TOPIC_FLAGS = ["--imu-topic", "/imu", "--mag-topic", "/mag", "--epm-topic", "/epm1/pose", "--epm-topic", "/epm2/pose"]
MS = 1_000_000  # ns
OFFSET_NS = 10 * 10**9  # hand-written bags start at 10 s (bag stamps cannot be negative)


@pytest.fixture(scope="module")
def recording():
    """2 s, 2 EPMs, with truth, a gyroscope and some saturation flags."""
    rec = simulate(SimulationSpec(n_epms=2, seconds=2.0, seed=4))
    gyro = np.random.default_rng(0).normal(scale=0.01, size=(rec.n_samples, 3))
    flags = np.zeros(rec.n_samples, dtype=bool)
    flags[5:8] = True
    return replace(rec, gyro=gyro, mag_saturated=flags, gyro_saturated=np.isin(np.arange(rec.n_samples), [9, 40]))


@pytest.fixture(scope="module")
def recording_path(recording, tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "rec.h5"
    write_recording(path, recording)
    return path


def assert_same_samples(back, rec):
    np.testing.assert_allclose(back.t, rec.t, rtol=0, atol=1e-9)  # stamps are integer ns
    for name in ("accel", "mag", "gyro", "epm_position", "truth_position"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    np.testing.assert_allclose(back.epm_axis, rec.epm_axis, rtol=0, atol=1e-12)
    same_rotation = Rotation.from_quat(back.truth_orientation, scalar_first=True).inv() * \
        Rotation.from_quat(rec.truth_orientation, scalar_first=True)
    assert np.max(same_rotation.magnitude()) < 1e-12
    np.testing.assert_array_equal(back.epm_moment, rec.epm_moment)


@pytest.mark.parametrize("fmt, name", [("ros1", "run.bag"), ("ros2-mcap", "run_mcap"), ("ros2-sqlite3", "run_sqlite")])
def test_export_then_import_gives_back_the_same_samples(recording, recording_path, tmp_path, capsys, fmt, name):
    bag, back = tmp_path / name, tmp_path / "back.h5"
    assert main(["export", str(recording_path), "--bag", str(bag), "--format", fmt]) == 0
    assert "5 saturation flag(s) not written" in capsys.readouterr().out  # 3 magnetometer, 2 gyroscope
    moments = [str(m) for m in recording.epm_moment]
    assert main(["import", str(bag), "--out", str(back), *TOPIC_FLAGS, "--truth-topic", "/tracker/pose",
                 "--moment", moments[0], "--moment", moments[1]]) == 0
    printed = capsys.readouterr().out
    assert f"{recording.n_samples} samples kept, 0 dropped" in printed and "truth present" in printed  # magfg info
    assert_same_samples(read_recording(back), recording)


def test_export_names_the_format_by_suffix_and_never_overwrites(recording_path, tmp_path, capsys):
    assert main(["export", str(recording_path), "--bag", str(tmp_path / "a.bag")]) == 0
    assert "(ros1," in capsys.readouterr().out
    assert main(["export", str(recording_path), "--bag", str(tmp_path / "a.bag")]) == 2
    assert "exists; a bag is never overwritten" in capsys.readouterr().err


# --- bags written here, message by message ------------------------------------------------------------

def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class Messages:
    """ROS 2 message builders for the hand-written bags."""

    def __init__(self):
        self.g = _typestore().types

    def header(self, ns, frame="world"):
        ns = ns + OFFSET_NS
        stamp = self.g["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))
        return self.g["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def vector(self, v):
        return self.g["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quaternion(self, R):
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return self.g["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def imu(self, ns, accel, gyro):
        cov = np.zeros(9)
        return self.g["sensor_msgs/msg/Imu"](header=self.header(ns, "sensor"), orientation=self.quaternion(np.eye(3)),
                                             orientation_covariance=np.r_[-1.0, np.zeros(8)],
                                             angular_velocity=self.vector(gyro), angular_velocity_covariance=cov,
                                             linear_acceleration=self.vector(accel), linear_acceleration_covariance=cov)

    def field(self, ns, b):
        return self.g["sensor_msgs/msg/MagneticField"](header=self.header(ns, "sensor"), magnetic_field=self.vector(b),
                                                       magnetic_field_covariance=np.zeros(9))

    def pose_stamped(self, ns, R, p):
        point = self.g["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))
        pose = self.g["geometry_msgs/msg/Pose"](position=point, orientation=self.quaternion(R))
        return self.g["geometry_msgs/msg/PoseStamped"](header=self.header(ns), pose=pose)

    def transform(self, ns, child, R, p):
        transform = self.g["geometry_msgs/msg/Transform"](translation=self.vector(p), rotation=self.quaternion(R))
        return self.g["geometry_msgs/msg/TransformStamped"](header=self.header(ns), child_frame_id=child,
                                                            transform=transform)

    def tf(self, transforms):
        return self.g["tf2_msgs/msg/TFMessage"](transforms=transforms)


def write_messages(path, topics):
    """A ROS 2 MCAP bag: ``topics`` = {topic: [(ns, message), ...]} written in bag order as listed."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, messages in topics.items():
            connection = writer.add_connection(topic, messages[0][1].__msgtype__, typestore=store)
            for ns, message in messages:
                writer.write(connection, int(ns) + OFFSET_NS, store.serialize_cdr(message, connection.msgtype))


def screw_path(R0, p0, twist, t):
    """Poses T0·Exp(t·ξ) of a constant twist ξ = [ω, v] (rad/s, m/s) at times t (K,) s."""
    K = len(t)
    return se3_retract(np.broadcast_to(R0, (K, 3, 3)), np.broadcast_to(p0, (K, 3)), t[:, None] * np.asarray(twist))


def sensor_bag(path, recording, mag_scale=1.0, accel_scale=1.0, gap=None, swaps=(), pose_offset_ms=7, nan_field_at=None,
               unset_pose_at=None):
    """A bag of ``recording``'s first second with the arms and tracker on their own clocks.

    EPM 1 is a PoseStamped on /arm1/pose and EPM 2 a tf frame ``epm2`` on /tf (beside a frame ``other``),
    each moving on a constant screw with its magnetisation along the frame's x axis; the tracker is a
    TransformStamped on /tracker. Pose streams run at 50 Hz, ``pose_offset_ms`` after the magnetometer;
    the IMU 3 ms after. ``gap`` = (start, end) s leaves out arm 1 poses; ``swaps`` exchanges the header
    stamps of magnetometer messages k and k + 1; ``nan_field_at`` makes that field message NaN and
    ``unset_pose_at`` gives that arm 1 pose an all-zero quaternion.
    """
    n = 50
    mag_ns = np.round(recording.t[:n] * 1e9).astype(np.int64)
    pose_t = np.arange(-2, n + 2) * 0.02 + pose_offset_ms * 1e-3
    pose_ns = np.round(pose_t * 1e9).astype(np.int64)
    paths = {name: screw_path(Rotation.from_rotvec(r0).as_matrix(), p0, twist, pose_t) for name, r0, p0, twist in [
        ("arm1", [0.1, 0.2, 0.3], [0.25, 0.0, 0.02], [0.4, -0.3, 0.8, 0.01, 0.05, -0.02]),
        ("epm2", [-0.5, 0.1, 1.0], [-0.25, 0.03, 0.0], [-0.6, 0.2, 0.1, -0.03, 0.0, 0.04]),
        ("tracker", [0.2, -0.4, 0.1], [0.01, -0.02, 0.03], [0.3, 0.5, -0.2, 0.002, 0.001, -0.003]),
    ]}
    m = Messages()
    stamps = mag_ns.copy()
    for k in swaps:
        stamps[[k, k + 1]] = stamps[[k + 1, k]]
    arm1 = [(ns, m.pose_stamped(ns, R, p)) for ns, t, R, p in zip(pose_ns, pose_t, *paths["arm1"])
            if gap is None or not gap[0] <= t <= gap[1]]
    other = (np.eye(3), np.zeros(3))
    field = mag_scale * recording.mag[:n]
    if nan_field_at is not None:
        field[nan_field_at] = np.nan
    if unset_pose_at is not None:
        arm1[unset_pose_at][1].pose.orientation.w = arm1[unset_pose_at][1].pose.orientation.x = 0.0
        arm1[unset_pose_at][1].pose.orientation.y = arm1[unset_pose_at][1].pose.orientation.z = 0.0
    write_messages(path, {
        "/mag": [(ns, m.field(s, b)) for ns, s, b in zip(mag_ns, stamps, field)],
        "/imu": [(ns + 3 * MS, m.imu(ns + 3 * MS, accel_scale * a, g))
                 for ns, a, g in zip(mag_ns, recording.accel[:n], recording.gyro[:n])],
        "/arm1/pose": arm1,
        "/tf": [(ns, m.tf([m.transform(ns, "other", *other), m.transform(ns, "epm2", R, p)]))
                for ns, R, p in zip(pose_ns, *paths["epm2"])],
        "/tracker": [(ns, m.transform(ns, "sensor", R, p)) for ns, R, p in zip(pose_ns, *paths["tracker"])],
    })
    return mag_ns, paths


SENSOR_BAG_MAP = TopicMap(imu_topic="/imu", mag_topic="/mag", epm_topics=("/arm1/pose", "/tf:epm2"), epm_axis="x",
                          truth_topic="/tracker")


def expected_poses(recording, mag_ns):
    """The three screw paths evaluated exactly at the magnetometer stamps."""
    t = mag_ns / 1e9
    return {name: screw_path(Rotation.from_rotvec(r0).as_matrix(), p0, twist, t) for name, r0, p0, twist in [
        ("arm1", [0.1, 0.2, 0.3], [0.25, 0.0, 0.02], [0.4, -0.3, 0.8, 0.01, 0.05, -0.02]),
        ("epm2", [-0.5, 0.1, 1.0], [-0.25, 0.03, 0.0], [-0.6, 0.2, 0.1, -0.03, 0.0, 0.04]),
        ("tracker", [0.2, -0.4, 0.1], [0.01, -0.02, 0.03], [0.3, 0.5, -0.2, 0.002, 0.001, -0.003]),
    ]}


def test_unsynchronised_poses_are_interpolated_on_se3_at_the_magnetometer_stamps(recording, tmp_path, rig):
    """Between two poses of a constant screw motion the SE(3) geodesic is the motion itself, so the imported
    poses match the exact path (a linear blend of positions would be off by micrometres)."""
    mag_ns, _ = sensor_bag(tmp_path / "bag", recording)
    back, report = import_bag(tmp_path / "bag", SENSOR_BAG_MAP, rig)
    assert report.samples == 50 and not report.drops
    exact = expected_poses(recording, mag_ns)
    np.testing.assert_allclose(back.epm_position[:, 0], exact["arm1"][1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.epm_axis[:, 0], exact["arm1"][0][:, :, 0], rtol=0, atol=1e-12)  # --epm-axis x
    np.testing.assert_allclose(back.epm_position[:, 1], exact["epm2"][1], rtol=0, atol=1e-12)  # the epm2 tf frame
    np.testing.assert_allclose(back.truth_position, exact["tracker"][1], rtol=0, atol=1e-12)
    truth = Rotation.from_quat(back.truth_orientation, scalar_first=True).as_matrix()
    np.testing.assert_allclose(truth, exact["tracker"][0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(back.accel, recording.accel[:50])  # nearest IMU reading, 3 ms away
    np.testing.assert_array_equal(back.gyro, recording.gyro[:50])
    midpoint = 0.5 * (exact["arm1"][1][:-1] + exact["arm1"][1][1:])
    assert np.max(np.abs(midpoint - exact["arm1"][1][:-1])) > 1e-4  # the path does move between stamps


def test_a_gap_in_the_arm_poses_is_a_counted_drop(recording, tmp_path, capsys):
    mag_ns, _ = sensor_bag(tmp_path / "bag", recording, gap=(0.3, 0.5))
    t = mag_ns / 1e9
    poses = np.arange(-2, 52) * 0.02 + 0.007
    kept = poses[(poses < 0.3) | (poses > 0.5)]
    before = kept[np.clip(np.searchsorted(kept, t, side="right") - 1, 0, None)]
    after = kept[np.clip(np.searchsorted(kept, t), None, len(kept) - 1)]
    expected_drops = int(np.count_nonzero((t - before > 0.02 + 1e-9) | (after - t > 0.02 + 1e-9)))
    assert expected_drops >= 8
    out = tmp_path / "rec.h5"
    assert main(["import", str(tmp_path / "bag"), "--out", str(out), "--imu-topic", "/imu", "--mag-topic", "/mag",
                 "--epm-topic", "/arm1/pose", "--epm-topic", "/tf:epm2", "--epm-axis", "x", "--truth-topic", "/tracker",
                 "--tolerance", "0.02"]) == 0
    printed = capsys.readouterr().out
    assert f"{50 - expected_drops} samples kept, {expected_drops} dropped" in printed
    assert f"{expected_drops} dropped: no EPM 1 pose before and after within 0.02 s" in printed
    assert read_recording(out).n_samples == 50 - expected_drops


def test_unsorted_stamps_are_sorted_and_counted(recording, tmp_path, rig):
    mag_ns, _ = sensor_bag(tmp_path / "bag", recording, swaps=(10, 30))
    back, report = import_bag(tmp_path / "bag", SENSOR_BAG_MAP, rig)
    np.testing.assert_allclose(back.t, (mag_ns + OFFSET_NS) / 1e9, rtol=0, atol=1e-9)
    swapped = recording.mag[:50].copy()
    swapped[[10, 11, 30, 31]] = swapped[[11, 10, 31, 30]]  # each field travels with its stamp
    np.testing.assert_array_equal(back.mag, swapped)
    assert any("stamps out of order 2 time(s); sorted by stamp" in note for note in report.notes)


def test_messages_with_nan_or_an_unset_quaternion_are_left_out_and_counted(recording, tmp_path, rig):
    """The first message of a topic is the decoder's reference, so both also take the one-by-one path."""
    mag_ns, _ = sensor_bag(tmp_path / "bag", recording, nan_field_at=0, unset_pose_at=2)
    back, report = import_bag(tmp_path / "bag", SENSOR_BAG_MAP, rig)
    assert "magnetometer (/mag): 1 message(s) with NaN/inf left out" in report.notes
    assert "EPM 1 pose (/arm1/pose): 1 message(s) with a non-unit quaternion left out" in report.notes
    # pose 2 (t = 7 ms) brackets the samples at 0 and 20 ms; sample 0 is gone with its NaN field
    assert report.drops == {"no EPM 1 pose before and after within 0.02 s": 1}
    np.testing.assert_allclose(back.t, (mag_ns[2:] + OFFSET_NS) / 1e9, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(back.mag, recording.mag[2:50])


def test_a_topic_map_file_and_flags_that_override_it(recording, tmp_path, capsys):
    sensor_bag(tmp_path / "bag", recording)
    config = tmp_path / "map.toml"
    config.write_text('imu_topic = "/imu"\nmag_topic = "/mag"\nepm_topics = ["/arm1/pose", "/tf:epm2"]\n'
                      'epm_axis = "z"\nmoments = [40.0, 60.0]\ntruth_topic = "/tracker"\ntolerance = 0.001\n')
    out = tmp_path / "rec.h5"
    assert main(["import", str(tmp_path / "bag"), "--out", str(out), "--config", str(config)]) == 2
    assert "no magnetometer sample has an IMU reading" in capsys.readouterr().err  # 3 ms IMU offset > 1 ms
    assert main(["import", str(tmp_path / "bag"), "--out", str(out), "--config", str(config), "--tolerance", "0.02",
                 "--epm-axis", "x", "--rig", str(Path(__file__).parents[1] / "data" / "rig.toml")]) == 0
    back = read_recording(out)
    np.testing.assert_array_equal(back.epm_moment, [40.0, 60.0])
    exact = expected_poses(recording, np.round(recording.t[:50] * 1e9))
    np.testing.assert_allclose(back.epm_axis[:, 0], exact["arm1"][0][:, :, 0], atol=1e-12)
    config.write_text('imu_topic = "/imu"\nmag_topics = "/mag"\n')
    assert main(["import", str(tmp_path / "bag"), "--out", str(out), "--config", str(config)]) == 2
    assert "unknown key(s) mag_topics" in capsys.readouterr().err


@pytest.mark.parametrize("change, flags, words", [
    ({}, ["--mag-topic", "/magnetometer"], "no topic /magnetometer (magnetometer); the bag has: /arm1/pose"),
    ({}, ["--mag-topic", "/imu", "--imu-topic", "/mag"], "topic /imu (magnetometer) carries sensor_msgs/msg/Imu, "
                                                         "expected sensor_msgs/msg/MagneticField"),
    ({}, ["--epm-topic", "/tf:epm7"], "no transforms to frame epm7 on /tf (EPM 2 pose)"),
    ({"mag_scale": 1e6}, [], "this bag looks like µT (multiply by 1e-6) or Gauss"),
    ({"mag_scale": 1e4}, [], "this bag looks like µT (multiply by 1e-6) or Gauss"),
    ({"accel_scale": 1 / 9.80665}, [], "implausible in m/s² (was it written in g?)"),
], ids=["missing-topic", "wrong-type", "missing-tf-frame", "microtesla", "gauss", "accel-in-g"])
def test_bad_bags_are_clear_errors(recording, tmp_path, capsys, change, flags, words):
    sensor_bag(tmp_path / "bag", recording, **change)
    given = {"--imu-topic": "/imu", "--mag-topic": "/mag", **dict(zip(flags[::2], flags[1::2]))}
    argv = ["import", str(tmp_path / "bag"), "--out", str(tmp_path / "rec.h5"), "--epm-topic", "/arm1/pose",
            "--epm-topic", given.pop("--epm-topic", "/tf:epm2")]
    for flag, value in given.items():
        argv += [flag, value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("magfg import: error:") and words in err and "Traceback" not in err
    assert not (tmp_path / "rec.h5").exists()


def test_a_file_that_is_not_a_bag_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "notes.bag").write_text("not a bag")
    assert main(["import", str(tmp_path / "notes.bag"), "--out", str(tmp_path / "r.h5"), *TOPIC_FLAGS]) == 2
    assert "not a readable ROS bag" in capsys.readouterr().err
    assert main(["import", str(tmp_path / "none"), "--out", str(tmp_path / "r.h5"), *TOPIC_FLAGS]) == 2
    assert "no such bag" in capsys.readouterr().err


def test_readings_at_a_sensors_rail_are_flagged_saturated_again(recording, tmp_path, rig):
    """A bag carries no saturation flags: readings at the magnetometer's ±50 mT or the LSM6DS3's
    int16 rail (32767 LSB of 0.061 mg, below its nominal ±2 g) come back flagged and counted; one
    LSB below the rail does not."""
    clipped = recording.mag.copy()
    clipped[[3, 17], 1] = rig.magnetometer.range
    clipped[21, 0] = -rig.magnetometer.range
    clipped[25, 2] = rig.magnetometer.range - rig.magnetometer.lsb
    accel = recording.accel.copy()
    accel[30, 2] = 32767 * rig.imu.accel_lsb
    accel[31, 2] = 32766 * rig.imu.accel_lsb
    assert 32767 * rig.imu.accel_lsb < rig.imu.accel_range
    sensor_bag(tmp_path / "bag", replace(recording, mag=clipped, accel=accel))
    back, report = import_bag(tmp_path / "bag", SENSOR_BAG_MAP, rig)
    assert np.flatnonzero(back.mag_saturated).tolist() == [3, 17, 21]
    assert np.flatnonzero(back.accel_saturated).tolist() == [30]
    assert not back.gyro_saturated.any()
    assert "magnetometer: 3 reading(s) at the range's rail, flagged saturated" in report.notes
    assert "accelerometer: 1 reading(s) at the range's rail, flagged saturated" in report.notes
    samples = list(back.samples())
    assert samples[3].mag_saturated and not samples[25].mag_saturated and samples[30].accel_saturated
