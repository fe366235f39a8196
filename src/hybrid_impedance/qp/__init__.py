r"""Prioritised QP on q̈: level k minimises ½‖A_k q̈ − b_k‖²_{D_k} + ½ε_k‖q̈‖²_W
while keeping what levels 1..k−1 achieved, under hard box and inequality rows
(joint, velocity and torque limits), with one reusable, warm-started QP per level of a dense backend
(DAQP by default, or ProxSuite's ProxQP; docs/theory.md §9).
"""

from .limits import AccelerationBounds, TorqueLimitRows, joint_acceleration_bounds, torque_limit_rows
from .results import AutoDamping, LevelResult, LevelRows, LevelSpec, SoftenedBound, StackSolution
from .solver import PriorityQP

__all__ = [
    "AccelerationBounds",
    "AutoDamping",
    "LevelResult",
    "LevelRows",
    "LevelSpec",
    "PriorityQP",
    "SoftenedBound",
    "StackSolution",
    "TorqueLimitRows",
    "joint_acceleration_bounds",
    "torque_limit_rows",
]
