"""Live pipeline: the EPM pose line format, pairing by time, and short real-time runs on emulated chips."""

import argparse
import io
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from magfg.commands import live
from magfg.commands.localize import localize
from magfg.io.estimates import read_estimates_csv
from magfg.core.evaluation import evaluate
from magfg.live.emulated import draw_emulated_rig
from magfg.live.epm_sources import FileLineSource, UdpLineSource, parse_source_spec, recording_source, simulated_source
from magfg.live.pairing import OUT_OF_ORDER, Pairer, PairingSettings
from magfg.live.pipeline import run_pipeline
from magfg.live.pose_stream import MAX_LINE_BYTES, LineSplitter, PoseLineError, format_pose_line, parse_pose_line
from magfg.live.reader import QUEUE_OVERFLOW, EmulatedSensors, ReplayedSensors
from magfg.live.readings import EPM, IMU, MAGNETOMETER, EpmPose, ImuReading, MagReading
from magfg.live.report import STUCK_READ
from magfg.live.session import session_recording
from magfg.live.view import LiveView
from magfg.estimators.online import make_online_estimator, run_online
from magfg.io.recording import read_recording
from magfg.core.sample import SampleAccount
from magfg.sim.simulator import SimulationSpec, simulate
from magfg.estimators.smoother import FixedLagLocalizer

GOOD = '{"t": 12.5, "position": [[0.25, 0.01, 0.0], [-0.25, 0.0, 0.02]], "axis": [[0, 0, 1], [0.6, 0.8, 0]]}'


# --- the JSON-lines format -------------------------------------------------------------------------

def test_good_line_parses_in_si_world_frame():
    pose = parse_pose_line(GOOD.encode() + b"\n", n_epms=2)
    assert pose.t == 12.5
    np.testing.assert_array_equal(pose.position, [[0.25, 0.01, 0.0], [-0.25, 0.0, 0.02]])
    np.testing.assert_array_equal(pose.axis, [[0, 0, 1], [0.6, 0.8, 0]])
    again = parse_pose_line(format_pose_line(pose), n_epms=2)
    assert again.t == pose.t and np.array_equal(again.position, pose.position)


@pytest.mark.parametrize("line, kind, words", [
    (b"", "empty line", "no JSON"),
    (b"{'t': 1}", "not JSON", "column"),
    (b"\xff\xfe", "not UTF-8", "decode"),
    (b"[1, 2]", "not a JSON object", "list"),
    (b'{"position": [[0,0,0],[0,0,0]], "axis": [[0,0,1],[0,0,1]]}', "missing field", "'t'"),
    (b'{"t": "soon", "position": [], "axis": []}', "bad field", "finite number"),
    (b'{"t": NaN, "position": [], "axis": []}', "bad field", "finite number"),
    (b'{"t": 1, "axis": [[0,0,1],[0,0,1]]}', "missing field", "'position'"),
    (b'{"t": 1, "position": [[0,0,0]], "axis": [[0,0,1]]}', "wrong number of EPMs", "1 EPM(s), expected 2"),
    (b'{"t": 1, "position": [[0,0],[0,0,0]], "axis": [[0,0,1],[0,0,1]]}', "bad field", "position[0] must be 3 numbers"),
    (b'{"t": 1, "position": [[0,0,true],[0,0,0]], "axis": [[0,0,1],[0,0,1]]}', "bad field", "3 numbers"),
    (b'{"t": 1, "position": [[250,0,0],[0,0,0]], "axis": [[0,0,1],[0,0,1]]}', "implausible value", "mm sent?"),
    (b'{"t": 1, "position": [[0.2,0,0],[0,0,0]], "axis": [[0,0,2],[0,0,1]]}', "implausible value", "unit"),
    (b"x" * (MAX_LINE_BYTES + 1), "line too long", "limit"),
])
def test_malformed_lines_raise_a_clear_reason(line, kind, words):
    with pytest.raises(PoseLineError) as caught:
        parse_pose_line(line, n_epms=2)
    assert caught.value.kind == kind
    assert words in str(caught.value)


def test_line_splitter_reassembles_chunks_and_skips_the_rest_of_a_long_line():
    splitter = LineSplitter()
    assert splitter.feed(b'{"a"') == []
    assert splitter.feed(b': 1}\n{"b') == [b'{"a": 1}']
    assert splitter.feed(b'": 2}\n') == [b'{"b": 2}']
    long = splitter.feed(b"x" * (MAX_LINE_BYTES + 10))
    assert len(long) == 1 and len(long[0]) > MAX_LINE_BYTES
    assert splitter.feed(b"yyy\nnext\n") == [b"next"]  # the long line's tail is not a second line
    assert splitter.feed(b"tail without newline") == [] and splitter.finish() == [b"tail without newline"]


