"""magfg localize REC.h5 --method ekf --out EST.csv: estimate the pose over a recording."""

from magfg.estimate import write_estimates_csv
from magfg.evaluation import evaluate
from magfg.localization import ONLINE_METHODS, make_online_estimator, run_online
from magfg.recording import read_recording
from magfg.rig import load_rig


def configure(parser):
    rig = load_rig()
    parser.add_argument("recording", help="a magfg recording (.h5)")
    parser.add_argument("--method", choices=ONLINE_METHODS, default="ekf", help="estimator (default ekf)")
    parser.add_argument("--block", type=int, default=rig.block,
                        help=f"samples (EPM configurations) per update (default {rig.block})")
    parser.add_argument("--out", help="estimate CSV to write (t,x,y,z,qw,qx,qy,qz, covariance)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def localize(recording, method, block, lag=None, progress=True):
    """Estimates and the estimator's sample account for ``recording``."""
    estimator = make_online_estimator(method, load_rig(), recording.epm_moment, block=block, lag=lag)
    return run_online(estimator, recording, progress=progress), estimator


def run(args):
    recording = read_recording(args.recording)
    estimates, estimator = localize(recording, args.method, args.block, progress=not args.quiet)
    if args.out:
        write_estimates_csv(args.out, estimates)
    print(f"{args.method}: {len(estimates)} estimates from {args.recording}" + (f", written to {args.out}" if args.out else ""))
    print("  " + estimator.account.summary())
    if getattr(estimator, "diverged", False):
        print("  the estimate diverged (left the plausible region) and was frozen")
    if estimates:
        last = estimates[-1]
        print(f"  final pose: position {last.position.round(5)} m, quaternion (w,x,y,z) {last.quaternion_wxyz.round(4)}")
    if recording.has_truth and estimates:
        for line in evaluate(recording, estimates).summary_lines():
            print("  " + line)
    return 0
