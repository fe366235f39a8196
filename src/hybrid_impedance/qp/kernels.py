r"""Compiled (numba) kernels of the QP stack's hot path.

The stack's kernels, all ``njit(cache=True)`` and called with contiguous float64 arrays:

* :func:`closed_form_stack` — the closed-form prioritised cascade of
  :class:`~hybrid_impedance.qp.PriorityQP` (module docstring of
  :mod:`hybrid_impedance.qp.solver`): whitening by the metric's Cholesky factor,
  per level the SVD of the rows restricted to the remaining freedom, the
  rank-revealing kept set, the (auto) damping, the damped least-squares step,
  the feasibility check against the box and the inequality rows, and the final
  minimum-W-norm stage; then the unweighted residual of every level. It is the
  same computation as ``PriorityQP._stack`` takes when every level is solved in
  closed form (the same operations, with a Jacobi SVD in place of LAPACK's gesdd:
  equal up to rounding, see :func:`~hybrid_impedance.linalg.svd`). When
  a point fails the feasibility check (a level or the final stage needs ProxQP),
  or the bounds are crossed, it reports so and the caller runs the reference
  Python stack instead, which then does exactly what it always did.
* :func:`joint_bounds` — :func:`~hybrid_impedance.qp.joint_acceleration_bounds`
  without its validation and without ``a_max``, element by element.
* :func:`torque_rows` — the torque-limit rows of a level.

The inputs are trusted: the callers validate at the public boundary.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..linalg import mm, mtv, mv, solve_lower_t_vec, svd, svd_cached, whiten
from ..status import FALLBACK, INCONSISTENT, OK

__all__ = ["FALLBACK", "INCONSISTENT", "OK", "auto_damping", "closed_form_stack", "joint_bounds", "torque_rows"]


_BIG = np.finfo(np.float64).max


@njit(cache=True, nogil=True)
def auto_damping(sigma, threshold, eps_max):
    r"""ε = ε_max (1 − (σ/σ₀)²) below σ₀ = ``threshold``, 0 above: the damping law of docs/theory.md
    §1.3 in the ε = λ² form of a level's damped least squares (§5.3, §9.1). The one definition:
    :meth:`~hybrid_impedance.qp.AutoDamping.damping` and :func:`closed_form_stack` use it."""
    if sigma >= threshold:
        return 0.0
    return eps_max * (1.0 - (sigma / threshold) ** 2)


@njit(cache=True, nogil=True)
def _violation(x, has_box, lb, ub, G, l, u):
    """Largest violation of lb <= x <= ub and l <= G x <= u (-inf without constraints)."""
    worst = -math.inf
    n = x.shape[0]
    if has_box:
        for i in range(n):
            a = lb[i] - x[i]
            b = x[i] - ub[i]
            if a != a or b != b:
                return math.nan
            m = a if a > b else b
            if m > worst:
                worst = m
    p = G.shape[0]
    if p:
        Gx = mv(G, x)
        for i in range(p):
            a = l[i] - Gx[i]
            b = Gx[i] - u[i]
            if a != a or b != b:
                return math.nan
            m = a if a > b else b
            if m > worst:
                worst = m
    return worst


@njit(cache=True, nogil=True)
def closed_form_stack(rows, metric, damping, limits, settings, out, cache):
    """The closed-form cascade (see the module docstring).

    Args:
        rows: (A, b, w, offs): A (m, n) every level's rows stacked (unweighted); b (m,); w (m,)
            row weights > 0; offs (K+1,) int64 row offsets of the levels.
        metric: (L, has_L): L (n, n) lower Cholesky factor of the metric (ignored unless ``has_L``).
        damping: (dkind, dthr, dmax): dkind (K,) int64, 0 fixed damping ``dthr[k]``, 1 auto
            (threshold ``dthr[k]``, maximum ``dmax[k]``, :func:`auto_damping`).
        limits: (has_box, lb, ub, G, l, u): the box; G (p, n), l, u (p,) the inequality rows (p may be 0).
        settings: (3,) rank_tol, margin, feas_tol as ``PriorityQP`` (``PriorityQP._qp_params``).
        out: (x_out (n,), eps_out (K,), res (K,)): filled with q̈, each level's ε and its
            unweighted residual ‖A_k q̈ − b_k‖ (valid when the status is :data:`OK`).
        cache: (cA, cU, cs, cV, meta) the SVD cache of :func:`~hybrid_impedance.linalg.svd_cached` (first level).

    Returns:
        status: :data:`OK`, :data:`FALLBACK` (some point needs ProxQP) or
        :data:`INCONSISTENT` (crossed bounds).
    """
    A, b, w, offs = rows
    L, has_L = metric
    dkind, dthr, dmax = damping
    has_box, lb, ub, G, l, u = limits
    rank_tol, margin, feas_tol = settings[0], settings[1], settings[2]
    x_out, eps_out, res = out
    cA, cU, cs, cV, meta = cache
    n = A.shape[1]
    K = offs.shape[0] - 1
    eps_out[:] = 0.0
    res[:] = 0.0
    x = np.zeros(n)
    if has_box:
        for i in range(n):
            if lb[i] > ub[i]:
                return INCONSISTENT
    for i in range(l.shape[0]):
        if l[i] > u[i]:
            return INCONSISTENT
    tiny = min(1e-11, 1e-2 * rank_tol)
    y = np.zeros(n)
    Zp = np.zeros((n, 0))
    Z = np.eye(n)
    whole = True
    x_ok = _violation(x, has_box, lb, ub, G, l, u) <= feas_tol
    for k in range(K):
        r0, r1 = offs[k], offs[k + 1]
        d = Z.shape[1]
        if r1 == r0 or d == 0:
            continue
        sw = np.sqrt(w[r0:r1])
        Ak = A[r0:r1] * sw.reshape((-1, 1))
        bk = b[r0:r1] * sw
        Ah = whiten(Ak, L) if has_L else Ak
        thresh = rank_tol * math.sqrt(np.sum(Ah * Ah))
        if whole:
            ok, U, s, V = svd_cached(Ah, tiny, cA, cU, cs, cV, meta)
            rk = bk
            y0 = y  # unused
        else:
            y0 = mv(Zp, mtv(Zp, y))
            ok, U, s, V = svd(mm(Ah, Z), tiny)
            rk = bk - mv(Ah, y0)
        if not ok:
            return FALLBACK
        rank = 0
        for i in range(min(s.shape[0], Ah.shape[0])):
            if s[i] > thresh:
                rank += 1
        if dkind[k] == 1:
            eps = 0.0
            if rank:
                sig = s[rank - 1]
                eps = auto_damping(sig, dthr[k], dmax[k])
        else:
            eps = dthr[k]
        eps_out[k] = eps
        x_ok = True
        if rank == 0:
            continue
        sr = s[:rank]
        beta = mtv(U[:, :rank], rk)
        VrT = np.ascontiguousarray(V[:, :rank])
        ZV = VrT if whole else mm(Z, VrT)
        step = mv(ZV, sr / (sr * sr + eps) * beta)
        y_c = step if whole else y0 + step
        x_c = solve_lower_t_vec(L, y_c) if has_L else y_c
        if not _violation(x_c, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        y, x = y_c, x_c
        Zp = np.hstack((Zp, ZV))
        rest = np.ascontiguousarray(V[:, rank:])
        Z = rest if whole else mm(Z, rest)
        whole = False
    # the minimum-W-norm point among the optima
    d = Z.shape[1]
    c = y if whole else mtv(Z, y)
    big = 0.0
    ymax = 0.0
    for i in range(c.shape[0]):
        if abs(c[i]) > big:
            big = abs(c[i])
    for i in range(n):
        if abs(y[i]) > ymax:
            ymax = abs(y[i])
    if not x_ok or (d and big > 1e-12 * (1.0 + ymax)):
        y_f = y - mv(Z, c) if d else y
        x_f = solve_lower_t_vec(L, y_f) if has_L else y_f
        if not _violation(x_f, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        x = x_f
    for i in range(n):
        if not math.isfinite(x[i]):
            return FALLBACK
    for k in range(K):
        r0, r1 = offs[k], offs[k + 1]
        if r1 > r0:
            r = mv(A[r0:r1], x) - b[r0:r1]
            res[k] = math.sqrt(np.sum(r * r))
    x_out[:] = x
    return OK


@njit(cache=True, nogil=True)
def _upper(d, v, T):
    """Upper position bound of one joint (``limits._upper_position_bound``)."""
    end = 2.0 * (d - v * T) / (T * T)
    if d > 0.0 and v > 0.0 and v * T > 2.0 * d:
        brake = -(v * v) / (2.0 * d)
        end = brake if brake > -_BIG else -_BIG
    return end


@njit(cache=True, nogil=True)
def joint_bounds(q, v, q_min, q_max, v_max, T, Tv, lb, ub):
    """Fill lb, ub (n,) with :func:`~hybrid_impedance.qp.joint_acceleration_bounds` (no ``a_max``),
    trusted inputs."""
    n = q.shape[0]
    for i in range(n):
        qi, vi, lo, hi = q[i], v[i], q_min[i], q_max[i]
        ub_p = _upper(hi - qi, vi, T)
        lb_p = -_upper(qi - lo, -vi, T)
        if lb_p > ub_p:
            up = vi > 0.0 if vi != 0.0 else (hi - qi) <= (qi - lo)
            if up:
                lb_p = ub_p
            else:
                ub_p = lb_p
        ub_v = (v_max[i] - vi) / Tv
        lb_v = (-v_max[i] - vi) / Tv
        if lb_v > ub_p:
            lb[i] = ub_p
            ub[i] = ub_p
        elif ub_v < lb_p:
            lb[i] = lb_p
            ub[i] = lb_p
        else:
            lb[i] = lb_p if lb_p >= lb_v or lb_v != lb_v else lb_v
            ub[i] = ub_p if ub_p <= ub_v or ub_v != ub_v else ub_v


@njit(cache=True, nogil=True)
def torque_rows(G, c, tau_hi, has_tau):
    """(G, l, u) of the torque rows −τ_hi − c ≤ G q̈ ≤ τ_hi − c (``torque_limit_rows``), or empty
    rows on G's n columns without torque limits."""
    n = G.shape[1]
    if not has_tau:
        return np.zeros((0, n)), np.zeros(0), np.zeros(0)
    lo = np.empty(n)
    up = np.empty(n)
    for i in range(n):
        lo[i] = -tau_hi[i] - c[i]
        up[i] = tau_hi[i] - c[i]
    return G, lo, up


