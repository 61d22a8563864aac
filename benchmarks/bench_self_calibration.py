"""The self-calibrating smoother against the plain one on rigs that drift during a recording.

Exact-cylinder truth, the realistic error budget, m = 2, a random static pose per seed,
n = 20, 50 Hz. Each seed's recording is simulated three times with the same rig and noise:
undrifted; a step at t_step (every moment −2 %, the Hall offset +30 µT along (1, −1, 1)/√3);
a ramp (every moment −2 % over the recording, linear) with the same Hall step. Both
smoothers localize every recording. Prints, per scenario and method, the median position
error before the drift, during the 30 s after the step and after those 30 s, the latter's
ratio to the same method's undrifted run (target for the self-calibrating smoother: ≤ 1.2),
the fixes and the fraction of ok estimates; the self-calibration's final Hall offset and
moment-scale errors against the truth (with its σ); and the smoother's cost per sample with
and without the switch (median and p99 over every sample, and per block update), measured
alone, after the accuracy runs. Observability first: from the information of every field
and gravity reading at the truth (noise only, static sensor), the σ of each calibration
parameter and of the position with the other unknowns known or not, over the smoother's 2 s
window and over 30 s.

Run: python benchmarks/bench_self_calibration.py [--seeds 4 --seconds 90 --step-time 30 --jobs 2]
"""

import argparse
import time

import numpy as np
from joblib import Parallel, delayed
from scipy.spatial.transform import Rotation

from factors.models import calibrated_field_in_sensor, gravity_direction
from magfg.core.rig import load_rig
from magfg.estimators.noise import graph_noise
from magfg.estimators.smoother import FixedLagLocalizer, SmootherSettings
from magfg.sim.sensor_model import RigDrift
from magfg.sim.simulator import SimulationSpec, simulate

HALL_STEP = 30e-6 * np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)  # T, sensor frame
MOMENT_DRIFT = -0.02
RECOVERY = 30.0  # s after the step
METHODS = {"plain": False, "self-cal": True}


def scenarios(step_time):
    return {"undrifted": None,
            "step": RigDrift(moment_step=MOMENT_DRIFT, hall_step=tuple(HALL_STEP), step_time=step_time),
            "ramp": RigDrift(moment_ramp=MOMENT_DRIFT, hall_step=tuple(HALL_STEP), step_time=step_time)}


def run(rig, spec, self_calibrate):
    """Estimates' times (s), position errors (m), ok flags, fixes and the final calibration state."""
    recording = simulate(spec, rig)
    localizer = FixedLagLocalizer(rig, recording.epm_moment, settings=SmootherSettings(self_calibrate=self_calibrate))
    t, error, ok = [], [], []
    for i, sample in enumerate(recording.samples()):
        estimate = localizer.push(sample)
        if estimate is not None:
            t.append(estimate.t)
            error.append(np.linalg.norm(estimate.position - recording.truth_position[i]))
            ok.append(estimate.ok)
    truth = None
    if spec.drift is not None or self_calibrate:
        factor, offset_change = (spec.drift.series(recording.t) if spec.drift is not None
                                 else (np.ones(recording.n_samples), np.zeros((recording.n_samples, 3))))
        truth = (recording.truth_rig.hall_offset + offset_change[-1], recording.truth_rig.moment_scale * factor[-1])
    return dict(t=np.array(t), error=np.array(error), ok=np.array(ok), fixes=localizer.fixes,
                state=localizer.calibration_state(), truth=truth)


def window_median(result, start, stop):
    inside = (result["t"] >= start) & (result["t"] < stop)
    return float(np.median(result["error"][inside])) if inside.any() else float("nan")


