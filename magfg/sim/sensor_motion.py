"""Ground-truth sensor trajectories: static, slowly drifting, with a spike, or a tour of static poses.

Poses are world from sensor: rotation (N, 3, 3) and position (N, 3) in m.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from factors.lie import so3_exp

MOTIONS = ("static", "drift", "spike", "poses")


@dataclass(frozen=True)
class MotionSpec:
    """How the sensor moves during a recording.

    drift: constant linear velocity (m/s, world frame) and angular velocity (rad/s,
    sensor frame). spike: a smooth out-and-back excursion of ``spike_size`` m along a
    random direction, lasting ``spike_duration`` s, starting at ``spike_start`` s
    (a raised-cosine profile, like a cough). poses: ``poses`` static poses held for equal
    times in turn, the first the starting pose and the others uniformly random in the
    workspace (a tracked or jig calibration session; the moves between them are instantaneous).
    """

    kind: str = "static"
    linear_velocity: float = 1e-4  # m/s
    angular_velocity: float = np.radians(2.0)  # rad/s
    spike_size: float = 0.05  # m
    spike_duration: float = 2.0  # s
    spike_start: float | None = None  # s; None: the middle of the recording
    poses: int = 8  # static poses visited

    def __post_init__(self):
        if self.kind not in MOTIONS:
            raise ValueError(f"unknown motion {self.kind!r}; choose one of {MOTIONS}")
        if self.poses < 1:
            raise ValueError(f"a pose tour needs at least 1 pose, got {self.poses}")


def random_pose(rig, rng):
    """A pose uniform in the workspace cube with a uniformly random orientation."""
    half = rig.workspace_side / 2.0
    position = rng.uniform(-half, half, size=3)
    rotation = Rotation.random(random_state=rng).as_matrix()
    return rotation, position


def sensor_trajectory(t, rotation0, position0, motion, rng, rig=None):
    """Poses at times t (N,) s starting from (rotation0, position0) under ``motion``
    (a pose tour draws its poses in ``rig``'s workspace)."""
    n = len(t)
    elapsed = t - t[0]
    if motion.kind == "static":
        return np.broadcast_to(rotation0, (n, 3, 3)).copy(), np.broadcast_to(position0, (n, 3)).copy()
    if motion.kind == "poses":
        return _pose_tour(n, rotation0, position0, motion.poses, rig, rng)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    if motion.kind == "drift":
        spin_axis = rng.normal(size=3)
        spin_axis /= np.linalg.norm(spin_axis)
        positions = position0 + elapsed[:, None] * motion.linear_velocity * direction
        rotations = rotation0 @ so3_exp(elapsed[:, None] * motion.angular_velocity * spin_axis)
        return rotations, positions
    start = elapsed[-1] / 2.0 - motion.spike_duration / 2.0 if motion.spike_start is None else motion.spike_start
    phase = np.clip((elapsed - start) / motion.spike_duration, 0.0, 1.0)
    bump = 0.5 * (1.0 - np.cos(2.0 * np.pi * phase))
    positions = position0 + motion.spike_size * bump[:, None] * direction
    return np.broadcast_to(rotation0, (n, 3, 3)).copy(), positions


def _pose_tour(n, rotation0, position0, count, rig, rng):
    """n samples split into ``count`` equal dwells: (rotation0, position0), then random poses."""
    if rig is None:
        raise ValueError("a pose tour needs the rig, for its workspace")
    if count > n:
        raise ValueError(f"{count} poses do not fit in {n} samples")
    tour = [(rotation0, position0)] + [random_pose(rig, rng) for _ in range(count - 1)]
    dwell = np.arange(n) * count // n  # which pose each sample is at
    rotations = np.array([r for r, _ in tour])[dwell]
    positions = np.array([p for _, p in tour])[dwell]
    return rotations, positions
