"""Core speed figures: field-model throughput and the paper EKF's block update time.

Prints evaluations per second of the summed-dipole field model with its Jacobian (one
core, m = 2); the median / p99 time of one online EKF update on a block of n = 20 samples,
i.e. of the push that completes the block (target: median ≤ 0.3 ms), with the mean time of
all of a block's pushes next to it (each push also files its sample into the block arrays);
and the median time of one ``BatchedEKF.update`` for P = 10,000 poses (n = 20, m = 2), the
size of the pose studies (target: ≤ 100 ms), with the share of it the field model takes.
The EKF figures are printed for both field models (the rig's cylinder and the point dipole),
with the load average, since the machine may be shared. Run: python benchmarks/bench_core.py
"""

import os

import time

import numpy as np
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, field_norm
from magfg.estimators.ekf import BatchedEKF, PaperEKF
from magfg.core.rig import load_rig
from magfg.sim.simulator import SimulationSpec, simulate

BLOCK_TARGET = 0.3e-3  # s, median single-pose block update
BATCHED_TARGET = 0.1  # s, BatchedEKF.update for 10,000 poses


def field_throughput(batch, repeats=20):
    rng = np.random.default_rng(0)
    R = Rotation.random(batch, random_state=rng).as_matrix()
    p = rng.uniform(-0.1, 0.1, size=(batch, 3))
    epm_position = rng.normal(size=(batch, 2, 3)) * 0.25
    epm_axis = rng.normal(size=(batch, 2, 3))
    epm_axis /= np.linalg.norm(epm_axis, axis=-1, keepdims=True)
    moment = np.array([970.1, 970.1])
    start = time.perf_counter()
    for _ in range(repeats):
        field_in_sensor(R, p, epm_position, epm_axis, moment)
        field_norm(R, p, epm_position, epm_axis, moment)
    elapsed = time.perf_counter() - start
    return batch * repeats / elapsed


def ekf_block_times(rig, blocks=2000):
    """Seconds of each block-completing push (n,) and the mean seconds of all pushes per block."""
    recording = simulate(SimulationSpec(n_epms=2, seconds=blocks * rig.block / rig.rate, seed=4), rig)
    ekf = PaperEKF(rig, recording.epm_moment)
    times, total = [], 0.0
    for sample in recording.samples():
        start = time.perf_counter()
        estimate = ekf.push(sample)
        elapsed = time.perf_counter() - start
        total += elapsed
        if estimate is not None:
            times.append(elapsed)
    return np.array(times), total / len(times)


def batched_update_times(rig, n_poses=10_000, repeats=7):
    """Seconds of one BatchedEKF.update for n_poses filters on one block (n = rig.block, m = 2), and of
    its field model call alone."""
    n = rig.block
    recording = simulate(SimulationSpec(n_epms=2, seconds=n / rig.rate, seed=3), rig)
    rng = np.random.default_rng(0)
    accel = recording.accel[None] + rig.imu.accel_noise * rng.normal(size=(n_poses, n, 3))
    mag = recording.mag[None] + rig.magnetometer.noise * rng.normal(size=(n_poses, n, 3))
    ekf = BatchedEKF(rig, n_poses, recording.epm_moment, position=rng.uniform(-0.02, 0.02, size=(n_poses, 3)))
    state = ekf.rotation, ekf.position, ekf.covariance
    times, field_times = [], []
    for _ in range(repeats):
        ekf.rotation, ekf.position, ekf.covariance = state
        ekf.diverged[:] = False
        start = time.perf_counter()
        ekf.update(accel, mag, recording.epm_position, recording.epm_axis)
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        ekf.field_model(state[1][:, None, :], recording.epm_position, recording.epm_axis, ekf.epm_moment)
        field_times.append(time.perf_counter() - start)
    return np.array(times), np.array(field_times)


def verdict(value, target):
    return "OK" if value <= target else "OVER"


def main():
    print(f"load average (1, 5, 15 min) at start: {', '.join(f'{v:.1f}' for v in os.getloadavg())}")
    print("field model (field + Jacobian and norm + Jacobian, m = 2, one core):")
    for batch in (1, 20, 10_000):
        print(f"  batch {batch:>6}: {field_throughput(batch):12.0f} evaluations/s")
    for model in ("cylinder", "dipole"):
        rig = load_rig().with_field_model(model)
        times, per_block = ekf_block_times(rig)
        print(f"paper EKF, {model} field model, one update on a block of n = {rig.block} samples, m = 2 "
              f"({len(times)} blocks):")
        print(f"  median {np.median(times) * 1e3:.3f} ms, p99 {np.percentile(times, 99) * 1e3:.3f} ms  "
              f"(target: median <= {BLOCK_TARGET * 1e3:.1f} ms): {verdict(np.median(times), BLOCK_TARGET)}")
        print(f"  all {rig.block} pushes of a block: {per_block * 1e3:.3f} ms on average")
        batched, field = batched_update_times(rig)
        print(f"BatchedEKF.update, {model} field model, P = 10000 poses, n = {rig.block}, m = 2 ({len(batched)} runs):")
        print(f"  median {np.median(batched) * 1e3:.1f} ms, min {batched.min() * 1e3:.1f} ms  "
              f"(target <= {BATCHED_TARGET * 1e3:.0f} ms): {verdict(np.median(batched), BATCHED_TARGET)}; "
              f"the field model alone: median {np.median(field) * 1e3:.1f} ms")
    print(f"load average (1, 5, 15 min) at end: {', '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
