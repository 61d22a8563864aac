"""The measurement models as ``gtsam.CustomFactor``s on one Pose3 (world from sensor).

Errors are prediction − measurement, in the sensor frame; Jacobians come from
``factors.models`` and are with respect to GTSAM's Pose3 tangent [ω, v] (right
perturbation), exactly the convention of those models. GTSAM 4.3 crashes or silently
accepts a Jacobian of the wrong shape, so every Jacobian passes ``_fill_jacobian``,
which checks shape and finiteness before handing it over.

- ``field_factor``: one EPM configuration, 3 rows (T).
- ``field_norm_factor``: one EPM configuration, 1 row (T); position only.
- ``stacked_block_factor``: all n configurations of a block in one vectorized callback,
  rows [norm_1 … norm_n (optional), field_1 … field_n]; it linearizes identically to the
  per-configuration factors (with Gaussian noise) at about 1/n of the Python overhead.
- ``calibrated_block_factor``: the stacked block's field rows on three keys — the pose, the
  Hall offset (Vector3, T, sensor frame) and the EPMs' moment scales (Vector m) — for a
  smoother that calibrates the rig as it goes.
- ``gravity_factor``: the unit up direction, 3 rows (dimensionless).

The magnetic factors take ``field_model``, the EPMs' world-frame field model
(``factors.field_model``; default: the point dipole).

Each factor remembers its last linearization (``LastLinearization``): GTSAM's fixed-lag smoother
re-linearizes every factor of a small window at each update (iSAM2 takes a batch step when most
variables are affected, as on a short chain), mostly at points that did not change, and a factor
asked again at the same point returns the same numbers without recomputing them.
"""

import math

import gtsam
import numpy as np

from factors.dipole import summed_field_world
from factors.models import calibrated_field_in_sensor, field_and_norm_in_sensor, field_in_sensor, field_norm, gravity_direction


def _fill_jacobian(H, J, rows, columns=6, index=0):
    """Hand a (rows, columns) Jacobian of key ``index`` to GTSAM after checking it; refuse anything else."""
    J = np.ascontiguousarray(J, dtype=float)
    if J.shape != (rows, columns):
        raise ValueError(f"factor Jacobian has shape {J.shape}, expected ({rows}, {columns})")
    if not math.isfinite(J.sum()):  # a NaN or an infinity anywhere makes the sum non-finite
        raise ValueError("factor Jacobian is not finite")
    H[index] = J


class LastLinearization:
    """A factor's last linearization point (a flat array of its keys' values) and its rows."""

    __slots__ = ("point", "rows")

    def __init__(self):
        self.point, self.rows = None, None

    def at(self, point, compute):
        """The rows at ``point``: the stored ones if it is exactly the last point, else ``compute()``'s, stored."""
        if self.point is None or not np.array_equal(point, self.point):
            self.point, self.rows = point, compute()
        return self.rows


def pose_point(pose):
    """(R (3, 3), p (3,), the pose as a flat array for ``LastLinearization``) of a gtsam Pose3."""
    R, p = pose.rotation().matrix(), np.asarray(pose.translation(), dtype=float)
    return R, p, np.concatenate([R.ravel(), p])


def noise_model(sigmas, robust=None, robust_threshold=1.345):
    """Diagonal Gaussian noise with ``sigmas`` (per row), optionally under a robust loss.

    robust: None, "huber" or "cauchy"; the threshold is in whitened units (σ).
    """
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
    if robust is None:
        return base
    estimators = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}
    if robust not in estimators:
        raise ValueError(f"unknown robust loss {robust!r}; choose huber or cauchy")
    return gtsam.noiseModel.Robust.Create(estimators[robust].Create(robust_threshold), base)


def _frozen(*arrays):
    """Private float copies of the arrays a factor closes over, so callers may reuse theirs."""
    return tuple(np.array(a, dtype=float) for a in arrays)


def field_factor(key, mag_sensor, epm_position, epm_axis, epm_moment, noise, field_model=summed_field_world):
    """Field of m EPMs in one configuration: mag_sensor (3,) T; epm_position (m, 3) m and
    epm_axis (m, 3), world; epm_moment (m,) A·m²."""
    measured = np.asarray(mag_sensor, dtype=float).copy()
    epm = _frozen(epm_position, epm_axis, epm_moment)
    last = LastLinearization()

    def linearized(R, p):
        predicted, J = field_in_sensor(R, p, *epm, field_model)
        return predicted - measured, J

    def error(this, values, H):
        R, p, point = pose_point(values.atPose3(this.keys()[0]))
        residual, J = last.at(point, lambda: linearized(R, p))
        if H is not None:
            _fill_jacobian(H, J, 3)
        return residual

    return gtsam.CustomFactor(noise, [key], error)


