"""The batch solve on realistic 10-minute recordings: wall time, LM iterations, errors against truth.

m = 2 EPMs, n = 20, 50 Hz, 600 s (30,000 samples), the realistic error budget, the sensor
static or drifting (0.1 mm/s, 2°/s), a few seeds; each solved as one static pose and as the
pose chain. Prints per run: wall and process CPU time (fix, solve and covariances included; on a
shared machine the CPU time is the steadier figure), LM iterations
of the final solve, the chain's motion densities, the maximum per-axis position error and
the maximum orientation error over every estimate after the first fix, the time outside
the paper's tolerance (5 mm on every axis and tr(I − R̂ᵀR) < 0.1), and the quality counts;
then the median and worst over seeds. Targets: ≤ 5 s and never outside tolerance (a
drifting sensor solved as one static pose is the wrong model: none of its estimates may be ok).

Run: python benchmarks/bench_batch.py [--seeds 1 2 3 --seconds 600 --errors realistic]
"""

import argparse
import time

import numpy as np

from magfg.core.estimate import quality_summary
from magfg.core.evaluation import truth_at
from magfg.core.metrics import CONVERGED_AXIS_ERROR, angle_error_deg, within_tolerance
from magfg.core.rig import load_rig
from magfg.estimators.batch import batch_refine
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def run(rig, recording, static):
    start, cpu = time.perf_counter(), time.process_time()
    result = batch_refine(recording, rig, static=static)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    t = np.array([e.t for e in result.estimates])
    R_true, p_true = truth_at(recording, t)
    R = np.array([e.rotation for e in result.estimates])
    p = np.array([e.position for e in result.estimates])
    inside = within_tolerance(p_true, p, R_true, R)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return {
        "wall": elapsed, "cpu": cpu, "iterations": result.iterations, "sigmas": result.motion_sigmas,
        "axis_mm": 1e3 * np.abs(p - p_true).max(), "angle_deg": angle_error_deg(R_true, R).max(),
        "outside_s": dt * np.count_nonzero(~inside), "last_outside": t[~inside][-1] if (~inside).any() else None,
        "quality": quality_summary(result.estimates), "fix_s": t[result.init_blocks - 1],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--seconds", type=float, default=600.0)
    parser.add_argument("--errors", default="realistic")
    args = parser.parse_args()
    rig = load_rig()
    print(f"batch on {args.seconds:g} s recordings (m = 2, n = {rig.block}, {rig.rate:g} Hz, errors {args.errors}); "
          f"tolerance {1e3 * CONVERGED_AXIS_ERROR:g} mm per axis")
    summary = {}
    for motion in ("static", "drift"):
        for seed in args.seeds:
            recording = simulate(SimulationSpec(n_epms=2, seconds=args.seconds, seed=seed, errors=args.errors,
                                                motion=MotionSpec(motion)))
            for static in (True, False):
                label = f"{motion:<6} seed {seed} {'static' if static else 'chain':<6}"
                r = run(rig, recording, static)
                summary.setdefault((motion, static), []).append(r)
                density = ("" if r["sigmas"] is None else
                           f", density {r['sigmas'][0]:.2g} rad/√s {1e3 * r['sigmas'][1]:.2g} mm/√s")
                print(f"{label}: {r['wall']:5.2f} s (CPU {r['cpu']:5.2f} s), {r['iterations']:2d} LM iterations{density}; fix at {r['fix_s']:.1f} s; "
                      f"max axis error {r['axis_mm']:7.2f} mm, max orientation error {r['angle_deg']:6.2f}°, "
                      f"outside tolerance {r['outside_s']:6.1f} s"
                      + (f" (last at {r['last_outside']:.1f} s)" if r["last_outside"] is not None else "")
                      + f"; {r['quality']}")
    print("\nover seeds: wall median / max (CPU median), max axis error median / max, time outside tolerance max")
    for (motion, static), runs in summary.items():
        wall = np.array([r["wall"] for r in runs])
        cpu = np.median([r["cpu"] for r in runs])
        axis = np.array([r["axis_mm"] for r in runs])
        outside = max(r["outside_s"] for r in runs)
        wrong_model = static and motion != "static"  # a moving sensor solved as one pose
        target = ("wrong model: no estimate may be ok, " + f"{sum(r['quality'].startswith('quality: 0 ok') for r in runs)}"
                  f"/{len(runs)} runs have none" if wrong_model else "targets: <= 5 s, 0 s outside")
        print(f"  {motion:<6} {'static' if static else 'chain':<6}: {np.median(wall):.2f} / {wall.max():.2f} s (CPU {cpu:.2f} s), "
              f"{np.median(axis):.2f} / {axis.max():.2f} mm, {outside:.1f} s  ({target})")


if __name__ == "__main__":
    main()
