"""Cost of the exact cylinder field model against the point dipole.

Prints (1) the cylinder kernel's first call in a fresh interpreter, cold (compiling into an
empty numba cache) and warm (loading that cache), import included; (2) the time of one
field + gradient call for n = 20 points, m = 2 EPMs, both models; (3) the time of one
linearization of the stacked block factor (n = 20 EPM configurations, m = 2 EPMs), with and
without the norm rows, for the dipole and the cylinder, and their ratio (target: cylinder
≤ 3× dipole); (4) field + gradient evaluations per second of both models for 1, 20 and
10,000 field points (m = 2, one core); (5) the batched calls of the 10,000-pose study
(observer10k): the rig's cylinder model for 10,000 poses × n = 20 configurations × m = 2 EPMs
(poses against shared EPM states), with the gradient (the EKF's call) and without it (the
simulator's), in ns per (point, EPM) pair, and one ``BatchedEKF.update`` of 10,000 filters
(target ≤ 100 ms), on one thread (as in the study's workers) and on numba's threads (all
cores, for a process alone on the machine); (6) the fixed-lag smoother's per-sample latency with the rig's (cylinder)
field model (target: p99 ≤ 2 ms), from bench_estimators.
Each timing figure is the best of several repeats, interleaved so that all variants see the
same machine load. Run: python benchmarks/bench_cylinder.py [--latency-poses 3]
"""

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import time
import timeit

import gtsam
import numba
import numpy as np
from scipy.spatial.transform import Rotation

from bench_estimators import measure_latency  # a sibling script: benchmarks/ is on sys.path when run
from factors import make_field_model
from factors.gtsam_factors import noise_model, stacked_block_factor, stacked_block_rows
from magfg.core.rig import load_rig
from magfg.estimators.ekf import BatchedEKF
from magfg.studies.batched_sim import make_scenario

REPEATS = 9
# A fresh interpreter's import and first call of the cylinder model; prints its seconds.
FIRST_CALL = """
import time
start = time.perf_counter()
import numpy as np
from factors import CylinderField
CylinderField(0.05, 0.1)(np.zeros(3), np.array([[0.25, 0, 0]]), np.array([[0.0, 0, 1]]), np.array([970.0]))
print(time.perf_counter() - start)
"""


