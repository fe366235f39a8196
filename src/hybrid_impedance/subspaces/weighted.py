r"""Weighted (and singularity-robust) pseudo-inverses, the induced task metric and damping.

With a joint-space metric W (symmetric positive definite, n×n) the minimum
W-norm solution of ẋ = J q̇ is q̇ = J⁺_W ẋ, and W induces the task-space metric M
(docs/theory.md §1; Oh, Chung & Youm, eqs. (2)–(4)):

.. math::
    J^+_W = W^{-1} J^T (J W^{-1} J^T + \lambda^2 I)^{-1}, \qquad
    M = (J W^{-1} J^T + \lambda^2 I)^{-1}.

W = H (the joint-space inertia) makes M the operational-space inertia Λ and the
decomposition dynamically consistent; W = I gives the Moore–Penrose inverse.
W enters only through its Cholesky factor L (W = L Lᵀ), held by a
:class:`Metric`, so a controller factors H once per control step and every
subspace computation of that step reuses the factor. Neither W⁻¹ nor
(J W⁻¹ Jᵀ)⁻¹ is ever formed by ``inv``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import linalg
from .._validation import as_matrix, positive
from ..errors import DimensionError, InvalidParameter
from . import kernels
from ._linalg import SingularMatrix, chol, eye, sym

__all__ = [
    "Metric",
    "WeightedPinv",
    "as_metric",
    "damping_from_sigma",
    "factor_metric",
    "identity_metric",
    "weighted_pinv",
    "weighted_sigma_min",
    "weighted_singular_values",
]


@dataclass(frozen=True, eq=False)
class Metric:
    r"""A joint-space metric W (n×n, symmetric positive definite) with its Cholesky factor.

    Build one with :func:`factor_metric` (from W), :meth:`from_cholesky` (from
    L with W = L Lᵀ, or from a ``scipy.linalg.cho_factor`` tuple such as
    ``RobotState.H_cho``) or :func:`identity_metric` (W = I, where every solve
    is free). One ``Metric`` per control step is shared by all subspace
    computations of that step.

    Attributes:
        W: (n, n) the metric itself (for W = H: kg·m², kg·m or kg per entry,
            depending on the joint types).
        L: (n, n) lower-triangular Cholesky factor, W = L Lᵀ; ``None`` for the
            identity metric.
    """

    W: np.ndarray
    L: np.ndarray | None

    @property
    def n(self) -> int:
        """Dimension of the joint space."""
        return int(self.W.shape[0])

    @property
    def is_identity(self) -> bool:
        """True for W = I (Moore–Penrose case): solves are skipped."""
        return self.L is None

    @classmethod
    def identity(cls, n: int) -> Metric:
        """The Euclidean metric W = I_n (n ≥ 0)."""
        if int(n) != n or n < 0:
            raise InvalidParameter("n", n, "an integer >= 0")
        return cls(W=np.eye(int(n)), L=None)

    @classmethod
    def from_cholesky(cls, L: object) -> Metric:
        """A metric from its lower Cholesky factor L (W = L Lᵀ) or a ``cho_factor`` tuple.

        Args:
            L: (n, n) lower-triangular with positive diagonal, or ``(c, lower)``
                as returned by ``scipy.linalg.cho_factor`` (whose unused
                triangle holds stale entries and is discarded here).

        Raises:
            DimensionError: not square.
            NonFiniteError: NaN or inf entries.
            InvalidParameter: not lower triangular, or a diagonal entry ≤ 0.
        """
        if isinstance(L, tuple) and len(L) == 2 and isinstance(L[1], (bool, np.bool_)):
            c = as_matrix("W_chol[0]", L[0], (None, None))
            if c.shape[0] != c.shape[1]:
                raise DimensionError("W_chol[0]", "(n, n)", c.shape)
            Lm = np.tril(c) if L[1] else np.triu(c).T
        else:
            Lm = as_matrix("W_chol", L, (None, None))
            if Lm.shape[0] != Lm.shape[1]:
                raise DimensionError("W_chol", "(n, n)", Lm.shape)
            if np.any(np.triu(Lm, 1) != 0.0):
                raise InvalidParameter(
                    "W_chol",
                    "a matrix with non-zero entries above its diagonal",
                    "the lower Cholesky factor L of W = L Lᵀ "
                    "(use factor_metric(W) to factor W itself)",
                )
        d = np.diag(Lm)
        if np.any(d <= 0.0):
            raise InvalidParameter(
                "W_chol", f"a factor with diagonal entry {d.min():.6g}", "a positive diagonal"
            )
        return cls(W=sym(Lm @ Lm.T), L=np.ascontiguousarray(Lm))

    def solve(self, B: np.ndarray) -> np.ndarray:
        r""":math:`W^{-1} B` by two triangular solves with L. ``B``: (n,) or (n, p)."""
        if self.L is None:
            return np.asarray(B, dtype=float)
        return self.solve_lower_t(self.solve_lower(B))

    def solve_lower(self, B: np.ndarray) -> np.ndarray:
        r""":math:`L^{-1} B`. ``B``: (n,) or (n, p) (:func:`hybrid_impedance.linalg.solve_lower`)."""
        B = np.asarray(B, dtype=float)
        if self.L is None:
            return B
        return linalg.solve_lower_vec(self.L, B) if B.ndim == 1 else linalg.solve_lower(self.L, B)

    def solve_lower_t(self, B: np.ndarray) -> np.ndarray:
        r""":math:`L^{-T} B`. ``B``: (n,) or (n, p) (:func:`hybrid_impedance.linalg.solve_lower_t`)."""
        B = np.asarray(B, dtype=float)
        if self.L is None:
            return B
        return linalg.solve_lower_t_vec(self.L, B) if B.ndim == 1 else linalg.solve_lower_t(self.L, B)

    def apply_lower(self, B: np.ndarray) -> np.ndarray:
        r""":math:`L B`. ``B``: (n,) or (n, p)."""
        if self.L is None:
            return np.asarray(B, dtype=float)
        return self.L @ B

    def apply_lower_t(self, B: np.ndarray) -> np.ndarray:
        r""":math:`L^T B`. ``B``: (n,) or (n, p)."""
        if self.L is None:
            return np.asarray(B, dtype=float)
        return self.L.T @ B

    def apply(self, B: np.ndarray) -> np.ndarray:
        r""":math:`W B`. ``B``: (n,) or (n, p)."""
        if self.L is None:
            return np.asarray(B, dtype=float)
        return self.W @ B


def factor_metric(W: object) -> Metric:
    r"""Factor a symmetric positive definite metric W = L Lᵀ once (docs/theory.md §1).

    Args:
        W: (n, n) symmetric positive definite, e.g. the joint-space inertia H
            [kg·m² for revolute joints]. Only its lower triangle is read after the
            symmetry check.

    Returns:
        The :class:`Metric` holding W and L.

    Raises:
        DimensionError: W is not square.
        NonFiniteError: W has NaN or inf entries.
        InvalidParameter: W is not symmetric or not positive definite.
    """
    Wm = as_matrix("W", W, (None, None))
    n = Wm.shape[0]
    if Wm.shape != (n, n):
        raise DimensionError("W", "(n, n)", Wm.shape)
    if n == 0:
        return Metric(W=Wm, L=Wm.copy())
    if np.abs(Wm - Wm.T).max() > 1e-10 * np.abs(Wm).max():
        raise InvalidParameter(
            "W", "a non-symmetric matrix", "a symmetric positive definite matrix"
        )
    try:
        L, _ = chol(Wm)
    except SingularMatrix as err:
        low = float(np.linalg.eigvalsh(sym(Wm)).min())
        raise InvalidParameter(
            "W", f"a matrix with smallest eigenvalue {low:.6g}", "a positive definite matrix"
        ) from err
    return Metric(W=sym(Wm), L=L)


def identity_metric(n: int) -> Metric:
    """The Euclidean metric W = I_n, for which the weighted inverse is Moore–Penrose."""
    return Metric.identity(n)


def as_metric(W_chol: object, n: int, *, name: str = "W_chol") -> Metric:
    """Coerce a metric argument to a :class:`Metric` of size n.

    Args:
        W_chol: a :class:`Metric`, the lower Cholesky factor L (n, n) of W, a
            ``scipy.linalg.cho_factor`` tuple, or ``None`` for W = I.
        n: the joint-space dimension it must have.
        name: the argument's name in error messages.

    Raises:
        DimensionError: the metric is not n×n.
        InvalidParameter: an array that is not a lower Cholesky factor.
    """
    if W_chol is None:
        return Metric.identity(n)
    metric = W_chol if isinstance(W_chol, Metric) else Metric.from_cholesky(W_chol)
    if metric.n != n:
        raise DimensionError(name, (n, n), (metric.n, metric.n))
    return metric


class WeightedPinv(NamedTuple):
    r"""Result of :func:`weighted_pinv`; unpacks as ``J_pinv, M = weighted_pinv(...)``.

    Attributes:
        J_pinv: (n, m) :math:`J^+_W`.
        M: (m, m) :math:`(J W^{-1} J^T + \lambda^2 I)^{-1}`, the induced task metric.
    """

    J_pinv: np.ndarray
    M: np.ndarray


class TaskMetric(NamedTuple):
    """What one factorisation of J W⁻¹ Jᵀ + λ² I yields (internal, reused downstream)."""

    J_pinv: np.ndarray  # (n, m) J⁺_W
    M: np.ndarray  # (m, m)
    M_inv: np.ndarray  # (m, m) J W⁻¹ Jᵀ + λ² I, formed directly
    W_inv_Jt: np.ndarray  # (n, m) W⁻¹ Jᵀ
    R: np.ndarray  # (m, m) upper, Rᵀ R = M⁻¹ (from QR, not from M⁻¹)
    R_inv: np.ndarray  # (m, m) R⁻¹, so M = R⁻¹ R⁻ᵀ


_NO_L = np.zeros((0, 0))  # the factor argument of a kernel under W = I (not read)


def task_metric(J: np.ndarray, metric: Metric, damping: float) -> TaskMetric:
    r"""Core of :func:`weighted_pinv` on validated input (no checks: hot path).

    With :math:`A = J L^{-T}` (so that :math:`J W^{-1} J^T = A A^T`),
    :math:`J^+_W = L^{-T} A^+_\lambda` and :math:`W^{-1}J^T = L^{-T} A^T`; the
    factor of :math:`A A^T + \lambda^2 I` comes from a QR of
    :math:`[A^T; \lambda I]` (:func:`~hybrid_impedance.subspaces.kernels.task_factor`, the compiled steps' own).

    Raises:
        InvalidParameter: ``damping == 0`` and J W⁻¹ Jᵀ is singular.
    """
    m = J.shape[0]
    ident = metric.L is None
    At, A_pinv, R, R_inv, ok = kernels.task_factor(np.asarray(J, dtype=float), _NO_L if ident else metric.L, ident,
                                                   float(damping))
    if not ok:
        raise InvalidParameter(
            "damping",
            damping,
            "> 0: J W⁻¹ Jᵀ is singular (J has rank < m), the undamped inverse does not exist",
        )
    both = metric.solve_lower_t(np.hstack([A_pinv, At]))
    M_inv = At.T @ At
    if damping > 0.0:
        M_inv = M_inv + damping**2 * eye(m)
    return TaskMetric(
        J_pinv=both[:, :m],
        M=sym(R_inv @ R_inv.T),
        M_inv=sym(M_inv),
        W_inv_Jt=both[:, m:],
        R=R,
        R_inv=R_inv,
    )


def weighted_pinv(J: object, W_chol: object = None, *, damping: float = 0.0) -> WeightedPinv:
    r"""Weighted, optionally damped, pseudo-inverse of J and the induced task metric.

    .. math::
        J^+_W = W^{-1} J^T (J W^{-1} J^T + \lambda^2 I)^{-1}, \qquad
        M = (J W^{-1} J^T + \lambda^2 I)^{-1}

    (docs/theory.md §1; Oh, Chung & Youm, eqs. (2), (4)). With λ = 0,
    J J⁺_W = I_m and P = I − J⁺_W J is a W-orthogonal (idempotent, not
    symmetric) projector onto the null space of J; with λ > 0 (singularity
    robust) the norm of :math:`L^T J^+_W` is at most 1/(2λ).

    Computed from the Cholesky factor L of W and a QR factorisation of
    :math:`[L^{-1} J^T; \lambda I]`, which is the Cholesky factor of M⁻¹ obtained
    without squaring the condition number of J; W⁻¹ and M are never inverted.

    Args:
        J: (m, n) task Jacobian (e.g. LOCAL_WORLD_ALIGNED; m/s per rad/s).
        W_chol: the metric: a :class:`Metric` (preferred: factor once per step),
            its lower Cholesky factor L (n, n), a ``scipy.linalg.cho_factor``
            tuple, or ``None`` for W = I.
        damping: λ ≥ 0, in the units of the singular values of J L⁻ᵀ; see
            :func:`damping_from_sigma`.

    Returns:
        :class:`WeightedPinv` ``(J_pinv (n, m), M (m, m))``.

    Raises:
        DimensionError: J is not 2-D or W's size is not n.
        InvalidParameter: ``damping < 0``, or ``damping == 0`` with J W⁻¹ Jᵀ singular.
    """
    Jm = as_matrix("J", J, (None, None))
    metric = as_metric(W_chol, Jm.shape[1])
    lam = positive("damping", damping, allow_zero=True)
    tm = task_metric(Jm, metric, lam)
    return WeightedPinv(tm.J_pinv, tm.M)


def weighted_singular_values(J: object, W_chol: object = None) -> np.ndarray:
    r"""Singular values of :math:`J L^{-T}` (W = L Lᵀ), in descending order.

    They are the singular values of J measured in the metric W: the square roots
    of the eigenvalues of J W⁻¹ Jᵀ = M⁻¹ (λ = 0). For W = I they are those of J.

    Args:
        J: (m, n) task Jacobian.
        W_chol: as in :func:`weighted_pinv`.

    Returns:
        (min(m, n),) singular values, descending.
    """
    Jm = as_matrix("J", J, (None, None))
    metric = as_metric(W_chol, Jm.shape[1])
    if Jm.size == 0:
        return np.zeros(0)
    return kernels.weighted_singular_values(np.ascontiguousarray(metric.solve_lower(Jm.T).T)).copy()


def weighted_sigma_min(J: object, W_chol: object = None) -> float:
    r"""Smallest singular value of :math:`J L^{-T}` (W = L Lᵀ); 0.0 when m > n.

    This is the distance to the nearest singularity in the metric W, the input of
    :func:`damping_from_sigma`.

    Args:
        J: (m, n) task Jacobian.
        W_chol: as in :func:`weighted_pinv`.
    """
    Jm = as_matrix("J", J, (None, None))
    metric = as_metric(W_chol, Jm.shape[1])
    if Jm.shape[0] > Jm.shape[1] or Jm.size == 0:
        return 0.0
    s = kernels.weighted_singular_values(np.ascontiguousarray(metric.solve_lower(Jm.T).T))
    if s.size == 0:
        return 0.0
    return float(s[-1])


def damping_from_sigma(sigma_min: float, *, threshold: float, lambda_max: float) -> float:
    r"""Damping factor λ raised only near a singularity (Nakamura; Maciejewski & Klein).

    .. math::
        \lambda^2 = \begin{cases}
            \lambda_{max}^2 \left(1 - (\sigma/\sigma_0)^2\right) & \sigma < \sigma_0 \\
            0 & \sigma \ge \sigma_0
        \end{cases}

    λ² is continuous and non-increasing in σ, equals λ_max² at σ = 0 and 0 for
    every σ ≥ σ₀, so far from singularities the inverse is exact
    (docs/theory.md §1).

    Args:
        sigma_min: σ ≥ 0, the smallest (weighted) singular value, e.g. from
            :func:`weighted_sigma_min`.
        threshold: σ₀ > 0, the singular value below which damping starts.
        lambda_max: λ_max ≥ 0, the damping at the singularity (same units as σ).

    Returns:
        λ (not λ²), ready for the ``damping=`` argument of :func:`weighted_pinv`.

    Raises:
        InvalidParameter: a negative or non-finite argument, or σ₀ = 0.
    """
    sigma = positive("sigma_min", sigma_min, allow_zero=True)
    s0 = positive("threshold", threshold)
    lam_max = positive("lambda_max", lambda_max, allow_zero=True)
    return float(kernels.damping_from_sigma(sigma, s0, lam_max))
