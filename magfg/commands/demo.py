"""magfg demo: the built-in example — simulate, localize, print the errors."""

import tempfile
from pathlib import Path

from magfg.commands.arguments import output_folder, positive
from magfg.commands.info import describe
from magfg.commands.localize import localize
from magfg.io.estimates import write_estimates_csv
from magfg.core.estimate import quality_summary
from magfg.core.evaluation import evaluate
from magfg.io.recording import read_recording, write_recording
from magfg.sim.simulator import SimulationSpec, simulate


def configure(parser):
    parser.add_argument("--seconds", type=positive, default=60.0, help="simulated duration in s (default 60)")
    parser.add_argument("--seed", type=int, default=4, help="random seed (default 4)")
    parser.add_argument("--out", default=None, help="folder for the recording and estimates (default a temporary one)")


def run(args):
    folder = output_folder(args.out, "--out") or Path(tempfile.mkdtemp(prefix="magfg-demo-"))
    folder.mkdir(parents=True, exist_ok=True)
    recording_path = folder / "demo.h5"
    write_recording(recording_path, simulate(SimulationSpec(n_epms=2, seconds=args.seconds, seed=args.seed)))
    recording = read_recording(recording_path)
    print(f"simulated {recording_path}:")
    for line in describe(recording):
        print("  " + line)
    for method in ("smoother", "batch", "ekf"):
        estimates, account, notes = localize(recording, method, block=None, static=True, progress=False)
        csv_path = folder / f"estimate_{method}.csv"
        write_estimates_csv(csv_path, estimates)
        print(f"{method} ({csv_path}): {account.summary()}")
        for line in [quality_summary(estimates)] + notes + evaluate(recording, estimates).summary_lines():
            print("  " + line)
    return 0
