r"""The reference stack's levels compiled (private): ``PriorityQP._stack`` in one call, DAQP per QP.

:func:`stack_levels` runs the levels and the regularisation stage of the reference stack
(docs/theory.md §5.3, §9.1) exactly as ``PriorityQP._stack`` writes them — the same level pieces of
:mod:`hybrid_impedance.qp.kernels` (rows, residual, rank, step, kept freedom), the same QP of each stage
(kept equalities, box and rows widened to contain a known feasible point), the same retry that holds the
limits active at x when a level stalls, the same freezing of the strongly active limits — with DAQP's C
solver called directly (:func:`hybrid_impedance.qp._daqp_c.slot_solve`). Its warm starts follow the slots of
``QPCache`` (one per stage, kept equalities and infeasibility test, for a given row count and box): the
caller keeps one :func:`warm_table` per (row count, box). Equal to the Python levels to round-off
(``tests/test_qp.py``: BLAS and LAPACK products there, loops here); used where DAQP's C API is available.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..linalg import solve_lower, solve_lower_t_vec
from . import kernels as kern
from ._daqp_c import slot_solve

_JIT = {"cache": True, "nogil": True}

#: A level's record status: solved, not run (best effort stopped above it), or DAQP's exit flag (:data:`NON_FINITE`:
#: a solved QP with a non-finite solution); ``qp.solver.level_status`` names them.
SOLVED, NOT_RUN, NON_FINITE = 100, 101, -100
#: Columns of a level's record: status, iterations, ε, used a QP (0/1), feasible (0/1).
R_STATUS, R_ITERS, R_EPS, R_USED_QP, R_FEASIBLE = range(5)


def warm_table(stages: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The warm starts of the level QPs of one (row count, box), per stage, number of kept equalities and
    infeasibility test (as ``QPCache``'s keys): x (stages, n + 1, 2, n), a ready flag and a used flag (the key
    has been solved: a slot of ``QPCache``) (stages, n + 1, 2) int8."""
    return (np.zeros((stages, n + 1, 2, n)), np.zeros((stages, n + 1, 2), dtype=np.int8),
            np.zeros((stages, n + 1, 2), dtype=np.int8))


@njit(**_JIT)
def _violation(x, cons):
    has_box, lb, ub, G, l, u = cons
    if not has_box and G.shape[0] == 0:
        return -math.inf
    return kern.violation(x, has_box, lb, ub, G, l, u)


@njit(**_JIT)
def _qp(stage, P, g, metric, Zp, y, x, x_ok, cons, warm, bufs):
    """``PriorityQP._qp``: one QP keeping Zpᵀ Lᵀ q̈ = Zpᵀ y, box and rows widened to contain x when x is known
    feasible (``x_ok``). Returns (solved, DAQP flag or NON_FINITE, iterations, x, z: the rows' multipliers then
    the box's)."""
    L, has_L, _ = metric
    has_box, lb, ub, G, l, u = cons
    n, n_in, p = P.shape[0], G.shape[0], Zp.shape[1]
    if x_ok:
        if has_box:
            lb, ub = np.minimum(lb, x), np.maximum(ub, x)
        if n_in:
            Gx = G @ x
            l, u = np.minimum(l, Gx), np.maximum(u, Gx)
    if p:
        E = np.ascontiguousarray((L @ Zp if has_L else Zp).T)
        e = np.ascontiguousarray(Zp.T) @ y
    else:
        E, e = np.zeros((0, n)), np.zeros(0)
    detect = 0 if x_ok else 1
    wx, wok, used = warm
    used[stage, p, detect] = 1
    ready = wok[stage, p, detect] != 0
    if ready:
        bufs[6][:] = wx[stage, p, detect]
    flag, iters = slot_solve((P, g, E, e, G, l, u, lb, ub), has_box, ready, bufs)
    m_box = n if has_box else 0
    m = m_box + p + n_in
    xq = bufs[7][:n].copy()
    lam = bufs[8][:m]
    solved = flag == 1 or flag == 2
    if solved:
        for i in range(n):
            if not math.isfinite(xq[i]):
                solved = False
                flag = NON_FINITE
    wok[stage, p, detect] = 1 if solved else 0
    if solved:
        wx[stage, p, detect] = xq
    z = np.empty(m - p)
    z[: n_in] = lam[m_box + p:]
    z[n_in:] = lam[:m_box]
    return solved, flag, iters, xq, z


