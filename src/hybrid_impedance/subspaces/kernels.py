r"""Compiled (numba) kernels of the extended-task-space decomposition and its drifts.

:func:`extended_task_space` and :func:`drifts` are the one definition of docs/theory.md §1–§4:
:func:`~hybrid_impedance.subspaces.compute_extended_task_space` and
:func:`~hybrid_impedance.subspaces.compute_drifts` validate their input and call them, and the
compiled controller steps call their pieces directly; nothing here checks
shapes. ``tests/oracles.py`` holds the dense textbook formulas they are tested against, and the
drifts are tested against central differences. The null-space basis kernels
(:func:`null_basis_aligned`) serve the compiled steps; :class:`~hybrid_impedance.subspaces.NullSpaceBasis`
keeps its NumPy form (with the rank-drop search of §1.5).

A metric W enters as ``(L, W, ident)``: its lower Cholesky factor, W itself, and
a flag for W = I (then L and W are not read). Failures are returned as a status
code of :mod:`hybrid_impedance.status` instead of raised (numba): ``OK`` or an ``ERR_*``
value, which the callers turn into the library's exceptions.

Every kernel accepts empty operands (k = 0, r = 0). The products, factorisations and
solves come from :mod:`hybrid_impedance.linalg`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..linalg import (
    apply_reflectors,
    fro,
    householder,
    mm,
    mtv,
    mv,
    polar,
    qr_factor,
    solve_lower,
    solve_lower_t,
    svd,
    svd_cached,
    sym,
    take,
    take2,
    upper_inverse,
    zeros,
    zeros2,
)
from ..status import ERR_DAMPING, ERR_FORCE, ERR_MOTION, ERR_NULL, OK

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def damped_factor(At, lam, ar=None):
    """The thin QR of X = [At; λI] (X = At when λ = 0), At (n, m): ``(F, tau, R, R_inv, ok)``, the
    reflectors of :func:`~hybrid_impedance.linalg.householder`, R (m, m) upper triangular with
    RᵀR = AtᵀAt + λ²I (docs/theory.md §1.1, §1.3) and its inverse; ok False when R is
    (numerically) singular or X has fewer rows than columns. The one factorisation behind
    :func:`damped_right_inverse`, :func:`null_basis_aligned` and the compiled ExHIC step."""
    n, m = At.shape
    if lam > 0.0:
        X = zeros2(ar, n + m, m)
        X[:n] = At
        for i in range(m):
            X[n + i, i] = lam
    else:
        X = At
    if X.shape[0] < m:
        return zeros2(ar, X.shape[0], m), zeros(ar, m), zeros2(ar, m, m), zeros2(ar, m, m), False
    F, tau = householder(X, ar)
    R = zeros2(ar, m, m)
    for i in range(m):
        for j in range(i, m):
            R[i, j] = F[i, j]
    R_inv, ok = upper_inverse(R, ar)
    return F, tau, R, R_inv, ok


@njit(**_JIT)
def damped_right_inverse(A, lam, ar=None):
    """``(A⁺_λ (n, p), R, R_inv, ok)`` from the thin QR of [Aᵀ; λI] (:func:`damped_factor`):
    A⁺_λ = Q[:n] R⁻ᵀ."""
    p, n = A.shape
    if p == 0:
        return zeros2(ar, n, 0), zeros2(ar, 0, 0), zeros2(ar, 0, 0), True
    F, tau, R, R_inv, ok = damped_factor(A.T, lam, ar)
    if not ok and F.shape[0] < p:
        return zeros2(ar, n, p), R, R_inv, False
    Q = zeros2(ar, F.shape[0], p)
    for i in range(p):
        Q[i, i] = 1.0
    apply_reflectors(F, tau, Q)
    return mm(Q[:n], R_inv.T, ar), R, R_inv, ok


@njit(**_JIT)
def damping_from_sigma(sigma, threshold, lambda_max):
    """λ = λ_max √(1 − (σ/σ₀)²) below σ₀, 0 above (``weighted.damping_from_sigma``)."""
    if sigma >= threshold:
        return 0.0
    return lambda_max * np.sqrt(1.0 - (sigma / threshold) ** 2)


@njit(**_JIT)
def weighted_singular_values(A, ar=None, cache=None):
    r"""The singular values (min(m, n),), descending, of A = J L⁻ᵀ (m, n) (docs/theory.md §1.3): J's
    singular values in the metric W = L Lᵀ, by the Jacobi :func:`~hybrid_impedance.linalg.svd`
    (LAPACK's should the sweeps not converge). The one definition: ``subspaces.weighted_singular_values``,
    ``weighted_sigma_min``, the ExHIC step and the self-motion level call it; ``cache`` (the
    buffers of :func:`~hybrid_impedance.linalg.svd_cached`, the self-motion level's: the stacks of
    its step have just decomposed the same whitened rows) reuses an SVD of the same matrix."""
    m, n = A.shape
    p = min(n, m)
    if cache is None:
        ok, _, s, _ = svd(A, 1e-14, ar)
    else:
        ok, _, s, _ = svd_cached(A, 1e-14, cache[0], cache[1], cache[2], cache[3], cache[4], ar)
    if ok:
        return s[:p]
    return np.linalg.svd(np.ascontiguousarray(A))[1][:p]


@njit(**_JIT)
def task_factor(J, L, ident, lam):
    """``(At = L⁻¹Jᵀ (n, m), A⁺_λ (n, m), R, R_inv, ok)``: RᵀR = J W⁻¹ Jᵀ + λ²I (``weighted.task_metric``)."""
    Jt = np.ascontiguousarray(J.T)
    At = Jt if ident else solve_lower(L, Jt)
    A_pinv, R, R_inv, ok = damped_right_inverse(np.ascontiguousarray(At.T), lam)
    return At, A_pinv, R, R_inv, ok


@njit(**_JIT)
def force_coordinates(R, E, ar=None):
    r"""The force coordinates of the force directions E = E_F (k, m) (docs/theory.md §2.3): the
    M-weighted right inverse :math:`E_F^{\#} = M^{-1}E_F^T(E_F M^{-1} E_F^T)^{-1} = R^T Q_F R_F^{-T}` (m, k)
    from the QR :math:`R E_F^T = Q_F R_F` (R (m, m) upper with RᵀR = M⁻¹), and R_F⁻¹ (k, k), so
    that Λ_F = R_F⁻¹R_F⁻ᵀ. Returns ``(E_F^#, R_F⁻¹, ok)``; ok False when E_F lacks full row rank."""
    Q_F, _, R_F_inv, ok = qr_factor(mm(R, E.T, ar), ar)
    return mm(R.T, mm(Q_F, R_F_inv.T, ar), ar), R_F_inv, ok


@njit(**_JIT)
def motion_coordinates(N, E_Fs, E, ar=None):
    r"""The motion coordinates (docs/theory.md §2.2): :math:`E_P = N^+(I - E_F^{\#}E_F)` (m − k, m) for the
    motion basis N (m, m − k), with N⁺ = R_N⁻¹Q_Nᵀ from N = Q_N R_N, E_F^# (m, k) of
    :func:`force_coordinates` and E = E_F (k, m). Returns ``(E_P, R_N⁻¹, ok)`` (NᵀN = R_NᵀR_N); ok
    False when N lacks full column rank."""
    Q_N, _, R_N_inv, ok = qr_factor(N, ar)
    N_pinv = mm(R_N_inv, Q_N.T, ar)
    C = mm(mm(N_pinv, E_Fs, ar), E, ar)
    mk, m = N_pinv.shape
    E_P = take2(ar, mk, m)
    for i in range(mk):
        for j in range(m):
            E_P[i, j] = N_pinv[i, j] - C[i, j]
    return E_P, R_N_inv, ok


@njit(**_JIT)
def null_coordinates(V, L, ident, ar=None):
    r"""The null-space coordinates ẋ_N = J_N q̇ of a basis V (n, r) (docs/theory.md §1.4): the W-weighted
    left inverse J_N = (VᵀWV)⁻¹ VᵀW = R_V⁻¹ (L Q_V)ᵀ from the QR Lᵀ V = Q_V R_V (W = L Lᵀ; W = I when
    ``ident``, L then not read), so that R_VᵀR_V = VᵀWV = Λ_N under W = H (§3.2).
    Returns ``(J_N (r, n), R_V (r, r), R_V⁻¹, ok)``; ok False when V is (numerically) rank deficient."""
    LtV = V if ident else mm(L.T, V, ar)
    Q_V, R_V, R_V_inv, ok = qr_factor(LtV, ar)
    LQ = Q_V if ident else mm(L, Q_V, ar)
    return mm(R_V_inv, LQ.T, ar), R_V, R_V_inv, ok


@njit(**_JIT)
def null_drift(V, V_dot, u, v, W, ident, Wd, has_Wd, R_V_inv, ar=None):
    r"""The null-space drift h_N = J̇_N q̇ (docs/theory.md §4.3) of :func:`null_coordinates`' J_N:

    .. math:: h_N = (V^TWV)^{-1}\,[\dot V^T W w - V^T W \dot V u + V^T \dot W w],\quad u = J_N\dot q,\ w = \dot q - V u,

    with (VᵀWV)⁻¹ = R_V⁻¹R_V⁻ᵀ. V, V̇ (n, r); v (n,) the velocity it is taken at and u (r,) = J_N v (the
    caller's null-space velocity); W, Ẇ (n, n) the metric and its rate (W = I when ``ident``, Ẇ = 0
    unless ``has_Wd``: then neither is read). Returns h_N (r,)."""
    n, r = V.shape
    w = mv(V, u, ar)
    for i in range(n):
        w[i] = v[i] - w[i]
    Vdu = mv(V_dot, u, ar)
    Ww = w if ident else mv(W, w, ar)
    WVdu = Vdu if ident else mv(W, Vdu, ar)
    rhs = mtv(V_dot, Ww, ar)
    back = mtv(V, WVdu, ar)
    for c in range(r):
        rhs[c] -= back[c]
    if has_Wd:
        extra = mtv(V, mv(Wd, w, ar), ar)
        for c in range(r):
            rhs[c] += extra[c]
    return gram_solve(R_V_inv, rhs, ar)


@njit(**_JIT)
def extended_task_space(J, L, W, ident, H, V, E, N, lam, consistent):
    r"""The decomposition of ``compute_extended_task_space`` (docs/theory.md §1–§3).

    Returns ``(status, J_pinv, M, M_inv, W_inv_Jt, J_N, WV, E_P, E_F_sharp, J_P, J_F,
    J_E, J_E_inv, Lam_P, Lam_F, Lam_N, R, R_inv, R_F_inv, R_N_inv, R_V_inv)``.
    """
    At, A_pinv, R, R_inv, ok = task_factor(J, L, ident, lam)
    m, n = J.shape
    k = E.shape[0]
    status = OK if ok else ERR_DAMPING
    both = np.empty((n, 2 * m))
    both[:, :m] = A_pinv
    both[:, m:] = At
    if not ident:
        both = solve_lower_t(L, both)
    J_pinv = np.ascontiguousarray(both[:, :m])
    W_inv_Jt = np.ascontiguousarray(both[:, m:])
    M_inv = mm(At.T, At)
    if lam > 0.0:
        for i in range(m):
            M_inv[i, i] += lam * lam
    M_inv = sym(M_inv)
    M = sym(mm(R_inv, R_inv.T))

    # force coordinates: E_F^# = Rᵀ Q_F R_F⁻ᵀ with R E_Fᵀ = Q_F R_F
    E_F_sharp, R_F_inv, ok = force_coordinates(R, E)
    if status == OK and not ok:
        status = ERR_FORCE

    # motion coordinates: E_P = N⁺ (I − E_F^# E_F)
    E_P, R_N_inv, ok = motion_coordinates(np.ascontiguousarray(N), E_F_sharp, E)
    if status == OK and not ok:
        status = ERR_MOTION

    # null-space coordinates: J_N = R_V⁻¹ (L Q_V)ᵀ with Lᵀ V = Q_V R_V
    J_N, R_V, R_V_inv, ok = null_coordinates(np.ascontiguousarray(V), L, ident)
    if status == OK and not ok:
        status = ERR_NULL
    WV = np.ascontiguousarray(V).copy() if ident else mm(W, V)

    J_P = mm(E_P, J)
    J_F = mm(E, J)
    JpN = mm(J_pinv, N)
    JpF = mm(J_pinv, E_F_sharp)
    J_E = np.empty((n, n))
    J_E[: m - k] = J_P
    J_E[m - k: m] = J_F
    J_E[m:] = J_N
    J_E_inv = np.empty((n, n))
    J_E_inv[:, : m - k] = JpN
    J_E_inv[:, m - k: m] = JpF
    J_E_inv[:, m:] = V
    if consistent:
        RiN = mm(R_inv.T, N)
        Lam_P = sym(mm(RiN.T, RiN))
        Lam_F = sym(mm(R_F_inv, R_F_inv.T))
        Lam_N = sym(mm(R_V.T, R_V))
    else:
        Lam_P = sym(mm(JpN.T, mm(H, JpN)))
        Lam_F = sym(mm(JpF.T, mm(H, JpF)))
        Lam_N = sym(mm(V.T, mm(H, V)))
    return (status, J_pinv, M, M_inv, W_inv_Jt, J_N, WV, E_P, E_F_sharp, J_P, J_F, J_E, J_E_inv,
            Lam_P, Lam_F, Lam_N, R, R_inv, R_F_inv, R_N_inv, R_V_inv)


@njit(**_JIT)
def transport_derivative(J, Jdot, V, lam, ar=None):
    """V̇ = −J⁺_λ J̇ V (Moore–Penrose, damped; docs/theory.md §1.5); ``(V_dot, ok)``: :func:`transport_from_factor`
    on the :func:`damped_factor` of Jᵀ."""
    n, r = V.shape
    if J.shape[0] == 0 or r == 0:
        return zeros2(ar, n, r), True
    return transport_from_factor(damped_factor(J.T, lam, ar), Jdot, V, ar)


@njit(**_JIT)
def transport_from_factor(factor, Jdot, V, ar=None):
    """V̇ = −J⁺_λ J̇ V for J (m, n), given ``factor`` = :func:`damped_factor` (Jᵀ, λ): J⁺_λ = Q[:n] R⁻ᵀ
    with Q the reflectors' thin factor, so V̇ = −(Q [R⁻ᵀ J̇V; 0])[:n]; ``(V_dot (n, r), ok)``."""
    F, tau, _, R_inv, ok = factor
    n, r = V.shape
    m = R_inv.shape[0]
    Z = mm(Jdot, V, ar)
    Y = zeros2(ar, F.shape[0], r)
    for c in range(r):
        for i in range(m):
            s = 0.0
            for j in range(i + 1):
                s += R_inv[j, i] * Z[j, c]
            Y[i, c] = -s
    apply_reflectors(F, tau, Y)
    return Y[:n], ok


@njit(**_JIT)
def gram_solve(R_inv, y, ar=None):
    """(RᵀR)⁻¹ y = R⁻¹ R⁻ᵀ y for R⁻¹ (b, b), y (b,): a solve with a Gram matrix from its square-root factor."""
    return mv(R_inv, mtv(R_inv, y, ar), ar)


@njit(**_JIT)
def S_dot_times(Z, Jd, B, Wd, has_Wd, ar=None):
    r"""Ṡ Z (m, k) for Z (m, k), Ṡ = J̇B + (J̇B)ᵀ − BᵀẆB the rate of S = J W⁻¹ Jᵀ + λ²I (docs/theory.md §4.3;
    λ constant), with B = W⁻¹Jᵀ (n, m), J̇ (m, n) and Ẇ (n, n) (read only if ``has_Wd``): Ṡ itself for Z = I."""
    m, n = Jd.shape
    k = Z.shape[1]
    BZ = mm(B, Z, ar)  # (n, k)
    U = take2(ar, n, k)  # J̇ᵀ Z − Ẇ B Z
    for i in range(n):
        for c in range(k):
            s = 0.0
            for j in range(m):
                s += Jd[j, i] * Z[j, c]
            if has_Wd:
                for j in range(n):
                    s -= Wd[i, j] * BZ[j, c]
            U[i, c] = s
    out = take2(ar, m, k)
    for i in range(m):
        for c in range(k):
            s = 0.0
            for j in range(n):
                s += B[j, i] * U[j, c] + Jd[i, j] * BZ[j, c]
            out[i, c] = s
    return out


@njit(**_JIT)
def motion_drift_terms(E_F, R_F_inv, S, SdE, Ed, has_Ed, ar=None):
    r"""The y-independent terms of :func:`motion_drift_times`: (E_F, R_F⁻¹, S E_Fᵀ, Ṡ E_Fᵀ, S Ė_Fᵀ,
    C = E_F Ṡ E_Fᵀ + Ė_F S E_Fᵀ + E_F S Ė_Fᵀ (k, k), Ė_F, has_Ed) for E_F, Ė_F (k, m), R_F⁻¹ (k, k) with
    E_F S E_Fᵀ = R_FᵀR_F, S (m, m) and SdE = Ṡ E_Fᵀ (m, k) (:func:`S_dot_times`); Ė_F read only if ``has_Ed``."""
    SE = mm(S, E_F.T, ar)
    C = mm(E_F, SdE, ar)
    SEd = SE
    if has_Ed:
        SEd = mm(S, Ed.T, ar)
        C1 = mm(Ed, SE, ar)
        C2 = mm(E_F, SEd, ar)
        for i in range(C.shape[0]):
            for j in range(C.shape[1]):
                C[i, j] += C1[i, j] + C2[i, j]
    return E_F, R_F_inv, SE, SdE, SEd, C, Ed, has_Ed


@njit(**_JIT)
def motion_drift_times(y, terms, motion, ar=None):
    r"""Ė_P y (m − k,) for y (m,) (docs/theory.md §4.3), from E_P = N⁺(I − E_F^# E_F) and
    E_F^# = S E_Fᵀ G, G = (E_F S E_Fᵀ)⁻¹:

    .. math::
        \dot E_P y = (N^TN)^{-1} N^T\big(-\dot E_F^{\#} E_F y - E_F^{\#}\dot E_F y - \dot N E_P y\big),\quad
        \dot E_F^{\#} a = \dot S E_F^T b - S E_F^T G C b + S\dot E_F^T b,\ b = G a,

    C as :func:`motion_drift_terms` (``terms``; the terms in Ė_F and Ṅ only when Ė_F ≠ 0).
    ``motion`` = (E_F^# (m, k), N (m, m − k), Ṅ (m, m − k), E_P (m − k, m), R_N⁻¹ (m − k, m − k) with
    NᵀN = R_NᵀR_N). Zero for k = 0."""
    E_F, R_F_inv, SE, SdE, SEd, C, Ed, has_Ed = terms
    E_Fs, N, N_dot, E_P, R_N_inv = motion
    mk = N.shape[1]
    k = E_F.shape[0]
    if k == 0:
        return zeros(ar, mk)
    m = y.shape[0]
    b = gram_solve(R_F_inv, mv(E_F, y, ar), ar)
    Gc = gram_solve(R_F_inv, mv(C, b, ar), ar)
    T_dot_y = take(ar, m)  # −Ė_F^# E_F y − E_F^# Ė_F y
    Ed_y = mv(Ed, y, ar) if has_Ed else b
    for i in range(m):
        s = 0.0
        for c in range(k):
            s += SE[i, c] * Gc[c] - SdE[i, c] * b[c]
            if has_Ed:
                s -= SEd[i, c] * b[c] + E_Fs[i, c] * Ed_y[c]
        T_dot_y[i] = s
    rhs_P = mtv(N, T_dot_y, ar)
    if has_Ed:
        corr = mtv(N, mv(N_dot, mv(E_P, y, ar), ar), ar)
        for i in range(mk):
            rhs_P[i] -= corr[i]
    return gram_solve(R_N_inv, rhs_P, ar)


@njit(**_JIT)
def drifts(J, Jd, v, metric, E_Fdot, extra, ets):
    r"""The drifts of ``compute_drifts`` (docs/theory.md §4).

    Returns ``(status, h_P, h_F, h_N, Jdot_v, V_dot, N_dot, S_dot, E_P_dot_extra)``;
    ``E_P_dot_extra`` is empty unless ``has_extra``.

    J, Jd (m, n), v (n,); ``metric`` = (W, ident, Ẇ, has_Wd); ``E_Fdot`` = (Ė_F, has_Ed);
    ``extra`` = (y, has_extra); ``ets`` = (N, V, E_P, B = W⁻¹Jᵀ, S = M⁻¹, E_F, E_F^#, R_F⁻¹, R_N⁻¹, R_V⁻¹,
    J_N, W V, λ) from :func:`extended_task_space`.
    """
    W, ident, Wd, has_Wd = metric
    Ed, has_Ed = E_Fdot
    extra, has_extra = extra
    N, V, E_P, B, S, E_F, E_Fs, R_F_inv, R_N_inv, R_V_inv, J_N, _WV, lam = ets
    x = mv(J, v)
    Jdot_v = mv(Jd, v)
    S_dot = S_dot_times(np.eye(J.shape[0]), Jd, B, Wd, has_Wd)
    V_dot, ok = transport_derivative(J, Jd, V, lam)
    status = OK if ok else ERR_DAMPING
    if has_Ed:
        N_dot, ok = transport_derivative(E_F, Ed, N, 0.0)
        if status == OK and not ok:
            status = ERR_FORCE
    else:
        N_dot = np.zeros(N.shape)
    h_F = mv(E_F, Jdot_v)
    if has_Ed:
        h_F = h_F + mv(Ed, x)
    terms = motion_drift_terms(E_F, R_F_inv, S, mm(S_dot, E_F.T), Ed, has_Ed)
    motion = (E_Fs, N, N_dot, E_P, R_N_inv)
    h_P = motion_drift_times(x, terms, motion) + mv(E_P, Jdot_v)
    E_P_dot_y = np.zeros(0)
    if has_extra:
        E_P_dot_y = motion_drift_times(extra, terms, motion)
    h_N = null_drift(V, V_dot, mv(J_N, v), v, W, ident, Wd, has_Wd, R_V_inv)
    return status, h_P, h_F, h_N, Jdot_v, V_dot, N_dot, S_dot, E_P_dot_y


@njit(**_JIT)
def complement(F, tau, p, n, ar=None):
    """Columns p… of the full Q of a Householder QR (:func:`householder` of Aᵀ): null(A)."""
    Q = zeros2(ar, n, n - p)
    for i in range(n - p):
        Q[p + i, i] = 1.0
    apply_reflectors(F, tau, Q)
    return Q


@njit(**_JIT)
def null_basis_aligned(A, previous, rank_tol, ar=None):
    r"""The null-space basis of A (p, n) closest to ``previous`` (n, n − p): orthogonal Procrustes,
    continuous through a rank drop (``nullspace.NullSpaceBasis``, docs/theory.md §1.5).

    The right singular directions of A with σ_i ≤ ``rank_tol`` · σ₁ join the search
    space; the QR of Aᵀ proves there are none when
    :math:`1/\lVert R^{-1}\rVert_F > \text{rank\_tol}\,\lVert R\rVert_F` (these bound
    σ_p from below and σ₁ from above), and only otherwise is the SVD computed.
    """
    p, n = A.shape
    r = n - p
    if r == 0:
        return zeros2(ar, n, 0)
    if p == 0:
        Q = zeros2(ar, n, n)
        for i in range(n):
            Q[i, i] = 1.0
        return mm(Q, polar(mm(Q.T, previous, ar), ar), ar)
    F, tau, R, R_inv, ok = damped_factor(A.T, 0.0, ar)
    return null_basis_from_factor(A, (F, tau, R, R_inv, ok), previous, rank_tol, ar)


@njit(**_JIT)
def null_basis_from_factor(A, factor, previous, rank_tol, ar=None):
    """:func:`null_basis_aligned` for A (p, n), 0 < p < n, given ``factor`` = :func:`damped_factor`
    (Aᵀ, 0) (a caller that needs the QR of Aᵀ anyway)."""
    p, n = A.shape
    F, tau, R, R_inv, ok = factor
    if ok and 1.0 / fro(R_inv) > rank_tol * fro(R):
        Q = complement(F, tau, p, n, ar)
        return mm(Q, polar(mm(Q.T, previous, ar), ar), ar)
    _, s, Vt = np.linalg.svd(np.ascontiguousarray(A))
    d = p
    if s[0] > 0.0:
        d = 0
        for i in range(p):
            if s[i] <= rank_tol * s[0]:
                d += 1
    Q = np.ascontiguousarray(Vt[p - d:].T)
    if d == 0:
        return mm(Q, polar(mm(Q.T, previous)))
    U, _, Wt = np.linalg.svd(mm(Q.T, previous), full_matrices=False)
    return mm(Q, mm(U, Wt))
