"""Simulated recordings: random or planned EPM paths, a sensor pose and motion, the sensor model (Hall,
accelerometer and gyroscope). Planned paths are made in the loop (``closed_loop``): the paper's EKF
localizes the sensor block by block and ``magfg.planning`` chooses each next block from its posterior."""

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from magfg.planning import BlockPlanner
from magfg.sim.closed_loop import EkfLoop, closed_loop
from magfg.sim.epm_paths import EPM_PATHS, random_epm_paths
from magfg.io.recording import Recording
from magfg.core.rig import load_rig
from magfg.sim.sensor_model import RigDrift, draw_errors, draw_gyro_bias, read_gyro, read_sensors
from magfg.sim.sensor_motion import MotionSpec, random_pose, sensor_kinematics


RIG_SEED_STREAM = 7  # keeps the rig-error stream of --rig-seed N apart from the stream of --seed N


@dataclass(frozen=True)
class SimulationSpec:
    """Everything that defines a simulated recording; with ``seed`` it is deterministic."""

    n_epms: int = 2
    seconds: float = 20.0
    rate: float | None = None  # Hz; None: the rig's sampling rate
    seed: int = 0
    motion: MotionSpec = field(default_factory=MotionSpec)
    errors: str = "none"  # an error budget named in rig.toml
    rig_seed: int | None = None  # seeds the rig errors alone (one physical rig over many recordings); None: ``seed``
    field_model: str | None = None  # the truth's EPM field model, "cylinder" or "dipole"; None: the rig's
    rotation: np.ndarray | None = None  # (3, 3) world from sensor; None: random
    position: np.ndarray | None = None  # (3,) m, world; None: random in the workspace
    drift: RigDrift | None = None  # the rig changing during the recording; None: it does not
    epm_paths: str = "random"  # "random" (smooth random arm paths) or "planned" (EKF + planner in the loop)

    def __post_init__(self):
        if self.epm_paths not in EPM_PATHS:
            raise ValueError(f"unknown EPM path kind {self.epm_paths!r}; choose one of {', '.join(EPM_PATHS)}")
        if self.epm_paths == "planned" and self.drift is not None:
            raise ValueError("planned EPM paths are simulated without rig drift")


def drift_attrs(drift):
    """A ``RigDrift`` as scalar recording attributes (drift_moment_ramp, …, drift_hall_step_x/y/z in T)."""
    attrs = {"drift_moment_ramp": drift.moment_ramp, "drift_moment_step": drift.moment_step}
    attrs.update({f"drift_hall_step_{axis}": v for axis, v in zip("xyz", drift.hall_step)})
    if drift.step_time is not None:
        attrs["drift_step_time"] = drift.step_time
    return attrs


def simulate(spec, rig=None):
    """Simulate one recording (with truth) according to ``spec``; ``rig`` (default: the
    shipped one) gives the nominal rig, the error budgets and the truth's field model."""
    rig = rig or load_rig()
    if spec.field_model is not None:
        rig = rig.with_field_model(spec.field_model)
    rate = spec.rate or rig.rate
    n = int(round(spec.seconds * rate))
    if n < 1:
        raise ValueError(f"{spec.seconds} s at {rate} Hz is less than one sample")
    rng = np.random.default_rng(spec.seed)
    planned = spec.epm_paths == "planned"
    if planned and rate != rig.rate:
        raise ValueError(f"planned EPM paths run at the rig's rate, {rig.rate:g} Hz, not {rate:g} Hz")
    n_blocks = -(-n // rig.block)
    if planned:  # whole blocks, trimmed to n samples at the end
        n = n_blocks * rig.block
    t = np.arange(n) / rate
    epm_position, epm_axis = random_epm_paths(rig, spec.n_epms, n, rate, rng)
    rotation0, position0 = random_pose(rig, rng)
    if spec.rotation is not None:
        rotation0 = np.asarray(spec.rotation, dtype=float)
    if spec.position is not None:
        position0 = np.asarray(spec.position, dtype=float)
    motion = sensor_kinematics(t, rotation0, position0, spec.motion, rng, rig)
    rotation, position = motion.rotation, motion.position
    epm_moment = np.full(spec.n_epms, rig.epm.moment)
    error_rng = rng if spec.rig_seed is None else np.random.default_rng([spec.rig_seed, RIG_SEED_STREAM])
    errors = draw_errors(rig.error_budget(spec.errors), spec.n_epms, error_rng)
    drift = None if spec.drift is None else spec.drift.series(t)
    if planned:
        run = closed_loop(rig, EkfLoop(rig, 1, epm_moment), BlockPlanner(rig, spec.n_epms), (rotation[None], position[None]),
                          epm_position[:2], epm_axis[:2], n_blocks, errors, rng, acceleration=motion.acceleration[None])
        epm_position, epm_axis = run.epm_position[0], run.epm_axis[0]
        readings = {key: value[0] for key, value in run.readings.items()}
    else:
        readings = read_sensors(rig, rotation, position, epm_position, epm_axis, epm_moment, errors, rng,
                                acceleration=motion.acceleration, drift=drift)
    gyro_bias = draw_gyro_bias(rig, rng)
    gyro, gyro_saturated = read_gyro(rig, motion.angular_rate, gyro_bias, rng)
    attrs = {
        "source": "magfg simulate",
        "seed": spec.seed,
        "motion": spec.motion.kind,
        "errors": spec.errors,
        "field_model": rig.epm.field_model,
        "truth_gyro_bias": gyro_bias,
        "epm_paths": spec.epm_paths,
    }
    if spec.rig_seed is not None:
        attrs["rig_seed"] = spec.rig_seed
    attrs.update({f"motion_{k}": v for k, v in asdict(spec.motion).items() if k != "kind" and v is not None})
    if spec.drift is not None:
        attrs.update(drift_attrs(spec.drift))
    keep = slice(0, int(round(spec.seconds * rate)))  # planned paths ran whole blocks
    t, rotation, position = t[keep], rotation[keep], position[keep]
    epm_position, epm_axis = epm_position[keep], epm_axis[keep]
    readings = {key: value[keep] for key, value in readings.items()}
    gyro, gyro_saturated = gyro[keep], gyro_saturated[keep]
    recording = Recording(
        t=t,
        accel=readings["accel"],
        mag=readings["mag"],
        gyro=gyro,
        epm_position=epm_position,
        epm_axis=epm_axis,
        epm_moment=epm_moment,
        gravity=rig.gravity_world,
        truth_position=position,
        truth_orientation=Rotation.from_matrix(rotation).as_quat(scalar_first=True),
        mag_saturated=readings["mag_saturated"],
        accel_saturated=readings["accel_saturated"],
        gyro_saturated=gyro_saturated,
        attrs=attrs,
    )
    return recording.with_truth_rig(errors)
