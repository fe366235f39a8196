r"""Compiled (numba) kernels of the library's tasks: the CTA target, the pose error, the posture
and gradient tasks' rows, the main task's rows and force terms (docs/theory.md §5).

:class:`~hybrid_impedance.tasks.HybridTask`, :class:`~hybrid_impedance.tasks.PostureTask` and the
compiled controller steps call these; inputs are trusted (validated at the public boundary).
"""

from __future__ import annotations

import math

from numba import njit

from ..linalg import log3, mm, mv, mv_to, solve_lower_t_vec, solve_lower_vec, spd_solve, take, take2, zeros


@njit(cache=True, nogil=True)
def _cta_terms(task, v, a, zdot, z, Fd, f, sea, ar=None):
    r"""The CTA's terms (docs/theory.md §5.2): S E a into ``sea`` (m,), and the returned
    rhs = B(S E v − ż) + K S(−z) + (1 − S)(F_d − E f) (m,), which M⁻¹ multiplies (arguments as
    :func:`hybrid_target`; the ``Mdiag`` of ``task`` is not read)."""
    B, K, sel, free, _, E = task
    m = sel.shape[0]
    t1 = take(ar, m)
    t2 = take(ar, m)
    fe = take(ar, m)
    rhs = take(ar, m)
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
        sea[i] = sel[i] * ea
    for i in range(m):
        bt = 0.0
        kt = 0.0
        for j in range(m):
            bt += B[i, j] * t1[j]
            kt += K[i, j] * t2[j]
        rhs[i] = bt + kt + free[i] * (Fd[i] - fe[i])
    return rhs


@njit(cache=True, nogil=True)
def hybrid_target(task, v, a, zdot, z, Fd, f, out, ar=None):
    r"""The CTA of :meth:`~hybrid_impedance.tasks.HybridTask.target` for a diagonal M, into out (m,).

    :math:`\ddot X_t = S E a + M^{-1}[B(S E v - \dot z) + K S(-z) + (1 - S)(F_d - E f)]`
    with S = diag(sel), free = 1 − sel, E (m, 3) the embedding of a world 3-vector in the
    task rows, (v, a) the desired tip velocity and acceleration, f (3,) the measured tip
    force (zeros when there is none); the terms by :func:`_cta_terms`, the one definition of the
    CTA with :func:`hybrid_target_full` (any M).
    ``task`` = (B, K, sel, free, Mdiag, E): :meth:`~hybrid_impedance.tasks.HybridTask.cta_params`;
    ``ar`` an arena (:mod:`hybrid_impedance.linalg`).
    """
    rhs = _cta_terms(task, v, a, zdot, z, Fd, f, out, ar)
    Mdiag = task[4]
    for i in range(out.shape[0]):
        out[i] = out[i] + rhs[i] / Mdiag[i]


@njit(cache=True, nogil=True)
def hybrid_target_full(task, M, v, a, zdot, z, Fd, f, out, ar=None):
    r""":func:`hybrid_target` for any symmetric positive definite M (m, m) (the ``Mdiag`` of ``task`` is
    not read): M⁻¹ by Cholesky (:func:`~hybrid_impedance.linalg.spd_solve`)."""
    rhs = _cta_terms(task, v, a, zdot, z, Fd, f, out, ar)
    x = spd_solve(M, rhs, ar)
    for i in range(out.shape[0]):
        out[i] = out[i] + x[i]


@njit(cache=True, nogil=True)
def gradient_step(L, g, v, gain, damping, qdd0, qd0, ar=None):
    r"""The gradient level's joint motion (docs/theory.md §5.5): q̇₀ = κ H⁻¹ g into qd0 and
    q̈₀ = q̇₀ − D₀ q̇ into qdd0 for the gradient g = ∇w (n,), H = L Lᵀ (two triangular solves),
    gain κ and damping D₀ [1/s]. The one definition: :class:`~hybrid_impedance.tasks.GradientTask`,
    :func:`posture_step` and :func:`gradient_rows` call it."""
    x = solve_lower_t_vec(L, solve_lower_vec(L, g, ar), ar)
    for i in range(g.shape[0]):
        qd0[i] = gain * x[i]
        qdd0[i] = qd0[i] - damping * v[i]


