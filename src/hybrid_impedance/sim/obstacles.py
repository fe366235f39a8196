"""How a log describes the :class:`~hybrid_impedance.Obstacle` objects of a run, and records their poses.

A run's obstacles are not physical (the robot touches only its contact surfaces); the simulator logs them so that
views can draw them and metrics can measure clearances, also from a saved log without the objects:

* ``log.meta["obstacles"]``: one dict per obstacle, in the order given to the simulator. A sphere
  :class:`~hybrid_impedance.sim.Surface` keeps its description (``"type": "Sphere"``, centre, radius, velocity); an
  :class:`~hybrid_impedance.Obstacle` is :func:`describe_obstacle`'s dict (``"type": "Obstacle"``).
* ``log.extras["obstacle_pose:<name>"]`` (:func:`pose_series_key`): (T, 7) pose of each ``Obstacle`` at every
  logged step, world frame: position [m] then unit quaternion (x, y, z, w) (:func:`pose_vector`,
  :func:`pose_matrix`); a sphere surface's centre stays ``log.extras["obstacle<j>_center"]`` (T, 3).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import InvalidParameter
from ..model.collision import Obstacle

try:
    import coal
except ImportError:  # pragma: no cover - older pinocchio ships hppfcl
    import hppfcl as coal  # type: ignore[no-redef]

__all__ = ["POSE_SERIES_PREFIX", "describe_obstacle", "describe_shape", "pose_matrix", "pose_series_key",
           "pose_vector"]

#: Prefix of the ``log.extras`` key of an obstacle's pose series (then its name).
POSE_SERIES_PREFIX = "obstacle_pose:"


#: The shapes along z with a radius and a ``halfLength``.
_AXIAL = (coal.Capsule, coal.Cylinder, coal.Cone)


def pose_series_key(name: str) -> str:
    """The ``log.extras`` key of the pose series of the obstacle ``name``: ``"obstacle_pose:<name>"``."""
    return f"{POSE_SERIES_PREFIX}{name}"


def pose_vector(M: pin.SE3) -> np.ndarray:
    """(7,) = position (3,) [m] and unit quaternion (x, y, z, w) of the pose ``M`` (pinocchio's XYZQUAT)."""
    return np.asarray(pin.SE3ToXYZQUAT(M), dtype=float).reshape(7)


def pose_matrix(x: object) -> np.ndarray:
    """(4, 4) homogeneous transform of a (7,) pose (position [m], quaternion x, y, z, w; normalised here).

    Raises:
        InvalidParameter: not 7 finite numbers, or a zero quaternion.
    """
    arr = np.asarray(x, dtype=float).reshape(-1)
    if arr.shape != (7,) or not np.all(np.isfinite(arr)) or not np.linalg.norm(arr[3:]) > 0:
        raise InvalidParameter("pose", arr.tolist(), "7 finite numbers: position, quaternion (x, y, z, w) != 0")
    qx, qy, qz, qw = arr[3:] / np.linalg.norm(arr[3:])
    T = np.eye(4)
    T[:3, :3] = pin.Quaternion(qw, qx, qy, qz).toRotationMatrix()
    T[:3, 3] = arr[:3]
    return T


def describe_shape(shape: Any) -> dict[str, Any]:
    """A coal shape as plain numbers (lengths in metres, in the shape's own frame):

    ``{"shape": "Sphere", "radius"}``, ``{"shape": "Box", "sides": [x, y, z]}`` (coal's ``halfSide`` × 2),
    ``{"shape": "Capsule" | "Cylinder" | "Cone", "radius", "length"}`` (along z, coal's ``halfLength`` × 2; a
    cone's apex at +length/2), ``{"shape": "Ellipsoid", "radii": [a, b, c]}``, ``{"shape": "Halfspace", "normal":
    [nx, ny, nz], "offset": d}`` (the solid is n·x ≤ d), ``{"shape": "Convex", "points": (N, 3), "faces": (M, 3)}``
    (vertex indices of its triangles; ``faces`` absent where coal exposes none). A non-zero swept-sphere radius
    (coal's inflation) is given as ``"swept_sphere_radius"``.

    Raises:
        InvalidParameter: not one of the shapes of :data:`~hybrid_impedance.model.collision.SHAPES`.
    """
    if isinstance(shape, coal.Sphere):
        out: dict[str, Any] = {"shape": "Sphere", "radius": float(shape.radius)}
    elif isinstance(shape, coal.Box):
        out = {"shape": "Box", "sides": (2.0 * np.asarray(shape.halfSide, dtype=float)).tolist()}
    elif isinstance(shape, _AXIAL):
        kind = next(c.__name__ for c in _AXIAL if isinstance(shape, c))
        out = {"shape": kind, "radius": float(shape.radius), "length": 2.0 * float(shape.halfLength)}
    elif isinstance(shape, coal.Ellipsoid):
        out = {"shape": "Ellipsoid", "radii": np.asarray(shape.radii, dtype=float).tolist()}
    elif isinstance(shape, coal.Halfspace):
        out = {"shape": "Halfspace", "normal": np.asarray(shape.n, dtype=float).tolist(), "offset": float(shape.d)}
    elif isinstance(shape, coal.ConvexBase):
        out = {"shape": "Convex", "points": np.asarray(shape.points(), dtype=float).reshape(-1, 3).tolist()}
        faces = _faces(shape)
        if faces is not None:
            out["faces"] = faces
    else:
        raise InvalidParameter("shape", type(shape).__name__, "a convex coal shape (model.collision.SHAPES)")
    swept = float(shape.getSweptSphereRadius())
    if swept:
        out["swept_sphere_radius"] = swept
    return out


def _faces(shape: Any) -> list[list[int]] | None:
    """The triangles of a coal convex (its polygons, fanned into triangles), or None if it exposes none."""
    n = int(getattr(shape, "num_polygons", 0) or 0)
    polygons = getattr(shape, "polygons", None)
    if n == 0 or not callable(polygons):
        return None
    faces: list[list[int]] = []
    for i in range(n):
        poly = polygons(i)
        idx = [int(poly[k]) for k in range(int(poly.size()))]
        faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return faces or None


def describe_obstacle(obstacle: Obstacle) -> dict[str, Any]:
    """The ``log.meta["obstacles"]`` entry of an :class:`~hybrid_impedance.Obstacle`: ``{"type": "Obstacle",
    "name", "moving", "pose": (7,) at t = 0 (:func:`pose_vector`), "series": its pose series' key
    (:func:`pose_series_key`), **describe_shape(shape)}``."""
    M, _, _ = obstacle.at(0.0)
    return {"type": "Obstacle", "name": obstacle.name, "moving": obstacle.moving,
            "pose": pose_vector(M).tolist(), "series": pose_series_key(obstacle.name),
            **describe_shape(obstacle.shape)}
