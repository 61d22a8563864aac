"""The actuation constraint: the field at the estimated robot position stays near a commanded field.

While the magnets actuate the robot, only the arms' redundant degrees of freedom are free for
sensing. ``ActuationConstraint`` holds the commanded field (world frame, T) and the tolerances
(angle, relative magnitude). ``steer`` projects a rollout's target rates onto the null space of
the field's Jacobian with respect to the arms' rates (in-plane velocity and angular velocity of
every EPM, each scaled by its limit) and adds a feedback term that pulls the field back to the
command. The Jacobian uses the point dipole for the axis rates (exact for the dipole; the
cylinder's field is within a few % of it out here) and the rig's field model for the rest; the
tolerance is always checked with the rig's field model.
"""

from dataclasses import dataclass

import numpy as np

from factors.dipole import MU0_OVER_4PI
from factors.lie import hat
from factors.models import per_epm_fields

FEEDBACK_TIME = 0.1  # s: the field error is corrected at this time constant
DAMPING = 1e-6  # relative damping of the pseudo-inverse (J Jᵀ + λ tr(J Jᵀ)/3 I)⁻¹


@dataclass(frozen=True)
class ActuationConstraint:
    """Field (3,) T, world frame, commanded at the robot (or (..., 3): one per problem of a batched planner);
    within ``angle`` rad and ``magnitude`` relative."""

    field: np.ndarray
    angle: float = np.radians(5.0)
    magnitude: float = 0.05

    def __post_init__(self):
        field = np.asarray(self.field, dtype=float)
        if field.ndim < 1 or field.shape[-1] != 3 or not np.all(np.isfinite(field)) or not np.all(np.linalg.norm(field, axis=-1) > 0):
            raise ValueError(f"a commanded field must be 3 finite numbers (T), not all zero, got {self.field!r}")
        if not (0 < self.angle < np.pi and 0 < self.magnitude < 1):
            raise ValueError(f"tolerances must be 0 < angle < π rad and 0 < magnitude < 1, got {self.angle}, {self.magnitude}")
        object.__setattr__(self, "field", field)

    def command(self, extra=0):
        """The commanded field with ``extra`` axes inserted before the vector axis (batch, 1, …, 1, 3)."""
        return self.field.reshape(self.field.shape[:-1] + (1,) * extra + (3,))

    def errors(self, field_world, extra=0):
        """Angle (...,) rad and relative magnitude error (...,) of fields (batch, ``extra`` axes, 3) T
        against the command."""
        command = self.command(extra)
        norm, target = np.linalg.norm(field_world, axis=-1), np.linalg.norm(command, axis=-1)
        cos = np.sum(field_world * command, axis=-1) / np.maximum(norm * target, 1e-300)
        return np.arccos(np.clip(cos, -1.0, 1.0)), np.abs(norm / target - 1.0)

    def violation(self, field_world, extra=0):
        """max(angle / tolerance, magnitude error / tolerance) (...,): ≤ 1 where the constraint holds."""
        angle, magnitude = self.errors(field_world, extra)
        return np.maximum(angle / self.angle, magnitude / self.magnitude)

    def steer(self, limits, robot_position, epm_moment, field_model):
        """A ``rollout`` steer: target rates projected onto the field's null space at ``robot_position``
        (..., 3) m, world, broadcast against the rollout's leading axes (e.g. (P, 1, 3) for (P, C)
        candidates), plus feedback to the command."""
        p = np.asarray(robot_position, dtype=float)
        moment = np.asarray(epm_moment, dtype=float)
        scale_v, scale_w = limits.max_speed, limits.max_angular_speed
        m = limits.n_epms

        def steer(k, uv, axis, v_target, w_target):
            centres = limits.world(uv)
            fields, gradients = per_epm_fields(p, centres, axis, moment, field_model)  # (..., m, 3), (..., m, 3, 3)
            r = p[..., None, :] - centres
            d2 = np.einsum("...i,...i->...", r, r)
            rr = np.einsum("...i,...j->...ij", r, r) / d2[..., None, None]
            dipole = (MU0_OVER_4PI * moment / d2**1.5)[..., None, None] * (3.0 * rr - np.eye(3))  # B_j = M_j a_j
            J_uv = -gradients @ np.swapaxes(limits.in_plane, -1, -2) * scale_v  # (..., m, 3, 2)
            J_w = -dipole @ hat(axis) * scale_w  # ȧ = ω × a: (..., m, 3, 3)
            J = np.concatenate([J_uv, J_w], axis=-1)  # (..., m, 3, 5)
            J = np.moveaxis(J, -3, -2).reshape(J.shape[:-3] + (3, 5 * m))
            q_target = np.concatenate([v_target / scale_v, w_target / scale_w], axis=-1).reshape(J.shape[:-2] + (5 * m,))
            error = self.command(1) - fields.sum(axis=-2)  # (..., C, 3)
            JJt = J @ np.swapaxes(J, -1, -2)
            damping = DAMPING * np.trace(JJt, axis1=-2, axis2=-1)[..., None, None] / 3.0 * np.eye(3)
            want = error / FEEDBACK_TIME - np.einsum("...ij,...j->...i", J, q_target)
            q = q_target + np.einsum("...ji,...j->...i", J, np.linalg.solve(JJt + damping, want[..., None])[..., 0])
            q = q.reshape(q.shape[:-1] + (m, 5))
            return q[..., :2] * scale_v, q[..., 2:] * scale_w

        return steer

    @staticmethod
    def field_at(robot_position, epm_position, epm_axis, epm_moment, field_model):
        """Summed field (..., N, 3) T, world, of configurations (..., N, m, 3) at ``robot_position`` m,
        world, broadcast against their leading axes (..., N, 3)."""
        return field_model(np.asarray(robot_position, dtype=float), epm_position, epm_axis, epm_moment)[0]
