"""Core speed figures: field-model throughput and the paper EKF's block update time.

Prints evaluations per second of the summed-dipole field model with its Jacobian (one
core, m = 2) and the median / p99 time of one EKF update on a block of n = 20 samples
(target: median ≤ 0.3 ms). Run: python benchmarks/bench_core.py
"""

import time

import numpy as np
from scipy.spatial.transform import Rotation

from factors import field_in_sensor, field_norm
from magfg.ekf import PaperEKF
from magfg.rig import load_rig
from magfg.simulate import SimulationSpec, simulate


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
    recording = simulate(SimulationSpec(n_epms=2, seconds=blocks * rig.block / rig.rate, seed=4))
    ekf = PaperEKF(rig, recording.epm_moment)
    times = []
    for sample in recording.samples():
        start = time.perf_counter()
        estimate = ekf.push(sample)
        elapsed = time.perf_counter() - start
        if estimate is not None:
            times.append(elapsed)
    return np.array(times)


def main():
    rig = load_rig()
    print("field model (field + Jacobian and norm + Jacobian, m = 2, one core):")
    for batch in (1, 20, 10_000):
        print(f"  batch {batch:>6}: {field_throughput(batch):12.0f} evaluations/s")
    times = ekf_block_times(rig) * 1e3
    print(f"paper EKF, one update on a block of n = {rig.block} samples, m = 2 ({len(times)} blocks):")
    print(f"  median {np.median(times):.3f} ms, p99 {np.percentile(times, 99):.3f} ms  (target: median <= 0.3 ms)")


if __name__ == "__main__":
    main()
