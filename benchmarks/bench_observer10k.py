"""Wall time of the 10,000-pose study (target: ≤ 2 minutes on 2 cores) and its headline figures.

Runs ``magfg study observer10k`` with its default sizes, without the cache (so the time
is a real computation), writing into benchmarks/out/observer10k unless told otherwise.
Run: python benchmarks/bench_observer10k.py [--poses N] [--jobs J] [--out DIR]
"""

import argparse
import os
import time
from pathlib import Path

from magfg.studies import observer10k
from magfg.studies.parallel import Execution
from magfg.studies.report import percent

TARGET = 120.0  # s


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=observer10k.Params().poses)
    parser.add_argument("--jobs", type=int, default=-1, help="joblib n_jobs (default: one worker per core)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "out" / "observer10k")
    args = parser.parse_args()
    params = observer10k.Params(poses=args.poses)
    start = time.perf_counter()
    s = observer10k.run(params, args.out, Execution(jobs=args.jobs, cache_dir=None))
    wall = time.perf_counter() - start
    print(f"observer10k: {params.poses} poses, m = {params.n_epms}, n = {params.block}, {params.iterations} iterations, "
          f"{os.cpu_count()} cores")
    print(f"  wall time: {s['seconds']:.1f} s for the poses, {wall:.1f} s with diagnostics and figures "
          f"(target <= {TARGET:.0f} s): {'OK' if wall <= TARGET else 'OVER'}")
    print(f"  converged (paper's criterion): {percent(s['converged_fraction'])}  (paper 100.0 %)")
    print(f"  below 1 mm at finish:          {percent(s['below_1mm_fraction'])}  (paper 95.0 %)")
    print(f"  orientation converged before k = {s['orientation_converged_before']}: "
          f"{percent(s['orientation_converged_before_fraction'])}  (paper: 100 % before k = 1000)")
    print(f"  diverged (EKF gave up):        {percent(s['diverged_fraction'])}")
    print(f"  figures and report: {args.out}")


if __name__ == "__main__":
    main()
