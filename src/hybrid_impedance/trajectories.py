r"""Desired tip trajectories: position, velocity and acceleration at any time.

Every trajectory is a callable ``traj(t) -> (p, pdot, pddot)`` with (3,)
arrays in the world frame [m, m/s, m/s²]. The fifth-order (minimum-jerk)
time law :math:`s(\tau) = 10\tau^3 - 15\tau^4 + 6\tau^5` starts and ends
with zero velocity and acceleration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from ._validation import as_vector, positive
from .errors import DimensionError

__all__ = ["Circle", "Constant", "Helix", "Polyline", "Trajectory", "quintic"]


def quintic(tau: float) -> tuple[float, float, float]:
    r"""Fifth-order time law on τ ∈ [0, 1]: (s, ds/dτ, d²s/dτ²), clamped outside."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2, t3 = tau * tau, tau * tau * tau
    return (10 * t3 - 15 * t3 * tau + 6 * t3 * t2, 30 * t2 - 60 * t3 + 30 * t2 * t2, 60 * tau - 180 * t2 + 120 * t3)


def _point(name: str, p: object) -> np.ndarray:
    arr = np.asarray(p, dtype=float)
    if arr.shape == (2,):
        arr = np.array([arr[0], arr[1], 0.0])
    if arr.shape != (3,):
        raise DimensionError(name, "(3,) or (2,)", arr.shape)
    return as_vector(name, arr, 3)


class Trajectory:
    """Base class: ``traj(t)`` → (p, ṗ, p̈)."""

    duration: float = 0.0

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def pva(self, t: float) -> np.ndarray:
        """(3, 3) rows p, ṗ, p̈ of ``self(t)`` (the compiled control steps read them so)."""
        return np.array(self(t), dtype=float)


class Constant(Trajectory):
    """Hold a fixed point."""

    def __init__(self, point: object):
        self.point = _point("point", point)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.point.copy(), np.zeros(3), np.zeros(3)

    def pva(self, t: float) -> np.ndarray:
        out = np.zeros((3, 3))
        out[0] = self.point
        return out


class Polyline(Trajectory):
    """Straight segments between ``points``, each with a fifth-order time law.

    Args:
        points: (s+1, 3) or (s+1, 2) way-points [m].
        durations: (s,) duration of each segment [s], > 0.
        start: time at which the first segment starts [s] (the first point is held before).
    """

    def __init__(self, points: Sequence[object], durations: Sequence[float], *, start: float = 0.0):
        self.points = np.array([_point(f"points[{i}]", p) for i, p in enumerate(points)])
        self.durations = np.array([positive(f"durations[{i}]", d) for i, d in enumerate(durations)])
        if len(self.points) != len(self.durations) + 1:
            raise DimensionError("durations", (len(self.points) - 1,), self.durations.shape)
        self.start = float(start)
        self.times = self.start + np.concatenate([[0.0], np.cumsum(self.durations)])
        self.duration = float(self.times[-1])

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.durations) - 1))
        T = self.durations[i]
        s, ds, dds = quintic((t - self.times[i]) / T)
        a, b = self.points[i], self.points[i + 1]
        d = b - a
        return a + s * d, (ds / T) * d, (dds / T**2) * d


class Helix(Trajectory):
    r"""A piece of helix on a cylinder: p(t) = c + s(t) a + ρ(cos θ(t) e₀ + sin θ(t) e₁), e₁ = a × e₀, with
    s = L σ and θ = Θ σ advancing together along the fifth-order time law σ(τ), τ = (t − start)/duration.

    Args:
        center: (3,) a point of the axis [m]. axis: (3,) its direction a (normalised).
        start_direction: (3,) e₀, the radial direction of the start point (made orthogonal to a, normalised).
        radius: ρ > 0 [m]. length: L, the advance along the axis [m]. angle: Θ, the turn about it [rad].
        duration: > 0 [s]. start: when the motion starts [s] (the start point is held before, the end after).
    """

    def __init__(self, center: object, axis: object, start_direction: object, radius: float, length: float,
                 angle: float, duration: float, *, start: float = 0.0):
        self.center = _point("center", center)
        a = _point("axis", axis)
        if np.linalg.norm(a) < 1e-12:
            raise DimensionError("axis", "a non-zero (3,) vector", a.shape)
        self.axis = a / np.linalg.norm(a)
        e0 = _point("start_direction", start_direction)
        e0 = e0 - self.axis * (self.axis @ e0)
        if np.linalg.norm(e0) < 1e-12:
            raise DimensionError("start_direction", "a (3,) vector not along the axis", e0.shape)
        self.e0 = e0 / np.linalg.norm(e0)
        self.e1 = np.cross(self.axis, self.e0)
        self.radius = positive("radius", radius)
        self.length, self.angle = float(length), float(angle)
        self.duration = positive("duration", duration)
        self.start = float(start)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = self.duration
        sg, dsg, ddsg = quintic((t - self.start) / T)
        th, dth, ddth = self.angle * sg, self.angle * dsg / T, self.angle * ddsg / T**2
        c, s_ = math.cos(th), math.sin(th)
        radial = c * self.e0 + s_ * self.e1
        tangent = -s_ * self.e0 + c * self.e1
        p = self.center + self.length * sg * self.axis + self.radius * radial
        v = (self.length * dsg / T) * self.axis + self.radius * dth * tangent
        a = (self.length * ddsg / T**2) * self.axis + self.radius * (ddth * tangent - dth * dth * radial)
        return p, v, a


