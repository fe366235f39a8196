r"""Small dense linear algebra in numba, shared by every compiled kernel of the library.

The bottom layer of the compiled core: the subspace, task, stack and controller
kernels (``subspaces.kernels``, ``tasks.kernels``, ``qp.kernels`` and the
controllers' steps) all take their products, the one Cholesky factorisation, the
triangular solves, the Householder QR, the polar factor, the Jacobi SVD and the
SO(3) logarithm from here, so each is written once. Every function but :func:`eye` is
``njit(cache=True)``, takes contiguous float64 arrays, accepts empty operands
where it says so, and checks nothing: the callers validate at the public boundary.
Failures are returned as flags (``ok``), not raised.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

__all__ = [
    "COND_MAX",
    "apply_reflectors",
    "cholesky_lower",
    "cholesky_solve",
    "eye",
    "fro",
    "householder",
    "log3",
    "mm",
    "mtv",
    "mtv_to",
    "mv",
    "mv_to",
    "polar",
    "qr_factor",
    "qr_thin",
    "solve_lower",
    "solve_lower_t",
    "solve_lower_t_vec",
    "solve_lower_vec",
    "spd_solve",
    "svd",
    "svd_cached",
    "svd_from",
    "sym",
    "symmetrize_upper",
    "upper_inverse",
    "whiten",
]

#: A triangular factor whose Frobenius condition number exceeds this is singular
#: (the same bound as ``subspaces._linalg._COND_MAX``).
COND_MAX = 1e-2 / np.finfo(np.float64).eps

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@lru_cache(maxsize=64)
def eye(p: int) -> np.ndarray:
    """A cached, read-only p×p identity (allocation is a visible cost at this size); plain NumPy."""
    I = np.eye(p)
    I.flags.writeable = False
    return I


@njit(**_JIT)
def sym(A):
    return 0.5 * (A + A.T)


#: Below this many multiply–adds a product is a plain loop (BLAS's call overhead dominates).
_SMALL_PRODUCT = 20000


@njit(**_JIT)
def mm(A, B):
    """A @ B for any 2-D operands, empty ones included."""
    p, q = A.shape
    s = B.shape[1]
    if p == 0 or s == 0 or q == 0:
        return np.zeros((p, s))
    if p * q * s > _SMALL_PRODUCT:
        return np.ascontiguousarray(A) @ np.ascontiguousarray(B)
    out = np.zeros((p, s))
    for i in range(p):
        for k in range(q):
            a = A[i, k]
            for j in range(s):
                out[i, j] += a * B[k, j]
    return out


@njit(**_JIT)
def mv_to(A, x, out):
    """out ← A x (A (p, q), x (q,), out (p,)); returns out."""
    for i in range(A.shape[0]):
        s = 0.0
        for j in range(A.shape[1]):
            s += A[i, j] * x[j]
        out[i] = s
    return out


@njit(**_JIT)
def mtv_to(A, x, out):
    """out ← Aᵀ x (A (p, q), x (p,), out (q,)); returns out."""
    for j in range(A.shape[1]):
        s = 0.0
        for i in range(A.shape[0]):
            s += A[i, j] * x[i]
        out[j] = s
    return out


@njit(**_JIT)
def mv(A, x):
    """A @ x for a 2-D A and a 1-D x, empty ones included."""
    return mv_to(A, x, np.empty(A.shape[0]))


@njit(**_JIT)
def mtv(A, x):
    """Aᵀ @ x for a 2-D A and a 1-D x."""
    return mtv_to(A, x, np.empty(A.shape[1]))


@njit(**_JIT)
def fro(A):
    s = 0.0
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            s += A[i, j] * A[i, j]
    return np.sqrt(s)


@njit(**_JIT)
def solve_lower(L, B):
    """L⁻¹ B for lower-triangular L (n, n) and B (n, p)."""
    n, p = B.shape
    X = np.empty((n, p))
    for j in range(p):
        for i in range(n):
            s = B[i, j]
            for k in range(i):
                s -= L[i, k] * X[k, j]
            X[i, j] = s / L[i, i]
    return X


@njit(**_JIT)
def solve_lower_t(L, B):
    """L⁻ᵀ B for lower-triangular L (n, n) and B (n, p)."""
    n, p = B.shape
    X = np.empty((n, p))
    for j in range(p):
        for i in range(n - 1, -1, -1):
            s = B[i, j]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, j]
            X[i, j] = s / L[i, i]
    return X


@njit(**_JIT)
def solve_lower_vec(L, b):
    n = b.shape[0]
    x = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(**_JIT)
def solve_lower_t_vec(L, b):
    n = b.shape[0]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(**_JIT)
def cholesky_lower(A):
    """Lower Cholesky factor of a symmetric positive definite A, and ok (False if not PD)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return L, False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return L, True