@njit(**_JIT)
def _active_rows(x, cons, z, has_z, active_tol):
    """``PriorityQP._active_rows``: the limit rows (in q̈) active at x; with multipliers z (``has_z``), only the
    strongly active ones (|z_c| above ``active_tol`` relative to the largest). Returns the rows (count, n)."""
    has_box, lb, ub, G, l, u = cons
    n, n_in = x.shape[0], G.shape[0]
    nc = (n if has_box else 0) + n_in
    C = np.zeros((nc, n))
    lo, hi = np.empty(nc), np.empty(nc)
    o = 0
    if has_box:
        for i in range(n):
            C[i, i] = 1.0
            lo[i], hi[i] = lb[i], ub[i]
        o = n
    for i in range(n_in):
        C[o + i] = G[i]
        lo[o + i], hi[o + i] = l[i], u[i]
    act = np.zeros(nc, dtype=np.bool_)
    if not has_z:
        v = C @ x
        for i in range(nc):
            tol = 1e-8 * (1.0 + abs(v[i]))
            act[i] = abs(v[i] - hi[i]) <= tol or abs(v[i] - lo[i]) <= tol
    else:
        zz = z
        if has_box and n_in:
            zz = np.concatenate((z[n_in:], z[:n_in]))
        big = 1.0
        for i in range(nc):
            big = max(big, abs(zz[i]))
        for i in range(nc):
            act[i] = abs(zz[i]) > active_tol * big
    count = 0
    for i in range(nc):
        if act[i]:
            count += 1
    R = np.empty((count, n))
    c = 0
    for i in range(nc):
        if act[i]:
            R[c] = C[i]
            c += 1
    return R


@njit(**_JIT)
def _freeze_rows(R, metric, Zp, Z, rank_tol):
    """``PriorityQP._freeze_rows``: the free directions along which the rows R vary move into the kept set."""
    L, has_L, _ = metric
    if R.shape[0] == 0 or Z.shape[1] == 0:
        return Zp, Z
    Ry = np.ascontiguousarray(solve_lower(L, np.ascontiguousarray(R.T)).T) if has_L else R.copy()
    for i in range(Ry.shape[0]):
        s = 0.0
        for j in range(Ry.shape[1]):
            s += Ry[i, j] * Ry[i, j]
        s = math.sqrt(s)
        for j in range(Ry.shape[1]):
            Ry[i, j] /= s
    _, s, Vt = np.linalg.svd(Ry @ Z)
    r = 0
    for i in range(s.shape[0]):
        if s[i] > rank_tol:
            r += 1
    if r == 0:
        return Zp, Z
    V = np.ascontiguousarray(Vt.T)
    return (np.hstack((Zp, Z @ np.ascontiguousarray(V[:, :r]))), Z @ np.ascontiguousarray(V[:, r:]))


