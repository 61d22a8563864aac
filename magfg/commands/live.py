"""magfg live --emulate | --bus N: localize live from the sensors, with an account of every reading.

Sensors are read in a separate process, paired by time with the EPM poses, and fed to the
fixed-lag smoother (default) or the paper's EKF; a status line on stderr shows progress.
The estimates go to --out row by row and the session to --record in flushed chunks as
they are made, so an interrupted or killed run keeps what it collected; at the end the
account is printed. Ctrl-C and SIGTERM stop the run, however often they come.
"""

import dataclasses
import sys
import time

import numpy as np

from magfg.calibration.sensors import CalibrationError, load_calibration
from magfg.commands.arguments import add_rig_option, non_negative, output_file, positive, refuse_inapplicable, rig_from_args
from magfg.drivers import open_bus
from magfg.io.estimates import EstimateCsvWriter
from magfg.io.recording_writer import RecordingWriter
from magfg.core.evaluation import evaluate
from magfg.live.emulated import draw_emulated_rig, truth_poses
from magfg.live.foxglove_server import DEFAULT_PORT as DEFAULT_FOXGLOVE_PORT, foxglove_sinks, tcp_port
from magfg.live.epm_sources import FileLineSource, UdpLineSource, parse_source_spec, recording_source, simulated_source
from magfg.live.pairing import PairingSettings
from magfg.live.pipeline import run_pipeline
from magfg.live.planning_loop import LivePlanner, LocalPath, SharedPath, TargetSender
from magfg.live.reader import EmulatedSensors, HardwareSensors
from magfg.live.report import account_lines, estimate_lines, fault_lines, faults_match, stuck_reads_match
from magfg.live.session import session_recording
from magfg.live.stopping import StopRequests, stop_on_signals
from magfg.live.view import LiveView
from magfg.estimators.online import ONLINE_METHODS, make_online_estimator
from magfg.io.recording import RecordingError, read_recording
from magfg.core.rig import load_rig
from magfg.sim.sensor_motion import MotionSpec

