"""Live pipeline: the EPM pose line format, pairing by time, and short real-time runs on emulated chips."""

import argparse
import io
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.commands import live
from magfg.commands.localize import localize
from magfg.io.estimates import read_estimates_csv
from magfg.core.evaluation import evaluate
from magfg.live.emulated import draw_emulated_rig
from magfg.emulation import SimClock
from magfg.live.epm_sources import FileLineSource, UdpLineSource, parse_source_spec, recording_source, simulated_source
from magfg.live.epm_sources import LineSource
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
    (b'{"t": NaN, "position": [], "axis": []}', "bad number", "NaN is not a finite number"),
    (b'{"t": 1e999, "position": [], "axis": []}', "bad number", "overflows a float64"),
    (b'{"t": ' + b"9" * 400 + b', "position": [], "axis": []}', "bad number", "400 characters"),
    (b'{"t": 1, "x": ' + b"1" * 5000 + b"}", "bad number", "5000 characters"),
    (b"[" * 50000 + b"]" * 50000, "line too long", "limit"),
    (b'{"t": 1, "x": ' + b"[" * 20000 + b"]" * 20000 + b"}", "too deeply nested", "limit 8"),
    (b'{"t": 1, "x": ' + b"[" * 9 + b"]" * 9 + b"}", "too deeply nested", "limit 8"),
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


def test_brackets_inside_strings_do_not_count_as_nesting():
    line = GOOD[:-1] + ', "note": "[[[[[[[[[[{{{{{{ \\" ]]]"}'
    assert parse_pose_line(line, n_epms=2).t == 12.5


def test_anything_a_line_raises_is_a_pose_line_error(monkeypatch):
    def explode(*args, **kwargs):
        raise RecursionError("maximum recursion depth exceeded")

    monkeypatch.setattr("magfg.live.pose_stream.json.loads", explode)
    with pytest.raises(PoseLineError) as caught:
        parse_pose_line(GOOD, n_epms=2)
    assert caught.value.kind == "unreadable" and "RecursionError" in str(caught.value)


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


def test_a_pose_far_out_of_line_with_the_clock_is_dropped_and_does_not_poison_later_poses():
    pairer = Pairer(PairingSettings(epm_tolerance=0.02, imu_tolerance=0.01))
    assert pairer.add_epm(pose(0.00, 0.2), now=0.001)
    assert not pairer.add_epm(pose(5000.0, 0.2), now=0.01)  # stamped 5000 s ahead: refused at once
    assert not pairer.add_epm(pose(-20.0, 0.2), now=0.015)  # 20 s behind its arrival
    assert pairer.add_epm(pose(0.02, 0.2), now=0.021)  # the next good pose is in order
    pairer.add_imu(imu(0.01))
    pairer.add_mag(mag(0.01))
    pairer.add_imu(imu(0.03))
    (sample,) = pairer.pop_ready(now=0.03) + pairer.flush()
    assert sample.t == 0.01
    epm = pairer.accounts[EPM]
    assert epm.dropped[pairer.out_of_line] == 2 and OUT_OF_ORDER not in epm.dropped
    assert epm.used == 2 and epm.balanced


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


# --- simulated-clock runs on emulated chips (deterministic: no wall-clock time) -------------------

T0 = 1000.0  # s, the simulated monotonic clock at the start of a run


@pytest.fixture(scope="module")
def faulty_run(rig):
    """4 s emulated run with every fault kind at 5 %, through the smoother, on a simulated clock."""
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=4.0, seed=3, fault_rate=0.05)
    estimator = FixedLagLocalizer(rig, emulated.epm_moment)
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated), estimator, seconds=4.0,
                          clock=SimClock(T0))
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
    assert np.all(latencies >= 0) and np.median(latencies) < 0.5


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


def check_faults_match(result):
    assert set(result.faults) == {"LSM6DS3", "MLX90395"}
    assert result.faults == result.injected
    for stream, chip in ((MAGNETOMETER, "MLX90395"), (IMU, "LSM6DS3")):
        reader = result.stages[stream]["reader"]
        assert reader.dropped[STUCK_READ] == result.faults[chip].get("stuck_drdy", 0)  # one lost reading per fault


def test_emulated_run_fault_counts_match_the_injected_faults_exactly(faulty_run):
    _, result = faulty_run
    check_faults_match(result)
    injected = {kind for counts in result.injected.values() for kind in counts}
    assert {"EREMOTEIO", "ENXIO", "stuck_drdy"} <= injected  # faults did happen