@njit(**_JIT)
def stack_levels(data, metric, cons, start, settings, damping, warm, bufs, records):
    """``PriorityQP._stack``: the levels, then the regularisation stage; stops at the first failure.

    Args:
        data: (A (m, n), b (m,), sw (m,), offs (K+1,) int64): every level's rows, right-hand sides and square
            roots of their weights, stacked.
        metric: (L (n, n) lower factor of W (read if ``has_L``), has_L, W (n, n)).
        cons: (has_box, lb, ub (n,), G (p, n), l, u (p,)): the limits (p may be 0).
        start: (has_start, x0 (n,)): the point the levels start from (0 without one).
        settings: (rank_tol, margin, closed_form, feas_tol, active_tol) as ``PriorityQP``'s.
        damping: (dkind (K,) int64, dthr, dmax (K,)): each level's ε, fixed or automatic (``AutoDamping``).
        warm: :func:`warm_table` of this row count and box (read and updated: the slots' warm starts).
        bufs: the buffers of ``_daqp_c.slot_solve`` sized for n variables, n equalities and p rows with the box.
        records: (K + 1, 5) written: per level run, its :data:`R_STATUS` … :data:`R_FEASIBLE`.

    Returns:
        (x (n,), levels run, fail (−1: none), fail status (DAQP flag), x_ok).
    """
    A, b, sw, offs = data
    L, has_L, Wm = metric
    rank_tol, margin, closed_form, feas_tol, active_tol = settings
    dkind, dthr, dmax = damping
    n = A.shape[1]
    K = offs.shape[0] - 1
    Lc = L if has_L else np.zeros((0, 0))
    has_start, x0 = start
    if has_start:
        x = x0.copy()
        y = np.ascontiguousarray(L.T) @ x if has_L else x.copy()
    else:
        x, y = np.zeros(n), np.zeros(n)
    Zp = np.zeros((n, 0))
    Z = np.eye(n)
    whole = True
    x_ok = _violation(x, cons) <= feas_tol
    run = 0
    for k in range(K):
        Ak, bk, swk = A[offs[k]: offs[k + 1]], b[offs[k]: offs[k + 1]], sw[offs[k]: offs[k + 1]]
        rec = records[k]
        rec[:] = 0.0
        rec[R_STATUS], rec[R_FEASIBLE] = SOLVED, 1.0
        run = k + 1
        if Ak.shape[0] == 0 or Z.shape[1] == 0:
            continue
        Ah, bh, thresh = kern.level_rows(np.ascontiguousarray(Ak), np.ascontiguousarray(bk),
                                         np.ascontiguousarray(swk), Lc, has_L, rank_tol)
        iters, used_qp, retried, has_z = 0, False, False, False
        z = np.zeros(0)
        eps, rank = 0.0, 0
        ZV, V = np.zeros((n, 0)), np.zeros((n, n))
        while True:
            if whole:
                U, s, Vt = np.linalg.svd(Ah)
                r_k, y0 = bh, y
            else:
                r_k, y0 = kern.level_residual(Ah, bh, Zp, y)
                U, s, Vt = np.linalg.svd(Ah @ Z)
            rank = kern.level_rank(s, Ah.shape[0], thresh)
            eps = 0.0
            if dkind[k] == 1:
                eps = kern.auto_damping(s[rank - 1], dthr[k], dmax[k]) if rank else 0.0
            else:
                eps = dthr[k]
            if rank == 0:
                break
            V = np.ascontiguousarray(Vt.T)
            y_c, ZV, beta = kern.level_step(np.ascontiguousarray(U), s, V, r_k, rank, eps, Z, whole, y0)
            x_c = solve_lower_t_vec(L, y_c) if has_L else y_c
            if closed_form and _violation(x_c, cons) < -margin:
                y, x = y_c, x_c
                break
            M = ZV * s[:rank]
            if has_L:
                M = L @ M
            P = M @ M.T
            if eps > 0.0:
                P += eps * Wm
            ok, flag, it, xq, z = _qp(k, P, -(M @ beta), metric, Zp, y, x, x_ok, cons, warm, bufs)
            has_z = True
            iters += it
            used_qp = True
            if ok:
                x = xq
                y = np.ascontiguousarray(L.T) @ x if has_L else x.copy()
                break
            if not x_ok or retried:
                rec[R_STATUS], rec[R_ITERS], rec[R_EPS], rec[R_USED_QP], rec[R_FEASIBLE] = flag, iters, eps, 1.0, 0.0
                return x, run, k, flag, x_ok
            retried, has_z = True, False
            Zp, Z = _freeze_rows(_active_rows(x, cons, z, False, active_tol), metric, Zp, Z, rank_tol)
            whole = False
            if Z.shape[1] == 0:
                rank = 0
                break
        x_ok = True
        if rank:
            Zp = np.hstack((Zp, np.ascontiguousarray(ZV)))
            Z = np.ascontiguousarray(kern.level_kept(Z, V, rank, whole))
            whole = False
            if has_z and eps == 0.0 and Z.shape[1]:
                Zp, Z = _freeze_rows(_active_rows(x, cons, z, True, active_tol), metric, Zp, Z, rank_tol)
        rec[R_ITERS], rec[R_EPS], rec[R_USED_QP] = iters, eps, 1.0 if used_qp else 0.0
    # the regularisation stage: the minimum-W-norm point among the optima
    d = Z.shape[1]
    c = y if whole else (np.ascontiguousarray(Z.T) @ y if d else np.zeros(0))
    big_c, big_y = 0.0, 0.0
    for i in range(c.shape[0]):
        big_c = max(big_c, abs(c[i]))
    for i in range(n):
        big_y = max(big_y, abs(y[i]))
    if not x_ok or (d and big_c > 1e-12 * (1.0 + big_y)):
        y_f = y - Z @ c if d else y
        x_f = solve_lower_t_vec(L, y_f) if has_L else y_f
        if closed_form and _violation(x_f, cons) < -margin:
            x = x_f
        else:
            ok, flag, _, xq, _ = _qp(K, Wm, np.zeros(n), metric, Zp, y, x, x_ok, cons, warm, bufs)
            if ok:
                x = xq
            elif not x_ok:
                return x, run, 0, flag, False
    return x, run, -1, 0, x_ok