def test_stdin_source_counts_every_line_and_finishes_at_eof():
    read_fd, write_fd = os.pipe()
    try:
        source = FileLineSource(2, fd=read_fd, description="stdin")
        os.write(write_fd, (GOOD + "\nnot json\n" + GOOD.replace("12.5", "12.52") + "\n\n{\"t\": 3}").encode())
        poses = source.poll(0.0)
        assert [p.t for p in poses] == [12.5, 12.52] and not source.finished
        os.close(write_fd)
        write_fd = None
        assert source.poll(0.0) == [] and source.finished  # the unterminated last line is parsed at EOF
        account = source.account
        assert account.read == 5 and account.dropped_total == 3 and account.passed == 2
        assert dict(account.dropped) == {"malformed: not JSON": 1, "malformed: empty line": 1, "malformed: missing field": 1}
        assert source.problems[0].startswith("stdin line 2: not JSON")
    finally:
        os.close(read_fd)
        if write_fd is not None:
            os.close(write_fd)


def test_udp_source_listens_on_loopback_only_and_parses_datagrams():
    with UdpLineSource(2, port=0) as source:
        assert source._socket.getsockname()[0] == "127.0.0.1"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            sender.sendto((GOOD + "\n" + "{broken\n").encode(), ("127.0.0.1", source.port))
            sender.sendto(GOOD.replace("12.5", "12.6").encode(), ("127.0.0.1", source.port))
        poses, deadline = [], time.monotonic() + 5.0
        while source.account.read < 3 and time.monotonic() < deadline:
            poses += source.poll(0.0)
            time.sleep(0.01)
        assert [p.t for p in poses] == [12.5, 12.6]
        assert dict(source.account.dropped) == {"malformed: not JSON": 1}
    assert source._socket.fileno() == -1  # closed


def test_epm_source_spec_errors_name_the_problem():
    assert parse_source_spec("stdin") == ("stdin", None)
    assert parse_source_spec("udp:9870") == ("udp", 9870)
    assert parse_source_spec("recording:run.h5") == ("recording", "run.h5")
    with pytest.raises(ValueError, match="port 1..65535"):
        parse_source_spec("udp:99999")
    with pytest.raises(ValueError, match="must be stdin, udp:PORT or recording:FILE, got 'tcp:1'"):
        parse_source_spec("tcp:1")


# --- pairing by time -------------------------------------------------------------------------------

def pose(t, x):
    return EpmPose(t, np.array([[x, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]) if x < 1 else np.array([[1.0, 0.0, 0.0]]))


def mag(t, saturated=False):
    return MagReading(t, np.array([1e-3, 0.0, 0.0]), saturated)


def imu(t):
    return ImuReading(t, np.array([0.0, 0.0, 9.81]), np.zeros(3), False)


def test_pose_is_interpolated_between_neighbours_within_tolerance():
    pairer = Pairer(PairingSettings(epm_tolerance=0.02, imu_tolerance=0.01))
    pairer.add_epm(EpmPose(0.00, np.array([[0.20, 0, 0]]), np.array([[1.0, 0, 0]])))
    pairer.add_epm(EpmPose(0.02, np.array([[0.22, 0, 0]]), np.array([[0.0, 1.0, 0]])))
    pairer.add_imu(imu(0.004))
    pairer.add_mag(mag(0.005))
    assert pairer.pop_ready(now=0.006) == []  # no IMU reading after the anchor yet: a nearer one may come
    pairer.add_imu(imu(0.024))
    (sample,) = pairer.pop_ready(now=0.025)
    np.testing.assert_allclose(sample.epm_position, [[0.205, 0, 0]])
    expected_axis = np.array([0.75, 0.25, 0.0]) / np.hypot(0.75, 0.25)
    np.testing.assert_allclose(sample.epm_axis, [expected_axis])
    assert sample.t == 0.005 and sample.accel is not None and not sample.mag_saturated


def test_unpaired_readings_are_counted_by_reason():
    pairer = Pairer(PairingSettings(epm_tolerance=0.02, imu_tolerance=0.01, max_wait=0.1))
    pairer.add_epm(pose(0.00, 0.2))
    pairer.add_epm(pose(0.10, 0.2))
    pairer.add_mag(mag(0.05))  # poses 50 ms away on both sides: beyond the tolerance
    pairer.add_imu(imu(0.05))
    pairer.add_imu(imu(0.30))  # no magnetometer reading anywhere near
    pairer.add_epm(pose(0.31, 0.2))
    pairer.add_mag(mag(0.32))  # nearest pose 10 ms before, the next 70 ms after: held within tolerance
    pairer.add_imu(imu(0.325))
    pairer.add_epm(pose(0.39, 0.2))
    pairer.add_mag(mag(0.40))  # no IMU reading within 10 ms
    pairer.add_mag(mag(0.40))  # same time again: out of order
    samples = pairer.pop_ready(now=0.6) + pairer.flush()
    assert [s.t for s in samples] == [0.32]
    np.testing.assert_array_equal(samples[0].epm_position, [[0.2, 0, 0]])
    accounts = pairer.accounts
    assert dict(accounts[MAGNETOMETER].dropped) == {pairer.no_epm: 1, pairer.no_imu: 1, OUT_OF_ORDER: 1}
    assert dict(accounts[IMU].dropped) == {pairer.no_mag: 2}
    assert accounts[EPM].used == 1 and dict(accounts[EPM].dropped) == {pairer.unused_pose: 3}  # 0.39 served no sample
    assert "0.02 s" in pairer.no_epm and "0.01 s" in pairer.no_imu
    for stream in (MAGNETOMETER, IMU):  # what was not dropped was paired: one sample
        assert accounts[stream].read == accounts[stream].dropped_total + len(samples)
    assert accounts[EPM].balanced


def test_each_imu_reading_is_used_once_and_anchors_wait_at_most_max_wait():
    pairer = Pairer(PairingSettings(epm_tolerance=0.02, imu_tolerance=0.015, max_wait=0.2))
    pairer.add_epm(pose(0.0, 0.2))
    pairer.add_epm(pose(0.02, 0.2))
    pairer.add_imu(imu(0.010))
    pairer.add_mag(mag(0.005))
    pairer.add_mag(mag(0.012))  # its nearest IMU reading is taken by the first anchor
    assert [s.t for s in pairer.pop_ready(now=0.1)] == [0.005]  # decided at once: later pose and IMU present
    assert pairer.pop_ready(now=0.1) == [] and pairer.undecided == 1  # a nearer IMU reading may still come
    assert pairer.pop_ready(now=0.25) == [] and pairer.undecided == 0  # max_wait passed: decided, unpaired
    assert dict(pairer.accounts[MAGNETOMETER].dropped) == {pairer.no_imu: 1}


# --- short real-time runs on emulated chips --------------------------------------------------------

@pytest.fixture(scope="module")
def faulty_run(rig):
    """4 s emulated run with every fault kind at 5 %, through the smoother."""
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=4.0, seed=3, fault_rate=0.05)
    estimator = FixedLagLocalizer(rig, emulated.epm_moment)
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated), estimator, seconds=4.0)
    return emulated, result


