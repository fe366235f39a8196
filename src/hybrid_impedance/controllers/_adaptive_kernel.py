r"""The compiled adaptation of :class:`~hybrid_impedance.AdaptiveAHIC` (docs/theory.md §7, §11): the
estimate update with σ-modification and dead zone, the projection onto physically consistent
bodies, and the fused acceleration stage. Private to :mod:`hybrid_impedance.controllers`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..bundle import joined
from ..linalg import cholesky_lower, eigh_jacobi, mv, mv_to, symmetrize_upper, take, take2, zeros2
from ..model.kernels import slotine_li_velocity_part
from ..status import OK
from ._self_motion_kernel import acceleration_stage, damping_term, front_parts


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
def _from_pseudo_inertia(J, pi, o):
    """The inverse of :func:`_pseudo_inertia`: body parameters pi[o:o+10] from a 4×4 pseudo-inertia J:
    m = J₄₄, h = J₁:₃,₄, I = tr(Σ) 𝟙 − Σ (as ``pinocchio.PseudoInertia.FromMatrix(...).toDynamicParameters()``)."""
    tr = J[0, 0] + J[1, 1] + J[2, 2]
    pi[o], pi[o + 1], pi[o + 2], pi[o + 3] = J[3, 3], J[0, 3], J[1, 3], J[2, 3]
    pi[o + 4], pi[o + 5], pi[o + 6] = tr - J[0, 0], -J[0, 1], tr - J[1, 1]
    pi[o + 7], pi[o + 8], pi[o + 9] = -J[0, 2], -J[1, 2], tr - J[2, 2]


@njit(cache=True, nogil=True)
def _centroidal(pi, o, J, S, c, c_fallback):
    """Body o's pseudo-inertia into J (4×4) (:func:`_pseudo_inertia`), its centre of mass c = h/m (3,)
    (``c_fallback`` when m ≤ 0) and its second moment about it, Σ_c = Σ − m c cᵀ, into S (3×3); returns m."""
    _pseudo_inertia(pi, o, J)
    m = J[3, 3]
    for i in range(3):
        c[i] = J[i, 3] / m if m > 0.0 else c_fallback[i]
    mc = m if m > 0.0 else 0.0
    for r in range(3):
        for k in range(3):
            S[r, k] = J[r, k] - mc * c[r] * c[k]
    return m


@njit(cache=True, nogil=True)
def centroidal_moments(pi):
    """(m (nb,), c (nb, 3), Σ_c (nb, 3, 3)) of the bodies of ``pi`` (10 nb,) (:func:`_centroidal`): the nominal
    values :class:`~hybrid_impedance.controllers.EstimateBounds` sets its bounds around."""
    nb = pi.shape[0] // 10
    m, c, S = np.empty(nb), np.empty((nb, 3)), np.empty((nb, 3, 3))
    J = np.empty((4, 4))
    for b in range(nb):
        m[b] = _centroidal(pi, 10 * b, J, S[b], c[b], np.zeros(3))
    return m, c, S


@njit(cache=True, nogil=True)
def pseudo_inertia_above(pi, eps, ok, ar=None):
    r"""ok[b] = whether body b's pseudo-inertia 𝒥 − eps·I is positive definite (Cholesky of the 4×4).

    𝒥 = [[Σ, h], [hᵀ, m]], Σ = ½ tr(I) 𝟙 − I, from the 10 parameters
    (m, h_x, h_y, h_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) of each body
    (``pinocchio.PseudoInertia.FromDynamicParameters``): the fast test of
    :func:`~hybrid_impedance.controllers.project_consistent`, which projects only the
    bodies that fail it.
    """
    nb = pi.shape[0] // 10
    J = take2(ar, 4, 4)
    for b in range(nb):
        _pseudo_inertia(pi, 10 * b, J)
        for j in range(4):
            J[j, j] = J[j, j] - eps
        ok[b] = cholesky_lower(J, ar)[1]  # (the library's one Cholesky, linalg)


@njit(cache=True, nogil=True)
def _gamma_times(gamma, Gamma, x, j):
    """(Γ x)_j: gamma[j] x[j] for a diagonal Γ (``Gamma`` (0, 0)), else row j of ``Gamma`` (p, p) times x."""
    if Gamma.shape[0] == 0:
        return gamma[j] * x[j]
    acc = 0.0
    for k in range(x.shape[0]):
        acc += Gamma[j, k] * x[k]
    return acc


@njit(cache=True, nogil=True)
def _adapt_from(est, Yts, s, law, nb, out, ok, ar):
    r"""The update law (docs/theory.md §7.3, §7.5), its one definition, given Yts = Yᵀ s (p,):
    :math:`\hat a + dt\,(-\Gamma Y^T s - \sigma\Gamma(\hat a - a_0))` into ``out``, the first term zero while
    ‖s‖ < dead_zone; then ``ok`` (nb,) from :func:`pseudo_inertia_above`. False when not finite.
    ``law`` as :func:`adapt_estimates`."""
    gamma, Gamma, sigma, a0, dt, dead_zone, eps = law
    p = est.shape[0]
    norm = 0.0
    for i in range(s.shape[0]):
        norm += s[i] * s[i]
    move = math.sqrt(norm) >= dead_zone
    off = take(ar, p)  # â − a₀
    for j in range(p):
        off[j] = est[j] - a0[j]
    for j in range(p):
        rate = -_gamma_times(gamma, Gamma, Yts, j) if move else 0.0
        if sigma != 0.0:
            rate -= sigma * _gamma_times(gamma, Gamma, off, j)
        x = est[j] + dt * rate
        if not math.isfinite(x):
            return False
        out[j] = x
    pseudo_inertia_above(out[: 10 * nb], eps, ok, ar)
    return True


@njit(cache=True, nogil=True)
def adapt_estimates(est, Y, s, law, nb, out, ok, ar=None):
    r"""One explicit-Euler step of AdaptiveAHIC's law (docs/theory.md §7.3, §7.5) for a regressor Y (n, p):
    :math:`\hat a \leftarrow \hat a + dt\,(-\Gamma Y^T s - \sigma\Gamma(\hat a - a_0))`, the first term
    zero while ‖s‖ < dead_zone, into ``out`` (p,); then ``ok`` (nb,) says which of the first nb
    bodies are inside the consistent set (:func:`pseudo_inertia_above` at ``eps``).

    Y (n, p), s (n,), est (p,); ``law`` = (gamma (p,) the diagonal of Γ, Gamma (p, p) a full Γ or
    (0, 0) when Γ = diag(gamma), σ [1/s], a0 (p,), dt [s], dead_zone [rad/s], eps [kg·m²]).
    Returns False (``out`` not to be used) when the new estimates are not finite, else True.
    """
    n, p = Y.shape
    Yts = take(ar, p)  # Yᵀ s
    for j in range(p):
        acc = 0.0
        for i in range(n):
            acc += Y[i, j] * s[i]
        Yts[j] = acc
    return _adapt_from(est, Yts, s, law, nb, out, ok, ar)


@njit(cache=True, nogil=True)
def project_bodies(pi, ok, eps, ar=None):
    r"""In place: each body b of ``pi`` (10 nb,) whose ok[b] is False gets its pseudo-inertia's
    eigenvalues clipped at ``eps`` [kg·m²] and its 10 parameters rebuilt (docs/theory.md §7.4):
    :math:`\mathcal J = U\,\max(\Lambda, \epsilon)\,U^T`, then m = 𝒥₄₄, h = 𝒥₁:₃,₄,
    I = tr(Σ) 𝟙 − Σ (``pinocchio.PseudoInertia.FromMatrix(...).toDynamicParameters()``).
    A body whose eigenvalues are all ≥ eps stays as it is. The eigenvalues by Jacobi rotations
    (:func:`~hybrid_impedance.linalg.eigh_jacobi`; LAPACK's, which allocates, if they do not converge)."""
    J = take2(ar, 4, 4)
    for b in range(ok.shape[0]):
        if ok[b]:
            continue
        o = 10 * b
        _pseudo_inertia(pi, o, J)
        w, U, conv = eigh_jacobi(J, ar)
        if not conv:
            w, U = np.linalg.eigh(J)
        if w.min() >= eps:
            continue
        Jc = zeros2(ar, 4, 4)
        for k in range(4):
            lam = max(w[k], eps)
            for r in range(4):
                for c in range(4):
                    Jc[r, c] += U[r, k] * lam * U[c, k]
        _from_pseudo_inertia(Jc, pi, o)


@njit(cache=True, nogil=True)
def _sym3_eig_clip(S, lo, hi, ar):
    """S (3, 3) symmetric with its eigenvalues clipped into [lo, hi], in place; False when S already lies
    within (nothing changed). Two 3×3 Cholesky tests first (S − lo·𝟙 ≻ 0, hi·𝟙 − S ≻ 0): the eigenvalues only
    when one fails."""
    T = take2(ar, 3, 3)
    for r in range(3):
        for c in range(3):
            T[r, c] = S[r, c] - (lo if r == c else 0.0)
    inside = cholesky_lower(T, ar)[1]
    if inside:
        for r in range(3):
            for c in range(3):
                T[r, c] = (hi if r == c else 0.0) - S[r, c]
        inside = cholesky_lower(T, ar)[1]
    if inside:
        return False
    w, U, conv = eigh_jacobi(S, ar)
    if not conv:
        w, U = np.linalg.eigh(S)
    if w.min() >= lo and w.max() <= hi:
        return False
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += U[r, k] * min(max(w[k], lo), hi) * U[c, k]
            S[r, c] = acc
    return True


@njit(cache=True, nogil=True)
def bound_bodies(pi, bounds, ar=None):
    r"""In place: keep each body of ``pi`` (10 nb,) inside its bounds (docs/theory.md §7.4), a bounded subset
    of the physically consistent set: the mass m in [m_lo, m_hi] (> 0), the centre of mass c = h/m within ρ
    of the nominal c₀, and the eigenvalues of the second moment about the centre of mass,
    Σ_c = ½ tr(I) 𝟙 − I − m c cᵀ (I about the body frame's origin), in [s_lo, s_hi] (> 0, so 𝒥 ≻ 0).
    ``bounds`` (nb, 8) rows: m_lo, m_hi, c₀ (3), ρ, s_lo, s_hi. Returns how many bodies it moved."""
    moved = 0
    S = take2(ar, 3, 3)
    J = take2(ar, 4, 4)
    c = take(ar, 3)
    for b in range(bounds.shape[0]):
        o = 10 * b
        m_lo, m_hi, rho, s_lo, s_hi = bounds[b, 0], bounds[b, 1], bounds[b, 5], bounds[b, 6], bounds[b, 7]
        m = _centroidal(pi, o, J, S, c, bounds[b, 2:5])
        change = False
        m_new = min(max(m, m_lo), m_hi)
        if m_new != m:
            change = True
        d = 0.0
        for i in range(3):
            d += (c[i] - bounds[b, 2 + i]) ** 2
        d = math.sqrt(d)
        if d > rho:
            change = True
            for i in range(3):
                c[i] = bounds[b, 2 + i] + (c[i] - bounds[b, 2 + i]) * (rho / d)
        if _sym3_eig_clip(S, s_lo, s_hi, ar):
            change = True
        if not change:
            continue
        moved += 1
        for r in range(3):  # back to the frame origin: Σ = Σ_c + m c cᵀ, h = m c
            for k in range(3):
                J[r, k] = S[r, k] + m_new * c[r] * c[k]
            J[r, 3] = J[3, r] = m_new * c[r]
        J[3, 3] = m_new
        _from_pseudo_inertia(J, pi, o)
    return moved


@njit(cache=True, nogil=True)
def adaptive_stage(front, qd_r, level, sm, solver, has_box, model, law, torque, outs, ws, tables=None):
    r""":class:`~hybrid_impedance.controllers.AdaptiveAHIC`'s acceleration stage and law given q̇_r
    (docs/theory.md §7.2): S = Y_SL(q̇_r, 0) = ¼[Y_4g(q̇ + q̇_r, 0) − Y_0(q̇ − q̇_r, 0)] into S_out
    (n, p_b) from the two regressors Y4, Y0; c = S â_b [+ F_v q̇ + F_c sign q̇] − K_D s + J_eᵀF_e;
    the stack of :func:`acceleration_stage` with the torque rows G = H(â) (``H_hat``, its upper
    triangle read); τ = H(â) q̈_r + c (= Y_SL(q̇_r, q̈_r) â − K_D s + J_eᵀF_e).

    Args:
        front, qd_r, level, sm, solver, has_box, ws, tables: as ``_self_motion_kernel.acceleration_stage_after``
            (the front record of ``self_motion_task_front`` holds the rows, H, L, J_eᵀF_e and the box).
        model = (H_hat (n, n), Y4, Y0 (n, p_b), est (p,) the estimates (body parameters first, p_b of
            them, then 2n friction ones when ``has_friction``), has_friction).
        law = (v (n,), KD, kd): K_D = kd H with the record's nominal inertia H when kd > 0, else KD (n, n).
        torque = (tau_hi (n,), has_tau); outs = (S_out (n, p_b), qdd_out, tau_out (n,), V_out (n, r), diag): diag
        the diagnostics part of the steps' QP bundle or ``None`` (``_self_motion_kernel.self_motion_task_step``).

    Returns :data:`OK` or what :func:`acceleration_stage` returns.
    """
    H, L, rows, J, Jd, ff, lb, ub, lbv, ubv = front_parts(front)
    has_L, C = level
    H_hat, Y4, Y0, est, has_friction = model
    v, KD, kd = law
    S_out, qdd_out, tau_out, V_out, diag = outs
    caches, ar = ws
    n, pb = Y4.shape
    slotine_li_velocity_part(Y4, Y0, S_out)
    c = mv(S_out, est[:pb], ar)
    if has_friction:
        for i in range(n):
            c[i] = c[i] + (est[pb + i] * v[i] + est[pb + n + i] * np.sign(v[i]))
    damp = damping_term(H, KD, kd, v, qd_r, ar)
    for i in range(n):
        c[i] = c[i] - damp[i] + ff[i]
    G = symmetrize_upper(H_hat, ar)
    st = acceleration_stage(qd_r, rows, (J, Jd, L, has_L, C, has_L), sm, solver, (has_box, lb, ub, lbv, ubv),
                            (G, c, torque[0], torque[1]), (qdd_out, V_out), caches, ar, joined(tables, diag))
    if st != OK:
        return st
    mv_to(G, qdd_out, tau_out)
    for i in range(n):
        tau_out[i] = tau_out[i] + c[i]
    return OK


@njit(cache=True, nogil=True)
def adaptive_update(est, Yq, S, v, s, law, has_friction, bounds, outs, ar):
    r""":func:`adapt_estimates` and the projection (:func:`project_bodies`) for the regressor
    Y = [Y_0(0, q̈_r) + S | diag(q̇) | diag(sign q̇)] (the friction columns when ``has_friction``),
    given Yq = Y_0(0, q̈_r) and S (n, p_b): outs = (out (p,) the new estimates, ok (nb,) whether each
    body was inside the consistent set before). Returns False (``out`` not to be used) when not finite.
    ``law`` as :func:`adapt_estimates`, ``bounds`` as :func:`bound_bodies` (applied after the projection).
    Continues on the arena ``ar`` of the step's stage kernels."""
    out, ok = outs
    n, pb = S.shape
    Yts = take(ar, est.shape[0])  # Yᵀ s with Y = [Y_SL | diag(q̇) | diag(sign q̇)]
    for j in range(pb):
        acc = 0.0
        for i in range(n):
            acc += (Yq[i, j] + S[i, j]) * s[i]  # (Y_SL = Yq + S: model.kernels.slotine_li_sum)
        Yts[j] = acc
    if has_friction:
        for i in range(n):
            Yts[pb + i] = v[i] * s[i]
            Yts[pb + n + i] = np.sign(v[i]) * s[i]
    if not _adapt_from(est, Yts, s, law, pb // 10, out, ok, ar):
        return False
    project_bodies(out[:pb], ok, law[-1], ar)
    bound_bodies(out[:pb], bounds, ar)
    return True