#: Outcomes of :func:`solve_levels`: every level solved; best effort; infeasible with ``on_infeasible="raise"``
#: (the caller raises through the Python reference).
FEASIBLE, BEST_EFFORT, MUST_RAISE = 0, 1, 2


def best_effort_table(n: int, n_in: int) -> tuple:
    """The QPs of best effort for n variables and n_in rows: the box softening's (2n variables, n + n_in rows; x
    (2, 2, 2n), ready and used flags (2, 2) per stage and box) and the least-violation one's (n + n_in variables;
    x (n + n_in,), flags (1,)), each with DAQP buffers (``_daqp_c.SlotBuffers`` as tuples)."""
    from . import _backend, _daqp_c

    def bufs(nv: int, rows: int) -> tuple:
        b = _daqp_c.SlotBuffers(nv, 0, rows, True, _backend.DAQP_PRIMAL_TOL, _backend.MAX_ITER)
        return (b.H, b.f, b.A, b.bu, b.bl, b.sense, b.start, b.x, b.lam, b.prob, b.res, b.work, b.st)

    flags = lambda *shape: np.zeros(shape, dtype=np.int8)  # noqa: E731
    return ((np.zeros((2, 2, 2 * n)), flags(2, 2), flags(2, 2)), bufs(2 * n, n + n_in),
            (np.zeros((1, n + n_in)), flags(1), flags(1)), bufs(n + n_in, n_in))


@njit(**_JIT)
def _plain_qp(P, C, l, u, lb, ub, has_box, warm, slot, bufs):
    """One QP min ½xᵀPx s.t. l ≤ Cx ≤ u (and the box lb ≤ x ≤ ub), warm-started from the slot's last solution:
    (solved, x) as ``DaqpSlot.solve``."""
    wx, wok, used = warm
    nv = P.shape[0]
    used[slot] = 1
    ready = wok[slot] != 0
    if ready:
        bufs[6][:] = wx[slot]
    flag, _ = slot_solve((P, np.zeros(nv), np.zeros((0, nv)), np.zeros(0), C, l, u, lb, ub), has_box, ready, bufs)
    x = bufs[7][:nv].copy()
    solved = flag == 1 or flag == 2
    for i in range(nv):
        if not math.isfinite(x[i]):
            solved = False
    wok[slot] = 1 if solved else 0
    if solved:
        wx[slot] = x
    return solved, x


@njit(**_JIT)
def phase1(Wm, cons, mu, warm, bufs):
    r"""``PriorityQP._phase1``: the least-violation point min ½‖s‖² + ½μ‖x‖²_W s.t. l ≤ Gx − s ≤ u, box on x;
    the box's clip of 0 when there are no rows or the QP fails."""
    has_box, lb, ub, G, l, u = cons
    n, m = Wm.shape[0], G.shape[0]
    x0 = np.zeros(n)
    if has_box:
        for i in range(n):
            x0[i] = min(max(0.0, lb[i]), ub[i])
    if m == 0:
        return x0
    nv = n + m
    P = np.zeros((nv, nv))
    P[:n, :n] = mu * Wm
    C = np.zeros((m, nv))
    for i in range(m):
        P[n + i, n + i] = 1.0
        C[i, :n] = G[i]
        C[i, n + i] = -1.0
    lbx, ubx = np.full(nv, -np.inf), np.full(nv, np.inf)
    if has_box:
        lbx[:n], ubx[:n] = lb, ub
    wx, wok, used = warm
    ok, xs = _plain_qp(P, C, l, u, lbx, ubx, has_box, (wx[:, :nv], wok, used), 0, bufs)
    return xs[:n].copy() if ok else x0


