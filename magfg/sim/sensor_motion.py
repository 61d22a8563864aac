"""Ground-truth sensor trajectories: static, slowly drifting, with a spike, a tour of static
poses, or a smooth random path (``move``).

Poses are world from sensor: rotation (N, 3, 3) and position (N, 3) in m. ``sensor_kinematics``
also gives what an IMU senses: the world-frame acceleration (N, 3) m/s² and the body angular
rate (N, 3) rad/s in the sensor frame (R(t)ᵀ Ṙ(t) = [ω]ₓ), both exact derivatives of the poses.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from factors.lie import hat, so3_exp

MOTIONS = ("static", "drift", "spike", "poses", "move")

MOVE_MARGIN = 0.02  # m: a ``move`` path's waypoints keep this far inside every workspace face
MOVE_MIN_SEGMENT = 0.03  # m: shortest segment between waypoints (except a path shorter than this)
MOVE_AXIS_DRIFT = 0.2  # rad/s: how fast a ``move`` path's rotation axis turns (on a great circle)
_MAX_DRAWS = 10_000  # draws of one waypoint before a path is declared impossible


@dataclass(frozen=True)
class MotionSpec:
    """How the sensor moves during a recording.

    drift: constant linear velocity (m/s, world frame) and angular velocity (rad/s,
    sensor frame). spike: a smooth out-and-back excursion of ``spike_size`` m along a
    random direction, lasting ``spike_duration`` s, starting at ``spike_start`` s
    (a raised-cosine profile, like a cough). poses: ``poses`` static poses held for equal
    times in turn, the first the starting pose and the others uniformly random in the
    workspace (a tracked or jig calibration session; the moves between them are instantaneous,
    so the gyroscope reads zero). move: straight segments between random waypoints inside the
    workspace (``MOVE_MARGIN`` inside every face), each eased with a raised-cosine speed profile
    (at rest at every waypoint, acceleration continuous), at mean speed ``speed`` m/s over the
    recording; the sensor turns at constant rate ``turn`` rad/s about a sensor-frame axis that
    drifts on a great circle at ``MOVE_AXIS_DRIFT`` rad/s. ``stop`` > 0 makes a move stop-and-go: the
    sensor stands still (position and rotation) for ``stop`` s at the start and at every waypoint, and
    ``speed`` is the mean speed while moving.
    """

    kind: str = "static"
    linear_velocity: float = 1e-4  # m/s
    angular_velocity: float = np.radians(2.0)  # rad/s
    spike_size: float = 0.05  # m
    spike_duration: float = 2.0  # s
    spike_start: float | None = None  # s; None: the middle of the recording
    poses: int = 8  # static poses visited
    speed: float = 0.01  # m/s, move: mean speed along the path
    turn: float = np.radians(20.0)  # rad/s, move: turn rate
    stop: float = 0.0  # s, move: rest at the start and at every waypoint (0: no stops)

    def __post_init__(self):
        if self.kind not in MOTIONS:
            raise ValueError(f"unknown motion {self.kind!r}; choose one of {MOTIONS}")
        if self.poses < 1:
            raise ValueError(f"a pose tour needs at least 1 pose, got {self.poses}")
        if not (np.isfinite(self.speed) and self.speed >= 0 and np.isfinite(self.turn) and self.turn >= 0):
            raise ValueError(f"a move needs a finite speed and turn rate ≥ 0, got {self.speed} m/s, {self.turn} rad/s")
        if not (np.isfinite(self.stop) and self.stop >= 0):
            raise ValueError(f"a move's stops need a finite duration ≥ 0 s, got {self.stop} s")


@dataclass(frozen=True)
class Kinematics:
    """Poses and their derivatives at N times: world from sensor, SI units."""

    rotation: np.ndarray  # (N, 3, 3)
    position: np.ndarray  # (N, 3) m, world
    velocity: np.ndarray  # (N, 3) m/s, world
    acceleration: np.ndarray  # (N, 3) m/s², world
    angular_rate: np.ndarray  # (N, 3) rad/s, sensor frame


def random_pose(rig, rng):
    """A pose uniform in the workspace cube with a uniformly random orientation."""
    half = rig.workspace_side / 2.0
    position = rng.uniform(-half, half, size=3)
    rotation = Rotation.random(random_state=rng).as_matrix()
    return rotation, position


def sensor_trajectory(t, rotation0, position0, motion, rng, rig=None):
    """Poses (rotation (N, 3, 3), position (N, 3)) at times t (N,) s starting from
    (rotation0, position0) under ``motion`` (a tour or a move draws in ``rig``'s workspace)."""
    k = sensor_kinematics(t, rotation0, position0, motion, rng, rig)
    return k.rotation, k.position


def sensor_kinematics(t, rotation0, position0, motion, rng, rig=None):
    """``Kinematics`` at times t (N,) s of a path drawn by ``sensor_path`` over t's span."""
    elapsed = t - t[0]
    return sensor_path(rotation0, position0, motion, elapsed[-1], rng, rig, n_samples=len(t))(elapsed)


def sensor_path(rotation0, position0, motion, duration, rng, rig=None, n_samples=None):
    """A path drawn from ``rng``: a callable elapsed time (N,) s → ``Kinematics``, for any time ≥ 0
    (a move holds its last position after ``duration``; a pose tour of ``n_samples`` samples spans
    ``duration`` + one sample)."""
    rotation0, position0 = np.asarray(rotation0, dtype=float), np.asarray(position0, dtype=float)
    if motion.kind == "static":
        return _Static(rotation0, position0)
    if motion.kind == "poses":
        return _PoseTour(rotation0, position0, motion.poses, duration, n_samples, rig, rng)
    if motion.kind == "move":
        return _Move(rotation0, position0, motion, duration, rig, rng)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    if motion.kind == "drift":
        spin_axis = rng.normal(size=3)
        spin_axis /= np.linalg.norm(spin_axis)
        return _Drift(rotation0, position0, motion.linear_velocity * direction, motion.angular_velocity * spin_axis)
    start = duration / 2.0 - motion.spike_duration / 2.0 if motion.spike_start is None else motion.spike_start
    return _Spike(rotation0, position0, motion.spike_size * direction, start, motion.spike_duration)


def _held(elapsed, rotation, position):
    n = len(elapsed)
    zero = np.zeros((n, 3))
    return Kinematics(np.broadcast_to(rotation, (n, 3, 3)).copy(), np.broadcast_to(position, (n, 3)).copy(),
                      zero, zero.copy(), zero.copy())


@dataclass(frozen=True)
class _Static:
    rotation0: np.ndarray
    position0: np.ndarray

    def __call__(self, elapsed):
        return _held(np.asarray(elapsed, dtype=float), self.rotation0, self.position0)


@dataclass(frozen=True)
class _Drift:
    """Constant world velocity (m/s) and sensor-frame angular rate (rad/s)."""

    rotation0: np.ndarray
    position0: np.ndarray
    velocity: np.ndarray
    rate: np.ndarray

    def __call__(self, elapsed):
        elapsed = np.asarray(elapsed, dtype=float)
        n = len(elapsed)
        return Kinematics(self.rotation0 @ so3_exp(elapsed[:, None] * self.rate),
                          self.position0 + elapsed[:, None] * self.velocity,
                          np.broadcast_to(self.velocity, (n, 3)).copy(), np.zeros((n, 3)),
                          np.broadcast_to(self.rate, (n, 3)).copy())


@dataclass(frozen=True)
class _Spike:
    """p = p0 + excursion · (1 − cos 2πφ)/2 for phase φ ∈ [0, 1] over ``duration`` s from ``start``."""

    rotation0: np.ndarray
    position0: np.ndarray
    excursion: np.ndarray  # (3,) m, world
    start: float
    duration: float

    def __call__(self, elapsed):
        k = _held(np.asarray(elapsed, dtype=float), self.rotation0, self.position0)
        raw = (np.asarray(elapsed, dtype=float) - self.start) / self.duration
        inside = (raw > 0.0) & (raw < 1.0)
        phase = 2.0 * np.pi * np.clip(raw, 0.0, 1.0)
        omega = 2.0 * np.pi / self.duration
        bump = 0.5 * (1.0 - np.cos(phase))
        k.position[:] += bump[:, None] * self.excursion
        k.velocity[:] = (inside * 0.5 * omega * np.sin(phase))[:, None] * self.excursion
        k.acceleration[:] = (inside * 0.5 * omega ** 2 * np.cos(phase))[:, None] * self.excursion
        return k


class _PoseTour:
    """``count`` equal dwells of n samples: (rotation0, position0), then random poses in the workspace."""

    def __init__(self, rotation0, position0, count, duration, n_samples, rig, rng):
        if rig is None:
            raise ValueError("a pose tour needs the rig, for its workspace")
        if n_samples is not None and count > n_samples:
            raise ValueError(f"{count} poses do not fit in {n_samples} samples")
        tour = [(rotation0, position0)] + [random_pose(rig, rng) for _ in range(count - 1)]
        self.rotations = np.array([r for r, _ in tour])
        self.positions = np.array([p for _, p in tour])
        self.count = count
        # the n samples at i · dt split into equal dwells: sample i is at pose i · count // n
        self.span = duration * n_samples / (n_samples - 1) if n_samples and n_samples > 1 else max(duration, 1.0)

    def __call__(self, elapsed):
        elapsed = np.asarray(elapsed, dtype=float)
        dwell = np.clip(np.floor(elapsed * self.count / self.span + 1e-9).astype(int), 0, self.count - 1)
        n = len(elapsed)
        zero = np.zeros((n, 3))
        return Kinematics(self.rotations[dwell], self.positions[dwell], zero, zero.copy(), zero.copy())


class _Move:
    """Raised-cosine-eased segments between random waypoints, turning about a drifting axis.

    Segment k runs from waypoint k to k + 1 in T_k = L_k / speed: p = p_k + Δ_k e(s), s = τ / T_k,
    e(s) = s − sin(2πs) / 2π, so the speed (L_k / T_k)(1 − cos 2πs) is zero at both ends and the path's
    length is speed · duration. Rotation (exact solution of Ṙ = R [ω]ₓ for ω(t) = turn · Q(t) a,
    Q(t) = exp(φt [n]ₓ), n ⊥ a): R(t) = R0 exp(t [turn a + φ n]ₓ) exp(−φt [n]ₓ).
    """

    def __init__(self, rotation0, position0, motion, duration, rig, rng):
        if rig is None:
            raise ValueError("a move needs the rig, for its workspace")
        self.rotation0 = rotation0
        self.waypoints, self.durations = _waypoints(position0, motion.speed, duration, rig, rng)
        self.starts = np.concatenate([[0.0], np.cumsum(self.durations)])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        normal = np.cross(axis, rng.normal(size=3))
        normal /= np.linalg.norm(normal)
        self.turn_axis, self.drift_normal, self.turn = axis, normal, motion.turn
        self.stop = motion.stop

    def __call__(self, elapsed):
        elapsed = np.asarray(elapsed, dtype=float)
        if self.stop > 0:
            return self._stop_and_go(elapsed)
        n = len(elapsed)
        position, velocity, acceleration = np.repeat(self.waypoints[-1:], n, axis=0), np.zeros((n, 3)), np.zeros((n, 3))
        if len(self.durations):
            k = np.clip(np.searchsorted(self.starts, elapsed, side="right") - 1, 0, len(self.durations) - 1)
            T = self.durations[k]
            s = np.clip((elapsed - self.starts[k]) / T, 0.0, 1.0)
            delta = self.waypoints[k + 1] - self.waypoints[k]
            phase = 2.0 * np.pi * s
            moving = ((s > 0.0) & (s < 1.0))[:, None]
            position = self.waypoints[k] + (s - np.sin(phase) / (2.0 * np.pi))[:, None] * delta
            velocity = moving * ((1.0 - np.cos(phase)) / T)[:, None] * delta
            acceleration = moving * (2.0 * np.pi * np.sin(phase) / T ** 2)[:, None] * delta
        drift = MOVE_AXIS_DRIFT * self.drift_normal
        rotation = self.rotation0 @ so3_exp(elapsed[:, None] * (self.turn * self.turn_axis + drift)) @ so3_exp(
            -elapsed[:, None] * drift)
        axis_now = so3_exp(elapsed[:, None] * drift) @ self.turn_axis
        return Kinematics(rotation, position, velocity, acceleration, self.turn * axis_now)


    def _stop_and_go(self, elapsed):
        """The path with a rest of ``stop`` s before every segment: elapsed time is mapped to moving
        time, and the derivatives are zero while standing."""
        cycles = np.concatenate([[0.0], np.cumsum(self.durations + self.stop)])
        k = np.clip(np.searchsorted(cycles, elapsed, side="right") - 1, 0, len(self.durations))
        local = elapsed - cycles[k]
        moving = local > self.stop
        moving_time = self.starts[np.minimum(k, len(self.starts) - 1)] + np.where(moving, local - self.stop, 0.0)
        stop, self.stop = self.stop, 0.0
        try:
            motion = self(moving_time)
        finally:
            self.stop = stop
        gate = moving[:, None].astype(float)
        return Kinematics(motion.rotation, motion.position, gate * motion.velocity, gate * motion.acceleration,
                          gate * motion.angular_rate)


def _waypoints(position0, speed, duration, rig, rng):
    """Waypoints (K + 1, 3) m from ``position0`` and segment durations (K,) s totalling ``duration``.

    Every segment but the last goes toward a random point of the inner cube (``MOVE_MARGIN`` inside
    the faces), at least ``MOVE_MIN_SEGMENT`` away; the last has exactly the remaining length, so the
    path is speed · duration long, and its end is redrawn until it is inside the inner cube, or (a
    path too short to get there from a start near a face) no farther outside it than its start.
    """
    half = rig.workspace_side / 2.0 - MOVE_MARGIN
    if half <= 0:
        raise ValueError(f"a {rig.workspace_side} m workspace leaves no room for a move {MOVE_MARGIN} m inside it")
    points, times = [np.asarray(position0, dtype=float)], []
    rest = speed * duration  # m of path still to travel
    draws = 0
    while rest > 0.0:
        draws += 1
        if draws > _MAX_DRAWS:  # per waypoint
            raise ValueError(f"no move path of {speed * duration:.3g} m fits in the workspace")
        here = points[-1]
        target = rng.uniform(-half, half, size=3)
        distance = np.linalg.norm(target - here)
        if distance < MOVE_MIN_SEGMENT:
            continue
        last = rest <= 2.0 * MOVE_MIN_SEGMENT
        length = rest if last else min(distance, rest - MOVE_MIN_SEGMENT)
        end = here + length * (target - here) / distance
        if last and np.any(np.abs(end) > np.maximum(half, np.abs(here))):
            continue  # (an earlier segment ends on the way to an inner point, inside the workspace)
        points.append(end)
        times.append(length / speed)
        rest = 0.0 if last else rest - length
        draws = 0
    return np.array(points), np.array(times)