def test_emulated_run_produces_estimates_near_the_truth(faulty_run, rig):
    emulated, result = faulty_run
    assert result.reader_error is None
    assert len(result.estimates) >= 3
    recording = session_recording(result.samples, emulated.epm_moment, rig.gravity_world,
                                  (emulated.rotation, emulated.position))
    evaluation = evaluate(recording, result.estimates)
    assert evaluation.position_error[-1] < 2e-3 and evaluation.angle_error_deg[-1] < 1.0
    latencies = result.latencies
    assert np.all(latencies > 0) and np.median(latencies) < 0.5


def test_emulated_run_accounts_for_every_reading(faulty_run):
    _, result = faulty_run
    for stream, stages in result.stages.items():
        total = result.accounts[stream]
        assert not total.mismatches, total.mismatches
        assert total.read == total.used + total.dropped_total, stream
        for earlier, later in zip(list(stages.values()), list(stages.values())[1:]):
            assert earlier.passed == later.read  # each stage received what the previous one passed on
    assert result.total.read == sum(a.read for a in result.accounts.values())
    assert result.balanced
    mag_account = result.accounts[MAGNETOMETER]
    assert mag_account.used == result.estimator_account.used  # the estimator's own count


def test_emulated_run_fault_counts_match_the_injected_faults_exactly(faulty_run):
    _, result = faulty_run
    assert set(result.faults) == {"LSM6DS3", "MLX90395"}
    assert result.faults == result.injected
    injected = {kind for counts in result.injected.values() for kind in counts}
    assert {"EREMOTEIO", "ENXIO", "stuck_drdy"} <= injected  # faults did happen
    for stream, chip in ((MAGNETOMETER, "MLX90395"), (IMU, "LSM6DS3")):
        reader = result.stages[stream]["reader"]
        assert reader.dropped[STUCK_READ] == result.faults[chip].get("stuck_drdy", 0)  # one lost reading per fault


class SlowEstimator:
    """An online estimator that takes 40 ms per sample: the solver falls behind 50 Hz."""

    block = 1

    def __init__(self):
        self.account = SampleAccount()

    def push(self, sample):
        time.sleep(0.04)
        self.account.record(sample)


def test_queue_overflow_is_counted_and_reported(rig):
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=2.0, seed=1, fault_rate=0.0)
    stream = io.StringIO()
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated), SlowEstimator(),
                          seconds=2.0, queue_size=4, view=LiveView(stream))
    overflowed = sum(result.stages[s]["reader"].dropped[QUEUE_OVERFLOW] for s in (MAGNETOMETER, IMU))
    assert overflowed > 20
    assert "solver falling behind" in stream.getvalue()
    assert result.balanced
    assert result.accounts[MAGNETOMETER].used == result.estimator_account.used > 0


