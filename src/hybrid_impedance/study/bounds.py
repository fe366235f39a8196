r"""Theoretical bounds a study's report draws over its measurements (``[report] overlay = NAME``).

:data:`OVERLAYS` maps a name to ``f(spec, x, y, facet) -> values``: for the mesh (x, y) of the report's two
parameters (2-D arrays, the parameters ``spec.report["x"]`` and ``spec.report["y"]``) at the facet parameter's
value ``facet`` (``None`` without one), the bound's value at each point; the report draws its contour at 1
(below 1: predicted stable).

:func:`force_loop_radius` is the force loop's bound of docs/theory.md §8.6: ExHIC's force law along one normal,
held for one control period against a wall of stiffness K_s, with the simulator's semi-implicit Euler step
inside the period.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

__all__ = ["OVERLAYS", "exhic_force_loop", "force_loop_matrix", "force_loop_radius"]


def force_loop_matrix(K_F: float, B_F: float, K_s: float, D_s: float, mass: float, period: float,
                      dt: float) -> np.ndarray:
    r"""The force loop's one-period map Φ (2, 2) of docs/theory.md §8.6, on z = (x, ẋ) − equilibrium:

    .. math::
        \Phi = A^N + \Big(\sum_{i<N} A^i\Big) b\,k^{\mathsf T},\quad
        A = \begin{bmatrix}1 - h^2K_s/\Lambda & h - h^2D_s/\Lambda\\ -hK_s/\Lambda & 1 - hD_s/\Lambda\end{bmatrix},\
        b = \begin{bmatrix}h^2/\Lambda\\ h/\Lambda\end{bmatrix},\
        k = \begin{bmatrix}(1-K_F)K_s\\ (1-K_F)D_s - B_F\end{bmatrix},

    h = ``dt`` [s] the simulator's step, N = ``period``/h its steps per control period T [s], Λ = ``mass`` [kg]
    the normal operational inertia (M_F = Λ_F), K_F [-] and B_F [N·s/m] the force law's gains, K_s [N/m] and
    D_s [N·s/m] the wall's."""
    N = round(period / dt)
    if N < 1 or abs(N * dt - period) > 1e-9 * period:
        from ..errors import InvalidParameter

        raise InvalidParameter("period", period, f"a whole number of simulator steps dt = {dt}")
    A = np.array([[1.0 - dt * dt * K_s / mass, dt - dt * dt * D_s / mass], [-dt * K_s / mass, 1.0 - dt * D_s / mass]])
    b = np.array([dt * dt / mass, dt / mass])
    k = np.array([(1.0 - K_F) * K_s, (1.0 - K_F) * D_s - B_F])
    S, P = np.zeros((2, 2)), np.eye(2)
    for _ in range(N):
        S += P
        P = A @ P
    return P + np.outer(S @ b, k)


def force_loop_radius(K_F: float, B_F: float, K_s: float, D_s: float, mass: float, period: float,
                      dt: float) -> float:
    """ρ(Φ), the spectral radius of :func:`force_loop_matrix`: the force loop is stable when it is below 1
    (docs/theory.md §8.6)."""
    return float(np.max(np.abs(np.linalg.eigvals(force_loop_matrix(K_F, B_F, K_s, D_s, mass, period, dt)))))


@cache
def _normal_inertia(scenario: str, robot: str | None) -> float:
    """Λ_F = 1 / (n̂ᵀ J H⁻¹ Jᵀ n̂) at the scenario's start, n̂ its first contact's normal (J: the tip's linear rows)."""
    from .. import scenarios

    sc = scenarios.build(scenario, robot=robot)
    st = sc.robot.state(sc.q0)
    n = np.asarray(sc.contacts[0].normal, dtype=float)
    Jn = n @ st.tip_jacobian[:3]
    return float(1.0 / (Jn @ np.linalg.solve(st.H, Jn)))


def exhic_force_loop(spec: Any, x: np.ndarray, y: np.ndarray, facet: Any) -> np.ndarray:
    """:func:`force_loop_radius` on the report's mesh: the axes and the facet among ``gains.K_F``, ``stiffness``
    and ``control_rate`` (the rest from ``spec.fixed`` or the defaults: B_F = 100 N·s/m, D_s = 0, 500 Hz,
    dt = 1 ms), Λ_F at the scenario's start (:func:`_normal_inertia`)."""
    from ..controllers import ExHICGains

    report = spec.report
    fixed = dict(spec.fixed)
    base = {"gains.K_F": float(ExHICGains().K_F), "gains.B_F": float(ExHICGains().B_F), "stiffness": 2e5,
            "surface_damping": 0.0, "control_rate": 500.0, "dt": 1e-3}
    for key in base:
        if key in fixed:
            base[key] = float(fixed[key])
    if isinstance(fixed.get("gains"), dict):
        for g, v in fixed["gains"].items():
            if f"gains.{g}" in base:
                base[f"gains.{g}"] = float(v)
    if report.get("facet") and facet is not None:
        base[report["facet"]] = float(facet)
    mass = _normal_inertia(spec.scenario, spec.robot)
    out = np.empty(np.shape(x))
    for idx in np.ndindex(out.shape):
        p = dict(base)
        p[report["x"]], p[report["y"]] = float(x[idx]), float(y[idx])
        out[idx] = force_loop_radius(p["gains.K_F"], p["gains.B_F"], p["stiffness"], p["surface_damping"], mass,
                                     1.0 / p["control_rate"], p["dt"])
    return out


#: name → f(spec, x, y, facet) -> (same shape as x) values whose contour at 1 the report draws.
OVERLAYS: dict[str, Callable[[Any, np.ndarray, np.ndarray, Any], np.ndarray]] = {
    "exhic_force_loop": exhic_force_loop,
}
