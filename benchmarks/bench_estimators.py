"""EKF vs fixed-lag smoother vs batch on the same simulated recordings (issue targets).

m = 2 EPMs, n = 20, 50 Hz, random static poses anywhere in the workspace at any
orientation; once noise-only, once with the realistic error budget. Prints, per method:
convergence rate (the paper's criterion), time to first fix (s of data and n·k), median and
95th-percentile final errors, per-sample latency (median, p99, measured alone), and — noise-only — the
batch position RMSE beside the Cramér–Rao bound from the factors' information at the true
pose. Also times the batch on one 10-minute recording. Saves a figure of error vs time.

Run: python benchmarks/bench_estimators.py [--poses 50 --seconds 120 --jobs 2 --out benchmarks/out]
"""

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from joblib import Parallel, delayed  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from tqdm import tqdm  # noqa: E402

from factors import field_in_sensor, gravity_direction  # noqa: E402
from magfg.estimators.batch import batch_refine  # noqa: E402
from magfg.estimators.ekf import PaperEKF  # noqa: E402
from magfg.core.evaluation import evaluate  # noqa: E402
from magfg.estimators.noise import graph_noise  # noqa: E402
from magfg.core.rig import load_rig  # noqa: E402
from magfg.sim.simulator import SimulationSpec, simulate  # noqa: E402
from magfg.estimators.smoother import FixedLagLocalizer  # noqa: E402

METHODS = ("ekf", "smoother", "batch")


def position_crb(rig, recording):
    """Trace of the position block of the inverse information of all factors at the truth (m²)."""
    noise = graph_noise(rig)
    R = Rotation.from_quat(recording.truth_orientation[0], scalar_first=True).as_matrix()
    p = recording.truth_position[0]
    usable = ~recording.mag_saturated
    _, J = field_in_sensor(R, p, recording.epm_position[usable], recording.epm_axis[usable], recording.epm_moment,
                           rig.field_model)
    J = J.reshape(-1, 6) / noise.field
    information = J.T @ J
    _, J_up = gravity_direction(R, rig.up_world)
    blocks = recording.n_samples // rig.block
    information += blocks * rig.block * (J_up.T @ J_up) / noise.gravity**2
    return float(np.trace(np.linalg.inv(information)[3:, 3:]))


def timed_online(estimator, recording):
    estimates, latency = [], []
    for sample in recording.samples():
        start = time.perf_counter()
        estimate = estimator.push(sample)
        latency.append(time.perf_counter() - start)
        if estimate is not None:
            estimates.append(estimate)
    return estimates, np.array(latency)


def run_pose(errors, seed, seconds):
    rig = load_rig()
    recording = simulate(SimulationSpec(n_epms=2, seconds=seconds, seed=seed, errors=errors))
    out = {"crb_position": position_crb(rig, recording)}
    runs = {
        "ekf": timed_online(PaperEKF(rig, recording.epm_moment), recording)[0],
        "smoother": timed_online(FixedLagLocalizer(rig, recording.epm_moment), recording)[0],
    }
    try:
        batch = batch_refine(recording, rig, static=True, covariances=False)
        runs["batch"] = batch.estimates
        out["batch_fix_samples"] = batch.init_blocks * rig.block
    except ValueError:  # no fix anywhere in the recording: counted as not converged
        runs["batch"] = []
        out["batch_fix_samples"] = None
    for method, estimates in runs.items():
        if not estimates:
            out[method] = None
            continue
        ev = evaluate(recording, estimates)
        out[method] = {
            "t": ev.t, "position_error": ev.position_error, "angle_error": ev.angle_error_deg,
            "converged": ev.converged, "fix_samples": ev.configurations_to_converge,
        }
    if out["batch"] is not None:  # the batch smooths over all data: its fix is the initializer's window
        out["batch"]["fix_samples"] = out["batch_fix_samples"] if out["batch"]["converged"] else None
    return out


def summarize(results, rig, label):
    print(f"\n== {label}: {len(results)} random static poses, m = 2, n = {rig.block}, {rig.rate:g} Hz ==")
    header = (f"{'method':<9} {'converged':>9} {'fix median s':>12} {'fix n*k':>8} {'fix p95 s':>9} "
              f"{'e_p med mm':>10} {'e_p p95 mm':>10} {'e_R med deg':>11} {'e_R p95 deg':>11}")
    print(header)
    for method in METHODS:
        runs = [r[method] for r in results]
        ok = [r for r in runs if r is not None]
        converged = [r for r in ok if r["converged"]]
        fixes = np.array([r["fix_samples"] for r in converged if r["fix_samples"] is not None], dtype=float)
        e_p = np.array([r["position_error"][-1] for r in ok]) * 1e3
        e_R = np.array([r["angle_error"][-1] for r in ok])
        fix_s = fixes / rig.rate
        print(f"{method:<9} {len(converged) / len(runs):>8.0%} "
              f"{np.median(fix_s) if len(fixes) else float('nan'):>12.2f} "
              f"{np.median(fixes) if len(fixes) else float('nan'):>8.0f} "
              f"{np.percentile(fix_s, 95) if len(fixes) else float('nan'):>9.2f} "
              f"{np.median(e_p):>10.3f} {np.percentile(e_p, 95):>10.3f} {np.median(e_R):>11.3f} "
              f"{np.percentile(e_R, 95):>11.3f}")
    if label.startswith("noise"):  # with unmodelled rig errors the noise-only bound does not apply
        batch = [r["batch"] for r in results if r["batch"] is not None]
        rmse = np.sqrt(np.mean([r["position_error"][-1] ** 2 for r in batch]))
        crb = np.sqrt(np.mean([r["crb_position"] for r in results]))
        print(f"batch position RMSE {rmse * 1e6:.2f} µm vs Cramér–Rao bound {crb * 1e6:.2f} µm: "
              f"ratio {rmse / crb:.3f} (target <= 1.1)")