def test_the_same_seed_gives_the_same_run(faulty_run, rig):
    emulated, first = faulty_run
    again = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated),
                         FixedLagLocalizer(rig, emulated.epm_moment), seconds=4.0, clock=SimClock(T0))
    assert again.faults == first.faults and again.accounts[MAGNETOMETER].summary() == first.accounts[MAGNETOMETER].summary()
    np.testing.assert_array_equal([e.position for e in again.estimates], [e.position for e in first.estimates])


class SlowEstimator:
    """An online estimator that takes 40 ms of the simulated clock per sample: the solver falls behind 50 Hz."""

    block = 1

    def __init__(self, clock):
        self.account = SampleAccount()
        self.clock = clock

    def push(self, sample):
        self.clock.sleep(0.04)
        self.account.record(sample)


def test_queue_overflow_is_counted_and_reported(rig):
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=2.0, seed=1, fault_rate=0.0)
    stream, clock = io.StringIO(), SimClock(T0)
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated), SlowEstimator(clock),
                          seconds=2.0, queue_size=4, view=LiveView(stream, clock=clock), clock=clock)
    overflowed = sum(result.stages[s]["reader"].dropped[QUEUE_OVERFLOW] for s in (MAGNETOMETER, IMU))
    assert overflowed > 20
    assert "solver falling behind" in stream.getvalue()
    assert result.balanced
    assert result.accounts[MAGNETOMETER].used == result.estimator_account.used > 0


def test_replayed_recording_pairs_exactly_and_matches_offline_estimates(rig):
    """The real reader process (real time): the outcome does not depend on timing, every sample pairs."""
    recording = simulate(SimulationSpec(n_epms=2, seconds=2.0, seed=5))
    estimator = make_online_estimator("ekf", rig, recording.epm_moment, block=10)
    result = run_pipeline(ReplayedSensors.of(recording), recording_source(recording), estimator)
    assert len(result.samples) == recording.n_samples and result.balanced
    np.testing.assert_array_equal(np.array([s.mag for s in result.samples]), recording.mag)
    np.testing.assert_array_equal(np.array([s.epm_position for s in result.samples]), recording.epm_position)
    offline = run_online(make_online_estimator("ekf", rig, recording.epm_moment, block=10), recording, progress=False)
    assert len(result.estimates) == len(offline) == recording.n_samples // 10
    np.testing.assert_array_equal([e.position for e in result.estimates], [e.position for e in offline])


class TimedLines(LineSource):
    """A line stream whose lines (bytes) arrive at given monotonic times, as a UDP or stdin sender's would."""

    def __init__(self, n_epms, timed_lines):
        super().__init__(n_epms, "test stream")
        self.timed_lines = sorted(timed_lines, key=lambda tl: tl[0])

    def poll(self, now):
        lines = [line for t, line in self.timed_lines if t <= now]
        self.timed_lines = [(t, line) for t, line in self.timed_lines if t > now]
        self.finished = not self.timed_lines
        return self._parse(lines)


MALFORMED = {  # kind -> a line of that kind
    "empty line": b"",
    "not UTF-8": b"\xff\xfe",
    "not JSON": b"{'t': 1}",
    "not a JSON object": b"[1, 2]",
    "missing field": b'{"t": 1}',
    "bad field": b'{"t": "soon", "position": [], "axis": []}',
    "bad number": b'{"t": ' + b"7" * 500 + b"}",
    "too deeply nested": b"[" * 30000 + b"]" * 30000,
    "line too long": b"[" * 70000,
    "wrong number of EPMs": b'{"t": 1, "position": [[0,0,0]], "axis": [[0,0,1]]}',
    "implausible value": b'{"t": 1, "position": [[250,0,0],[0,0,0]], "axis": [[0,0,1],[0,0,1]]}',
}


