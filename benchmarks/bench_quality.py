"""How well the quality gate separates right from wrong estimates (issue 8's target).

Simulated recordings (random static poses anywhere in the workspace, m = 2, n = 20), noise
only and with the realistic error budget, through the smoother and the paper's EKF. For
every estimate: its quality, χ²/dof, worst σ, and its error against the truth. Prints, per
method and budget: the share of estimates marked ok, the share of accurate estimates
(< 5 mm, < 3°) marked ok, and the count of confident wrong answers — ok, more than 20 mm
and 5 σ off the truth (σ from the estimate's own covariance) — which must be 0.

Run: python benchmarks/bench_quality.py [--recordings 20 --seconds 60 --jobs 2]
"""

import argparse
from collections import Counter

import numpy as np
from joblib import Parallel, delayed
from scipy.spatial.transform import Rotation

from magfg.core.rig import load_rig
from magfg.estimators.ekf import PaperEKF
from magfg.estimators.smoother import FixedLagLocalizer
from magfg.sim.simulator import SimulationSpec, simulate

WRONG_DISTANCE = 0.02  # m
WRONG_SIGMAS = 5.0
ACCURATE_POSITION = 5e-3  # m
ACCURATE_ANGLE = 3.0  # degrees


def _errors(recording, estimate, index):
    """(position error m, angle error °, position error in σ of the estimate's own covariance)."""
    truth_R = Rotation.from_quat(recording.truth_orientation[index], scalar_first=True).as_matrix()
    offset = recording.truth_position[index] - estimate.position
    angle = np.degrees(Rotation.from_matrix(estimate.rotation.T @ truth_R).magnitude())
    sigma = np.sqrt(max(np.linalg.eigvalsh(estimate.covariance[3:, 3:]).max(), 0.0))
    return float(np.linalg.norm(offset)), float(angle), float(np.linalg.norm(offset) / max(sigma, 1e-300))


def run_recording(method, errors, seed, seconds):
    rig = load_rig()
    recording = simulate(SimulationSpec(seconds=seconds, seed=seed, errors=errors))
    estimator = (PaperEKF if method == "ekf" else FixedLagLocalizer)(rig, recording.epm_moment)
    rows = []
    for i, sample in enumerate(recording.samples()):
        estimate = estimator.push(sample)
        if estimate is not None:
            rows.append((estimate.quality, *_errors(recording, estimate, i)))
    return rows


def summarize(method, errors, rows):
    qualities = Counter(r[0] for r in rows)
    ok = [r for r in rows if r[0] == "ok"]
    accurate = [r for r in rows if r[1] < ACCURATE_POSITION and r[2] < ACCURATE_ANGLE]
    wrong = [r for r in ok if r[1] > WRONG_DISTANCE and r[3] > WRONG_SIGMAS]
    ok_errors = np.array([r[1] for r in ok]) * 1e3
    print(f"{method:8s} {errors:9s} {len(rows):6d} estimates  {dict(qualities)}")
    print(f"    accurate marked ok: {sum(r[0] == 'ok' for r in accurate)}/{len(accurate)}; "
          f"inaccurate marked ok: {sum(1 for r in ok if r[1] >= ACCURATE_POSITION or r[2] >= ACCURATE_ANGLE)}; "
          f"confident wrong (ok, > 20 mm and > 5 σ): {len(wrong)}")
    if len(ok_errors):
        print(f"    ok position error median / p99 / max: {np.median(ok_errors):.3g} / "
              f"{np.percentile(ok_errors, 99):.3g} / {ok_errors.max():.3g} mm")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    cases = [(m, e, s) for m in ("smoother", "ekf") for e in ("none", "realistic") for s in range(args.recordings)]
    results = Parallel(n_jobs=args.jobs)(delayed(run_recording)(m, e, s, args.seconds) for m, e, s in cases)
    grouped = {}
    for (m, e, _), rows in zip(cases, results):
        grouped.setdefault((m, e), []).extend(rows)
    for (m, e), rows in grouped.items():
        summarize(m, e, rows)


if __name__ == "__main__":
    main()
