"""Tests of hybrid_impedance.subspaces: the (check) identities of docs/theory.md §1–§3,
continuity of the transported bases, finite-difference checks of the §4 drifts,
singularity-robust damping, and shape errors.

All data are random but seeded; hypothesis runs derandomised.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import cho_factor

from hybrid_impedance.errors import (
    DimensionError,
    InvalidParameter,
    NonFiniteError,
    TaskDefinitionError,
)
from hybrid_impedance.subspaces import (
    ExtendedTaskSpace,
    Metric,
    NullSpaceBasis,
    canonical_null_space_basis,
    compute_drifts,
    compute_extended_task_space,
    compute_motion_basis,
    compute_null_space_basis,
    damping_from_sigma,
    factor_metric,
    identity_metric,
    null_space_velocity_derivative,
    weighted_pinv,
    weighted_sigma_min,
    weighted_singular_values,
)

HYP = settings(max_examples=60, deadline=None, derandomize=True)


# -- random data ------------------------------------------------------------------


def random_orthogonal(rng: np.random.Generator, n: int) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((n, n)))
    return Q * np.sign(np.diag(R))


def random_spd(rng: np.random.Generator, n: int, cond: float = 10.0) -> np.ndarray:
    """SPD with eigenvalues log-spaced in [1, cond] (cond = 1e6: badly conditioned)."""
    Q = random_orthogonal(rng, n)
    ev = np.logspace(0.0, np.log10(cond), n)
    H = (Q * ev) @ Q.T
    return 0.5 * (H + H.T)


def random_jacobian(
    rng: np.random.Generator, m: int, n: int, sigmas: np.ndarray | None = None
) -> np.ndarray:
    """m×n with prescribed singular values (default: uniform in [0.5, 2])."""
    s = rng.uniform(0.5, 2.0, m) if sigmas is None else np.asarray(sigmas, dtype=float)
    U = random_orthogonal(rng, m)
    Vt = random_orthogonal(rng, n)
    return (U * s) @ Vt[:m]


def random_force_directions(rng: np.random.Generator, k: int, m: int) -> np.ndarray:
    """k×m full row rank, rows neither orthogonal nor normalised (as for a curved surface)."""
    if k == 0:
        return np.zeros((0, m))
    return random_jacobian(rng, k, m, rng.uniform(0.3, 3.0, k))


def metric_for(kind: str, H: np.ndarray) -> Metric:
    return factor_metric(H) if kind == "H" else identity_metric(H.shape[0])


def decompose(J, H, E_F, kind="H", damping=0.0) -> ExtendedTaskSpace:
    metric = metric_for(kind, H)
    V = compute_null_space_basis(J)
    N = compute_motion_basis(E_F)
    H_arg = metric if kind == "H" else H
    return compute_extended_task_space(J, metric, H_arg, V, E_F, N, damping=damping)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Relative difference ‖a − b‖ / max(‖b‖, 1)."""
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1.0))


dims = (
    st.integers(2, 9)
    .flatmap(lambda n: st.tuples(st.just(n), st.integers(1, n)))
    .flatmap(lambda nm: st.tuples(st.just(nm[0]), st.just(nm[1]), st.integers(0, nm[1])))
)
seeds = st.integers(0, 2**32 - 1)
kinds = st.sampled_from(["H", "I"])
conds = st.sampled_from([10.0, 1e6])


# -- §1 metric and weighted pseudo-inverse -----------------------------------------


@pytest.mark.parametrize("n", [1, 3, 7])
def test_metric_solve_matches_dense_solve(n):
    rng = np.random.default_rng(n)
    W = random_spd(rng, n, 1e4)
    B = rng.standard_normal((n, 3))
    metric = factor_metric(W)
    assert np.allclose(metric.solve(B), np.linalg.solve(W, B), rtol=1e-10, atol=1e-12)
    assert np.allclose(metric.L @ metric.L.T, W, rtol=1e-12, atol=1e-12)
    assert np.allclose(metric.apply(B), W @ B)
    assert np.allclose(metric.solve(B[:, 0]), np.linalg.solve(W, B[:, 0]), rtol=1e-10)
    eye = identity_metric(n)
    assert eye.is_identity and np.array_equal(eye.solve(B), B)


def test_metric_from_cho_factor_tuple_discards_the_stale_triangle():
    rng = np.random.default_rng(1)
    W = random_spd(rng, 5)
    c = cho_factor(W, lower=True)  # as RobotState.H_cho; its upper triangle holds W's entries
    metric = Metric.from_cholesky(c)
    assert np.allclose(metric.W, W, rtol=1e-12)
    J = random_jacobian(rng, 3, 5)
    assert np.allclose(weighted_pinv(J, c).J_pinv, weighted_pinv(J, metric).J_pinv)