def information(rig, recording, seconds):
    """Fisher information (9 + m square) of [pose ξ (6), Hall offset (3), moment scales (m)] from the first
    ``seconds`` of a static, noise-only recording, at the truth."""
    noise = graph_noise(rig)
    use = (recording.t < recording.t[0] + seconds) & ~recording.mag_saturated
    R = Rotation.from_quat(recording.truth_orientation[0], scalar_first=True).as_matrix()
    p = recording.truth_position[0]
    m = recording.n_epms
    _, J_pose, J_offset, J_scale = calibrated_field_in_sensor(R, p, recording.epm_position[use], recording.epm_axis[use],
                                                              recording.epm_moment, np.ones(m), np.zeros(3), rig.field_model)
    k = int(use.sum())
    J = np.concatenate([J_pose, np.broadcast_to(J_offset, (k, 3, 3)), J_scale], axis=-1).reshape(3 * k, 9 + m)
    info = J.T @ J / noise.field**2
    _, J_up = gravity_direction(R, rig.up_world)
    info[:6, :6] += k * (J_up.T @ J_up) / noise.gravity**2
    return info


def observability(rig, seeds, windows=(2.0, 30.0)):
    """Print the σs the data alone (no prior) give the calibration parameters and the position."""
    print(f"observability, static sensor, noise only, data alone (no prior), median over {seeds} random poses "
          "of the worst axis or EPM: σ with the pose known | with the pose (and, for the position, the calibration) unknown")
    for seconds in windows:
        rows = []
        for seed in range(seeds):
            info = information(rig, simulate(SimulationSpec(n_epms=2, seconds=seconds, seed=100 + seed), rig), seconds)
            calibration_known_pose = np.sqrt(np.diag(np.linalg.inv(info[6:, 6:])))
            pose_only = np.sqrt(np.diag(np.linalg.inv(info[:6, :6])))
            joint = np.sqrt(np.diag(np.linalg.inv(info)))
            rows.append([calibration_known_pose[:3].max(), joint[6:9].max(), calibration_known_pose[3:].max(),
                         joint[9:].max(), pose_only[3:].max(), joint[3:6].max()])
        r = np.median(rows, axis=0)
        print(f"  {seconds:4g} s: Hall offset {1e6 * r[0]:.2f} | {1e6 * r[1]:.2f} µT; moment scale {100 * r[2]:.3f} | "
              f"{100 * r[3]:.3f} %; position {1e3 * r[4]:.4f} (plain model) | {1e3 * r[5]:.4f} mm (calibration unknown)")


def latency(rig, specs):
    """{method: (per-sample times (s), block-update times (s))} over the recordings of ``specs``,
    one process, the methods taking turns on each recording."""
    times = {method: ([], []) for method in METHODS}
    for spec in specs:
        recording = simulate(spec, rig)
        samples = list(recording.samples())
        for method, self_calibrate in METHODS.items():
            localizer = FixedLagLocalizer(rig, recording.epm_moment,
                                          settings=SmootherSettings(self_calibrate=self_calibrate))
            per_sample = []
            for sample in samples:
                start = time.perf_counter()
                localizer.push(sample)
                per_sample.append(time.perf_counter() - start)
            times[method][0].extend(per_sample)
            times[method][1].extend(per_sample[rig.block - 1::rig.block])
    return {method: (np.array(a), np.array(b)) for method, (a, b) in times.items()}


