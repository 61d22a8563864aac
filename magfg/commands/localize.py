"""magfg localize REC.h5 --method smoother|batch|ekf --out EST.csv: estimate the pose over a recording."""

import sys
import time

from magfg.commands.arguments import add_rig_option, output_file, output_folder, positive, positive_int, refuse_inapplicable, rig_from_args
from magfg.core.estimate import quality_summary
from magfg.estimators.batch import batch_refine
from magfg.io.estimates import write_estimates_csv
from magfg.core.evaluation import evaluate
from magfg.estimators.online import ONLINE_METHODS, ContinuityChecked, make_online_estimator, run_online
from magfg.io.recording import read_recording
from magfg.core.rig import load_rig
from magfg.estimators.self_calibration import require_params
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings

METHODS = ONLINE_METHODS + ("batch",)


def configure(parser):
    rig = load_rig()
    parser.add_argument("recording", help="a magfg recording (.h5)")
    parser.add_argument("--method", choices=METHODS, default="smoother",
                        help="smoother: fixed-lag factor graph (real time); batch: whole-recording LM; "
                             "ekf: the paper's EKF from T0 = I (default smoother)")
    parser.add_argument("--block", type=positive_int, default=rig.block,
                        help=f"samples (EPM configurations) per pose key or EKF update (default {rig.block})")
    parser.add_argument("--lag", type=positive, default=None,
                        help=f"smoother only: window in s (default {SmootherSettings.lag:g})")
    parser.add_argument("--static", action="store_true", default=None,
                        help="batch only: the sensor did not move (tight pose chain)")
    parser.add_argument("--self-calibrate", action="store_true", default=None,
                        help="smoother only: track the Hall offset and each EPM's moment scale as slowly varying "
                             "variables (rig file [self_calibration]) and report their final estimate")
    parser.add_argument("--out", help="estimate CSV to write (t,x,y,z,qw,qx,qy,qz, covariance)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--mcap", metavar="RUN.mcap", help="also write the run for Foxglove (EPM poses, estimates, "
                                                           "truth, field; docs/ros.md)")
    parser.add_argument("--plot", metavar="DIR", help="also write the run's figures into DIR (as magfg plot)")
    add_rig_option(parser)


def localize(recording, method, block, lag=None, static=False, progress=True, rig=None, self_calibrate=False):
    """Estimates, the sample account and notes (lines) for ``recording`` on ``rig`` (default: the shipped one);
    ``self_calibrate``: the smoother tracks the Hall offset and moment scales too (``SmootherSettings``)."""
    rig = rig or load_rig()
    if method == "batch":
        result = batch_refine(recording, rig, block=block, static=static)
        notes = [f"fix from the first {result.init_blocks} block(s) ({result.init.configurations} configurations), "
                 f"LM converged in {result.iterations} iterations"]
        return result.estimates, result.account, notes
    if self_calibrate:
        settings = SmootherSettings(self_calibrate=True)
        estimator = ContinuityChecked(FixedLagLocalizer(rig, recording.epm_moment, block=block, lag=lag,
                                                        settings=settings), rig)
    else:
        estimator = make_online_estimator(method, rig, recording.epm_moment, block=block, lag=lag)
    estimates = run_online(estimator, recording, progress=progress)
    notes = []
    if getattr(estimator, "diverged", False):
        notes.append("the estimate diverged (left the plausible region) and was frozen")
    if method == "smoother":
        if estimator.fixes == 0:
            notes.append(f"no fix: {estimator.last_init.reason if estimator.last_init else 'not enough data'}")
        else:
            notes.append(f"first fix at t = {estimates[0].t:.2f} s; {estimator.fixes} fix(es); status {estimator.status}")
    if self_calibrate:
        state = estimator.calibration_state()
        notes.extend(["no self-calibration estimate: no fix since the last loss of track"] if state is None
                     else state.summary_lines())
    return estimates, estimator.account, notes


def check_args(args):
    """Refuse options that do not apply to --method and outputs that would overwrite the input."""
    refuse_inapplicable({"--lag": (args.lag, ("smoother",)), "--static": (args.static, ("batch",)),
                         "--self-calibrate": (args.self_calibrate, ("smoother",))}, args.method, "--method")
    output_file(args.out, "--out", inputs=[args.recording])
    output_file(args.mcap, "--mcap", inputs=[args.recording, args.out])
    output_folder(args.plot, "--plot")


def _write_extras(args, recording, estimates, rig):
    """--mcap and --plot: the run for Foxglove and its figures."""
    if args.mcap is not None:
        from magfg.io.mcap_export import write_mcap

        write_mcap(args.mcap, recording, estimates, rig)
        print(f"  Foxglove MCAP written to {args.mcap}")
    if args.plot is not None:
        from magfg.commands.plot import plot_run
        from magfg.plots.runs import run_from_estimates

        plot_run(recording, [run_from_estimates(estimates, args.method)], rig, args.plot)


def run(args):
    check_args(args)
    rig = rig_from_args(args)
    if args.self_calibrate:
        require_params(rig)  # a --rig file without [self_calibration] fails here, by name
    recording = read_recording(args.recording)
    start = time.perf_counter()
    estimates, account, notes = localize(recording, args.method, args.block, lag=args.lag, static=bool(args.static),
                                         progress=not args.quiet, rig=rig, self_calibrate=bool(args.self_calibrate))
    elapsed = time.perf_counter() - start
    if args.out is not None:
        write_estimates_csv(args.out, estimates)
    print(f"{args.method}: {len(estimates)} estimates from {args.recording} in {elapsed:.2f} s"
          + (f", written to {args.out}" if args.out is not None else ""))
    print("  " + account.summary())
    print("  " + quality_summary(estimates))
    for note in notes:
        print("  " + note)
    usable = [e for e in estimates if e.ok]
    if usable:
        last = usable[-1]
        print(f"  final ok pose: position {last.position.round(5)} m, quaternion (w,x,y,z) {last.quaternion_wxyz.round(4)}")
    if recording.has_truth and usable:
        for line in evaluate(recording, usable).summary_lines():
            print("  " + line)
    _write_extras(args, recording, estimates, rig)
    if not usable:
        print("magfg localize: no estimate is ok: the data do not support a pose", file=sys.stderr)
        return 1
    return 0