def test_malformed_and_future_stamped_poses_are_counted_and_the_run_goes_on(rig):
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=3.0, seed=3, fault_rate=0.0)
    clock = SimClock(T0)
    t0 = T0  # the simulated reader is ready at once
    lines = [(t0 + t, format_pose_line(EpmPose(t0 + t, p, a)).encode())
             for t, p, a in zip(emulated.path_t, emulated.epm_position, emulated.epm_axis)]
    bad = [(t0 + 0.5 + 0.1 * i, line) for i, line in enumerate(MALFORMED.values())]
    future = [(t0 + 1.003, format_pose_line(EpmPose(t0 + 9000.0, emulated.epm_position[50], emulated.epm_axis[50])).encode())]
    source = TimedLines(2, lines + bad + future)
    stream = io.StringIO()
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), source, FixedLagLocalizer(rig, emulated.epm_moment),
                          seconds=3.0, view=LiveView(stream, clock=clock), clock=clock)
    assert result.balanced
    assert dict(source.account.dropped) == {f"malformed: {kind}": 1 for kind in MALFORMED}
    epm = result.stages[EPM]["pairing"]
    assert epm.dropped[Pairer().out_of_line] == 1
    assert OUT_OF_ORDER not in epm.dropped  # the future-stamped pose poisoned nothing after it
    assert result.accounts[EPM].used > 0.9 * len(result.samples)
    late = [s for s in result.samples if s.t > 1.1]
    assert len(late) > 80  # poses after the future-stamped one are used
    text = stream.getvalue()
    assert "+9e+03 s out of line with the clock" in text and "CLOCK_MONOTONIC" in text
    recording = session_recording(result.samples, emulated.epm_moment, rig.gravity_world,
                                  (emulated.rotation, emulated.position))
    assert evaluate(recording, result.estimates).position_error[-1] < 2e-3


# --- the command ---------------------------------------------------------------------------------

def parse(*argv):
    parser = argparse.ArgumentParser(prog="magfg live")
    live.configure(parser)
    return parser.parse_args(list(argv))


def run_command(*argv, clock=None):
    return live.run(parse(*argv), clock=clock)


def test_command_records_a_session_that_replays_to_the_same_estimates(tmp_path, capsys):
    out, rec = tmp_path / "est.csv", tmp_path / "rec.h5"
    code = run_command("--emulate", "--seconds", "3", "--fault-rate", "0.02", "--seed", "2", "--out", str(out),
                       "--record", str(rec), "--quiet", clock=SimClock(T0))
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "balanced: yes" in printed and "exact match" in printed and "MISMATCH" not in printed
    assert "final position error" in printed and "quality: " in printed
    recording = read_recording(rec)
    assert recording.has_truth and recording.attrs["source"] == "magfg live"
    t, position, _, quality = read_estimates_csv(out, with_quality=True)
    assert len(t) >= 2 and set(quality) <= {"ok", "poor_fit", "unobservable", "outlier_rejected", "no_data"}
    estimates, account, _ = localize(recording, "smoother", block=20, progress=False)
    np.testing.assert_allclose([e.t for e in estimates], t)
    np.testing.assert_allclose([e.position for e in estimates], position, atol=1e-9)


def test_fault_rate_0_3_ends_with_exit_0_and_an_exact_fault_match(tmp_path, capsys):
    code = run_command("--emulate", "--seconds", "20", "--fault-rate", "0.3", "--seed", "1", "--quiet",
                       "--method", "ekf", "--block", "10", clock=SimClock(T0))
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert printed.count("exact match") == 2 and "MISMATCH" not in printed and "balanced: yes" in printed


def test_every_option_of_an_emulated_run(tmp_path, capsys, rig):
    cal = tmp_path / "cal.toml"
    cal.write_text("[mag]\noffset_T = [0.0, 0.0, 0.0]\ngain = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n"
                   "rms_residual_T = 1e-7\nsamples = 10\n[accel]\noffset_mps2 = [0.0, 0.0, 0.0]\n"
                   "scale = [1.0, 1.0, 1.0]\ngravity_mps2 = 9.81\nrms_residual_mps2 = 0.01\nsamples = 10\n")
    out = tmp_path / "est.csv"
    code = run_command("--emulate", "--seconds", "4", "--seed", "4", "--epms", "3", "--method", "smoother",
                       "--block", "10", "--lag", "1.5", "--calibration", str(cal), "--queue-size", "64",
                       "--epm-tolerance", "0.03", "--imu-tolerance", "0.015", "--out", str(out), clock=SimClock(T0))
    captured = capsys.readouterr()
    assert code == 0, captured.out
    assert "3 EPMs, seed 4" in captured.out and "unpaired: no IMU reading within 0.015 s" not in captured.err
    t, _, _ = read_estimates_csv(out)
    assert np.allclose(np.diff(t), 10 / rig.rate, atol=0.005)  # one estimate per block of 10 samples
    assert "Hz" in captured.err  # the status line (no --quiet)


