r"""Tasks: coordinates z(q) with Jacobian, drift, target and activation, stacked in priority levels.

Each active task contributes rows :math:`J_c \ddot q = \ddot z_t - \dot J_c \dot q`
to one level of the prioritised QP (docs/theory.md §5, §9). Subclass
:class:`Task` (``kinematics`` and ``target``) to add your own.
"""

from .additional import (
    CollisionTask,
    CompatibilityTask,
    ContactForceTask,
    GradientTask,
    JointLimitTask,
    ManipulabilityTask,
    ObstacleTask,
    PostureTask,
    Segment,
    chain_segments,
    closest_point_on_segment,
    plane_frame,
)
from .base import Task, TaskContext, TaskKinematics, TaskRows, trusted_context, trusted_kinematics
from .hybrid import TASK_ROWS, HybridTask, contact_frame
from .stack import DEFAULT_LIMITS, Limits, TaskStack

# the library's tasks whose kinematics and targets have the right shapes by construction
Task._trusted_types = frozenset({HybridTask, JointLimitTask, PostureTask})

__all__ = [
    "DEFAULT_LIMITS",
    "TASK_ROWS",
    "CollisionTask",
    "CompatibilityTask",
    "ContactForceTask",
    "GradientTask",
    "HybridTask",
    "JointLimitTask",
    "Limits",
    "ManipulabilityTask",
    "ObstacleTask",
    "PostureTask",
    "Segment",
    "Task",
    "TaskContext",
    "TaskKinematics",
    "TaskRows",
    "TaskStack",
    "chain_segments",
    "closest_point_on_segment",
    "contact_frame",
    "plane_frame",
    "trusted_context",
    "trusted_kinematics",
]
