r"""The compiled steps of :class:`~hybrid_impedance.AHICSelfMotion` (docs/theory.md §6, §11): the
velocity (self-motion) level, the acceleration stage and the Slotine–Li law, staged or in one call.
Private to :mod:`hybrid_impedance.controllers`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..linalg import cholesky_lower, cholesky_solve, mm, mtv, mv, svd, svd_cached, symmetrize_upper, whiten
from ..qp.kernels import closed_form_stack, joint_bounds, torque_rows
from ..status import ACCELERATION_DECLINED, NOT_POSITIVE_DEFINITE, OK, SELF_MOTION_FAILED, VELOCITY_DECLINED
from ..subspaces.kernels import damping_from_sigma
from ..subspaces.nullspace import RANK_TOL
from ..tasks.kernels import force_terms, gradient_rows, hybrid_target, hybrid_target_step, main_terms
from ._ahic_kernel import damping_kinds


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

    * V (n, r): the least significant right singular vectors of J (with, at a rank drop, those
      of σ_i ≤ ``RANK_TOL`` σ_1), rotated onto V_prev by orthogonal Procrustes;
    * λ from the smallest singular value σ of J L⁻ᵀ: λ_max √(1 − (σ/σ₀)²) below σ₀;
    * D = Vᵀ W V, J_N = D⁻¹ (W V)ᵀ;
    * V̇ = −J⁺_λ J̇ V (damped Moore–Penrose), u = J_N q̇_r, w = q̇_r − V u,
      h_N = D⁻¹[V̇ᵀ W w − (W V)ᵀ V̇ u + Vᵀ Ẇ w].

    Args:
        J, Jdot: (m, n), m < n; L (n, n) the metric's lower factor (``has_L``), Wdot (n, n)
        Ẇ (``has_Wdot``); qd_r (n,); V_prev (n, r) the previous basis; threshold σ₀,
        lambda_max; tiny as :func:`~hybrid_impedance.linalg.svd`. Outputs: V_out (n, r), JN_out (r, n), hN_out (r,).
        cA, cU, cs, cV, meta: the SVD cache of :func:`~hybrid_impedance.linalg.svd_cached` (J L⁻ᵀ is the whitened
        main-task level the stacks of the same step have just decomposed); jA, jU, js, jV, jmeta:
        the SVD cache of J itself (the last step's J: the sweeps start from its V).

    Returns:
        True, or False if an SVD did not converge or the polar factor is degenerate
        (the caller then uses the reference subspace functions).
    """
    m, n = J.shape
    r = n - m
    ok, Uj, sj, Vj = svd_cached(J, tiny, jA, jU, js, jV, jmeta)
    if not ok:
        return False
    # the candidates: the null space of J and, at a rank drop, its d right singular directions with
    # σ_i ≤ RANK_TOL σ_1 (NullSpaceBasis, docs/theory.md §1.5)
    d = 0
    if sj[0] > 0.0:
        for i in range(m):
            if sj[i] <= RANK_TOL * sj[0]:
                d += 1
    else:
        d = m
    Q = np.ascontiguousarray(Vj[:, m - d:])
    # Procrustes: V = Q U Wᵀ with Qᵀ V_prev = U Σ Wᵀ (the polar factor when d = 0)
    P = mm(np.ascontiguousarray(Q.T), V_prev)
    if r == 1 and d == 0:
        V = Q * (1.0 if P[0, 0] >= 0.0 else -1.0)
    else:
        okp, Up, sp, Vp = svd(P, tiny)
        if not okp or sp[r - 1] <= 0.0:
            return False
        V = mm(Q, mm(Up, np.ascontiguousarray(Vp.T)))
    # λ from the weighted σ_min
    A = whiten(J, L) if has_L else J
    okw, _, sw, _ = svd_cached(A, tiny, cA, cU, cs, cV, meta)
    if not okw:
        return False
    sigma = sw[m - 1]
    lam = damping_from_sigma(sigma, threshold, lambda_max)
    lam2 = lam * lam
    # W V, D, J_N
    if has_L:
        W = mm(L, np.ascontiguousarray(L.T))
        for i in range(n):
            for j in range(i + 1, n):
                a = 0.5 * (W[i, j] + W[j, i])
                W[i, j] = a
                W[j, i] = a
        WV = mm(W, V)
    else:
        W = np.eye(n)
        WV = V.copy()
    D = mm(np.ascontiguousarray(V.T), WV)
    JN = cholesky_solve(D, np.ascontiguousarray(WV.T))
    # V̇ = −J⁺_λ (J̇ V), J⁺_λ = V_j diag(s / (s² + λ²)) U_jᵀ
    JdV = mm(Jdot, V)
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
    u = mv(JN, qd_r)
    w = qd_r - mv(V, u)
    rhs = mtv(Vdot, mv(W, w)) - mtv(WV, mv(Vdot, u))
    if has_Wdot:
        rhs = rhs + mtv(V, mv(Wdot, w))
    h = cholesky_solve(D, rhs.reshape((r, 1)))
    V_out[:, :] = V
    JN_out[:, :] = JN
    for i in range(r):
        hN_out[i] = h[i, 0]
    return True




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
    drift = mv(Dh, qd_r)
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
    Gm, lo, up = torque_rows(G, c, tau_hi, has_tau)
    return closed_form_stack((Af, bf, wf, of), (L, has_L), (dkind, dthr, dmax), (has_box, lb, ub, Gm, lo, up), qp,
                             (x_out, eps_out, res_out), (cA, cU, cs, cV, meta))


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
        :data:`OK` when both stacks took the closed form, :data:`VELOCITY_DECLINED` (nothing
        valid) or :data:`ACCELERATION_DECLINED` (q̇_r valid).
    """
    n = v.shape[0]
    lo = np.empty(n)
    for i in range(n):
        lo[i] = -vmax[i]
    st = closed_form_stack((A, bv, w, offs), (L, has_L), (dkv, dtv, dmv),
                           (True, lo, vmax, np.zeros((0, n)), np.zeros(0), np.zeros(0)), qp, (qd_out, eps_v, res_v),
                           (cA, cU, cs, cV, meta))
    if st != OK:
        return VELOCITY_DECLINED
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
    G = H and its c, then the law. Returns :data:`OK` or :data:`ACCELERATION_DECLINED`."""
    n = v.shape[0]
    s = v - qd_r
    damp = kd * mv(H, s) if kd > 0.0 else mv(KD, s)
    Cq = mv(C, qd_r)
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
        return ACCELERATION_DECLINED
    tau = mv(H, qdd_out) + Cq + g
    if has_friction:
        tau = tau + fric
    tau_out[:] = tau - damp + ff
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
    H = symmetrize_upper(H)
    L, ok = cholesky_lower(H)
    M = offs[offs.shape[0] - 1]
    A = np.zeros((M, n))
    bv = np.zeros(M)
    ba = np.zeros(M)
    Dh = np.zeros((M, n))
    w = np.empty(M)
    J, Jd, zdot = main_terms(J6, dJ6, v, x, R, (rows, kind, main[:, :m], T_eye), (pva[0], R_d, theta_d), err_out)
    ff = force_terms(sel, E, Fd, f0, J6, ferr_out)
    if not ok:
        return False, H, L, A, bv, ba, Dh, w, J, Jd, ff
    zdd = np.empty(m)
    if mode == 0:
        for i in range(m):
            zt[i] = -err_out[i]
            zdt[i] = zdot[i]
    if mode == 2:
        hybrid_target_step((B, K, sel, free, Mdiag, E), (pva_prev[1], pva_prev[2], Fd_prev), (pva[1], pva[2], Fd),
                           f0, dt, zt, zdt, zdd)
    else:
        hybrid_target((B, K, sel, free, Mdiag, E), pva[1], pva[2], zdt, zt, Fd, f0, zdd)
    Jv = mv(J, v)
    for i in range(m):
        A[i] = J[i]
        Dh[i] = Jd[i]
        bv[i] = zdt[i] - lam * (-err_out[i] - zt[i]) - (zdot[i] - Jv[i])
        ba[i] = zdd[i] - lam * (zdot[i] - zdt[i])
        w[i] = w_main
    gradient_rows(L, q, v, gkind, grad, False, m, A, bv, w, gval_out)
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
    (:func:`acceleration_stage`, with the joint box lb ≤ q̈ ≤ ub); status :data:`OK`, :data:`VELOCITY_DECLINED` or
    :data:`NOT_POSITIVE_DEFINITE`.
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
    dkv = damping_kinds(damp_v)
    lo = np.empty(n)
    for i in range(n):
        lo[i] = -vmax[i]
    st = closed_form_stack((A, bv, w, offs), (L, has_L), (dkv, damp_v[1], damp_v[2]),
                           (True, lo, vmax, np.zeros((0, n)), np.zeros(0), np.zeros(0)), qp, (qd_out, eps_v, res_v),
                           (cA, cU, cs, cV, meta))
    return (OK if st == OK else VELOCITY_DECLINED), H, L, A, ba, Dh, w, J, Jd, ff, lb, ub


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
        :data:`OK`, :data:`VELOCITY_DECLINED` or :data:`ACCELERATION_DECLINED` (as :func:`self_motion_step`) or
        :data:`NOT_POSITIVE_DEFINITE`.
    """
    st, H, L, A, ba, Dh, w, J, Jd, ff, lb, ub = self_motion_task_front(
        H, J6, dJ6, q, v, x, R, rows, kind, main, T_eye, pva, pva_prev, R_d, theta_d, B, K, Fd, Fd_prev, f0, w_main,
        mode, dt, lam, zt, zdt, gkind, grad, offs, vmax, damp_v, has_L, has_box, bounds, horizon, qp,
        qd_out, err_out, ferr_out, gval_out, eps_v, res_v, cA, cU, cs, cV, meta)
    if st != OK:
        return st
    dka = damping_kinds(damp_a)
    return _self_motion_law(A, ba, Dh, w, offs, J, Jd, L, has_L, has_L, V_prev, sm, dka, damp_a[1], damp_a[2],
                            has_box, lb, ub, H, C, g, v, KD, kd, ff, friction[0], friction[1],
                            has_friction, tau_hi, has_tau, qp, qd_out, qdd_out, tau_out, eps_a, res_a, V_out,
                            cA, cU, cs, cV, meta, jA, jU, js, jV, jmeta)