@njit(**_JIT)
def cholesky_solve(D, B):
    """D⁻¹ B for a symmetric positive definite D (r, r) and B (r, p): :func:`cholesky_lower`, then
    :func:`solve_lower` and :func:`solve_lower_t` (D must be PD; nothing is checked)."""
    L, _ = cholesky_lower(D)
    return solve_lower_t(L, solve_lower(L, B))


@njit(**_JIT)
def upper_inverse(R):
    """R⁻¹ of an upper-triangular R (b, b), and ok (False: exactly or numerically singular)."""
    b = R.shape[0]
    X = np.zeros((b, b))
    for i in range(b):
        if R[i, i] == 0.0:
            return X, False
    for j in range(b):
        X[j, j] = 1.0 / R[j, j]
        for i in range(j - 1, -1, -1):
            s = 0.0
            for k in range(i + 1, j + 1):
                s += R[i, k] * X[k, j]
            X[i, j] = -s / R[i, i]
    ok = fro(R) * fro(X) <= COND_MAX  # also False for NaN
    return X, ok


@njit(**_JIT)
def householder(X):
    """Householder QR of X (a, b), a ≥ b, in LAPACK's convention (dgeqr2/dlarfg):
    the reflectors below the diagonal of the returned copy, and their τ (b,)."""
    a, b = X.shape
    A = np.ascontiguousarray(X).copy()
    tau = np.zeros(b)
    for j in range(b):
        alpha = A[j, j]
        xnorm = 0.0
        for i in range(j + 1, a):
            xnorm += A[i, j] * A[i, j]
        if xnorm == 0.0:
            continue
        beta = -np.copysign(np.sqrt(alpha * alpha + xnorm), alpha)
        tau[j] = (beta - alpha) / beta
        scale = 1.0 / (alpha - beta)
        for i in range(j + 1, a):
            A[i, j] *= scale
        A[j, j] = beta
        for c in range(j + 1, b):
            s = A[j, c]
            for i in range(j + 1, a):
                s += A[i, j] * A[i, c]
            s *= tau[j]
            A[j, c] -= s
            for i in range(j + 1, a):
                A[i, c] -= s * A[i, j]
    return A, tau


@njit(**_JIT)
def apply_reflectors(A, tau, Q):
    """Q ← H₀ H₁ ⋯ H_{b−1} Q in place, with the reflectors of :func:`householder`."""
    a = A.shape[0]
    for j in range(tau.shape[0] - 1, -1, -1):
        t = tau[j]
        if t == 0.0:
            continue
        for c in range(Q.shape[1]):
            s = Q[j, c]
            for i in range(j + 1, a):
                s += A[i, j] * Q[i, c]
            s *= t
            Q[j, c] -= s
            for i in range(j + 1, a):
                Q[i, c] -= s * A[i, j]


@njit(**_JIT)
def qr_thin(X):
    """Thin QR of X (a, b), a ≥ b: Q (a, b) orthonormal, R (b, b) upper triangular."""
    a, b = X.shape
    A, tau = householder(X)
    R = np.zeros((b, b))
    for i in range(b):
        for j in range(i, b):
            R[i, j] = A[i, j]
    Q = np.zeros((a, b))
    for i in range(b):
        Q[i, i] = 1.0
    apply_reflectors(A, tau, Q)
    return Q, R