def field_norm_factor(key, norm_measured, epm_position, epm_axis, epm_moment, noise, field_model=summed_field_world):
    """|B| of one configuration, norm_measured in T; EPM arrays as in ``field_factor``."""
    measured = float(norm_measured)
    epm = _frozen(epm_position, epm_axis, epm_moment)
    last = LastLinearization()

    def linearized(R, p):
        predicted, J = field_norm(R, p, *epm, field_model)
        return np.array([predicted - measured]), J

    def error(this, values, H):
        R, p, point = pose_point(values.atPose3(this.keys()[0]))
        residual, J = last.at(point, lambda: linearized(R, p))
        if H is not None:
            _fill_jacobian(H, J, 1)
        return residual

    return gtsam.CustomFactor(noise, [key], error)


def stacked_block_rows(n, with_norm):
    """Number of rows of a stacked block factor."""
    return 4 * n if with_norm else 3 * n


def stacked_block_factor(key, mag_sensor, epm_position, epm_axis, epm_moment, noise, with_norm,
                         field_model=summed_field_world):
    """All n configurations of a block: mag_sensor (n, 3) T, epm_position and epm_axis
    (n, m, 3) world, epm_moment (m,). Rows: norms (if ``with_norm``) then fields."""
    measured_field = np.asarray(mag_sensor, dtype=float).copy()
    measured_norm = np.linalg.norm(measured_field, axis=-1)
    epm = _frozen(epm_position, epm_axis, epm_moment)
    n = len(measured_field)
    rows = stacked_block_rows(n, with_norm)
    last = LastLinearization()

    def linearized(R, p):
        if with_norm:
            field, J_field, norm, J_norm = field_and_norm_in_sensor(R, p, *epm, field_model)
            residual = np.concatenate([norm - measured_norm, (field - measured_field).ravel()])
            return residual, np.concatenate([J_norm.reshape(n, 6), J_field.reshape(3 * n, 6)])
        field, J_field = field_in_sensor(R, p, *epm, field_model)
        return (field - measured_field).ravel(), J_field.reshape(3 * n, 6)

    def error(this, values, H):
        R, p, point = pose_point(values.atPose3(this.keys()[0]))
        residual, J = last.at(point, lambda: linearized(R, p))
        if H is not None:
            _fill_jacobian(H, J, rows)
        return residual

    return gtsam.CustomFactor(noise, [key], error)


def calibrated_block_factor(pose_key, offset_key, scale_key, mag_sensor, epm_position, epm_axis, epm_moment, noise,
                            field_model=summed_field_world):
    """All n configurations of a block against Rᵀ Σ_j s_j B_j(p) + o (``calibrated_field_in_sensor``):
    mag_sensor (n, 3) T, epm_position and epm_axis (n, m, 3) world, epm_moment (m,) the reported
    moments. Keys: Pose3, Hall offset o (Vector3, T, sensor frame), moment scales s (Vector m).
    3n rows, fields only."""
    measured = np.asarray(mag_sensor, dtype=float).copy()
    epm = _frozen(epm_position, epm_axis, epm_moment)
    n, m = len(measured), len(epm[2])
    offset_jacobian = np.tile(np.eye(3), (n, 1))  # constant: d(reading)/d(offset) = I for every configuration
    last = LastLinearization()

    def linearized(R, p, offset, scale):
        field, J_pose, _, J_scale = calibrated_field_in_sensor(R, p, *epm, scale, offset, field_model)
        return (field - measured).ravel(), (J_pose.reshape(3 * n, 6), J_scale.reshape(3 * n, m))

    def error(this, values, H):
        keys = this.keys()
        R, p, pose = pose_point(values.atPose3(keys[0]))
        offset, scale = values.atVector(keys[1]), values.atVector(keys[2])
        if offset.shape != (3,) or scale.shape != (m,):
            raise ValueError(f"calibration values have shapes {offset.shape} and {scale.shape}, expected (3,) and ({m},)")
        point = np.concatenate([pose, offset, scale])
        residual, jacobians = last.at(point, lambda: linearized(R, p, offset, scale))
        if H is not None:
            _fill_jacobian(H, jacobians[0], 3 * n)
            H[1] = offset_jacobian
            _fill_jacobian(H, jacobians[1], 3 * n, m, index=2)
        return residual

    return gtsam.CustomFactor(noise, [pose_key, offset_key, scale_key], error)


def _up_rows(R, up_world, measured):
    predicted, J = gravity_direction(R, up_world)
    return predicted - measured, J


def gravity_factor(key, up_measured_sensor, up_world, noise):
    """Unit up direction measured in the sensor frame (accel / |accel|) against Rᵀ û."""
    measured = np.asarray(up_measured_sensor, dtype=float).copy()
    up_world = np.asarray(up_world, dtype=float).copy()

    last = LastLinearization()

    def error(this, values, H):
        R, _, point = pose_point(values.atPose3(this.keys()[0]))
        residual, J = last.at(point, lambda: _up_rows(R, up_world, measured))
        if H is not None:
            _fill_jacobian(H, J, 3)
        return residual

    return gtsam.CustomFactor(noise, [key], error)
