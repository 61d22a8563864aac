"""Wall time of the 10,000-pose study (target: ≤ 60 s on 2 cores) and its headline figures.

Runs ``magfg study observer10k`` with its default sizes, without the cache (so the time
is a real computation), writing into benchmarks/out/observer10k unless told otherwise.
Prints the wall time, the CPU seconds its chunks took (their sum over the cores is what
the wall time is on an otherwise idle machine) and the load average before and after,
since the machine may be shared, and the paper's numbers for both EPM path models.
Run: python benchmarks/bench_observer10k.py [--poses N] [--jobs J] [--paths smooth|independent] [--out DIR]
"""

import argparse
import os
import time
from pathlib import Path

from magfg.studies import observer10k
from magfg.studies.configurations import PATHS
from magfg.studies.parallel import Execution
from magfg.studies.report import percent

TARGET = 60.0  # s


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=observer10k.Params().poses)
    parser.add_argument("--jobs", type=int, default=-1, help="joblib n_jobs (default: one worker per core)")
    parser.add_argument("--paths", choices=list(PATHS), default=observer10k.Params().paths)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "out" / "observer10k")
    args = parser.parse_args()
    params = observer10k.Params(poses=args.poses, paths=args.paths)
    load_before = os.getloadavg()
    start = time.perf_counter()
    s = observer10k.run(params, args.out, Execution(jobs=args.jobs, cache_dir=None))
    wall = time.perf_counter() - start
    load_after = os.getloadavg()
    cores = os.cpu_count()
    print(f"observer10k: {params.poses} poses, m = {params.n_epms}, n = {params.block}, {params.iterations} iterations, "
          f"paths {params.paths}, {cores} cores")
    print(f"  load average (1, 5, 15 min) before {', '.join(f'{v:.1f}' for v in load_before)}, "
          f"after {', '.join(f'{v:.1f}' for v in load_after)}")
    print(f"  wall time: {s['seconds']:.1f} s for the poses and diagnostics, {wall:.1f} s with figures "
          f"(target <= {TARGET:.0f} s): {'OK' if wall <= TARGET else 'OVER'}")
    print(f"  CPU time of the chunks: {s['chunk_cpu_seconds']:.1f} s, i.e. {s['chunk_cpu_seconds'] / cores:.1f} s "
          f"of wall time on {cores} otherwise idle cores")
    for paths, h in s["by_paths"].items():
        print(f"  {observer10k.PATH_LABELS[paths]} ({h['poses']} poses):")
        print(f"    converged (paper's criterion): {percent(h['converged_fraction'])}  (paper 100.0 %)")
        print(f"    below 1 mm at finish:          {percent(h['below_1mm_fraction'])}  (paper 95.0 %)")
        print(f"    orientation converged before k = {s['orientation_converged_before']}: "
              f"{percent(h['orientation_converged_before_fraction'])}  (paper: 100 % before k = 1000)")
    print(f"  diverged (EKF gave up), {params.paths}: {percent(s['diverged_fraction'])}")
    print(f"  figures and report: {args.out}")


if __name__ == "__main__":
    main()