def plot(all_results, seconds, path):
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    colors = {"ekf": "tab:red", "smoother": "tab:blue", "batch": "tab:green"}
    grid = np.linspace(0.4, seconds, 300)
    for col, (label, results) in enumerate(all_results.items()):
        for row, (key, scale, unit) in enumerate((("position_error", 1e3, "mm"), ("angle_error", 1.0, "deg"))):
            ax = axes[row, col]
            for method in METHODS:
                traces = []
                for r in results:
                    run = r[method]
                    if run is None:
                        continue
                    values = np.interp(grid, run["t"], run[key] * scale, left=np.nan)
                    traces.append(values)
                traces = np.array(traces)
                median = np.nanmedian(traces, axis=0)
                lo, hi = np.nanpercentile(traces, [10, 90], axis=0)
                ax.plot(grid, median, color=colors[method], label=f"{method} (median)")
                ax.fill_between(grid, lo, hi, color=colors[method], alpha=0.15)
            ax.set_yscale("log")
            ax.set_ylabel(f"{'position' if row == 0 else 'orientation'} error ({unit})")
            ax.set_title(f"{label}: {'e_p' if row == 0 else 'geodesic angle'}, 10–90 % band")
            ax.grid(True, which="both", alpha=0.3)
            if row == 1:
                ax.set_xlabel("time (s of data at 50 Hz)")
            if row == 0 and col == 0:
                ax.axhline(5.0, color="gray", ls="--", lw=0.8, label="5 mm (paper's per-axis threshold)")
            ax.legend(fontsize=8)
    fig.suptitle("Paper EKF (T0 = I) vs fixed-lag smoother vs batch, m = 2, n = 20")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def measure_latency(rig, poses, seconds):
    """Per-sample push latency of the smoother and the EKF, one process, poses run in turn."""
    latency = {"ekf": [], "smoother": []}
    updates = {"ekf": [], "smoother": []}
    for seed in range(poses):
        recording = simulate(SimulationSpec(n_epms=2, seconds=seconds, seed=1000 + seed))
        for method, estimator in (("ekf", PaperEKF(rig, recording.epm_moment)),
                                  ("smoother", FixedLagLocalizer(rig, recording.epm_moment))):
            estimates, per_sample = timed_online(estimator, recording)
            latency[method].append(per_sample)
            updates[method].append(per_sample[rig.block - 1::rig.block])
    print(f"\nper-sample latency at 50 Hz ({poses} recordings of {seconds:g} s, one core, sequential):")
    for method in ("smoother", "ekf"):
        per_sample = np.concatenate(latency[method]) * 1e3
        per_block = np.concatenate(updates[method]) * 1e3
        print(f"  {method:<9} per sample median {np.median(per_sample):.3f} ms, p99 {np.percentile(per_sample, 99):.3f} ms, "
              f"max {per_sample.max():.1f} ms; block update median {np.median(per_block):.3f} ms, "
              f"p99 {np.percentile(per_block, 99):.3f} ms" + ("  (target: p99 per sample <= 2 ms)" if method == "smoother" else ""))


def time_long_batch(rig):
    recording = simulate(SimulationSpec(n_epms=2, seconds=600, seed=1))
    for static in (True, False):
        start = time.perf_counter()
        batch_refine(recording, rig, static=static)
        elapsed = time.perf_counter() - start
        print(f"batch on a 10-minute recording ({recording.n_samples} samples, "
              f"{'static: one pose' if static else 'random-walk pose chain'}, with covariances): {elapsed:.2f} s (target <= 5 s)")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--latency-poses", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out"))
    args = parser.parse_args()
    rig = load_rig()
    args.out.mkdir(parents=True, exist_ok=True)
    all_results = {}
    for errors, label in (("none", "noise-only"), ("realistic", "realistic error budget")):
        tasks = [delayed(run_pose)(errors, seed, args.seconds) for seed in range(args.poses)]
        all_results[label] = list(tqdm(Parallel(n_jobs=args.jobs, return_as="generator")(tasks), total=len(tasks),
                                       desc=label, unit="pose"))
        summarize(all_results[label], rig, label)
    figure = args.out / "estimators_error_vs_time.png"
    plot(all_results, args.seconds, figure)
    print(f"\nfigure: {figure}")
    measure_latency(rig, poses=args.latency_poses, seconds=60.0)
    time_long_batch(rig)


if __name__ == "__main__":
    main()
