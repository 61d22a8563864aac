"""The arms' reachable set and limit-respecting rollouts of their EPM states.

Each EPM's centre moves on a square of half-side ``plane_half_side`` in a plane parallel to one
workspace face (``Rig.plane_frames``);
its magnetisation axis turns freely. A rollout steers every EPM towards a target in-plane
velocity and a target angular velocity per segment, changing each by at most the rig's
acceleration per sample (so speed never exceeds the target's bound and acceleration never its
limit), and is feasible only if every centre stays inside its square with room to brake to rest
before the edge. Braking (all targets zero) from a feasible state is always feasible. A start state
that is not (a random path's, which reflects off the edges) only has to get no worse: braking and
moving back inside are then feasible, moving further out is not.

Arrays: uv (..., m, 2) m in-plane coordinates, velocity (..., m, 2) m/s, axis (..., m, 3) unit,
world frame, angular_velocity (..., m, 3) rad/s, world frame; positions (..., N, m, 3) m, world.
"""

from dataclasses import dataclass

import numpy as np



@dataclass(frozen=True)
class ArmLimits:
    """Geometry and limits of the EPM arms (rig.toml [epm], [epm.motion])."""

    centres: np.ndarray  # (m, 3) m, world: centre of each EPM's square
    in_plane: np.ndarray  # (m, 2, 3) unit in-plane axes, world
    half_side: float  # m
    max_speed: float  # m/s
    max_acceleration: float  # m/s²
    max_angular_speed: float  # rad/s
    max_angular_acceleration: float  # rad/s²

    @classmethod
    def from_rig(cls, rig, n_epms):
        centres, in_plane = rig.plane_frames(n_epms)
        m = rig.epm.motion
        return cls(centres=centres, in_plane=in_plane,
                   half_side=rig.epm.plane_half_side, max_speed=m.max_speed, max_acceleration=m.max_acceleration,
                   max_angular_speed=m.max_angular_speed, max_angular_acceleration=m.max_angular_acceleration)

    @property
    def n_epms(self):
        return len(self.centres)

    def world(self, uv):
        """EPM centres (..., m, 3) m, world, of in-plane coordinates uv (..., m, 2)."""
        return self.centres + uv[..., 0:1] * self.in_plane[:, 0] + uv[..., 1:2] * self.in_plane[:, 1]

    def plane_coordinates(self, position):
        """uv (..., m, 2) of EPM centres (..., m, 3) on their planes (the inverse of ``world``)."""
        return np.einsum("...mj,mkj->...mk", np.asarray(position, dtype=float) - self.centres, self.in_plane)

    def shortfall(self, uv, velocity, dt):
        """(outside, braking) (...,) m: how far the centres are outside their squares, and how much room
        they lack to brake before the edge each moves to (both 0 when all is well); EPM axis −1.

        Braking at full acceleration along −v covers |v_i| |v| / (2 a) along axis i, plus at most
        |v_i| dt from the sampling."""
        speed = np.sqrt(np.einsum("...i,...i->...", velocity, velocity))[..., None]
        room = self.half_side - np.sign(velocity) * uv
        need = np.abs(velocity) * (speed / (2.0 * self.max_acceleration) + dt)
        return (np.maximum((np.abs(uv) - self.half_side).max(axis=(-1, -2)), 0.0),
                np.maximum((need - room).max(axis=(-1, -2)), 0.0))


@dataclass(frozen=True)
class ArmState:
    """The arms at one sample: uv (..., m, 2) m, velocity (..., m, 2) m/s, axis (..., m, 3), angular_velocity
    (..., m, 3) rad/s (world frame)."""

    uv: np.ndarray
    velocity: np.ndarray
    axis: np.ndarray
    angular_velocity: np.ndarray

    @classmethod
    def at_rest(cls, limits, position, axis):
        """Arms at rest at EPM centres ``position`` (..., m, 3) m with unit ``axis`` (..., m, 3), world."""
        uv = limits.plane_coordinates(position)
        return cls(uv=uv, velocity=np.zeros_like(uv), axis=np.asarray(axis, dtype=float),
                   angular_velocity=np.zeros(np.shape(axis)))

    @classmethod
    def from_path(cls, limits, position, axis, dt):
        """The arms at the second of two consecutive samples (..., 2, m, 3) of a path (EPM centres m and unit
        axes, world) ``dt`` s apart: finite-difference velocity, and the angular velocity a₀ × a₁ θ / (|a₀ × a₁| dt)
        that turns a₀ into a₁."""
        uv = limits.plane_coordinates(position)
        cross = np.cross(axis[..., 0, :, :], axis[..., 1, :, :])
        sin = np.linalg.norm(cross, axis=-1, keepdims=True)
        angle = np.arctan2(sin, np.sum(axis[..., 0, :, :] * axis[..., 1, :, :], axis=-1, keepdims=True))
        omega = cross * (angle / np.maximum(sin, 1e-300)) / dt
        return cls(uv=uv[..., 1, :, :], velocity=(uv[..., 1, :, :] - uv[..., 0, :, :]) / dt,
                   axis=np.asarray(axis[..., 1, :, :], dtype=float), angular_velocity=omega)


