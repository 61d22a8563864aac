"""Import time of a 10-minute, 50 Hz bag (2 EPMs, tracker truth): ROS 1, ROS 2 MCAP and ROS 2 sqlite3.

The bags are written by ``magfg.io.rosbag_export`` from a simulated recording (30 000
samples, 150 000 messages) into a temporary folder; each import is timed once, warm.
Target (issue 11): ≤ 10 s. Run: ``.venv/bin/python benchmarks/bench_ros_import.py [--seconds S]``.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from magfg.core.rig import load_rig
from magfg.io.rosbag_export import FORMATS, default_topic_map, write_bag
from magfg.io.rosbag_import import import_bag
from magfg.sim.simulator import SimulationSpec, simulate


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="recording length in s (default 600)")
    args = parser.parse_args()
    rig = load_rig()
    recording = simulate(SimulationSpec(n_epms=2, seconds=args.seconds, seed=1))
    print(f"recording: {recording.n_samples} samples over {args.seconds:g} s, {recording.n_epms} EPMs, truth")
    with tempfile.TemporaryDirectory() as folder:
        for fmt in FORMATS:
            path = Path(folder) / ("run.bag" if fmt == "ros1" else fmt)
            start = time.perf_counter()
            write_bag(path, recording, fmt)
            written = time.perf_counter() - start
            start = time.perf_counter()
            back, report = import_bag(path, default_topic_map(recording.n_epms, True), rig)
            elapsed = time.perf_counter() - start
            error = float(np.max(np.abs(back.mag - recording.mag)))
            print(f"{fmt:13s} import {elapsed:6.2f} s ({report.samples} samples, field max |Δ| {error:.1e} T); "
                  f"export {written:.2f} s")


if __name__ == "__main__":
    main()
