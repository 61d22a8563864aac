"""Moving robot: error vs speed (issue 10, item 7).

Each run is its own physical rig (``rig_seed`` = run index): exact cylindrical EPMs, the realistic
error budget, m = 2, 30 s of a smooth random path (``MotionSpec("move")``) at 0 … 30 mm/s with a
turn rate of 2 °/s per mm/s (at most 45 °/s), the LSM6DS3 gyro recorded. Localized online by

- smoother + IMU: ``SmootherSettings(motion_model="imu")``;
- smoother: ``motion_model="random_walk"`` (the block-static model of the paper);
- ekf: the paper's EKF.

The IMU variant needs ``SmootherSettings.motion_model``; without it the script says so and runs
the others (then "smoother" is today's default, the random walk).

Per speed and estimator: median / p95 position and orientation error over the ok estimates after
the first fix; lost: episodes of ≥ 3 consecutive blocks, after the first fix, with no estimate or
one outside the paper's tolerance; tracked: fraction of runs with a fix within 5 s, no lost
episode and the last block's estimate within tolerance; RTF: compute (process CPU time, one thread)
over data time, median and max over the runs, re-initializations included.
Prints a Markdown table and saves a figure (error vs speed, log y).

Run: python benchmarks/bench_moving.py [--runs 20 --seconds 30 --out benchmarks/out]
"""

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # one core: the real-time factor is per core

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from magfg.core.evaluation import evaluate, truth_at  # noqa: E402
from magfg.core.metrics import within_tolerance  # noqa: E402
from magfg.core.rig import load_rig  # noqa: E402
from magfg.estimators.ekf import PaperEKF  # noqa: E402
from magfg.estimators.online import ContinuityChecked  # noqa: E402
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings  # noqa: E402
from magfg.sim.sensor_motion import MotionSpec  # noqa: E402
from magfg.sim.simulator import SimulationSpec, simulate  # noqa: E402

SPEEDS_MM_S = (0.0, 0.2, 1.0, 5.0, 10.0, 20.0, 30.0)
TURN_PER_SPEED = 2.0  # °/s per mm/s
MAX_TURN_DEG_S = 45.0
LOST_BLOCKS = 3  # consecutive bad blocks that make a lost episode
FIX_WITHIN_S = 5.0


def turn_rate(speed_mm_s):
    return min(TURN_PER_SPEED * speed_mm_s, MAX_TURN_DEG_S)


def variants():
    """{name: estimator factory (rig, moments) -> online estimator}, and whether the IMU variant exists."""
    has_motion_model = "motion_model" in {f.name for f in dataclasses.fields(SmootherSettings)}
    found = {}
    if has_motion_model:
        found["smoother + IMU"] = lambda rig, m: FixedLagLocalizer(rig, m, settings=SmootherSettings(motion_model="imu"))
        found["smoother"] = lambda rig, m: FixedLagLocalizer(rig, m, settings=SmootherSettings(motion_model="random_walk"))
    else:
        found["smoother"] = lambda rig, m: FixedLagLocalizer(rig, m)
    found["ekf"] = lambda rig, m: PaperEKF(rig, m)
    return found, has_motion_model


def lost_episodes(good):
    """Runs of ≥ LOST_BLOCKS consecutive False in ``good``."""
    episodes, run = 0, 0
    for g in good:
        run = 0 if g else run + 1
        episodes += run == LOST_BLOCKS
    return episodes


def run_one(rig, make, speed_mm_s, run, seconds):
    spec = SimulationSpec(n_epms=2, seconds=seconds, seed=10_000 + 100 * SPEEDS_MM_S.index(speed_mm_s) + run,
                          rig_seed=run, errors="realistic", field_model="cylinder",
                          motion=MotionSpec("move", speed=speed_mm_s * 1e-3, turn=np.radians(turn_rate(speed_mm_s))))
    recording = simulate(spec, rig)
    estimator = ContinuityChecked(make(rig, recording.epm_moment), rig)
    start = time.process_time()
    estimates = [e for s in recording.samples() if (e := estimator.push(s)) is not None]
    rtf = (time.process_time() - start) / seconds
    first = next((i for i, e in enumerate(estimates) if e.quality == "ok"), None)
    if first is None:
        return dict(position=np.array([]), angle=np.array([]), lost=0, tracked=False, rtf=rtf)
    after = estimates[first:]
    evaluation = evaluate(recording, after)
    ok = np.array([e.quality == "ok" for e in after])
    R_true, p_true = truth_at(recording, evaluation.t)
    inside = dict(zip(evaluation.t, within_tolerance(p_true, [e.position for e in after], R_true,
                                                     [e.rotation for e in after])))
    block_ends = recording.t[rig.block - 1::rig.block]
    good = [inside.get(t, False) for t in block_ends[block_ends >= after[0].t]]  # no estimate: not tracked
    lost = lost_episodes(good)
    tracked = after[0].t <= FIX_WITHIN_S and lost == 0 and bool(good[-1])
    return dict(position=evaluation.position_error[ok], angle=evaluation.angle_error_deg[ok], lost=lost,
                tracked=tracked, rtf=rtf)