def test_metric_rejects_bad_matrices():
    with pytest.raises(InvalidParameter, match="positive definite"):
        factor_metric(np.diag([1.0, -1.0]))
    with pytest.raises(InvalidParameter, match="symmetric"):
        factor_metric(np.array([[2.0, 1.0], [0.0, 2.0]]))
    with pytest.raises(InvalidParameter, match="lower Cholesky factor"):
        Metric.from_cholesky(np.array([[2.0, 1.0], [1.0, 2.0]]))
    with pytest.raises(NonFiniteError):
        factor_metric(np.array([[np.nan, 0.0], [0.0, 1.0]]))
    with pytest.raises(DimensionError, match=r"W: expected shape \(n, n\), got \(2, 3\)"):
        factor_metric(np.zeros((2, 3)))


@HYP
@given(dims=dims, seed=seeds, kind=kinds, cond=conds)
def test_weighted_pinv_identities(dims, seed, kind, cond):
    n, m, _ = dims
    rng = np.random.default_rng(seed)
    H = random_spd(rng, n, cond)
    J = random_jacobian(rng, m, n)
    metric = metric_for(kind, H)
    W = metric.W
    J_pinv, M = weighted_pinv(J, metric)
    # Reference with dense solves (only in the test).
    WiJt = np.linalg.solve(W, J.T)
    assert rel(M, np.linalg.inv(J @ WiJt)) < 1e-9
    assert rel(J_pinv, WiJt @ np.linalg.solve(J @ WiJt, np.eye(m))) < 1e-9
    # (check) J J⁺_W = I; P = I − J⁺_W J idempotent and W-orthogonal (W P = Pᵀ W).
    assert np.allclose(J @ J_pinv, np.eye(m), atol=1e-10)
    P = np.eye(n) - J_pinv @ J
    assert np.allclose(P @ P, P, atol=1e-9)
    assert np.allclose(W @ P, P.T @ W, atol=1e-9 * np.linalg.norm(W))
    # q̇ = J⁺_W ẋ + (I − J⁺_W J) q̇, and the range part is the minimum W-norm solution.
    v = rng.standard_normal(n)
    dq_min = J_pinv @ (J @ v)
    assert np.allclose(J @ dq_min, J @ v, atol=1e-10)
    assert dq_min @ W @ dq_min <= v @ W @ v * (1 + 1e-9)


def test_weighted_pinv_near_singularity_undamped_is_accurate_damped_is_bounded():
    rng = np.random.default_rng(7)
    n, m = 7, 6
    sigmas = np.array([2.0, 1.5, 1.0, 0.8, 0.5, 1e-6])
    J = random_jacobian(rng, m, n, sigmas)
    # QR-based factor of M⁻¹: J J⁺ = I despite cond(J W⁻¹ Jᵀ) = 4e12.
    J_pinv, _ = weighted_pinv(J)
    assert np.linalg.norm(J @ J_pinv - np.eye(m)) < 1e-8
    assert np.linalg.norm(J_pinv, 2) == pytest.approx(1e6, rel=1e-6)
    # Damped: ‖J⁺_λ‖ ≤ 1/(2λ) (W = I), and ‖Lᵀ J⁺_W,λ‖ ≤ 1/(2λ) for W = H.
    lam = damping_from_sigma(weighted_sigma_min(J), threshold=0.1, lambda_max=0.05)
    assert lam == pytest.approx(0.05, rel=1e-6)
    J_pinv_d, M_d = weighted_pinv(J, damping=lam)
    assert np.linalg.norm(J_pinv_d, 2) <= 1.0 / (2.0 * lam) * (1 + 1e-12)
    assert np.linalg.norm(M_d, 2) <= 1.0 / lam**2 * (1 + 1e-12)
    H = random_spd(rng, n, 1e3)
    metric = factor_metric(H)
    lam_H = damping_from_sigma(weighted_sigma_min(J, metric), threshold=0.1, lambda_max=0.05)
    J_pinv_H, _ = weighted_pinv(J, metric, damping=lam_H)
    assert np.linalg.norm(metric.L.T @ J_pinv_H, 2) <= 1.0 / (2.0 * lam_H) * (1 + 1e-12)
    # Damped form matches its definition W⁻¹Jᵀ(JW⁻¹Jᵀ + λ²I)⁻¹.
    WiJt = np.linalg.solve(H, J.T)
    ref = WiJt @ np.linalg.inv(J @ WiJt + lam_H**2 * np.eye(m))
    assert rel(J_pinv_H, ref) < 1e-10


