"""A rig's calibration: how the true EPM states and sensor physics differ from what is reported.

The same parameters describe a simulated rig's hidden errors (``magfg.sim.sensor_model.draw_errors``,
stored with the recording's truth), a calibration's estimate of them (``magfg calibrate
--rig-session``, stored in the rig file's [calibration]) and what the estimators undo before
any factor sees a sample (``corrected_sample``). Conventions, per EPM j and the one sensor:

    true EPM centre   = reported centre + epm_position[j]           (m, world)
    true EPM axis     = epm_axis_rotation[j] @ reported axis        (world)
    true moment       = moment_scale[j] × reported moment           (A·m²)
    raw Hall reading  = hall_matrix @ B_sensor + hall_offset        (T, sensor frame)
    raw accelerometer = specific force + accel_bias                 (m/s², sensor frame)
"""

from dataclasses import dataclass, replace

import numpy as np

FIELDS = ("epm_position", "epm_axis_rotation", "moment_scale", "hall_matrix", "hall_offset", "accel_bias")


@dataclass(frozen=True)
class RigCalibration:
    """The parameters above: epm_position (m, 3) m, epm_axis_rotation (m, 3, 3),
    moment_scale (m,), hall_matrix (3, 3), hall_offset (3,) T, accel_bias (3,) m/s²."""

    epm_position: np.ndarray
    epm_axis_rotation: np.ndarray
    moment_scale: np.ndarray
    hall_matrix: np.ndarray
    hall_offset: np.ndarray
    accel_bias: np.ndarray

    def __post_init__(self):
        m = len(np.atleast_1d(self.moment_scale))
        shapes = {"epm_position": (m, 3), "epm_axis_rotation": (m, 3, 3), "moment_scale": (m,),
                  "hall_matrix": (3, 3), "hall_offset": (3,), "accel_bias": (3,)}
        for name, shape in shapes.items():
            value = np.array(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"rig calibration: {name} has shape {value.shape}, expected {shape} for {m} EPM(s)")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"rig calibration: {name} is not finite")
            object.__setattr__(self, name, value)
        if np.any(self.moment_scale <= 0):
            raise ValueError(f"rig calibration: moment_scale must be positive, got {self.moment_scale}")
        if abs(np.linalg.det(self.hall_matrix)) < 1e-6:
            raise ValueError("rig calibration: hall_matrix is singular")

    @property
    def n_epms(self):
        return len(self.moment_scale)

    @classmethod
    def identity(cls, n_epms):
        """No correction for ``n_epms`` EPMs: the rig is exactly as reported."""
        return cls(np.zeros((n_epms, 3)), np.broadcast_to(np.eye(3), (n_epms, 3, 3)), np.ones(n_epms),
                   np.eye(3), np.zeros(3), np.zeros(3))

    def check_epms(self, n_epms):
        """Refuse a calibration made for another number of EPMs."""
        if n_epms != self.n_epms:
            raise ValueError(f"the rig calibration is for {self.n_epms} EPM(s), the data have {n_epms}")

    def true_epm_states(self, epm_position, epm_axis):
        """True EPM centres (..., m, 3) m and axes (..., m, 3) from reported ones, world frame."""
        return (np.asarray(epm_position) + self.epm_position,
                np.einsum("mij,...mj->...mi", self.epm_axis_rotation, epm_axis))

    def true_moments(self, epm_moment):
        """True moments (m,) A·m² from reported ones."""
        return np.asarray(epm_moment, dtype=float) * self.moment_scale

    def field_from_reading(self, mag_raw):
        """B_sensor (..., 3) T from raw Hall readings: hall_matrix⁻¹ (raw − offset)."""
        return np.linalg.solve(self.hall_matrix, (np.asarray(mag_raw) - self.hall_offset)[..., None])[..., 0]

    def specific_force_from_reading(self, accel_raw):
        """Specific force (..., 3) m/s² from raw accelerometer readings."""
        return np.asarray(accel_raw) - self.accel_bias

    def corrected_sample(self, sample):
        """A ``magfg.core.sample.Sample`` as the calibrated rig sees it (moments: ``true_moments``)."""
        position, axis = self.true_epm_states(sample.epm_position, sample.epm_axis)
        return replace(sample, epm_position=position, epm_axis=axis,
                       mag=self.field_from_reading(sample.mag), accel=self.specific_force_from_reading(sample.accel))
