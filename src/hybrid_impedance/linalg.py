r"""Small dense linear algebra in numba, shared by every compiled kernel of the library.

The bottom layer of the compiled core: the subspace, task, stack and controller
kernels (``subspaces.kernels``, ``tasks.kernels``, ``qp.kernels`` and the
controllers' steps) all take their products, the one Cholesky factorisation, the
triangular solves, the Householder QR, the polar factor, the Jacobi SVD and the
SO(3) logarithm from here, so each is written once. Every function but :func:`eye` is
``njit(cache=True)``, takes contiguous float64 arrays, accepts empty operands
where it says so, and checks nothing: the callers validate at the public boundary.
Failures are returned as flags (``ok``), not raised.

**Arenas.** A controller's compiled step allocates nothing once warm (docs/theory.md §11): every
function here that returns a new array takes an optional last argument ``ar``, an *arena*
(:func:`new_arena`): one float64 buffer whose first two entries hold the next free index and
the most that was ever asked of it. :func:`take` and :func:`take2` hand out views of it, bump
by bump (views that hold no reference to it, so passing them between kernels costs no reference
counting); the step that owns the arena rewinds it (:func:`arena_reset`) when it starts, so a
view lives until the owner's next step. Without an arena (``ar`` omitted or ``None``), or
when it is full, the functions allocate as NumPy does, with the same results.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit, types
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

__all__ = [
    "ARENA_HEAD",
    "COND_MAX",
    "apply_reflectors",
    "arena_reset",
    "carve",
    "carve1",
    "cholesky",
    "cholesky_lower",
    "eigh_jacobi",
    "eye",
    "fit_arena",
    "fro",
    "householder",
    "log3",
    "mm",
    "mtv",
    "mtv_to",
    "mv",
    "mv_to",
    "new_arena",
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
    "take",
    "take2",
    "upper_inverse",
    "whiten",
    "zeros",
    "zeros2",
]

#: A triangular factor whose Frobenius condition number exceeds this is singular (about
#: 1e-2 / machine epsilon: far beyond any usable inverse; :func:`upper_inverse`).
COND_MAX = 1e-2 / np.finfo(np.float64).eps

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

#: Entries at the head of an arena: [next free index, the largest end ever asked for].
ARENA_HEAD = 2


def new_arena(size: int = 0) -> np.ndarray:
    """An empty arena with room for ``size`` float64 entries (0: every :func:`take` allocates)."""
    ar = np.zeros(ARENA_HEAD + max(int(size), 0))
    ar[0] = ar[1] = ARENA_HEAD
    return ar


def cholesky(A: np.ndarray) -> np.ndarray:
    """The lower Cholesky factor L (n, n) of a symmetric positive definite A = L Lᵀ, for Python callers:
    :func:`cholesky_lower`, the library's one Cholesky factorisation (a zero upper triangle).

    Raises:
        numpy.linalg.LinAlgError: A is not numerically positive definite (or not finite).
    """
    L, ok = cholesky_lower(np.ascontiguousarray(A, dtype=np.float64))
    if not ok:
        raise np.linalg.LinAlgError("matrix is not positive definite (a non-positive pivot in its Cholesky factor)")
    return L


def fit_arena(ar: np.ndarray) -> np.ndarray:
    """``ar``, or a larger empty arena when its last use asked for more than it holds (then every
    :func:`take` beyond its end allocated; the next use does not)."""
    need = int(ar[1])
    return ar if need <= ar.shape[0] else new_arena(need + max(need // 2, 1024))  # room for rarer branches


@njit(**_JIT)
def arena_reset(ar):
    """Rewind the arena ``ar``: every view it handed out may be handed out again."""
    ar[0] = ARENA_HEAD


def _carve_codegen(ndim):
    """The code of :func:`carve` (ndim 2) and :func:`carve1` (ndim 1): a C-contiguous float64 view of
    ``ar[start:]`` of the given shape with a null meminfo."""
    ret = types.Array(types.float64, ndim, "C")

    def codegen(context, builder, sig, args):
        src = make_array(sig.args[0])(context, builder, args[0])
        start, *shape = (context.cast(builder, a, t, types.intp) for a, t in zip(args[1:], sig.args[1:], strict=True))
        item = context.get_constant(types.intp, 8)
        strides = [item] if ndim == 1 else [builder.mul(shape[1], item), item]
        view = make_array(ret)(context, builder)
        populate_array(view, data=builder.gep(src.data, [start]), shape=shape, strides=strides, itemsize=item,
                       meminfo=None)
        return view._getvalue()

    return ret, codegen


@intrinsic
def carve(typingctx, ar, start, m, n):
    """A C-contiguous (m, n) view of ``ar[start : start + m·n]`` (ar a contiguous float64 vector) that
    holds no reference to ``ar`` (a null meminfo, as ``numba.carray`` makes): passing it between
    kernels costs no reference counting. Valid while ``ar`` lives (the caller keeps it alive); nothing
    is checked. The arena's views (:func:`take2`) and the self-motion front records are made by it."""
    ret, codegen = _carve_codegen(2)
    return ret(ar, start, m, n), codegen


