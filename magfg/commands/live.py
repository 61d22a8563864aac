"""magfg live --emulate | --bus N: localize live from the sensors, with an account of every reading.

Sensors are read in a separate process, paired by time with the EPM poses, and fed to the
fixed-lag smoother (default) or the paper's EKF; a status line on stderr shows progress;
at the end the estimates go to --out, the session to --record, and the account is printed.
"""

import signal
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from magfg.calibration.sensors import CalibrationError, load_calibration
from magfg.drivers import open_bus
from magfg.io.estimates import write_estimates_csv
from magfg.core.evaluation import evaluate
from magfg.live.emulated import draw_emulated_rig
from magfg.live.epm_sources import FileLineSource, UdpLineSource, parse_source_spec, recording_source, simulated_source
from magfg.live.pairing import PairingSettings
from magfg.live.pipeline import run_pipeline
from magfg.live.reader import EmulatedSensors, HardwareSensors
from magfg.live.report import account_lines, estimate_lines, fault_lines, faults_match, stuck_reads_match
from magfg.live.session import session_recording
from magfg.live.view import LiveView
from magfg.estimators.online import ONLINE_METHODS, make_online_estimator
from magfg.io.recording import RecordingError, read_recording, write_recording
from magfg.core.rig import load_rig

DEFAULT_EMULATED_SECONDS = 20.0


def _positive(text):
    value = float(text)
    if not value > 0:
        raise ValueError(text)
    return value


_positive.__name__ = "positive number"


def _rate(text):
    value = float(text)
    if not 0 <= value < 1:
        raise ValueError(text)
    return value


_rate.__name__ = "probability in [0, 1)"


def _address(text):
    return int(text, 0)


_address.__name__ = "I2C address"


