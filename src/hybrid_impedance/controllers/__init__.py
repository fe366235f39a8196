"""Controllers: each maps (t, q, q̇, measured forces) to joint torques.

Protocol ``compute(t, q, v, f_meas) -> tau``, ``reset()``, ``last``; baselines
(gravity compensation, joint PD) and the hybrid impedance controllers of
``docs/theory.md §4–§7``.
"""

from ..tasks.stack import Limits, TaskStack
from .adaptive import AdaptiveAHIC, EstimateBounds, project_consistent
from .ahic import AHIC
from .base import Controller, ControllerBase, ControlStep, DiagnosticsLayout, Safety, as_force_array
from .baselines import GravityCompensation, JointPD
from .exhic import ContactSwitch, ExHIC, ExHICGains, SensedNormal
from .self_motion import AHICSelfMotion, JointReference, References

__all__ = [
    "AHIC",
    "AHICSelfMotion",
    "AdaptiveAHIC",
    "ContactSwitch",
    "ControlStep",
    "Controller",
    "ControllerBase",
    "DiagnosticsLayout",
    "EstimateBounds",
    "ExHIC",
    "ExHICGains",
    "GravityCompensation",
    "JointPD",
    "JointReference",
    "Limits",
    "References",
    "Safety",
    "SensedNormal",
    "TaskStack",
    "as_force_array",
    "project_consistent",
]