@intrinsic
def carve1(typingctx, ar, start, n):
    """:func:`carve` of shape (n,)."""
    ret, codegen = _carve_codegen(1)
    return ret(ar, start, n), codegen


@njit(**_JIT)
def _arena_bump(ar, n):
    """The start of n entries of the arena ``ar``, or −1 when it is full (then ar[1] records the need)."""
    p = int(ar[0])
    e = p + n
    if e > ar[1]:
        ar[1] = e
    if e > ar.shape[0]:
        return -1
    ar[0] = e
    return p


@njit(**_JIT)
def take(ar, n):
    """An uninitialised (n,) float64 array: a view of the arena ``ar`` (``None``, or full: a new array).
    ar[1] records the largest end asked for, so the owner can grow a full arena between steps.
    The view holds no reference to the arena (:func:`carve1`): it lives until the owner's next step,
    and a kernel returns one to Python only to a caller that keeps the arena."""
    if ar is None:
        return np.empty(n)
    p = _arena_bump(ar, n)
    if p < 0:
        return np.empty(n)
    return carve1(ar, p, n)


@njit(**_JIT)
def take2(ar, m, n):
    """An uninitialised (m, n) float64 array from the arena ``ar`` (as :func:`take`)."""
    if ar is None:
        return np.empty((m, n))
    p = _arena_bump(ar, m * n)
    if p < 0:
        return np.empty((m, n))
    return carve(ar, p, m, n)


@njit(**_JIT)
def zeros(ar, n):
    """:func:`take`, filled with zeros."""
    out = take(ar, n)
    out[:] = 0.0
    return out


@njit(**_JIT)
def zeros2(ar, m, n):
    """:func:`take2`, filled with zeros."""
    out = take2(ar, m, n)
    out[:] = 0.0
    return out


@lru_cache(maxsize=64)
def eye(p: int) -> np.ndarray:
    """A cached, read-only p×p identity (allocation is a visible cost at this size); plain NumPy."""
    I = np.eye(p)
    I.flags.writeable = False
    return I


@njit(**_JIT)
def sym(A, ar=None):
    """½ (A + Aᵀ) of a square A."""
    n = A.shape[0]
    out = take2(ar, n, n)
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (A[i, j] + A[j, i])
    return out


#: Below this many multiply–adds a product is a plain loop (BLAS's call overhead dominates).
_SMALL_PRODUCT = 20000


