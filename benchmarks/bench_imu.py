"""How far the LSM6DS3 alone carries the pose: IMU dead reckoning over 0.4, 1, 2 and 5 s.

Simulated recordings (magfg simulate --motion move, 10 mm/s and 20 °/s by default) give the
readings: the rig's white noise, LSB and range, the gyroscope's turn-on bias (uniform ±0.5 °/s)
and an accelerometer bias of the realistic budget (σ 0.01 m/s² per axis). From the true pose and
velocity at a random sample time, the readings are preintegrated (magfg.estimators.imu, GTSAM's
PreintegratedCombinedMeasurements) and predicted forward, as the smoother would bridge the time
between two magnetic fixes. Two cases: the bias unknown (zero assumed, as at start-up) and the
bias known (what remains once a smoother has estimated it: noise alone). Prints per horizon the
median and 95th percentile of the position error (mm) and the orientation error (°).

Run: python benchmarks/bench_imu.py [--runs 200 --speed 10 --turn 20 --errors realistic]
"""

import argparse

import gtsam
import numpy as np

from factors.lie import so3_log
from magfg.core.rig import load_rig
from magfg.estimators.imu import preintegrate, preintegration_params
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate

HORIZONS = (0.4, 1.0, 2.0, 5.0)  # s


def drift(rig, recording, start, horizon, bias):
    """(position error m, orientation error rad) of the IMU prediction from sample ``start`` over ``horizon`` s."""
    R = gtsam.Rot3.Quaternion(*recording.truth_orientation[start]).matrix()
    t, p = recording.t, recording.truth_position
    end = start + int(round(horizon * rig.rate))
    velocity = (p[start + 1] - p[start - 1]) / (t[start + 1] - t[start - 1])
    pim = preintegrate(preintegration_params(rig), t, recording.gyro, recording.accel, t[start], t[end], bias)
    state = pim.predict(gtsam.NavState(gtsam.Rot3(R), p[start], velocity), bias)
    R_end = gtsam.Rot3.Quaternion(*recording.truth_orientation[end]).matrix()
    return (float(np.linalg.norm(state.position() - p[end])),
            float(np.linalg.norm(so3_log(R_end.T @ state.attitude().matrix()))))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="recordings (one start each)")
    parser.add_argument("--speed", type=float, default=10.0, help="mean speed, mm/s")
    parser.add_argument("--turn", type=float, default=20.0, help="turn rate, deg/s")
    parser.add_argument("--errors", default="realistic", help="error budget (the accelerometer bias)")
    args = parser.parse_args()
    rig = load_rig()
    motion = MotionSpec("move", speed=args.speed * 1e-3, turn=np.radians(args.turn))
    seconds = max(HORIZONS) + 2.0
    errors = {(case, h): [] for case in ("unknown", "known") for h in HORIZONS}
    for seed in range(args.runs):
        recording = simulate(SimulationSpec(seconds=seconds, seed=seed, motion=motion, errors=args.errors), rig)
        start = int(np.random.default_rng(seed).integers(1, int(rig.rate)))
        known = gtsam.imuBias.ConstantBias(recording.truth_rig_accel_bias, recording.attrs["truth_gyro_bias"])
        for case, bias in (("unknown", gtsam.imuBias.ConstantBias()), ("known", known)):
            for h in HORIZONS:
                errors[case, h].append(drift(rig, recording, start, h, bias))
    print(f"IMU-only drift at {args.speed:g} mm/s and {args.turn:g} °/s, {args.runs} runs, "
          f"{rig.imu.part} noise, turn-on gyro bias ±{np.degrees(rig.imu.gyro_turn_on_bias):.2g} °/s, "
          f"accelerometer bias of the {args.errors!r} budget")
    print(f"{'bias':>8} {'horizon s':>9} | {'position mm':>23} | {'orientation °':>23}")
    print(f"{'':>8} {'':>9} | {'median':>11} {'p95':>11} | {'median':>11} {'p95':>11}")
    for (case, h), values in errors.items():
        position, angle = np.array(values).T
        print(f"{case:>8} {h:>9.1f} | {1e3 * np.median(position):>11.3f} {1e3 * np.percentile(position, 95):>11.3f} | "
              f"{np.degrees(np.median(angle)):>11.4f} {np.degrees(np.percentile(angle, 95)):>11.4f}")


if __name__ == "__main__":
    main()