def test_bus_options_reach_the_sensors_and_the_pose_source(tmp_path, monkeypatch):
    monkeypatch.setattr(live, "open_bus", lambda number: io.BytesIO())
    recording = simulate(SimulationSpec(n_epms=2, seconds=1.0, seed=5))
    from magfg.io.recording import write_recording
    write_recording(tmp_path / "arms.h5", recording)
    rig = live.load_rig()
    args = parse("--bus", "3", "--imu-address", "0x6B", "--mag-address", "0x0D", "--seconds", "5",
                 "--epm-source", f"recording:{tmp_path / 'arms.h5'}")
    sensors, source, moment, truth, seconds, text = live._setup(args, rig)
    assert (sensors.bus, sensors.imu_address, sensors.mag_address) == (3, 0x6B, 0x0D)
    assert source.description.startswith("recording") and seconds == 5 and truth is None
    np.testing.assert_array_equal(moment, recording.epm_moment)
    args = parse("--bus", "3", "--epm-source", "udp:0")
    with pytest.raises(ValueError, match="port 1..65535"):
        live._setup(args, rig)
    _, source, _, _, _, text = live._setup(parse("--bus", "3", "--epm-source", "udp:39871"), rig)
    with source:
        assert isinstance(source, UdpLineSource) and "until Ctrl-C" in text
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(), encoding="utf-8"))
    read_fd, write_fd = os.pipe()
    monkeypatch.setattr(sys.stdin, "fileno", lambda: read_fd)
    _, source, _, _, _, _ = live._setup(parse("--bus", "3"), rig)
    assert isinstance(source, FileLineSource) and source.fd == read_fd
    os.close(read_fd), os.close(write_fd)


def test_missing_bus_and_bad_options_are_clear_errors(tmp_path, capsys):
    number = next(n for n in range(200, 256) if not Path(f"/dev/i2c-{n}").exists())
    assert run_command("--bus", str(number), "--quiet") == 2
    assert f"/dev/i2c-{number} does not exist" in capsys.readouterr().err
    for argv, words in [
        (("--emulate", "--epm-source", "stdin"), "--epm-source is for --bus"),
        (("--bus", "1", "--fault-rate", "0.1"), "--fault-rate is for --emulate"),
        (("--emulate", "--out", "/no/such/folder/est.csv"), "does not exist"),
        (("--emulate", "--epms", "7"), "--epms must be 1..6"),
        (("--emulate", "--queue-size", "0"), "--queue-size must be at least 1"),
        (("--emulate", "--out", str(tmp_path / "a"), "--record", str(tmp_path / "a")), "is also an input"),
        (("--emulate", "--out", ""), "--out is empty"),
        (("--bus", "1", "--epm-source", f"recording:{tmp_path / 'r.h5'}", "--record", str(tmp_path / "r.h5")),
         "is also an input"),
        (("--emulate", "--calibration", str(tmp_path / "none.toml")), "none.toml"),
    ]:
        assert run_command(*argv) == 2, argv
        assert words in capsys.readouterr().err, argv


def test_two_interrupts_write_the_estimates_and_a_readable_record(tmp_path, capsys, monkeypatch):
    """Ctrl-C twice, 50 ms apart on the simulated clock, in the middle of a run."""
    made = live.make_online_estimator
    clock = SimClock(T0)

    class Interrupted:
        def __init__(self, inner):
            self.inner, self.block, self.account, self.pushed = inner, inner.block, inner.account, 0

        def push(self, sample):
            self.pushed += 1
            if self.pushed == 70:
                signal.raise_signal(signal.SIGINT)
                clock.sleep(0.05)
                signal.raise_signal(signal.SIGINT)
            return self.inner.push(sample)

    monkeypatch.setattr(live, "make_online_estimator", lambda *a, **k: Interrupted(made(*a, **k)))
    out, rec = tmp_path / "est.csv", tmp_path / "rec.h5"
    code = run_command("--emulate", "--seconds", "20", "--out", str(out), "--record", str(rec), "--quiet",
                       "--method", "ekf", clock=clock)
    captured = capsys.readouterr()
    assert code == 0, captured.out
    assert "interrupted (2 stop request(s))" in captured.out and "balanced: yes" in captured.out
    assert "already stopping" in captured.err
    recording = read_recording(rec)
    assert 70 <= recording.n_samples < 200  # stopped soon after the interrupt, everything paired kept
    t, _, _ = read_estimates_csv(out)
    assert len(t) == recording.n_samples // 20


# --- real processes and real signals: outputs survive whatever the timing ----------------------------