def accuracy(rig, args, kinds, specs):
    """Run both smoothers on every scenario and seed; print the error windows and the final calibration."""
    jobs = [(kind, method, seed) for kind in kinds for method in METHODS for seed in range(args.seeds)]
    results = Parallel(n_jobs=args.jobs)(delayed(run)(rig, specs[kind, seed], METHODS[method])
                                         for kind, method, seed in jobs)
    results = dict(zip(jobs, results))
    after = (args.step_time + RECOVERY, args.seconds + 1.0)
    print(f"{args.seeds} seeds, {args.seconds:g} s, realistic errors, cylinder truth, m = 2; drift at "
          f"{args.step_time:g} s: moments {100 * MOMENT_DRIFT:+g} % (step, or ramp over the recording), "
          f"Hall offset step {1e6 * np.linalg.norm(HALL_STEP):g} µT")
    print("median position error, mm: before the drift | the 30 s after it | after those 30 s "
          "(ratio to the undrifted run, per seed: median, worst) | fixes | ok")
    for kind in kinds:
        for method in METHODS:
            rows = [results[kind, method, seed] for seed in range(args.seeds)]
            before = [window_median(r, 5.0, args.step_time) for r in rows]
            during = [window_median(r, args.step_time, after[0]) for r in rows]
            late = [window_median(r, *after) for r in rows]
            base = [window_median(results["undrifted", method, seed], *after) for seed in range(args.seeds)]
            ratio = np.array(late) / np.array(base)
            ok = np.mean(np.concatenate([r["ok"] for r in rows]))
            print(f"  {kind:9s} {method:8s} {1e3 * np.median(before):6.3f} | {1e3 * np.median(during):6.3f} | "
                  f"{1e3 * np.median(late):6.3f} (× {np.median(ratio):.2f}, worst × {ratio.max():.2f}) | "
                  f"{sum(r['fixes'] for r in rows)} | {100 * ok:.1f} %")
    print("self-calibration at the end of each recording, error against the truth (z = error / σ):")
    for kind in kinds:
        offsets, scales = [], []
        for seed in range(args.seeds):
            r = results[kind, "self-cal", seed]
            if r["state"] is None:
                continue
            offsets.append(((r["state"].hall_offset - r["truth"][0]), r["state"].hall_offset_sigma))
            scales.append(((r["state"].moment_scale - r["truth"][1]), r["state"].moment_scale_sigma))
        if not offsets:
            print(f"  {kind:9s} no calibration state (every track lost at the end)")
            continue
        offset_error = np.concatenate([e for e, _ in offsets])
        scale_error = np.concatenate([e for e, _ in scales])
        offset_z = offset_error / np.concatenate([s for _, s in offsets])
        scale_z = scale_error / np.concatenate([s for _, s in scales])
        print(f"  {kind:9s} Hall offset per axis: RMS {1e6 * np.sqrt(np.mean(offset_error**2)):.1f} µT "
              f"(σ median {1e6 * np.median(np.concatenate([s for _, s in offsets])):.1f} µT, |z| median "
              f"{np.median(np.abs(offset_z)):.1f}); moment scale: RMS {100 * np.sqrt(np.mean(scale_error**2)):.2f} % "
              f"(σ median {100 * np.median(np.concatenate([s for _, s in scales])):.2f} %, |z| median "
              f"{np.median(np.abs(scale_z)):.1f})")


def print_latency(rig, args, specs):
    latency_specs = [specs["step", seed % args.seeds] for seed in range(args.latency_recordings)]
    print(f"cost per sample ({args.latency_recordings} step recordings of {args.seconds:g} s, one process, "
          "the first fix included; target: p99 per sample <= 2 ms):")
    for method, (per_sample, per_block) in latency(rig, latency_specs).items():
        print(f"  {method:8s} per sample median {1e3 * np.median(per_sample):.3f} ms, "
              f"p99 {1e3 * np.percentile(per_sample, 99):.2f} ms; block update median "
              f"{1e3 * np.median(per_block):.2f} ms, p99 {1e3 * np.percentile(per_block, 99):.2f} ms")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=90.0)
    parser.add_argument("--step-time", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--latency-recordings", type=int, default=4)
    parser.add_argument("--latency-only", action="store_true", help="skip observability and accuracy")
    args = parser.parse_args()
    rig = load_rig()
    if args.step_time + RECOVERY >= args.seconds:
        parser.error("--seconds must leave time after --step-time + 30 s")
    kinds = scenarios(args.step_time)
    specs = {(kind, seed): SimulationSpec(n_epms=2, seconds=args.seconds, seed=seed, errors="realistic",
                                          field_model="cylinder", drift=kinds[kind]) for kind in kinds
             for seed in range(args.seeds)}
    if not args.latency_only:
        observability(rig, args.seeds)
        accuracy(rig, args, kinds, specs)
    print_latency(rig, args, specs)


if __name__ == "__main__":
    main()
