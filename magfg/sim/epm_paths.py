"""Smooth random EPM paths on the rig's motion planes.

Each EPM's centre moves on a square in a plane parallel to one workspace face; its
magnetisation axis turns freely. Velocities follow a bounded random walk (bounded
acceleration, clipped speed), so position and axis are continuous and both linear and
angular speeds stay within the rig's limits, like an arm at 30 % speed.
"""

import numpy as np

from factors.lie import so3_exp

EPM_PATHS = ("random", "planned")  # planned: chosen in the loop by magfg.planning (magfg.sim.simulator)


def _clip_norm(v, limit):
    norm = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v * np.minimum(1.0, limit / np.maximum(norm, 1e-300))


def _ordered_products(steps):
    """A[k] = steps[k-1] @ ... @ steps[0] (A[0] = I) for steps (N, ..., 3, 3), by a parallel prefix scan."""
    scan = np.concatenate([np.broadcast_to(np.eye(3), steps[:1].shape), steps[:-1]])
    shift = 1
    while shift < len(scan):
        scan[shift:] = scan[shift:] @ scan[:-shift]
        shift *= 2
    return scan


def random_epm_paths(rig, n_epms, n_samples, rate, rng):
    """Random EPM paths sampled at ``rate`` Hz.

    Returns epm_position (N, m, 3) in m and epm_axis (N, m, 3) unit vectors, world frame.
    """
    limits = rig.epm.motion
    dt = 1.0 / rate
    half = rig.epm.plane_half_side
    centres, in_plane = rig.plane_frames(n_epms)
    uv = rng.uniform(-half, half, size=(n_epms, 2))
    uv_velocity = _clip_norm(rng.normal(size=(n_epms, 2)), limits.max_speed)
    axis0 = rng.normal(size=(n_epms, 3))
    axis0 /= np.linalg.norm(axis0, axis=-1, keepdims=True)
    omega = _clip_norm(rng.normal(size=(n_epms, 3)), limits.max_angular_speed)
    uv_kicks = limits.max_acceleration * dt * _clip_norm(rng.normal(size=(n_samples, n_epms, 2)), 1.0)
    omega_kicks = limits.max_angular_acceleration * dt * _clip_norm(rng.normal(size=(n_samples, n_epms, 3)), 1.0)
    uv_path = np.empty((n_samples, n_epms, 2))
    omega_path = np.empty((n_samples, n_epms, 3))
    for k in range(n_samples):
        uv_path[k] = uv
        omega_path[k] = omega
        uv_velocity = _clip_norm(uv_velocity + uv_kicks[k], limits.max_speed)
        uv = uv + dt * uv_velocity
        outside = np.abs(uv) > half  # reflect off the square's edges
        uv = np.where(outside, np.sign(uv) * 2.0 * half - uv, uv)
        uv_velocity = np.where(outside, -uv_velocity, uv_velocity)
        omega = _clip_norm(omega + omega_kicks[k], limits.max_angular_speed)
    turns = _ordered_products(so3_exp(omega_path * dt))
    axes = np.einsum("nmij,mj->nmi", turns, axis0)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    positions = centres + np.einsum("nmk,mkj->nmj", uv_path, in_plane)
    return positions, axes