@njit(**_JIT)
def qr_factor(X):
    """X = Q R (thin), RᵀR = XᵀX, and R⁻¹: ``(Q (a, b), R (b, b), R_inv (b, b), ok)``."""
    a, b = X.shape
    if b == 0:
        return np.zeros((a, 0)), np.zeros((0, 0)), np.zeros((0, 0)), True
    if a < b:
        return np.zeros((a, b)), np.zeros((b, b)), np.zeros((b, b)), False
    Q, R = qr_thin(X)
    R_inv, ok = upper_inverse(R)
    return Q, R, R_inv, ok


@njit(**_JIT)
def polar(S):
    """Orthogonal polar factor U Wᵀ of a square S (0×0 allowed; 1×1: the sign)."""
    r = S.shape[0]
    if r == 0:
        return np.zeros((0, 0))
    if r == 1:
        out = np.ones((1, 1))
        if S[0, 0] < 0.0:
            out[0, 0] = -1.0
        return out
    U, _, Wt = np.linalg.svd(np.ascontiguousarray(S))
    return U @ Wt


@njit(**_JIT)
def spd_solve(A, b):
    """A⁻¹ b for a symmetric positive definite A (Cholesky; LU if A is not numerically PD)."""
    if b.shape[0] == 0:
        return np.zeros(0)
    L, ok = cholesky_lower(A)
    if not ok:
        return np.linalg.solve(np.ascontiguousarray(A), b)
    return solve_lower_t_vec(L, solve_lower_vec(L, b))


@njit(**_JIT)
def symmetrize_upper(M):
    """The symmetric matrix whose upper triangle is M's (``pin.crba`` fills only that one)."""
    n = M.shape[0]
    H = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            H[i, j] = M[i, j]
            H[j, i] = M[i, j]
    return H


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


