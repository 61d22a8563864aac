"""Active sensing: EPM configurations chosen for the information they give about the pose.

``information``: the pose information HᵀWH of EPM configurations from the factors' analytic
Jacobians and the D-optimal gain log det(Λ0 + Λ) − log det(Λ0). ``arms``: the arms' reachable
set (motion planes, half-sides, speed and acceleration limits from the rig file) and
limit-respecting rollouts. ``actuation``: the optional constraint that the field at the
estimated robot position stays within a tolerance of a commanded field (null-space motion of
the redundant DOFs). ``planner``: the receding-horizon planner that picks the next block's
path among thousands of candidates at once.

Import order: above ``magfg.estimators``, below ``magfg.sim`` (uses factors, core, estimators).
"""

from magfg.planning.actuation import ActuationConstraint
from magfg.planning.arms import ArmLimits, ArmState
from magfg.planning.information import (InformationWeights, field_information, gravity_information, log_det_gain,
                                       pose_information)
from magfg.planning.planner import BlockPlan, BlockPlanner, PlannerSettings

__all__ = ["ActuationConstraint", "ArmLimits", "ArmState", "InformationWeights", "field_information", "gravity_information",
           "log_det_gain", "pose_information",
           "BlockPlan", "BlockPlanner", "PlannerSettings"]
