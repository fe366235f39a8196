"""Contact points of the robot; the surfaces they touch are :mod:`hybrid_impedance.geometry`'s."""

from __future__ import annotations

from dataclasses import dataclass

from ..geometry import FRICTION_VELOCITY, ContactResult, Cylinder, ImplicitSurface, Plane, Sphere, Surface, force_law

__all__ = ["FRICTION_VELOCITY", "ContactPoint", "ContactResult", "Cylinder", "ImplicitSurface", "Plane", "Sphere",
           "Surface", "force_law"]


@dataclass(frozen=True)
class ContactPoint:
    """A point of the robot that can touch surfaces: ``offset`` (3,) [m] in ``frame``.

    ``frame=None`` means the robot's tip frame.
    """

    frame: str | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""

    def label(self) -> str:
        return self.name or (self.frame or "tip")
