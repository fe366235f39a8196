r"""The extended task space: motion, force and null-space coordinates of the joint velocity.

docs/theory.md §1–§3 (Oh, Chung & Youm, eqs. (6)–(7), (13)–(14), (19)–(21)):

.. math::
    \dot x_E = \begin{bmatrix} \dot r_P \\ \dot r_F \\ \dot x_N \end{bmatrix}
    = J_E \dot q, \qquad
    J_E = \begin{bmatrix} E_P J \\ E_F J \\ J_N \end{bmatrix}, \qquad
    J_E^{-1} = [\, J^+_W N ,\ J^+_W E_F^\# ,\ V \,],

with :math:`J_N = (V^T W V)^{-1} V^T W`, :math:`E_P = (N^T M N)^{-1} N^T M` and
:math:`E_F^\# = M^{-1} E_F^T (E_F M^{-1} E_F^T)^{-1}`. For W = H the extended
inertia :math:`\Lambda_E = J_E^{-T} H J_E^{-1}` is block diagonal (inertial
decoupling); for any other W (e.g. W = I) it is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._validation import as_matrix, positive
from ..errors import DimensionError, InvalidParameter, TaskDefinitionError
from ..status import ERR_DAMPING, ERR_FORCE, ERR_MOTION, ERR_NULL
from . import kernels
from ._linalg import sym
from .weighted import Metric, as_metric

#: The factor argument of the kernels for W = I (not read).
_NO_FACTOR = np.zeros((0, 0))

__all__ = ["ExtendedTaskSpace", "compute_extended_task_space"]


@dataclass(frozen=True, eq=False)
class ExtendedTaskSpace:
    r"""The extended-task-space decomposition at one (q, q̇) (docs/theory.md §1–§3).

    Sizes: n joints, m task dimensions, k force directions, r = n − m. Units:
    those of J (e.g. m/s per rad/s) and of W, H (kg·m² for revolute joints).

    Attributes:
        J_pinv: (n, m) :math:`J^+_W = W^{-1}J^T M`.
        M: (m, m) :math:`(J W^{-1} J^T + \lambda^2 I)^{-1}`; Λ (the operational
            space inertia) when W = H.
        M_inv: (m, m) :math:`J W^{-1} J^T + \lambda^2 I`, formed directly.
        V: (n, r) orthonormal null-space basis, J V = 0.
        J_N: (r, n) :math:`(V^T W V)^{-1} V^T W`, so that ẋ_N = J_N q̇.
        Lam_N: (r, r) null-space inertia :math:`V^T H V` (any W).
        N: (m, m − k) motion directions, E_F N = 0.
        E_P: (m − k, m) :math:`(N^T M N)^{-1} N^T M`, ṙ_P = E_P ẋ (evaluated as
            the equal :math:`N^+ (I - E_F^\# E_F)`).
        E_F: (k, m) force directions, ṙ_F = E_F ẋ.
        E_F_sharp: (m, k) :math:`E_F^\# = M^{-1}E_F^T(E_F M^{-1} E_F^T)^{-1}`.
        J_P: (m − k, n) :math:`E_P J`.
        J_F: (k, n) :math:`E_F J`.
        J_E: (n, n) :math:`[J_P; J_F; J_N]`.
        J_E_inv: (n, n) :math:`[J^+_W N,\ J^+_W E_F^\#,\ V]`; the exact inverse
            of J_E when λ = 0.
        Lam_P: (m − k, m − k) inertia seen by the motion equation.
        Lam_F: (k, k) inertia seen by the force equation.
        dynamically_consistent: True when W is H (same metric object, or equal
            matrices).
        damping: λ ≥ 0 used in M and J⁺_W.

    Convention for Lam_P, Lam_F, Lam_N. The controller needs, per block, the
    inertia that block's equation sees: the diagonal blocks of
    :math:`\Lambda_E = J_E^{-T} H J_E^{-1}`.

    * W = H (``dynamically_consistent``): the formulas of docs/theory.md §3,
      :math:`\Lambda_P = N^T M N`, :math:`\Lambda_F = (E_F M^{-1} E_F^T)^{-1}`,
      :math:`\Lambda_N = V^T H V`. With λ = 0 they are exactly the diagonal blocks
      of Λ_E and the off-diagonal blocks vanish. With λ > 0 they use the damped
      M: the singularity-robust substitutes, positive definite and bounded by
      1/λ² (the true blocks of the damped J_E_inv would vanish in the singular
      direction, making M_P = Λ_P uninvertible).
    * W ≠ H: the diagonal blocks of the true Λ_E,
      :math:`\Lambda_P = (J^+_W N)^T H (J^+_W N)`,
      :math:`\Lambda_F = (J^+_W E_F^\#)^T H (J^+_W E_F^\#)`, :math:`\Lambda_N = V^T H V`;
      Λ_E then has non-zero off-diagonal blocks (see :meth:`coupling`), which a
      block-wise controller ignores.

    E_P, E_F^# and J_N are always defined with the metric W (M is the W-induced
    task metric), as in the source.
    """

    J_pinv: np.ndarray
    M: np.ndarray
    M_inv: np.ndarray
    V: np.ndarray
    J_N: np.ndarray
    Lam_N: np.ndarray
    N: np.ndarray
    E_P: np.ndarray
    E_F: np.ndarray
    E_F_sharp: np.ndarray
    J_P: np.ndarray
    J_F: np.ndarray
    J_E: np.ndarray
    J_E_inv: np.ndarray
    Lam_P: np.ndarray
    Lam_F: np.ndarray
    dynamically_consistent: bool
    damping: float
    # Inputs and factors reused by compute_drifts (not part of the decomposition):
    # W⁻¹Jᵀ, W V, and the inverse triangular factors R⁻¹ of the Gram matrices,
    # (E_F M⁻¹ E_Fᵀ)⁻¹ = R_F_inv R_F_invᵀ, (NᵀN)⁻¹ = R_N_inv R_N_invᵀ and
    # (VᵀWV)⁻¹ = R_V_inv R_V_invᵀ.
    J: np.ndarray = field(repr=False)
    H: np.ndarray = field(repr=False)
    metric: Metric = field(repr=False)
    W_inv_Jt: np.ndarray = field(repr=False)
    WV: np.ndarray = field(repr=False)
    R_F_inv: np.ndarray = field(repr=False)
    R_N_inv: np.ndarray = field(repr=False)
    R_V_inv: np.ndarray = field(repr=False)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.J.shape[1])

    @property
    def m(self) -> int:
        """Task dimension."""
        return int(self.J.shape[0])

    @property
    def k(self) -> int:
        """Number of force-controlled directions."""
        return int(self.E_F.shape[0])

    @property
    def r(self) -> int:
        """Degree of redundancy n − m."""
        return int(self.V.shape[1])

    def extended_inertia(self) -> np.ndarray:
        r"""The full extended inertia :math:`\Lambda_E = J_E^{-T} H J_E^{-1}` (n×n).

        For tests and diagnostics: the control law only needs the diagonal blocks
        (Lam_P, Lam_F, Lam_N). Block order (m − k, k, r) as in ẋ_E.
        """
        return sym(self.J_E_inv.T @ (self.H @ self.J_E_inv))

    def coupling(self) -> float:
        r"""Relative size of the off-diagonal blocks of Λ_E (0 = inertially decoupled).

        .. math::
            c = \frac{\lVert \Lambda_E - \mathrm{blockdiag}(\Lambda_{PP}, \Lambda_{FF},
            \Lambda_{NN}) \rVert_F}{\lVert \Lambda_E \rVert_F}

        Round-off level (≈1e-14) for W = H and λ = 0; generically O(1e-1) for W = I.
        """
        Lam_E = self.extended_inertia()
        sizes = (self.m - self.k, self.k, self.r)
        ends = np.cumsum(sizes)
        off = Lam_E.copy()
        for start, end in zip(ends - np.asarray(sizes), ends, strict=True):
            off[start:end, start:end] = 0.0
        total = float(np.linalg.norm(Lam_E))
        return float(np.linalg.norm(off)) / total if total > 0.0 else 0.0


def compute_extended_task_space(
    J: object,
    metric: object,
    H: object,
    V: object,
    E_F: object,
    N: object,
    *,
    damping: float = 0.0,
) -> ExtendedTaskSpace:
    r"""Decompose the joint space into motion, force and null-space coordinates.

    docs/theory.md §1–§3 (Oh, Chung & Youm, eqs. (2)–(7), (13)–(14), (19)–(21)).
    Validates its input, then runs :func:`hybrid_impedance.subspaces.kernels.extended_task_space`
    (the one definition, which the compiled controller steps share). Every Gram matrix is
    factored by a QR of its square root, never formed and inverted: M⁻¹ = J W⁻¹ Jᵀ + λ²I from [L⁻¹Jᵀ; λI] (see
    :func:`~hybrid_impedance.subspaces.weighted.weighted_pinv`), E_F M⁻¹ E_Fᵀ from
    R E_Fᵀ (RᵀR = M⁻¹), Vᵀ W V from Lᵀ V, and NᵀN from N. E_P is evaluated as
    N⁺(I − E_F^# E_F), equal to (NᵀMN)⁻¹NᵀM but free of solves with M, so the
    identities hold to working accuracy even where M is huge (near a singularity
    of J). Only the outputs M and Λ_F, themselves inverses, are formed from the
    triangular factors.

    Preconditions (not checked, for speed): J V = 0 with V of full column rank
    (orthonormal and transported if the drifts are wanted: use
    :class:`~hybrid_impedance.subspaces.nullspace.NullSpaceBasis`), E_F N = 0
    with N of full column rank (same, :func:`compute_motion_basis`). Full row
    rank of E_F and J (when λ = 0) are checked by the factorisations.

    Args:
        J: (m, n), m ≤ n, the task Jacobian (world-aligned).
        metric: the metric W: a :class:`~hybrid_impedance.subspaces.weighted.Metric`
            (pass the factored H for the dynamically consistent decomposition), its
            lower Cholesky factor, a ``cho_factor`` tuple, or ``None`` for W = I.
        H: (n, n) joint-space inertia, a matrix or a ``Metric`` (when W = H pass
            the same ``Metric`` object as ``metric``).
        V: (n, n − m) null-space basis of J.
        E_F: (k, m), 0 ≤ k ≤ m, force directions (full row rank); (0, m) for
            free motion.
        N: (m, m − k) motion directions, E_F N = 0.
        damping: λ ≥ 0 for the singularity-robust J⁺_W and M.

    Returns:
        The :class:`ExtendedTaskSpace`; see it for the meaning of Lam_P, Lam_F,
        Lam_N when W ≠ H.

    Raises:
        DimensionError: any shape inconsistent with J (m, n) and E_F (k, m).
        InvalidParameter: ``damping < 0``, or λ = 0 with J W⁻¹ Jᵀ singular.
        TaskDefinitionError: E_F not of full row rank, or N or V not of full
            column rank.
    """
    Jm = as_matrix("J", J, (None, None))
    m, n = Jm.shape
    if m > n:
        raise DimensionError("J", f"(m, n) with m <= n = {n}", Jm.shape)
    met = as_metric(metric, n, name="metric")
    if isinstance(H, Metric):
        if H.n != n:
            raise DimensionError("H", (n, n), (H.n, H.n))
        Hm = H.W
        consistent = H is met or np.array_equal(Hm, met.W)
    else:
        Hm = as_matrix("H", H, (n, n))
        consistent = np.array_equal(Hm, met.W)
    Vm = as_matrix("V", V, (n, n - m))
    Em = as_matrix("E_F", E_F, (None, m))
    k = Em.shape[0]
    if k > m:
        raise DimensionError("E_F", f"(k, {m}) with k <= m = {m}", Em.shape)
    Nm = as_matrix("N", N, (m, m - k))
    lam = positive("damping", damping, allow_zero=True)

    c = np.ascontiguousarray
    ident = met.is_identity
    (status, J_pinv, M, M_inv, W_inv_Jt, J_N, WV, E_P, E_F_sharp, J_P, J_F, J_E, J_E_inv, Lam_P, Lam_F, Lam_N,
     _, _, R_F_inv, R_N_inv, R_V_inv) = kernels.extended_task_space(
        c(Jm, dtype=float), _NO_FACTOR if ident else c(met.L, dtype=float), c(met.W, dtype=float), ident,
        c(Hm, dtype=float), c(Vm, dtype=float), c(Em, dtype=float), c(Nm, dtype=float), lam, bool(consistent))
    if status == ERR_DAMPING:
        raise InvalidParameter("damping", damping,
                               "> 0: J W⁻¹ Jᵀ is singular (J has rank < m), the undamped inverse does not exist")
    if status == ERR_FORCE:
        raise TaskDefinitionError(f"E_F must have full row rank k = {k} (E_F M⁻¹ E_Fᵀ is singular)")
    if status == ERR_MOTION:
        raise TaskDefinitionError("N must have full column rank")
    if status == ERR_NULL:
        raise TaskDefinitionError("V must have full column rank (Vᵀ W V is singular)")

    return ExtendedTaskSpace(
        J_pinv=J_pinv,
        M=M,
        M_inv=M_inv,
        V=Vm,
        J_N=J_N,
        Lam_N=Lam_N,
        N=Nm,
        E_P=E_P,
        E_F=Em,
        E_F_sharp=E_F_sharp,
        J_P=J_P,
        J_F=J_F,
        J_E=J_E,
        J_E_inv=J_E_inv,
        Lam_P=Lam_P,
        Lam_F=Lam_F,
        dynamically_consistent=bool(consistent),
        damping=lam,
        J=Jm,
        H=Hm,
        metric=met,
        W_inv_Jt=W_inv_Jt,
        WV=WV,
        R_F_inv=R_F_inv,
        R_N_inv=R_N_inv,
        R_V_inv=R_V_inv,
    )
