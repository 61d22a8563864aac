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

from factors.models import gravity_direction
from magfg.estimators.rig_sensitivity import rig_error_information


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


def rig_error_sigmas(budget, n_epms):
    """σ (P,) of the rig errors ``rig_error_terms`` considers, from an ``ErrorBudget``: per EPM
    position offset (3, m), moment scale (1), axis tilt (2, rad); per Hall axis gain, misalignment
    (rad) and offset (T); accelerometer bias (3, m/s²)."""
    epm = [budget.epm_position] * 3 + [budget.moment_spread] + [budget.epm_axis] * 2
    hall = [budget.hall_gain, budget.hall_misalignment, budget.hall_offset] * 3
    return np.array(epm * n_epms + hall + [budget.accel_bias] * 3)


def rig_error_terms(noise, rotation, position, block, epm_moment, up_world):
    """(H (6, 6), G (6, P)) of ``block`` (a ``magfg.estimators.blocks.Block``) at a pose: its field
    and gravity rows' information Jᵀ W J and their cross term Jᵀ W J_θ with the P rig errors of
    ``rig_error_sigmas`` (field rows: ``magfg.estimators.rig_sensitivity``). Sums over blocks give
    those of their union (``rig_error_covariance``).
    """
    count = 6 * len(epm_moment) + 12  # the length of rig_error_sigmas
    H, G = np.zeros((6, 6)), np.zeros((6, count))
    rotation, position = np.asarray(rotation, dtype=float), np.asarray(position, dtype=float)
    if block.n_configurations:
        field_information, field_cross = rig_error_information(rotation, position, block.epm_position, block.epm_axis,
                                                               epm_moment, 1.0 / noise.field_sigmas(block.mag))
        H += field_information
        G[:, :-3] += field_cross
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
