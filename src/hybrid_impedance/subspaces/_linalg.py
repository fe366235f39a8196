"""Small dense helpers shared by the subspace modules (private).

The factorisations and solves are the compiled ones of :mod:`hybrid_impedance.linalg` (the same
code the controllers' steps run); what is left here: the Cholesky factor with this package's
error signal, the symmetric part, and the full right singular vectors of LAPACK's gesdd, which
fix the orientation of a first null-space basis (``nullspace._any_null_basis``; every later basis
is aligned to the one before it).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from ..linalg import cholesky, eye

__all__ = ["SingularMatrix", "chol", "eye", "right_singular_vectors", "sym"]

_gesdd = lapack.dgesdd

CholFactor = tuple[np.ndarray, bool]


class SingularMatrix(Exception):
    """Internal signal: a factorisation met a (numerically) singular matrix."""


def sym(A: np.ndarray) -> np.ndarray:
    """Symmetric part of a square matrix (removes round-off asymmetry)."""
    return 0.5 * (A + A.T)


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


def right_singular_vectors(A: np.ndarray) -> np.ndarray:
    """All n right singular vectors of ``A`` (p×n, p ≥ 1) as the rows of Vᵀ (n×n)."""
    _, _, Vt, info = _gesdd(A, compute_uv=1, full_matrices=1)
    if info != 0:  # pragma: no cover - LAPACK convergence failure
        Vt = np.linalg.svd(A)[2]
    return Vt
