"""End-to-end latency of ``magfg live``: reading timestamp → estimate available, at 50 Hz in real time.

Replays a recording through the whole live pipeline (reader process, bounded queue, pairing
with the recording's EPM poses as a pose stream, estimator) at real-time speed, once with
the fixed-lag smoother and once with the paper's EKF, and prints the median and p99 latency
of the estimates (one per block of n samples; latency counted from the block's last
reading), and the p99 after the first estimate (the smoother's first one includes its
global initialization). The status line on stderr shows progress.
Run: python benchmarks/bench_live_latency.py [--seconds 20] [--recording REC.h5]
"""

import argparse

import numpy as np

from magfg.live.epm_sources import recording_source
from magfg.live.pipeline import run_pipeline
from magfg.live.reader import ReplayedSensors
from magfg.live.view import LiveView
from magfg.estimators.online import ONLINE_METHODS, make_online_estimator
from magfg.io.recording import read_recording
from magfg.core.rig import load_rig
from magfg.sim.simulator import SimulationSpec, simulate


def latency_ms(recording, method, rig, quiet):
    estimator = make_online_estimator(method, rig, recording.epm_moment)
    result = run_pipeline(ReplayedSensors.of(recording), recording_source(recording), estimator,
                          view=LiveView(status=not quiet))
    if not result.balanced:
        raise SystemExit(f"{method}: the account does not balance: {result.accounts}")
    return 1e3 * result.latencies, result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated recording length, s (default 20)")
    parser.add_argument("--recording", help="replay this recording instead of a simulated one")
    parser.add_argument("--quiet", action="store_true", help="no status line")
    args = parser.parse_args()
    rig = load_rig()
    if args.recording:
        recording = read_recording(args.recording)
    else:
        recording = simulate(SimulationSpec(n_epms=2, seconds=args.seconds, seed=4))
    duration = recording.t[-1] - recording.t[0]
    rate = (recording.n_samples - 1) / duration
    print(f"replaying {recording.n_samples} samples ({duration:.1f} s at {rate:.0f} Hz, {recording.n_epms} EPMs) "
          "through the live pipeline in real time")
    for method in ONLINE_METHODS:
        latency, result = latency_ms(recording, method, rig, args.quiet)
        if len(latency) < 2:
            raise SystemExit(f"{method}: {len(latency)} estimate(s): replay a longer recording")
        print(f"{method:9s} {len(latency):4d} estimates  latency median {np.median(latency):6.2f} ms  "
              f"p99 {np.percentile(latency, 99):6.2f} ms  max {latency.max():6.2f} ms  "
              f"p99 after the first {np.percentile(latency[1:], 99):6.2f} ms  "
              f"({result.accounts['magnetometer'].used} samples used)")


if __name__ == "__main__":
    main()
