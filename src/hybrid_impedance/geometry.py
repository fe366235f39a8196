r"""Surfaces the robot touches: planes, spheres (circles for planar arms), cylinders and a user's own φ(x).

Each is a function φ(x, t), positive on the free side, with its gradient and Hessian
(``docs/theory.md §2.1``): the force direction E_F = n̂ᵀ = ∇φᵀ/‖∇φ‖ and its rate
Ė_F = ṅᵀ come from them.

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
from typing import Any

import numpy as np
from numba import njit

from ._validation import as_vector, positive
from .errors import DimensionError, InvalidParameter

__all__ = ["FRICTION_VELOCITY", "ContactResult", "Cylinder", "ImplicitSurface", "Plane", "Sphere", "Surface",
           "force_law", "project_onto"]

#: Regularisation velocity of Coulomb friction [m/s].
FRICTION_VELOCITY = 1e-3

_ZEROS3 = np.zeros(3)
_ZEROS3.flags.writeable = False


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

    def phi(self, x: np.ndarray, t: float) -> float:
        """φ(x, t): the surface's function at the point x (3,) [m], > 0 on the free side, 0 on the surface
        (docs/theory.md §2.1)."""
        raise NotImplementedError

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        """∇φ (3,) at x (3,) [m], time t [s]."""
        raise NotImplementedError

    def hessian(self, x: np.ndarray, t: float) -> np.ndarray:
        """∇²φ (3, 3) at x (3,) [m], time t [s]."""
        raise NotImplementedError

    def normal_rate(self, x: np.ndarray, xdot: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        r"""The outward unit normal n̂ (3,) at the point x (3,) [m] (world) and its rate ṅ (3,) [1/s] while
        the point moves at ẋ (3,) [m/s]: the force direction E_F = n̂ᵀ and Ė_F = ṅᵀ of docs/theory.md §2.1,
        :math:`\hat n = \nabla\phi/\lVert\nabla\phi\rVert`,
        :math:`\dot{\hat n} = (I - \hat n\hat n^T)\nabla^2\phi\,(\dot x - u)/\lVert\nabla\phi\rVert` with u the
        surface's velocity at x (a surface that translates)."""
        g = _vec3("gradient(x, t)", self.gradient(x, t))
        norm = float(np.linalg.norm(g))
        if not norm > 0.0:
            raise InvalidParameter("gradient(x, t)", g.tolist(), "a non-zero gradient at the contact")
        n = g / norm
        Hs = np.asarray(self.hessian(x, t), dtype=float)
        if Hs.shape != (3, 3):
            raise DimensionError("hessian(x, t)", (3, 3), Hs.shape)
        w = Hs @ (xdot - self.geometry(x, t)[2])
        return n, (w - n * (n @ w)) / norm

    def closest_point(self, p: np.ndarray, t: float, *, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
        r"""The point (3,) of the surface nearest p (3,) [m] at time t [s], near p: Newton's steps
        :math:`x \leftarrow x - \phi\,\nabla\phi/\lVert\nabla\phi\rVert^2` onto φ = 0 alternated with steps in
        the tangent plane towards p, until p − x is along ∇φ(x) within ``tol`` [m] (planes, spheres and
        cylinders override it in closed form)."""
        p = np.asarray(p, dtype=float)
        x = p.copy()
        for it in range(max_iter + 1):
            for _newton in range(20):  # onto φ = 0
                f = float(self.phi(x, t))
                g = np.asarray(self.gradient(x, t), dtype=float)
                gg = float(g @ g)
                if gg == 0.0:
                    return x
                x = x - (f / gg) * g
                if abs(f) <= tol * np.sqrt(gg):
                    break
            n = g / np.sqrt(gg)
            r = (p - x) - n * (n @ (p - x))  # the part of p − x in the tangent plane
            if it == max_iter or float(np.linalg.norm(r)) <= tol:
                break
            x = x + r
        return x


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

    def phi(self, x: np.ndarray, t: float) -> float:
        """φ = nᵀ(x − p)."""
        return float(self.normal @ (x - self.point))

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        return self.normal.copy()

    def hessian(self, x: np.ndarray, t: float) -> np.ndarray:
        return np.zeros((3, 3))

    def normal_rate(self, x: np.ndarray, xdot: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.normal, _ZEROS3

    def closest_point(self, p: np.ndarray, t: float, **_: object) -> np.ndarray:
        return p - float(self.normal @ (p - self.point)) * self.normal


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

    def phi(self, x: np.ndarray, t: float) -> float:
        """φ = ‖x − c(t)‖ − ρ."""
        return float(np.linalg.norm(x - self.center_at(t))) - self.radius

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        d = x - self.center_at(t)
        return d / np.linalg.norm(d)

    def hessian(self, x: np.ndarray, t: float) -> np.ndarray:
        d = x - self.center_at(t)
        r = float(np.linalg.norm(d))
        n = d / r
        return (np.eye(3) - np.outer(n, n)) / r

    def normal_rate(self, x: np.ndarray, xdot: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """n̂ = (x − c)/‖x − c‖ and ṅ = (I − n̂n̂ᵀ)(ẋ − ċ)/‖x − c‖."""
        d = x - self.center_at(t)
        r = float(np.linalg.norm(d))
        n = d / r
        rel = xdot - self.velocity
        return n, (rel - n * (n @ rel)) / r

    def closest_point(self, p: np.ndarray, t: float, **_: object) -> np.ndarray:
        c = self.center_at(t)
        return c + self.radius * (p - c) / np.linalg.norm(p - c)


@dataclass(frozen=True, eq=False, kw_only=True)
class Cylinder(Surface):
    r"""Compliant infinite circular cylinder, touched from outside (static).

    :math:`\phi = \lVert P(x - p)\rVert - \rho` with :math:`P = I - aa^T`, so
    :math:`\nabla\phi = \hat n = P(x - p)/\lVert P(x - p)\rVert` and
    :math:`\nabla^2\phi = (P - \hat n\hat n^T)/\lVert P(x - p)\rVert` (docs/theory.md §2.1); its n̂ and ṅ are
    :meth:`Surface.normal_rate`'s, from these.

    Args:
        point: (3,) a point of the axis [m]. axis: (3,) its direction (normalised here).
        radius: ρ > 0 [m].
    """

    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    radius: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _vec3("point", self.point))
        a = _vec3("axis", self.axis)
        norm = float(np.linalg.norm(a))
        if norm < 1e-12:
            raise InvalidParameter("axis", a.tolist(), "a non-zero vector")
        object.__setattr__(self, "axis", a / norm)
        positive("radius", self.radius)
        self._check_common()

    def _radial(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        d = x - self.point
        rp = d - self.axis * (self.axis @ d)
        return rp, float(np.linalg.norm(rp))

    def geometry(self, x: np.ndarray, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        rp, r = self._radial(x)
        n = rp / r if r > 1e-12 else _perpendicular(self.axis)
        return r - self.radius, n, np.zeros(3)

    def phi(self, x: np.ndarray, t: float) -> float:
        return self._radial(x)[1] - self.radius

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        rp, r = self._radial(x)
        return rp / r

    def hessian(self, x: np.ndarray, t: float) -> np.ndarray:
        rp, r = self._radial(x)
        n = rp / r
        return (np.eye(3) - np.outer(self.axis, self.axis) - np.outer(n, n)) / r

    def closest_point(self, p: np.ndarray, t: float, **_: object) -> np.ndarray:
        rp, r = self._radial(p)
        return p - rp + self.radius * rp / r


@dataclass(frozen=True, eq=False, kw_only=True)
class ImplicitSurface(Surface):
    r"""A user's own static surface φ(x) = 0, free side φ > 0, given with its gradient and Hessian.

    The contact (simulator, docs/theory.md §8.1) takes the first-order signed distance
    :math:`\phi/\lVert\nabla\phi\rVert` as the penetration (exact when φ is a signed distance), the
    controllers E_F = ∇φᵀ/‖∇φ‖ and its rate from ∇²φ (:meth:`Surface.normal_rate`).

    Args:
        phi_of: callable x (3,) [m] → φ (a float).
        gradient_of: callable x → ∇φ (3,). hessian_of: callable x → ∇²φ (3, 3).
    """

    phi_of: Any = None
    gradient_of: Any = None
    hessian_of: Any = None

    def __post_init__(self) -> None:
        for name in ("phi_of", "gradient_of", "hessian_of"):
            if not callable(getattr(self, name)):
                raise InvalidParameter(name, getattr(self, name), "a callable of x (3,)")
        self._check_common()

    def phi(self, x: np.ndarray, t: float) -> float:
        return float(self.phi_of(x))

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        return _vec3("gradient(x)", self.gradient_of(x))

    def hessian(self, x: np.ndarray, t: float) -> np.ndarray:
        Hs = np.asarray(self.hessian_of(x), dtype=float)
        if Hs.shape != (3, 3):
            raise DimensionError("hessian(x)", (3, 3), Hs.shape)
        return Hs

    def geometry(self, x: np.ndarray, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        g = self.gradient(x, t)
        norm = float(np.linalg.norm(g))
        if not norm > 0.0:
            raise InvalidParameter("gradient(x)", g.tolist(), "a non-zero gradient")
        return self.phi(x, t) / norm, g / norm, np.zeros(3)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit a."""
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    v = e - a * (a @ e)
    return v / np.linalg.norm(v)


def project_onto(surfaces: tuple[Surface, ...], p: np.ndarray, t: float, *, tol: float = 1e-12,
                 max_iter: int = 20) -> np.ndarray:
    r"""The point (3,) [m] nearest p (3,) on every surface of ``surfaces`` at once (their intersection: the
    edge of two walls, the vertex of three) at time t [s]: one surface's :meth:`Surface.closest_point`, else
    Newton's projection :math:`p \leftarrow p - N^T(NN^T)^{-1}d(p)` with d the signed distances and N (k, 3)
    the normals at p, until every distance is within ``tol`` [m] (one step for planes). Surfaces whose
    normals are linearly dependent at p have no such point: the last iterate is returned."""
    if len(surfaces) == 1:
        return surfaces[0].closest_point(p, t)
    p = np.array(p, dtype=float)
    k = len(surfaces)
    d, N = np.empty(k), np.empty((k, 3))
    for _ in range(max_iter):
        for c, s in enumerate(surfaces):
            d[c], N[c], _u = s.geometry(p, t)
        if np.max(np.abs(d)) <= tol:
            break
        try:
            p -= N.T @ np.linalg.solve(N @ N.T, d)
        except np.linalg.LinAlgError:
            break
    return p
