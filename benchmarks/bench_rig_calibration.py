"""Rig calibration from a session, then localization of the same rig: nominal vs calibrated vs oracle.

For each rig seed: an 8-pose tracked session (30 s, realistic error budget, exact-cylinder truth)
is calibrated (``calibrate_rig``; wall and CPU time printed), with every parameter's error in
posterior σ (the χ² of the normalized errors over 29 dof); then ``--poses``-many random static
recordings of the same rig (other seeds, 10 s) are localized by the static batch with the
nominal rig, the calibrated rig and the oracle (the simulation's true rig errors), and the
median position error printed. A self-calibration (no truth) of the same session is timed too.

Run: python benchmarks/bench_rig_calibration.py [--rig-seeds 1 2 3 --poses 10]
"""

import argparse
import time

import numpy as np

from factors.lie import so3_log
from magfg.calibration.rig_session import calibrate_rig, parameter_vector
from magfg.core.rig import load_rig
from magfg.estimators.batch import batch_refine
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def timed(function, *args, **kwargs):
    start, cpu = time.perf_counter(), time.process_time()
    value = function(*args, **kwargs)
    return value, time.perf_counter() - start, time.process_time() - cpu


def static_error(recording, rig):
    result = batch_refine(recording, rig, static=True, covariances=False)
    return float(np.linalg.norm(result.estimates[-1].position - recording.truth_position[-1]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rig-seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--poses", type=int, default=10, help="random static recordings localized per rig")
    args = parser.parse_args()
    rig = load_rig()
    for rig_seed in args.rig_seeds:
        session = simulate(SimulationSpec(seconds=30.0, errors="realistic", rig_seed=rig_seed, seed=1000 + rig_seed,
                                          motion=MotionSpec("poses", poses=8)))
        result, wall, cpu = timed(calibrate_rig, [session], rig)
        _, self_wall, self_cpu = timed(calibrate_rig, [session], rig, poses=8)
        truth = session.truth_rig
        error = parameter_vector(result.calibration, result.axis_rotation_vectors) - parameter_vector(
            truth, so3_log(truth.epm_axis_rotation))
        chi2 = float(error @ np.linalg.solve(result.covariance, error))
        z = error / np.sqrt(np.diag(result.covariance))
        print(f"rig seed {rig_seed}: tracked 8-pose solve {wall:.2f} s wall / {cpu:.2f} s CPU, self-calibration "
              f"{self_wall:.2f} s / {self_cpu:.2f} s; χ² of the errors {chi2:.1f} over {len(error)} dof; "
              f"|error|/σ median {np.median(np.abs(z)):.2f}, max {np.max(np.abs(z)):.2f}; "
              f"residual relative error {100 * result.field_relative_error:.3f} %")
        rigs = {"nominal": rig, "calibrated": rig.with_calibration(result.calibration, result.field_relative_error),
                "oracle": rig.with_calibration(truth)}
        errors = {name: [] for name in rigs}
        for k in range(args.poses):
            recording = simulate(SimulationSpec(seconds=10.0, errors="realistic", rig_seed=rig_seed,
                                                seed=5000 + 100 * rig_seed + k))
            for name, r in rigs.items():
                errors[name].append(static_error(recording, r))
        print("  batch --static median position error over "
              f"{args.poses} poses: " + ", ".join(f"{name} {1e3 * np.median(e):.3f} mm" for name, e in errors.items()))


if __name__ == "__main__":
    main()
