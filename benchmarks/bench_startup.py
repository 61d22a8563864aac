"""Start-up time of the ``magfg`` command line (target: ``--help`` and ``info`` ≤ 0.5 s).

Runs each command in a fresh interpreter (``python -m magfg.cli``, what the ``magfg``
script does) several times and prints the median and fastest wall time, and the
modules the command imported that it should not need (gtsam, matplotlib, scipy, the
studies); next to them, a bare interpreter importing h5py, the least ``info`` can cost. Run: python benchmarks/bench_startup.py [--repeats N]
"""

import argparse
import statistics
import subprocess
import sys
import time

from magfg.core.rig import rig_file

HEAVY = ("gtsam", "matplotlib", "scipy", "magfg.studies", "magfg.estimators")
# Run the command in-process, then name the heavy modules it loaded (on stderr).
REPORT_IMPORTS = f"""
import sys
from magfg.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(" ".join(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)
"""


def wall_times(argv, repeats, command=("-m", "magfg.cli")):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, *command, *argv], stdout=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - start)
    return times


def heavy_imports(argv):
    result = subprocess.run([sys.executable, "-c", REPORT_IMPORTS, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, check=True)
    lines = result.stderr.splitlines()
    return lines[-1] if lines else ""


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    repeats = parser.parse_args().repeats
    recording = str(rig_file().parent / "sample_static_m2.h5")
    baseline = wall_times(["--version"], repeats)
    print(f"python + magfg --version: median {statistics.median(baseline):.3f} s")
    floor = wall_times([], repeats, command=("-c", "import h5py"))
    print(f"python -c 'import h5py' (the floor for info: h5py and numpy): median {statistics.median(floor):.3f} s")
    for argv, target in ((["--help"], 0.5), (["info", recording], 0.5), (["localize", "--help"], None),
                         (["study", "--help"], None)):
        times = wall_times(argv, repeats)
        label = "magfg " + " ".join("REC.h5" if a == recording else a for a in argv)
        verdict = "" if target is None else f" (target ≤ {target} s: {'met' if statistics.median(times) <= target else 'MISSED'})"
        heavy = heavy_imports(argv)
        print(f"{label:24s} median {statistics.median(times):.3f} s, fastest {min(times):.3f} s{verdict}; "
              f"heavy imports: {heavy or 'none'}")


if __name__ == "__main__":
    main()
