r"""The compiled steps of :class:`~hybrid_impedance.AHIC` (docs/theory.md §5, §11): the main task's
and gradient tasks' rows, the closed-form stack (:func:`hybrid_impedance.qp.kernels.closed_form_stack`)
and the torque law in one call. Private to :mod:`hybrid_impedance.controllers`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..linalg import arena_reset, cholesky_lower, factor_product, mv, mv_to, symmetrize_upper, take, take2, zeros2
from ..qp.kernels import (
    certified_clearance_rows,
    closed_form_stack,
    joint_bounds,
    stacked_rows,
    torque_rows,
    velocity_bounds,
)
from ..qp.stack_kernel import (
    FEASIBLE,
    MUST_RAISE,
    R_EPS,
    R_FEASIBLE,
    R_ITERS,
    R_STATUS,
    R_USED_QP,
    SOLVED,
    solve_levels,
)
from ..status import FALLBACK, NOT_POSITIVE_DEFINITE, OK
from ..tasks.kernels import force_terms, gradient_rows, hybrid_target, main_terms


@njit(cache=True, nogil=True)
def computed_torque(H, qdd, nle, ff, out):
    r"""The AHIC law (docs/theory.md §5.4), its one definition: τ = H q̈* + (C q̇ + g) + Σ Jᵀ F into
    out (n,) [N·m] from H (n, n) (symmetric, both triangles filled), q̈* (n,) [rad/s²] the stack's
    solution, nle (n,) = C q̇ + g and ff (n,) the measured-force feed-forward; returns out."""
    mv_to(H, qdd, out)
    for i in range(out.shape[0]):
        out[i] = out[i] + nle[i] + ff[i]
    return out


@njit(cache=True, nogil=True)
def ahic_step(state, target, task, stack, ws, qp=None):
    r"""One :class:`~hybrid_impedance.controllers.AHIC` step for the library's own tasks (docs/theory.md §11):
    the main :class:`~hybrid_impedance.tasks.HybridTask`'s rows and CTA (§5.1–§5.2), the gradient
    tasks' rows Lᵀ and targets Lᵀ q̈₀ (§5.5), the prioritised stack under the box and the torque
    rows (:func:`closed_form_stack`) and the computed-torque law τ = H q̈* + C q̇ + g + J_eᵀ F_e (§5.4).

    Args:
        state: this step's (H, nle, J6, dJ6, q, v, x, R, f0): H (n, n) the inertia (its upper triangle is
            read); nle (n,) C q̇ + g; J6, dJ6 (6, n) the tip Jacobian and its derivative
            (LOCAL_WORLD_ALIGNED); q (n,) the joints' coordinates (``RobotModel.joint_positions``), v (n,);
            x (3,), R (3, 3) the tip pose; f0 (3,) the measured tip
            force (its Jᵀ F feed-forward only when finite).
        target: this step's (pva, R_d, theta_d, Fd, grad): pva (3, 3) the desired tip position, velocity
            and acceleration; R_d (3, 3) or ``theta_d`` the orientation target; Fd (m,) the desired
            force; grad (P, n + 3) the gradient tasks' [q_ref or ∇w | κ | D₀ | weight], in stacking order.
        task: the tasks' constants (main, gkind): ``main`` the main task's
            :meth:`~hybrid_impedance.tasks.HybridTask.kernel_params` (rows (m,) int64 of the 6 tip rows,
            kind of :data:`KIND_CODES`, pack (m, m + 6) = [T | E | sel | free | Mdiag] as
            :func:`hybrid_target`, T_eye: T = I, B, K (m, m), w_main the row weight), ``gkind``
            (P,) int64: 0 for a posture (∇w = q_ref − q, its value −½‖∇w‖² into the diagnostics)
            and 1 for a gradient computed by the caller.
        stack: (offs, metric_H, limits, solver, clearance): offs (K+1,) int64 the levels' row offsets (main task
            first, then n rows per gradient task); metric_H: W = H (else I); limits
            :meth:`~hybrid_impedance.tasks.TaskStack.kernel_limits` as (has_box, bounds (4, n) =
            (q_min, q_max, v_max, brake), horizon [s], has_tau, tau_hi (n,)): the box of :func:`joint_bounds`
            and the rows −τ_hi − c ≤ H q̈ ≤ τ_hi − c with c = nle + J_eᵀF_e; solver
            :meth:`~hybrid_impedance.qp.PriorityQP.kernel_params` (damping, settings, SVD cache); clearance
            (G_c (p, n), l_c (p,), bounded): the collision rows G_c q̈ ≥ l_c
            (:meth:`~hybrid_impedance.tasks.TaskStack.collision_rows`; p may be 0), after the torque rows, and
            bounded = (W (r, n), d, rate, drift (r,), d_s, a) rows known through bounds
            (:meth:`~hybrid_impedance.tasks.TaskStack.certified_rows`; r may be 0), checked through
            :func:`certified_clearance_rows` on the horizon.
        ws: the controller's workspace (tau_out (n,), out, o, ar): into ``out`` (the step's diagnostics
            vector) at the offsets ``o`` (15,) int64: err (m,) X_d − X, ferr (m,) F_d − F_e on the force
            axes (NaN on motion axes), gval (P,), qdd (n,), eps and res (K,) (each level's damping and
            residual); then, written by the QP levels only: used, iters, solved and status (K,) (each level's QP
            use, iterations, solved flag and status code), the feasible and best-effort flags (2,), the softened
            bounds (3n,), x* (n,), (lb, ub) (2n,) and each level's feasible flag (K,)
            (:func:`~hybrid_impedance.qp.stack_kernel.solve_levels`);
            ``ar`` the arena (:mod:`hybrid_impedance.linalg`) of every intermediate array.
        qp: ``None`` (the closed form alone), or a :class:`~hybrid_impedance.bundle.Bundle` of the solver's
            :meth:`~hybrid_impedance.qp.PriorityQP.qp_tables` for the step's rows and box: where the closed form
            needs a QP (:data:`FALLBACK`) and no collision rows are in play, the reference stack runs here
            (:func:`~hybrid_impedance.qp.stack_kernel.solve_levels`, DAQP per QP, best effort included), with the
            velocity box as best effort's outer box; :data:`FALLBACK` only where the solver must raise.

    Returns:
        :data:`OK`, :data:`FALLBACK`, :data:`INCONSISTENT`, :data:`NOT_POSITIVE_DEFINITE` or :data:`ROWS_NEEDED`
        (the bounded collision rows could not be certified: call again with them exact).
    """
    H, nle, J6, dJ6, q, v, x, R, f0 = state
    pva, R_d, theta_d, Fd, grad = target
    (rows, kind, main, T_eye, B, K, w_main), gkind = task
    offs, metric_H, limits, solver, clearance = stack
    has_box, bounds, horizon, has_tau, tau_hi = limits
    damping, settings, cache, _ = solver
    tau_out, out, o, ar = ws
    arena_reset(ar)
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
    H = symmetrize_upper(H, ar)
    L, ok = cholesky_lower(H, ar)
    if not ok:
        return NOT_POSITIVE_DEFINITE
    J, Jd, zdot = main_terms(J6, dJ6, v, x, R, (rows, kind, T, T_eye), (pva[0], R_d, theta_d), err_out, ar)
    drift = mv(Jd, v, ar)
    z = take(ar, m)
    for i in range(m):
        z[i] = -err_out[i]
    cta = take(ar, m)
    hybrid_target((B, K, sel, free, Mdiag, E), v_d, a_d, zdot, z, Fd, f0, cta, ar)
    ff = force_terms(sel, E, Fd, f0, J6, ferr_out, ar)
    # the stacked rows
    M = offs[offs.shape[0] - 1]
    A = take2(ar, M, n)
    b = take(ar, M)
    w = take(ar, M)
    for i in range(m):
        A[i] = J[i]
        b[i] = cta[i] - drift[i]
        w[i] = w_main
    gradient_rows(L, q, v, gkind, grad, True, m, A, b, w, gval_out, ar)
    c = take(ar, n)
    for i in range(n):
        c[i] = nle[i] + ff[i]
    lb = take(ar, n)
    ub = take(ar, n)
    if has_box:
        joint_bounds(q, v, bounds[0], bounds[1], bounds[2], bounds[3], horizon, horizon, lb, ub)
    G, lo, up = torque_rows(H, c, tau_hi, has_tau, ar)
    G_c, l_c, (W_c, d_c, rate_c, drift_c, d_s, brake) = clearance
    if l_c.shape[0]:
        G, lo, up = stacked_rows(G, lo, up, G_c, l_c, ar)
    l_max = certified_clearance_rows(d_c, rate_c, drift_c, d_s, brake, horizon, take(ar, d_c.shape[0]))
    st = closed_form_stack((A, b, w, offs), (L, metric_H), damping, (has_box, lb, ub, G, lo, up, W_c, l_max), settings,
                           (qdd_out, eps_out, res_out), cache, ar)
    if qp is not None and st == FALLBACK and l_c.shape[0] == 0 and W_c.shape[0] == 0:
        lbv, ubv = take(ar, n), take(ar, n)
        if has_box:
            velocity_bounds(v, bounds[2], horizon, lbv, ubv)
        st = qp_levels(qp.items, (A, b, w, offs), (L, metric_H), damping, (has_box, lb, ub, G, lo, up),
                       (has_box, lbv, ubv), (qdd_out, eps_out, res_out, out, o), ar)
    if st != OK:
        return st
    computed_torque(H, qdd_out, nle, ff, tau_out)
    return OK


@njit(cache=True, nogil=True)
def qp_levels(qp, rows, metric, damping, cons, outer, out, ar):
    """The reference stack on a step's stacked rows (``PriorityQP._solve_checked``, compiled: the QP levels, then
    best effort where they fail), for AHIC's step and both stacks of the self-motion steps.

    qp: the solver's :meth:`~hybrid_impedance.qp.PriorityQP.qp_tables` (the tuple, not a bundle); rows (A, b, w,
    offs); metric (L, metric_H): W = L Lᵀ (symmetrised, as ``PriorityQP.solve_trusted`` makes it) or I; damping: the
    solver's; cons (has_box, lb, ub, G, l, u); outer (has_outer, lb, ub) the box best effort gives up last; out = (x
    (n,), eps, res (K,), vals, o). Writes x, each level's ε and residual ‖A_k x − b_k‖ and, when ``vals`` is not
    empty, at the offsets ``o`` (6 to 14) each level's QP use, iterations, solved flag and status code, the feasible
    and best-effort flags, the softened bounds (per joint: lower, upper, within the outer box; the point x* and (lb,
    ub)) and each level's feasible flag. Returns :data:`OK`, or :data:`FALLBACK` where a level is infeasible and the
    solver raises then.
    """
    A, b, w, offs = rows
    (warm, bufs, records, lev), (s_warm, s_bufs, p_warm, p_bufs), soft, more = qp
    qdd, eps, res, vals, o = out
    L, metric_H = metric
    n = A.shape[1]
    K = offs.shape[0] - 1
    if metric_H:
        W = factor_product(L, ar)
    else:
        W = zeros2(ar, n, n)
        for i in range(n):
            W[i, i] = 1.0
    settings = (lev[0], lev[1], lev[2], lev[3], lev[4], more[0], more[1], more[2])
    x, outcome, x_star = solve_levels((A, b, np.sqrt(w), offs), (L, metric_H, W), cons, outer, settings, damping,
                                      (warm, bufs, s_warm, s_bufs, p_warm, p_bufs), records, soft)
    if outcome == MUST_RAISE:
        return FALLBACK
    for i in range(n):
        qdd[i] = x[i]
    for k in range(K):
        r = 0.0
        for i in range(offs[k], offs[k + 1]):
            e = -b[i]
            for j in range(n):
                e += A[i, j] * x[j]
            r += e * e
        res[k] = math.sqrt(r)
        eps[k] = records[k, R_EPS]
    if vals.shape[0] == 0:
        return OK
    for k in range(K):
        vals[o[6] + k], vals[o[7] + k] = records[k, R_USED_QP], records[k, R_ITERS]
        vals[o[8] + k] = 1.0 if records[k, R_STATUS] == SOLVED else 0.0
        vals[o[9] + k] = records[k, R_STATUS]
        vals[o[14] + k] = records[k, R_FEASIBLE]
    vals[o[10]], vals[o[10] + 1] = (1.0, 0.0) if outcome == FEASIBLE else (0.0, 1.0)
    lb, ub = cons[1], cons[2]
    for i in range(n):
        for c in range(3):
            vals[o[11] + 3 * i + c] = soft[i, c]
        vals[o[12] + i] = x_star[i]
        vals[o[13] + i], vals[o[13] + n + i] = lb[i], ub[i]
    return OK
