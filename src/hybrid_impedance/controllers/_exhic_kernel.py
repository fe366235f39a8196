r"""The compiled ExHIC step (private): decomposition, drifts and law in one call.

The law of :meth:`ExHIC._compute` (docs/theory.md §1–§4) on the factorisations of
:mod:`hybrid_impedance.subspaces.kernels` (the same Householder QRs), reduced to
the quantities the law reads and equal to the composition of the public
functions up to round-off (``tests/test_kernels.py``); the controller gathers
its inputs (state, geometry, targets) and unpacks the result.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..linalg import (
    apply_reflectors,
    arena_reset,
    cholesky_lower,
    fro,
    mm,
    mtv,
    mtv_to,
    mv,
    mv_to,
    solve_lower,
    solve_lower_t,
    spd_solve,
    sym,
    symmetrize_upper,
    take,
    take2,
    zeros,
    zeros2,
)
from ..model.kernels import inertia_rate, manipulability
from ..status import ERR_DAMPING, ERR_FORCE, ERR_MOTION, ERR_NULL, NOT_POSITIVE_DEFINITE, OK
from ..subspaces import kernels as K
from ..tasks.kernels import KIND_POSE, task_error

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}



class OutLayout(NamedTuple):
    """Where each result of :func:`exhic_step` lies in its ``out`` vector (n joints, m task rows,
    k force rows): slices of the vectors, indices of the scalars, and the length."""

    tau: slice  # (n,) joint torque [N·m]
    a_E: slice  # (n,) extended target a_P, a_F, a_N
    h_E: slice  # (n,) extended drift h_P, h_F, h_N
    e_P: slice  # (m − k,) motion error
    e_F: slice  # (k,) force error
    lam_F: slice  # (k,) measured force parameter λ_F
    e_N_dot: slice  # (n − m,) null-space velocity error
    x_N_dot: slice  # (n − m,) null-space velocity
    x_error: slice  # (m,) x_d − x
    force_desired: slice  # (3,) desired force on the surface (NaN in free motion)
    V: slice  # (n·r,) the transported null-space basis V (n, r), row-major
    N: slice  # (m·(m − k),) the motion basis N (m, m − k), row-major
    E_F: slice  # (k·m,) the force directions E_F (k, m) N belongs to
    damping: int  # λ
    manipulability: int  # w
    tangential: int  # ‖e_P‖ of the position rows [m]
    orientation: int  # orientation error [rad]
    size: int


def out_layout(n: int, m: int, k: int) -> OutLayout:
    """The :class:`OutLayout` of :func:`exhic_step` for n joints, m task rows and k force rows."""
    sizes = (n, n, n, m - k, k, k, n - m, n - m, m, 3, n * (n - m), m * (m - k), k * m)
    slices, end = [], 0
    for size in sizes:
        slices.append(slice(end, end + size))
        end += size
    return OutLayout(*slices, end, end + 1, end + 2, end + 3, end + 4)


#: Surface codes of ``surf[0]``.
SURF_NONE, SURF_PLANE, SURF_SPHERE = 0.0, 1.0, 2.0


@njit(**_JIT)
def project(surf, p, ar=None):
    """The point of the surface ``surf`` closest to p (3,): plane (point, normal) or sphere (centre, radius)."""
    if surf[0] == SURF_PLANE:
        d = 0.0
        for i in range(3):
            d += surf[4 + i] * (p[i] - surf[1 + i])
        out = take(ar, 3)
        for i in range(3):
            out[i] = p[i] - d * surf[4 + i]
        return out
    if surf[0] == SURF_SPHERE:
        dist = 0.0
        for i in range(3):
            dist += (p[i] - surf[1 + i]) ** 2
        dist = np.sqrt(dist)
        out = take(ar, 3)
        for i in range(3):
            out[i] = surf[1 + i] + surf[4] * (p[i] - surf[1 + i]) / dist
        return out
    out = take(ar, 3)
    out[:] = p
    return out


#: Layout of the integer constants ``idx`` of :func:`exhic_step` (then the index lists).
I_M, I_NPOS, I_NMANIP, I_KIND, I_METRIC_H, I_HAS_MP, I_HAS_MF, I_HAS_MN = range(8)
#: Layout of the float constants ``par`` of :func:`exhic_step`.
P_SIGMA0, P_LAMBDA_MAX, P_KAPPA, P_THETA_D, P_K_F, P_B_F, P_M_F, P_RANK_TOL, P_FRICTION_LEAD = range(9)


def pack_constants(rows, pos_index, pos_src, manip_rows, kind, metric_H, has_M):
    """The ``idx`` array of :func:`exhic_step`: 8 codes, then rows, pos_index, pos_src, manip_rows."""
    head = [len(rows), len(pos_index), len(manip_rows), kind, int(metric_H), *(int(h) for h in has_M)]
    return np.array(head + list(rows) + list(pos_index) + list(pos_src) + list(manip_rows), dtype=np.int64)


@njit(**_JIT)
def feedforward_force(F, F_prev, normals, k, lead, ar=None):
    r"""The contact force the ExHIC law feeds forward over the coming hold (docs/theory.md §4.2, eq. (4.2b)):
    F̂ = F + ℓ P_t (F − F_prev), P_t = I − Nᵀ(NNᵀ)⁻¹N the projector off the k normals N = (n̂_cᵀ) (k, 3).

    F, F_prev (3,): this and the previous control instant's reading [N]; ℓ = ``lead`` ∈ [0, 1] (½: the
    tangential (friction) reading extrapolated to the middle of the hold). Off contact (k = 0) F̂ = F. Returns
    F̂ (3,) [N]. The normal part of F is fed forward as read: λ_F and the force loop see no prediction.
    """
    out = take(ar, 3)
    out[:] = F
    if k == 0 or lead == 0.0:
        return out
    d = take(ar, 3)
    for i in range(3):
        d[i] = F[i] - F_prev[i]
    G = take2(ar, k, k)  # N Nᵀ
    w = take(ar, k)  # N d
    for a in range(k):
        w[a] = normals[a, 0] * d[0] + normals[a, 1] * d[1] + normals[a, 2] * d[2]
        for b in range(k):
            G[a, b] = normals[a, 0] * normals[b, 0] + normals[a, 1] * normals[b, 1] + normals[a, 2] * normals[b, 2]
    y = spd_solve(G, w, ar)
    for i in range(3):
        s = d[i]
        for a in range(k):
            s -= normals[a, i] * y[a]
        out[i] += lead * s
    return out


@njit(**_JIT)
def exhic_step(state, bases, contact, target, consts, ws):
    r"""One ExHIC torque (docs/theory.md §4.2) and what the controller reports.

    Shapes: n joints, m task rows, k ≤ 3 force rows (one per surface in contact), r = n − m.

    Args:
        state: (H, C, g, v, tipJ, tipJd, x, R, F, F_prev): H (n, n) (its upper triangle is read), C (n, n);
            g, v (n,); tipJ, tipJd (6, n) the
            tip's LWA Jacobian and its derivative; x (3,), R (3, 3) the tip pose; F (3,) the
            measured tip force [N], F_prev (3,) the previous control instant's (F itself when there is none
            with the same surfaces in contact): :func:`feedforward_force`.
        bases: (V_prev (n, r), N_prev (m, m − k), E_prev): the previous bases, E_prev the force
            directions N_prev belongs to.
        contact: (k, has_Ed, normals, rates, surf, f_d): normals, rates (k, 3) the outward unit normals
            n̂_c of the surfaces in contact and their rates ṅ_c (read if ``has_Ed``; Ė_F = 0 else), so
            that E_F = (n̂_cᵀ) in the task rows; surf (8,) the surface model p_d is projected on: ``SURF_*``
            code, then a point of the plane and its normal, or the sphere's centre now and its radius
            (``SURF_NONE``: p_d as given, projected by the caller); f_d (k,) the desired pushes [N].
        target: (pva, R_d, grad, has_grad): pva (3, 3) the rows p_d, ṗ_d, p̈_d of the desired point
            (p_d projected here on ``surf`` in contact); R_d (3, 3) the orientation target;
            grad (n,) the null-space objective's gradient (read if ``has_grad``).
        consts: (idx, par, GP, GN): ``idx`` (:func:`pack_constants`: task rows, task rows ← linear
            rows, manipulability rows, task kind ``KIND_CODES``, flags), ``par`` (``P_*``: σ₀,
            λ_max, κ, θ_d, K_F, B_F, M_F, rank tolerance of the basis, friction lead ℓ), GP (3, m, m) = K_P, B_P,
            M_P and GN (2, r, r) = B_N, M_N in task space.
        ws: (out, ar): the result vector (:func:`out_layout`) and the arena
            (:mod:`hybrid_impedance.linalg`) of every intermediate array.

    The decomposition (docs/theory.md §1–§3) and drifts (§4.3) of
    ``subspaces.kernels.extended_task_space`` and ``subspaces.kernels.drifts``, restricted to what the
    law reads: no J⁺, M, J_E or their inverses; J's Householder QR serves both the
    null basis and, when λ = 0, the transport V̇ = −J⁺J̇V. The null-space coordinates and every drift
    are the pieces ``drifts`` is made of (``null_coordinates``, ``transport_from_factor``, ``S_dot_times`` on E_Fᵀ only,
    ``motion_drift_terms``/``motion_drift_times``, ``null_drift``).

    Writes ``out`` (:func:`out_layout`): τ (n), a_E (n), h_E (n), e_P (m − k), e_F (k),
    λ_F (k), ė_N (r), ẋ_N (r), x_d − x (m), the desired force −Σ_c f_d,c n̂_c (3; NaN in free
    motion), the bases V, N and E_F of this step, then λ, manipulability, tangential and
    orientation error norms. Returns a :mod:`hybrid_impedance.status` code (``OK`` = 0).
    """
    H, C, g, v, tipJ, tipJd, x, R, F, F_prev = state
    V_prev, N_prev, E_prev = bases
    k, has_Ed, normals, rates, surf, f_d = contact
    pva, R_d, grad, has_grad = target
    p_d, pd_dot, pd_ddot = pva[0], pva[1], pva[2]
    idx, par, GP, GN = consts
    out, ar = ws
    arena_reset(ar)
    H = symmetrize_upper(H, ar)
    n = H.shape[0]
    m = idx[I_M]
    npos = idx[I_NPOS]
    rows = idx[8: 8 + m]
    pos_index = idx[8 + m: 8 + m + npos]
    pos_src = idx[8 + m + npos: 8 + m + 2 * npos]
    manip_rows = idx[8 + m + 2 * npos: 8 + m + 2 * npos + idx[I_NMANIP]]
    kind = idx[I_KIND]
    metric_H = idx[I_METRIC_H] != 0
    has_M_P, has_M_F, has_M_N = idx[I_HAS_MP] != 0, idx[I_HAS_MF] != 0, idx[I_HAS_MN] != 0
    sigma0, lam_max, kappa, theta_d = par[P_SIGMA0], par[P_LAMBDA_MAX], par[P_KAPPA], par[P_THETA_D]
    r = n - m
    mk = m - k
    has_Ed = has_Ed and k > 0

    # task rows, and the linear quantities in them (E_F = (n̂_cᵀ), docs/theory.md §2.1)
    buf = take(ar, 3 * m * n + 3 * m)  # the inputs in task rows
    J = buf[: m * n].reshape((m, n))
    Jd = buf[m * n: 2 * m * n].reshape((m, n))
    Jt = buf[2 * m * n: 3 * m * n].reshape((n, m))
    for i in range(m):
        for j in range(n):
            J[i, j] = tipJ[rows[i], j]
            Jd[i, j] = tipJd[rows[i], j]
            Jt[j, i] = J[i, j]
    vec = buf[3 * m * n:]
    vec[:] = 0.0
    F_task = vec[:m]
    xd_dot = vec[m: 2 * m]
    xd_ddot = vec[2 * m:]
    E_F = zeros2(ar, k, m)  # E_F (k, m): the normals in the task rows
    Ed = zeros2(ar, k, m)  # Ė_F (read if has_Ed)
    for i in range(npos):
        a, s = pos_index[i], pos_src[i]
        F_task[a] = F[s]
        xd_dot[a] = pd_dot[s]
        xd_ddot[a] = pd_ddot[s]
        for c in range(k):
            E_F[c, a] = normals[c, s]
            if has_Ed:
                Ed[c, a] = rates[c, s]
    if k > 0:
        p_d = project(surf, p_d, ar)
    xe = task_error(kind, p_d, x, R_d, R, theta_d, ar)

    L, okH = cholesky_lower(H, ar)

    # J's QR: the null basis V (docs/theory.md §1.5; ``subspaces.kernels.null_basis_aligned``)
    FJ, tauJ, RJ, RJ_inv, okJ = K.damped_factor(Jt, 0.0, ar)
    if r == 0:
        V = zeros2(ar, n, 0)
    else:
        V = K.null_basis_from_factor(J, (FJ, tauJ, RJ, RJ_inv, okJ), V_prev, par[P_RANK_TOL], ar)
    same_E = E_prev.shape[0] == k and E_prev.shape[1] == m
    if same_E:
        for c in range(k):
            for j in range(m):
                if E_F[c, j] != E_prev[c, j]:
                    same_E = False
    if same_E:
        N = N_prev  # same force directions: the aligned basis is N_prev itself
    else:
        N = K.null_basis_aligned(E_F, N_prev, par[P_RANK_TOL], ar)

    # task metric RᵀR = J W⁻¹ Jᵀ + λ²I, singularity-robust λ from σ_min(J L⁻ᵀ) (docs/theory.md §1.1, §1.3)
    At = Jt if not metric_H else solve_lower(L, Jt, ar)
    if metric_H:
        _, _, R_, R_inv, ok = K.damped_factor(At, 0.0, ar)
    else:
        R_, R_inv, ok = RJ, RJ_inv, okJ
    lam = 0.0
    if sigma0 > 0.0 and lam_max > 0.0:
        if not (ok and 1.0 / fro(R_inv) >= sigma0):
            sigma = 0.0
            if m <= n:
                Aw = take2(ar, m, n)  # J L⁻ᵀ
                for i in range(m):
                    for j in range(n):
                        Aw[i, j] = At[j, i]
                sigma = K.weighted_singular_values(Aw, ar)[m - 1]
            lam = K.damping_from_sigma(sigma, sigma0, lam_max)
            if lam > 0.0:
                _, _, R_, R_inv, ok = K.damped_factor(At, lam, ar)
    status = OK if ok else ERR_DAMPING
    B = Jt if not metric_H else solve_lower_t(L, At, ar)  # W⁻¹ Jᵀ (n, m)
    S = take2(ar, m, m)  # J W⁻¹ Jᵀ + λ²I
    for i in range(m):
        for j in range(i, m):
            s = 0.0
            for l in range(n):
                s += At[l, i] * At[l, j]
            S[i, j] = s
            S[j, i] = s
        S[i, i] += lam * lam

    # force coordinates (§2.3) and motion coordinates (§2.2): E_F^#, Λ_F = R_F⁻¹R_F⁻ᵀ, E_P = N⁺ (I − E_F^# E_F)
    E_F_sharp, R_F_inv, okF = K.force_coordinates(R_, E_F, ar)
    if status == OK and not okF:
        status = ERR_FORCE
    E_P, R_N_inv, ok = K.motion_coordinates(N, E_F_sharp, E_F, ar)
    if status == OK and not ok:
        status = ERR_MOTION

    # null-space coordinates (§1.4): J_N = R_V⁻¹ (L Q_V)ᵀ with Lᵀ V = Q_V R_V
    J_N, R_V, R_V_inv, ok = K.null_coordinates(V, L, not metric_H, ar)
    if status == OK and not ok:
        status = ERR_NULL
    if not okH:
        status = NOT_POSITIVE_DEFINITE

    # inertias (§3.2): Λ_P = (R⁻ᵀN)ᵀ(R⁻ᵀN), Λ_F = R_F⁻¹R_F⁻ᵀ, Λ_N = R_Vᵀ R_V; with W = I (§3.3)
    # the blocks of J_E⁻ᵀ H J_E⁻¹: Λ_P = (J⁺N)ᵀ H J⁺N, Λ_F = (J⁺E_F^#)ᵀ H J⁺E_F^#, Λ_N = Vᵀ H V
    if metric_H:
        RiN = mm(R_inv.T, N, ar)
        Lam_P = mm(RiN.T, RiN, ar)
        Lam_F = mm(R_F_inv, R_F_inv.T, ar)
        Lam_N = mm(R_V.T, R_V, ar)
    else:
        if lam == 0.0:  # J⁺ = Q R_J⁻ᵀ from J's QR
            J_pinv = zeros2(ar, n, m)
            J_pinv[:m] = RJ_inv.T
            apply_reflectors(FJ, tauJ, J_pinv)
        else:
            J_pinv = K.damped_right_inverse(J, lam, ar)[0]
        JpN = mm(J_pinv, N, ar)
        Lam_P = sym(mm(JpN.T, mm(H, JpN, ar), ar), ar)
        JpF = mm(J_pinv, E_F_sharp, ar)
        Lam_F = sym(mm(JpF.T, mm(H, JpF, ar), ar), ar)
        Lam_N = sym(mm(V.T, mm(H, V, ar), ar), ar)
    J_P = mm(E_P, J, ar)
    J_F = mm(E_F, J, ar)  # (k, n)

    # desired motion: tangential part only in contact
    sc = take(ar, 12 * m + 5 * n)  # scratch vectors of the drifts and targets
    if k > 0:
        t_mk = sc[:mk]
        xd_dot = mv_to(N, mtv_to(N, xd_dot, t_mk), sc[m: 2 * m])
        xd_ddot = mv_to(N, mtv_to(N, xd_ddot, t_mk), sc[2 * m: 3 * m])

    # drifts (§4.3): V̇ = −J⁺_λ J̇ V, Ṅ = −E_F⁺ Ė_F N (subspaces.kernels.transport_*)
    x_dot = mv_to(J, v, sc[3 * m: 4 * m])
    Jdv = mv_to(Jd, v, sc[4 * m: 5 * m])
    if r > 0:  # J's QR above when λ = 0
        factor = (FJ, tauJ, RJ, RJ_inv, okJ) if lam == 0.0 else K.damped_factor(Jt, lam, ar)
        V_dot, okT = K.transport_from_factor(factor, Jd, V, ar)
        if status == OK and not okT:
            status = ERR_DAMPING
    else:
        V_dot = zeros2(ar, n, r)
    if not has_Ed:
        Ed = E_F  # (not read)
    if has_Ed:
        N_dot, okN = K.transport_derivative(E_F, Ed, N, 0.0, ar)
        if status == OK and not okN:
            status = ERR_FORCE
    else:
        N_dot = zeros2(ar, m, mk)
    h_F = mv(E_F, Jdv, ar)  # E_F J̇q̇ + Ė_F ẋ
    if has_Ed:
        Edx = mv(Ed, x_dot, ar)
        for c in range(k):
            h_F[c] += Edx[c]
    # Ė_P (subspaces.kernels.motion_drift_times) with Ṡ E_Fᵀ, Ẇ = C + Cᵀ (W = H; W = I: Ẇ = 0)
    W_dot = take2(ar, n, n)  # (not read with W = I)
    if metric_H:
        inertia_rate(C, W_dot)
    EFt = take2(ar, m, k)
    for j in range(m):
        for c in range(k):
            EFt[j, c] = E_F[c, j]
    SdE = K.S_dot_times(EFt, Jd, B, W_dot, metric_H, ar)
    terms = K.motion_drift_terms(E_F, R_F_inv, S, SdE, Ed, has_Ed, ar)
    motion = (E_F_sharp, N, N_dot, E_P, R_N_inv)
    h_P = K.motion_drift_times(x_dot, terms, motion, ar)
    for i in range(mk):
        s = 0.0
        for j in range(m):
            s += E_P[i, j] * Jdv[j]
        h_P[i] += s
    E_P_dot_xd = K.motion_drift_times(xd_dot, terms, motion, ar)
    # h_N = J̇_N q̇ (the same W, Ẇ)
    x_N_dot = mv(J_N, v, ar)
    h_N = K.null_drift(V, V_dot, x_N_dot, v, H, not metric_H, W_dot, metric_H, R_V_inv, ar)

    # motion target a_P (docs/theory.md §2.5, §4.1)
    o = 7 * m + 5 * n
    e_P = mtv(N, xe, ar)
    d_x = sc[o: o + m]
    for i in range(m):
        d_x[i] = xd_dot[i] - x_dot[i]
    e_P_dot = mv_to(E_P, d_x, sc[o + m: o + m + mk])
    u1 = mv_to(N, e_P_dot, sc[o + 2 * m: o + 3 * m])
    u2 = mv_to(N, e_P, sc[o + 3 * m: o + 4 * m])
    z = sc[o + 4 * m: o + 5 * m]  # B_P N ė_P + K_P N e_P
    for i in range(m):
        s = 0.0
        for j in range(m):
            s += GP[1, i, j] * u1[j] + GP[0, i, j] * u2[j]
        z[i] = s
    wrench_P = mtv(N, z, ar)
    M_Pp = mm(N.T, mm(GP[2], N, ar), ar) if has_M_P else Lam_P
    a_P = spd_solve(M_Pp, wrench_P, ar)
    for i in range(mk):
        s = E_P_dot_xd[i]
        for j in range(m):
            s += E_P[i, j] * xd_ddot[j]
        a_P[i] += s

    # force target a_F; λ_F = (E_F E_Fᵀ)⁻¹ E_F F, the component of F along the force direction (docs/theory.md §2.3:
    # E_F^#ᵀ F would let the tangential friction in)
    lam_F = spd_solve(mm(E_F, E_F.T, ar), mv(E_F, F_task, ar), ar)
    EFx = mv(E_F, x_dot, ar)
    e_F = take(ar, k)
    w_F = take(ar, k)  # K_F e_F − B_F E_F ẋ
    for c in range(k):
        e_F[c] = -f_d[c] - lam_F[c]
        w_F[c] = par[P_K_F] * e_F[c] - par[P_B_F] * EFx[c]
    if has_M_F:
        a_F = take(ar, k)
        for c in range(k):
            a_F[c] = w_F[c] / par[P_M_F]
    else:
        a_F = spd_solve(Lam_F, w_F, ar)

    # null-space target a_N (docs/theory.md §4.4)
    if r > 0 and has_grad:
        Vg = mtv(V, grad, ar)
        x_Nd_dot = K.gram_solve(R_V_inv, Vg, ar) if metric_H else spd_solve(Lam_N, Vg, ar)
        for i in range(r):
            x_Nd_dot[i] = kappa * x_Nd_dot[i]
    else:
        x_Nd_dot = zeros(ar, r)
    e_N_dot = take(ar, r)
    for i in range(r):
        e_N_dot[i] = x_Nd_dot[i] - x_N_dot[i]
    wrench_N = mv(GN[0], e_N_dot, ar)
    if has_M_N or not metric_H:
        a_N = spd_solve(GN[1] if has_M_N else Lam_N, wrench_N, ar)
    else:
        a_N = K.gram_solve(R_V_inv, wrench_N, ar)

    # τ = J_Eᵀ blockdiag(Λ_P, Λ_F, Λ_N)(a_E − h_E) + C q̇ + g + Jᵀ F̂ (docs/theory.md §4.2)
    F_ff = feedforward_force(F, F_prev, normals, k, par[P_FRICTION_LEAD], ar)
    d_P = take(ar, mk)
    for i in range(mk):
        d_P[i] = a_P[i] - h_P[i]
    f_P = mv(Lam_P, d_P, ar)
    d_F = take(ar, k)
    for c in range(k):
        d_F[c] = a_F[c] - h_F[c]
    f_F = mv(Lam_F, d_F, ar)
    d_N = take(ar, r)
    for i in range(r):
        d_N[i] = a_N[i] - h_N[i]
    f_N = mv(Lam_N, d_N, ar)
    tau = take(ar, n)
    for j in range(n):
        s = g[j] + tipJ[0, j] * F_ff[0] + tipJ[1, j] * F_ff[1] + tipJ[2, j] * F_ff[2]
        for c in range(k):
            s += J_F[c, j] * f_F[c]
        for i in range(n):
            s += C[j, i] * v[i]
        for i in range(mk):
            s += J_P[i, j] * f_P[i]
        for i in range(r):
            s += J_N[i, j] * f_N[i]
        tau[j] = s

    manip = manipulability(J, manip_rows, ar)  # √det(J_m J_mᵀ) of the task rows
    tangential = 0.0
    for i in range(npos - k):
        tangential += e_P[i] * e_P[i]
    orientation = 0.0
    if kind == KIND_POSE:
        orientation = np.sqrt(xe[3] ** 2 + xe[4] ** 2 + xe[5] ** 2)

    i = 0
    for block in (tau, a_P, a_F, a_N, h_P, h_F, h_N, e_P, e_F, lam_F, e_N_dot, x_N_dot, xe):
        out[i: i + block.shape[0]] = block
        i += block.shape[0]
    for j in range(3):
        s = 0.0
        for c in range(k):
            s -= f_d[c] * normals[c, j]
        out[i + j] = s if k > 0 else np.nan
    i += 3
    for a in range(n):  # the bases of this step, row-major
        for c in range(r):
            out[i + a * r + c] = V[a, c]
    i += n * r
    for a in range(m):
        for c in range(mk):
            out[i + a * mk + c] = N[a, c]
    i += m * mk
    for c in range(k):
        out[i: i + m] = E_F[c]
        i += m
    out[i] = lam
    out[i + 1] = manip
    out[i + 2] = np.sqrt(tangential)
    out[i + 3] = orientation
    return status