@njit(**_JIT)
def mm(A, B, ar=None):
    """A @ B for any 2-D operands, empty ones included (products above ``_SMALL_PRODUCT``
    multiply–adds go to BLAS and allocate)."""
    p, q = A.shape
    s = B.shape[1]
    if p == 0 or s == 0 or q == 0:
        return zeros2(ar, p, s)
    if p * q * s > _SMALL_PRODUCT:
        return np.ascontiguousarray(A) @ np.ascontiguousarray(B)
    # each entry summed over k in order from 0.0 in a register (a sum through ``out`` waits on a store and a
    # load per term), four columns at a time: the same roundings as Σ_k in order, 1.3–2.8× fewer cycles at 6×7 sizes
    out = take2(ar, p, s)
    for i in range(p):
        j = 0
        while j + 4 <= s:
            t0 = t1 = t2 = t3 = 0.0
            for k in range(q):
                a = A[i, k]
                t0 += a * B[k, j]
                t1 += a * B[k, j + 1]
                t2 += a * B[k, j + 2]
                t3 += a * B[k, j + 3]
            out[i, j], out[i, j + 1], out[i, j + 2], out[i, j + 3] = t0, t1, t2, t3
            j += 4
        while j < s:
            t = 0.0
            for k in range(q):
                t += A[i, k] * B[k, j]
            out[i, j] = t
            j += 1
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
def mv(A, x, ar=None):
    """A @ x for a 2-D A and a 1-D x, empty ones included."""
    return mv_to(A, x, take(ar, A.shape[0]))


@njit(**_JIT)
def mtv(A, x, ar=None):
    """Aᵀ @ x for a 2-D A and a 1-D x."""
    return mtv_to(A, x, take(ar, A.shape[1]))


@njit(**_JIT)
def fro(A):
    s = 0.0
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            s += A[i, j] * A[i, j]
    return np.sqrt(s)


@njit(**_JIT)
def solve_lower(L, B, ar=None):
    """L⁻¹ B for lower-triangular L (n, n) and B (n, p)."""
    n, p = B.shape
    X = take2(ar, n, p)
    for j in range(p):
        for i in range(n):
            s = B[i, j]
            for k in range(i):
                s -= L[i, k] * X[k, j]
            X[i, j] = s / L[i, i]
    return X


@njit(**_JIT)
def solve_lower_t(L, B, ar=None):
    """L⁻ᵀ B for lower-triangular L (n, n) and B (n, p)."""
    n, p = B.shape
    X = take2(ar, n, p)
    for j in range(p):
        for i in range(n - 1, -1, -1):
            s = B[i, j]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, j]
            X[i, j] = s / L[i, i]
    return X