_CIRCLE_FIELDS = frozenset(("center", "u", "w", "radius", "frequency", "phase", "ramp"))


class Circle(Trajectory):
    r"""Circle of radius ρ about ``center`` in the plane spanned by unit axes (u, w).

    p(t) = c + ρ (cos φ(t) u + sin φ(t) w) with φ(t) = φ₀ + 2π f t, after a
    fifth-order ramp of the frequency over ``ramp`` seconds, so that the
    trajectory starts at rest at φ₀.
    """

    def __init__(self, center: object, radius: float, frequency: float, *, axes: object = None,
                 phase: float = 0.0, ramp: float = 0.0):
        self.center = _point("center", center)
        self.radius = positive("radius", radius)
        self.frequency = float(frequency)
        ax = np.array([[1.0, 0, 0], [0, 1.0, 0]]) if axes is None else np.asarray(axes, dtype=float)
        if ax.shape != (2, 3):
            raise DimensionError("axes", (2, 3), ax.shape)
        self.u = ax[0] / np.linalg.norm(ax[0])
        w = ax[1] - (ax[1] @ self.u) * self.u
        self.w = w / np.linalg.norm(w)
        self.phase = float(phase)
        self.ramp = positive("ramp", ramp, allow_zero=True)
        self._ready = True
        self._refresh()

    def __setattr__(self, name: str, value: object) -> None:
        super().__setattr__(name, value)
        if name in _CIRCLE_FIELDS and self.__dict__.get("_ready"):
            self._refresh()

    def _refresh(self) -> None:
        """The evaluation's copies of the fields (taken again whenever a field is assigned)."""
        d = self.__dict__
        d["_center_t"], d["_u_t"], d["_w_t"] = (tuple(map(float, x)) for x in (self.center, self.u, self.w))
        d["_params"] = np.array([*self.center, *self.u, *self.w, self.radius, self.frequency, self.phase, self.ramp])
        d["_fast"] = type(self)._angle is Circle._angle and type(self).__call__ is Circle.__call__

    def _angle(self, t: float) -> tuple[float, float, float]:
        om = 2 * np.pi * self.frequency
        if self.ramp > 0 and t < self.ramp:
            # omega(t) = om * s(t/ramp): integrate s exactly over [0, t]
            tau = max(t, 0.0) / self.ramp
            integral = self.ramp * (2.5 * tau**4 - 3 * tau**5 + tau**6)
            s, ds, _ = quintic(tau)
            return self.phase + om * integral, om * s, om * ds / self.ramp
        shift = self.ramp * 0.5  # integral of s over the ramp = ramp / 2
        return self.phase + om * (max(t, 0.0) - self.ramp + shift), om, 0.0

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._fast:  # compiled, the same operations
            out = _circle(float(t), self._params)
            return out[0], out[1], out[2]
        return self._python_call(t)

    def pva(self, t: float) -> np.ndarray:
        return _circle(float(t), self._params) if self._fast else super().pva(t)

    def _python_call(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`__call__` in Python (subclasses that change :meth:`_angle` get it)."""
        phi, dphi, ddphi = self._angle(t)
        c, s = math.cos(phi), math.sin(phi)
        rho, rho_dphi, dphi2 = self.radius, self.radius * dphi, dphi * dphi
        p, v, a = [], [], []
        # per coordinate, in Python floats (three 3-vectors: cheaper than a dozen NumPy calls)
        for ci, ui, wi in zip(self._center_t, self._u_t, self._w_t, strict=True):
            radial = c * ui + s * wi
            tangent = c * wi - s * ui
            p.append(ci + rho * radial)
            v.append(rho_dphi * tangent)
            a.append(rho * (ddphi * tangent - dphi2 * radial))
        return np.array(p), np.array(v), np.array(a)


@njit(cache=True, nogil=True)
def _circle(t, prm):
    """:meth:`Circle.__call__` compiled: rows p, ṗ, p̈ (3, 3) of the circle ``prm`` = (center, u, w,
    radius, frequency, phase, ramp), in the order of operations of :meth:`Circle._angle`."""
    radius, frequency, phase, ramp = prm[9], prm[10], prm[11], prm[12]
    om = 2 * np.pi * frequency
    if ramp > 0 and t < ramp:
        tau = max(t, 0.0) / ramp
        integral = ramp * (2.5 * tau**4 - 3 * tau**5 + tau**6)
        if tau <= 0.0:
            s_, ds = 0.0, 0.0
        else:
            t2, t3 = tau * tau, tau * tau * tau
            s_, ds = 10 * t3 - 15 * t3 * tau + 6 * t3 * t2, 30 * t2 - 60 * t3 + 30 * t2 * t2
        phi, dphi, ddphi = phase + om * integral, om * s_, om * ds / ramp
    else:
        phi, dphi, ddphi = phase + om * (max(t, 0.0) - ramp + ramp * 0.5), om, 0.0
    c, s = math.cos(phi), math.sin(phi)
    rho_dphi, dphi2 = radius * dphi, dphi * dphi
    out = np.empty((3, 3))
    for i in range(3):
        ui, wi = prm[3 + i], prm[6 + i]
        radial = c * ui + s * wi
        tangent = c * wi - s * ui
        out[0, i] = prm[i] + radius * radial
        out[1, i] = rho_dphi * tangent
        out[2, i] = radius * (ddphi * tangent - dphi2 * radial)
    return out
