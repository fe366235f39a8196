"""Simulation: compliant contacts, force sensor, semi-implicit integrator, logs.

Semi-implicit Euler on Pinocchio's ABA with unilateral spring–damper
contacts at the tip and declared link points; the controller runs at its own
rate with zero-order hold (``docs/theory.md §8``).
"""

from .contacts import ContactPoint, ContactResult, Cylinder, ImplicitSurface, Plane, Sphere, Surface
from .log import LOG_FORMAT_VERSION, Log, LogRecorder
from .sensor import ForceSensor
from .simulator import STEP_SAFETY, Simulator, StepEstimate

__all__ = [
    "LOG_FORMAT_VERSION",
    "STEP_SAFETY",
    "ContactPoint",
    "ContactResult",
    "Cylinder",
    "ForceSensor",
    "ImplicitSurface",
    "Log",
    "LogRecorder",
    "Plane",
    "Simulator",
    "Sphere",
    "StepEstimate",
    "Surface",
]