def test_weighted_pinv_rank_deficient_needs_damping():
    rng = np.random.default_rng(3)
    J = random_jacobian(rng, 4, 6, [2.0, 1.0, 0.5, 0.0])
    with pytest.raises(InvalidParameter, match="damping"):
        weighted_pinv(J)
    J_pinv, M = weighted_pinv(J, damping=0.1)
    assert np.all(np.isfinite(J_pinv)) and np.linalg.norm(J_pinv, 2) <= 5.0 + 1e-9
    assert np.linalg.norm(M, 2) == pytest.approx(100.0, rel=1e-9)  # 1/λ² in the lost direction


def test_weighted_pinv_far_from_singularity_is_undamped():
    rng = np.random.default_rng(4)
    J = random_jacobian(rng, 3, 7)
    metric = factor_metric(random_spd(rng, 7, 1e2))
    sigma = weighted_sigma_min(J, metric)
    assert damping_from_sigma(sigma, threshold=0.5 * sigma, lambda_max=0.1) == 0.0


def test_damping_from_sigma_shape():
    kw = {"threshold": 0.2, "lambda_max": 0.1}
    assert damping_from_sigma(0.0, **kw) == pytest.approx(0.1)
    assert damping_from_sigma(0.2, **kw) == 0.0
    assert damping_from_sigma(5.0, **kw) == 0.0
    assert damping_from_sigma(0.1, **kw) == pytest.approx(0.1 * np.sqrt(0.75))
    lam2 = [damping_from_sigma(s, **kw) ** 2 for s in np.linspace(0.0, 0.3, 61)]
    assert np.all(np.diff(lam2) <= 1e-15)  # non-increasing
    assert max(abs(np.diff(lam2))) < 1e-3  # continuous (no jump at σ₀)
    with pytest.raises(InvalidParameter, match="threshold"):
        damping_from_sigma(0.1, threshold=0.0, lambda_max=0.1)
    with pytest.raises(InvalidParameter, match="sigma_min"):
        damping_from_sigma(-1.0, **kw)


def test_weighted_singular_values_are_those_of_J_L_invT():
    rng = np.random.default_rng(5)
    H = random_spd(rng, 6, 1e3)
    J = random_jacobian(rng, 4, 6)
    metric = factor_metric(H)
    ref = np.linalg.svd(J @ np.linalg.inv(metric.L).T, compute_uv=False)
    assert np.allclose(weighted_singular_values(J, metric), ref, rtol=1e-10)
    assert weighted_sigma_min(J, metric) == pytest.approx(ref[-1], rel=1e-10)
    assert weighted_sigma_min(J) == pytest.approx(np.linalg.svd(J, compute_uv=False)[-1])


# -- §1 null-space basis -----------------------------------------------------------


@HYP
@given(dims=dims, seed=seeds)
def test_null_space_basis_is_orthonormal_and_null(dims, seed):
    n, m, _ = dims
    rng = np.random.default_rng(seed)
    J = random_jacobian(rng, m, n)
    basis = NullSpaceBasis()
    V = basis.compute(J)
    assert V.shape == (n, n - m)
    assert np.allclose(J @ V, 0.0, atol=1e-12)
    assert np.allclose(V.T @ V, np.eye(n - m), atol=1e-12)
    # A second call at a nearby J stays close (alignment) and remains a valid basis.
    J2 = J + 1e-4 * rng.standard_normal((m, n))
    V2 = basis.compute(J2)
    assert np.allclose(J2 @ V2, 0.0, atol=1e-12)
    assert np.allclose(V2.T @ V2, np.eye(n - m), atol=1e-12)
    assert np.linalg.norm(V2 - V) < 1e-2


def test_canonical_basis_depends_only_on_the_null_space():
    rng = np.random.default_rng(11)
    J = random_jacobian(rng, 3, 7)
    T = rng.standard_normal((3, 3)) + 3 * np.eye(3)  # same null space, other SVD
    V1 = canonical_null_space_basis(J)
    V2 = canonical_null_space_basis(T @ J)
    assert np.allclose(V1, V2, atol=1e-12)
    basis = NullSpaceBasis()
    basis.compute(J)
    basis.compute(J + 0.3 * rng.standard_normal(J.shape))
    basis.reset()
    assert np.allclose(basis.compute(T @ J), V1, atol=1e-12)


