"""Measurement and process noise of the factor graph, derived from the rig file.

Field noise per axis and sample: σ² = σ_sensor² + (ε·|B|)², with ε² = ε_model² + ε_rig².
σ_sensor is the magnetometer's noise and LSB quantization, plus the error budget's Hall offset
when the rig has no calibration; ε_model the field model's own error (rig.toml [factor_graph]
model_relative_error); ε_rig the calibration's residual (``Rig.calibration_field_relative_error``)
or, without one, what the assumed error budget implies (``budget_relative_error``).

Those errors are fixed for a recording, not independent per sample: more data does not average
them out, it converges to a pose they bias. ``rig_error_covariance`` gives that bias's
covariance (a Schmidt "consider" covariance), which the smoother's and the static batch's
reported covariances include.
"""

from dataclasses import dataclass, fields, replace

import numpy as np

from factors.dipole import summed_field_world
from factors.lie import hat
from factors.models import field_in_sensor, gravity_direction

_TILT_STEP = 1e-4  # rad, central difference of the field with respect to an EPM's axis tilt


@dataclass(frozen=True)
class GraphNoise:
    """Standard deviations used by the factor graph (SI units)."""

    field: float  # T per axis, one magnetometer sample (noise, LSB quantization, uncalibrated offset)
    field_relative: float  # ε: relative error of the modelled field (model and rig), per axis
    gravity: float  # per axis of the unit up direction, one accelerometer sample
    rotation_per_sqrt_second: float  # rad/√s, random-walk process noise
    position_per_sqrt_second: float  # m/√s
    rig_errors: object = None  # ErrorBudget: σ of the rig's fixed unknown errors (None: none considered)
    gravity_norm: float = 9.81  # m/s², |g|

    def field_sigmas(self, mag_sensor):
        """Per-axis σ (k, 3) in T of k field readings: √(σ_sensor² + (ε·|B|)²)."""
        magnitude = np.linalg.norm(mag_sensor, axis=-1, keepdims=True)
        return np.broadcast_to(np.hypot(self.field, self.field_relative * magnitude), np.shape(mag_sensor))


def budget_relative_error(budget, distance):
    """Per-axis σ of (measured − modelled field) / |B| that ``budget``'s errors cause (first order),
    for EPMs ``distance`` m from the sensor.

    Each term is the rms over one axis of the field change it causes, relative to |B|:
    a position offset σ_p per axis moves the source by √3 σ_p and |∇B| ≈ 3|B|/r for a dipole, so
    3 σ_p / r; a tilt σ per axis (of the magnetisation axis, or of the Hall axes) turns the
    field by √2 σ, so √(2/3) σ per axis; a relative moment or Hall-gain σ scales the field,
    s / √3 per axis. Independent terms add in quadrature. (Monte Carlo over the workspace with
    the realistic budget and the exact cylinder: 0.91 % per axis; this formula at 25 cm: 0.84 %.)
    """
    return float(np.sqrt((3.0 * budget.epm_position / distance) ** 2
                         + (2.0 / 3.0) * (budget.epm_axis ** 2 + budget.hall_misalignment ** 2)
                         + (budget.moment_spread ** 2 + budget.hall_gain ** 2) / 3.0))


def typical_distance(rig):
    """m from an EPM's motion plane to the workspace centre: the distance ε_rig is evaluated at."""
    return rig.epm.plane_offset + rig.workspace_side / 2.0


def graph_noise(rig):
    """The factor graph's noise from ``rig`` (see module docstring); process noise from the paper's Qn.

    The paper's Qn (rig.toml [ekf]) is taken as the random-walk variance per second:
    over dt seconds the pose may wander by Qn · dt.
    """
    sensor = np.hypot(rig.magnetometer.noise, rig.magnetometer.lsb / np.sqrt(12.0))
    model = rig.factor_graph.model_relative_error[rig.epm.field_model]
    if rig.calibration_field_relative_error is not None:
        relative = rig.calibration_field_relative_error
    else:
        budget = rig.error_budget(rig.factor_graph.assumed_errors)
        relative = budget_relative_error(budget, typical_distance(rig))
        sensor = np.hypot(sensor, budget.hall_offset)
    considered = _considered_errors(rig, relative)
    accel = np.hypot(rig.imu.accel_noise, rig.imu.accel_lsb / np.sqrt(12.0))
    return GraphNoise(
        field=float(sensor),
        field_relative=float(np.hypot(model, relative)),
        gravity=accel / np.linalg.norm(rig.gravity_world),
        rotation_per_sqrt_second=np.sqrt(rig.ekf.qn_orientation),
        position_per_sqrt_second=np.sqrt(rig.ekf.qn_position),
        rig_errors=considered,
        gravity_norm=float(np.linalg.norm(rig.gravity_world)),
    )


def _considered_errors(rig, relative):
    """The assumed error budget, scaled to a calibration's residual ``relative`` error if the rig has one."""
    budget = rig.error_budget(rig.factor_graph.assumed_errors)
    implied = budget_relative_error(budget, typical_distance(rig))
    if rig.calibration_field_relative_error is None or implied == 0:
        return budget
    scale = relative / implied
    return replace(budget, **{f.name: scale * getattr(budget, f.name) for f in fields(budget) if f.name != "name"})