@njit(cache=True, nogil=True)
def posture_step(L, q, posture, v, gain, damping, qdd0, qd0, ar=None):
    r""":func:`gradient_step` for the posture objective, ∇w = q_ref − q; returns the value
    w = −½‖q − q_ref‖² (:class:`~hybrid_impedance.tasks.PostureTask`)."""
    n = q.shape[0]
    g = take(ar, n)
    val = 0.0
    for j in range(n):
        g[j] = posture[j] - q[j]
        val += g[j] * g[j]
    gradient_step(L, g, v, gain, damping, qdd0, qd0, ar)
    return -0.5 * val


@njit(cache=True, nogil=True)
def target_euler(z_t, zdot_t, zdd_prev, rate_offset, dt):
    r"""One control period of an integrated task target (AHICSelfMotion's ACT, docs/theory.md §6.2), its one
    definition, in place: ż_t ← ż_t + dt z̈_t(t − dt), then z_t ← z_t + dt (ż_t − r) with r (m,) the
    coordinate's own rate offset (E v_d(t) for a hybrid task, whose z = X − X_d; zeros else).
    Semi-implicit Euler at the control rate; z_t, ż_t, z̈_t (m,)."""
    for i in range(z_t.shape[0]):
        zdot_t[i] = zdot_t[i] + dt * zdd_prev[i]
    for i in range(z_t.shape[0]):
        z_t[i] = z_t[i] + dt * (zdot_t[i] - rate_offset[i])


@njit(cache=True, nogil=True)
def hybrid_target_step(task, desired_prev, desired_now, f, dt, z_t, zdot_t, zdd_out, ar=None):
    r"""One control period of a :class:`~hybrid_impedance.tasks.HybridTask`'s integrated target
    (AHICSelfMotion's ACT, docs/theory.md §6.2), in place on (z_t, ż_t), and its CTA z̈_t at t:

    ż_t ← ż_t + dt · CTA(z_t, ż_t; t − dt), z_t ← z_t + dt (ż_t − E v(t)) (:func:`target_euler`),
    z̈_t = CTA(z_t, ż_t; t),

    with :func:`hybrid_target` for the CTA (diagonal M; ``task`` as there) and the desired tip
    velocity, acceleration and force ``desired_prev`` = (v, a, F_d) at t − dt, ``desired_now`` at t.
    """
    E, sel = task[5], task[2]
    v_prev, a_prev, Fd_prev = desired_prev
    v_now, a_now, Fd_now = desired_now
    m = sel.shape[0]
    zdd_prev = take(ar, m)
    hybrid_target(task, v_prev, a_prev, zdot_t, z_t, Fd_prev, f, zdd_prev, ar)
    ev = take(ar, m)  # E v(t)
    for i in range(m):
        acc = 0.0
        for k in range(3):
            acc += E[i, k] * v_now[k]
        ev[i] = acc
    target_euler(z_t, zdot_t, zdd_prev, ev, dt)
    hybrid_target(task, v_now, a_now, zdot_t, z_t, Fd_now, f, zdd_out, ar)


#: Task kinds (``HybridTask.kind``, ``ExHIC``'s ``task``) as the kernels' integer codes.
KIND_POSE, KIND_POSITION, KIND_XY, KIND_XYTHETA = 0, 1, 2, 3
KIND_CODES = {"pose": KIND_POSE, "position": KIND_POSITION, "xy": KIND_XY, "xytheta": KIND_XYTHETA}