@pytest.mark.parametrize("shape", [(3, 7), (6, 7), (1, 7), (2, 3), (5, 12)])
def test_canonical_basis_is_the_pivoted_qr_construction_bit_for_bit(shape):
    """The canonical basis (the axes chosen by LAPACK's column-pivoted QR of Qᵀ, then polar) equals the same
    construction through ``scipy.linalg.qr(pivoting=True)``, bit for bit, for full-rank and rank-deficient A."""
    from scipy.linalg import qr

    from hybrid_impedance.linalg import polar
    from hybrid_impedance.subspaces.nullspace import _any_null_basis

    rng = np.random.default_rng(40 + shape[0] * shape[1])
    for rank_deficient in (False, True):
        J = random_jacobian(rng, *shape)
        if rank_deficient and shape[0] > 1:
            J[-1] = J[0] * 0.5  # a repeated row
        Q = _any_null_basis(J)
        r = Q.shape[1]
        _, piv = qr(Q.T, mode="r", pivoting=True, check_finite=False)
        oracle = Q @ polar(Q[np.sort(piv[:r]), :].T)
        assert np.array_equal(canonical_null_space_basis(J), oracle)


def test_canonical_motion_basis_of_an_axis_aligned_selection_is_the_axes():
    N = compute_motion_basis(np.array([[0.0, 1.0, 0.0]]))  # force along y
    assert np.allclose(N, np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]), atol=1e-15)
    N6 = compute_motion_basis(np.eye(6)[[2, 5]])  # force along z and torque about z
    assert np.allclose(N6, np.eye(6)[:, [0, 1, 3, 4]], atol=1e-15)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_motion_basis_shapes_and_identities(k):
    rng = np.random.default_rng(20 + k)
    m = 3
    E_F = random_force_directions(rng, k, m)
    N = compute_motion_basis(E_F)
    assert N.shape == (m, m - k)
    assert np.allclose(E_F @ N, 0.0, atol=1e-13)
    assert np.allclose(N.T @ N, np.eye(m - k), atol=1e-13)
    if k == 0:
        assert np.array_equal(N, np.eye(m))  # free motion: N = I_m
    basis = NullSpaceBasis("E_F")
    assert basis.compute(E_F).shape == (m, m - k)


def _path(rng, m, n, scale=1.0):
    J0 = random_jacobian(rng, m, n)
    J1, J2 = scale * rng.standard_normal((2, m, n))
    return (lambda t: J0 + t * J1 + t * t * J2), (lambda t: J1 + 2.0 * t * J2)


@pytest.mark.parametrize(
    ("seed", "n", "m"), [(2, 7, 4), (3, 7, 5), (5, 9, 6), (7, 4, 3), (7, 7, 6)]
)
def test_transported_basis_is_continuous_where_the_svd_basis_jumps(seed, n, m):
    rng = np.random.default_rng(seed)
    J_of, Jdot_of = _path(rng, m, n, scale=0.5)
    dt = 1e-3
    ts = np.arange(0.0, 1.0 + dt / 2, dt)
    basis = NullSpaceBasis()
    Vs = np.array([basis.compute(J_of(t)) for t in ts])
    naive = np.array([np.linalg.svd(J_of(t))[2][m:].T for t in ts])
    steps = np.linalg.norm(np.diff(Vs, axis=0), axis=(1, 2))
    naive_steps = np.linalg.norm(np.diff(naive, axis=0), axis=(1, 2))
    Vdots = np.array(
        [
            null_space_velocity_derivative(J_of(t), Jdot_of(t), V)
            for t, V in zip(ts, Vs, strict=True)
        ]
    )
    speed = np.linalg.norm(Vdots, axis=(1, 2)).max()
    assert steps.max() <= 1.05 * speed * dt  # O(Δt): no jumps
    assert naive_steps.max() > 0.5  # the plain SVD basis flips or rotates on this path
    # (V_{k+1} − V_{k−1}) / 2Δt matches the parallel transport −J⁺ J̇ V.
    fd = (Vs[2:] - Vs[:-2]) / (2 * dt)
    err = np.linalg.norm(fd - Vdots[1:-1], axis=(1, 2)).max()
    assert err <= 1e-4 * speed
    # Discrete transport: V_kᵀ V_{k+1} symmetric (no rotation inside the null space).
    S = np.einsum("kij,kil->kjl", Vs[:-1], Vs[1:])
    assert np.abs(S - S.transpose(0, 2, 1)).max() < 1e-12


def test_null_space_velocity_derivative_properties():
    rng = np.random.default_rng(9)
    J = random_jacobian(rng, 4, 7)
    Jdot = rng.standard_normal((4, 7))
    V = compute_null_space_basis(J)
    Vdot = null_space_velocity_derivative(J, Jdot, V)
    assert np.allclose(J @ Vdot, -Jdot @ V, atol=1e-12)  # d/dt (J V) = 0
    assert np.allclose(V.T @ Vdot, 0.0, atol=1e-12)  # no rotation inside the null space
    assert null_space_velocity_derivative(np.eye(3), np.ones((3, 3)), np.zeros((3, 0))).shape == (
        3,
        0,
    )