@njit(**_JIT)
def soften_box(Wm, cons, outer, settings, warm, bufs, soft):
    r"""``PriorityQP._soften_box``: the least box violation the rows allow, min ½‖s‖² + ½μ‖x‖²_W s.t.
    lb ≤ x − s ≤ ub and l ≤ Gx ≤ u (rows hard), first with the outer box hard on x, then softening it too.
    Returns (found, x*, lb', ub') with the box widened to x* (by ``pad``); ``soft`` (n, 3) int8 gets, per joint,
    lower softened, upper softened, and the inner box alone (the outer box held)."""
    has_box, lb, ub, G, l, u = cons
    has_outer, olb, oub = outer
    feas_tol, mu, pad = settings[3], settings[5], settings[6]
    n, m = Wm.shape[0], G.shape[0]
    soft[:] = 0
    if not has_box:
        return False, np.zeros(n), lb, ub
    P = np.zeros((2 * n, 2 * n))
    P[:n, :n] = mu * Wm
    C = np.zeros((n + m, 2 * n))
    for i in range(n):
        P[n + i, n + i] = 1.0
        C[i, i], C[i, n + i] = 1.0, -1.0
    for i in range(m):
        C[n + i, :n] = G[i]
    for k in range(2 if has_outer else 1):
        inner = has_outer and k == 0  # (lb, ub) softened, the outer box hard on x
        lo, hi = np.empty(n + m), np.empty(n + m)
        lo[:n] = lb if inner or not has_outer else olb
        hi[:n] = ub if inner or not has_outer else oub
        lo[n:], hi[n:] = l, u
        lbz, ubz = np.full(2 * n, -np.inf), np.full(2 * n, np.inf)
        if inner:
            lbz[:n], ubz[:n] = olb, oub
        wx, wok, used = warm
        b = 1 if inner else 0
        ok, z = _plain_qp(P, C, lo, hi, lbz, ubz, inner, (wx[k], wok[k], used[k]), b, bufs)
        if not ok:
            continue
        x = z[:n].copy()
        rows_ok = True
        for i in range(m):
            gx = 0.0
            for j in range(n):
                gx += G[i, j] * x[j]
            scale = 1.0 + abs(gx)
            if gx < l[i] - feas_tol * scale or gx > u[i] + feas_tol * scale:
                rows_ok = False
        if not rows_ok:
            continue
        lb2, ub2 = lb.copy(), ub.copy()
        for i in range(n):
            tol = feas_tol * (1.0 + abs(x[i]))
            if x[i] < lb[i] - tol:
                lb2[i] = x[i] - pad
            if x[i] > ub[i] + tol:
                ub2[i] = x[i] + pad
            if lb2[i] != lb[i] or ub2[i] != ub[i]:
                soft[i, 0] = 1 if lb2[i] != lb[i] else 0
                soft[i, 1] = 1 if ub2[i] != ub[i] else 0
                soft[i, 2] = 1 if inner or (has_outer and olb[i] <= x[i] <= oub[i]) else 0
        return True, x, lb2, ub2
    return False, np.zeros(n), lb, ub


