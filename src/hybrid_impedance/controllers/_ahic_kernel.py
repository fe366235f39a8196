r"""The compiled steps of :class:`~hybrid_impedance.AHIC` (docs/theory.md §5, §11): the main task's
and gradient tasks' rows, the closed-form stack (:func:`hybrid_impedance.qp.kernels.closed_form_stack`)
and the torque law in one call. Private to :mod:`hybrid_impedance.controllers`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..linalg import cholesky_lower, mv, symmetrize_upper
from ..qp.kernels import closed_form_stack, joint_bounds, torque_rows
from ..status import NOT_POSITIVE_DEFINITE, OK
from ..tasks.kernels import force_terms, gradient_rows, hybrid_target, main_terms


@njit(cache=True, nogil=True)
def damping_kinds(damping):
    """The (K,) int64 damping kinds of a solver's (3, K) damping pack (kind, threshold, maximum)."""
    out = np.empty(damping.shape[1], dtype=np.int64)
    for k in range(out.shape[0]):
        out[k] = int(damping[0, k])
    return out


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
    H = symmetrize_upper(H)
    L, ok = cholesky_lower(H)
    if not ok:
        return NOT_POSITIVE_DEFINITE
    J, Jd, zdot = main_terms(J6, dJ6, v, x, R, (rows, kind, T, T_eye), (pva[0], R_d, theta_d), err_out)
    drift = mv(Jd, v)
    z = -err_out
    cta = np.empty(m)
    hybrid_target((B, K, sel, free, Mdiag, E), v_d, a_d, zdot, z, Fd, f0, cta)
    ff = force_terms(sel, E, Fd, f0, J6, ferr_out)
    # the stacked rows
    M = offs[offs.shape[0] - 1]
    A = np.empty((M, n))
    b = np.empty(M)
    w = np.empty(M)
    for i in range(m):
        A[i] = J[i]
        b[i] = cta[i] - drift[i]
        w[i] = w_main
    gradient_rows(L, q, v, gkind, grad, True, m, A, b, w, gval_out)
    c = nle + ff
    lb = np.empty(n)
    ub = np.empty(n)
    if has_box:
        joint_bounds(q, v, bounds[0], bounds[1], bounds[2], horizon, horizon, lb, ub)
    G, lo, up = torque_rows(H, c, tau_hi, has_tau)
    st = closed_form_stack((A, b, w, offs), (L, has_L), (damping_kinds(damping), damping[1], damping[2]),
                           (has_box, lb, ub, G, lo, up), qp, (qdd_out, eps_out, res_out), (cA, cU, cs, cV, meta))
    if st != OK:
        return st
    tau_out[:] = mv(H, qdd_out) + nle + ff
    return OK