def test_replayed_recording_pairs_exactly_and_matches_offline_estimates(rig):
    recording = simulate(SimulationSpec(n_epms=2, seconds=2.0, seed=5))
    estimator = make_online_estimator("ekf", rig, recording.epm_moment, block=10)
    result = run_pipeline(ReplayedSensors.of(recording), recording_source(recording), estimator)
    assert len(result.samples) == recording.n_samples and result.balanced
    np.testing.assert_array_equal(np.array([s.mag for s in result.samples]), recording.mag)
    np.testing.assert_array_equal(np.array([s.epm_position for s in result.samples]), recording.epm_position)
    offline = run_online(make_online_estimator("ekf", rig, recording.epm_moment, block=10), recording, progress=False)
    assert len(result.estimates) == len(offline) == recording.n_samples // 10
    np.testing.assert_array_equal([e.position for e in result.estimates], [e.position for e in offline])


class PipedPoses(FileLineSource):
    """EPM poses of an emulated rig written as JSON lines into a pipe, in real time, by a thread."""

    def __init__(self, emulated):
        self.read_fd, self.write_fd = os.pipe()
        super().__init__(2, fd=self.read_fd, description="pipe")
        self.emulated, self.done = emulated, threading.Event()

    def start(self, t0):
        self.thread = threading.Thread(target=self._send, args=(t0,), daemon=True)
        self.thread.start()

    def _send(self, t0):
        e = self.emulated
        for t, position, axis in zip(t0 + e.path_t, e.epm_position, e.epm_axis):
            if self.done.wait(max(0.0, t - time.monotonic())):
                break
            os.write(self.write_fd, format_pose_line(EpmPose(float(t), position, axis)).encode())
        os.close(self.write_fd)

    def close(self):
        self.done.set()
        self.thread.join(timeout=5)
        os.close(self.read_fd)


def test_poses_from_a_line_stream_pair_and_localize(rig):
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=3.0, seed=3, fault_rate=0.0)
    stream = io.StringIO()
    source = PipedPoses(emulated)
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), source, FixedLagLocalizer(rig, emulated.epm_moment),
                          seconds=3.0, view=LiveView(stream))
    assert not source.thread.is_alive()
    mag_stages = result.stages[MAGNETOMETER]
    assert len(result.samples) >= 0.9 * mag_stages["reader"].read and result.balanced
    assert source.account.read > 100 and not source.account.dropped  # every line parsed
    assert result.accounts[EPM].used > 0.9 * len(result.samples)
    recording = session_recording(result.samples, emulated.epm_moment, rig.gravity_world,
                                  (emulated.rotation, emulated.position))
    assert evaluate(recording, result.estimates).position_error[-1] < 2e-3
    assert "no EPM pose" not in stream.getvalue()


# --- the command ---------------------------------------------------------------------------------

def run_command(*argv):
    parser = argparse.ArgumentParser(prog="magfg live")
    live.configure(parser)
    return live.run(parser.parse_args(list(argv)))


def test_command_records_a_session_that_replays_to_the_same_estimates(tmp_path, capsys):
    out, rec = tmp_path / "est.csv", tmp_path / "rec.h5"
    code = run_command("--emulate", "--seconds", "3", "--fault-rate", "0.02", "--seed", "2", "--out", str(out),
                       "--record", str(rec), "--quiet")
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "balanced: yes" in printed and "exact match" in printed and "MISMATCH" not in printed
    assert "final position error" in printed
    recording = read_recording(rec)
    assert recording.has_truth and recording.attrs["source"] == "magfg live"
    t, position, _ = read_estimates_csv(out)
    assert len(t) >= 2
    estimates, account, _ = localize(recording, "smoother", block=20, progress=False)
    np.testing.assert_allclose([e.t for e in estimates], t)
    np.testing.assert_allclose([e.position for e in estimates], position, atol=1e-9)


def test_missing_bus_and_bad_options_are_clear_errors(capsys):
    number = next(n for n in range(200, 256) if not Path(f"/dev/i2c-{n}").exists())
    assert run_command("--bus", str(number), "--quiet") == 2
    assert f"/dev/i2c-{number} does not exist" in capsys.readouterr().err
    assert run_command("--emulate", "--epm-source", "stdin") == 2
    assert "--epm-source is for --bus" in capsys.readouterr().err
    assert run_command("--bus", "1", "--fault-rate", "0.1") == 2
    assert "--fault-rate is for --emulate" in capsys.readouterr().err
    assert run_command("--emulate", "--out", "/no/such/folder/est.csv") == 2
    assert "does not exist" in capsys.readouterr().err
