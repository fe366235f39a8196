r"""Compiled (numba) kernels of the QP stack's hot path (private).

Two kernels, both ``njit(cache=True)`` and called with contiguous float64 arrays:

* :func:`closed_form_stack` — the closed-form prioritised cascade of
  :class:`~hybrid_impedance.qp.PriorityQP` (module docstring of
  :mod:`hybrid_impedance.qp.solver`): whitening by the metric's Cholesky factor,
  per level the SVD of the rows restricted to the remaining freedom, the
  rank-revealing kept set, the (auto) damping, the damped least-squares step,
  the feasibility check against the box and the inequality rows, and the final
  minimum-W-norm stage; then the unweighted residual of every level. It is the
  same computation as ``PriorityQP._stack`` takes when every level is solved in
  closed form (the same operations, with a Jacobi SVD in place of LAPACK's gesdd:
  equal up to rounding, see :func:`_svd`). When
  a point fails the feasibility check (a level or the final stage needs ProxQP),
  or the bounds are crossed, it reports so and the caller runs the reference
  Python stack instead, which then does exactly what it always did.
* :func:`joint_bounds` — :func:`~hybrid_impedance.qp.joint_acceleration_bounds`
  without its validation and without ``a_max``, element by element.

The inputs are trusted: the callers validate at the public boundary.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..subspaces._kernels import cholesky_lower as _cholesky
from ..subspaces._kernels import log3 as _log3

# small products and triangular solves shared with the subspace kernels
from ..subspaces._kernels import mm as _mm
from ..subspaces._kernels import mtv as _mtv
from ..subspaces._kernels import mv as _mv
from ..subspaces._kernels import solve_lower_t_vec as _lt_solve
from ..subspaces._kernels import solve_lower_vec as _l_solve
from ..subspaces._kernels import symmetrize_upper as _symmetrize_upper

__all__ = ["FALLBACK", "INCONSISTENT", "OK", "closed_form_stack", "joint_bounds"]

#: Status codes of :func:`closed_form_stack`.
OK, FALLBACK, INCONSISTENT = 0, 1, 2

_BIG = np.finfo(np.float64).max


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
        Gx = _mv(G, x)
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
def _whiten(A, L):
    """A L⁻ᵀ (each row r ↦ L⁻¹ r by forward substitution)."""
    m, n = A.shape
    out = np.empty((m, n))
    for i in range(m):
        for j in range(n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[j, k] * out[i, k]
            out[i, j] = acc / L[j, j]
    return out


@njit(cache=True, nogil=True)
def _svd(A, tiny):
    """:func:`_svd_from` the identity (A's own columns)."""
    return _svd_from(A, tiny, np.zeros((0, 0)), False)


@njit(cache=True, nogil=True)
def _svd_from(A, tiny, V0, warm):
    """Thin SVD of a small matrix by one-sided (Hestenes) Jacobi rotations.

    Returns ``(ok, U, s, V)``: s (d,) the column norms of A V in descending order (the
    singular values, padded with ~0 when m < d), V (d, d) orthogonal with A V = U diag(s),
    and U (m, d) whose columns are normalised where s > 0 (zero columns elsewhere); ``ok``
    is False if the sweeps did not converge (the caller then falls back).

    A column whose norm falls below ``tiny`` · ‖A‖_F is numerically null: it is not
    rotated further (it is rounding noise; rotating against it would never converge),
    so its singular value is reported as at most about ``tiny`` · ‖A‖_F. The callers
    pass ``tiny`` a hundred times below their rank tolerance, so such a direction is
    always in the released null space. Otherwise a pair is rotated until its columns
    are orthogonal to m·ε relative.

    ``warm``: the rotations start from the orthogonal V0 (d, d) instead of the identity (the
    columns of A V0): with the previous control step's V, whose columns are nearly A's right
    singular vectors, one or two sweeps instead of about six. The result is an SVD of A
    just the same (to rounding; singular vectors up to sign, as above).

    For the sizes of a task level (a few rows, ≤ a few dozen columns) this is several
    times faster than LAPACK's gesdd, whose set-up dominates at this size, and it has
    high relative accuracy (Demmel & Veselić); the singular values agree with gesdd's to
    rounding, the singular vectors up to sign (and to a rotation inside a repeated
    singular value), which the cascade's results do not depend on.
    """
    m, d = A.shape
    if warm:
        W = _mm(A, V0)
        V = V0.copy()
    else:
        W = A.copy()
        V = np.eye(d)
    total = 0.0
    for k in range(m):
        for i in range(d):
            total += A[k, i] * A[k, i]
    floor = tiny * tiny * total
    tol = max(m, 1) * 2.220446049250313e-16
    ok = False
    sq = np.empty(d)  # squared column norms: exact at the start of a sweep, updated by each rotation
    for _sweep in range(60):
        rotated = False
        for i in range(d):
            acc = 0.0
            for k in range(m):
                acc += W[k, i] * W[k, i]
            sq[i] = acc
        for i in range(d - 1):
            for j in range(i + 1, d):
                alpha = sq[i]
                beta = sq[j]
                if alpha <= floor or beta <= floor:
                    continue
                gamma = 0.0
                for k in range(m):
                    gamma += W[k, i] * W[k, j]
                if abs(gamma) <= tol * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = 1.0 / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                if zeta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(1.0 + t * t)
                sn = c * t
                sq[i] = alpha - t * gamma
                sq[j] = beta + t * gamma
                for k in range(m):
                    wi = W[k, i]
                    wj = W[k, j]
                    W[k, i] = c * wi - sn * wj
                    W[k, j] = sn * wi + c * wj
                for k in range(d):
                    vi = V[k, i]
                    vj = V[k, j]
                    V[k, i] = c * vi - sn * vj
                    V[k, j] = sn * vi + c * vj
        if not rotated:
            ok = True
            break
    norms = np.empty(d)
    for i in range(d):
        acc = 0.0
        for k in range(m):
            acc += W[k, i] * W[k, i]
        norms[i] = math.sqrt(acc)
    order = np.argsort(-norms, kind="mergesort")
    s = np.empty(d)
    U = np.zeros((m, d))
    Vs = np.empty((d, d))
    for jj in range(d):
        i = order[jj]
        s[jj] = norms[i]
        for k in range(d):
            Vs[k, jj] = V[k, i]
        if norms[i] > 0.0:
            for k in range(m):
                U[k, jj] = W[k, i] / norms[i]
    return ok, U, s, Vs


@njit(cache=True, nogil=True)
def _svd_cached(A, tiny, cA, cU, cs, cV, meta):
    """:func:`_svd` of A, reusing the last result when A is bit for bit the matrix it was computed
    for (the velocity and acceleration stacks and the self-motion level of one step whiten the
    same task rows), else started from the last V when A has its shape (the next control step's
    rows: :func:`_svd_from`, warm): the buffers cA (p, n), cU (p, n), cs (n,), cV (n, n) and meta
    ``[valid, m, d]`` (int64) are owned by the caller. Matrices larger than the buffers are not
    cached. A hit returns the stored result; a miss an SVD of A (equal to the cold one's up to
    rounding and the signs of the singular vectors).
    """
    m, d = A.shape
    fits = m <= cA.shape[0] and d <= cA.shape[1]
    warm = False
    if fits and meta[0] == 1 and meta[1] == m and meta[2] == d:
        same = True
        for i in range(m):
            for j in range(d):
                if A[i, j] != cA[i, j]:
                    same = False
                    break
            if not same:
                break
        if same:
            return True, cU[:m, :d].copy(), cs[:d].copy(), cV[:d, :d].copy()
        warm = True
    ok, U, s, V = _svd_from(A, tiny, cV[:d, :d], warm)
    if fits and ok:
        cA[:m, :d] = A
        cU[:m, :d] = U
        cs[:d] = s
        cV[:d, :d] = V
        meta[0], meta[1], meta[2] = 1, m, d
    return ok, U, s, V


@njit(cache=True, nogil=True)
def closed_form_stack(
    A,
    b,
    w,
    offs,
    L,
    has_L,
    dkind,
    dthr,
    dmax,
    has_box,
    lb,
    ub,
    G,
    l,
    u,
    rank_tol,
    margin,
    feas_tol,
    x_out,
    eps_out,
    res,
    cA,
    cU,
    cs,
    cV,
    meta,
):
    """The closed-form cascade (see the module docstring).

    Args:
        A: (m, n) every level's rows stacked (unweighted); b: (m,); w: (m,) row weights > 0.
        offs: (K+1,) int64 row offsets of the levels.
        L: (n, n) lower Cholesky factor of the metric (ignored unless ``has_L``).
        dkind: (K,) int64, 0 fixed damping ``dthr[k]``, 1 auto (threshold ``dthr[k]``,
            maximum ``dmax[k]``).
        has_box, lb, ub: the box; G (p, n), l, u (p,): the inequality rows (p may be 0).
        rank_tol, margin, feas_tol: as ``PriorityQP``.

        x_out (n,), eps_out (K,), res (K,): filled with q̈, each level's ε and its
            unweighted residual ‖A_k q̈ − b_k‖ (valid when the status is :data:`OK`).
        cA, cU, cs, cV, meta: the SVD cache of :func:`_svd_cached` (first level).

    Returns:
        status: :data:`OK`, :data:`FALLBACK` (some point needs ProxQP) or
        :data:`INCONSISTENT` (crossed bounds).
    """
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
        Ah = _whiten(Ak, L) if has_L else Ak
        thresh = rank_tol * math.sqrt(np.sum(Ah * Ah))
        if whole:
            ok, U, s, V = _svd_cached(Ah, tiny, cA, cU, cs, cV, meta)
            rk = bk
            y0 = y  # unused
        else:
            y0 = _mv(Zp, _mtv(Zp, y))
            ok, U, s, V = _svd(_mm(Ah, Z), tiny)
            rk = bk - _mv(Ah, y0)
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
                if sig < dthr[k]:
                    eps = dmax[k] * (1.0 - (sig / dthr[k]) ** 2)
        else:
            eps = dthr[k]
        eps_out[k] = eps
        x_ok = True
        if rank == 0:
            continue
        sr = s[:rank]
        beta = _mtv(U[:, :rank], rk)
        VrT = np.ascontiguousarray(V[:, :rank])
        ZV = VrT if whole else _mm(Z, VrT)
        step = _mv(ZV, sr / (sr * sr + eps) * beta)
        y_c = step if whole else y0 + step
        x_c = _lt_solve(L, y_c) if has_L else y_c
        if not _violation(x_c, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        y, x = y_c, x_c
        Zp = np.hstack((Zp, ZV))
        rest = np.ascontiguousarray(V[:, rank:])
        Z = rest if whole else _mm(Z, rest)
        whole = False
    # the minimum-W-norm point among the optima
    d = Z.shape[1]
    c = y if whole else _mtv(Z, y)
    big = 0.0
    ymax = 0.0
    for i in range(c.shape[0]):
        if abs(c[i]) > big:
            big = abs(c[i])
    for i in range(n):
        if abs(y[i]) > ymax:
            ymax = abs(y[i])
    if not x_ok or (d and big > 1e-12 * (1.0 + ymax)):
        y_f = y - _mv(Z, c) if d else y
        x_f = _lt_solve(L, y_f) if has_L else y_f
        if not _violation(x_f, has_box, lb, ub, G, l, u) < -margin:
            return FALLBACK
        x = x_f
    for i in range(n):
        if not math.isfinite(x[i]):
            return FALLBACK
    for k in range(K):
        r0, r1 = offs[k], offs[k + 1]
        if r1 > r0:
            r = _mv(A[r0:r1], x) - b[r0:r1]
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
def hybrid_target(B, K, sel, free, Mdiag, E, v, a, zdot, z, Fd, f, out):
    r"""The CTA of :meth:`~hybrid_impedance.tasks.HybridTask.target` for a diagonal M, into out (m,).

    :math:`\ddot X_t = S E a + M^{-1}[B(S E v - \dot z) + K S(-z) + (1 - S)(F_d - E f)]`
    with S = diag(sel), free = 1 − sel, E (m, 3) the embedding of a world 3-vector in the
    task rows, (v, a) the desired tip velocity and acceleration, f (3,) the measured tip
    force (zeros when there is none), in the same order of operations as the NumPy form.
    """
    m = sel.shape[0]
    t1 = np.empty(m)
    t2 = np.empty(m)
    fe = np.empty(m)
    for i in range(m):
        ev = 0.0
        ea = 0.0
        ef = 0.0
        for k in range(3):
            ev += E[i, k] * v[k]
            ea += E[i, k] * a[k]
            ef += E[i, k] * f[k]
        t1[i] = sel[i] * ev - zdot[i]
        t2[i] = sel[i] * -z[i]
        fe[i] = ef
        out[i] = sel[i] * ea
    for i in range(m):
        bt = 0.0
        kt = 0.0
        for j in range(m):
            bt += B[i, j] * t1[j]
            kt += K[i, j] * t2[j]
        rhs = bt + kt + free[i] * (Fd[i] - fe[i])
        out[i] = out[i] + rhs / Mdiag[i]


@njit(cache=True, nogil=True)
def posture_step(L, q, posture, v, gain, damping, qdd0, qd0):
    r"""q̈₀ = κ H⁻¹(q_ref − q) − D₀ q̇ into qdd0 and q̇₀ = κ H⁻¹(q_ref − q) into qd0 (H = L Lᵀ, two
    triangular solves); returns the value w = −½‖q − q_ref‖² (:class:`~hybrid_impedance.tasks.PostureTask`)."""
    n = q.shape[0]
    y = np.empty(n)
    for j in range(n):  # L y = q_ref − q
        acc = posture[j] - q[j]
        for k in range(j):
            acc -= L[j, k] * y[k]
        y[j] = acc / L[j, j]
    x = _lt_solve(L, y)
    val = 0.0
    for i in range(n):
        qd0[i] = gain * x[i]
        qdd0[i] = qd0[i] - damping * v[i]
        d = q[i] - posture[i]
        val += d * d
    return -0.5 * val


@njit(cache=True, nogil=True)
def _chol_solve_small(D, B):
    """D⁻¹ B for a small SPD D (r, r) and B (r, p), by Cholesky in loops; None-free (D must be SPD)."""
    r = D.shape[0]
    C = np.zeros((r, r))
    for j in range(r):
        acc = D[j, j]
        for k in range(j):
            acc -= C[j, k] * C[j, k]
        C[j, j] = math.sqrt(acc)
        for i in range(j + 1, r):
            acc = D[i, j]
            for k in range(j):
                acc -= C[i, k] * C[j, k]
            C[i, j] = acc / C[j, j]
    p = B.shape[1]
    X = np.empty((r, p))
    for c in range(p):
        y = np.empty(r)
        for i in range(r):
            acc = B[i, c]
            for k in range(i):
                acc -= C[i, k] * y[k]
            y[i] = acc / C[i, i]
        for i in range(r - 1, -1, -1):
            acc = y[i]
            for k in range(i + 1, r):
                acc -= C[k, i] * X[k, c]
            X[i, c] = acc / C[i, i]
    return X


@njit(cache=True, nogil=True)
def self_motion_level(
    J,
    Jdot,
    L,
    has_L,
    Wdot,
    has_Wdot,
    qd_r,
    V_prev,
    threshold,
    lambda_max,
    tiny,
    V_out,
    JN_out,
    hN_out,
    cA,
    cU,
    cs,
    cV,
    meta,
    jA,
    jU,
    js,
    jV,
    jmeta,
):
    r"""The self-motion level :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task (docs/theory.md §6.6).

    The same quantities as ``NullSpaceBasis.compute`` (Procrustes-aligned to ``V_prev``),
    ``weighted_sigma_min`` / ``damping_from_sigma`` (λ), ``compute_extended_task_space``
    (J_N) and ``compute_drifts`` (h_N) for free motion (no force directions), without
    the rest of the extended task space:

    * V (n, r): the least significant right singular vectors of J, rotated by the
      polar factor of Vᵀ V_prev;
    * λ from the smallest singular value σ of J L⁻ᵀ: λ_max √(1 − (σ/σ₀)²) below σ₀;
    * D = Vᵀ W V, J_N = D⁻¹ (W V)ᵀ;
    * V̇ = −J⁺_λ J̇ V (damped Moore–Penrose), u = J_N q̇_r, w = q̇_r − V u,
      h_N = D⁻¹[V̇ᵀ W w − (W V)ᵀ V̇ u + Vᵀ Ẇ w].

    Args:
        J, Jdot: (m, n), m < n; L (n, n) the metric's lower factor (``has_L``), Wdot (n, n)
        Ẇ (``has_Wdot``); qd_r (n,); V_prev (n, r) the previous basis; threshold σ₀,
        lambda_max; tiny as :func:`_svd`. Outputs: V_out (n, r), JN_out (r, n), hN_out (r,).
        cA, cU, cs, cV, meta: the SVD cache of :func:`_svd_cached` (J L⁻ᵀ is the whitened
        main-task level the stacks of the same step have just decomposed); jA, jU, js, jV, jmeta:
        the SVD cache of J itself (the last step's J: the sweeps start from its V).

    Returns:
        True, or False if an SVD did not converge or the polar factor is degenerate
        (the caller then uses the reference subspace functions).
    """
    m, n = J.shape
    r = n - m
    ok, Uj, sj, Vj = _svd_cached(J, tiny, jA, jU, js, jV, jmeta)
    if not ok:
        return False
    Q = np.ascontiguousarray(Vj[:, m:])
    # Procrustes: V = Q polar(Qᵀ V_prev)
    P = _mm(np.ascontiguousarray(Q.T), V_prev)
    if r == 1:
        V = Q * (1.0 if P[0, 0] >= 0.0 else -1.0)
    else:
        okp, Up, sp, Vp = _svd(P, tiny)
        if not okp or sp[r - 1] <= 0.0:
            return False
        V = _mm(Q, _mm(Up, np.ascontiguousarray(Vp.T)))
    # λ from the weighted σ_min
    A = _whiten(J, L) if has_L else J
    okw, _, sw, _ = _svd_cached(A, tiny, cA, cU, cs, cV, meta)
    if not okw:
        return False
    sigma = sw[m - 1]
    lam = 0.0
    if sigma < threshold:
        lam = lambda_max * math.sqrt(1.0 - (sigma / threshold) ** 2)
    lam2 = lam * lam
    # W V, D, J_N
    if has_L:
        W = _mm(L, np.ascontiguousarray(L.T))
        for i in range(n):
            for j in range(i + 1, n):
                a = 0.5 * (W[i, j] + W[j, i])
                W[i, j] = a
                W[j, i] = a
        WV = _mm(W, V)
    else:
        W = np.eye(n)
        WV = V.copy()
    D = _mm(np.ascontiguousarray(V.T), WV)
    JN = _chol_solve_small(D, np.ascontiguousarray(WV.T))
    # V̇ = −J⁺_λ (J̇ V), J⁺_λ = V_j diag(s / (s² + λ²)) U_jᵀ
    JdV = _mm(Jdot, V)
    Vdot = np.zeros((n, r))
    for i in range(m):
        s = sj[i]
        if s <= 0.0 or (lam2 == 0.0 and s <= tiny * sj[0]):
            continue
        g = s / (s * s + lam2)
        for c in range(r):
            acc = 0.0
            for k in range(m):
                acc += Uj[k, i] * JdV[k, c]
            acc *= g
            for j in range(n):
                Vdot[j, c] -= Vj[j, i] * acc
    u = _mv(JN, qd_r)
    w = qd_r - _mv(V, u)
    rhs = _mtv(Vdot, _mv(W, w)) - _mtv(WV, _mv(Vdot, u))
    if has_Wdot:
        rhs = rhs + _mtv(V, _mv(Wdot, w))
    h = _chol_solve_small(D, rhs.reshape((r, 1)))
    V_out[:, :] = V
    JN_out[:, :] = JN
    for i in range(r):
        hN_out[i] = h[i, 0]
    return True


@njit(cache=True, nogil=True)
def _pseudo_inertia(pi, o, J):
    """Body parameters pi[o:o+10] = (m, h, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) into their 4×4 pseudo-inertia
    J = [[Σ, h], [hᵀ, m]], Σ = ½ tr(I) 𝟙 − I (docs/theory.md §7.4)."""
    m, hx, hy, hz = pi[o], pi[o + 1], pi[o + 2], pi[o + 3]
    ixx, ixy, iyy, ixz, iyz, izz = pi[o + 4], pi[o + 5], pi[o + 6], pi[o + 7], pi[o + 8], pi[o + 9]
    half = 0.5 * (ixx + iyy + izz)
    J[0, 0], J[0, 1], J[0, 2], J[0, 3] = half - ixx, -ixy, -ixz, hx
    J[1, 0], J[1, 1], J[1, 2], J[1, 3] = -ixy, half - iyy, -iyz, hy
    J[2, 0], J[2, 1], J[2, 2], J[2, 3] = -ixz, -iyz, half - izz, hz
    J[3, 0], J[3, 1], J[3, 2], J[3, 3] = hx, hy, hz, m


@njit(cache=True, nogil=True)
def pseudo_inertia_above(pi, eps, ok):
    r"""ok[b] = whether body b's pseudo-inertia 𝒥 − eps·I is positive definite (Cholesky of the 4×4).

    𝒥 = [[Σ, h], [hᵀ, m]], Σ = ½ tr(I) 𝟙 − I, from the 10 parameters
    (m, h_x, h_y, h_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) of each body
    (``pinocchio.PseudoInertia.FromDynamicParameters``): the fast test of
    :func:`~hybrid_impedance.controllers.project_consistent`, which projects only the
    bodies that fail it.
    """
    nb = pi.shape[0] // 10
    J = np.empty((4, 4))
    C = np.empty((4, 4))
    for b in range(nb):
        o = 10 * b
        _pseudo_inertia(pi, o, J)
        good = True
        for j in range(4):
            acc = J[j, j] - eps
            for k in range(j):
                acc -= C[j, k] * C[j, k]
            if not acc > 0.0:
                good = False
                break
            C[j, j] = math.sqrt(acc)
            for i in range(j + 1, 4):
                acc = J[i, j]
                for k in range(j):
                    acc -= C[i, k] * C[j, k]
                C[i, j] = acc / C[j, j]
        ok[b] = good


@njit(cache=True, nogil=True)
def hybrid_target_step(
    B, K, sel, free, Mdiag, E, v_prev, a_prev, Fd_prev, v_now, a_now, Fd_now, f, dt, z_t, zdot_t, zdd_out
):
    r"""One control period of a :class:`~hybrid_impedance.tasks.HybridTask`'s integrated target
    (AHICSelfMotion's ACT, docs/theory.md §6.2), in place on (z_t, ż_t), and its CTA z̈_t at t:

    ż_t ← ż_t + dt · CTA(z_t, ż_t; t − dt), z_t ← z_t + dt (ż_t − E v(t)), z̈_t = CTA(z_t, ż_t; t),

    with :func:`hybrid_target` for the CTA (diagonal M) and the desired tip velocity and
    acceleration (v, a) and force F_d at t − dt and t.
    """
    m = sel.shape[0]
    zdd_prev = np.empty(m)
    hybrid_target(B, K, sel, free, Mdiag, E, v_prev, a_prev, zdot_t, z_t, Fd_prev, f, zdd_prev)
    for i in range(m):
        zdot_t[i] = zdot_t[i] + dt * zdd_prev[i]
    for i in range(m):
        ev = 0.0
        for k in range(3):
            ev += E[i, k] * v_now[k]
        z_t[i] = z_t[i] + dt * (zdot_t[i] - ev)
    hybrid_target(B, K, sel, free, Mdiag, E, v_now, a_now, zdot_t, z_t, Fd_now, f, zdd_out)


@njit(cache=True, nogil=True)
def _torque_rows(G, c, tau_hi, has_tau):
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


#: Status of :func:`acceleration_stage` / :func:`self_motion_step` when the self-motion
#: level's SVD or polar factor failed (the caller then runs the reference path).
SELF_MOTION_FAILED = 3


@njit(cache=True, nogil=True)
def acceleration_stage(
    qd_r, A, b0, Dh, w, offs, J, Jdot, L, has_L, C, has_Wdot, V_prev, sm, dkind, dthr, dmax,
    has_box, lb, ub, G, c, tau_hi, has_tau, qp, x_out, eps_out, res_out, V_out, cA, cU, cs, cV, meta,
    jA, jU, js, jV, jmeta,
):
    r"""The acceleration stack of :class:`~hybrid_impedance.controllers.AHICSelfMotion` (docs/theory.md §6.6)
    given q̇_r: the levels' rows with b = b₀ − D_h q̇_r (D_h: the hybrid tasks' J̇ rows, zero
    elsewhere, so their drift is taken at q̇_r), the self-motion level
    :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task appended as the last level
    (:func:`self_motion_level`), the box lb ≤ q̈ ≤ ub and the torque rows
    −τ_hi − c ≤ G q̈ ≤ τ_hi − c, solved by :func:`closed_form_stack`.

    Args:
        qd_r (n,); A (m, n), b0 (m,), Dh (m, n), w (m,), offs (K+1,) int64: the stacked rows
        of the task levels; J, Jdot (m_e, n): the main task's rows and their derivative;
        L, has_L: the metric's lower factor; C (n, n) the Christoffel Coriolis matrix, read when
        ``has_Wdot`` (W = H, so Ẇ = Ḣ = C + Cᵀ, docs/theory.md §0.4); V_prev (n, r): the
        previous self-motion basis (r = n − m_e, may be 0); sm (3,): σ₀, λ_max and the SVD
        tolerance of the self-motion level; dkind, dthr, dmax (K+1,): the damping of the
        acceleration solver's levels; G (n, n), c (n,), tau_hi (n,): the torque rows
        (``has_tau``); qp (3,): rank_tol, margin, feas_tol of the solver.
        Outputs: x_out (n,) q̈_r, eps_out, res_out (K+1,), V_out (n, r) the new basis.
        cA, cU, cs, cV, meta: the SVD cache; jA, jU, js, jV, jmeta: that of J (:func:`self_motion_level`).

    Returns:
        :data:`OK`, :data:`FALLBACK`, :data:`INCONSISTENT` or :data:`SELF_MOTION_FAILED`.
    """
    m, n = A.shape
    r = V_prev.shape[1]
    JN = np.empty((r, n))
    hN = np.empty(r)
    if r > 0:
        Wdot = C + C.T if has_Wdot else C
        if not self_motion_level(J, Jdot, L, has_L, Wdot, has_Wdot, qd_r, V_prev, sm[0], sm[1], sm[2],
                                 V_out, JN, hN, cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta):
            return SELF_MOTION_FAILED
    Af = np.empty((m + r, n))
    bf = np.empty(m + r)
    wf = np.empty(m + r)
    Af[:m] = A
    Af[m:] = JN
    drift = _mv(Dh, qd_r)
    for i in range(m):
        bf[i] = b0[i] - drift[i]
        wf[i] = w[i]
    for i in range(r):
        bf[m + i] = -hN[i]
        wf[m + i] = 1.0
    K = offs.shape[0]
    of = np.empty(K + 1, dtype=np.int64)
    of[:K] = offs
    of[K] = m + r
    Gm, lo, up = _torque_rows(G, c, tau_hi, has_tau)
    return closed_form_stack(Af, bf, wf, of, L, has_L, dkind, dthr, dmax, has_box, lb, ub, Gm, lo, up,
                             qp[0], qp[1], qp[2], x_out, eps_out, res_out, cA, cU, cs, cV, meta)


@njit(cache=True, nogil=True)
def self_motion_step(
    A, bv, b0, Dh, w, offs, vmax, dkv, dtv, dmv, J, Jdot, L, has_L, has_Wdot, V_prev, sm,
    dka, dta, dma, has_box, lb, ub, H, C, g, v, KD, kd, ff, fv, fc, has_friction, tau_hi, has_tau, qp,
    qd_out, qdd_out, tau_out, eps_v, res_v, eps_a, res_a, V_out, cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta,
):
    r"""One :class:`~hybrid_impedance.controllers.AHICSelfMotion` step after its task rows (docs/theory.md §6):
    the velocity stack (rows A with b = bv under |q̇_r| ≤ v_max), then with
    c = C q̇_r + g − K_D (q̇ − q̇_r) + J_eᵀF_e [+ f(q̇)] the acceleration stack of
    :func:`acceleration_stage` with G = H, and the law τ = H q̈_r + C q̇_r + g [+ f(q̇)] − K_D s + J_eᵀF_e.

    K_D s is ``kd`` · H s when kd > 0, else KD s (KD (n, n)); f(q̇) = fv q̇ + fc sign(q̇).
    Velocity-stage solver: dkv, dtv, dmv (K,), outputs eps_v, res_v; acceleration stage:
    dka, dta, dma, eps_a, res_a (K+1,). Other arguments as :func:`acceleration_stage`.
    Outputs qd_out, qdd_out, tau_out (n,).

    Returns:
        0 when both stacks took the closed form, 1 when the velocity stage declined
        (nothing valid), 2 when the acceleration stage declined (q̇_r valid).
    """
    n = v.shape[0]
    lo = np.empty(n)
    for i in range(n):
        lo[i] = -vmax[i]
    st = closed_form_stack(A, bv, w, offs, L, has_L, dkv, dtv, dmv, True, lo, vmax, np.zeros((0, n)), np.zeros(0),
                           np.zeros(0), qp[0], qp[1], qp[2], qd_out, eps_v, res_v, cA, cU, cs, cV, meta)
    if st != OK:
        return 1
    return _self_motion_law(A, b0, Dh, w, offs, J, Jdot, L, has_L, has_Wdot, V_prev, sm, dka, dta, dma, has_box,
                            lb, ub, H, C, g, v, KD, kd, ff, fv, fc, has_friction, tau_hi, has_tau, qp,
                            qd_out, qdd_out, tau_out, eps_a, res_a, V_out, cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta)


@njit(cache=True, nogil=True)
def _self_motion_law(
    A, b0, Dh, w, offs, J, Jdot, L, has_L, has_Wdot, V_prev, sm, dka, dta, dma, has_box, lb, ub, H, C, g, v, KD, kd,
    ff, fv, fc, has_friction, tau_hi, has_tau, qp, qd_r, qdd_out, tau_out, eps_a, res_a, V_out,
    cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta,
):
    """:func:`self_motion_step` after the velocity stack (q̇_r given): the acceleration stage with
    G = H and its c, then the law. Returns :data:`OK` or 2 (the acceleration stage declined)."""
    n = v.shape[0]
    s = v - qd_r
    damp = kd * _mv(H, s) if kd > 0.0 else _mv(KD, s)
    Cq = _mv(C, qd_r)
    fric = np.zeros(n)
    if has_friction:
        for i in range(n):
            fric[i] = fv[i] * v[i] + fc[i] * np.sign(v[i])
    c = Cq + g - damp + ff
    if has_friction:
        c = c + fric
    st = acceleration_stage(qd_r, A, b0, Dh, w, offs, J, Jdot, L, has_L, C, has_Wdot, V_prev, sm, dka,
                            dta, dma, has_box, lb, ub, H, c, tau_hi, has_tau, qp, qdd_out, eps_a, res_a, V_out,
                            cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta)
    if st != OK:
        return 2
    tau = _mv(H, qdd_out) + Cq + g
    if has_friction:
        tau = tau + fric
    tau_out[:] = tau - damp + ff
    return OK


@njit(cache=True, nogil=True)
def _adapt_from(est, Yts, move, gamma, sigma, a0, dt, out):
    r"""â + dt (−Γ Yᵀs [when ``move``] − σΓ(â − a₀)) into out from Yts = Yᵀ s (p,); False when not finite."""
    for j in range(est.shape[0]):
        rate = -(gamma[j] * Yts[j]) if move else 0.0
        if sigma != 0.0:
            rate -= sigma * (gamma[j] * (est[j] - a0[j]))
        x = est[j] + dt * rate
        if not math.isfinite(x):
            return False
        out[j] = x
    return True


@njit(cache=True, nogil=True)
def adapt_estimates(est, Y, s, gamma, sigma, a0, dt, dead_zone, nb, eps, out, ok):
    r"""One explicit-Euler step of AdaptiveAHIC's law (docs/theory.md §7.3) with a diagonal Γ = diag(gamma):
    :math:`\hat a \leftarrow \hat a + dt\,(-\Gamma Y^T s - \sigma\Gamma(\hat a - a_0))`, the first term
    zero while ‖s‖ < dead_zone, into ``out`` (p,); then ``ok`` (nb,) says which of the first nb
    bodies are inside the consistent set (:func:`pseudo_inertia_above` at ``eps``).

    Y (n, p), s (n,), est, gamma, a0 (p,). Returns False (``out`` not to be used) when the new
    estimates are not finite, else True.
    """
    n, p = Y.shape
    norm = 0.0
    for i in range(n):
        norm += s[i] * s[i]
    move = math.sqrt(norm) >= dead_zone
    Yts = np.zeros(p)
    if move:
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += Y[i, j] * s[i]
            Yts[j] = acc
    if not _adapt_from(est, Yts, move, gamma, sigma, a0, dt, out):
        return False
    pseudo_inertia_above(out[: 10 * nb], eps, ok)
    return True


@njit(cache=True, nogil=True)
def project_bodies(pi, ok, eps):
    r"""In place: each body b of ``pi`` (10 nb,) whose ok[b] is False gets its pseudo-inertia's
    eigenvalues clipped at ``eps`` [kg·m²] and its 10 parameters rebuilt (docs/theory.md §7.4):
    :math:`\mathcal J = U\,\max(\Lambda, \epsilon)\,U^T`, then m = 𝒥₄₄, h = 𝒥₁:₃,₄,
    I = tr(Σ) 𝟙 − Σ (``pinocchio.PseudoInertia.FromMatrix(...).toDynamicParameters()``).
    A body whose eigenvalues are all ≥ eps stays as it is."""
    J = np.empty((4, 4))
    for b in range(ok.shape[0]):
        if ok[b]:
            continue
        o = 10 * b
        _pseudo_inertia(pi, o, J)
        w, U = np.linalg.eigh(J)
        if w.min() >= eps:
            continue
        Jc = np.zeros((4, 4))
        for k in range(4):
            lam = max(w[k], eps)
            for r in range(4):
                for c in range(4):
                    Jc[r, c] += U[r, k] * lam * U[c, k]
        tr = Jc[0, 0] + Jc[1, 1] + Jc[2, 2]
        pi[o], pi[o + 1], pi[o + 2], pi[o + 3] = Jc[3, 3], Jc[0, 3], Jc[1, 3], Jc[2, 3]
        pi[o + 4], pi[o + 5], pi[o + 6] = tr - Jc[0, 0], -Jc[0, 1], tr - Jc[1, 1]
        pi[o + 7], pi[o + 8], pi[o + 9] = -Jc[0, 2], -Jc[1, 2], tr - Jc[2, 2]


@njit(cache=True, nogil=True)
def adaptive_stage(
    qd_r, A, b0, Dh, w, offs, J, Jdot, L, has_L, C, V_prev, sm, damping, has_box, lb, ub,
    H_hat, Y4, Y0, est, v, H, KD, kd, ff, has_friction, tau_hi, has_tau, qp,
    S_out, qdd_out, tau_out, eps_out, res_out, V_out, cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta,
):
    r""":class:`~hybrid_impedance.controllers.AdaptiveAHIC`'s acceleration stage and law given q̇_r
    (docs/theory.md §7.2): S = Y_SL(q̇_r, 0) = ¼[Y_4g(q̇ + q̇_r, 0) − Y_0(q̇ − q̇_r, 0)] into S_out
    (n, p_b) from the two regressors Y4, Y0; c = S â_b [+ F_v q̇ + F_c sign q̇] − K_D s + J_eᵀF_e;
    the stack of :func:`acceleration_stage` with the torque rows G = H(â) (``H_hat``, its upper
    triangle read); τ = H(â) q̈_r + c (= Y_SL(q̇_r, q̈_r) â − K_D s + J_eᵀF_e).

    est (p,) the estimates (body parameters first, p_b of them, then 2n friction ones when
    ``has_friction``); H (n, n) the nominal inertia for K_D = kd H (kd > 0, else KD (n, n));
    damping (3, K+1) the acceleration solver's; the rest as :func:`acceleration_stage`.
    Returns :data:`OK` or what :func:`acceleration_stage` returns.
    """
    n, pb = Y4.shape
    for i in range(n):
        for j in range(pb):
            S_out[i, j] = (Y4[i, j] - Y0[i, j]) * 0.25
    c = _mv(S_out, est[:pb])
    if has_friction:
        for i in range(n):
            c[i] = c[i] + (est[pb + i] * v[i] + est[pb + n + i] * np.sign(v[i]))
    s = v - qd_r
    damp = kd * _mv(H, s) if kd > 0.0 else _mv(KD, s)
    for i in range(n):
        c[i] = c[i] - damp[i] + ff[i]
    G = _symmetrize_upper(H_hat)
    st = acceleration_stage(qd_r, A, b0, Dh, w, offs, J, Jdot, L, has_L, C, has_L, V_prev, sm,
                            _damping_kinds(damping), damping[1], damping[2], has_box, lb, ub, G, c, tau_hi, has_tau,
                            qp, qdd_out, eps_out, res_out, V_out, cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta)
    if st != OK:
        return st
    tau_out[:] = _mv(G, qdd_out) + c
    return OK


@njit(cache=True, nogil=True)
def adaptive_update(est, Yq, S, v, s, gamma, sigma, a0, dt, dead_zone, has_friction, eps, out, ok):
    r""":func:`adapt_estimates` and the projection (:func:`project_bodies`) for the regressor
    Y = [Y_0(0, q̈_r) + S | diag(q̇) | diag(sign q̇)] (the friction columns when ``has_friction``),
    given Yq = Y_0(0, q̈_r) and S (n, p_b): into ``out`` (p,), ok (nb,) whether each body was
    inside the consistent set before. Returns False (``out`` not to be used) when not finite."""
    n, pb = S.shape
    norm = 0.0
    for i in range(n):
        norm += s[i] * s[i]
    move = math.sqrt(norm) >= dead_zone
    Yts = np.zeros(est.shape[0])
    if move:
        for j in range(pb):
            acc = 0.0
            for i in range(n):
                acc += (Yq[i, j] + S[i, j]) * s[i]
            Yts[j] = acc
        if has_friction:
            for i in range(n):
                Yts[pb + i] = v[i] * s[i]
                Yts[pb + n + i] = np.sign(v[i]) * s[i]
    if not _adapt_from(est, Yts, move, gamma, sigma, a0, dt, out):
        return False
    pseudo_inertia_above(out[:pb], eps, ok)
    project_bodies(out[:pb], ok, eps)
    return True


@njit(cache=True, nogil=True)
def pose_error(p_d, x, R_d, R, T, T_eye, out):
    r"""A pose task's error X_d − X (docs/theory.md §5.1) into ``out`` (6,): T [p_d − x; log(R_d Rᵀ)]
    (``T_eye``: T = I), the SO(3) logarithm as ``pinocchio.log3``. p_d, x (3,) [m]; R_d, R (3, 3); T (6, 6)."""
    Re = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Re[i, j] = R_d[i, 0] * R[j, 0] + R_d[i, 1] * R[j, 1] + R_d[i, 2] * R[j, 2]
    w = _log3(Re)
    e = np.empty(6)
    for i in range(3):
        e[i] = p_d[i] - x[i]
        e[3 + i] = w[i]
    if T_eye:
        out[:] = e
    else:
        out[:] = _mv(T, e)


#: Main-task kinds of :func:`ahic_step` (``HybridTask.kind``).
KIND_CODES = {"pose": 0, "position": 1, "xy": 2, "xytheta": 3}

#: Status of :func:`ahic_step` when H is not positive definite (the reference path then raises).
NOT_POSITIVE_DEFINITE = 4


@njit(cache=True, nogil=True)
def _damping_kinds(damping):
    """The (K,) int64 damping kinds of a solver's (3, K) damping pack (kind, threshold, maximum)."""
    out = np.empty(damping.shape[1], dtype=np.int64)
    for k in range(out.shape[0]):
        out[k] = int(damping[0, k])
    return out


@njit(cache=True, nogil=True)
def _main_terms(J6, dJ6, v, x, R, rows, kind, T, T_eye, p_d, R_d, theta_d, err_out):
    """A :class:`~hybrid_impedance.tasks.HybridTask`'s rows J = T J6[rows] (m, n), their derivative
    T J̇6[rows] (m, n) and velocity J q̇ (m,); its error X_d − X into err_out (m,) (docs/theory.md §5.1)."""
    m = rows.shape[0]
    n = v.shape[0]
    Jr = np.empty((m, n))
    Jdr = np.empty((m, n))
    for i in range(m):
        Jr[i] = J6[rows[i]]
        Jdr[i] = dJ6[rows[i]]
    if T_eye:
        J, Jd = Jr, Jdr
    else:
        J, Jd = _mm(T, Jr), _mm(T, Jdr)
    if kind == 0:
        pose_error(p_d, x, R_d, R, T, T_eye, err_out)
    else:
        e = np.empty(m)
        e[0] = p_d[0] - x[0]
        e[1] = p_d[1] - x[1]
        if kind == 1:
            e[2] = p_d[2] - x[2]
        elif kind == 3:
            d = theta_d - math.atan2(R[1, 0], R[0, 0])
            e[2] = math.atan2(math.sin(d), math.cos(d))
        err_out[:] = e if T_eye else _mv(T, e)
    return J, Jd, _mv(J, v)


@njit(cache=True, nogil=True)
def _force_terms(sel, E, Fd, f0, J6, ferr_out):
    """The main task's force error F_d − E f₀ on the force axes (NaN on motion axes) into ferr_out (m,),
    and its feed-forward J_eᵀ f₀ (n,) (zero when the reading f₀ (3,) is not finite)."""
    finite = True
    for k in range(3):
        if not math.isfinite(f0[k]):
            finite = False
    for i in range(sel.shape[0]):
        if sel[i] == 0.0:
            fe = 0.0
            for k in range(3):
                fe += E[i, k] * f0[k]
            ferr_out[i] = Fd[i] - fe
        else:
            ferr_out[i] = math.nan
    n = J6.shape[1]
    ff = np.zeros(n)
    if finite:
        for j in range(n):
            ff[j] = J6[0, j] * f0[0] + J6[1, j] * f0[1] + J6[2, j] * f0[2]
    return ff


@njit(cache=True, nogil=True)
def _gradient_rows(L, q, v, gkind, grad, damped, r, A, b, w, gval_out):
    r"""The gradient tasks' rows Lᵀ into A[r:], their targets Lᵀ q̈₀ (``damped``: q̈₀ = κ H⁻¹∇w − D₀ q̇)
    or Lᵀ q̇₀ (q̇₀ = κ H⁻¹∇w) into b[r:] and weights into w[r:] (docs/theory.md §5.5); ``gkind``,
    ``grad`` and gval_out as :func:`ahic_step`."""
    n = v.shape[0]
    for t in range(gkind.shape[0]):
        g = np.empty(n)
        if gkind[t] == 0:
            val = 0.0
            for j in range(n):
                g[j] = grad[t, j] - q[j]
                val += g[j] * g[j]
            gval_out[t] = -0.5 * val
        else:
            for j in range(n):
                g[j] = grad[t, j]
        gain, damp, gw = grad[t, n], grad[t, n + 1], grad[t, n + 2]
        xg = _lt_solve(L, _l_solve(L, g))
        for j in range(n):
            xg[j] = gain * xg[j] - damp * v[j] if damped else gain * xg[j]
        for i in range(n):
            acc = 0.0
            for k in range(i, n):  # Lᵀ is upper triangular
                A[r + i, k] = L[k, i]
                acc += L[k, i] * xg[k]
            for k in range(i):
                A[r + i, k] = 0.0
            b[r + i] = acc
            w[r + i] = gw
        r += n



@njit(cache=True, nogil=True)
def ahic_step(
    H, nle, J6, dJ6, q, v, x, R,
    rows, kind, main, T_eye, pva, R_d, theta_d, B, K, Fd, f0, w_main,
    gkind, grad, offs,
    has_L, damping, has_box, bounds, horizon, has_tau, tau_hi, qp,
    tau_out, out, o, cA, cU, cs, cV, meta,
):
    r"""One :class:`~hybrid_impedance.controllers.AHIC` step for the library's own tasks (docs/theory.md §11):
    the main :class:`~hybrid_impedance.tasks.HybridTask`'s rows and CTA (§5.1–§5.2), the gradient
    tasks' rows Lᵀ and targets Lᵀ q̈₀ (§5.5), the prioritised stack under the box and the torque
    rows (:func:`closed_form_stack`) and the computed-torque law τ = H q̈* + C q̇ + g + J_eᵀ F_e (§5.4).

    Args:
        H (n, n) the inertia (its upper triangle is read); nle (n,) C q̇ + g; J6, dJ6 (6, n) the tip Jacobian and its
            derivative (LOCAL_WORLD_ALIGNED); q, v (n,); x (3,), R (3, 3) the tip pose.
        Main task: ``rows`` (m,) int64 of the 6 tip rows, ``kind`` (:data:`KIND_CODES`),
            ``main`` (m, m + 6) = [T | E | sel | free | Mdiag] with T (m, m) world → constraint rows
            (``T_eye``: T = I) and E, sel, free, Mdiag as :func:`hybrid_target`; ``pva`` (3, 3) the
            desired tip position, velocity, acceleration; R_d (3, 3) or ``theta_d`` the orientation
            target; B, K (m, m), Fd (m,) as :func:`hybrid_target`; f0 (3,) the measured tip force (its
            Jᵀ F feed-forward only when finite); w_main: its row weight.
        Gradient tasks (P of them, in stacking order): ``gkind`` (P,) int64, 0 for a posture
            (∇w = q_ref − q, its value −½‖∇w‖² into gval_out[i]) and 1 for a gradient computed by
            the caller; ``grad`` (P, n + 3) = [q_ref or ∇w | κ | D₀ | weight].
        offs (K+1,) int64: the levels' row offsets (main task first, then n rows per gradient task).
        has_L, qp: as :func:`closed_form_stack` (qp: rank_tol, margin, feas_tol); ``damping``
            (3, K) its dkind, dthr, dmax; ``has_box``, ``bounds`` (3, n) = (q_min, q_max, v_max),
            ``horizon`` [s]: the box of :func:`joint_bounds`; ``has_tau``, tau_hi (n,): the rows
            −τ_hi − c ≤ H q̈ ≤ τ_hi − c with c = nle + J_eᵀF_e.
        Outputs: tau_out (n,); into ``out`` (the step's diagnostics vector) at the offsets ``o`` (6,) int64:
            err (m,) X_d − X, ferr (m,) F_d − F_e on the force axes (NaN on motion axes), gval (P,),
            qdd (n,), eps and res (K,) (each level's damping and residual).
        cA, cU, cs, cV, meta: the SVD cache.

    Returns:
        :data:`OK`, :data:`FALLBACK`, :data:`INCONSISTENT` or :data:`NOT_POSITIVE_DEFINITE`.
    """
    n = v.shape[0]
    m = rows.shape[0]
    P = gkind.shape[0]
    nlev = offs.shape[0] - 1
    err_out, ferr_out, gval_out = out[o[0] : o[0] + m], out[o[1] : o[1] + m], out[o[2] : o[2] + P]
    qdd_out, eps_out, res_out = out[o[3] : o[3] + n], out[o[4] : o[4] + nlev], out[o[5] : o[5] + nlev]
    T = main[:, :m]
    E = main[:, m : m + 3]
    sel = main[:, m + 3]
    free = main[:, m + 4]
    Mdiag = main[:, m + 5]
    v_d, a_d = pva[1], pva[2]
    H = _symmetrize_upper(H)
    L, ok = _cholesky(H)
    if not ok:
        return NOT_POSITIVE_DEFINITE
    J, Jd, zdot = _main_terms(J6, dJ6, v, x, R, rows, kind, T, T_eye, pva[0], R_d, theta_d, err_out)
    drift = _mv(Jd, v)
    z = -err_out
    cta = np.empty(m)
    hybrid_target(B, K, sel, free, Mdiag, E, v_d, a_d, zdot, z, Fd, f0, cta)
    ff = _force_terms(sel, E, Fd, f0, J6, ferr_out)
    # the stacked rows
    M = offs[offs.shape[0] - 1]
    A = np.empty((M, n))
    b = np.empty(M)
    w = np.empty(M)
    for i in range(m):
        A[i] = J[i]
        b[i] = cta[i] - drift[i]
        w[i] = w_main
    _gradient_rows(L, q, v, gkind, grad, True, m, A, b, w, gval_out)
    c = nle + ff
    lb = np.empty(n)
    ub = np.empty(n)
    if has_box:
        joint_bounds(q, v, bounds[0], bounds[1], bounds[2], horizon, horizon, lb, ub)
    G, lo, up = _torque_rows(H, c, tau_hi, has_tau)
    st = closed_form_stack(A, b, w, offs, L, has_L, _damping_kinds(damping), damping[1], damping[2], has_box, lb, ub,
                           G, lo, up, qp[0], qp[1], qp[2], qdd_out, eps_out, res_out, cA, cU, cs, cV, meta)
    if st != OK:
        return st
    tau_out[:] = _mv(H, qdd_out) + nle + ff
    return OK


@njit(cache=True, nogil=True)
def _self_motion_rows(
    H, J6, dJ6, q, v, x, R, rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0, w_main,
    mode, dt, lam, zt, zdt, gkind, grad, offs, err_out, ferr_out, gval_out,
):
    r"""The task rows of :class:`~hybrid_impedance.controllers.AHICSelfMotion` for the library's own tasks
    (docs/theory.md §6.2–§6.3, §11): the main task's rows A = J, velocity targets
    Ż_r − (ż − J q̇) with Ż_r = ż_t − Λ(z − z_t), acceleration targets Z̈_r = z̈_t − Λ(ż − ż_t) and
    derivative rows D_h = J̇ (its drift is taken at q̇_r), after the integrated target (z_t, ż_t)
    (in place) is started (``mode`` 0: from the measured z, ż), held (1) or advanced one period
    dt (2: :func:`hybrid_target_step`; pva_prev, Fd_prev: the desired motion and force at t − dt);
    then the gradient tasks' rows Lᵀ with targets Lᵀ q̇₀ (acceleration target 0).

    Other arguments as :func:`ahic_step`. Returns (ok, H symmetrised, L, A, bv, ba, D_h, w, J, J̇,
    J_eᵀ f₀); ok is False when H is not positive definite.
    """
    n = v.shape[0]
    m = rows.shape[0]
    E = main[:, m : m + 3]
    sel = main[:, m + 3]
    free = main[:, m + 4]
    Mdiag = main[:, m + 5]
    H = _symmetrize_upper(H)
    L, ok = _cholesky(H)
    M = offs[offs.shape[0] - 1]
    A = np.zeros((M, n))
    bv = np.zeros(M)
    ba = np.zeros(M)
    Dh = np.zeros((M, n))
    w = np.empty(M)
    J, Jd, zdot = _main_terms(J6, dJ6, v, x, R, rows, kind, main[:, :m], T_eye, pva[0], R_d, theta_d, err_out)
    ff = _force_terms(sel, E, Fd, f0, J6, ferr_out)
    if not ok:
        return False, H, L, A, bv, ba, Dh, w, J, Jd, ff
    zdd = np.empty(m)
    if mode == 0:
        for i in range(m):
            zt[i] = -err_out[i]
            zdt[i] = zdot[i]
    if mode == 2:
        hybrid_target_step(B, K, sel, free, Mdiag, E, pva_prev[1], pva_prev[2], Fd_prev, pva[1], pva[2], Fd, f0, dt,
                           zt, zdt, zdd)
    else:
        hybrid_target(B, K, sel, free, Mdiag, E, pva[1], pva[2], zdt, zt, Fd, f0, zdd)
    Jv = _mv(J, v)
    for i in range(m):
        A[i] = J[i]
        Dh[i] = Jd[i]
        bv[i] = zdt[i] - lam * (-err_out[i] - zt[i]) - (zdot[i] - Jv[i])
        ba[i] = zdd[i] - lam * (zdot[i] - zdt[i])
        w[i] = w_main
    _gradient_rows(L, q, v, gkind, grad, False, m, A, bv, w, gval_out)
    return True, H, L, A, bv, ba, Dh, w, J, Jd, ff


@njit(cache=True, nogil=True)
def self_motion_task_front(
    H, J6, dJ6, q, v, x, R,
    rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0, w_main, mode, dt, lam, zt, zdt,
    gkind, grad, offs, vmax, damp_v, has_L, has_box, bounds, horizon, qp,
    qd_out, err_out, ferr_out, gval_out, eps_v, res_v, cA, cU, cs, cV, meta,
):
    r""":func:`self_motion_task_step` up to q̇_r, for a torque model computed between the stages (as
    :class:`~hybrid_impedance.controllers.AdaptiveAHIC`'s): the task rows and the velocity stack.

    Returns (status, H symmetrised, L, A, ba, D_h, w, J, J̇, J_eᵀ f₀, lb, ub): the acceleration stage's inputs
    (:func:`acceleration_stage`, with the joint box lb ≤ q̈ ≤ ub); status :data:`OK`, 1 (the
    velocity stack declined) or :data:`NOT_POSITIVE_DEFINITE`.
    """
    ok, H, L, A, bv, ba, Dh, w, J, Jd, ff = _self_motion_rows(
        H, J6, dJ6, q, v, x, R, rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0,
        w_main, mode, dt, lam, zt, zdt, gkind, grad, offs, err_out, ferr_out, gval_out)
    n = v.shape[0]
    lb = np.empty(n)
    ub = np.empty(n)
    if not ok:
        return NOT_POSITIVE_DEFINITE, H, L, A, ba, Dh, w, J, Jd, ff, lb, ub
    if has_box:
        joint_bounds(q, v, bounds[0], bounds[1], bounds[2], horizon, horizon, lb, ub)
    dkv = _damping_kinds(damp_v)
    lo = np.empty(n)
    for i in range(n):
        lo[i] = -vmax[i]
    st = closed_form_stack(A, bv, w, offs, L, has_L, dkv, damp_v[1], damp_v[2], True, lo, vmax, np.zeros((0, n)),
                           np.zeros(0), np.zeros(0), qp[0], qp[1], qp[2], qd_out, eps_v, res_v, cA, cU, cs, cV, meta)
    return (OK if st == OK else 1), H, L, A, ba, Dh, w, J, Jd, ff, lb, ub


@njit(cache=True, nogil=True)
def self_motion_task_step(
    H, C, g, J6, dJ6, q, v, x, R,
    rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0, w_main, mode, dt, lam, zt, zdt,
    gkind, grad, offs,
    vmax, damp_v, has_L, V_prev, sm, damp_a, has_box, bounds, horizon, KD, kd, friction, has_friction,
    tau_hi, has_tau, qp,
    qd_out, qdd_out, tau_out, err_out, ferr_out, gval_out, eps_v, res_v, eps_a, res_a, V_out,
    cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta,
):
    r"""One :class:`~hybrid_impedance.controllers.AHICSelfMotion` step for the library's own tasks
    (docs/theory.md §6, §11): the rows of :func:`_self_motion_rows`, then :func:`self_motion_step`.

    Args:
        H (n, n) (its upper triangle is read), C (n, n) the Christoffel Coriolis matrix, g (n,);
            J6, dJ6, q, v, x, R as :func:`ahic_step`.
        Main task and gradient tasks: as :func:`ahic_step`, with the integrated target (zt, zdt)
            (m,) in place, ``mode``, dt [s], pva_prev, Fd_prev as :func:`_self_motion_rows`, and
            ``lam`` the reference gain Λ [1/s].
        vmax (n,): the velocity stack's box; damp_v (3, K), damp_a (3, K+1): the damping (kind,
            threshold, maximum) of the velocity and acceleration stacks' levels; has_box, bounds,
            horizon: the joint box as :func:`ahic_step`; friction (2, n): viscous and Coulomb
            coefficients (``has_friction``). Others as :func:`self_motion_step`.
        Outputs: qd_out, qdd_out, tau_out (n,); err_out, ferr_out (m,), gval_out (P,) as
            :func:`ahic_step`; eps_v, res_v (K,), eps_a, res_a (K+1,); V_out (n, r).

    Returns:
        :data:`OK`, 1 or 2 (a stack declined, as :func:`self_motion_step`) or
        :data:`NOT_POSITIVE_DEFINITE`.
    """
    st, H, L, A, ba, Dh, w, J, Jd, ff, lb, ub = self_motion_task_front(
        H, J6, dJ6, q, v, x, R, rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0, w_main,
        mode, dt, lam, zt, zdt, gkind, grad, offs, vmax, damp_v, has_L, has_box, bounds, horizon, qp,
        qd_out, err_out, ferr_out, gval_out, eps_v, res_v, cA, cU, cs, cV, meta)
    if st != OK:
        return st
    dka = _damping_kinds(damp_a)
    return _self_motion_law(A, ba, Dh, w, offs, J, Jd, L, has_L, has_L, V_prev, sm, dka, damp_a[1], damp_a[2],
                            has_box, lb, ub, H, C, g, v, KD, kd, ff, friction[0], friction[1],
                            has_friction, tau_hi, has_tau, qp, qd_out, qdd_out, tau_out, eps_a, res_a, V_out,
                            cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta)
