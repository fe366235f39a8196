r"""Orthonormal null-space bases that stay continuous along a trajectory.

The ExHIC law (docs/theory.md §1, §3) needs a basis V(q) ∈ ℝ^{n×r} of the null
space of J and a basis N ∈ ℝ^{m×(m−k)} of the null space of E_F. Only the
subspaces are defined by J and E_F; *which* basis of them is used is a choice,
and the null-space coordinates x_N = J_N q̇ and motion coordinates r_P depend on
it. The choice must be continuous in time, otherwise ẋ_N and ṙ_P jump and the
drifts h_N, h_P are meaningless.

A basis read off an SVD (or QR) of J is not continuous: the singular vectors
of the null space are defined only up to sign (r = 1) or up to any rotation
inside the null space (r ≥ 2, all their singular values are 0), and LAPACK
resolves that freedom differently from one step to the next.

Here the basis is *transported* instead. At each step any orthonormal null
basis Q is computed (the complement of a Householder QR of Aᵀ; an SVD where that QR
cannot prove full rank), then rotated to the orthogonal R that brings it
closest to the previous basis (orthogonal Procrustes):

.. math::
    Q^T V_{prev} = U \Sigma W^T, \qquad R = U W^T, \qquad V = Q R
    = \arg\min_{V = Q R,\ R^T R = I} \lVert V - V_{prev} \rVert_F .

Equivalently V is the orthonormalised projection of V_prev onto the new null
space. The step is time-symmetric (V_prevᵀ V is symmetric positive definite) and
is the discrete form of parallel transport,

.. math::
    \dot V = -J^+ \dot J V, \qquad V^T \dot V = 0

(J⁺ Moore–Penrose): V does not rotate inside the null space, it only tilts with
it. A Procrustes sequence sampled at step Δt follows the continuous transport to
O(Δt²).

**Rank drops.** Where A loses rank (a task singularity: J's smallest singular
value σ_p → 0) its null space grows: the p-th right singular direction, the lost
task direction, joins it. Close to that point the exact null space of A is
ill-conditioned: a change δA of A turns it, inside the span of the null space and
the lost direction, by an angle of order ‖δA‖/σ_p, so that at an exact rank drop
one control step can swap V with the lost direction (an O(1) jump that the
drifts turn into a torque burst). Therefore the d right singular directions with
σ_i ≤ ``rank_tol`` · σ_1 (default :data:`RANK_TOL` = 10⁻³) are added to Q before
the Procrustes step, Q = [v_{p−d+1} … v_n] (n × (r + d)), and V is the
orthonormalised projection of V_prev onto that larger span, the basis in it
closest to V_prev. V then changes by O(Δt) through the rank drop instead of
jumping, at the price of ‖A V‖ ≤ ``rank_tol`` · σ_1 while the rank is lost (inside
the region where the task is damped anyway, docs/theory.md §1.3). With d = 0
(A of full rank to that tolerance, the normal case) the step is the plain
Procrustes step above, and A V = 0 exactly. The aligned step is compiled, one definition for
this module and the controllers' steps: :func:`~hybrid_impedance.subspaces.kernels.null_basis_aligned`.

The first basis (and the one after :meth:`NullSpaceBasis.reset`) is canonical,
independent of the SVD's arbitrary choices: a column-pivoted QR of Qᵀ picks the
r coordinate axes e_{p_1}, …, e_{p_r} that the null space contains best, and V is
the orthonormal null basis closest to them (Procrustes onto those axes). This is
the Löwdin-orthonormalised structured basis [−J₁⁻¹J₂; I_r] of docs/theory.md §1
for a well-conditioned partition of the columns (chosen by the pivoting), and
for an axis-aligned selection it returns the axes themselves (E_F = [0 1 0]
gives N = [e_x e_z]).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dgeqp3

from .._validation import as_matrix, positive
from ..errors import DimensionError, InvalidParameter
from ..linalg import polar
from . import kernels
from ._linalg import right_singular_vectors

#: Relative rank tolerance of the transport: right singular directions of A with
#: σ_i ≤ RANK_TOL · σ_1 count as lost rows, so that the basis keeps to its previous
#: value inside them (module docstring, "Rank drops").
RANK_TOL = 1e-3

__all__ = [
    "NullSpaceBasis",
    "canonical_null_space_basis",
    "compute_motion_basis",
    "compute_null_space_basis",
    "null_space_velocity_derivative",
]


def _any_null_basis(A: np.ndarray) -> np.ndarray:
    """An orthonormal basis (n, n − p) of the least-significant right singular directions of A.

    For full row rank A this is an orthonormal basis of its null space. For a rank
    deficient A it spans the n − p directions A amplifies least (the null space
    proper is larger then; the basis keeps its size so shapes never change).
    """
    p, n = A.shape
    r = n - p
    if r == 0:
        return np.zeros((n, 0))
    if p == 0:
        return np.eye(n)
    return right_singular_vectors(A)[p:].T


def _canonical(Q: np.ndarray) -> np.ndarray:
    """The basis of span(Q) closest to the coordinate axes it contains best (see module doc)."""
    n, r = Q.shape
    if r == 0:
        return Q
    if r == n:
        return np.eye(n)
    # LAPACK's column-pivoted QR of Qᵀ (the routine scipy.linalg.qr(pivoting=True) calls, without its
    # wrapper's ≈ 20 µs); its pivots (1-based) pick the axes
    _, piv, _, _, info = dgeqp3(Q.T)
    if info != 0:  # pragma: no cover - an illegal argument: never for a finite (r, n) array
        raise np.linalg.LinAlgError(f"dgeqp3 failed (info = {info})")
    axes = np.sort(piv[:r] - 1)
    return Q @ polar(Q[axes, :].T)


def _aligned(A: np.ndarray, previous: np.ndarray, rank_tol: float) -> np.ndarray:
    """The null basis of A closest to ``previous`` (orthogonal Procrustes, with the rank-drop search of
    the module docstring): :func:`~hybrid_impedance.subspaces.kernels.null_basis_aligned`, the compiled
    steps' own definition."""
    return kernels.null_basis_aligned(np.asarray(A, dtype=float), np.asarray(previous, dtype=float), float(rank_tol))


