r"""Inequalities on q̈ from limits: joint position/velocity limits as a box, torque limits as rows.

Both are hard constraints of every level of :class:`~hybrid_impedance.qp.PriorityQP`
(docs/theory.md §9.2).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validation import as_matrix, positive
from ..errors import DimensionError, InvalidParameter, NonFiniteError
from .kernels import joint_bounds, torque_rows_between

__all__ = [
    "AccelerationBounds",
    "TorqueLimitRows",
    "joint_acceleration_bounds",
    "torque_limit_rows",
]



class AccelerationBounds(NamedTuple):
    """Box bounds on q̈; unpacks as ``lb, ub = joint_acceleration_bounds(...)``.

    Attributes:
        lb: (n,) lower bounds [rad/s²], ``lb <= ub`` everywhere.
        ub: (n,) upper bounds [rad/s²].
    """

    lb: np.ndarray
    ub: np.ndarray


class TorqueLimitRows(NamedTuple):
    """Rows ``l <= G q̈ <= u``; unpacks as ``G, l, u = torque_limit_rows(...)``.

    Attributes:
        G: (n, n) the inertia H [kg·m²].
        l: (n,) τ_min − c [N·m].
        u: (n,) τ_max − c [N·m].
    """

    G: np.ndarray
    l: np.ndarray
    u: np.ndarray


def _vec(name: str, value: object, n: int | None, *, allow_inf: bool = False) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        raise DimensionError(name, (n,) if n is not None else "(n,)", arr.shape)
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if np.any(bad):
        raise NonFiniteError(name, f"{arr}")
    return arr


def joint_acceleration_bounds(
    q: object,
    v: object,
    q_min: object,
    q_max: object,
    v_max: object,
    horizon: float,
    *,
    velocity_horizon: float | None = None,
    a_max: object | None = None,
    brake: object | None = None,
) -> AccelerationBounds:
    r"""Box bounds on q̈ that keep q and q̇ within their limits over a horizon (docs/theory.md §9.2).

    Under a constant acceleration a for the horizon T,
    q(t) = q + q̇ t + ½ a t² must stay in [q_min, q_max] for **every** t ∈ [0, T]
    (not only at t = T: the end-point rule alone lets a fast joint overshoot the
    limit and come back), and q̇ + a T_v must lie in [−v_max, v_max]:

    .. math::
        \ddot q_{\max}^{pos} = \begin{cases}
            -\dot q^2 / (2 d) & d > 0,\ \dot q T > 2 d \quad\text{(must stop inside the horizon)}\\
            2 (d - \dot q T) / T^2 & \text{otherwise}
        \end{cases}, \quad d = q_{\max} - q,

    mirrored for the lower limit, and
    :math:`(-v_{\max} - \dot q)/T_v \le \ddot q \le (v_{\max} - \dot q)/T_v`.

    **Viable bounds** (``brake`` given, Del Prete 2018): the position bounds also keep the state
    after T *viable*, i.e. able to stop before the limit by braking at ``brake`` [rad/s²]:
    :math:`\dot q' \le 0` or :math:`\dot q'^2 \le 2\,a_b\,(d - T\dot q - \tfrac12T^2\ddot q)` with
    :math:`\dot q' = \dot q + T\ddot q` (``qp.kernels.viable_upper``). The horizon rule alone starts
    braking only when the joint must stop inside T; the viable bound starts as early as a braking
    capability ``brake`` needs, so a joint whose torques can give that deceleration never overshoots.

    **When these cannot all hold** (a state moving too fast towards a limit, or
    already outside it) the bounds are made consistent in this order of safety,
    so that ``lb <= ub`` always:

    1. The position limit the joint is moving towards wins over the opposite one:
       if the two position bounds cross, both are set to the braking one (for
       q̇ > 0 the upper-limit bound; for q̇ < 0 the lower one; for q̇ = 0 the
       nearer limit's): brake exactly as hard as needed to stop at the limit.
    2. Position wins over velocity: if the velocity interval does not meet the
       position interval, the box collapses to the point of the position
       interval nearest to it (the velocity limit is exceeded by as little as
       possible, in the braking direction).
    3. ``a_max`` (the actuators' capability), if given, wins over everything:
       both bounds are finally clipped into [−a_max, a_max].

    The resulting box is then always non-empty; if it still contradicts the
    torque limits, :class:`~hybrid_impedance.qp.PriorityQP` reports the first
    level infeasible (or, under ``"best_effort"``, softens this box by the least violation and keeps
    the torque rows).

    Args:
        q: (n,) joint positions [rad or m].
        v: (n,) joint velocities [rad/s or m/s].
        q_min, q_max: (n,) position limits, q_min < q_max; ±inf for an unbounded joint.
        v_max: (n,) or scalar, velocity limits ≥ 0 (inf: none).
        horizon: T > 0 [s] for the position limits, e.g. a few control periods.
        velocity_horizon: T_v > 0 [s] for the velocity limits (default T).
        a_max: (n,) or scalar > 0, optional acceleration capability [rad/s²].
        brake: (n,) or scalar > 0 [rad/s²], the braking deceleration of the viable bounds (inf for a
            joint: the horizon rule alone); ``None`` (default): the horizon rule alone.

    Returns:
        :class:`AccelerationBounds` ``(lb, ub)``, each (n,) [rad/s²], ``lb <= ub``.

    Raises:
        DimensionError: an argument of the wrong shape.
        NonFiniteError: NaN anywhere, or inf in q or v.
        InvalidParameter: q_min ≥ q_max, v_max < 0, a_max ≤ 0, brake ≤ 0, or T ≤ 0.
    """
    qv = _vec("q", q, None)
    n = qv.shape[0]
    vv = _vec("v", v, n)
    lo = _vec("q_min", q_min, n, allow_inf=True)
    hi = _vec("q_max", q_max, n, allow_inf=True)
    vm = _vec("v_max", v_max, n, allow_inf=True)
    T = positive("horizon", horizon)
    Tv = T if velocity_horizon is None else positive("velocity_horizon", velocity_horizon)
    if np.any(~(lo < hi)):
        i = int(np.flatnonzero(~(lo < hi))[0])
        raise InvalidParameter(f"q_min[{i}]", float(lo[i]), f"< q_max[{i}] = {hi[i]:.6g}")
    if np.any(vm < 0.0):
        i = int(np.flatnonzero(vm < 0.0)[0])
        raise InvalidParameter(f"v_max[{i}]", float(vm[i]), "a number >= 0")

    if brake is None:
        ab = np.full(n, np.inf)
    else:
        ab = _vec("brake", brake, n, allow_inf=True)
        if np.any(~(ab > 0.0)):
            i = int(np.flatnonzero(~(ab > 0.0))[0])
            raise InvalidParameter(f"brake[{i}]", float(ab[i]), "a number > 0 (inf: no viability bound)")
    lb, ub = np.empty(n), np.empty(n)
    joint_bounds(qv, vv, lo, hi, vm, ab, T, Tv, lb, ub)  # the one definition (compiled)
    if a_max is not None:
        am = _vec("a_max", a_max, n, allow_inf=True)
        if np.any(~(am > 0.0)):
            i = int(np.flatnonzero(~(am > 0.0))[0])
            raise InvalidParameter(f"a_max[{i}]", float(am[i]), "a number > 0")
        lb = np.clip(lb, -am, am)
        ub = np.clip(ub, -am, am)
    return AccelerationBounds(lb, ub)


def torque_limit_rows(H: object, c: object, tau_max: object, *, tau_min: object | None = None) -> TorqueLimitRows:
    r"""Torque limits as rows on q̈: τ_min ≤ H q̈ + c ≤ τ_max (docs/theory.md §9.2).

    The torque is affine in q̈ because the measured contact force is data, so
    :math:`G = H`, :math:`l = \tau_{\min} - c`, :math:`u = \tau_{\max} - c`.

    Args:
        H: (n, n) joint-space inertia [kg·m²].
        c: (n,) c = C q̇ + g + Jᵀ F (+ friction) [N·m], everything but H q̈.
        tau_max: (n,) or scalar, upper torque limits [N·m] (inf: none).
        tau_min: (n,) or scalar, lower limits [N·m]; default −tau_max.

    Returns:
        :class:`TorqueLimitRows` ``(G (n, n), l (n,), u (n,))``.

    Raises:
        DimensionError: wrong shapes. NonFiniteError: NaN, or inf in H or c.
        InvalidParameter: some tau_min > tau_max.
    """
    Hm = as_matrix("H", H, (None, None))
    n = Hm.shape[0]
    if Hm.shape != (n, n):
        raise DimensionError("H", "(n, n)", Hm.shape)
    cv = _vec("c", c, n)
    hi = _vec("tau_max", tau_max, n, allow_inf=True)
    lo = -hi if tau_min is None else _vec("tau_min", tau_min, n, allow_inf=True)
    if np.any(lo > hi):
        i = int(np.flatnonzero(lo > hi)[0])
        raise InvalidParameter(f"tau_min[{i}]", float(lo[i]), f"<= tau_max[{i}] = {hi[i]:.6g}")
    return TorqueLimitRows(*torque_rows_between(Hm.copy(), cv, lo, hi))