@njit(**_JIT)
def solve_levels(data, metric, cons, outer, settings, damping, tables, records, soft):
    """``PriorityQP._solve_checked`` on consistent bounds (lb ≤ ub, l ≤ u): the levels (:func:`stack_levels`), from
    the least-violation point (:func:`phase1`) when no level finds a feasible one, then best effort
    (``PriorityQP._relaxed``: the box softened by the least amount the rows allow, :func:`soften_box`, else the
    rows widened to the least-violation point) and the levels again.

    Args: as :func:`stack_levels`, with outer (has_outer, outer lb, outer ub) the box best effort softens after
    (lb, ub); settings (rank_tol, margin, closed_form, feas_tol, active_tol, μ of phase 1, pad of a relaxed bound,
    raise: 1.0 for ``on_infeasible="raise"``); tables (warm, buffers) of the levels then :func:`best_effort_table`;
    records (K + 1, 5) each level's record at the end (status :data:`NOT_RUN` where best effort stopped above it);
    soft (n, 3) int8 the joints whose bounds best effort softened (:func:`soften_box`).

    Returns:
        (x (n,), :data:`FEASIBLE`, :data:`BEST_EFFORT` or :data:`MUST_RAISE`, x* (n,): the point best effort
        relaxed the limits to (where ``soft`` marks a softened bound, x*'s entry is the bound's new value)).
    """
    A, offs = data[0], data[3]
    Wm = metric[2]
    warm, bufs, s_warm, s_bufs, p_warm, p_bufs = tables
    feas_tol, mu = settings[3], settings[5]
    must_raise = settings[7] != 0.0
    K = offs.shape[0] - 1
    n = A.shape[1]
    soft[:] = 0
    lev = settings[:5]
    x, run, fail, flag, x_ok = stack_levels(data, metric, cons, (False, np.zeros(n)), lev, damping, warm, bufs,
                                            records)
    has_star, x_star = False, np.zeros(n)
    if fail >= 0 and not x_ok:
        x_star = phase1(Wm, cons, mu, p_warm, p_bufs)
        has_star = True
        if _violation(x_star, cons) <= feas_tol:
            x, run, fail, flag, x_ok = stack_levels(data, metric, cons, (True, x_star), lev, damping, warm, bufs,
                                                    records)
    if fail < 0:
        return x, FEASIBLE, x_star
    if must_raise:
        return x, MUST_RAISE, x_star
    if x_ok:  # the levels above the failing one solved and feasible: the rest dropped
        for k in range(run, K):
            records[k, :] = 0.0
            records[k, R_STATUS] = NOT_RUN
        return x, BEST_EFFORT, x_star
    first = records[fail].copy()
    first[R_STATUS] = flag
    has_box, lb, ub, G, l, u = cons
    found, xs, lb2, ub2 = soften_box(Wm, cons, outer, settings, s_warm, s_bufs, soft)
    if found:
        x_star, relaxed = xs, (has_box, lb2, ub2, G, l, u)
    else:
        if not has_star:
            x_star = phase1(Wm, cons, mu, p_warm, p_bufs)
        l2, u2 = l.copy(), u.copy()
        pad = settings[6]
        for i in range(G.shape[0]):
            gx = 0.0
            for j in range(n):
                gx += G[i, j] * x_star[j]
            if gx < l[i]:
                l2[i] = gx - pad
            if gx > u[i]:
                u2[i] = gx + pad
        relaxed = (has_box, lb, ub, G, l2, u2)
    x, run2, fail2, _, x_ok2 = stack_levels(data, metric, relaxed, (True, x_star), lev, damping, warm, bufs,
                                            records)
    if fail2 >= 0 and not x_ok2:
        x = x_star
        run2 = 0
    for k in range(run2, K):
        records[k, :] = 0.0
        records[k, R_STATUS] = NOT_RUN
    for k in range(K):
        records[k, R_FEASIBLE] = 0.0
    f_rec = first.copy()
    f_rec[R_FEASIBLE] = 0.0
    if (fail2 < 0 or fail2 > fail) and fail < run2:
        f_rec[R_ITERS], f_rec[R_EPS], f_rec[R_USED_QP] = records[fail, R_ITERS], records[fail, R_EPS], \
            records[fail, R_USED_QP]
    elif fail2 < 0 or fail2 > fail:  # (that level not run: a not-run record's zeros)
        f_rec[R_ITERS], f_rec[R_EPS], f_rec[R_USED_QP] = 0.0, 0.0, 0.0
    records[fail] = f_rec
    return x, BEST_EFFORT, x_star