def test_null_space_basis_restarts_when_the_dimension_changes():
    basis = NullSpaceBasis("E_F")
    assert basis.compute(np.zeros((0, 3))).shape == (3, 3)
    N = basis.compute(np.array([[0.0, 0.0, 1.0]]))  # contact made: k 0 → 1
    assert np.allclose(N, np.eye(3)[:, :2], atol=1e-15)
    assert basis.basis is N
    assert "E_F" in repr(basis)


# -- §2–§3 extended task space -----------------------------------------------------


def _check_extended(ets: ExtendedTaskSpace, J, H, E_F, rng):
    n, m, k = J.shape[1], J.shape[0], E_F.shape[0]
    r = n - m
    V, N = ets.V, ets.N
    I_n = np.eye(n)
    # §1
    assert np.allclose(J @ V, 0.0, atol=1e-11)
    assert np.allclose(V.T @ V, np.eye(r), atol=1e-12)
    assert np.allclose(ets.J_N @ V, np.eye(r), atol=1e-9)
    assert np.allclose(ets.J_N @ ets.J_pinv, 0.0, atol=1e-9 * max(1, np.abs(ets.J_pinv).max()))
    assert np.allclose(J @ ets.J_pinv, np.eye(m), atol=1e-10)
    qd = rng.standard_normal(n)
    assert np.allclose(ets.J_pinv @ (J @ qd) + V @ (ets.J_N @ qd), qd, atol=1e-9)
    P = I_n - ets.J_pinv @ J
    assert np.allclose(P @ P, P, atol=1e-9)
    # §2
    assert np.allclose(E_F @ N, 0.0, atol=1e-12)
    assert np.allclose(ets.E_P @ N, np.eye(m - k), atol=1e-9)
    assert np.allclose(ets.E_F @ ets.E_F_sharp, np.eye(k), atol=1e-9)
    assert np.allclose(ets.E_P @ ets.E_F_sharp, 0.0, atol=1e-9)
    assert np.allclose(N @ ets.E_P + ets.E_F_sharp @ E_F, np.eye(m), atol=1e-9)
    # Force parameters: F = E_Pᵀ λ_P + E_Fᵀ λ_F with λ_P = Nᵀ F, λ_F = (E_F^#)ᵀ F.
    F = rng.standard_normal(m)
    assert np.allclose(ets.E_P.T @ (N.T @ F) + E_F.T @ (ets.E_F_sharp.T @ F), F, atol=1e-9)
    # §3: J_E J_E⁻¹ = I and the shapes of the blocks.
    scale = np.linalg.norm(ets.J_E, 2) * np.linalg.norm(ets.J_E_inv, 2)
    assert np.linalg.norm(ets.J_E @ ets.J_E_inv - I_n) <= 1e-12 * scale
    assert np.linalg.norm(ets.J_E_inv @ ets.J_E - I_n) <= 1e-12 * scale
    assert ets.J_E.shape == ets.J_E_inv.shape == (n, n)
    assert ets.J_P.shape == (m - k, n) and ets.J_F.shape == (k, n) and ets.J_N.shape == (r, n)
    assert ets.Lam_P.shape == (m - k, m - k) and ets.Lam_F.shape == (k, k)
    assert ets.Lam_N.shape == (r, r)
    assert (ets.n, ets.m, ets.k, ets.r) == (n, m, k, r)
    # Lam_* are the diagonal blocks of Λ_E (any W, λ = 0).
    Lam_E = ets.extended_inertia()
    a, b = m - k, m
    tol = 1e-9 * np.linalg.norm(Lam_E)
    assert np.linalg.norm(Lam_E[:a, :a] - ets.Lam_P) <= tol
    assert np.linalg.norm(Lam_E[a:b, a:b] - ets.Lam_F) <= tol
    assert np.linalg.norm(Lam_E[b:, b:] - ets.Lam_N) <= tol
    return Lam_E


