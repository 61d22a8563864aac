"""Model-error-aware field noise and gates (issue 9, item 4): before (ε = 0, old gates) vs after.

Recordings: m = 2, random static poses (each its own rig: errors drawn from the realistic
budget), exact-cylinder truth, the cylinder model in the estimators. "before": the rig with
ε = 0 (no model or rig error in the field noise, no Hall offset in σ_sensor) and the gates of
that noise (χ²/dof ≤ 1000 for the batch and the initializer, 150 per smoother block, lost
track above 1000); "after": the shipped rig and gates. Prints for batch --static and the
smoother: median / p95 position and orientation error of the ok estimates, the fraction of
estimates that are ok, the fraction of ok estimates whose position is beyond 3σ of their own
covariance (Mahalanobis d² > χ²₃(99.73 %) = 14.16), their mean d²/3 (NEES, 1 if honest), and
the data needed for the first ok estimate (median / p95 / max s). ``--motion drift`` runs a
slowly moving sensor instead; ``--robust huber|cauchy`` adds the smoother with that loss on its
magnetic rows; ``--chi2`` also prints the χ²/dof distribution of ok-or-not blocks
(what the gates were set from).

Run: python benchmarks/bench_noise.py [--recordings 20 --seconds 30 --jobs 2 --motion static]
"""

import argparse
from dataclasses import replace

import numpy as np
from joblib import Parallel, delayed
from scipy.spatial.transform import Rotation
from scipy.stats import chi2 as chi2_distribution

from magfg.core.rig import load_rig
from magfg.estimators.batch import batch_refine
from magfg.estimators.initializer import GlobalInitializer, InitializerSettings
from magfg.estimators.quality import QualityGate, reduced_chi2
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate

BEYOND_3_SIGMA = chi2_distribution.ppf(0.9973, 3)  # d² of a 3-D position 3σ off (1-D equivalent)


def before(rig):
    """The rig, gates and settings of ε = 0: (rig, batch gate, SmootherSettings, InitializerSettings)."""
    rig = rig.assuming_errors("none")
    rig = replace(rig, calibration_field_relative_error=None, factor_graph=replace(
        rig.factor_graph, model_relative_error={k: 0.0 for k in rig.factor_graph.model_relative_error}))
    return (rig, QualityGate(max_reduced_chi2=1000.0),
            SmootherSettings(lost_reduced_chi2=1000.0, gate=QualityGate(max_reduced_chi2=150.0)),
            InitializerSettings(max_reduced_chi2=1000.0, fix_chi2_quantile=None))


def after(rig):
    return rig, QualityGate(), SmootherSettings(), InitializerSettings()


def robust(loss):
    """``after`` with the smoother's magnetic rows under a robust ``loss`` (the batch unchanged)."""
    def config(rig):
        return rig, QualityGate(), SmootherSettings(robust=loss), InitializerSettings()
    return config


CONFIGS = {"before": before, "after": after}


def _truth(recording, t):
    index = np.searchsorted(recording.t, t)
    return (Rotation.from_quat(recording.truth_orientation[index], scalar_first=True).as_matrix(),
            recording.truth_position[index])


def _row(recording, estimate, chi2=np.nan):
    """(ok, position error m, angle error °, d², t, χ²/dof) of one estimate."""
    R, p = _truth(recording, estimate.t)
    offset_sensor = estimate.rotation.T @ (estimate.position - p)  # Pose3 tangent: v in the sensor frame
    d2 = float(offset_sensor @ np.linalg.solve(estimate.covariance[3:, 3:], offset_sensor))
    angle = np.degrees(Rotation.from_matrix(estimate.rotation.T @ R).magnitude())
    return estimate.ok, float(np.linalg.norm(estimate.position - p)), float(angle), d2, estimate.t, chi2


