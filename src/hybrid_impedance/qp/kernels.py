r"""Compiled (numba) kernels of the QP stack's hot path.

The stack's kernels, all ``njit(cache=True)`` and called with contiguous float64 arrays:

* :func:`closed_form_stack` — the closed-form prioritised cascade of
  :class:`~hybrid_impedance.qp.PriorityQP` (module docstring of
  :mod:`hybrid_impedance.qp.solver`): whitening by the metric's Cholesky factor,
  per level the SVD of the rows restricted to the remaining freedom, the
  rank-revealing kept set, the (auto) damping, the damped least-squares step,
  the feasibility check against the box and the inequality rows, and the final
  minimum-W-norm stage; then the unweighted residual of every level. Each level is
  made of the pieces below, which ``PriorityQP._stack`` (the reference stack, with
  ProxQP where a point fails the feasibility check) calls too: :func:`level_rows`,
  :func:`level_residual`, :func:`level_rank`, :func:`level_step` (the damped
  least-squares step), :func:`level_kept` and :func:`violation`. The two differ in
  the SVD only: the Jacobi :func:`~hybrid_impedance.linalg.svd` here, LAPACK's gesdd
  there (whose full U and V the QPs use); equal up to rounding. When a point fails
  the feasibility check (a level or the final stage needs ProxQP), or the bounds are
  crossed, this kernel reports so and the caller runs the reference stack instead.
* :func:`joint_bounds` — the joint-limit box of docs/theory.md §9.2, element by element: the one
  definition, which :func:`~hybrid_impedance.qp.joint_acceleration_bounds` calls after validating
  its input (and then clips to ``a_max``); ``tests/oracles.py`` holds the NumPy oracle.
* :func:`torque_rows_between`, :func:`torque_rows` — the torque-limit rows of a level (the one definition,
  behind :func:`~hybrid_impedance.qp.torque_limit_rows`).

The inputs are trusted: the callers validate at the public boundary.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..linalg import mm, mtv, mv, solve_lower_t_vec, svd, svd_cached, take, take2, whiten, zeros, zeros2
from ..status import FALLBACK, INCONSISTENT, OK, ROWS_NEEDED

__all__ = [
    "FALLBACK",
    "INCONSISTENT",
    "OK",
    "ROWS_NEEDED",
    "auto_damping",
    "certified_clearance_rows",
    "certified_violation",
    "clearance_rows",
    "closed_form_stack",
    "finite_positive_diagonal",
    "joint_bounds",
    "level_kept",
    "level_rank",
    "level_residual",
    "level_rows",
    "level_step",
    "lower_position_bound",
    "stacked_rows",
    "torque_rows",
    "torque_rows_between",
    "trusted_inputs",
    "velocity_bound",
    "velocity_bounds",
    "viable_upper",
    "violation",
]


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
def trusted_inputs(A, b, w, G, bounds):
    """Whether a stack's inputs pass the public checks of ``PriorityQP.solve`` (one pass, no temporaries):
    A (m, n), b (m,), G (p, n) finite, the weights w (m,) finite and > 0, each array of ``bounds`` (lb, ub, l,
    u, outer lb, outer ub; empty when absent) free of NaN (±inf allowed)."""
    for i in range(A.shape[0]):
        if not (math.isfinite(b[i]) and math.isfinite(w[i]) and w[i] > 0.0):
            return False
        for j in range(A.shape[1]):
            if not math.isfinite(A[i, j]):
                return False
    for i in range(G.shape[0]):
        for j in range(G.shape[1]):
            if not math.isfinite(G[i, j]):
                return False
    return (_no_nan(bounds[0]) and _no_nan(bounds[1]) and _no_nan(bounds[2]) and _no_nan(bounds[3])
            and _no_nan(bounds[4]) and _no_nan(bounds[5]))


@njit(cache=True, nogil=True)
def _no_nan(x):
    for i in range(x.shape[0]):
        if math.isnan(x[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def finite_positive_diagonal(L):
    """Whether the square L is finite with a positive diagonal (the checks ``Metric.from_cholesky`` makes of
    a ``(factor, lower)`` tuple)."""
    for i in range(L.shape[0]):
        if not L[i, i] > 0.0:
            return False
        for j in range(L.shape[1]):
            if not math.isfinite(L[i, j]):
                return False
    return True


@njit(cache=True, nogil=True)
def violation(x, has_box, lb, ub, G, l, u):
    """Largest violation of lb <= x <= ub and l <= G x <= u (negative: the distance inside; -inf without
    constraints; NaN when a bound or G x is NaN): the cascade's feasibility test (``PriorityQP`` and
    :func:`closed_form_stack`)."""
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
    for i in range(G.shape[0]):
        gx = 0.0
        for j in range(n):
            gx += G[i, j] * x[j]
        a = l[i] - gx
        b = gx - u[i]
        if a != a or b != b:
            return math.nan
        m = a if a > b else b
        if m > worst:
            worst = m
    return worst


@njit(cache=True, nogil=True)
def certified_violation(x, W, l_max):
    r"""An upper bound of the violation of rows J q̈ ≥ l known only through bounds, abs(J_i) ≤ W_i and l ≤ l_max:
    max_k (l_max,k + Σ_i W_ki abs(x_i)) ≥ l_k − J_k x (−inf without rows). The closed form's check of the collision
    rows it is given as bounds (``TaskStack.certified_rows``): below a tolerance, the rows hold exactly."""
    worst = -math.inf
    for k in range(l_max.shape[0]):
        s = l_max[k]
        for i in range(x.shape[0]):
            s += W[k, i] * abs(x[i])
        if not s <= worst:
            worst = s
    return worst


@njit(cache=True, nogil=True)
def level_rows(A, b, sw, L, has_L, rank_tol, ar=None):
    r"""One level's rows as the cascade (docs/theory.md §5.3, §9.1) takes them: Ak = diag(sw) A and
    bk = sw ∘ b (sw (m,) the square roots of the row weights), whitened Ah = Ak L⁻ᵀ (``has_L``; W = L Lᵀ),
    and the rank threshold rank_tol · ‖Ah‖_F. Returns (Ah (m, n), bk (m,), threshold)."""
    mk, n = A.shape
    Ak = take2(ar, mk, n)
    bk = take(ar, mk)
    for i in range(mk):
        for j in range(n):
            Ak[i, j] = A[i, j] * sw[i]
        bk[i] = b[i] * sw[i]
    Ah = whiten(Ak, L, ar) if has_L else Ak
    sq = 0.0
    for i in range(mk):
        for j in range(n):
            sq += Ah[i, j] * Ah[i, j]
    return Ah, bk, rank_tol * math.sqrt(sq)


@njit(cache=True, nogil=True)
def level_residual(Ah, bk, Zp, y, ar=None):
    """The level's rows at the point the levels above fixed: y0 = Zp Zpᵀ y (the kept part of y, Zp (n, p)
    the kept directions) and the residual rk = bk − Ah y0. Returns (rk (m,), y0 (n,))."""
    y0 = mv(Zp, mtv(Zp, y, ar), ar)
    rk = mv(Ah, y0, ar)
    for i in range(rk.shape[0]):
        rk[i] = bk[i] - rk[i]
    return rk, y0


@njit(cache=True, nogil=True)
def level_rank(s, m, threshold):
    """The level's rank: how many of its first min(len(s), m) singular values exceed ``threshold``."""
    rank = 0
    for i in range(min(s.shape[0], m)):
        if s[i] > threshold:
            rank += 1
    return rank