@HYP
@given(dims=dims, seed=seeds, kind=kinds, cond=conds)
def test_extended_task_space_identities(dims, seed, kind, cond):
    n, m, k = dims
    rng = np.random.default_rng(seed)
    H = random_spd(rng, n, cond)
    J = random_jacobian(rng, m, n)
    E_F = random_force_directions(rng, k, m)
    ets = decompose(J, H, E_F, kind)
    assert ets.dynamically_consistent == (kind == "H")
    _check_extended(ets, J, H, E_F, rng)
    if kind == "H":
        # (check) Λ_E = blockdiag(Λ_P, Λ_F, Λ_N), Λ_P = NᵀΛN, Λ_F = (E_F Λ⁻¹ E_Fᵀ)⁻¹.
        assert ets.coupling() < 1e-9
        Lam = np.linalg.inv(J @ np.linalg.solve(H, J.T))
        N = ets.N
        assert rel(ets.Lam_P, N.T @ Lam @ N) < 1e-8
        if k:
            assert rel(ets.Lam_F, np.linalg.inv(E_F @ np.linalg.solve(Lam, E_F.T))) < 1e-8
        assert rel(ets.Lam_N, ets.V.T @ H @ ets.V) < 1e-12


def test_extended_inertia_is_block_diagonal_only_for_W_equal_H():
    rng = np.random.default_rng(42)
    n, m, k = 7, 4, 2
    H = random_spd(rng, n, 1e3)
    J = random_jacobian(rng, m, n)
    E_F = random_force_directions(rng, k, m)
    ets_H = decompose(J, H, E_F, "H")
    ets_I = decompose(J, H, E_F, "I")
    assert ets_H.coupling() < 1e-12
    assert ets_I.coupling() > 1e-2  # W = I: motion, force and null space are coupled
    for ets in (ets_H, ets_I):
        _check_extended(ets, J, H, E_F, rng)
    # H given as a matrix equal to the metric's W is recognised as consistent.
    metric = factor_metric(H)
    ets_M = compute_extended_task_space(J, metric, metric.W.copy(), ets_H.V, E_F, ets_H.N)
    assert ets_M.dynamically_consistent and np.allclose(ets_M.Lam_P, ets_H.Lam_P)


@pytest.mark.parametrize(
    ("n", "m", "k"),
    [(4, 4, 0), (4, 4, 2), (4, 4, 4), (6, 3, 0), (6, 3, 3), (2, 1, 0), (2, 1, 1), (1, 1, 1)],
)
@pytest.mark.parametrize("kind", ["H", "I"])
def test_extended_task_space_edge_cases_have_empty_parts(n, m, k, kind):
    rng = np.random.default_rng(100 * n + 10 * m + k)
    H = random_spd(rng, n, 1e2)
    J = random_jacobian(rng, m, n)
    E_F = random_force_directions(rng, k, m)
    ets = decompose(J, H, E_F, kind)
    r = n - m
    assert ets.V.shape == (n, r) and ets.J_N.shape == (r, n) and ets.Lam_N.shape == (r, r)
    assert ets.N.shape == (m, m - k) and ets.E_P.shape == (m - k, m)
    assert ets.E_F_sharp.shape == (m, k) and ets.Lam_F.shape == (k, k)
    if k == 0:
        assert np.array_equal(ets.N, np.eye(m))
        assert np.allclose(ets.E_P, np.eye(m), atol=1e-12)
    _check_extended(ets, J, H, E_F, rng)
    if kind == "H":
        assert ets.coupling() < 1e-12
    drifts = compute_drifts(ets, np.ones((m, n)), np.ones(n), Wdot=np.eye(n))
    assert drifts.h_P.shape == (m - k,) and drifts.h_F.shape == (k,)
    assert drifts.h_N.shape == (r,) and drifts.h_E.shape == (n,)


def test_extended_task_space_near_singularity_undamped_keeps_its_identities():
    rng = np.random.default_rng(6)
    n, m, k = 7, 6, 2
    H = random_spd(rng, n, 1e2)
    J = random_jacobian(rng, m, n, [2.0, 1.5, 1.0, 0.8, 0.5, 1e-6])
    E_F = random_force_directions(rng, k, m)
    ets = decompose(J, H, E_F, "H")
    assert np.allclose(J @ ets.V, 0.0, atol=1e-12)
    assert np.linalg.norm(J @ ets.J_pinv - np.eye(m)) < 1e-8
    scale = np.linalg.norm(ets.J_E, 2) * np.linalg.norm(ets.J_E_inv, 2)
    assert scale > 1e5  # genuinely ill-conditioned
    assert np.linalg.norm(ets.J_E @ ets.J_E_inv - np.eye(n)) <= 1e-9 * scale
    assert ets.coupling() < 1e-9


