r"""The compiled ExHIC step (private): decomposition, drifts and law in one call.

Operation for operation the law of :meth:`ExHIC._compute` (docs/theory.md §1–§4),
built from the kernels of :mod:`hybrid_impedance.subspaces._kernels`; the
controller gathers its inputs (state, geometry, targets) and unpacks the result.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..subspaces import _kernels as K

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

#: H not numerically positive definite (raised as ``numpy.linalg.LinAlgError``).
ERR_INERTIA = 5


@njit(**_JIT)
def _target(M, has_M, Lam, wrench):
    """M⁻¹ wrench with the block's target inertia (Λ of the block when ``not has_M``)."""
    if wrench.shape[0] == 0:
        return np.zeros(0)
    return K.spd_solve(M if has_M else Lam, wrench)


@njit(**_JIT)
def exhic_step(H, C, g, v, J, Jd, JtF, V_prev, N_prev, E, Ed, has_Ed, F_task,
               xe, xd_dot, xd_ddot, grad, has_grad, manip_rows,
               K_P, B_P, M_P, has_M_P, K_F, B_F, M_F, has_M_F, B_N, M_N, has_M_N,
               metric_H, sigma0, lam_max, f_d, kappa):
    r"""One ExHIC torque (docs/theory.md §4.2) and what the controller reports.

    Shapes: n joints, m task rows, k ∈ {0, 1} force rows, r = n − m. H, C (n, n),
    g, v, JtF = J_linᵀF (n,), J, Jd (m, n), V_prev (n, r), N_prev (m, m − k), E, Ed (k, m),
    F_task, xe, xd_dot, xd_ddot (m,), grad (n,), manip_rows: indices of J's rows for
    the manipulability. Gains in task space (m, m) (K_F, B_F, M_F (k, k); B_N, M_N (r, r)).

    Returns ``(status, tau, lam, V, N, a_E, h_E, e_P, e_F, lam_F, e_N_dot, x_N_dot,
    manipulability)``; status is a ``_kernels`` code (``OK`` = 0).
    """
    n = H.shape[0]
    m = J.shape[0]
    k = E.shape[0]
    r = n - m
    ident = not metric_H
    L, okH = K.cholesky_lower(H)
    W = H if metric_H else np.eye(n)

    # singularity-robust damping from σ_min(J L⁻ᵀ); the QR's R bounds it from below
    Jt = np.ascontiguousarray(J.T)
    At = Jt if ident else K.solve_lower(L, Jt)
    A_pinv, R, R_inv, ok = K.damped_right_inverse(np.ascontiguousarray(At.T), 0.0)
    lam = 0.0
    if sigma0 > 0.0 and lam_max > 0.0:
        if not (ok and 1.0 / K.fro(R_inv) >= sigma0):
            sigma = np.linalg.svd(At)[1][-1] if m <= n else 0.0
            lam = K.damping_from_sigma(sigma, sigma0, lam_max)
            if lam > 0.0:
                A_pinv, R, R_inv, ok = K.damped_right_inverse(np.ascontiguousarray(At.T), lam)

    V = K.null_basis_aligned(J, V_prev)
    N = K.null_basis_aligned(E, N_prev)
    (status, J_pinv, M, M_inv, W_inv_Jt, J_N, WV, E_P, E_Fs, J_P, J_F, J_E, J_E_inv,
     Lam_P, Lam_F, Lam_N, R, R_inv, R_F_inv, R_N_inv, R_V_inv) = K.extended_from_factor(
        J, L, W, ident, H, V, E, N, lam, metric_H, At, A_pinv, R, R_inv, ok)
    if not okH:
        status = ERR_INERTIA

    # desired motion: tangential part only in contact
    if k > 0:
        P = K.mm(N, N.T)
        xd_dot = K.mv(P, xd_dot)
        xd_ddot = K.mv(P, xd_ddot)
    Wd = C + C.T
    (st2, h_P, h_F, h_N, Jdot_v, V_dot, N_dot, S_dot, E_P_dot_xd) = K.drifts(
        J, Jd, v, W, ident, Wd, metric_H, Ed, has_Ed, xd_dot, True,
        N, V, E_P, W_inv_Jt, M_inv, E, E_Fs, R_F_inv, R_N_inv, R_V_inv, J_N, WV, lam)
    if status == K.OK:
        status = st2
    x_dot = K.mv(J, v)

    # motion target a_P (docs/theory.md §2.5, §4.1)
    e_P = K.mtv(N, xe)
    e_P_dot = K.mv(E_P, xd_dot - x_dot)
    r_Pd_ddot = K.mv(E_P, xd_ddot) + E_P_dot_xd
    wrench_P = K.mv(K.mm(N.T, K.mm(B_P, N)), e_P_dot) + K.mv(K.mm(N.T, K.mm(K_P, N)), e_P)
    M_Pp = K.mm(N.T, K.mm(M_P, N)) if has_M_P else Lam_P
    a_P = r_Pd_ddot + _target(M_Pp, True, Lam_P, wrench_P)

    # force target a_F, λ_F = E_F^#ᵀ F (docs/theory.md §2.3)
    lam_F = K.mtv(E_Fs, F_task)
    e_F = -f_d * np.ones(k) - lam_F
    r_F_dot = K.mv(E, x_dot)
    a_F = _target(M_F, has_M_F, Lam_F, K.mv(K_F, e_F) - K.mv(B_F, r_F_dot))

    # null-space target a_N (docs/theory.md §4.4)
    x_N_dot = K.mv(J_N, v)
    if r > 0 and has_grad:
        x_Nd_dot = kappa * K.spd_solve(Lam_N, K.mtv(V, grad))
    else:
        x_Nd_dot = np.zeros(r)
    e_N_dot = x_Nd_dot - x_N_dot
    a_N = _target(M_N, has_M_N, Lam_N, K.mv(B_N, e_N_dot))

    # τ = J_Eᵀ blockdiag(Λ_P, Λ_F, Λ_N)(a_E − h_E) + C q̇ + g + Jᵀ F (docs/theory.md §4.2)
    tau = (K.mtv(J_P, K.mv(Lam_P, a_P - h_P)) + K.mtv(J_F, K.mv(Lam_F, a_F - h_F))
           + K.mtv(J_N, K.mv(Lam_N, a_N - h_N)) + K.mv(C, v) + g + JtF)
    a_E = np.concatenate((a_P, a_F, a_N))
    h_E = np.concatenate((h_P, h_F, h_N))

    # manipulability √det(J_m J_mᵀ) = ∏ diag(chol(J_m J_mᵀ)); 0 at a singularity
    Jm = np.empty((manip_rows.shape[0], n))
    for i in range(manip_rows.shape[0]):
        Jm[i] = J[manip_rows[i]]
    Lm, okm = K.cholesky_lower(K.mm(Jm, Jm.T))
    manip = 0.0
    if okm:
        manip = 1.0
        for i in range(Lm.shape[0]):
            manip *= Lm[i, i]
    return status, tau, lam, V, N, a_E, h_E, e_P, e_F, lam_F, e_N_dot, x_N_dot, manip
