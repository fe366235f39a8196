"""Input checks used at the public boundary (never ``assert``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .errors import DimensionError, InvalidGain, InvalidParameter, NonFiniteError

__all__ = ["all_finite", "as_gain", "as_matrix", "as_vector", "finite_vector", "finite_vectors", "positive",
           "state_vectors"]


def as_vector(name: str, value: object, size: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite float vector of shape ``(size,)``.

    Raises:
        DimensionError: the array is not 1-D of the expected size.
        NonFiniteError: it contains NaN or inf.
    """
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        raise DimensionError(name, (size,) if size is not None else "(n,)", arr.shape)
    if not all_finite(arr):
        raise NonFiniteError(name, f"{arr}")
    return arr


@njit(cache=True, nogil=True)
def finite_vector(x: np.ndarray) -> bool:
    """``np.isfinite(x).all()`` for a 1-D float array, without the temporary (compiled)."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def finite_matrix(x: np.ndarray) -> bool:
    """``np.isfinite(x).all()`` for a 2-D float array (compiled)."""
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not math.isfinite(x[i, j]):
                return False
    return True


@njit(cache=True, nogil=True)
def finite_vectors(x: np.ndarray, y: np.ndarray) -> bool:
    """``finite_vector(x) and finite_vector(y)`` in one call."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    for i in range(y.shape[0]):
        if not math.isfinite(y[i]):
            return False
    return True


_F64 = np.dtype(np.float64)


def state_vectors(q: object, v: object, nq: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """``(as_vector("q", q, nq), as_vector("v", v, nv))``, with one compiled check for float64
    vectors of the right sizes (the usual case).

    Raises:
        DimensionError, NonFiniteError: as :func:`as_vector`.
    """
    if (type(q) is np.ndarray and type(v) is np.ndarray and q.dtype is _F64 and v.dtype is _F64
            and q.shape == (nq,) and v.shape == (nv,) and finite_vectors(q, v)):
        return q, v
    return as_vector("q", q, nq), as_vector("v", v, nv)


#: Up to this many entries :func:`all_finite` sums a Python list (cheaper than a NumPy call).
_SMALL = 64


def all_finite(arr: np.ndarray) -> bool:
    """True when every entry of the float array is finite (one sum or dot product in the usual case)."""
    if arr.size <= _SMALL:
        s = sum((arr if arr.ndim == 1 else arr.ravel()).tolist())
    else:
        flat = arr.ravel()
        s = flat.dot(flat)
    if math.isfinite(s):
        return True
    return bool(np.isfinite(arr).all())  # the sum overflowed, or there is a NaN/inf


def as_matrix(name: str, value: object, shape: tuple[int | None, int | None]) -> np.ndarray:
    """Return ``value`` as a finite float matrix of ``shape`` (``None`` = any size)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or any(s is not None and s != g for s, g in zip(shape, arr.shape, strict=True)):
        raise DimensionError(name, shape, arr.shape)
    if not all_finite(arr):
        raise NonFiniteError(name)
    return arr


def as_gain(name: str, value: object, size: int, *, definite: bool = True) -> np.ndarray:
    """Return a gain as a symmetric ``(size, size)`` matrix.

    A scalar means ``value * I``, a vector a diagonal. The result must be
    positive definite (``definite=True``) or positive semi-definite.

    Raises:
        DimensionError, NonFiniteError, InvalidGain.
    """
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        mat = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape[0] != size:
            raise DimensionError(name, f"scalar, ({size},) or ({size}, {size})", arr.shape)
        mat = np.diag(arr)
    elif arr.ndim == 2 and arr.shape == (size, size):
        mat = arr.copy()
    else:
        raise DimensionError(name, f"scalar, ({size},) or ({size}, {size})", arr.shape)
    if not np.all(np.isfinite(mat)):
        raise NonFiniteError(name)
    if size == 0:
        return mat
    if not np.allclose(mat, mat.T, rtol=1e-10, atol=1e-12):
        raise InvalidGain(f"{name} must be symmetric, got {mat.tolist()}")
    low = float(np.linalg.eigvalsh(mat).min())
    if (definite and low <= 0.0) or (not definite and low < -1e-12):
        kind = "positive definite" if definite else "positive semi-definite"
        raise InvalidGain(f"{name} must be {kind}; its smallest eigenvalue is {low:.6g}")
    return mat


def positive(name: str, value: object, *, allow_zero: bool = False, upper: float | None = None) -> float:
    """Return ``value`` as a finite float > 0 (>= 0 with ``allow_zero``), <= ``upper``."""
    try:
        val = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise InvalidParameter(name, value, "a real number") from err
    ok = np.isfinite(val) and (val >= 0.0 if allow_zero else val > 0.0)
    if upper is not None:
        ok = ok and val <= upper
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        limit = f" and <= {upper}" if upper is not None else ""
        raise InvalidParameter(name, value, f"a finite number {bound}{limit}")
    return val
