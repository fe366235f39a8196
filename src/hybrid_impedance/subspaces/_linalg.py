"""Small dense kernels shared by the subspace modules (private).

Every kernel accepts empty operands (a 0-row Jacobian, a 0-dimensional null
space) and returns correctly shaped empty results, so that the non-redundant
case r = 0 and the free-motion case k = 0 need no special code upstream.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.linalg import lapack

from ..linalg import cholesky, eye

__all__ = [
    "SingularMatrix",
    "chol",
    "damped_right_inverse",
    "eye",
    "polar",
    "qr_factor",
    "qr_thin",
    "right_singular_vectors",
    "sym",
    "tri_solve",
]

# LAPACK is called directly: for the 1–9 dimensional matrices of a control step the
# scipy.linalg wrappers cost 5–10 times the factorisation itself.
_trtrs = lapack.dtrtrs
_geqrf, _orgqr, _gesdd = lapack.dgeqrf, lapack.dorgqr, lapack.dgesdd

#: A triangular factor whose Frobenius condition number exceeds this is treated
#: as singular (about 1e-2 / machine epsilon: far beyond any usable inverse).
_COND_MAX = 1e-2 / np.finfo(float).eps

CholFactor = tuple[np.ndarray, bool]


@lru_cache(maxsize=64)
def _upper_mask(b: int) -> np.ndarray:
    mask = np.triu(np.ones((b, b)))
    mask.flags.writeable = False
    return mask


def _fro(A: np.ndarray) -> float:
    flat = A.ravel(order="K")
    return float(np.sqrt(flat @ flat))


class SingularMatrix(Exception):
    """Internal signal: a factorisation met a (numerically) singular matrix."""


def sym(A: np.ndarray) -> np.ndarray:
    """Symmetric part of a square matrix (removes round-off asymmetry)."""
    return 0.5 * (A + A.T)


def _empty_result(rows: int, B: np.ndarray) -> np.ndarray:
    return np.zeros((rows, *np.shape(B)[1:]))


def chol(A: np.ndarray) -> CholFactor:
    """Cholesky factor of a symmetric positive definite ``A``: ``(L, True)``, A = L Lᵀ.

    The tuple has the layout of ``scipy.linalg.cho_factor(A, lower=True)`` (with a
    clean upper triangle).

    Raises:
        SingularMatrix: ``A`` is not numerically positive definite.
    """
    if A.shape[0] == 0:
        return (np.zeros((0, 0)), True)
    try:
        return (cholesky(A), True)
    except np.linalg.LinAlgError as exc:
        raise SingularMatrix(f"not positive definite ({exc})") from None


def tri_solve(T: np.ndarray, B: np.ndarray, *, lower: bool, trans: bool = False) -> np.ndarray:
    """Solve ``T X = B`` (or ``Tᵀ X = B``) for triangular ``T``; ``B`` (p,) or (p, q)."""
    p = T.shape[0]
    if p == 0 or np.size(B) == 0:
        return _empty_result(p, B)
    x, info = _trtrs(T, B, lower=int(lower), trans=int(trans))
    if info != 0:
        raise SingularMatrix(f"exactly singular triangular factor (LAPACK trtrs info = {info})")
    return x


def right_singular_vectors(A: np.ndarray) -> np.ndarray:
    """All n right singular vectors of ``A`` (p×n, p ≥ 1) as the rows of Vᵀ (n×n)."""
    _, _, Vt, info = _gesdd(A, compute_uv=1, full_matrices=1)
    if info != 0:  # pragma: no cover - LAPACK convergence failure
        Vt = np.linalg.svd(A)[2]
    return Vt


def qr_thin(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thin QR of a tall ``A`` (a×b, a ≥ b ≥ 1): Q (a×b) orthonormal, R (b×b) upper."""
    qr, tau, _, _ = _geqrf(A)
    R = qr[: A.shape[1]] * _upper_mask(A.shape[1])
    Q, _, _ = _orgqr(qr, tau)
    return Q, R


def qr_factor(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Square-root factor of a Gram matrix: X = Q R, so :math:`X^T X = R^T R`, and R⁻¹.

    The triangular R is the Cholesky factor of XᵀX (up to signs) obtained without
    forming XᵀX, so solves with XᵀX keep the accuracy of X instead of squaring
    its condition number.

    Args:
        X: (a, b), a ≥ b ≥ 0.

    Returns:
        ``(Q (a, b), R (b, b) upper, R_inv (b, b) upper)``.

    Raises:
        SingularMatrix: X does not have full column rank (numerically).
    """
    a, b = X.shape
    if b == 0:
        return np.zeros((a, 0)), np.zeros((0, 0)), np.zeros((0, 0))
    if a < b:
        raise SingularMatrix(f"{b} columns but only {a} rows: rank deficient")
    Q, R = qr_thin(X)
    R_inv = tri_solve(R, eye(b), lower=False)
    if not _fro(R) * _fro(R_inv) <= _COND_MAX:  # also catches NaN
        raise SingularMatrix("numerically rank deficient (triangular factor condition number)")
    return Q, R, R_inv


def polar(S: np.ndarray) -> np.ndarray:
    r"""Orthogonal polar factor :math:`U W^T` of ``S = U \Sigma W^T`` (square, may be 0×0).

    It is the orthogonal matrix closest to ``S`` in the Frobenius norm (the
    solution of the orthogonal Procrustes problem).
    """
    if S.shape[0] == 0:
        return np.zeros((0, 0))
    U, _, Wt, info = _gesdd(S)
    if info != 0:  # pragma: no cover - LAPACK convergence failure
        U, _, Wt = np.linalg.svd(S)
    return U @ Wt


def damped_right_inverse(A: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Damped right inverse of ``A`` (p×n) and the square-root factor of its Gram matrix.

    Returns ``(A_pinv, R, R_inv)`` with

    .. math::
        A^+_\lambda = A^T (A A^T + \lambda^2 I)^{-1}, \qquad
        R^T R = A A^T + \lambda^2 I \quad (R \text{ upper triangular}).

    Computed from the thin QR factorisation of the stacked matrix
    :math:`[A^T; \lambda I] = Q R` (:func:`qr_factor`), so that RᵀR is a Cholesky
    factorisation obtained *without* forming :math:`A A^T` (which would square the
    condition number: σ_min = 1e-6 would lose 12 digits), and
    :math:`A^+_\lambda = Q_{top} R^{-T}`.

    Raises:
        SingularMatrix: ``lam == 0`` and ``A`` does not have full row rank.
    """
    p, n = A.shape
    if p == 0:
        return np.zeros((n, 0)), np.zeros((0, 0)), np.zeros((0, 0))
    stacked = np.vstack([A.T, lam * eye(p)]) if lam > 0.0 else A.T
    Q, R, R_inv = qr_factor(stacked)
    return Q[:n] @ R_inv.T, R, R_inv