DEFAULT_EMULATED_SECONDS = 20.0
EMULATED_MOTIONS = ("static", "move")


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
                      help="emulated chips driven by the simulator's physics (random pose, random EPM motion)")
    mode.add_argument("--bus", type=int, metavar="N", help="real sensors on /dev/i2c-N")
    parser.add_argument("--seconds", type=positive, metavar="S",
                        help=f"run time in s (default {DEFAULT_EMULATED_SECONDS:g} with --emulate, else until Ctrl-C)")
    parser.add_argument("--fault-rate", type=_rate, default=0.0, metavar="F",
                        help="--emulate: probability of each fault kind: NACK per transfer, CRC error per frame, "
                             "stuck data-ready per wait, saturation per measurement (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="--emulate: random seed of pose, paths, noise, faults (default 0)")
    parser.add_argument("--epms", type=int, default=2, help="number of EPMs, 1..6 (default 2)")
    parser.add_argument("--motion", choices=EMULATED_MOTIONS, default=None,
                        help="--emulate: the sensor's motion, as magfg simulate's (default static)")
    defaults = MotionSpec()
    parser.add_argument("--speed", type=non_negative, default=None, metavar="MM_PER_S",
                        help=f"--motion move: mean speed along the path in mm/s (default {1e3 * defaults.speed:g})")
    parser.add_argument("--turn", type=non_negative, default=None, metavar="DEG_PER_S",
                        help=f"--motion move: turn rate in deg/s (default {np.degrees(defaults.turn):g})")
    parser.add_argument("--epm-source", metavar="SOURCE",
                        help="--bus: EPM poses from stdin (default), udp:PORT (127.0.0.1) or recording:FILE (docs/live.md)")
    parser.add_argument("--plan", action="store_true",
                        help="plan the EPM paths for information from the estimates (docs/planning.md): with --emulate "
                             "the plan drives the emulated arms; with --bus it goes to --plan-targets")
    parser.add_argument("--plan-targets", type=tcp_port, metavar="PORT",
                        help="--plan: also send the planned EPM poses as JSON lines (docs/live.md pose stream) to "
                             "udp 127.0.0.1:PORT, for the arms to follow")
    parser.add_argument("--method", choices=ONLINE_METHODS, default="smoother", help="estimator (default smoother)")
    parser.add_argument("--block", type=int, default=rig.block, help=f"samples per update (default {rig.block})")
    parser.add_argument("--lag", type=positive, help="smoother window in s (default the smoother's)")
    parser.add_argument("--out", metavar="EST.csv", help="estimate CSV to write (t,x,y,z,qw,qx,qy,qz, covariance)")
    parser.add_argument("--record", metavar="REC.h5", help="record the session (paired samples; truth when emulating)")
    parser.add_argument("--calibration", metavar="cal.toml", help="sensor calibration to apply (magfg calibrate)")
    parser.add_argument("--queue-size", type=int, default=256, help="readings buffered between reader and solver (default 256)")
    parser.add_argument("--epm-tolerance", type=positive, default=PairingSettings.epm_tolerance, metavar="S",
                        help=f"largest time from a reading to the EPM poses used (default {PairingSettings.epm_tolerance:g} s)")
    parser.add_argument("--imu-tolerance", type=positive, default=PairingSettings.imu_tolerance, metavar="S",
                        help=f"largest time between paired Hall and IMU readings (default {PairingSettings.imu_tolerance:g} s)")
    parser.add_argument("--imu-address", type=_address, default=0x6A, help="--bus: LSM6DS3 address (default 0x6A)")
    parser.add_argument("--mag-address", type=_address, default=0x0C, help="--bus: MLX90395 address (default 0x0C)")
    parser.add_argument("--quiet", action="store_true", help="no live status line (warnings are still shown)")
    parser.add_argument("--foxglove", type=tcp_port, nargs="?", const=DEFAULT_FOXGLOVE_PORT, metavar="PORT",
                        help=f"serve the samples and estimates to Foxglove on ws://127.0.0.1:PORT "
                             f"(default {DEFAULT_FOXGLOVE_PORT}; 0: any free port; docs/ros.md)")
    add_rig_option(parser)


def _check_args(args, rig):
    if not 1 <= args.epms <= len(rig.epm.faces):
        raise ValueError(f"--epms must be 1..{len(rig.epm.faces)}, got {args.epms}")
    if args.queue_size < 1:
        raise ValueError(f"--queue-size must be at least 1, got {args.queue_size}")
    if args.emulate and args.epm_source is not None:
        raise ValueError("--epm-source is for --bus; --emulate takes the EPM poses from the simulator")
    if not args.emulate and args.fault_rate:
        raise ValueError("--fault-rate is for --emulate; real buses bring their own faults")
    if not args.emulate and args.motion is not None:
        raise ValueError("--motion is for --emulate; a real sensor moves as it is moved")
    refuse_inapplicable({"--speed": (args.speed, ("move",)), "--turn": (args.turn, ("move",))},
                        args.motion or "static", "--motion")
    if args.plan_targets is not None and not args.plan:
        raise ValueError("--plan-targets sends the planner's targets: give --plan too")
    if args.plan and not args.emulate and (args.plan_targets is None or args.seconds is None):
        raise ValueError("--plan with real arms (--bus) needs --plan-targets PORT to send them the plan and --seconds")
    kind, value = parse_source_spec(args.epm_source or "stdin")
    inputs = [args.calibration] + ([value] if kind == "recording" else [])
    output_file(args.out, "--out", inputs)
    output_file(args.record, "--record", inputs + [args.out])


def _setup(args, rig):
    """(sensors spec, EPM source, EPM moments, truth or None, seconds, description)."""
    if args.emulate:
        seconds = args.seconds or DEFAULT_EMULATED_SECONDS
        motion = _motion(args)
        emulated = draw_emulated_rig(rig, args.epms, seconds, args.seed, args.fault_rate, motion)
        if args.plan:
            emulated = dataclasses.replace(emulated, shared=SharedPath(emulated.epm_position, emulated.epm_axis))
        moving = (f", moving at {1e3 * motion.speed:g} mm/s and {np.degrees(motion.turn):g} °/s from there"
                  if motion.kind == "move" else "")
        text = (f"emulated rig, {args.epms} EPMs, seed {args.seed}, fault rate {args.fault_rate:g}, {seconds:g} s; "
                f"truth: position {(1e3 * emulated.position).round(2)} mm{moving}")
        return (EmulatedSensors(emulated, rig.rate), simulated_source(emulated), emulated.epm_moment,
                truth_poses(emulated), seconds, text)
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


def _motion(args):
    """The emulated sensor's ``MotionSpec`` from --motion, --speed (mm/s) and --turn (deg/s)."""
    given = {"speed": None if args.speed is None else 1e-3 * args.speed,
             "turn": None if args.turn is None else np.radians(args.turn)}
    return MotionSpec(kind=args.motion or "static", **{k: v for k, v in given.items() if v is not None})


class _Sink:
    """An incremental output: each item written as it comes; the first failure is reported and ends it."""

    def __init__(self, writer, put, option, view):
        self.writer, self.put, self.option, self.view = writer, put, option, view
        self.error = None

    def __call__(self, item):
        if self.writer is None or self.error is not None:
            return
        try:
            self.put(item)
        except (OSError, RecordingError) as exc:
            self._fail(exc)

    def _fail(self, exc):
        self.error = str(exc)
        self.view.warn(f"{self.option}: could not write, no more is written: {exc}")

    def close(self):
        if self.writer is None:
            return
        try:
            self.writer.close()
        except (OSError, RecordingError) as exc:
            if self.error is None:
                self._fail(exc)


def _open_outputs(args, moment, rig, truth, view):
    """(estimate sink, record sink), opened before the run so that every estimate and sample is kept."""
    csv = EstimateCsvWriter(args.out) if args.out else None
    estimates = _Sink(csv, csv and csv.write, "--out", view)
    attrs = {"source": "magfg live", "emulated": int(args.emulate), "method": args.method}
    if args.emulate:
        attrs.update(seed=args.seed, fault_rate=args.fault_rate, motion=args.motion or "static")
        if args.motion == "move":
            motion = _motion(args)
            attrs.update(motion_speed=motion.speed, motion_turn=motion.turn)
    h5 = RecordingWriter(args.record, moment, rig.gravity_world, attrs, truth) if args.record else None
    return estimates, _Sink(h5, h5 and h5.append, "--record", view)


def _report(args, result, estimator, moment, rig, truth, outputs):
    """Print the outcome and where the outputs went; return the exit code."""
    print(f"{len(result.samples)} samples paired, {len(result.estimates)} estimates ({args.method})"
          + (f" — interrupted ({result.stop_requests} stop request(s))" if result.interrupted else ""))
    if result.reader_error:
        print(f"  the reader stopped: {result.reader_error}")
    if not result.estimates and getattr(estimator, "last_init", None) is not None:
        print(f"  no fix yet: {estimator.last_init.reason}")
    for line in estimate_lines(result):
        print("  " + line)
    if truth is not None and result.estimates:
        recording = session_recording(result.samples, moment, rig.gravity_world, truth)
        print("  against the emulated truth:")
        for line in evaluate(recording, result.estimates).summary_lines():
            print("    " + line)
    written = _output_lines(args, outputs, truth)
    for line in account_lines(result) + fault_lines(result):
        print(line)
    if not written:
        return 2
    ok = result.balanced and faults_match(result) is not False and stuck_reads_match(result)
    return 0 if ok else 1


def _output_lines(args, outputs, truth):
    """Say where --out and --record went; True if every output was written whole."""
    estimates, record = outputs
    if estimates.writer is not None and estimates.error is None:
        print(f"  estimates written to {args.out} ({estimates.writer.rows} rows)")
    if record.writer is not None and record.error is None:
        if record.writer.written:
            print(f"  session recorded to {args.record} ({record.writer.written} samples)"
                  + (" (with the emulated truth)" if truth is not None else ""))
        else:
            print("  nothing to record: no sample was paired")
    for sink in outputs:
        if sink.error is not None:
            print(f"  could not write {sink.option}: {sink.error}", file=sys.stderr)
    return all(sink.error is None for sink in outputs)


def _both(first, second):
    def call(item):
        first(item)
        second(item)
    return call


def _planner(args, rig, sensors, source, seconds):
    """The ``LivePlanner`` of --plan (None without): the shared emulated path, or real arms' own buffer."""
    if not args.plan:
        return None
    sender = TargetSender(args.plan_targets) if args.plan_targets is not None else None
    t0 = lambda: None if source.times is None else float(source.times[0])  # noqa: E731 (run time 0, monotonic)
    rng = np.random.default_rng([args.seed, 12])
    if args.emulate:
        emulated = sensors.emulated
        return LivePlanner(rig, args.epms, args.block, emulated.shared, emulated.path_t, rng, sender, t0, lookahead=1)
    n = int(np.ceil(seconds * rig.rate)) + 1
    return LivePlanner(rig, args.epms, args.block, LocalPath(n, args.epms), np.arange(n) / rig.rate, rng, sender,
                       lookahead=0)


def run(args, clock=None):
    """The command; ``clock`` (a ``magfg.emulation.SimClock``) runs it as a deterministic simulation."""
    try:
        rig = rig_from_args(args)
        _check_args(args, rig)
        calibration = load_calibration(args.calibration) if args.calibration else None
        sensors, source, moment, truth, seconds, text = _setup(args, rig)
        view = LiveView(status=not args.quiet, clock=clock or time.monotonic)
        with source, stop_on_signals(StopRequests()) as stop:
            estimator = make_online_estimator(args.method, rig, moment, args.block, args.lag)
            pairing = PairingSettings(epm_tolerance=args.epm_tolerance, imu_tolerance=args.imu_tolerance)
            outputs = _open_outputs(args, moment, rig, truth, view)
            print(f"magfg live: {text}; method {args.method}", flush=True)
            planner = _planner(args, rig, sensors, source, seconds)
            try:
                with foxglove_sinks(args.foxglove, rig, truth, on_sample=outputs[1], on_estimate=outputs[0]) as sinks:
                    on_sample, on_estimate = sinks.on_sample, sinks.on_estimate
                    if planner is not None:  # real arms: the planner keeps their reported poses
                        on_estimate = _both(on_estimate, planner)
                        on_sample = on_sample if args.emulate else _both(on_sample, planner.observe)
                    result = run_pipeline(sensors, source, estimator, seconds=seconds, queue_size=args.queue_size,
                                          pairing=pairing, calibration=calibration, view=view, clock=clock, stop=stop,
                                          on_estimate=on_estimate, on_sample=on_sample)
            finally:
                for sink in outputs:
                    sink.close()
                if planner is not None:
                    planner.path.close()
                    if planner.sender is not None:
                        planner.sender.close()
            code = _report(args, result, estimator, moment, rig, truth, outputs)
            if planner is not None:
                print(f"  planned {planner.blocks} blocks of EPM poses"
                      + (f", {planner.sender.sent} sent to udp 127.0.0.1:{args.plan_targets}" if planner.sender else ""))
            return code
    except BrokenPipeError:
        raise  # a closed stdout: magfg.cli ends quietly
    except (RecordingError, CalibrationError, ValueError, OSError, RuntimeError) as exc:
        print(f"magfg live: error: {exc}", file=sys.stderr)
        return 2