@njit(cache=True, nogil=True)
def level_step(U, s, V, rk, rank, eps, Z, whole, y0, ar=None):
    r"""The level's damped least-squares step (docs/theory.md §5.3, §9.1), its one definition: with the SVD
    Ah Z = U diag(s) Vᵀ (Z = I when ``whole``) and the residual rk of the rows at y0,
    β = U_rᵀ rk (r = ``rank``), ZV = Z V_r (n, r) and y_c = y0 + ZV diag(s/(s² + ε)) β (y_c = the
    step alone when ``whole``). Returns (y_c (n,), ZV, β (r,) undamped)."""
    beta = mtv(U[:, :rank], rk, ar)
    coef = take(ar, rank)
    for i in range(rank):
        coef[i] = s[i] / (s[i] * s[i] + eps) * beta[i]
    dk = V.shape[0]
    VrT = take2(ar, dk, rank)
    VrT[:] = V[:, :rank]
    ZV = VrT if whole else mm(Z, VrT, ar)
    y_c = mv(ZV, coef, ar)
    if not whole:
        for i in range(y_c.shape[0]):
            y_c[i] = y0[i] + y_c[i]
    return y_c, ZV, beta


@njit(cache=True, nogil=True)
def level_kept(Z, V, rank, whole, ar=None):
    """The freedom left below a level (docs/theory.md §5.3): Z V_{rank:} (V_{rank:} itself when ``whole``)."""
    dk = V.shape[0]
    rest = take2(ar, dk, dk - rank)
    rest[:] = V[:, rank:]
    return rest if whole else mm(Z, rest, ar)