@njit(**_JIT)
def solve_lower_vec(L, b, ar=None):
    """L⁻¹ b for lower-triangular L (n, n) and b (n,)."""
    n = b.shape[0]
    x = take(ar, n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(**_JIT)
def solve_lower_t_vec(L, b, ar=None):
    """L⁻ᵀ b for lower-triangular L (n, n) and b (n,)."""
    n = b.shape[0]
    x = take(ar, n)
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(**_JIT)
def cholesky_lower(A, ar=None):
    """Lower Cholesky factor of a symmetric positive definite A, and ok (False if not PD)."""
    n = A.shape[0]
    L = zeros2(ar, n, n)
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
def factor_product(L, ar=None):
    """W = L Lᵀ (n, n), symmetric, from a lower factor L (its lower triangle read): the metric a Cholesky factor
    stands for."""
    n = L.shape[0]
    W = take2(ar, n, n)
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(j + 1):
                s += L[i, k] * L[j, k]
            W[i, j] = s
            W[j, i] = s
    return W


@njit(**_JIT)
def upper_inverse(R, ar=None):
    """R⁻¹ of an upper-triangular R (b, b), and ok (False: exactly or numerically singular)."""
    b = R.shape[0]
    X = zeros2(ar, b, b)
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
def householder(X, ar=None):
    """Householder QR of X (a, b), a ≥ b, in LAPACK's convention (dgeqr2/dlarfg):
    the reflectors below the diagonal of the returned copy, and their τ (b,)."""
    a, b = X.shape
    A = take2(ar, a, b)
    A[:] = X
    tau = zeros(ar, b)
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
def qr_thin(X, ar=None):
    """Thin QR of X (a, b), a ≥ b: Q (a, b) orthonormal, R (b, b) upper triangular."""
    a, b = X.shape
    A, tau = householder(X, ar)
    R = zeros2(ar, b, b)
    for i in range(b):
        for j in range(i, b):
            R[i, j] = A[i, j]
    Q = zeros2(ar, a, b)
    for i in range(b):
        Q[i, i] = 1.0
    apply_reflectors(A, tau, Q)
    return Q, R


@njit(**_JIT)
def qr_factor(X, ar=None):
    """X = Q R (thin), RᵀR = XᵀX, and R⁻¹: ``(Q (a, b), R (b, b), R_inv (b, b), ok)``."""
    a, b = X.shape
    if b == 0:
        return zeros2(ar, a, 0), zeros2(ar, 0, 0), zeros2(ar, 0, 0), True
    if a < b:
        return zeros2(ar, a, b), zeros2(ar, b, b), zeros2(ar, b, b), False
    Q, R = qr_thin(X, ar)
    R_inv, ok = upper_inverse(R, ar)
    return Q, R, R_inv, ok


@njit(**_JIT)
def polar(S, ar=None):
    """Orthogonal polar factor U Vᵀ of a square S = U Σ Vᵀ (0×0 allowed; 1×1: the sign), from the
    Jacobi :func:`svd`; LAPACK's (which allocates) when S is numerically singular or the sweeps fail."""
    r = S.shape[0]
    if r == 0:
        return zeros2(ar, 0, 0)
    if r == 1:
        out = take2(ar, 1, 1)
        out[0, 0] = -1.0 if S[0, 0] < 0.0 else 1.0
        return out
    ok, U, s, V = svd(S, 1e-14, ar)
    if ok and s[r - 1] > 1e-8 * s[0]:
        return mm(U, V.T, ar)
    U, _, Wt = np.linalg.svd(np.ascontiguousarray(S))
    return U @ Wt


@njit(**_JIT)
def eigh_jacobi(S, ar=None):
    """Eigen-decomposition of a small symmetric S (n, n) by cyclic Jacobi rotations: ``(w (n,), U (n, n),
    ok)`` with S = U diag(w) Uᵀ, U orthogonal, w in no particular order; ok False if the sweeps did
    not converge."""
    n = S.shape[0]
    A = take2(ar, n, n)
    A[:] = S
    U = zeros2(ar, n, n)
    for i in range(n):
        U[i, i] = 1.0
    ok = False
    for _sweep in range(60):
        off = 0.0
        total = 0.0
        for i in range(n):
            total += A[i, i] * A[i, i]
            for j in range(i + 1, n):
                off += A[i, j] * A[i, j]
        if off <= 1e-32 * (total + 2.0 * off):
            ok = True
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # A ← A J, then Jᵀ A (J the rotation in the (p, q) plane)
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(n):
                    ukp, ukq = U[k, p], U[k, q]
                    U[k, p] = c * ukp - s * ukq
                    U[k, q] = s * ukp + c * ukq
    w = take(ar, n)
    for i in range(n):
        w[i] = A[i, i]
    return w, U, ok


@njit(**_JIT)
def spd_solve(A, b, ar=None):
    """A⁻¹ b for a symmetric positive definite A (Cholesky; LU, which allocates, if A is not
    numerically PD)."""
    if b.shape[0] == 0:
        return zeros(ar, 0)
    L, ok = cholesky_lower(A, ar)
    if not ok:
        return np.linalg.solve(np.ascontiguousarray(A), b)
    return solve_lower_t_vec(L, solve_lower_vec(L, b, ar), ar)


@njit(**_JIT)
def symmetrize_upper(M, ar=None):
    """The symmetric matrix whose upper triangle is M's (``pin.crba`` fills only that one)."""
    n = M.shape[0]
    H = take2(ar, n, n)
    for i in range(n):
        for j in range(i, n):
            H[i, j] = M[i, j]
            H[j, i] = M[i, j]
    return H


@njit(**_JIT)
def log3(R, ar=None):
    r"""SO(3) logarithm ω (3,) with exp([ω]×) = R, ``|ω| ≤ π`` (as ``pinocchio.log3``)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = min(max(0.5 * (tr - 1.0), -1.0), 1.0)
    theta = np.arccos(c)
    w = take(ar, 3)
    w[0] = R[2, 1] - R[1, 2]
    w[1] = R[0, 2] - R[2, 0]
    w[2] = R[1, 0] - R[0, 1]
    if theta < 1e-4:  # Taylor expansion of θ / (2 sin θ)
        scale = 0.5 + theta * theta / 12.0
    elif theta > np.pi - 1e-3:  # axis from the symmetric part, sign from the skew part
        for i in range(3):
            a = np.sqrt(max((R[i, i] - c) / (1.0 - c), 0.0))
            w[i] = -a if w[i] < 0.0 else a
        # fix the relative signs with the off-diagonal sums R_ij + R_ji = 2(1 − c) a_i a_j
        i0 = 0
        for i in range(3):
            if w[i] * w[i] > w[i0] * w[i0]:
                i0 = i
        for j in range(3):
            if j != i0:
                sgn = R[i0, j] + R[j, i0]
                a = abs(w[j])
                w[j] = a if sgn * w[i0] >= 0.0 else -a
        scale = theta
    else:
        scale = theta / (2.0 * np.sin(theta))
    for i in range(3):
        w[i] *= scale
    return w


@njit(cache=True, nogil=True)
def whiten(A, L, ar=None):
    """A L⁻ᵀ (each row r ↦ L⁻¹ r by forward substitution)."""
    m, n = A.shape
    out = take2(ar, m, n)
    for i in range(m):
        for j in range(n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[j, k] * out[i, k]
            out[i, j] = acc / L[j, j]
    return out


@njit(cache=True, nogil=True)
def svd(A, tiny, ar=None):
    """:func:`svd_from` the identity (A's own columns)."""
    return svd_from(A, tiny, zeros2(ar, 0, 0), False, ar)


@njit(cache=True, nogil=True)
def svd_from(A, tiny, V0, warm, ar=None):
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
        W = mm(A, V0, ar)
        V = take2(ar, d, d)
        V[:] = V0
    else:
        W = take2(ar, m, d)
        W[:] = A
        V = zeros2(ar, d, d)
        for i in range(d):
            V[i, i] = 1.0
    total = 0.0
    for k in range(m):
        for i in range(d):
            total += A[k, i] * A[k, i]
    floor = tiny * tiny * total
    tol = max(m, 1) * 2.220446049250313e-16
    ok = False
    sq = take(ar, d)  # squared column norms: exact at the start of a sweep, updated by each rotation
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
    norms = take(ar, d)
    for i in range(d):
        acc = 0.0
        for k in range(m):
            acc += W[k, i] * W[k, i]
        norms[i] = math.sqrt(acc)
    order = take(ar, d)  # a stable sort of the columns by decreasing norm (argsort(-norms, "mergesort"))
    for i in range(d):
        j = i
        while j > 0 and -norms[int(order[j - 1])] > -norms[i]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    s = take(ar, d)
    U = zeros2(ar, m, d)
    Vs = take2(ar, d, d)
    for jj in range(d):
        i = int(order[jj])
        s[jj] = norms[i]
        for k in range(d):
            Vs[k, jj] = V[k, i]
        if norms[i] > 0.0:
            for k in range(m):
                U[k, jj] = W[k, i] / norms[i]
    return ok, U, s, Vs


@njit(cache=True, nogil=True)
def svd_cached(A, tiny, cA, cU, cs, cV, meta, ar=None):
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
            U = take2(ar, m, d)
            s = take(ar, d)
            V = take2(ar, d, d)
            U[:] = cU[:m, :d]
            s[:] = cs[:d]
            V[:] = cV[:d, :d]
            return True, U, s, V
        warm = True
    ok, U, s, V = svd_from(A, tiny, cV[:d, :d], warm, ar)
    if fits and ok:
        cA[:m, :d] = A
        cU[:m, :d] = U
        cs[:d] = s
        cV[:d, :d] = V
        meta[0], meta[1], meta[2] = 1, m, d
    return ok, U, s, V
