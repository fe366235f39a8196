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


#: Task kinds (``ExHIC.task.kind``) as the kernel's integer codes.
KIND_CODES = {"xy": 0, "xytheta": 1, "position": 2, "pose": 3}


@njit(**_JIT)
def log3(R):
    r"""SO(3) logarithm ω (3,) with exp([ω]×) = R, |ω| ≤ π (as ``pinocchio.log3``)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = min(max(0.5 * (tr - 1.0), -1.0), 1.0)
    theta = np.arccos(c)
    w = np.empty(3)
    w[0] = R[2, 1] - R[1, 2]
    w[1] = R[0, 2] - R[2, 0]
    w[2] = R[1, 0] - R[0, 1]
    if theta < 1e-4:  # Taylor expansion of θ / (2 sin θ)
        return w * (0.5 + theta * theta / 12.0)
    if theta > np.pi - 1e-3:  # axis from the symmetric part, sign from the skew part
        out = np.empty(3)
        for i in range(3):
            out[i] = np.sqrt(max((R[i, i] - c) / (1.0 - c), 0.0))
            if w[i] < 0.0:
                out[i] = -out[i]
        # fix the relative signs with the off-diagonal sums R_ij + R_ji = 2(1 − c) a_i a_j
        i0 = 0
        for i in range(3):
            if out[i] * out[i] > out[i0] * out[i0]:
                i0 = i
        for j in range(3):
            if j != i0:
                sgn = R[i0, j] + R[j, i0]
                a = abs(out[j])
                out[j] = a if sgn * out[i0] >= 0.0 else -a
        return theta * out
    return w * (theta / (2.0 * np.sin(theta)))


@njit(**_JIT)
def _embed(x3, pos_index, pos_src, m):
    """A (3,) linear quantity in the m task rows (zeros on orientation rows)."""
    out = np.zeros(m)
    for i in range(pos_index.shape[0]):
        out[pos_index[i]] = x3[pos_src[i]]
    return out


@njit(**_JIT)
def task_error(kind, x, R, p_d, R_d, theta_d):
    """(m,) task error x_d − x: position rows, then orientation (SO(3) log R_d Rᵀ, or the angle)."""
    if kind == 0:
        out = np.empty(2)
        out[0] = p_d[0] - x[0]
        out[1] = p_d[1] - x[1]
        return out
    if kind == 1:
        out = np.empty(3)
        out[0] = p_d[0] - x[0]
        out[1] = p_d[1] - x[1]
        d = theta_d - np.arctan2(R[1, 0], R[0, 0])
        out[2] = np.arctan2(np.sin(d), np.cos(d))
        return out
    if kind == 2:
        return p_d - x
    out = np.empty(6)
    out[:3] = p_d - x
    out[3:] = log3(R_d @ R.T)
    return out


#: Layout of the packed scalar outputs at the end of ``out`` (after the vectors).
N_SCALARS = 4  # damping λ, manipulability, tangential error, orientation error


def out_size(n: int, m: int, k: int) -> int:
    """Length of the ``out`` buffer of :func:`exhic_step` for n joints, m task rows, k force rows."""
    return 3 * n + 2 * m + k + 2 * (n - m) + 3 + N_SCALARS


#: Surface codes of ``surf[0]``.
SURF_NONE, SURF_PLANE, SURF_SPHERE = 0.0, 1.0, 2.0


@njit(**_JIT)
def project(surf, p):
    """The point of the surface ``surf`` closest to p (3,): plane (point, normal) or sphere (centre, radius)."""
    if surf[0] == SURF_PLANE:
        d = 0.0
        for i in range(3):
            d += surf[4 + i] * (p[i] - surf[1 + i])
        out = np.empty(3)
        for i in range(3):
            out[i] = p[i] - d * surf[4 + i]
        return out
    if surf[0] == SURF_SPHERE:
        dist = 0.0
        for i in range(3):
            dist += (p[i] - surf[1 + i]) ** 2
        dist = np.sqrt(dist)
        out = np.empty(3)
        for i in range(3):
            out[i] = surf[1 + i] + surf[4] * (p[i] - surf[1 + i]) / dist
        return out
    return p.copy()


#: Layout of the integer constants ``idx`` of :func:`exhic_step` (then the index lists).
I_M, I_NPOS, I_NMANIP, I_KIND, I_METRIC_H, I_HAS_MP, I_HAS_MF, I_HAS_MN = range(8)
#: Layout of the float constants ``par`` of :func:`exhic_step`.
P_SIGMA0, P_LAMBDA_MAX, P_KAPPA, P_THETA_D, P_K_F, P_B_F, P_M_F, P_RANK_TOL = range(8)


def pack_constants(rows, pos_index, pos_src, manip_rows, kind, metric_H, has_M):
    """The ``idx`` array of :func:`exhic_step`: 8 codes, then rows, pos_index, pos_src, manip_rows."""
    head = [len(rows), len(pos_index), len(manip_rows), kind, int(metric_H), *(int(h) for h in has_M)]
    return np.array(head + list(rows) + list(pos_index) + list(pos_src) + list(manip_rows), dtype=np.int64)


@njit(**_JIT)
def exhic_step(H, C, g, v, tipJ, tipJd, F, V_prev, N_prev, E_prev, k, has_Ed, n_hat, n_dot,
               x, R, p_d, pd_dot, pd_ddot, R_d, grad, has_grad, f_d, surf, idx, par, GP, GN, out):
    r"""One ExHIC torque (docs/theory.md §4.2) and what the controller reports.

    Shapes: n joints, m task rows, k ∈ {0, 1} force rows, r = n − m.
    H, C (n, n); g, v, grad (n,); tipJ, tipJd (6, n) the tip's LWA Jacobian and its
    derivative; F (3,) the measured tip force [N]; V_prev (n, r), N_prev (m, m − k)
    the previous bases, E_prev the force directions N_prev belongs to; n_hat, n_dot
    (3,) the surface normal and its rate (read when k = 1; Ė_F ≠ 0 if ``has_Ed``);
    x (3,), R (3, 3) the tip pose; p_d, pd_dot, pd_ddot (3,) the desired point
    (projected here on the surface in contact); R_d (3, 3) the orientation
    target; f_d the desired push [N]; surf (8,) the surface model: ``SURF_*`` code,
    then a point of the plane and its normal, or the sphere's centre now and its
    radius. Constants: ``idx`` (:func:`pack_constants`:
    task rows, task rows ← linear rows, manipulability rows, task kind
    ``KIND_CODES``, flags), ``par`` (``P_*``: σ₀, λ_max, κ, θ_d, K_F, B_F, M_F, rank tolerance of the basis),
    GP (3, m, m) = K_P, B_P, M_P and GN (2, r, r) = B_N, M_N in task space.

    Writes ``out`` (:func:`out_size`): τ (n), a_E (n), h_E (n), e_P (m − k), e_F (k),
    λ_F (k), ė_N (r), ẋ_N (r), x_d − x (m), the desired force −f_d n̂ (3; NaN in free
    motion), then λ, manipulability, tangential and orientation error norms. Returns
    ``(status, V, N, E_F)``; status is a ``_kernels`` code (``OK`` = 0).
    """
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
    K_P, B_P, M_P = GP[0], GP[1], GP[2]
    B_N, M_N = GN[0], GN[1]
    K_F = np.full((k, k), par[P_K_F])
    B_F = np.full((k, k), par[P_B_F])
    M_F = np.full((k, k), par[P_M_F])
    r = n - m
    ident = not metric_H
    J = np.empty((m, n))
    Jd = np.empty((m, n))
    for i in range(m):
        J[i] = tipJ[rows[i]]
        Jd[i] = tipJd[rows[i]]
    E = np.zeros((k, m))
    Ed = np.zeros((k, m))
    if k > 0:
        E[0] = _embed(n_hat, pos_index, pos_src, m)
        if has_Ed:
            Ed[0] = _embed(n_dot, pos_index, pos_src, m)
    F_task = _embed(F, pos_index, pos_src, m)
    if k > 0:
        p_d = project(surf, p_d)
    xe = task_error(kind, x, R, p_d, R_d, theta_d)
    xd_dot = _embed(pd_dot, pos_index, pos_src, m)
    xd_ddot = _embed(pd_ddot, pos_index, pos_src, m)

    L, okH = K.cholesky_lower(H)
    W = H if metric_H else np.eye(n)

    # singularity-robust damping from σ_min(J L⁻ᵀ); the QR's R bounds it from below
    Jt = np.ascontiguousarray(J.T)
    At = Jt if ident else K.solve_lower(L, Jt)
    A_pinv, R_, R_inv, ok = K.damped_right_inverse(np.ascontiguousarray(At.T), 0.0)
    lam = 0.0
    if sigma0 > 0.0 and lam_max > 0.0:
        if not (ok and 1.0 / K.fro(R_inv) >= sigma0):
            sigma = np.linalg.svd(At)[1][-1] if m <= n else 0.0
            lam = K.damping_from_sigma(sigma, sigma0, lam_max)
            if lam > 0.0:
                A_pinv, R_, R_inv, ok = K.damped_right_inverse(np.ascontiguousarray(At.T), lam)

    V = K.null_basis_aligned(J, V_prev, par[P_RANK_TOL])
    if E.shape == E_prev.shape and np.all(E == E_prev):
        N = N_prev.copy()  # same force directions: the aligned basis is N_prev itself
    else:
        N = K.null_basis_aligned(E, N_prev, par[P_RANK_TOL])
    (status, _J_pinv, _M, M_inv, W_inv_Jt, J_N, WV, E_P, E_Fs, J_P, J_F, _J_E, _J_E_inv,
     Lam_P, Lam_F, Lam_N, R_, R_inv, R_F_inv, R_N_inv, R_V_inv) = K.extended_from_factor(
        J, L, W, ident, H, V, E, N, lam, metric_H, At, A_pinv, R_, R_inv, ok, False)
    if not okH:
        status = ERR_INERTIA

    # desired motion: tangential part only in contact
    if k > 0:
        P = K.mm(N, N.T)
        xd_dot = K.mv(P, xd_dot)
        xd_ddot = K.mv(P, xd_ddot)
    Wd = C + C.T
    (st2, h_P, h_F, h_N, _Jdot_v, _V_dot, _N_dot, _S_dot, E_P_dot_xd) = K.drifts(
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
           + K.mtv(J_N, K.mv(Lam_N, a_N - h_N)) + K.mv(C, v) + g + K.mtv(tipJ[:3], F))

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
    tangential = 0.0
    for i in range(pos_index.shape[0] - k):
        tangential += e_P[i] * e_P[i]
    orientation = 0.0
    if kind == 3:
        orientation = np.sqrt(xe[3] ** 2 + xe[4] ** 2 + xe[5] ** 2)

    f_des = np.full(3, np.nan)
    if k > 0:
        f_des = -f_d * n_hat
    i = 0
    for block in (tau, a_P, a_F, a_N, h_P, h_F, h_N, e_P, e_F, lam_F, e_N_dot, x_N_dot, xe, f_des):
        out[i: i + block.shape[0]] = block
        i += block.shape[0]
    out[i] = lam
    out[i + 1] = manip
    out[i + 2] = np.sqrt(tangential)
    out[i + 3] = orientation
    return status, V, N, E