@njit(cache=True, nogil=True)
def closed_form_stack(rows, metric, damping, limits, settings, out, cache, ar=None):
    """The closed-form cascade (see the module docstring).

    Args:
        rows: (A, b, w, offs): A (m, n) every level's rows stacked (unweighted); b (m,); w (m,)
            row weights > 0; offs (K+1,) int64 row offsets of the levels.
        metric: (L, has_L): L (n, n) lower Cholesky factor of the metric (ignored unless ``has_L``).
        damping: (dkind, dthr, dmax): dkind (K,) int64, 0 fixed damping ``dthr[k]``, 1 auto
            (threshold ``dthr[k]``, maximum ``dmax[k]``, :func:`auto_damping`).
        limits: (has_box, lb, ub, G, l, u, W, l_max): the box; G (p, n), l, u (p,) the inequality rows (p may be
            0); W (r, n), l_max (r,) rows J q̈ ≥ l known through bounds only (:func:`certified_violation`; r may be
            0): where they cannot be certified the status is :data:`ROWS_NEEDED` (the caller gives them exactly).
        settings: (3,) rank_tol, margin, feas_tol as ``PriorityQP`` (``PriorityQP._qp_params``).
        out: (x_out (n,), eps_out (K,), res (K,)): filled with q̈, each level's ε and its
            unweighted residual ‖A_k q̈ − b_k‖ (valid when the status is :data:`OK`).
        cache: (cA, cU, cs, cV, meta) the SVD cache of :func:`~hybrid_impedance.linalg.svd_cached` (first level).
        ar: the caller's arena (:mod:`hybrid_impedance.linalg`) for the intermediate arrays.

    Returns:
        status: :data:`OK`, :data:`FALLBACK` (some point needs ProxQP), :data:`INCONSISTENT` (crossed bounds) or
        :data:`ROWS_NEEDED`. Where the bounded rows are certified at every point the exact rows are checked, the
        result is the one the exact rows give, bit for bit (rows enter the cascade through its checks only).
    """
    A, b, w, offs = rows
    L, has_L = metric
    dkind, dthr, dmax = damping
    has_box, lb, ub, G, l, u, W_c, l_c = limits
    rank_tol, margin, feas_tol = settings[0], settings[1], settings[2]
    x_out, eps_out, res = out
    cA, cU, cs, cV, meta = cache
    n = A.shape[1]
    K = offs.shape[0] - 1
    eps_out[:] = 0.0
    res[:] = 0.0
    x = zeros(ar, n)
    if has_box:
        for i in range(n):
            if lb[i] > ub[i]:
                return INCONSISTENT
    for i in range(l.shape[0]):
        if l[i] > u[i]:
            return INCONSISTENT
    tiny = min(1e-11, 1e-2 * rank_tol)
    y = zeros(ar, n)
    Zp_all = take2(ar, n, n)  # the kept directions of the levels so far: its first p columns
    p = 0
    Z = zeros2(ar, n, n)
    for i in range(n):
        Z[i, i] = 1.0
    whole = True
    x_ok = violation(x, has_box, lb, ub, G, l, u) <= feas_tol
    if x_ok and not certified_violation(x, W_c, l_c) <= feas_tol:
        return ROWS_NEEDED
    for k in range(K):
        r0, r1 = offs[k], offs[k + 1]
        d = Z.shape[1]
        if r1 == r0 or d == 0:
            continue
        mk = r1 - r0
        sw = take(ar, mk)
        for i in range(mk):
            sw[i] = math.sqrt(w[r0 + i])
        Ah, bk, thresh = level_rows(A[r0:r1], b[r0:r1], sw, L, has_L, rank_tol, ar)
        if whole:
            ok, U, s, V = svd_cached(Ah, tiny, cA, cU, cs, cV, meta, ar)
            rk = bk
            y0 = y  # unused
        else:
            rk, y0 = level_residual(Ah, bk, Zp_all[:, :p], y, ar)
            ok, U, s, V = svd(mm(Ah, Z, ar), tiny, ar)
        if not ok:
            return FALLBACK
        rank = level_rank(s, Ah.shape[0], thresh)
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
        y_c, ZV, _ = level_step(U, s, V, rk, rank, eps, Z, whole, y0, ar)
        x_c = solve_lower_t_vec(L, y_c, ar) if has_L else y_c
        if not violation(x_c, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        if not certified_violation(x_c, W_c, l_c) < -margin:
            return ROWS_NEEDED
        y, x = y_c, x_c
        Zp_all[:, p : p + rank] = ZV
        p += rank
        Z = level_kept(Z, V, rank, whole, ar)
        whole = False
    # the minimum-W-norm point among the optima
    d = Z.shape[1]
    c = y if whole else mtv(Z, y, ar)
    big = 0.0
    ymax = 0.0
    for i in range(c.shape[0]):
        if abs(c[i]) > big:
            big = abs(c[i])
    for i in range(n):
        if abs(y[i]) > ymax:
            ymax = abs(y[i])
    if not x_ok or (d and big > 1e-12 * (1.0 + ymax)):
        if d:
            y_f = mv(Z, c, ar)
            for i in range(n):
                y_f[i] = y[i] - y_f[i]
        else:
            y_f = y
        x_f = solve_lower_t_vec(L, y_f, ar) if has_L else y_f
        if not violation(x_f, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        if not certified_violation(x_f, W_c, l_c) < -margin:
            return ROWS_NEEDED
        x = x_f
    for i in range(n):
        if not math.isfinite(x[i]):
            return FALLBACK
    for k in range(K):
        r0, r1 = offs[k], offs[k + 1]
        if r1 > r0:
            sq = 0.0
            for i in range(r0, r1):
                acc = 0.0
                for j in range(n):
                    acc += A[i, j] * x[j]
                ri = acc - b[i]
                sq += ri * ri
            res[k] = math.sqrt(sq)
    x_out[:] = x
    return OK


@njit(cache=True, nogil=True)
def _upper(d, v, T):
    """Largest constant a with q + v t + ½ a t² ≤ q_max on [0, T] (d = q_max − q, docs/theory.md §9.2): the
    end-of-horizon rule 2(d − vT)/T², or −v²/(2d) when the joint must stop inside the horizon
    (d > 0, vT > 2d); at or beyond the limit (d ≤ 0) the end-of-horizon rule (back at it after T)."""
    end = 2.0 * (d - v * T) / (T * T)
    if d > 0.0 and v > 0.0 and v * T > 2.0 * d:
        brake = -(v * v) / (2.0 * d)
        end = brake if brake > -_BIG else -_BIG
    return end


@njit(cache=True, nogil=True)
def viable_upper(d, v, T, a):
    r"""Largest constant q̈ over the next T [s] after which a joint braking at a [rad/s²] still stops before its
    limit (d = q_max − q; docs/theory.md §9.2, Del Prete 2018): the state after T must satisfy
    q̇' ≤ 0 or q̇'² ≤ 2a (d − T q̇ − ½T² q̈) with q̇' = q̇ + T q̈, i.e. q̈ ≤ max(−q̇/T, r₊) with r₊ the larger
    root of T² q̈² + T(2q̇ + aT) q̈ + q̇² + 2a(T q̇ − d) = 0, or −q̇/T when there is none (a state moving too
    fast to stop: brake in one step). +inf for a = inf (no viability bound: the horizon rule alone)."""
    if a == math.inf:
        return math.inf
    stop = -v / T
    B = T * (2.0 * v + a * T)
    C = v * v + 2.0 * a * (T * v - d)
    disc = B * B - 4.0 * T * T * C
    if disc < 0.0:
        return stop
    root = (math.sqrt(disc) - B) / (2.0 * T * T)
    return root if root > stop else stop


@njit(cache=True, nogil=True)
def velocity_bound(v, v_max, Tv):
    """(lower, upper) bound on q̈ [rad/s²] of one joint that keeps |q̇ + q̈ T_v| ≤ v_max (docs/theory.md §9.2):
    ((−v_max − q̇)/T_v, (v_max − q̇)/T_v)."""
    return (-v_max - v) / Tv, (v_max - v) / Tv


@njit(cache=True, nogil=True)
def velocity_bounds(v, v_max, Tv, lb, ub):
    """Fill lb, ub (n,) with :func:`velocity_bound` of each joint: the velocity part of :func:`joint_bounds`' box,
    the box best effort gives up last (``PriorityQP.solve``'s outer box)."""
    for i in range(v.shape[0]):
        lb[i], ub[i] = velocity_bound(v[i], v_max[i], Tv)


@njit(cache=True, nogil=True)
def lower_position_bound(d, v, T, a):
    """The smallest constant q̈ [rad/s²] that keeps a coordinate above its lower limit over the horizon T [s]
    (d = q − q_min, v its rate): the horizon rule −:func:`_upper` (d, −v, T) and, for a finite braking capability
    a, the viable rule −:func:`viable_upper` (d, −v, T, a) (docs/theory.md §9.2). A joint's lower bound in
    :func:`joint_bounds`, a pair's distance in :func:`clearance_rows`."""
    lb = -_upper(d, -v, T)
    if a != math.inf:
        lb = max(lb, -viable_upper(d, -v, T, a))
    return lb


@njit(cache=True, nogil=True)
def clearance_rows(d, d_dot, drift, d_s, brake, T, l):
    r"""Fill l (k,) with the collision rows' lower bounds (docs/theory.md §9.2): J_c q̈ ≥ l = b − h with
    b = :func:`lower_position_bound` (d − d_s, ḋ, T, a) on each pair's distance d (k,) [m], rate ḋ (k,) and drift
    h (k,) (``CollisionModel.near``), the safety distance d_s [m], braking a [m/s²] (inf: the horizon rule) and the
    horizon T [s]. Returns l."""
    for i in range(d.shape[0]):
        l[i] = lower_position_bound(d[i] - d_s, d_dot[i], T, brake) - drift[i]
    return l


@njit(cache=True, nogil=True)
def certified_clearance_rows(d, rate, drift, d_s, brake, T, l_max):
    r"""Fill l_max (k,) with bounds of the collision rows' :func:`clearance_rows` from bounds of the pairs' distance
    rates abs(ḋ) ≤ rate (k,) and drifts abs(h) ≤ drift (k,) (``CollisionModel.near_bounds``): l ≤ l_max =
    :func:`lower_position_bound` (d − d_s, −rate, T, a) + drift (that bound grows as ḋ falls); +inf for a pair
    within 1 mm (its rows are always given exactly). Returns l_max."""
    for i in range(d.shape[0]):
        if d[i] <= 1e-3:
            l_max[i] = math.inf
        else:
            l_max[i] = lower_position_bound(d[i] - d_s, -rate[i], T, brake) + drift[i]
    return l_max


@njit(cache=True, nogil=True)
def joint_bounds(q, v, q_min, q_max, v_max, brake, T, Tv, lb, ub):
    """Fill lb, ub (n,) with the box of :func:`~hybrid_impedance.qp.joint_acceleration_bounds` (whose docstring
    gives the rules; without ``a_max``) for trusted inputs: q, v, q_min, q_max, v_max, brake (n,) (the braking
    capability of :func:`viable_upper` [rad/s²], inf: the horizon rule alone), horizons T, Tv [s]."""
    n = q.shape[0]
    for i in range(n):
        qi, vi, lo, hi, a = q[i], v[i], q_min[i], q_max[i], brake[i]
        ub_p = _upper(hi - qi, vi, T)
        if a != math.inf:  # viable: the joint can still stop before the limit it moves towards
            ub_p = min(ub_p, viable_upper(hi - qi, vi, T, a))
        lb_p = lower_position_bound(qi - lo, vi, T, a)
        if lb_p > ub_p:
            up = vi > 0.0 if vi != 0.0 else (hi - qi) <= (qi - lo)
            if up:
                lb_p = ub_p
            else:
                ub_p = lb_p
        lb_v, ub_v = velocity_bound(vi, v_max[i], Tv)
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
def stacked_rows(G, l, u, G2, l2, ar=None):
    """The inequality rows l ≤ G q̈ ≤ u (p, n) followed by l2 ≤ G2 q̈ (p2, n) (u = +inf there): (G, l, u) of
    p + p2 rows, in the arena."""
    p, n = G.shape
    p2 = G2.shape[0]
    Gs = take2(ar, p + p2, n)
    ls = take(ar, p + p2)
    us = take(ar, p + p2)
    for i in range(p):
        for j in range(n):
            Gs[i, j] = G[i, j]
        ls[i] = l[i]
        us[i] = u[i]
    for i in range(p2):
        for j in range(n):
            Gs[p + i, j] = G2[i, j]
        ls[p + i] = l2[i]
        us[p + i] = math.inf
    return Gs, ls, us


@njit(cache=True, nogil=True)
def torque_rows_between(G, c, tau_lo, tau_hi, ar=None):
    """(G, l, u) of the torque rows τ_lo ≤ G q̈ + c ≤ τ_hi, i.e. l = τ_lo − c, u = τ_hi − c (docs/theory.md §9.2):
    the one definition, behind :func:`~hybrid_impedance.qp.torque_limit_rows` and :func:`torque_rows`."""
    n = c.shape[0]
    lo = take(ar, n)
    up = take(ar, n)
    for i in range(n):
        lo[i] = tau_lo[i] - c[i]
        up[i] = tau_hi[i] - c[i]
    return G, lo, up


@njit(cache=True, nogil=True)
def torque_rows(G, c, tau_hi, has_tau, ar=None):
    """(G, l, u) of the torque rows −τ_hi − c ≤ G q̈ ≤ τ_hi − c (:func:`torque_rows_between` with τ_lo = −τ_hi),
    or empty rows on G's n columns without torque limits."""
    n = G.shape[1]
    if not has_tau:
        return zeros2(ar, 0, n), zeros(ar, 0), zeros(ar, 0)
    neg = take(ar, n)
    for i in range(n):
        neg[i] = -tau_hi[i]
    return torque_rows_between(G, c, neg, tau_hi, ar)
