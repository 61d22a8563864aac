"""Time alignment of bag streams at the magnetometer's stamps (integer nanoseconds).

A pose stream (an EPM's or the tracker's) is interpolated on SE(3) — the geodesic
T(w) = T₀·Exp(w·Log(T₀⁻¹T₁)), frames world from body — between the poses just before and
after each stamp, when both lie within ``tolerance`` of it (a pose at the very stamp is
taken as it is). An IMU reading is the nearest one within ``tolerance``. Stamps for which a
stream has no such data are reported by mask, so the caller can drop and count them.
"""

import numpy as np

from factors.lie import hat, so3_log, se3_retract

_EYE3 = np.eye(3)


def sort_stream(stamps_ns):
    """(order that sorts ``stamps_ns`` and keeps the first of equal stamps, out-of-order count, duplicate count)."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    out_of_order = int(np.count_nonzero(np.diff(stamps_ns) < 0))
    order = np.argsort(stamps_ns, kind="stable")
    keep = np.ones(len(order), dtype=bool)
    keep[1:] = np.diff(stamps_ns[order]) != 0
    return order[keep], out_of_order, int(np.count_nonzero(~keep))


def nearest(anchor_ns, stamps_ns, tolerance_ns):
    """(index (K,) of the nearest stamp in sorted ``stamps_ns`` to each anchor, mask (K,) of those within tolerance)."""
    if len(stamps_ns) == 0:
        return np.zeros(len(anchor_ns), dtype=int), np.zeros(len(anchor_ns), dtype=bool)
    after = np.clip(np.searchsorted(stamps_ns, anchor_ns), 0, len(stamps_ns) - 1)
    before = np.clip(after - 1, 0, len(stamps_ns) - 1)
    take_before = np.abs(stamps_ns[before] - anchor_ns) < np.abs(stamps_ns[after] - anchor_ns)
    index = np.where(take_before, before, after)
    return index, np.abs(stamps_ns[index] - anchor_ns) <= tolerance_ns


def bracket(anchor_ns, stamps_ns, tolerance_ns):
    """(i0, i1, w, ok): each anchor between poses i0 and i1 at fraction w in [0, 1); ok where both lie within tolerance."""
    k = len(anchor_ns)
    if len(stamps_ns) == 0:
        return np.zeros(k, dtype=int), np.zeros(k, dtype=int), np.zeros(k), np.zeros(k, dtype=bool)
    i1 = np.searchsorted(stamps_ns, anchor_ns, side="left")
    inside = i1 < len(stamps_ns)
    i1c = np.minimum(i1, len(stamps_ns) - 1)
    exact = inside & (stamps_ns[i1c] == anchor_ns)
    i0 = np.where(exact, i1c, np.maximum(i1c - 1, 0))
    span = (stamps_ns[i1c] - stamps_ns[i0]).astype(float)
    w = np.where(exact | (span == 0), 0.0, (anchor_ns - stamps_ns[i0]) / np.where(span == 0, 1.0, span))
    near = ((anchor_ns - stamps_ns[i0]) <= tolerance_ns) & ((stamps_ns[i1c] - anchor_ns) <= tolerance_ns)
    ok = exact | (inside & (i1 > 0) & near)
    return i0, i1c, w, ok


def _left_jacobian_inverse(w):
    """J_l(ω)⁻¹ (..., 3, 3) of SO(3), safe at ω → 0."""
    theta = np.linalg.norm(w, axis=-1)
    W = hat(w)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    coefficient = np.where(small, 1.0 / 12.0, 1.0 / t**2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    return _EYE3 - 0.5 * W + coefficient[..., None, None] * (W @ W)


def interpolate_se3(rotation, position, i0, i1, w):
    """Poses (R (K, 3, 3), p (K, 3)) at fraction w between poses i0 and i1 of (R (N, 3, 3), p (N, 3)), on SE(3)."""
    R0, R1, p0, p1 = rotation[i0], rotation[i1], position[i0], position[i1]
    R0t = np.swapaxes(R0, -1, -2)
    omega = so3_log(R0t @ R1)
    v = (_left_jacobian_inverse(omega) @ (R0t @ (p1 - p0)[..., None]))[..., 0]
    xi = w[:, None] * np.concatenate([omega, v], axis=-1)
    return se3_retract(R0, p0, xi)
