"""Rig fidelity: accuracy on exact-cylinder truth with the realistic error budget (issue 9).

Every pose is its own physical rig (``--rig-seed`` = pose index): exact cylindrical EPMs, the
realistic error budget's hidden registration, moment and sensor errors, m = 2, a random static
pose anywhere in the workspace. Each recording is localized by batch --static, the fixed-lag
smoother and the paper's EKF, under each variant of what the estimators know:

- dipole, nominal: the paper's point-dipole model, the nominal rig;
- cylinder, nominal: the exact cylinder model, the nominal rig;
- cylinder, calibrated: the rig calibrated (``magfg calibrate --rig-session``) from an 8-pose,
  30 s tracked session of the same rig;
- cylinder, oracle: the true rig errors handed to the estimators.

Prints per variant and method: median / p95 final position and orientation error (last ok
estimate), the paper's convergence fraction, the fraction with an ok fix within 1 s of data
and the median time of the first ok estimate. Saves a figure of the error distributions.

Run: python benchmarks/bench_rig_fidelity.py [--poses 50 --seconds 90 --jobs 2 --out benchmarks/out]
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from joblib import Parallel, delayed  # noqa: E402
from tqdm import tqdm  # noqa: E402

from magfg.calibration.rig_session import calibrate_rig  # noqa: E402
from magfg.core.evaluation import evaluate  # noqa: E402
from magfg.core.rig import load_rig  # noqa: E402
from magfg.estimators.batch import batch_refine  # noqa: E402
from magfg.estimators.online import make_online_estimator, run_online  # noqa: E402
from magfg.sim.sensor_motion import MotionSpec  # noqa: E402
from magfg.sim.simulator import SimulationSpec, simulate  # noqa: E402

METHODS = ("batch", "smoother", "ekf")
FIX_WITHIN = 1.0  # s of data: the "fix within 1 s"
SESSION = dict(seconds=30.0, poses=8)  # the tracked calibration session
SESSION_SEED = 100_000  # its noise and path seeds, apart from the localization runs'


def variant_rigs(rig, rig_seed):
    """{label: the rig the estimators are given} for the physical rig ``rig_seed``."""
    cylinder = rig.with_field_model("cylinder")
    session = simulate(SimulationSpec(n_epms=2, seconds=SESSION["seconds"], seed=SESSION_SEED + rig_seed,
                                      errors="realistic", rig_seed=rig_seed,
                                      motion=MotionSpec("poses", poses=SESSION["poses"])), cylinder)
    calibrated = calibrate_rig([session], cylinder)
    return {
        "dipole, nominal": rig.with_field_model("dipole"),
        "cylinder, nominal": cylinder,
        "cylinder, calibrated": cylinder.with_calibration(calibrated.calibration, calibrated.field_relative_error),
        "cylinder, oracle": cylinder.with_calibration(session.truth_rig),
    }


def localized(recording, rig, method):
    """The method's estimates of ``recording`` on ``rig`` ([] when the batch finds no fix)."""
    if method == "batch":
        try:
            return batch_refine(recording, rig, static=True, covariances=True).estimates
        except ValueError:
            return []
    return run_online(make_online_estimator(method, rig, recording.epm_moment), recording, progress=False)


def outcome(recording, estimates):
    """Final errors of the last ok estimate, the paper's verdict and the first ok time (s of data)."""
    ok = [e for e in estimates if e.ok]
    if not ok:
        return None
    final = evaluate(recording, ok[-1:])
    return {
        "position_mm": 1e3 * float(final.position_error[-1]),
        "angle_deg": float(final.angle_error_deg[-1]),
        "converged": evaluate(recording, estimates).converged,
        "first_ok_s": ok[0].t - recording.t[0] + 1.0 / 50.0,
    }


def run_pose(seed, seconds):
    rig = load_rig()
    recording = simulate(SimulationSpec(n_epms=2, seconds=seconds, seed=seed, errors="realistic", rig_seed=seed))
    return {label: {method: outcome(recording, localized(recording, variant, method)) for method in METHODS}
            for label, variant in variant_rigs(rig, seed).items()}


def summarize(results):
    print(f"\n== {len(results)} random static poses, each its own rig: exact cylinders, realistic errors, m = 2 ==")
    print(f"{'variant':<22} {'method':<9} {'e_p med':>8} {'e_p p95':>8} {'e_R med':>8} {'e_R p95':>8} "
          f"{'converged':>9} {'fix<=1s':>8} {'1st ok med s':>12}")
    table = {}
    for label in results[0]:
        for method in METHODS:
            runs = [r[label][method] for r in results]
            done = [r for r in runs if r is not None]
            p = np.array([r["position_mm"] for r in done]) if done else np.array([np.nan])
            a = np.array([r["angle_deg"] for r in done]) if done else np.array([np.nan])
            first = np.array([r["first_ok_s"] for r in done]) if done else np.array([np.nan])
            converged = sum(r["converged"] for r in done) / len(runs)
            quick = np.count_nonzero(first <= FIX_WITHIN + 1e-9) / len(runs)
            table[(label, method)] = p
            print(f"{label:<22} {method:<9} {np.median(p):>6.2f}mm {np.percentile(p, 95):>6.2f}mm "
                  f"{np.median(a):>7.2f}° {np.percentile(a, 95):>7.2f}° {converged:>9.0%} {quick:>8.0%} "
                  f"{np.median(first):>12.2f}")
    print("targets (nominal rig, cylinder model): batch --static median <= 1.2 mm; smoother median <= 1.5 mm "
          "and <= 1°, >= 99 % converged, fix within 1 s for >= 99 %; calibrated: within 1.5× of the oracle, "
          "batch --static median <= 0.5 mm")
    return table


def plot(table, path):
    labels = list(dict.fromkeys(label for label, _ in table))
    fig, axes = plt.subplots(1, len(METHODS), figsize=(5 * len(METHODS), 4.5), sharey=True)
    for ax, method in zip(axes, METHODS):
        data = [table[(label, method)] for label in labels]
        ax.boxplot(data, whis=(5, 95), showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(method)
        ax.axhline(5.0, color="gray", ls="--", lw=0.8)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("final position error of the last ok estimate (mm), whiskers 5–95 %")
    fig.suptitle("Exact-cylinder truth with the realistic error budget, m = 2: what the estimators know")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=90.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    tasks = [delayed(run_pose)(seed, args.seconds) for seed in range(args.poses)]
    results = list(tqdm(Parallel(n_jobs=args.jobs, return_as="generator")(tasks), total=len(tasks), unit="pose"))
    table = summarize(results)
    figure = args.out / "rig_fidelity.png"
    plot(table, figure)
    print(f"figure: {figure}")


if __name__ == "__main__":
    main()