def summarize(results):
    position = np.concatenate([r["position"] for r in results])
    angle = np.concatenate([r["angle"] for r in results])
    rtf = np.array([r["rtf"] for r in results])

    def stats(x, scale):
        return (np.median(x) * scale, np.percentile(x, 95) * scale) if len(x) else (np.nan, np.nan)

    return dict(position=stats(position, 1e3), angle=stats(angle, 1.0), lost=sum(r["lost"] for r in results),
                tracked=np.mean([r["tracked"] for r in results]), rtf=(np.median(rtf), rtf.max()))


def markdown(table, runs, seconds):
    lines = [f"{runs} runs × {seconds:g} s per speed, m = 2, exact cylinder, realistic errors (one rig per run)", "",
             "| speed mm/s | turn °/s | estimator | position median / p95 mm | orientation median / p95 ° "
             "| lost | tracked | RTF median / max |",
             "|---:|---:|---|---:|---:|---:|---:|---:|"]
    for (speed, name), s in table.items():
        lines.append(f"| {speed:g} | {turn_rate(speed):g} | {name} | {s['position'][0]:.2f} / {s['position'][1]:.2f} "
                     f"| {s['angle'][0]:.2f} / {s['angle'][1]:.2f} | {s['lost']} | {100 * s['tracked']:.0f} % "
                     f"| {s['rtf'][0]:.2f} / {s['rtf'][1]:.2f} |")
    return "\n".join(lines)


def figure(table, names, path):
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for name in names:
        speeds = [s for s in SPEEDS_MM_S if (s, name) in table]
        for ax, key in zip(axes, ("position", "angle")):
            ax.plot(speeds, [table[s, name][key][0] for s in speeds], "o-", label=f"{name} median")
            ax.plot(speeds, [table[s, name][key][1] for s in speeds], "x--", alpha=0.6, label=f"{name} p95")
    axes[0].set_ylabel("position error (mm)")
    axes[1].set_ylabel("orientation error (°)")
    speeds = sorted({speed for speed, _ in table})
    for ax in axes:
        ax.set_yscale("log")
        ax.set_xscale("symlog", linthresh=0.2)
        ax.set_xlim(0.0, 1.2 * max(speeds))
        ax.set_xticks(speeds, [f"{v:g}" for v in speeds])
        ax.set_title("a speed without ok estimates has no point", fontsize=8)
        ax.set_xlabel("speed (mm/s); turn 2 °/s per mm/s, ≤ 45 °/s")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="runs per speed (default 20)")
    parser.add_argument("--seconds", type=float, default=30.0, help="data per run in s (default 30)")
    parser.add_argument("--speeds", type=float, nargs="+", default=SPEEDS_MM_S, choices=SPEEDS_MM_S,
                        metavar="MM_PER_S", help=f"subset of {SPEEDS_MM_S}")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out"))
    args = parser.parse_args()
    if args.runs < 1 or args.seconds <= 0:
        parser.error("--runs must be ≥ 1 and --seconds > 0")
    rig = load_rig().with_field_model("cylinder")
    found, has_motion_model = variants()
    if not has_motion_model:
        print("smoother + IMU: unavailable (SmootherSettings has no motion_model yet); "
              "'smoother' is today's default random walk")
    table = {}
    for speed in args.speeds:
        for name, make in found.items():
            results = [run_one(rig, make, speed, run, args.seconds) for run in range(args.runs)]
            table[speed, name] = summarize(results)
            s = table[speed, name]
            print(f"{speed:5g} mm/s {name:15s} position {s['position'][0]:7.2f} / {s['position'][1]:7.2f} mm  "
                  f"orientation {s['angle'][0]:6.2f} / {s['angle'][1]:6.2f}°  lost {s['lost']:3d}  "
                  f"tracked {100 * s['tracked']:3.0f} %  RTF {s['rtf'][0]:.2f} / {s['rtf'][1]:.2f}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bench_moving.png"
    figure(table, list(found), path)
    print()
    print(markdown(table, args.runs, args.seconds))
    print(f"\nfigure: {path}")


if __name__ == "__main__":
    main()