def first_call_seconds():
    """(cold, warm) seconds of FIRST_CALL: into an empty numba cache, then from that cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        return tuple(float(subprocess.run([sys.executable, "-c", FIRST_CALL], env=env, check=True,
                                          capture_output=True, text=True).stdout) for _ in range(2))


def scene(rig, n, rng):
    """EPM centres 0.25 m from the workspace centre, random axes; field points in the workspace."""
    epm_position = rng.normal(size=(n, 2, 3))
    epm_position *= (0.5 * rig.workspace_side + rig.epm.plane_offset) / np.linalg.norm(epm_position, axis=-1,
                                                                                          keepdims=True)
    epm_axis = rng.normal(size=(n, 2, 3))
    epm_axis /= np.linalg.norm(epm_axis, axis=-1, keepdims=True)
    points = rng.uniform(-0.5, 0.5, size=(n, 3)) * rig.workspace_side
    return points, epm_position, epm_axis, np.full(2, rig.epm.moment)


def best_seconds(calls, number):
    """Best seconds per call of each callable, over interleaved repeats."""
    times = {name: [] for name in calls}
    for _ in range(REPEATS):
        for name, call in calls.items():
            times[name].append(timeit.timeit(call, number=number) / number)
    return {name: min(t) for name, t in times.items()}


def linearization_seconds(models, rig, rng, n=20):
    """Seconds of one linearization of the stacked block factor per model, with and without norm
    rows. The calls alternate between two poses: a factor linearized again at its last point returns
    its remembered rows (factors.gtsam_factors.LastLinearization), which is not what is timed here."""
    key = gtsam.symbol("x", 0)
    _, epm_position, epm_axis, moment = scene(rig, n, rng)
    rotation = gtsam.Rot3(Rotation.random(random_state=rng).as_matrix())
    poses = [gtsam.Pose3(rotation, np.array([0.01, -0.02, 0.03]) + shift) for shift in (0.0, 1e-4)]
    alternating = []
    for pose in poses:
        alternating.append(gtsam.Values())
        alternating[-1].insert(key, pose)
    values = alternating[0]
    turn = itertools.cycle(alternating)
    calls = {}
    for with_norm in (False, True):
        for name, model in models.items():
            mag = model(values.atPose3(key).translation(), epm_position, epm_axis, moment)[0]
            noise = noise_model(np.full(stacked_block_rows(n, with_norm), 3e-6))
            factor = stacked_block_factor(key, mag, epm_position, epm_axis, moment, noise, with_norm, field_model=model)
            calls[(name, with_norm)] = lambda factor=factor: factor.linearize(next(turn))
    return best_seconds(calls, number=200)


def evaluation_rates(models, rig, rng):
    rates = {}
    for batch in (1, 20, 10_000):
        points, epm_position, epm_axis, moment = scene(rig, batch, rng)
        calls = {name: (lambda model=model: model(points, epm_position, epm_axis, moment))
                 for name, model in models.items()}
        for name, seconds in best_seconds(calls, number=max(1, 2000 // batch)).items():
            rates[(name, batch)] = batch / seconds
    return rates


def batched_seconds(rig, poses, n):
    """Best seconds of the study's batched calls on one thread: the rig's field model with and without
    the gradient for ``poses`` static sensors × n configurations of 2 EPMs, and one update of ``poses``
    filters (from T0 = I, a fresh filter each time) on the block of readings those n configurations
    give; and that update on all of numba's threads ("update, threads")."""
    scenario = make_scenario(rig, 2, n, 1, poses, seed=0)
    readings = scenario.block_readings(rig, 0, np.random.default_rng(scenario.noise_seed))
    model, points = rig.field_model, scenario.position[:, None, :]
    configurations = (scenario.epm_position, scenario.epm_axis, scenario.epm_moment)

    def update():
        ekf = BatchedEKF(rig, poses, scenario.epm_moment)
        start = time.perf_counter()
        ekf.update(readings["accel"], readings["mag"], scenario.epm_position, scenario.epm_axis,
                   mag_valid=~readings["mag_saturated"], accel_valid=~readings["accel_saturated"])
        return time.perf_counter() - start

    def one_thread(call):
        def timed():
            threads = numba.get_num_threads()
            numba.set_num_threads(1)
            try:
                return call()
            finally:
                numba.set_num_threads(threads)
        return timed

    calls = {"field + gradient": one_thread(lambda: timeit.timeit(lambda: model(points, *configurations), number=1)),
             "field": one_thread(lambda: timeit.timeit(lambda: model.field(points, *configurations), number=1)),
             "update": one_thread(update), "update, threads": update}
    for call in calls.values():  # numba's first calls, compiling or loading its cache
        call()
    times = {name: [] for name in calls}
    for _ in range(REPEATS):
        for name, call in calls.items():
            times[name].append(call())
    return {name: min(t) for name, t in times.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--latency-poses", type=int, default=3, help="60-s recordings for the smoother's latency")
    args = parser.parse_args()
    rig = load_rig()
    rng = np.random.default_rng(0)
    models = {"dipole": make_field_model("dipole"),
              "cylinder": make_field_model("cylinder", 0.5 * rig.epm.diameter, rig.epm.length)}
    cold, warm = first_call_seconds()
    print(f"cylinder model, import + first call in a fresh interpreter: cold (compiling) {cold:.2f} s, "
          f"warm (numba cache) {warm:.2f} s")
    points, epm_position, epm_axis, moment = scene(rig, 20, rng)
    per_call = best_seconds({name: (lambda model=model: model(points, epm_position, epm_axis, moment))
                             for name, model in models.items()}, number=500)
    print(f"one field + gradient call, n = 20 points, m = 2 EPMs: dipole {per_call['dipole'] * 1e6:.1f} us, "
          f"cylinder {per_call['cylinder'] * 1e6:.1f} us")
    seconds = linearization_seconds(models, rig, rng)
    print("stacked block factor, one linearization (n = 20 configurations, m = 2 EPMs):")
    for with_norm in (False, True):
        dipole, cylinder = seconds[("dipole", with_norm)], seconds[("cylinder", with_norm)]
        rows = "field + norm rows" if with_norm else "field rows"
        print(f"  {rows:17s}: dipole {dipole * 1e6:7.1f} us, cylinder {cylinder * 1e6:7.1f} us, "
              f"ratio {cylinder / dipole:.2f} (target <= 3)")
    print("field + gradient evaluations per second (m = 2, one core):")
    rates = evaluation_rates(models, rig, rng)
    for batch in (1, 20, 10_000):
        print(f"  {batch:>6} points: dipole {rates[('dipole', batch)]:12.0f}/s, "
              f"cylinder {rates[('cylinder', batch)]:12.0f}/s")
    poses, n = 10_000, 20
    seconds = batched_seconds(rig, poses, n)
    pairs = poses * n * 2
    print(f"observer10k's batched calls, {poses} poses × n = {n} configurations × m = 2 EPMs (one thread; "
          f"load average {', '.join(f'{v:.1f}' for v in os.getloadavg())}):")
    print(f"  cylinder field + gradient: {seconds['field + gradient'] * 1e3:6.1f} ms "
          f"({seconds['field + gradient'] / pairs * 1e9:.0f} ns per pair)")
    print(f"  cylinder field alone:      {seconds['field'] * 1e3:6.1f} ms "
          f"({seconds['field'] / pairs * 1e9:.0f} ns per pair)")
    print(f"  BatchedEKF.update, {poses} filters: {seconds['update'] * 1e3:6.1f} ms (target <= 100 ms); "
          f"on {numba.get_num_threads()} threads {seconds['update, threads'] * 1e3:6.1f} ms")
    measure_latency(rig, poses=args.latency_poses, seconds=60.0)


if __name__ == "__main__":
    main()