def magfg_live(*argv):
    return subprocess.Popen([sys.executable, "-m", "magfg.cli", "live", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_rows(path, rows, process, timeout=120.0):
    """Wait until the estimate CSV at ``path`` holds ``rows`` data rows (a wait, not a race)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        if path.exists() and len(path.read_text().splitlines()) > rows:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {rows} rows within {timeout} s")


def long_recorded_session(tmp_path):
    """A 600 s emulated ``magfg live`` writing an estimate CSV and a record: (process, csv, record)."""
    out, rec = tmp_path / "est.csv", tmp_path / "rec.h5"
    process = magfg_live("--emulate", "--seconds", "600", "--method", "ekf", "--out", str(out),
                         "--record", str(rec), "--quiet")
    return process, out, rec


def test_a_real_double_ctrl_c_keeps_the_estimates_and_the_record(tmp_path):
    process, out, rec = long_recorded_session(tmp_path)
    try:
        wait_for_rows(out, 3, process)
        process.send_signal(signal.SIGINT)
        time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 0, stdout + stderr
    assert "balanced: yes" in stdout and "interrupted" in stdout
    recording = read_recording(rec)
    t, _, _ = read_estimates_csv(out)
    assert len(t) >= 3 and recording.n_samples >= 60 and t[-1] <= recording.t[-1]


def test_sigkill_leaves_a_readable_estimate_csv_and_record(tmp_path):
    process, out, rec = long_recorded_session(tmp_path)
    try:
        wait_for_rows(out, 4, process)
    finally:
        process.kill()
        process.communicate()
    t, _, _ = read_estimates_csv(out)
    recording = read_recording(rec)
    assert len(t) >= 4 and recording.n_samples >= 50 and recording.n_samples % 50 == 0


def test_status_line_shows_quality_counts_and_poses_out_of_line(rig):
    from magfg.core.estimate import Estimate, quality_counts
    from magfg.live.view import ViewState, format_state

    estimates = [Estimate(1.0, np.eye(3), np.zeros(3)), Estimate(1.4, np.eye(3), np.zeros(3), quality="poor_fit")]
    line = format_state(ViewState(t=2.0, status="tracking", estimate=estimates[-1], samples=40, dropped=3,
                                  overflowed=0, qualities=quality_counts(estimates), out_of_line=2), rate=50.0)
    assert "estimates 1 ok, 1 poor_fit" in line and "EPM clock: 2 poses out of line" in line
    quiet = format_state(ViewState(t=2.0, status="", estimate=None, samples=0, dropped=0, overflowed=0), rate=0.0)
    assert "estimates" not in quiet and "EPM clock" not in quiet


def test_malformed_datagrams_of_each_kind_are_counted(rig):
    kinds = {kind: line for kind, line in MALFORMED.items() if kind != "line too long"}  # longer than a datagram
    with UdpLineSource(2, port=0) as source, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for line in kinds.values():
            sender.sendto(line + b"\n", ("127.0.0.1", source.port))
        sender.sendto(GOOD.encode(), ("127.0.0.1", source.port))
        poses, deadline = [], time.monotonic() + 10.0
        while source.account.read < len(kinds) + 1 and time.monotonic() < deadline:  # a wait for loopback delivery
            poses += source.poll(0.0)
            time.sleep(0.01)
    assert [p.t for p in poses] == [12.5]
    assert dict(source.account.dropped) == {f"malformed: {kind}": 1 for kind in kinds}
    assert source.account.passed == 1


def test_emulated_move_records_the_moving_truth_and_gyro_and_replays_them(tmp_path, capsys, rig):
    """--motion move: the emulated chips read the moving sensor (its specific force and body rate,
    the gyro's bias aside), the record holds that truth, and a replay of the record keeps the gyro."""
    rec = tmp_path / "move.h5"
    code = run_command("--emulate", "--seconds", "6", "--seed", "5", "--motion", "move", "--speed", "10", "--turn", "20",
                       "--method", "ekf", "--record", str(rec), "--quiet", clock=SimClock(T0))
    printed = capsys.readouterr().out
    assert code in (0, 1) and "moving at 10 mm/s and 20 °/s" in printed and "balanced: yes" in printed, printed
    recording = read_recording(rec)
    assert recording.attrs["motion"] == "move" and recording.attrs["motion_speed"] == pytest.approx(0.01)
    p, dt = recording.truth_position, np.diff(recording.t)
    assert np.all(np.abs(p) <= rig.workspace_side / 2)
    assert np.mean(np.linalg.norm(np.diff(p, axis=0), axis=1) / dt) == pytest.approx(0.01, rel=0.1)
    R = Rotation.from_quat(recording.truth_orientation, scalar_first=True)
    rate = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]  # body rate between samples
    offset = 0.5 * (recording.gyro[1:] + recording.gyro[:-1]) - rate  # the turn-on bias, plus noise
    assert np.mean(np.linalg.norm(rate, axis=1)) == pytest.approx(np.radians(20.0), rel=0.05)
    assert np.all(np.abs(np.mean(offset, axis=0)) <= rig.imu.gyro_turn_on_bias + 1e-4)
    assert np.max(np.std(offset, axis=0)) < 2 * rig.imu.gyro_noise
    # R·accel + g is the path's acceleration (≤ 0.01 m/s²) plus noise, plus gravity turned by the ≤ 10 ms between
    # the paired IMU and Hall readings (≤ 0.035 m/s² at 20 °/s); a sensor read as static would be metres per s² off
    world = np.einsum("nij,nj->ni", R.as_matrix(), recording.accel) + rig.gravity_world
    assert np.max(np.linalg.norm(world, axis=1)) < 0.1
    estimator = make_online_estimator("ekf", rig, recording.epm_moment, block=20)
    replay = run_pipeline(ReplayedSensors.of(recording), recording_source(recording), estimator, clock=SimClock(T0))
    np.testing.assert_array_equal(np.array([s.gyro for s in replay.samples]), recording.gyro)


def test_motion_options_need_an_emulated_move(capsys):
    for argv, words in [
        (("--bus", "1", "--motion", "move"), "--motion is for --emulate"),
        (("--emulate", "--speed", "5"), "--speed applies to --motion move only, not static"),
        (("--emulate", "--motion", "static", "--turn", "5"), "--turn applies to --motion move only"),
    ]:
        assert run_command(*argv) == 2, argv
        assert words in capsys.readouterr().err, argv


def test_speed_is_distance_over_time_between_ok_estimates_a_baseline_apart():
    from magfg.core.estimate import Estimate
    from magfg.live.view import speed

    def at(t, x, quality="ok"):
        return Estimate(t=t, rotation=np.eye(3), position=np.array([x, 0.0, 0.0]), quality=quality)

    moving = [at(0.4 * i, 0.01 * 0.4 * i) for i in range(8)]  # 10 mm/s along x
    assert speed(moving) == pytest.approx(0.01)
    assert speed(moving, baseline=0.4) == pytest.approx(0.01)
    # A rejected estimate far away is not a move; one ok estimate is no speed yet.
    assert speed(moving + [at(3.2, 0.5, quality="poor_fit")]) == pytest.approx(0.01)
    assert speed(moving[:1]) is None and speed([]) is None


def test_moving_emulated_run_feeds_the_gyro_to_the_estimator_and_shows_speed(rig):
    """The emulated LSM6DS3's gyro readings reach the estimator's samples (the truth's body rate plus
    the turn-on bias, within noise and LSB), and the status line shows a speed."""
    from magfg.sim.sensor_motion import MotionSpec

    motion = MotionSpec("move", speed=0.002, turn=np.radians(4.0))
    emulated = draw_emulated_rig(rig, n_epms=2, seconds=6.0, seed=6, fault_rate=0.0, motion=motion)
    pushed = []

    class Recorder:
        def __init__(self, estimator):
            self.estimator = estimator

        def push(self, sample):
            pushed.append(sample)
            return self.estimator.push(sample)

        def __getattr__(self, name):
            return getattr(self.estimator, name)

    stream, clock = io.StringIO(), SimClock(T0)
    view = LiveView(stream=stream, clock=clock)
    result = run_pipeline(EmulatedSensors(emulated, rig.rate), simulated_source(emulated),
                          Recorder(FixedLagLocalizer(rig, emulated.epm_moment)), seconds=6.0, clock=clock, view=view)
    assert result.reader_error is None and len(pushed) > 100
    gyro = np.array([s.gyro for s in pushed])
    truth = emulated.sensor(np.array([s.t for s in pushed])).angular_rate + emulated.gyro_bias
    assert np.abs(truth).max() > np.radians(2.0)  # it turns
    tolerance = 6 * emulated.gyro_noise + np.radians(0.1)  # noise, LSB and the reading's time offset
    assert np.abs(gyro - truth).max() < tolerance
    assert "mm/s" in stream.getvalue()
