"""Studies on a dask.distributed LocalCluster: the 4 × 4 × 2 sweep's wall time (target ≤ 60 s on
2 workers) and the full-size observer10k scaling in poses per second per core.

1. ``magfg study sweep --study observer --quick --grid m=1,2,3,4 n=1,5,10,20 errors=none,realistic``
   (the suite's sweep: the paper's EKF and --quick's 2 smoother poses per point) through a 2-worker
   cluster, no cache; with --ekf-only also with ``smoother_poses=0``.
2. observer10k at full size (chunks of 1000 poses, 500 iterations, no diagnostics) on clusters of
   1 and 2 single-threaded workers: poses per second, per core, and the wall time per 10,000 poses
   per core (what docs/cluster.md quotes).
The clusters are started before the clock starts (worker start-up is not counted); the first
chunks on a new worker pay its imports and numba cache loads, as a real cluster's do.
Run: python benchmarks/bench_cluster.py [--poses 2000] [--workers 1 2] [--ekf-only] [--out DIR]
"""

import argparse
import os
import tempfile
import time
from pathlib import Path

from dask.distributed import LocalCluster

from magfg.cli import main
from magfg.core.rig import load_rig
from magfg.studies import observer10k
from magfg.studies.parallel import Execution

SWEEP_TARGET = 60.0  # s, 4 × 4 × 2 quick observer studies on 2 workers
GRID = ["m=1,2,3,4", "n=1,5,10,20", "errors=none,realistic"]


def local_cluster(workers):
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tcp",
                        dashboard_address=None)


def sweep_seconds(address, out, smoother_poses):
    extra = [] if smoother_poses is None else [f"smoother_poses={smoother_poses}"]
    start = time.perf_counter()
    code = main(["study", "sweep", "--study", "observer", "--quick", "--no-progress", "--no-cache", "--backend", "dask",
                 "--address", address, "--grid", *GRID, *extra, "--out", str(out)])
    if code != 0:
        raise SystemExit(f"the sweep failed with status {code}")
    return time.perf_counter() - start


def observer10k_rate(address, poses, out):
    """Poses per second of the full-size study (no diagnostics) on the cluster at ``address``."""
    params = observer10k.Params(poses=poses, diagnostics=0)
    execution = Execution(backend="dask", address=address, progress=False)
    summary = observer10k.run(params, out, execution, load_rig())
    return poses / summary["seconds"], summary


def main_benchmark():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=2000, help="observer10k poses per run (chunks of 1000)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="cluster sizes for the scaling")
    parser.add_argument("--ekf-only", action="store_true", help="also time the sweep without the smoother poses")
    parser.add_argument("--out", type=Path, default=None, help="keep the outputs here (default: a temporary folder)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch)
        print(f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the start")
        with local_cluster(2) as cluster:
            seconds = sweep_seconds(cluster.scheduler_address, out / "sweep", smoother_poses=None)
            print(f"sweep 4 x 4 x 2 quick observer studies (EKF and 2 smoother poses each), 2 workers: {seconds:.1f} s "
                  f"(target <= {SWEEP_TARGET:.0f} s): {'OK' if seconds <= SWEEP_TARGET else 'OVER'}")
            if args.ekf_only:
                seconds = sweep_seconds(cluster.scheduler_address, out / "sweep_ekf", smoother_poses=0)
                print(f"sweep 4 x 4 x 2 quick observer studies, EKF only, 2 workers: {seconds:.1f} s")
        rates = {}
        for workers in args.workers:
            with local_cluster(workers) as cluster:
                rate, summary = observer10k_rate(cluster.scheduler_address, args.poses, out / f"observer10k_{workers}")
            rates[workers] = rate
            print(f"observer10k full size, {args.poses} poses, {workers} worker(s): {summary['seconds']:.1f} s, "
                  f"{rate:.1f} poses/s, {rate / workers:.1f} poses/s per core, "
                  f"{10_000 / (rate / workers) / 60:.1f} min per 10,000 poses per core")
        if len(rates) > 1:
            low, high = min(rates), max(rates)
            print(f"scaling {low} -> {high} workers: x{rates[high] / rates[low]:.2f} "
                  f"(efficiency {rates[high] / rates[low] / (high / low):.0%})")


if __name__ == "__main__":
    main_benchmark()
