r"""Surfaces the robot touches: planes and spheres (circles for planar arms), possibly moving.

Below both the tasks and the controllers (which read a surface's geometry and normal) and the
simulator (which applies its contact law); ``hybrid_impedance.sim`` re-exports them.

Contact model (``docs/theory.md §8``): penetration δ ≥ 0 along the outward
normal n (pointing to the free side), unilateral spring–damper normal force
:math:`f_n = \max(0, K_s \delta + D_s \dot\delta)` that never pulls, optional
regularised Coulomb friction. The force the robot exerts on the surface is
:math:`F = -f_n n + F_t` (world frame) — the library's sign convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ._validation import as_vector, positive
from .errors import DimensionError, InvalidParameter

__all__ = ["FRICTION_VELOCITY", "ContactResult", "Plane", "Sphere", "Surface", "force_law"]

#: Regularisation velocity of Coulomb friction [m/s].
FRICTION_VELOCITY = 1e-3


def _vec3(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == 2:  # planar: z = 0
        arr = np.array([arr[0], arr[1], 0.0])
    if arr.shape != (3,):
        raise DimensionError(name, "(3,) or (2,) for planar arms", arr.shape)
    return as_vector(name, arr, 3)


@njit(cache=True, nogil=True)
def force_law(stiffness, damping, friction, delta, n, rel):
    r"""Normal force f_n ≥ 0 [N] and force F (3,) [N] on the surface at penetration δ > 0 [m] along the
    outward unit normal n (3,), relative velocity ``rel`` (3,) [m/s] of the point w.r.t. the surface
    (docs/theory.md §8.1): :math:`f_n = \max(0, K\delta - D\,n^T\dot x)`,
    :math:`F = -f_n n + \mu f_n v_t/\sqrt{|v_t|^2 + v_\epsilon^2}` with v_t the tangential part of ``rel``.

    The one definition of the force law (compiled): :meth:`Surface.contact` and the simulator's
    loops, the compiled planes-only path included, call it.
    """
    ndr = n[0] * rel[0] + n[1] * rel[1] + n[2] * rel[2]
    fn = max(0.0, stiffness * delta + damping * -ndr)
    F = np.empty(3)
    for a in range(3):
        F[a] = -fn * n[a]
    if friction > 0.0 and fn > 0.0:
        vt = np.empty(3)
        for a in range(3):
            vt[a] = rel[a] - ndr * n[a]
        den = math.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + vt[2] * vt[2] + FRICTION_VELOCITY**2)
        for a in range(3):
            F[a] = F[a] + friction * fn * vt[a] / den
    return fn, F


@dataclass(frozen=True)
class ContactResult:
    """Contact of one point with one surface at one instant.

    Attributes:
        penetration: δ ≥ 0 [m] (0 when not in contact).
        normal: (3,) outward unit normal of the surface at the contact (world).
        normal_force: f_n ≥ 0 [N].
        force: (3,) force the robot exerts on the surface (world) [N].
    """

    penetration: float
    normal: np.ndarray
    normal_force: float
    force: np.ndarray


@dataclass(frozen=True, eq=False, kw_only=True)
class Surface:
    """Common settings of compliant surfaces.

    Attributes:
        stiffness: K_s [N/m], > 0.
        damping: D_s [N·s/m], ≥ 0.
        friction: Coulomb coefficient μ ≥ 0 (0: frictionless).
        points: indices of the simulator's contact points this surface acts on
            (``None``: all of them).
        name: label used in logs and views.
    """

    stiffness: float = 1e5
    damping: float = 0.0
    friction: float = 0.0
    points: tuple[int, ...] | None = None
    name: str = ""

    def _check_common(self) -> None:
        positive("stiffness", self.stiffness, upper=1e9)
        positive("damping", self.damping, allow_zero=True)
        positive("friction", self.friction, allow_zero=True)

    def geometry(self, x: np.ndarray, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        """Signed distance to the surface (> 0 on the free side), outward normal, surface velocity."""
        raise NotImplementedError

    def contact(self, x: np.ndarray, xdot: np.ndarray, t: float) -> ContactResult:
        r"""Contact force at a point at x (3,) [m] moving at ẋ (3,) [m/s], time t [s]."""
        dist, n, u = self.geometry(x, t)
        if dist >= 0.0:
            return ContactResult(0.0, n, 0.0, np.zeros(3))
        fn, F = force_law(self.stiffness, self.damping, self.friction, -dist, n, xdot - u)
        return ContactResult(-dist, n, fn, F)

    def distance(self, x: object, t: float = 0.0) -> float:
        """Signed distance [m] of point x to the surface at time t (> 0: free side)."""
        return self.geometry(_vec3("x", x), t)[0]


@dataclass(frozen=True, eq=False, kw_only=True)
class Plane(Surface):
    """Compliant half-space: free side ``normal · (x − point) ≥ 0``.

    Args:
        point: (3,) a point of the plane [m] (a (2,) point for planar arms).
        normal: (3,) normal pointing to the free side (normalised here).
    """

    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        p = _vec3("point", self.point)
        n = _vec3("normal", self.normal)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise InvalidParameter("normal", n.tolist(), "a non-zero vector")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "normal", n / norm)
        self._check_common()

    def geometry(self, x: np.ndarray, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        return float(self.normal @ (x - self.point)), self.normal, np.zeros(3)


@dataclass(frozen=True, eq=False, kw_only=True)
class Sphere(Surface):
    """Compliant sphere (a circle for planar arms), touched from outside, possibly moving.

    Args:
        center: (3,) centre at t = 0 [m]; at time t it is ``center + velocity * t``.
        radius: ρ > 0 [m].
        velocity: (3,) constant velocity of the centre [m/s].
    """

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.1
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3("center", self.center))
        object.__setattr__(self, "velocity", _vec3("velocity", self.velocity))
        positive("radius", self.radius)
        self._check_common()

    def center_at(self, t: float) -> np.ndarray:
        """(3,) centre at time t [m]."""
        return self.center + self.velocity * t

    def geometry(self, x: np.ndarray, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        d = x - self.center_at(t)
        r = math.sqrt(d.dot(d))  # = np.linalg.norm(d), bit for bit
        n = d / r if r > 1e-12 else np.array([1.0, 0.0, 0.0])
        return r - self.radius, n, self.velocity
