"""Robot model layer on Pinocchio.

A constant :class:`RobotModel` (model, tip, limits) and a per-step
:class:`RobotState` holding H, C (Christoffel), g, Jacobians, drifts J̇q̇,
regressors and manipulability at one (q, q̇), each computed once.
"""

from .collision import Closest, CollisionModel, Distances, NearBounds, Obstacle
from .ik import IKError, solve_ik
from .loaders import STANDARD_GRAVITY, load_robot, planar_arm, registered_robots, robots_dir
from .robot import PLANAR_ROWS, SPATIAL_ROWS, RobotModel
from .state import PointKinematics, RobotState, Workspace, skew
from .urdf import JointInfo, MeshInfo, UrdfCheck, check_urdf

__all__ = [
    "PLANAR_ROWS",
    "SPATIAL_ROWS",
    "STANDARD_GRAVITY",
    "Closest",
    "CollisionModel",
    "Distances",
    "IKError",
    "JointInfo",
    "MeshInfo",
    "NearBounds",
    "Obstacle",
    "PointKinematics",
    "RobotModel",
    "RobotState",
    "UrdfCheck",
    "Workspace",
    "check_urdf",
    "load_robot",
    "planar_arm",
    "registered_robots",
    "robots_dir",
    "skew",
    "solve_ik",
]
