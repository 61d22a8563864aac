"""The emulated rig: a random sensor pose and motion, random EPM paths, and the physics the emulated chips read.

``EmulatedRig`` is drawn in the main process (``draw_emulated_rig``) and sent to the reader
process, where ``Physics`` gives the chips ``truth(t) -> (field_sensor_T, specific_force_sensor_mps2,
angular_rate_sensor_radps)`` at monotonic time t: the field of the EPMs (the rig's model, the
exact cylinder by default) at their interpolated pose (as the pairer interpolates it), at the
sensor's pose of the moment (``sensor_path``: static by default, or ``--motion move``), rotated
into the sensor frame; the specific force Rᵀ(a − g) of the sensor's path; its body angular rate
plus the gyroscope's turn-on bias; plus the rig's sensor noise. The EPM source releases the
same path's poses at run times ``path_t``.
"""

from dataclasses import dataclass

import numpy as np

from magfg.live.readings import EpmPose
from magfg.live.pairing import interpolate_pose

PATH_MARGIN_S = 2.0  # s of EPM path beyond the run, so the last readings still have poses after them


@dataclass(frozen=True)
class EmulatedRig:
    """Truth of an emulated run. Pose world from sensor; path (N,) run-time s, (N, m, 3) m and unit axes, world."""

    rotation: np.ndarray  # (3, 3) at run time 0
    position: np.ndarray  # (3,) m, world, at run time 0
    sensor: object  # run time (N,) s -> ``sensor_motion.Kinematics`` (a ``sensor_path``)
    gyro_bias: np.ndarray  # (3,) rad/s, sensor frame: the gyroscope's turn-on bias
    path_t: np.ndarray  # (N,) s since the reader was ready
    epm_position: np.ndarray  # (N, m, 3) m, world
    epm_axis: np.ndarray  # (N, m, 3), world
    epm_moment: np.ndarray  # (m,) A·m²
    field_model: object  # the EPMs' world-frame field model (``Rig.true_field_model``)
    gravity: np.ndarray  # (3,) m/s², world
    field_noise: float  # T, standard deviation per axis
    accel_noise: float  # m/s²
    gyro_noise: float  # rad/s
    fault_rate: float  # probability of each fault kind (see emulation.FaultRates)
    seed: int
    shared: object = None  # a ``planning_loop.SharedPath``: the path the planner writes ahead (None: fixed)

    def path(self):
        """EPM positions (N, m, 3) m and axes (N, m, 3), world: the shared, planned path or the fixed one."""
        if self.shared is not None:
            return self.shared.position, self.shared.axis
        return self.epm_position, self.epm_axis


def draw_emulated_rig(rig, n_epms, seconds, seed, fault_rate, motion=None):
    """A random starting pose (``random_pose``), random EPM paths (``random_epm_paths``), the sensor's
    path under ``motion`` (a ``MotionSpec``, static by default; drawn over the run and the margin)
    and the gyroscope's turn-on bias, from ``seed``."""
    from magfg.sim.epm_paths import random_epm_paths
    from magfg.sim.sensor_model import draw_gyro_bias
    from magfg.sim.sensor_motion import MotionSpec, random_pose, sensor_path

    rng = np.random.default_rng(seed)
    rotation, position = random_pose(rig, rng)
    n = int(np.ceil((seconds + PATH_MARGIN_S) * rig.rate)) + 1
    epm_position, epm_axis = random_epm_paths(rig, n_epms, n, rig.rate, rng)
    sensor = sensor_path(rotation, position, motion or MotionSpec(), seconds + PATH_MARGIN_S, rng, rig, n_samples=n)
    return EmulatedRig(
        rotation=rotation, position=position, sensor=sensor, gyro_bias=draw_gyro_bias(rig, rng),
        path_t=np.arange(n) / rig.rate,
        epm_position=epm_position, epm_axis=epm_axis, epm_moment=np.full(n_epms, rig.epm.moment),
        field_model=rig.true_field_model,
        gravity=np.asarray(rig.gravity_world, dtype=float), field_noise=rig.magnetometer.noise,
        accel_noise=rig.imu.accel_noise, gyro_noise=rig.imu.gyro_noise, fault_rate=float(fault_rate), seed=int(seed),
    )


def truth_poses(emulated):
    """The run's truth for ``session_recording`` and ``RecordingWriter``: sample run times (n,) s →
    (rotation (n, 3, 3) world from sensor, position (n, 3) m, world)."""
    def poses(t):
        k = emulated.sensor(np.maximum(np.asarray(t, dtype=float), 0.0))
        return k.rotation, k.position

    return poses


class Physics:
    """``truth(t)`` for the emulated chips; run time 0 is ``t0`` (monotonic s), set once the reader is ready."""

    def __init__(self, emulated, noise_seed):
        self.emulated = emulated
        self.t0 = None
        self.rng = np.random.default_rng(noise_seed)

    def epm_at(self, run_t):
        """EPM position (m, 3) and axis (m, 3) at run time ``run_t`` (s), held at the path's ends."""
        e = self.emulated
        position, axis = e.path()
        i = int(np.searchsorted(e.path_t, run_t, side="right"))
        if i == 0 or i == len(e.path_t):
            k = 0 if i == 0 else -1
            return position[k].copy(), axis[k].copy()
        before = EpmPose(e.path_t[i - 1], position[i - 1].copy(), axis[i - 1].copy())
        after = EpmPose(e.path_t[i], position[i].copy(), axis[i].copy())
        return interpolate_pose(before, after, run_t)

    def __call__(self, t):
        e = self.emulated
        run_t = -np.inf if self.t0 is None else t - self.t0
        epm_position, epm_axis = self.epm_at(run_t)
        k = e.sensor(np.array([max(run_t, 0.0)]))  # the sensor holds its starting pose until the run starts
        rotation = k.rotation[0]
        field_world, _ = e.field_model(k.position[0], epm_position, epm_axis, e.epm_moment)
        noise = self.rng.normal(size=(3, 3))
        return (rotation.T @ field_world + e.field_noise * noise[0],
                rotation.T @ (k.acceleration[0] - e.gravity) + e.accel_noise * noise[1],
                k.angular_rate[0] + e.gyro_bias + e.gyro_noise * noise[2])
