"""Independent, written-out NumPy versions of the library's equations (docs/theory.md), for tests.

Each oracle is the textbook formula with dense inverses and solves: slow and less accurate near a
singularity, but independent of the library's factorisations, so a test that compares the library
with it checks the equation, not one implementation against a copy of itself.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np


def extended_task_space(J, W, H, V, E_F, N, damping=0.0, consistent=True):
    r"""docs/theory.md §1–§3: J⁺_W, M, J_N, E_F^#, E_P, J_E, J_E⁻¹ and the inertia blocks.

    J (m, n), W and H (n, n), V (n, n − m), E_F (k, m), N (m, m − k); ``consistent``: W is H
    (then Λ_P = NᵀMN, Λ_F = (E_F M⁻¹ E_Fᵀ)⁻¹, Λ_N = VᵀHV; else the blocks of J_E⁻ᵀ H J_E⁻¹).
    """
    m = J.shape[0]
    W_inv = np.linalg.inv(W)
    M_inv = J @ W_inv @ J.T + damping**2 * np.eye(m)
    M = np.linalg.inv(M_inv)
    J_pinv = W_inv @ J.T @ M
    E_F_sharp = M_inv @ E_F.T @ np.linalg.inv(E_F @ M_inv @ E_F.T) if E_F.shape[0] else np.zeros((m, 0))
    E_P = np.linalg.solve(N.T @ M @ N, N.T @ M)
    J_N = np.linalg.solve(V.T @ W @ V, V.T @ W)
    JpN, JpF = J_pinv @ N, J_pinv @ E_F_sharp
    if consistent:
        Lam_P = N.T @ M @ N
        Lam_F = np.linalg.inv(E_F @ M_inv @ E_F.T) if E_F.shape[0] else np.zeros((0, 0))
        Lam_N = V.T @ H @ V
    else:
        Lam_P, Lam_F, Lam_N = JpN.T @ H @ JpN, JpF.T @ H @ JpF, V.T @ H @ V
    return SimpleNamespace(
        J_pinv=J_pinv, M=M, M_inv=M_inv, W_inv_Jt=W_inv @ J.T, J_N=J_N, WV=W @ V, E_P=E_P,
        E_F_sharp=E_F_sharp, J_P=E_P @ J, J_F=E_F @ J, J_E=np.vstack([E_P @ J, E_F @ J, J_N]),
        J_E_inv=np.hstack([JpN, JpF, V]), Lam_P=Lam_P, Lam_F=Lam_F, Lam_N=Lam_N,
    )


def cartesian_target_acceleration(M, B, K, S, X_err, Xdot, Xdot_d, Xddot_d, F_d, F_e):
    r"""The CTA of docs/theory.md §5.2, written out:

    .. math::
        \ddot X_t = S\ddot X_d + M^{-1}\big[B(S\dot X_d - \dot X) + KS(X_d - X) + (I - S)(F_d - F_e)\big]

    with every quantity in the task's (constraint-frame) coordinates; ``X_err`` = X_d − X.
    """
    I = np.eye(S.shape[0])
    return S @ Xddot_d + np.linalg.solve(M, B @ (S @ Xdot_d - Xdot) + K @ S @ X_err + (I - S) @ (F_d - F_e))