def configure(parser):
    rig = load_rig()
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--emulate", action="store_true",
                      help="emulated chips driven by the simulator's physics (random static pose, random EPM motion)")
    mode.add_argument("--bus", type=int, metavar="N", help="real sensors on /dev/i2c-N")
    parser.add_argument("--seconds", type=_positive, metavar="S",
                        help=f"run time in s (default {DEFAULT_EMULATED_SECONDS:g} with --emulate, else until Ctrl-C)")
    parser.add_argument("--fault-rate", type=_rate, default=0.0, metavar="F",
                        help="--emulate: probability of each fault kind: NACK per transfer, CRC error per frame, "
                             "stuck data-ready per wait, saturation per measurement (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="--emulate: random seed of pose, paths, noise, faults (default 0)")
    parser.add_argument("--epms", type=int, default=2, help="number of EPMs, 1..6 (default 2)")
    parser.add_argument("--epm-source", metavar="SOURCE",
                        help="--bus: EPM poses from stdin (default), udp:PORT (127.0.0.1) or recording:FILE (docs/live.md)")
    parser.add_argument("--method", choices=ONLINE_METHODS, default="smoother", help="estimator (default smoother)")
    parser.add_argument("--block", type=int, default=rig.block, help=f"samples per update (default {rig.block})")
    parser.add_argument("--lag", type=_positive, help="smoother window in s (default the smoother's)")
    parser.add_argument("--out", metavar="EST.csv", help="estimate CSV to write (t,x,y,z,qw,qx,qy,qz, covariance)")
    parser.add_argument("--record", metavar="REC.h5", help="record the session (paired samples; truth when emulating)")
    parser.add_argument("--calibration", metavar="cal.toml", help="sensor calibration to apply (magfg calibrate)")
    parser.add_argument("--queue-size", type=int, default=256, help="readings buffered between reader and solver (default 256)")
    parser.add_argument("--epm-tolerance", type=_positive, default=PairingSettings.epm_tolerance, metavar="S",
                        help=f"largest time from a reading to the EPM poses used (default {PairingSettings.epm_tolerance:g} s)")
    parser.add_argument("--imu-tolerance", type=_positive, default=PairingSettings.imu_tolerance, metavar="S",
                        help=f"largest time between paired Hall and IMU readings (default {PairingSettings.imu_tolerance:g} s)")
    parser.add_argument("--imu-address", type=_address, default=0x6A, help="--bus: LSM6DS3 address (default 0x6A)")
    parser.add_argument("--mag-address", type=_address, default=0x0C, help="--bus: MLX90395 address (default 0x0C)")
    parser.add_argument("--quiet", action="store_true", help="no live status line (warnings are still shown)")


def _check_output(path, option):
    if path is not None and not Path(path).resolve().parent.is_dir():
        raise ValueError(f"{option} {path}: folder {Path(path).resolve().parent} does not exist")


def _check_args(args, rig):
    if not 1 <= args.epms <= len(rig.epm.faces):
        raise ValueError(f"--epms must be 1..{len(rig.epm.faces)}, got {args.epms}")
    if args.queue_size < 1:
        raise ValueError(f"--queue-size must be at least 1, got {args.queue_size}")
    if args.emulate and args.epm_source is not None:
        raise ValueError("--epm-source is for --bus; --emulate takes the EPM poses from the simulator")
    if not args.emulate and args.fault_rate:
        raise ValueError("--fault-rate is for --emulate; real buses bring their own faults")
    _check_output(args.out, "--out")
    _check_output(args.record, "--record")


def _setup(args, rig):
    """(sensors spec, EPM source, EPM moments, truth or None, seconds, description)."""
    if args.emulate:
        seconds = args.seconds or DEFAULT_EMULATED_SECONDS
        emulated = draw_emulated_rig(rig, args.epms, seconds, args.seed, args.fault_rate)
        text = (f"emulated rig, {args.epms} EPMs, seed {args.seed}, fault rate {args.fault_rate:g}, {seconds:g} s; "
                f"truth: position {(1e3 * emulated.position).round(2)} mm")
        return (EmulatedSensors(emulated, rig.rate), simulated_source(emulated), emulated.epm_moment,
                (emulated.rotation, emulated.position), seconds, text)
    open_bus(args.bus).close()  # a clear error now if /dev/i2c-N is absent or not permitted
    sensors = HardwareSensors(args.bus, rig.rate, args.imu_address, args.mag_address)
    kind, value = parse_source_spec(args.epm_source or "stdin")
    moment = None
    if kind == "stdin":
        source = FileLineSource(args.epms, fd=sys.stdin.fileno())
    elif kind == "udp":
        source = UdpLineSource(args.epms, value)
    else:
        recording = read_recording(value)
        source, moment = recording_source(recording, f"recording {value}"), recording.epm_moment
    if moment is None:
        moment = np.full(args.epms, rig.epm.moment)
    text = f"/dev/i2c-{args.bus}, EPM poses from {source.description}, " + (
        f"{args.seconds:g} s" if args.seconds else "until Ctrl-C")
    return sensors, source, moment, None, args.seconds, text


def _report(args, result, estimator, moment, rig, truth):
    """Print the outcome; write the outputs; return the exit code."""
    print(f"{len(result.samples)} samples paired, {len(result.estimates)} estimates ({args.method})"
          + (" — interrupted" if result.interrupted else ""))
    if result.reader_error:
        print(f"  the reader stopped: {result.reader_error}")
    if not result.estimates and getattr(estimator, "last_init", None) is not None:
        print(f"  no fix yet: {estimator.last_init.reason}")
    for line in estimate_lines(result):
        print("  " + line)
    recording = None
    if result.samples:
        attrs = {"source": "magfg live", "emulated": int(args.emulate), "method": args.method}
        if args.emulate:
            attrs.update(seed=args.seed, fault_rate=args.fault_rate)
        recording = session_recording(result.samples, moment, rig.gravity_world, truth, attrs)
    if truth is not None and result.estimates:
        print("  against the emulated truth:")
        for line in evaluate(recording, result.estimates).summary_lines():
            print("    " + line)
    written = _write_outputs(args, result, recording, truth)
    for line in account_lines(result) + fault_lines(result):
        print(line)
    if not written:
        return 2
    ok = result.balanced and faults_match(result) is not False and stuck_reads_match(result)
    return 0 if ok else 1


def _write_outputs(args, result, recording, truth):
    """Write --out and --record; a failure is reported and does not hide the rest. True if all were written."""
    ok = True
    if args.out:
        try:
            write_estimates_csv(args.out, result.estimates)
            print(f"  estimates written to {args.out}")
        except OSError as exc:
            print(f"  could not write {args.out}: {exc}", file=sys.stderr)
            ok = False
    if args.record:
        if recording is None:
            print("  nothing to record: no sample was paired")
            return ok
        try:
            write_recording(args.record, recording)
            print(f"  session recorded to {args.record}" + (" (with the emulated truth)" if truth is not None else ""))
        except (RecordingError, OSError) as exc:
            print(f"  could not record the session to {args.record}: {exc}", file=sys.stderr)
            ok = False
    return ok


@contextmanager
def _sigterm_stops_cleanly():
    """SIGTERM ends the run like Ctrl-C (account printed, outputs written) while the pipeline runs."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run(args):
    rig = load_rig()
    try:
        _check_args(args, rig)
        calibration = load_calibration(args.calibration) if args.calibration else None
        sensors, source, moment, truth, seconds, text = _setup(args, rig)
        with source, _sigterm_stops_cleanly():
            estimator = make_online_estimator(args.method, rig, moment, args.block, args.lag)
            pairing = PairingSettings(epm_tolerance=args.epm_tolerance, imu_tolerance=args.imu_tolerance)
            print(f"magfg live: {text}; method {args.method}", flush=True)
            result = run_pipeline(sensors, source, estimator, seconds=seconds, queue_size=args.queue_size,
                                  pairing=pairing, calibration=calibration, view=LiveView(status=not args.quiet))
        return _report(args, result, estimator, moment, rig, truth)
    except (RecordingError, CalibrationError, ValueError, OSError, RuntimeError) as exc:
        print(f"magfg live: error: {exc}", file=sys.stderr)
        return 2
