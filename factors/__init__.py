"""Measurement models for magnetic 6-DOF localization, the lowest layer of magfg.

Every model takes a sensor pose T = (R, p), world from sensor, and returns its value
in the sensor frame together with the analytic Jacobian with respect to a right
perturbation T·Exp(ξ), ξ = [ω, v] (GTSAM's Pose3 tangent order). All functions are
numpy-vectorized over leading batch axes (poses × EPM configurations). The EPMs' field
is a point dipole (``factors.dipole``) or the exact field of a solid cylinder
(``factors.cylinder``), chosen with ``make_field_model``.

This package imports nothing from ``magfg``; ``factors.gtsam_factors`` wraps the same
models as ``gtsam.CustomFactor``.
"""

from factors.cylinder import CylinderField, InsideMagnetError, summed_cylinder_field_world
from factors.dipole import SingularFieldError, dipole_field_world, summed_field_world
from factors.field_model import FIELD_MODELS, make_field_model
from factors.lie import hat, so3_exp, so3_log, se3_retract
from factors.models import field_and_norm_in_sensor, field_in_sensor, field_norm, gravity_direction

__all__ = [
    "CylinderField",
    "InsideMagnetError",
    "summed_cylinder_field_world",
    "SingularFieldError",
    "dipole_field_world",
    "summed_field_world",
    "FIELD_MODELS",
    "make_field_model",
    "hat",
    "so3_exp",
    "so3_log",
    "se3_retract",
    "field_and_norm_in_sensor",
    "field_in_sensor",
    "field_norm",
    "gravity_direction",
]