def test_extended_task_space_damped_near_singularity_is_bounded():
    rng = np.random.default_rng(8)
    n, m, k = 7, 6, 2
    H = random_spd(rng, n, 1e2)
    metric = factor_metric(H)
    J = random_jacobian(rng, m, n, [2.0, 1.5, 1.0, 0.8, 0.5, 0.0])
    E_F = random_force_directions(rng, k, m)
    V = compute_null_space_basis(J)
    N = compute_motion_basis(E_F)
    with pytest.raises(InvalidParameter, match="damping"):
        compute_extended_task_space(J, metric, metric, V, E_F, N)
    lam = damping_from_sigma(weighted_sigma_min(J, metric), threshold=0.1, lambda_max=0.05)
    ets = compute_extended_task_space(J, metric, metric, V, E_F, N, damping=lam)
    assert np.isfinite(ets.J_E_inv).all()
    assert np.linalg.norm(ets.Lam_P, 2) <= 1 / lam**2 * (1 + 1e-9)
    assert np.linalg.eigvalsh(ets.Lam_P).min() > 0.0 and np.linalg.eigvalsh(ets.Lam_F).min() > 0


def test_extended_task_space_rejects_rank_deficient_force_directions():
    rng = np.random.default_rng(12)
    H = random_spd(rng, 7)
    J = random_jacobian(rng, 3, 7)
    E_F = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    N = compute_motion_basis(np.array([[1.0, 0.0, 0.0]]))[:, :1]
    with pytest.raises(TaskDefinitionError, match="full row rank"):
        compute_extended_task_space(J, None, H, compute_null_space_basis(J), E_F, N)


# -- §4 drifts against finite differences -----------------------------------------


def _smooth_problem(rng, n, m, k):
    """Polynomial paths H(t) (SPD), J(t), E_F(t) and their exact derivatives."""
    A0 = random_orthogonal(rng, n) * rng.uniform(0.5, 2.0, n)
    A1, A2 = 0.5 * rng.standard_normal((2, n, n))
    J0 = random_jacobian(rng, m, n)
    J1, J2 = rng.standard_normal((2, m, n))
    F0 = random_force_directions(rng, k, m)
    F1, F2 = 0.5 * rng.standard_normal((2, k, m))

    def A(t):
        return A0 + t * A1 + t * t * A2

    def Ad(t):
        return A1 + 2 * t * A2

    return {
        "H": lambda t: A(t) @ A(t).T + 0.1 * np.eye(n),
        "Hdot": lambda t: Ad(t) @ A(t).T + A(t) @ Ad(t).T,
        "J": lambda t: J0 + t * J1 + t * t * J2,
        "Jdot": lambda t: J1 + 2 * t * J2,
        "E_F": lambda t: F0 + t * F1 + t * t * F2,
        "E_Fdot": lambda t: F1 + 2 * t * F2,
    }


def _at(path, t, kind, V_ref, N_ref, curved):
    H = path["H"](t)
    metric = metric_for(kind, H)
    J = path["J"](t)
    E_F = path["E_F"](t if curved else 0.0)
    V = compute_null_space_basis(J, previous=V_ref)
    N = compute_motion_basis(E_F, previous=N_ref)
    H_arg = metric if kind == "H" else H
    return compute_extended_task_space(J, metric, H_arg, V, E_F, N)


@pytest.mark.parametrize(
    ("n", "m", "k"), [(7, 4, 2), (7, 6, 1), (5, 3, 0), (6, 3, 3), (4, 4, 2), (9, 6, 3), (3, 1, 1)]
)
@pytest.mark.parametrize("kind", ["H", "I"])
@pytest.mark.parametrize("curved", [False, True])
def test_drifts_match_central_finite_differences(n, m, k, kind, curved):
    rng = np.random.default_rng(1000 * n + 100 * m + 10 * k + (kind == "H") + 2 * curved)
    path = _smooth_problem(rng, n, m, k)
    v = rng.standard_normal(n)
    t0, h = 0.3, 1e-5
    ets0 = _at(path, t0, kind, None, None, curved)
    Wdot = path["Hdot"](t0) if kind == "H" else None
    E_Fdot = path["E_Fdot"](t0) if curved else None
    drifts = compute_drifts(ets0, path["Jdot"](t0), v, Wdot=Wdot, E_Fdot=E_Fdot)

    # The FD path carries the bases by Procrustes alignment with those at t0.
    plus = _at(path, t0 + h, kind, ets0.V, ets0.N, curved)
    minus = _at(path, t0 - h, kind, ets0.V, ets0.N, curved)

    def fd(f):
        return (f(plus) - f(minus)) / (2 * h)

    assert rel(drifts.h_P, fd(lambda e: e.J_P @ v)) < 1e-6
    assert rel(drifts.h_F, fd(lambda e: e.J_F @ v)) < 1e-6
    assert rel(drifts.h_N, fd(lambda e: e.J_N @ v)) < 1e-6
    assert rel(drifts.V_dot, fd(lambda e: e.V)) < 1e-6
    assert rel(drifts.N_dot, fd(lambda e: e.N)) < 1e-6
    assert rel(drifts.M_inv_dot, fd(lambda e: e.M_inv)) < 1e-6
    assert rel(drifts.Jdot_v, path["Jdot"](t0) @ v) < 1e-15
    # The terms beyond E_P J̇ q̇ matter (otherwise this test would prove little).
    if 0 < k < m:
        naive = ets0.E_P @ drifts.Jdot_v
        assert np.linalg.norm(drifts.h_P - naive) > 1e-3 * np.linalg.norm(drifts.h_P)


