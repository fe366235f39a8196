r"""The compiled steps of :class:`~hybrid_impedance.AHICSelfMotion` (docs/theory.md §6, §11): the
velocity (self-motion) level, the acceleration stage and the Slotine–Li law, staged or in one call.
Private to :mod:`hybrid_impedance.controllers`.

The kernels share named bundles (tuples) of their inputs:

* ``rows`` = (A (M, n), bv (M,), ba (M,), Dh (M, n), w (M,), offs (K+1,) int64): the task levels'
  rows stacked, their velocity and acceleration targets, the derivative rows (the hybrid tasks' J̇,
  whose drift is taken at q̇_r) and the row weights;
* ``level`` = (J, Jdot (m_e, n), L (n, n), has_L, C (n, n), has_Wdot): the main task's rows, the
  metric's lower factor and the Christoffel C (Ẇ = Ḣ = C + Cᵀ when ``has_Wdot``, W = H);
* ``sm`` = (V_prev (n, r), params (3,) = σ₀, λ_max, SVD tolerance): the self-motion level;
* ``solver`` = :meth:`~hybrid_impedance.qp.PriorityQP.kernel_params` of a stack (damping, settings, SVD
  cache, (eps (K,), res (K,), offs (K+1,) int64): the buffers each level's ε and residual go to and
  a scratch for the row offsets);
* ``caches`` = (the stacks' SVD cache, the SVD cache of J), as :func:`~hybrid_impedance.linalg.svd_cached`;
* ``ar``: the arena (:mod:`hybrid_impedance.linalg`). The kernels that start a step rewind it; the
  stage kernels (:func:`self_motion_level`, :func:`acceleration_stage`) continue on it;
* ``qp``: ``None`` (the closed form alone) or the steps' QP bundle (a :class:`~hybrid_impedance.bundle.Bundle` of
  (the velocity solver's, the acceleration solver's) :meth:`~hybrid_impedance.qp.PriorityQP.qp_tables`, the
  step's diagnostics vector, its offsets (15,) as ``ahic_step``'s and the index of its ``velocity_qp`` entry).
  The entry points from Python take ``ws`` = (caches, ar), the diagnostics part ``diag`` = (vector, offsets,
  index) in their ``outs`` and the bundle as their own last argument ``tables`` (a bundle inside a tuple would
  make numba type the whole tuple in Python: :mod:`hybrid_impedance.bundle`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..bundle import joined
from ..linalg import (
    arena_reset,
    carve,
    carve1,
    cholesky_lower,
    factor_product,
    mv,
    mv_to,
    symmetrize_upper,
    take,
    take2,
    whiten,
    zeros,
    zeros2,
)
from ..model.kernels import inertia_rate
from ..qp.kernels import closed_form_stack, joint_bounds, torque_rows, velocity_bounds
from ..qp.stack_kernel import R_USED_QP
from ..status import ACCELERATION_DECLINED, FALLBACK, NOT_POSITIVE_DEFINITE, OK, SELF_MOTION_FAILED, VELOCITY_DECLINED
from ..subspaces.kernels import (
    damped_factor,
    damping_from_sigma,
    null_basis_from_factor,
    null_coordinates,
    null_drift,
    transport_from_factor,
    weighted_singular_values,
)
from ..subspaces.nullspace import RANK_TOL
from ..tasks.kernels import force_terms, gradient_rows, hybrid_target, hybrid_target_step, main_terms
from ._ahic_kernel import qp_levels


@njit(cache=True, nogil=True)
def self_motion_level(J, Jdot, metric, qd_r, V_prev, sm, outs, caches, ar):
    r"""The self-motion level :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task (docs/theory.md §6.6).

    The same quantities as ``NullSpaceBasis.compute`` (Procrustes-aligned to ``V_prev``),
    ``weighted_sigma_min`` / ``damping_from_sigma`` (λ), ``compute_extended_task_space``
    (J_N) and ``compute_drifts`` (h_N) for free motion (no force directions), without
    the rest of the extended task space:

    * V (n, r): the null basis of J (with, at a rank drop, its right singular directions of
      σ_i ≤ ``RANK_TOL`` σ_1) rotated onto V_prev by orthogonal Procrustes
      (:func:`~hybrid_impedance.subspaces.kernels.null_basis_from_factor`, as ``NullSpaceBasis``);
    * λ from the smallest singular value σ of J L⁻ᵀ: λ_max √(1 − (σ/σ₀)²) below σ₀;
    * J_N = (Vᵀ W V)⁻¹ (W V)ᵀ (:func:`~hybrid_impedance.subspaces.kernels.null_coordinates`);
    * V̇ = −J⁺_λ J̇ V (damped Moore–Penrose, :func:`~hybrid_impedance.subspaces.kernels.transport_from_factor`),
      and h_N = J̇_N q̇_r (:func:`~hybrid_impedance.subspaces.kernels.null_drift` at q̇_r).

    Args:
        J, Jdot: (m, n), m < n; metric = (L (n, n) the metric's lower factor, has_L, Wdot (n, n) Ẇ,
        has_Wdot); qd_r (n,); V_prev (n, r) the previous basis; sm (2,) σ₀ and λ_max of the damping law.
        outs = (V_out (n, r), JN_out (r, n), hN_out (r,)).
        caches: caches[0] is the stacks' SVD cache (J L⁻ᵀ is the whitened main-task level the stacks of
        the same step have just decomposed: σ is read from it).

    Returns:
        True, or False if an SVD did not converge, the polar factor is degenerate, V is rank
        deficient or J is singular undamped (the caller then uses the reference subspace functions).
    """
    L, has_L, Wdot, has_Wdot = metric
    threshold, lambda_max = sm[0], sm[1]
    V_out, JN_out, hN_out = outs
    m, n = J.shape
    r = n - m
    Jt = take2(ar, n, m)
    for i in range(m):
        for j in range(n):
            Jt[j, i] = J[i, j]
    # V: the null basis of J aligned to V_prev by orthogonal Procrustes, continuous through a rank drop
    # (subspaces.kernels.null_basis_from_factor, as NullSpaceBasis, docs/theory.md §1.4–§1.5)
    FJ = damped_factor(Jt, 0.0, ar)
    V = null_basis_from_factor(J, FJ, V_prev, RANK_TOL, ar)
    # λ from the weighted σ_min
    A = whiten(J, L, ar) if has_L else J
    sigma = weighted_singular_values(A, ar, caches[0])[m - 1]
    lam = damping_from_sigma(sigma, threshold, lambda_max)
    # J_N (subspaces.kernels.null_coordinates), V̇ = −J⁺_λ J̇ V (transport_from_factor), h_N (null_drift)
    JN, _, R_V_inv, okN = null_coordinates(V, L, not has_L, ar)
    if not okN:
        return False
    Vdot, okT = transport_from_factor(FJ if lam == 0.0 else damped_factor(Jt, lam, ar), Jdot, V, ar)
    if not okT:
        return False
    W = factor_product(L, ar) if has_L else L
    h = null_drift(V, Vdot, mv(JN, qd_r, ar), qd_r, W, not has_L, Wdot, has_Wdot, R_V_inv, ar)
    V_out[:, :] = V
    JN_out[:, :] = JN
    for i in range(r):
        hN_out[i] = h[i]
    return True


@njit(cache=True, nogil=True)
def acceleration_stage(qd_r, rows, level, sm, solver, box, torque, outs, caches, ar, qp=None):
    r"""The acceleration stack of :class:`~hybrid_impedance.controllers.AHICSelfMotion` (docs/theory.md §6.6)
    given q̇_r: the levels' rows with b = ba − D_h q̇_r (D_h: the hybrid tasks' J̇ rows, zero
    elsewhere, so their drift is taken at q̇_r), the self-motion level
    :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task appended as the last level
    (:func:`self_motion_level`), the box lb ≤ q̈ ≤ ub and the torque rows
    −τ_hi − c ≤ G q̈ ≤ τ_hi − c, solved by :func:`closed_form_stack`.

    Args:
        qd_r (n,); rows, level, sm, solver (the acceleration stack's, K+1 levels), caches, ar: the
        bundles of the module docstring (r = n − m_e may be 0); box = (has_box, lb (n,), ub (n,)) and, with
        ``qp``, the velocity part (lb_v, ub_v) of the box; torque = (G (n, n), c (n,), tau_hi (n,), has_tau).
        outs = (x_out (n,) q̈_r, V_out (n, r) the new basis); each level's ε and residual go to the solver's
        buffers. qp: ``None`` (the closed form alone) or the steps' QP bundle (:func:`self_motion_task_step`):
        where the closed form needs a QP, the reference stack runs here (``_ahic_kernel.qp_levels``, best effort
        included, the velocity bounds as its outer box), its diagnostics into the step's vector.

    Returns:
        :data:`OK`, :data:`FALLBACK`, :data:`INCONSISTENT` or :data:`SELF_MOTION_FAILED`.
    """
    A, _, ba, Dh, w, offs = rows
    J, Jdot, L, has_L, C, has_Wdot = level
    V_prev = sm[0]
    damping, settings, _, bufs = solver
    G, c, tau_hi, has_tau = torque
    x_out, V_out = outs
    m, n = A.shape
    r = V_prev.shape[1]
    JN = take2(ar, r, n)
    hN = take(ar, r)
    if r > 0:
        if has_Wdot:
            Wdot = inertia_rate(C, take2(ar, n, n))
        else:
            Wdot = C
        if not self_motion_level(J, Jdot, (L, has_L, Wdot, has_Wdot), qd_r, V_prev, sm[1], (V_out, JN, hN),
                                 caches, ar):
            return SELF_MOTION_FAILED
    Af = take2(ar, m + r, n)
    bf = take(ar, m + r)
    wf = take(ar, m + r)
    Af[:m] = A
    Af[m:] = JN
    drift = mv(Dh, qd_r, ar)
    for i in range(m):
        bf[i] = ba[i] - drift[i]
        wf[i] = w[i]
    for i in range(r):
        bf[m + i] = -hN[i]
        wf[m + i] = 1.0
    K = offs.shape[0]
    of = bufs[2]  # the offsets with the self-motion level's: the solver's (K+2,) buffer
    for k in range(K):
        of[k] = offs[k]
    of[K] = m + r
    Gm, lo, up = torque_rows(G, c, tau_hi, has_tau, ar)
    st = closed_form_stack((Af, bf, wf, of), (L, has_L), damping,
                           (box[0], box[1], box[2], Gm, lo, up, zeros2(ar, 0, n), zeros(ar, 0)), settings,
                           (x_out, bufs[0], bufs[1]), caches[0], ar)
    if qp is not None and st == FALLBACK:
        st = qp_levels(qp[0].items[1], (Af, bf, wf, of), (L, has_L), damping,
                       (box[0], box[1], box[2], Gm, lo, up), (box[0], box[3], box[4]),
                       (x_out, bufs[0], bufs[1], qp[1], qp[2]), ar)
    return st


@njit(cache=True, nogil=True)
def self_motion_step(rows, dyn, level, sm, vel, acc, box, law, torque, outs, caches, ar):
    r"""One :class:`~hybrid_impedance.controllers.AHICSelfMotion` step after its task rows (docs/theory.md §6):
    the velocity stack (rows A with b = bv under |q̇_r| ≤ v_max), then with
    c = C q̇_r + g − K_D (q̇ − q̇_r) + J_eᵀF_e [+ f(q̇)] the acceleration stack of
    :func:`acceleration_stage` with G = H, and the law τ = H q̈_r + C q̇_r + g [+ f(q̇)] − K_D s + J_eᵀF_e.

    Args:
        rows, level, sm, caches, ar: the bundles of the module docstring; dyn = (H, C (n, n), g, v (n,));
        vel = (v_max (n,), the velocity stack's ``solver`` bundle, the settings (3,) it is solved with:
        the acceleration stack's); acc: the acceleration stack's (K+1 levels); box = (has_box, lb, ub) the joint box;
        law = (KD (n, n), kd, ff (n,) J_eᵀF_e, friction (2, n) viscous and Coulomb, has_friction): K_D s
        is kd · H s when kd > 0, else KD s, f(q̇) = fv q̇ + fc sign(q̇); torque = (tau_hi (n,), has_tau);
        outs = (qd_out, qdd_out, tau_out (n,), V_out (n, r)).

    Returns:
        :data:`OK` when both stacks took the closed form, :data:`VELOCITY_DECLINED` (nothing
        valid) or :data:`ACCELERATION_DECLINED` (q̇_r valid).
    """
    arena_reset(ar)
    A, bv, _, _, w, offs = rows
    vmax, vsolver, settings = vel
    qd_out = outs[0]
    L, has_L = level[2], level[3]
    n = vmax.shape[0]
    lo = take(ar, n)
    for i in range(n):
        lo[i] = -vmax[i]
    vbufs = vsolver[3]
    st = closed_form_stack((A, bv, w, offs), (L, has_L), vsolver[0],
                           (True, lo, vmax, zeros2(ar, 0, n), zeros(ar, 0), zeros(ar, 0), zeros2(ar, 0, n),
                            zeros(ar, 0)), settings,
                           (qd_out, vbufs[0], vbufs[1]), caches[0], ar)
    if st != OK:
        return VELOCITY_DECLINED
    return _self_motion_law(rows, dyn, level, sm, acc, box, law, torque, outs, caches, ar)


@njit(cache=True, nogil=True)
def damping_times(H, KD, kd, s, ar=None):
    """K_D s (n,) [N·m] (docs/theory.md §6.5), its one definition: kd · H s when kd > 0, else KD s (KD (n, n))."""
    if kd > 0.0:
        damp = mv(H, s, ar)
        for i in range(s.shape[0]):
            damp[i] = kd * damp[i]
        return damp
    return mv(KD, s, ar)


@njit(cache=True, nogil=True)
def damping_term(H, KD, kd, v, qd_r, ar=None):
    """K_D s with s = q̇ − q̇_r (docs/theory.md §6.5; :func:`damping_times`); (n,)."""
    n = v.shape[0]
    s = take(ar, n)
    for i in range(n):
        s[i] = v[i] - qd_r[i]
    return damping_times(H, KD, kd, s, ar)


@njit(cache=True, nogil=True)
def friction_torque(friction, has_friction, v, out):
    """f(q̇) = F_v q̇ + F_c sign(q̇) (n,) [N·m] into out (zeros without friction); friction (2, n) = (F_v, F_c)."""
    for i in range(v.shape[0]):
        out[i] = friction[0, i] * v[i] + friction[1, i] * np.sign(v[i]) if has_friction else 0.0
    return out


@njit(cache=True, nogil=True)
def torque_offset(Cq, g, fric, damp, ff, out):
    """c (n,) of τ = G q̈_r + c (docs/theory.md §6.5, §9.2), its one definition:
    c = C q̇_r + g − K_D s + J_eᵀF_e + f(q̇), from Cq = C q̇_r, ``damp`` = K_D s and ``fric`` = f(q̇)
    (zeros without friction)."""
    for i in range(out.shape[0]):
        out[i] = Cq[i] + g[i] - damp[i] + ff[i] + fric[i]
    return out


@njit(cache=True, nogil=True)
def slotine_li_torque(H, Cq, g, qdd_r, fric, damp, ff, out):
    r"""The Slotine–Li law (docs/theory.md §6.5), its one definition:
    τ = H q̈_r + C q̇_r + g + f(q̇) − K_D s + J_eᵀF_e (n,) [N·m] into out, from Cq = C q̇_r,
    ``damp`` = K_D s, ``fric`` = f(q̇) (zeros without friction) and ff = J_eᵀF_e."""
    mv_to(H, qdd_r, out)
    for i in range(out.shape[0]):
        out[i] = out[i] + Cq[i] + g[i] + fric[i] - damp[i] + ff[i]
    return out


@njit(cache=True, nogil=True)
def _self_motion_law(rows, dyn, level, sm, acc, box, law, torque, outs, caches, ar, qp=None):
    """:func:`self_motion_step` after the velocity stack (q̇_r in outs[0]): the acceleration stage with
    G = H and its c, then the law. Returns :data:`OK` or :data:`ACCELERATION_DECLINED`."""
    H, C, g, v = dyn
    KD, kd, ff, friction, has_friction = law
    tau_hi, has_tau = torque
    qd_r, qdd_out, tau_out, V_out = outs
    n = v.shape[0]
    damp = damping_term(H, KD, kd, v, qd_r, ar)
    fric = friction_torque(friction, has_friction, v, take(ar, n))
    Cq = mv(C, qd_r, ar)  # C q̇_r, once: c and τ both read it
    c = torque_offset(Cq, g, fric, damp, ff, take(ar, n))
    st = acceleration_stage(qd_r, rows, level, sm, acc, box, (H, c, tau_hi, has_tau), (qdd_out, V_out), caches, ar,
                            qp)
    if st != OK:
        return ACCELERATION_DECLINED
    slotine_li_torque(H, Cq, g, qdd_out, fric, damp, ff, tau_out)
    return OK


@njit(cache=True, nogil=True)
def reference_targets(measured, target, lam, bv_out, ba_out):
    r"""A task's rows of the two stacks of AHICSelfMotion (docs/theory.md §6.3–§6.4), their one definition:
    the velocity target Ż_r − (ż − A q̇) with Ż_r = ż_t − Λ(z − z_t) into bv_out, and the acceleration
    target Z̈_r = z̈_t − Λ(ż − ż_t) into ba_out (m,), from measured = (z, ż, A q̇), target = (z_t, ż_t,
    z̈_t) (m,) and the reference gain Λ = lam [1/s]. (A q̇ is ż without the explicit time rate of z.)"""
    z, zdot, Av = measured
    zt, zdt, zdd = target
    for i in range(z.shape[0]):
        bv_out[i] = zdt[i] - lam * (z[i] - zt[i]) - (zdot[i] - Av[i])
        ba_out[i] = zdd[i] - lam * (zdot[i] - zdt[i])


@njit(cache=True, nogil=True)
def _self_motion_rows(state, main, target, grads, errs, ar):
    r"""The task rows of :class:`~hybrid_impedance.controllers.AHICSelfMotion` for the library's own tasks
    (docs/theory.md §6.2–§6.3, §11): the main task's rows A = J, velocity targets
    Ż_r − (ż − J q̇) with Ż_r = ż_t − Λ(z − z_t), acceleration targets Z̈_r = z̈_t − Λ(ż − ż_t) and
    derivative rows D_h = J̇ (its drift is taken at q̇_r), after the integrated target (z_t, ż_t)
    (in place) is started (``mode`` 0: from the measured z, ż), held (1) or advanced one period
    dt (2: :func:`hybrid_target_step`; pva_prev, Fd_prev: the desired motion and force at t − dt);
    then the gradient tasks' rows Lᵀ with targets Lᵀ q̇₀ (acceleration target 0).

    Args: as :func:`self_motion_task_step` (errs = (err_out, ferr_out, gval_out)).
    Returns (ok, H symmetrised, L, rows, J, J̇, J_eᵀ f₀); ok is False when H is not positive definite.
    """
    H, _, _, J6, dJ6, q, v, x, R, f0 = state
    rows, kind, pack, T_eye, B, K, w_main = main
    pva, pva_prev, R_d, theta_d, Fd, Fd_prev, mode, dt, lam, zt, zdt = target
    gkind, grad, offs = grads
    err_out, ferr_out, gval_out = errs
    n = v.shape[0]
    m = rows.shape[0]
    E = pack[:, m : m + 3]
    sel = pack[:, m + 3]
    free = pack[:, m + 4]
    Mdiag = pack[:, m + 5]
    H = symmetrize_upper(H, ar)
    L, ok = cholesky_lower(H, ar)
    M = offs[offs.shape[0] - 1]
    A = zeros2(ar, M, n)
    bv = zeros(ar, M)
    ba = zeros(ar, M)
    Dh = zeros2(ar, M, n)
    w = take(ar, M)
    J, Jd, zdot = main_terms(J6, dJ6, v, x, R, (rows, kind, pack[:, :m], T_eye), (pva[0], R_d, theta_d), err_out,
                             ar)
    ff = force_terms(sel, E, Fd, f0, J6, ferr_out, ar)
    if not ok:
        return False, H, L, (A, bv, ba, Dh, w, offs), J, Jd, ff
    zdd = take(ar, m)
    if mode == 0:
        for i in range(m):
            zt[i] = -err_out[i]
            zdt[i] = zdot[i]
    if mode == 2:
        hybrid_target_step((B, K, sel, free, Mdiag, E), (pva_prev[1], pva_prev[2], Fd_prev), (pva[1], pva[2], Fd),
                           f0, dt, zt, zdt, zdd, ar)
    else:
        hybrid_target((B, K, sel, free, Mdiag, E), pva[1], pva[2], zdt, zt, Fd, f0, zdd, ar)
    Jv = mv(J, v, ar)
    z = take(ar, m)
    for i in range(m):
        A[i] = J[i]
        Dh[i] = Jd[i]
        z[i] = -err_out[i]
        w[i] = w_main
    reference_targets((z, zdot, Jv), (zt, zdt, zdd), lam, bv[:m], ba[:m])
    gradient_rows(L, q, v, gkind, grad, False, m, A, bv, w, gval_out, ar)
    return True, H, L, (A, bv, ba, Dh, w, offs), J, Jd, ff


@njit(cache=True, nogil=True)
def _task_front(state, main, target, grads, vel, limits, has_L, outs, caches, ar, qp=None):
    r""":func:`self_motion_task_step` up to q̇_r: the task rows and the velocity stack; the arguments as
    there (outs = (qd_out, err_out, ferr_out, gval_out)). Rewinds the arena. With ``qp`` (the steps' QP
    bundle, :func:`self_motion_task_step`), the velocity stack runs its QP levels where the closed form needs
    them (``_ahic_kernel.qp_levels``), and their QP use goes to the step's ``velocity_qp`` entry.

    Returns (status, H symmetrised, L, rows, J, J̇, J_eᵀ f₀, lb, ub, lb_v, ub_v): the acceleration stage's
    inputs (with the joint box lb ≤ q̈ ≤ ub and its velocity part; all views of the arena); status
    :data:`OK`, :data:`VELOCITY_DECLINED` or :data:`NOT_POSITIVE_DEFINITE`.
    """
    arena_reset(ar)
    q, v = state[5], state[6]
    qd_out = outs[0]
    vmax, vsolver, settings = vel
    has_box, bounds, horizon, _, _ = limits
    ok, H, L, rows, J, Jd, ff = _self_motion_rows(state, main, target, grads, (outs[1], outs[2], outs[3]), ar)
    n = v.shape[0]
    lb = take(ar, n)
    ub = take(ar, n)
    lbv = take(ar, n)
    ubv = take(ar, n)
    if not ok:
        return NOT_POSITIVE_DEFINITE, H, L, rows, J, Jd, ff, lb, ub, lbv, ubv
    if has_box:
        joint_bounds(q, v, bounds[0], bounds[1], bounds[2], bounds[3], horizon, horizon, lb, ub)
        velocity_bounds(v, bounds[2], horizon, lbv, ubv)
    lo = take(ar, n)
    for i in range(n):
        lo[i] = -vmax[i]
    A, bv, _, _, w, offs = rows
    vbufs = vsolver[3]
    st = closed_form_stack((A, bv, w, offs), (L, has_L), vsolver[0],
                           (True, lo, vmax, zeros2(ar, 0, n), zeros(ar, 0), zeros(ar, 0), zeros2(ar, 0, n),
                            zeros(ar, 0)), settings,
                           (qd_out, vbufs[0], vbufs[1]), caches[0], ar)
    if qp is not None and st == FALLBACK:
        tables = qp[0].items[0]
        st = qp_levels(tables, (A, bv, w, offs), (L, has_L), vsolver[0],
                       (True, lo, vmax, zeros2(ar, 0, n), zeros(ar, 0), zeros(ar, 0)), (False, lo, vmax),
                       (qd_out, vbufs[0], vbufs[1], zeros(ar, 0), qp[2]), ar)
        records = tables[0][2]
        for k in range(offs.shape[0] - 1):
            if records[k, R_USED_QP] != 0.0:
                qp[1][qp[3]] = 1.0
    return (OK if st == OK else VELOCITY_DECLINED), H, L, rows, J, Jd, ff, lb, ub, lbv, ubv


@njit(cache=True, nogil=True)
def front_starts(n, M, m):
    """Where the arrays of a front record (:func:`self_motion_task_front`) start, for n joints, M stacked
    rows and m main-task rows: H, L (n, n), A (M, n), bv, ba (M,), Dh (M, n), w (M,), J, J̇ (m, n),
    J_eᵀ f₀, lb, ub, lb_v, ub_v (n,), each flat and row-major after the head (n, M, m), then the record's length."""
    s0 = 3
    s1 = s0 + n * n
    s2 = s1 + n * n
    s3 = s2 + M * n
    s4 = s3 + M
    s5 = s4 + M
    s6 = s5 + M * n
    s7 = s6 + M
    s8 = s7 + m * n
    s9 = s8 + m * n
    s10 = s9 + n
    s11 = s10 + n
    s12 = s11 + n
    s13 = s12 + n
    return (s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12, s13, s13 + n)


@njit(cache=True, nogil=True)
def _put(blk, start, X):
    """blk[start : start + X.size] ← X (2-D) row-major."""
    k = start
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            blk[k] = X[i, j]
            k += 1


@njit(cache=True, nogil=True)
def front_parts(front):
    """(H, L, rows, J, J̇, J_eᵀ f₀, lb, ub, lb_v, ub_v) of a front record: front = (record, offs (K+1,) int64 of the
    rows); views of the record (:func:`~hybrid_impedance.linalg.carve`)."""
    blk, offs = front
    n, M, m = int(blk[0]), int(blk[1]), int(blk[2])
    s = front_starts(n, M, m)
    rows = (carve(blk, s[2], M, n), carve1(blk, s[3], M), carve1(blk, s[4], M), carve(blk, s[5], M, n),
            carve1(blk, s[6], M), offs)
    return (carve(blk, s[0], n, n), carve(blk, s[1], n, n), rows, carve(blk, s[7], m, n), carve(blk, s[8], m, n),
            carve1(blk, s[9], n), carve1(blk, s[10], n), carve1(blk, s[11], n), carve1(blk, s[12], n),
            carve1(blk, s[13], n))


@njit(cache=True, nogil=True)
def self_motion_task_front(state, main, target, grads, vel, limits, has_L, outs, ws, tables=None):
    r""":func:`self_motion_task_step` up to q̇_r, for a torque model computed between the stages (as
    :class:`~hybrid_impedance.controllers.AdaptiveAHIC`'s): the task rows and the velocity stack; the
    arguments as there (outs = (qd_out, err_out, ferr_out, gval_out, diag)). Rewinds the arena: the stage
    that follows (:func:`acceleration_stage_after`, ``_adaptive_kernel.adaptive_stage``) continues on it.
    diag and tables: as in :func:`self_motion_task_step` (the velocity stack's QP levels where needed).

    Returns (status, record): status :data:`OK`, :data:`VELOCITY_DECLINED` or
    :data:`NOT_POSITIVE_DEFINITE`; the record, one vector of the arena holding the stage's inputs
    (:func:`front_starts`, read back by :func:`front_parts`): one array crosses into Python instead of
    thirteen (each array returned to Python costs about half a microsecond).
    """
    caches, ar = ws
    qd_out, err_out, ferr_out, gval_out, diag = outs
    st, H, L, rows, J, Jd, ff, lb, ub, lbv, ubv = _task_front(
        state, main, target, grads, vel, limits, has_L, (qd_out, err_out, ferr_out, gval_out), caches, ar,
        joined(tables, diag))
    A, bv, ba, Dh, w, _ = rows
    n, M, m = H.shape[0], A.shape[0], J.shape[0]
    s = front_starts(n, M, m)
    blk = take(ar, s[14])
    blk[0], blk[1], blk[2] = n, M, m
    _put(blk, s[0], H)
    _put(blk, s[1], L)
    _put(blk, s[2], A)
    blk[s[3]: s[4]] = bv
    blk[s[4]: s[5]] = ba
    _put(blk, s[5], Dh)
    blk[s[6]: s[7]] = w
    _put(blk, s[7], J)
    _put(blk, s[8], Jd)
    blk[s[9]: s[10]] = ff
    blk[s[10]: s[11]] = lb
    blk[s[11]: s[12]] = ub
    blk[s[12]: s[13]] = lbv
    blk[s[13]: s[14]] = ubv
    return st, blk


@njit(cache=True, nogil=True)
def acceleration_stage_after(front, qd_r, level, sm, solver, has_box, torque, outs, ws, tables=None):
    """:func:`acceleration_stage` on a front record (:func:`front_parts`: front = (record, offs)); level =
    (has_L, C) (Ẇ = C + Cᵀ when has_L), has_box: whether the record's box lb ≤ q̈ ≤ ub applies; outs =
    (x_out, V_out, diag), ws = (caches, ar) and tables as :func:`self_motion_task_step`'s; the rest as
    :func:`acceleration_stage`."""
    _, L, rows, J, Jd, _, lb, ub, lbv, ubv = front_parts(front)
    has_L, C = level
    caches, ar = ws
    x_out, V_out, diag = outs
    return acceleration_stage(qd_r, rows, (J, Jd, L, has_L, C, has_L), sm, solver, (has_box, lb, ub, lbv, ubv),
                              torque, (x_out, V_out), caches, ar, joined(tables, diag))


@njit(cache=True, nogil=True)
def self_motion_task_step(state, main, target, grads, vel, acc, limits, law, sm, outs, ws, tables=None):
    r"""One :class:`~hybrid_impedance.controllers.AHICSelfMotion` step for the library's own tasks
    (docs/theory.md §6, §11): the rows of :func:`_self_motion_rows`, then :func:`self_motion_step`'s stacks and law.

    Args:
        state: (H, C, g, J6, dJ6, q, v, x, R, f0): H (n, n) (its upper triangle is read), C (n, n) the
            Christoffel Coriolis matrix, g (n,); the rest as ``_ahic_kernel.ahic_step``.
        main: the main task's :meth:`~hybrid_impedance.tasks.HybridTask.kernel_params`.
        target: (pva, pva_prev, R_d, theta_d, Fd, Fd_prev, mode, dt, lam, zt, zdt): the desired motion
            (3, 3) and force at t and t − dt, the orientation target, ``mode`` (0 start, 1 hold, 2
            advance), dt [s], the reference gain Λ [1/s] and the integrated target (zt, zdt) (m,), in place.
        grads: (gkind, grad, offs) as ``ahic_step``.
        vel, acc: the velocity stack (v_max, solver, settings) and the acceleration stack's solver bundle.
        limits: :meth:`~hybrid_impedance.tasks.TaskStack.kernel_limits` (has_box, bounds, horizon, has_tau, τ_hi).
        law: (KD, kd, friction, has_friction) as :func:`self_motion_step` (without ff).
        sm: (has_L, V_prev, params) the metric and the self-motion level.
        outs: (qd_out, qdd_out, tau_out (n,), err_out, ferr_out (m,), gval_out (P,), V_out (n, r), diag): diag
            ``None`` or the diagnostics part of the QP bundle (the module docstring's ``qp``: the step's vector,
            its offsets, the index of ``velocity_qp``).
        ws: (caches, ar) as the module docstring.
        tables: ``None`` (both stacks by the closed form alone) or the QP bundle's
            :class:`~hybrid_impedance.bundle.Bundle` of both solvers' QP tables: where a stack's closed form needs
            a QP, its QP levels run here (the acceleration stack's best effort too), and their diagnostics go to
            the vector.

    Returns:
        :data:`OK`, :data:`VELOCITY_DECLINED` or :data:`ACCELERATION_DECLINED` (as :func:`self_motion_step`) or
        :data:`NOT_POSITIVE_DEFINITE`.
    """
    has_L, V_prev, params = sm
    qd_out, qdd_out, tau_out, err_out, ferr_out, gval_out, V_out, diag = outs
    caches, ar = ws
    qp = joined(tables, diag)
    st, H, L, rows, J, Jd, ff, lb, ub, lbv, ubv = _task_front(
        state, main, target, grads, vel, limits, has_L, (qd_out, err_out, ferr_out, gval_out), caches, ar, qp)
    if st != OK:
        return st
    KD, kd, friction, has_friction = law
    C, g, v = state[1], state[2], state[6]
    return _self_motion_law(rows, (H, C, g, v), (J, Jd, L, has_L, C, has_L), (V_prev, params), acc,
                            (limits[0], lb, ub, lbv, ubv), (KD, kd, ff, friction, has_friction),
                            (limits[4], limits[3]), (qd_out, qdd_out, tau_out, V_out), caches, ar, qp)