@njit(cache=True, nogil=True)
def task_error(kind, p_d, x, R_d, R, theta_d, ar=None):
    r"""The task error X_d − X (docs/theory.md §2.5, §5.1) in world axes, (m,) for a kind of
    :data:`KIND_CODES`: the position rows p_d − x (x, y only for the planar kinds), then the
    orientation: log(R_d Rᵀ) (as ``pinocchio.log3``) for a pose, the wrapped angle θ_d − θ for
    ``xytheta``. p_d, x (3,) [m]; R_d, R (3, 3); theta_d [rad]."""
    if kind == KIND_XY or kind == KIND_XYTHETA:
        e = take(ar, 2 if kind == KIND_XY else 3)
        e[0] = p_d[0] - x[0]
        e[1] = p_d[1] - x[1]
        if kind == KIND_XYTHETA:
            d = theta_d - math.atan2(R[1, 0], R[0, 0])
            e[2] = math.atan2(math.sin(d), math.cos(d))
        return e
    e = take(ar, 3 if kind == KIND_POSITION else 6)
    for i in range(3):
        e[i] = p_d[i] - x[i]
    if kind == KIND_POSE:
        Re = take2(ar, 3, 3)  # R_d Rᵀ
        for i in range(3):
            for j in range(3):
                Re[i, j] = R_d[i, 0] * R[j, 0] + R_d[i, 1] * R[j, 1] + R_d[i, 2] * R[j, 2]
        e[3:] = log3(Re, ar)
    return e


@njit(cache=True, nogil=True)
def pose_error(p_d, x, R_d, R, T, T_eye, out, ar=None):
    r"""A pose task's error in its rows into ``out`` (6,): T :func:`task_error` (``T_eye``: T = I).
    p_d, x (3,) [m]; R_d, R (3, 3); T (6, 6)."""
    e = task_error(KIND_POSE, p_d, x, R_d, R, 0.0, ar)
    if T_eye:
        out[:] = e
    else:
        mv_to(T, e, out)


@njit(cache=True, nogil=True)
def main_terms(J6, dJ6, v, x, R, frame, target, err_out, ar=None):
    """A :class:`~hybrid_impedance.tasks.HybridTask`'s rows J = T J6[rows] (m, n), their derivative
    T J̇6[rows] (m, n) and velocity J q̇ (m,); its error X_d − X into err_out (m,) (docs/theory.md §5.1).
    ``frame`` = (rows (m,) int64 of the 6 tip rows, kind of :data:`KIND_CODES`, T (m, m), T_eye);
    ``target`` = (p_d (3,), R_d (3, 3), theta_d)."""
    rows, kind, T, T_eye = frame
    p_d, R_d, theta_d = target
    m = rows.shape[0]
    n = v.shape[0]
    Jr = take2(ar, m, n)
    Jdr = take2(ar, m, n)
    for i in range(m):
        Jr[i] = J6[rows[i]]
        Jdr[i] = dJ6[rows[i]]
    if T_eye:
        J, Jd = Jr, Jdr
    else:
        J, Jd = mm(T, Jr, ar), mm(T, Jdr, ar)
    e = task_error(kind, p_d, x, R_d, R, theta_d, ar)
    if T_eye:
        err_out[:] = e
    else:
        mv_to(T, e, err_out)
    return J, Jd, mv(J, v, ar)


@njit(cache=True, nogil=True)
def force_terms(sel, E, Fd, f0, J6, ferr_out, ar=None):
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
    ff = zeros(ar, n)
    if finite:
        for j in range(n):
            ff[j] = J6[0, j] * f0[0] + J6[1, j] * f0[1] + J6[2, j] * f0[2]
    return ff


@njit(cache=True, nogil=True)
def gradient_rows(L, q, v, gkind, grad, damped, r, A, b, w, gval_out, ar=None):
    r"""The gradient tasks' rows Lᵀ into A[r:], their targets Lᵀ q̈₀ (``damped``: q̈₀ = κ H⁻¹∇w − D₀ q̇)
    or Lᵀ q̇₀ (q̇₀ = κ H⁻¹∇w) into b[r:] and weights into w[r:] (docs/theory.md §5.5); ``gkind``,
    ``grad`` and gval_out as :func:`ahic_step`."""
    n = v.shape[0]
    for t in range(gkind.shape[0]):
        g = take(ar, n)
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
        qdd0, qd0 = take(ar, n), take(ar, n)
        gradient_step(L, g, v, gain, damp, qdd0, qd0, ar)
        xg = qdd0 if damped else qd0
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