def _cross(a, b):
    """a × b over the last axis (np.cross's checks cost more than the product on small arrays)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _perpendiculars(axis):
    """Two unit vectors (..., 3) perpendicular to each unit ``axis`` (..., 3) and to each other."""
    helper = np.where(np.abs(axis[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    first = _cross(axis, helper)
    first /= np.linalg.norm(first, axis=-1, keepdims=True)
    return first, _cross(axis, first)


def _rig_error_jacobian(field_model, rotation, position, block, epm_moment):
    """The sensor-frame field's pose Jacobian (k, 3, 6) and its derivatives (k, 3, P) with respect
    to the rig's field errors, in the order of ``rig_error_sigmas``: per EPM position offset (3),
    moment scale (1), axis tilt (2, central differences); Hall gain, misalignment and offset per axis.
    One call of ``field_model`` evaluates each EPM alone at its nominal and four tilted axes."""
    axis = block.epm_axis
    turned = [axis]
    for direction in _perpendiculars(axis):
        turned += [np.cos(_TILT_STEP) * axis + sign * np.sin(_TILT_STEP) * direction for sign in (1.0, -1.0)]
    variants = np.stack(turned, axis=2)[..., None, :]  # (k, m, 5, 1, 3): each EPM alone
    epm_position = np.broadcast_to(block.epm_position[:, :, None, None, :], variants.shape)
    field, gradient = field_model(position, epm_position, variants, epm_moment[:, None, None])  # (k, m, 5, 3[, 3])
    field_sensor = field @ rotation  # Rᵀ B, (k, m, 5, 3)
    k, m = field.shape[:2]
    d_offset = -np.einsum("ji,kmjl->kmil", rotation, gradient[:, :, 0])  # B_j(p − δ): the field moves with the magnet
    d_tilt = (field_sensor[:, :, 1::2] - field_sensor[:, :, 2::2]) / (2.0 * _TILT_STEP)  # (k, m, 2, 3)
    per_epm = np.concatenate([d_offset, field_sensor[:, :, 0, :, None], d_tilt.transpose(0, 1, 3, 2)], axis=-1)
    total = field_sensor[:, :, 0].sum(axis=1)
    # Per Hall axis c: gain (B_c e_c), misalignment (e_c × B: columns of −[B]×), offset (e_c).
    hall = np.stack([total[:, :, None] * np.eye(3), -hat(total), np.broadcast_to(np.eye(3), (k, 3, 3))],
                    axis=-1).reshape(k, 3, 9)
    summed = (field[:, :, 0].sum(axis=1), gradient[:, :, 0].sum(axis=1))
    _, J_pose = field_in_sensor(rotation, position, None, None, None, lambda *_: summed)
    return J_pose, np.concatenate([per_epm.transpose(0, 2, 1, 3).reshape(k, 3, 6 * m), hall], axis=-1)


def rig_error_sigmas(budget, n_epms):
    """σ (P,) of the rig errors ``rig_error_terms`` considers, from an ``ErrorBudget``: per EPM
    position offset (3, m), moment scale (1), axis tilt (2, rad); per Hall axis gain, misalignment
    (rad) and offset (T); accelerometer bias (3, m/s²)."""
    epm = [budget.epm_position] * 3 + [budget.moment_spread] + [budget.epm_axis] * 2
    hall = [budget.hall_gain, budget.hall_misalignment, budget.hall_offset] * 3
    return np.array(epm * n_epms + hall + [budget.accel_bias] * 3)


def rig_error_terms(noise, rotation, position, block, epm_moment, up_world, field_model=summed_field_world):
    """(H (6, 6), G (6, P)) of ``block`` (a ``magfg.estimators.blocks.Block``) at a pose: its field
    and gravity rows' information Jᵀ W J and their cross term Jᵀ W J_θ with the P rig errors of
    ``rig_error_sigmas``. Sums over blocks give those of their union (``rig_error_covariance``).

    The sensitivities are a σ, not a mean: the point dipole (``field_model``'s default, a few %
    from the exact cylinder and far cheaper) is accurate enough for them.
    """
    count = 6 * len(epm_moment) + 12  # the length of rig_error_sigmas
    H, G = np.zeros((6, 6)), np.zeros((6, count))
    rotation, position = np.asarray(rotation, dtype=float), np.asarray(position, dtype=float)
    if block.n_configurations:
        J_pose, J_errors = _rig_error_jacobian(field_model, rotation, position, block, np.asarray(epm_moment, dtype=float))
        weight = 1.0 / noise.field_sigmas(block.mag)
        A = (J_pose * weight[..., None]).reshape(-1, 6)
        H += A.T @ A
        G[:, :-3] += A.T @ (J_errors * weight[..., None]).reshape(-1, count - 3)
    if block.accel_count:
        up, J_up = gravity_direction(rotation, up_world)
        w = np.sqrt(block.accel_count) / noise.gravity
        d_bias = -(np.eye(3) - np.outer(up, up)) / noise.gravity_norm  # residual Rᵀû − (f + b)/|f + b|
        H += w**2 * J_up.T @ J_up
        G[:, -3:] += w**2 * J_up.T @ d_bias
    return H, G


def rig_error_covariance(noise, H, G):
    """(6, 6) covariance, [ω, v] at the pose, of a pose fitted to data with information ``H`` and
    rig-error cross term ``G`` (``rig_error_terms``) that the rig's fixed unknown errors cause.

    First order: the weighted least-squares pose moves by δξ = H⁻¹ Jᵀ W J_θ δθ for rig errors δθ,
    so its covariance is S Σ_θ Sᵀ with S = H⁻¹ G (a Schmidt "consider" covariance). Zero without
    considered errors, or where H is singular (the gate then says unobservable).
    """
    if noise.rig_errors is None:
        return np.zeros((6, 6))
    sigmas = rig_error_sigmas(noise.rig_errors, (G.shape[1] - 12) // 6)
    try:
        S = np.linalg.solve(H, G)
    except np.linalg.LinAlgError:
        return np.zeros((6, 6))
    covariance = (S * sigmas**2) @ S.T
    return covariance if np.all(np.isfinite(covariance)) else np.zeros((6, 6))