def _check_wide(name: str, A: object) -> np.ndarray:
    Am = as_matrix(name, A, (None, None))
    if Am.shape[0] > Am.shape[1]:
        raise DimensionError(name, f"(p, n) with p <= n = {Am.shape[1]}", Am.shape)
    return Am


def _check_previous(previous: object, n: int, r: int) -> np.ndarray | None:
    if previous is None:
        return None
    return as_matrix("previous", previous, (n, r))


def canonical_null_space_basis(A: object) -> np.ndarray:
    r"""Canonical orthonormal basis of the null space of A, independent of any SVD's choices.

    The first basis that :class:`NullSpaceBasis` returns (module docstring; docs/theory.md §1).

    Args:
        A: (p, n), p ≤ n: a Jacobian J (p = m) or force directions E_F (p = k).

    Returns:
        (n, n − p) orthonormal columns, A V = 0 (for full row rank A).

    Raises:
        DimensionError: A is not 2-D or has more rows than columns.
    """
    Am = _check_wide("A", A)
    return _canonical(_any_null_basis(Am))


def compute_null_space_basis(A: object, previous: object = None, *, rank_tol: float = RANK_TOL) -> np.ndarray:
    r"""Orthonormal null-space basis of A, aligned with ``previous`` by Procrustes.

    .. math::
        V = Q R, \quad R = U W^T \text{ from } Q^T V_{prev} = U \Sigma W^T

    with Q any orthonormal null basis (docs/theory.md §1). Without ``previous``
    the canonical basis (:func:`canonical_null_space_basis`) is returned.

    Args:
        A: (p, n), p ≤ n, full row rank (a Jacobian J, or E_F for the motion basis).
        previous: (n, n − p) the basis of the previous control step, or ``None``.
        rank_tol: relative rank tolerance ≥ 0 of the aligned step (module docstring,
            "Rank drops"): singular directions of A with σ_i ≤ rank_tol · σ_1 are
            searched too; 0 gives the plain Procrustes step.

    Returns:
        (n, n − p) V with VᵀV = I and A V = 0; (n, 0) when p = n, I_n when p = 0.
        After a rank drop (σ_p ≤ rank_tol · σ_1, with ``previous``)
        ‖A V‖ ≤ rank_tol · σ_1 instead.

    Raises:
        DimensionError: A has more rows than columns, or ``previous`` has the
            wrong shape.
    """
    Am = _check_wide("A", A)
    p, n = Am.shape
    prev = _check_previous(previous, n, n - p)
    tol = positive("rank_tol", rank_tol, allow_zero=True)
    if prev is None:
        return _canonical(_any_null_basis(Am))
    return _aligned(Am, prev, tol)


def compute_motion_basis(E_F: object, previous: object = None) -> np.ndarray:
    r"""Continuous orthonormal basis N of the motion directions, E_F N = 0 (docs/theory.md §2).

    The same Procrustes transport as for V, applied to the null space of E_F, so
    that N evolves by :math:`\dot N = -E_F^+ \dot E_F N` (E_F⁺ Moore–Penrose).

    Args:
        E_F: (k, m), 0 ≤ k ≤ m, full row rank: the force-controlled directions.
        previous: (m, m − k) the previous step's N, or ``None``.

    Returns:
        (m, m − k) N: I_m for k = 0 (free motion), (m, 0) for k = m.

    Raises:
        DimensionError: k > m, or ``previous`` has the wrong shape.
    """
    Em = as_matrix("E_F", E_F, (None, None))
    k, m = Em.shape
    if k > m:
        raise DimensionError("E_F", f"(k, m) with k <= m = {m}", Em.shape)
    prev = _check_previous(previous, m, m - k)
    return _canonical(_any_null_basis(Em)) if prev is None else _aligned(Em, prev, 0.0)