@njit(cache=True, nogil=True)
def whiten(A, L):
    """A L⁻ᵀ (each row r ↦ L⁻¹ r by forward substitution)."""
    m, n = A.shape
    out = np.empty((m, n))
    for i in range(m):
        for j in range(n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[j, k] * out[i, k]
            out[i, j] = acc / L[j, j]
    return out


@njit(cache=True, nogil=True)
def svd(A, tiny):
    """:func:`svd_from` the identity (A's own columns)."""
    return svd_from(A, tiny, np.zeros((0, 0)), False)


@njit(cache=True, nogil=True)
def svd_from(A, tiny, V0, warm):
    """Thin SVD of a small matrix by one-sided (Hestenes) Jacobi rotations.

    Returns ``(ok, U, s, V)``: s (d,) the column norms of A V in descending order (the
    singular values, padded with ~0 when m < d), V (d, d) orthogonal with A V = U diag(s),
    and U (m, d) whose columns are normalised where s > 0 (zero columns elsewhere); ``ok``
    is False if the sweeps did not converge (the caller then falls back).

    A column whose norm falls below ``tiny`` · ‖A‖_F is numerically null: it is not
    rotated further (it is rounding noise; rotating against it would never converge),
    so its singular value is reported as at most about ``tiny`` · ‖A‖_F. The callers
    pass ``tiny`` a hundred times below their rank tolerance, so such a direction is
    always in the released null space. Otherwise a pair is rotated until its columns
    are orthogonal to m·ε relative.

    ``warm``: the rotations start from the orthogonal V0 (d, d) instead of the identity (the
    columns of A V0): with the previous control step's V, whose columns are nearly A's right
    singular vectors, one or two sweeps instead of about six. The result is an SVD of A
    just the same (to rounding; singular vectors up to sign, as above).

    For the sizes of a task level (a few rows, ≤ a few dozen columns) this is several
    times faster than LAPACK's gesdd, whose set-up dominates at this size, and it has
    high relative accuracy (Demmel & Veselić); the singular values agree with gesdd's to
    rounding, the singular vectors up to sign (and to a rotation inside a repeated
    singular value), which the cascade's results do not depend on.
    """
    m, d = A.shape
    if warm:
        W = mm(A, V0)
        V = V0.copy()
    else:
        W = A.copy()
        V = np.eye(d)
    total = 0.0
    for k in range(m):
        for i in range(d):
            total += A[k, i] * A[k, i]
    floor = tiny * tiny * total
    tol = max(m, 1) * 2.220446049250313e-16
    ok = False
    sq = np.empty(d)  # squared column norms: exact at the start of a sweep, updated by each rotation
    for _sweep in range(60):
        rotated = False
        for i in range(d):
            acc = 0.0
            for k in range(m):
                acc += W[k, i] * W[k, i]
            sq[i] = acc
        for i in range(d - 1):
            for j in range(i + 1, d):
                alpha = sq[i]
                beta = sq[j]
                if alpha <= floor or beta <= floor:
                    continue
                gamma = 0.0
                for k in range(m):
                    gamma += W[k, i] * W[k, j]
                if abs(gamma) <= tol * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = 1.0 / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                if zeta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(1.0 + t * t)
                sn = c * t
                sq[i] = alpha - t * gamma
                sq[j] = beta + t * gamma
                for k in range(m):
                    wi = W[k, i]
                    wj = W[k, j]
                    W[k, i] = c * wi - sn * wj
                    W[k, j] = sn * wi + c * wj
                for k in range(d):
                    vi = V[k, i]
                    vj = V[k, j]
                    V[k, i] = c * vi - sn * vj
                    V[k, j] = sn * vi + c * vj
        if not rotated:
            ok = True
            break
    norms = np.empty(d)
    for i in range(d):
        acc = 0.0
        for k in range(m):
            acc += W[k, i] * W[k, i]
        norms[i] = math.sqrt(acc)
    order = np.argsort(-norms, kind="mergesort")
    s = np.empty(d)
    U = np.zeros((m, d))
    Vs = np.empty((d, d))
    for jj in range(d):
        i = order[jj]
        s[jj] = norms[i]
        for k in range(d):
            Vs[k, jj] = V[k, i]
        if norms[i] > 0.0:
            for k in range(m):
                U[k, jj] = W[k, i] / norms[i]
    return ok, U, s, Vs


@njit(cache=True, nogil=True)
def svd_cached(A, tiny, cA, cU, cs, cV, meta):
    """:func:`svd` of A, reusing the last result when A is bit for bit the matrix it was computed
    for (the velocity and acceleration stacks and the self-motion level of one step whiten the
    same task rows), else started from the last V when A has its shape (the next control step's
    rows: :func:`svd_from`, warm): the buffers cA (p, n), cU (p, n), cs (n,), cV (n, n) and meta
    ``[valid, m, d]`` (int64) are owned by the caller. Matrices larger than the buffers are not
    cached. A hit returns the stored result; a miss an SVD of A (equal to the cold one's up to
    rounding and the signs of the singular vectors).
    """
    m, d = A.shape
    fits = m <= cA.shape[0] and d <= cA.shape[1]
    warm = False
    if fits and meta[0] == 1 and meta[1] == m and meta[2] == d:
        same = True
        for i in range(m):
            for j in range(d):
                if A[i, j] != cA[i, j]:
                    same = False
                    break
            if not same:
                break
        if same:
            return True, cU[:m, :d].copy(), cs[:d].copy(), cV[:d, :d].copy()
        warm = True
    ok, U, s, V = svd_from(A, tiny, cV[:d, :d], warm)
    if fits and ok:
        cA[:m, :d] = A
        cU[:m, :d] = U
        cs[:d] = s
        cV[:d, :d] = V
        meta[0], meta[1], meta[2] = 1, m, d
    return ok, U, s, V