def test_drifts_need_wdot_for_a_non_identity_metric():
    rng = np.random.default_rng(13)
    H = random_spd(rng, 5)
    J = random_jacobian(rng, 3, 5)
    ets = decompose(J, H, np.zeros((0, 3)), "H")
    with pytest.raises(InvalidParameter, match="Wdot"):
        compute_drifts(ets, np.zeros((3, 5)), np.zeros(5))
    zero = compute_drifts(ets, np.zeros((3, 5)), np.zeros(5), Wdot=np.zeros((5, 5)))
    assert not zero.h_E.any()


# -- shape errors ------------------------------------------------------------------


def test_bad_shapes_raise_dimension_error_naming_expected_and_got():
    rng = np.random.default_rng(14)
    n, m, k = 7, 4, 2
    H = random_spd(rng, n)
    metric = factor_metric(H)
    J = random_jacobian(rng, m, n)
    E_F = random_force_directions(rng, k, m)
    V = compute_null_space_basis(J)
    N = compute_motion_basis(E_F)
    with pytest.raises(DimensionError, match=r"W_chol: expected shape \(6, 6\), got \(7, 7\)"):
        weighted_pinv(J[:, :6], metric)
    with pytest.raises(DimensionError, match=r"J: expected shape \(None, None\), got \(7,\)"):
        weighted_pinv(np.ones(7))
    with pytest.raises(DimensionError, match=r"J: expected shape .*p <= n = 3.*, got \(4, 3\)"):
        NullSpaceBasis().compute(np.ones((4, 3)))
    with pytest.raises(DimensionError, match=r"V: expected shape \(7, 3\), got \(7, 2\)"):
        compute_extended_task_space(J, metric, metric, V[:, :2], E_F, N)
    with pytest.raises(DimensionError, match=r"E_F: expected shape \(None, 4\), got \(2, 3\)"):
        compute_extended_task_space(J, metric, metric, V, E_F[:, :3], N)
    with pytest.raises(DimensionError, match=r"N: expected shape \(4, 2\), got \(4, 3\)"):
        compute_extended_task_space(J, metric, metric, V, E_F, np.ones((4, 3)))
    with pytest.raises(DimensionError, match=r"H: expected shape \(7, 7\), got \(6, 6\)"):
        compute_extended_task_space(J, metric, H[:6, :6], V, E_F, N)
    with pytest.raises(DimensionError, match=r"metric: expected shape \(7, 7\), got \(6, 6\)"):
        compute_extended_task_space(J, identity_metric(6), H, V, E_F, N)
    with pytest.raises(DimensionError, match=r"E_F: expected shape .*k <= m = 4.*, got \(5, 4\)"):
        compute_motion_basis(np.ones((5, 4)))
    with pytest.raises(DimensionError, match=r"previous: expected shape \(7, 3\), got \(7, 4\)"):
        compute_null_space_basis(J, previous=np.ones((7, 4)))
    ets = compute_extended_task_space(J, metric, metric, V, E_F, N)
    Hdot = np.zeros((n, n))
    with pytest.raises(DimensionError, match=r"Jdot: expected shape \(4, 7\), got \(7, 4\)"):
        compute_drifts(ets, np.ones((7, 4)), np.ones(n), Wdot=Hdot)
    with pytest.raises(DimensionError, match=r"v: expected shape \(7,\), got \(6,\)"):
        compute_drifts(ets, np.ones((m, n)), np.ones(6), Wdot=Hdot)
    with pytest.raises(DimensionError, match=r"E_Fdot: expected shape \(2, 4\), got \(1, 4\)"):
        compute_drifts(ets, np.ones((m, n)), np.ones(n), Wdot=Hdot, E_Fdot=np.ones((1, 4)))
    with pytest.raises(DimensionError, match=r"Vdot|Jdot: expected shape \(4, 7\)"):
        null_space_velocity_derivative(J, np.ones((4, 6)), V)