class NullSpaceBasis:
    r"""Stateful, continuous orthonormal basis of the null space of a matrix.

    Holds the previous step's basis and aligns each new one to it by orthogonal
    Procrustes (module docstring; docs/theory.md §1): the discrete parallel
    transport :math:`\dot V = -J^+ \dot J V`. One instance per basis: one for V
    (null space of J, n×r) and one for N (null space of E_F, m×(m−k)).

    When the shape of the null space changes (a contact is made or lost, so k
    changes) there is nothing to align with: the canonical basis is taken again,
    as after :meth:`reset`. When A loses rank (a singularity of the task) the
    basis is searched in the null space plus the lost directions, σ_i ≤
    ``rank_tol`` · σ_1, so that it stays continuous through the rank drop instead
    of swapping with the lost direction (module docstring, "Rank drops").

    Args:
        name: name of the matrix in error messages (``"J"`` or ``"E_F"``).
        rank_tol: relative rank tolerance ≥ 0 [-]; 0 gives the plain Procrustes
            transport (exact null space at every step).

    Example:
        >>> basis = NullSpaceBasis()
        >>> V = basis.compute(J)        # every control step
        >>> basis.reset()               # after a discontinuity (new trajectory)
    """

    def __init__(self, name: str = "J", *, rank_tol: float = RANK_TOL):
        self.name = str(name)
        self.rank_tol = positive("rank_tol", rank_tol, allow_zero=True)
        self._V: np.ndarray | None = None

    @property
    def basis(self) -> np.ndarray | None:
        """The last basis returned by :meth:`compute` (``None`` before the first call)."""
        return self._V

    def reset(self) -> None:
        """Forget the previous basis: the next :meth:`compute` returns the canonical one."""
        self._V = None

    def advance(self, V: np.ndarray) -> None:
        """Take V (n, r) as this step's basis: for a compiled step that aligned the last basis itself
        (:func:`~hybrid_impedance.subspaces.kernels.null_basis_aligned`, trusted; not checked)."""
        self._V = V

    def compute(self, A: object) -> np.ndarray:
        r"""The null-space basis at this step, continuous with the previous one.

        Args:
            A: (p, n), p ≤ n: J (m, n) or E_F (k, m).

        Returns:
            (n, n − p) orthonormal V, A V = 0 (‖A V‖ ≤ rank_tol · σ₁(A) after a
            rank drop, see the class docstring). The returned array is owned by the
            caller (the object keeps its own reference; do not modify it in place).

        Raises:
            DimensionError: A has more rows than columns.
        """
        Am = _check_wide(self.name, A)
        p, n = Am.shape
        prev = self._V
        if prev is None or prev.shape != (n, n - p):
            V = _canonical(_any_null_basis(Am))
        else:
            V = _aligned(Am, prev, self.rank_tol)
        self._V = V
        return V

    def __repr__(self) -> str:
        shape = None if self._V is None else self._V.shape
        return f"NullSpaceBasis(name={self.name!r}, basis shape={shape})"


def null_space_velocity_derivative(
    J: object, Jdot: object, V: object, *, damping: float = 0.0
) -> np.ndarray:
    r"""Parallel-transport derivative of a null-space basis, :math:`\dot V = -J^+ \dot J V`.

    Differentiating J V = 0 gives :math:`J \dot V = -\dot J V`; the solution with
    :math:`V^T \dot V = 0` (no rotation inside the null space, the continuous limit
    of the Procrustes alignment of :class:`NullSpaceBasis`) is the minimum-norm
    one, with J⁺ the Moore–Penrose inverse (docs/theory.md §1, §4). The same
    function gives :math:`\dot N = -E_F^+ \dot E_F N` for the motion basis.

    J⁺ is applied through a QR factorisation of Jᵀ (no inverse); with
    ``damping`` = λ > 0 the damped :math:`J^T (J J^T + \lambda^2 I)^{-1}` is used.

    Args:
        J: (p, n) full row rank (J, or E_F).
        Jdot: (p, n) its time derivative [units of J per s].
        V: (n, r) the current basis, J V = 0.
        damping: λ ≥ 0.

    Returns:
        (n, r) V̇ [1/s].

    Raises:
        DimensionError: inconsistent shapes.
        InvalidParameter: ``damping == 0`` and J is rank deficient.
    """
    Jm = as_matrix("J", J, (None, None))
    p, n = Jm.shape
    Jd = as_matrix("Jdot", Jdot, (p, n))
    Vm = as_matrix("V", V, (n, None))
    lam = positive("damping", damping, allow_zero=True)
    return transport_derivative(Jm, Jd, Vm, lam)


def transport_derivative(J: np.ndarray, Jdot: np.ndarray, V: np.ndarray, lam: float) -> np.ndarray:
    """Core of :func:`null_space_velocity_derivative` on validated input (hot path)."""
    if J.shape[0] == 0 or V.shape[1] == 0:
        return np.zeros(V.shape)
    V_dot, ok = kernels.transport_derivative(np.asarray(J, dtype=float), np.asarray(Jdot, dtype=float),
                                             np.asarray(V, dtype=float), float(lam))
    if not ok:
        raise InvalidParameter(
            "damping",
            lam,
            "> 0: the matrix is rank deficient, its Moore–Penrose inverse is ill-posed",
        )
    return V_dot