def _turn(vector, rotation_vector):
    """Exp(θ) v for unit vectors v (..., 3) and rotation vectors θ (..., 3) rad (Rodrigues), renormalised."""
    angle = np.sqrt(np.einsum("...i,...i->...", rotation_vector, rotation_vector))[..., None]
    unit = rotation_vector / np.maximum(angle, 1e-300)
    cos, sin = np.cos(angle), np.sin(angle)
    turned = vector * cos + np.cross(unit, vector) * sin + unit * (np.einsum("...i,...i->...", unit, vector)[..., None]
                                                                    * (1.0 - cos))
    return turned / np.sqrt(np.einsum("...i,...i->...", turned, turned))[..., None]


def _toward(current, target, step):
    """``current`` moved towards ``target`` by at most ``step`` (Euclidean, last axis)."""
    delta = target - current
    norm = np.sqrt(np.einsum("...i,...i->...", delta, delta))[..., None]
    return current + delta * np.minimum(1.0, step / np.maximum(norm, 1e-300))


@dataclass(frozen=True)
class Rollout:
    """A rollout of N samples from a state: EPM in-plane coordinates uv (..., N, m, 2) m (``ArmLimits.world``
    gives the centres) and axes (..., N, m, 3), world,
    velocity (..., N, m, 2) m/s in-plane and angular_velocity (..., N, m, 3) rad/s (world) used to reach
    each sample, the state after the last sample, and ``feasible`` (...,): the square and braking room held."""

    uv: np.ndarray
    epm_axis: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    end: ArmState
    feasible: np.ndarray


def rollout(limits, state, target_velocity, target_angular_velocity, samples_per_segment, dt, steer=None):
    """Steer from ``state`` (batch ...) towards per-segment targets of C candidates: target_velocity
    (..., C, S, m, 2) m/s (|·| ≤ max speed) and target_angular_velocity (..., C, S, m, 3) rad/s (|·| ≤ max
    angular speed), each held for
    ``samples_per_segment`` samples of ``dt`` s. ``steer(k, uv, axis, v_target, w_target)`` may replace
    the targets before sample k (the actuation constraint's null-space projection); its output is
    clipped to the speed limits. Returns a ``Rollout`` (batch ..., C) of S × samples_per_segment samples."""
    segments = target_velocity.shape[-3]
    shape = target_velocity.shape[:-3]  # (..., C)

    def start(a):
        return np.broadcast_to(np.asarray(a, dtype=float)[..., None, :, :], shape + a.shape[-2:]).copy()

    uv, velocity, axis, omega = start(state.uv), start(state.velocity), start(state.axis), start(state.angular_velocity)
    n = segments * samples_per_segment
    out_uv, out_axis = np.empty(shape + (n,) + uv.shape[-2:]), np.empty(shape + (n,) + axis.shape[-2:])
    out_v, out_w = np.empty_like(out_uv), np.empty_like(out_axis)
    feasible = np.ones(shape, dtype=bool)
    allowed = [value + 1e-12 for value in limits.shortfall(uv, velocity, dt)]  # m: 0 from a feasible state
    dv, dw = limits.max_acceleration * dt, limits.max_angular_acceleration * dt
    for k in range(n):
        v_target = target_velocity[..., k // samples_per_segment, :, :]
        w_target = target_angular_velocity[..., k // samples_per_segment, :, :]
        if steer is not None:
            v_target, w_target = steer(k, uv, axis, v_target, w_target)
            v_target = _toward(np.zeros_like(v_target), v_target, limits.max_speed)
            w_target = _toward(np.zeros_like(w_target), w_target, limits.max_angular_speed)
        velocity = _toward(velocity, v_target, dv)
        omega = _toward(omega, w_target, dw)
        uv = uv + dt * velocity
        axis = _turn(axis, omega * dt)
        outside, braking = limits.shortfall(uv, velocity, dt)
        feasible &= (outside <= allowed[0]) & (braking <= allowed[1])
        out_uv[..., k, :, :], out_axis[..., k, :, :] = uv, axis
        out_v[..., k, :, :], out_w[..., k, :, :] = velocity, omega
    return Rollout(uv=out_uv, epm_axis=out_axis, velocity=out_v, angular_velocity=out_w,
                   end=ArmState(uv, velocity, axis, omega), feasible=feasible)