def run(config, method, seed, seconds, motion):
    rig, gate, smoother_settings, init_settings = CONFIGS[config](load_rig())
    recording = simulate(SimulationSpec(seconds=seconds, seed=seed, errors="realistic", motion=MotionSpec(motion)), rig)
    initializer = GlobalInitializer(rig, recording.epm_moment, init_settings)
    if method == "batch":
        try:
            result = batch_refine(recording, rig, static=motion == "static", initializer=initializer, gate=gate)
        except ValueError:
            return [], None
        estimates = result.estimates[:1] if motion == "static" else result.estimates
        fix = result.init_blocks * rig.block / rig.rate
        return [_row(recording, e) for e in estimates], fix
    smoother = FixedLagLocalizer(rig, recording.epm_moment, settings=smoother_settings, initializer=initializer)
    rows, fix = [], None
    for sample in recording.samples():
        estimate = smoother.push(sample)
        if estimate is None:
            continue
        rows.append(_row(recording, estimate, reduced_chi2(smoother._newest_chi2, smoother._newest_rows)))
        if fix is None and estimate.ok:
            fix = estimate.t + 1.0 / rig.rate
    return rows, fix


def summarize(config, method, results, show_chi2):
    rows = [r for rows, _ in results for r in rows]
    ok = np.array([r[1:4] for r in rows if r[0]]).reshape(-1, 3)
    fixes = np.array([np.inf if f is None else f for _, f in results])
    line = f"{config:7s} {method:9s} estimates {len(rows):5d}  ok {len(ok) / max(len(rows), 1):6.1%}"
    if len(ok):
        position, angle, d2 = ok[:, 0] * 1e3, ok[:, 1], ok[:, 2]
        line += (f"  position median / p95 {np.median(position):5.2f} / {np.percentile(position, 95):5.2f} mm"
                 f"  angle {np.median(angle):5.2f} / {np.percentile(angle, 95):5.2f}°"
                 f"  > 3σ {np.mean(d2 > BEYOND_3_SIGMA):6.1%}  NEES {np.mean(d2) / 3:7.3g}")
    line += (f"  fix median / p95 / max {np.median(fixes):.2f} / {np.percentile(fixes, 95):.2f} / {fixes.max():.2f} s"
             f"  never {np.mean(~np.isfinite(fixes)):.0%}")
    print(line)
    if show_chi2:
        reduced = np.array([r[5] for r in rows])
        reduced = reduced[np.isfinite(reduced)]
        if len(reduced):
            accurate = np.array([r[1] < 5e-3 for r in rows if np.isfinite(r[5])])
            print(f"        block χ²/dof p50 / p99 / p99.9 / max: "
                  + " / ".join(f"{np.percentile(reduced, q):.3g}" for q in (50, 99, 99.9, 100))
                  + f"; of blocks > 5 mm off: min {reduced[~accurate].min() if (~accurate).any() else np.nan:.3g}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--motion", choices=["static", "drift"], default="static")
    parser.add_argument("--chi2", action="store_true", help="print the smoother's block χ²/dof distribution")
    parser.add_argument("--robust", choices=["huber", "cauchy"], action="append", default=[],
                        help="also run the smoother with this robust loss on its magnetic rows")
    args = parser.parse_args()
    for loss in args.robust:
        CONFIGS[f"+{loss}"] = robust(loss)
    cases = [(c, m, s) for c in CONFIGS for m in ("batch", "smoother") for s in range(args.recordings)
             if m == "smoother" or not c.startswith("+")]
    results = Parallel(n_jobs=args.jobs)(delayed(run)(c, m, s, args.seconds, args.motion) for c, m, s in cases)
    print(f"{args.recordings} recordings of {args.seconds:g} s, m = 2, {args.motion} sensor, realistic errors, "
          f"exact-cylinder truth and model")
    for config in CONFIGS:
        for method in ("batch", "smoother") if not config.startswith("+") else ("smoother",):
            summarize(config, method, [r for (c, m, _), r in zip(cases, results) if (c, m) == (config, method)],
                      args.chi2 and method == "smoother")


if __name__ == "__main__":
    main()
