"""Core speed figures: field-model throughput and the paper EKF's block update time.

Prints evaluations per second of the summed-dipole field model with its Jacobian (one
core, m = 2); the median / p99 time of one online EKF update on a block of n = 20 samples,
i.e. of the push that completes the block (target: median ≤ 0.3 ms), with the mean time of
all of a block's pushes next to it (each push also files its sample into the block arrays);
and the median time of one ``BatchedEKF.update`` for P = 10,000 poses (n = 20, m = 2), the
size of the pose studies. Run: python benchmarks/bench_core.py
"""

import time

import numpy as np
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, field_norm
from magfg.estimators.ekf import BatchedEKF, PaperEKF
from magfg.core.rig import load_rig
from magfg.sim.simulator import SimulationSpec, simulate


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
    recording = simulate(SimulationSpec(n_epms=2, seconds=blocks * rig.block / rig.rate, seed=4))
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
    """Seconds of one BatchedEKF.update for n_poses filters on one block (n = rig.block, m = 2)."""
    n = rig.block
    recording = simulate(SimulationSpec(n_epms=2, seconds=n / rig.rate, seed=3))
    rng = np.random.default_rng(0)
    accel = recording.accel[None] + rig.imu.accel_noise * rng.normal(size=(n_poses, n, 3))
    mag = recording.mag[None] + rig.magnetometer.noise * rng.normal(size=(n_poses, n, 3))
    ekf = BatchedEKF(rig, n_poses, recording.epm_moment, position=rng.uniform(-0.02, 0.02, size=(n_poses, 3)))
    state = ekf.rotation, ekf.position, ekf.covariance
    times = []
    for _ in range(repeats):
        ekf.rotation, ekf.position, ekf.covariance = state
        ekf.diverged[:] = False
        start = time.perf_counter()
        ekf.update(accel, mag, recording.epm_position, recording.epm_axis)
        times.append(time.perf_counter() - start)
    return np.array(times)


def main():
    rig = load_rig()
    print("field model (field + Jacobian and norm + Jacobian, m = 2, one core):")
    for batch in (1, 20, 10_000):
        print(f"  batch {batch:>6}: {field_throughput(batch):12.0f} evaluations/s")
    times, per_block = ekf_block_times(rig)
    times *= 1e3
    print(f"paper EKF, one update on a block of n = {rig.block} samples, m = 2 ({len(times)} blocks):")
    print(f"  median {np.median(times):.3f} ms, p99 {np.percentile(times, 99):.3f} ms  (target: median <= 0.3 ms)")
    print(f"  all {rig.block} pushes of a block: {per_block * 1e3:.3f} ms on average")
    batched = batched_update_times(rig) * 1e3
    print(f"BatchedEKF.update, P = 10000 poses, n = {rig.block}, m = 2 ({len(batched)} runs):")
    print(f"  median {np.median(batched):.1f} ms, min {batched.min():.1f} ms")


if __name__ == "__main__":
    main()
