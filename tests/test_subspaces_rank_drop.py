"""The transported null-space basis through an exact rank drop of A (nullspace.py, "Rank drops").

A(t) = [[1, 0, 0], [0, t, ε]] on t ∈ [−a, a]: its smallest singular value √(t² + ε²)
dips to ε ≈ 0 at t = 0, where the exact kernel (0, ε, −t)/‖·‖ turns by 180° (from ≈ e₃ through
e₂, the lost row direction, to ≈ −e₃) within |t| ≲ ε. A plain Procrustes transport follows that
swing (the basis swaps with the lost direction in a few steps); the transport with the rank
tolerance keeps to e₃ and changes by O(Δt).
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.subspaces import NullSpaceBasis, compute_null_space_basis
from hybrid_impedance.subspaces.nullspace import RANK_TOL

EPS = 1e-9  # the dip of the smallest singular value
TS = np.linspace(-0.01, 0.01, 2001)  # Δt = 1e-5


def A_of(t: float) -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0], [0.0, t, EPS]])


def transport(rank_tol: float) -> np.ndarray:
    basis = NullSpaceBasis(rank_tol=rank_tol)
    return np.array([basis.compute(A_of(t))[:, 0] for t in TS])


def test_rank_drop_without_tolerance_swaps_with_the_lost_direction():
    Vs = transport(0.0)
    steps = np.linalg.norm(np.diff(Vs, axis=0), axis=1)
    assert steps.max() > 0.5  # an O(1) jump in one step of Δt = 1e-5
    assert np.abs(Vs[:, 1]).max() > 0.99  # passes through e₂, the lost row direction


def test_rank_drop_with_tolerance_keeps_the_basis_continuous():
    Vs = transport(RANK_TOL)
    steps = np.linalg.norm(np.diff(Vs, axis=0), axis=1)
    # away from the dip V is the exact kernel, whose tilt per step is ≤ ε Δt / t² ≤ 1e-5
    assert steps.max() < 1e-3
    assert np.abs(Vs[:, 2]).min() > 1 - 1e-9  # stays ≈ e₃ (one sign throughout)
    assert np.all(Vs[:, 2] * Vs[0, 2] > 0)
    # A V = 0 where A has full rank to the tolerance, ‖A V‖ ≤ rank_tol σ₁ inside the dip
    AV = np.array([np.linalg.norm(A_of(t) @ v) for t, v in zip(TS, Vs, strict=True)])
    sig2 = np.hypot(TS, EPS)
    assert np.all(AV[sig2 > RANK_TOL] < 1e-12)
    assert AV.max() <= RANK_TOL * (1 + 1e-12)
    assert np.allclose(np.linalg.norm(Vs, axis=1), 1.0, atol=1e-14)


def test_rank_drop_function_matches_the_class_and_plain_step_is_exact():
    rng = np.random.default_rng(4)
    J = rng.standard_normal((4, 7))
    prev = compute_null_space_basis(J)
    J2 = J + 1e-3 * rng.standard_normal((4, 7))
    # full rank: the tolerance changes nothing
    np.testing.assert_allclose(compute_null_space_basis(J2, prev), compute_null_space_basis(J2, prev, rank_tol=0.0),
                               atol=1e-14)
    # a lost row (J3's last singular value 0): the function and the class agree
    U, s, Vt = np.linalg.svd(J2)
    J3 = (U * np.array([*s[:3], 0.0])) @ Vt[:4]
    basis = NullSpaceBasis()
    V2 = basis.compute(J2)
    V3 = basis.compute(J3)
    np.testing.assert_allclose(V3, compute_null_space_basis(J3, V2), atol=1e-12)
    # the lost direction Vt[3] is searched too: V3 is the basis of span(Vt[3:]) closest to V2,
    # nearer to V2 than the exact null basis of the plain step
    Q = Vt[3:].T
    Uq, _, Wq = np.linalg.svd(Q.T @ V2, full_matrices=False)
    np.testing.assert_allclose(V3, Q @ Uq @ Wq, atol=1e-12)
    plain = compute_null_space_basis(J3, V2, rank_tol=0.0)
    assert np.linalg.norm(V3 - V2) < np.linalg.norm(plain - V2)
    with pytest.raises(InvalidParameter, match="rank_tol"):
        NullSpaceBasis(rank_tol=-1.0)
