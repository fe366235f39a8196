"""Tests of hybrid_impedance.qp: the prioritised QP over ProxSuite (docs/theory.md §5.3, §9)."""

from __future__ import annotations

import dataclasses

import numpy as np
import proxsuite
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.linalg import cho_factor, null_space
from scipy.optimize import lsq_linear

from hybrid_impedance.errors import DimensionError, InfeasibleLevel, InvalidParameter, NonFiniteError
from hybrid_impedance.qp import (
    AutoDamping,
    LevelResult,
    LevelRows,
    LevelSpec,
    PriorityQP,
    StackSolution,
    joint_acceleration_bounds,
    torque_limit_rows,
)
from hybrid_impedance.subspaces import factor_metric

HYP = settings(
    derandomize=True,
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def spd(rng: np.random.Generator, n: int, floor: float = 0.5) -> np.ndarray:
    B = rng.standard_normal((n, n))
    return B @ B.T + floor * np.eye(n)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("form", ["matrix", "metric", "cho_factor"])
def test_single_level_is_weighted_minimum_norm(rng, form):
    n, m = 7, 4
    H = spd(rng, n)
    A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
    W = {"matrix": H, "metric": factor_metric(H), "cho_factor": cho_factor(H, lower=True)}[form]
    sol = PriorityQP(n, ["task"]).solve([(A, b)], W=W)
    Hi = np.linalg.inv(H)
    expected = Hi @ A.T @ np.linalg.solve(A @ Hi @ A.T, b)
    assert rel(sol.x, expected) < 1e-8
    assert sol.feasible and not sol.best_effort
    assert sol.levels[0].residual < 1e-9
    assert not sol.levels[0].used_qp


def test_single_level_qp_path_is_weighted_minimum_norm(rng):
    n, m = 7, 4
    H = spd(rng, n)
    A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
    sol = PriorityQP(n, ["task"], closed_form=False).solve([(A, b)], W=H)
    Hi = np.linalg.inv(H)
    assert rel(sol.x, Hi @ A.T @ np.linalg.solve(A @ Hi @ A.T, b)) < 1e-8
    assert sol.levels[0].used_qp and sol.levels[0].iterations > 0


@pytest.mark.parametrize("closed_form", [True, False])
def test_two_full_rank_levels_solve_the_stacked_system(rng, closed_form):
    n = 7
    H = spd(rng, n)
    A1, A2 = rng.standard_normal((3, n)), rng.standard_normal((4, n))
    b1, b2 = rng.standard_normal(3), rng.standard_normal(4)
    sol = PriorityQP(n, ["one", "two"], closed_form=closed_form).solve([(A1, b1), (A2, b2)], W=H)
    expected = np.linalg.solve(np.vstack([A1, A2]), np.concatenate([b1, b2]))
    assert rel(sol.x, expected) < 1e-8
    assert [lev.residual < 1e-8 for lev in sol.levels] == [True, True]


def test_key_property_reproduces_the_dynamically_consistent_closed_form(rng):
    """docs/theory.md §9.5: level 1 = J, level 2 = J_N gives J⁺_H b1 + V b2."""
    n, m = 7, 4
    H = spd(rng, n)
    J = rng.standard_normal((m, n))
    V = null_space(J)
    J_N = np.linalg.solve(V.T @ H @ V, V.T @ H)
    b1, b2 = rng.standard_normal(m), rng.standard_normal(n - m)
    Hi = np.linalg.inv(H)
    expected = Hi @ J.T @ np.linalg.solve(J @ Hi @ J.T, b1) + V @ b2
    for closed_form in (True, False):
        sol = PriorityQP(n, ["main", "null"], closed_form=closed_form).solve([(J, b1), (J_N, b2)], W=H)
        assert rel(sol.x, expected) < 1e-8


def test_row_weights_trade_off_within_one_level(rng):
    n = 3
    A = np.vstack([np.eye(n), np.eye(n)])
    b = np.concatenate([np.ones(n), -np.ones(n)])
    w = np.concatenate([3.0 * np.ones(n), np.ones(n)])
    sol = PriorityQP(n, ["both"]).solve([LevelRows(A, b, w)])
    np.testing.assert_allclose(sol.x, 0.5 * np.ones(n), atol=1e-12)  # (3 - 1) / (3 + 1)


def test_fixed_damping_is_damped_least_squares(rng):
    n, m, eps = 7, 4, 0.3
    H = spd(rng, n)
    A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
    sol = PriorityQP(n, [LevelSpec("task", damping=eps)]).solve([(A, b)], W=H)
    expected = np.linalg.solve(A.T @ A + eps * H, A.T @ b)  # docs/theory.md §5.3
    assert rel(sol.x, expected) < 1e-10
    assert sol.levels[0].damping == eps


def test_lower_level_uses_only_the_remaining_freedom(rng):
    n = 4
    A1 = np.array([[1.0, 0.0, 0.0, 0.0]])
    A2 = np.eye(n)
    sol = PriorityQP(n, ["first", "posture"]).solve([(A1, [2.0]), (A2, np.ones(n))])
    np.testing.assert_allclose(sol.x, [2.0, 1.0, 1.0, 1.0], atol=1e-12)


def test_inactive_level_with_no_rows(rng):
    n = 5
    A2, b2 = rng.standard_normal((2, n)), rng.standard_normal(2)
    sol = PriorityQP(n, ["off", "on"]).solve([(np.zeros((0, n)), np.zeros(0)), (A2, b2)])
    assert sol.levels[0].residual == 0.0 and sol.levels[0].status == "solved"
    assert rel(sol.x, np.linalg.pinv(A2) @ b2) < 1e-10


# ---------------------------------------------------------------- priority


@st.composite
def stacks(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    K = draw(st.integers(2, 4))
    rows = [draw(st.integers(1, 5)) for _ in range(K)]
    box = draw(st.booleans())
    rank_deficient = draw(st.booleans())
    return seed, rows, box, rank_deficient


@HYP
@given(stacks())
def test_lower_levels_never_change_higher_residuals(case):
    seed, rows, box, rank_deficient = case
    rng = np.random.default_rng(seed)
    n = 7
    H = spd(rng, n)
    levels = [(rng.standard_normal((m, n)), 3.0 * rng.standard_normal(m)) for m in rows]
    if rank_deficient and rows[0] >= 2:
        A0 = levels[0][0].copy()
        A0[-1] = A0[0]  # an exactly repeated row with a conflicting target
        levels[0] = (A0, levels[0][1])
    kw = {}
    if box:
        G, lo, hi = torque_limit_rows(H, 0.5 * rng.standard_normal(n), 4.0 * np.ones(n))
        kw = {"lb": -1.5 * np.ones(n), "ub": 1.5 * np.ones(n), "G": G, "l": lo, "u": hi}
    K = len(rows)
    specs = [LevelSpec(f"L{k}", damping=1e-4 if k == 1 else 0.0) for k in range(K)]
    full = PriorityQP(n, specs).solve(levels, W=H, **kw)
    assert full.feasible
    for top in range(1, K):
        part = PriorityQP(n, specs[:top]).solve(levels[:top], W=H, **kw)
        for j in range(top):
            assert abs(part.levels[j].residual - full.levels[j].residual) < 1e-7
    A_last, b_last = levels[-1]
    changed = [*levels[:-1], (A_last, b_last + 5.0 * rng.standard_normal(b_last.shape))]
    other = PriorityQP(n, specs).solve(changed, W=H, **kw)
    for j in range(K - 1):
        assert abs(other.levels[j].residual - full.levels[j].residual) < 1e-7
    if box:
        assert np.all(full.x >= kw["lb"] - 1e-8) and np.all(full.x <= kw["ub"] + 1e-8)
        tau = kw["G"] @ full.x
        assert np.all(tau >= kw["l"] - 1e-8) and np.all(tau <= kw["u"] + 1e-8)


# ---------------------------------------------------------------- rank deficiency


def test_exactly_rank_deficient_task_gives_the_minimum_norm_least_squares(rng):
    n = 6
    B = rng.standard_normal((2, n))
    A = np.vstack([B, B[0] + 2.0 * B[1], -B[1]])  # rank 2, four rows
    b = rng.standard_normal(4)  # inconsistent targets
    for closed_form in (True, False):
        sol = PriorityQP(n, ["singular"], closed_form=closed_form).solve([(A, b)])
        assert np.all(np.isfinite(sol.x))
        assert rel(sol.x, np.linalg.pinv(A) @ b) < 1e-8


def test_lower_level_repeating_a_higher_row_is_harmless(rng):
    n = 6
    H = spd(rng, n)
    A1, b1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    A2 = np.vstack([A1[1], rng.standard_normal((2, n))])  # depends on level 1
    b2 = np.concatenate([[b1[1] + 10.0], rng.standard_normal(2)])  # and conflicts with it
    sol = PriorityQP(n, ["one", "two"]).solve([(A1, b1), (A2, b2)], W=H)
    assert sol.feasible and sol.levels[0].residual < 1e-9
    # level 2 gets the best it can in the two directions level 1 leaves
    ref = PriorityQP(n, ["one", "two"]).solve([(A1, b1), (A2[1:], b2[1:])], W=H)
    assert rel(sol.x, ref.x) < 1e-9


def test_rank_deficient_level_with_active_box_agrees_with_closed_form_when_inactive(rng):
    n = 5
    B = rng.standard_normal((2, n))
    A = np.vstack([B, B.sum(axis=0)])
    b = rng.standard_normal(3)
    lb, ub = -100 * np.ones(n), 100 * np.ones(n)
    x_cf = PriorityQP(n, ["s"]).solve([(A, b)], lb=lb, ub=ub).x
    sol = PriorityQP(n, ["s"], closed_form=False).solve([(A, b)], lb=lb, ub=ub)
    assert sol.levels[0].used_qp
    assert rel(sol.x, x_cf) < 1e-8


# ---------------------------------------------------------------- damping


def _near_singular(delta: float, n: int = 4) -> np.ndarray:
    A = np.zeros((2, n))
    A[0, 0] = 1.0
    A[1, 0] = 1.0
    A[1, 1] = delta
    return A


def test_auto_damping_bounds_the_solution_near_a_singularity():
    n = 4
    b = np.array([1.0, 0.0])
    damped = PriorityQP(n, [LevelSpec("tip", damping=AutoDamping(threshold=0.1, damping_max=1e-2))])
    undamped = PriorityQP(n, [LevelSpec("tip", damping=0.0)])
    norms_d, norms_u = [], []
    for delta in (1.0, 1e-1, 1e-2, 1e-3, 1e-4, 1e-5):
        sd = damped.solve([(_near_singular(delta), b)])
        su = undamped.solve([(_near_singular(delta), b)])
        norms_d.append(np.linalg.norm(sd.x))
        norms_u.append(np.linalg.norm(su.x))
        assert sd.levels[0].damping >= 0.0
    assert max(norms_d) < 20.0  # gain ≤ 1/(2√ε) + O(1) along the singular direction
    assert norms_u[-1] >= 100.0 * norms_d[-1]
    assert norms_u[-1] > 1e4
    # far from the singularity the damping is off and both agree
    assert abs(norms_d[0] - norms_u[0]) < 1e-12
    assert damped.solve([(_near_singular(1.0), b)]).levels[0].damping == 0.0


def test_auto_damping_law_is_continuous_and_switches_off():
    law = AutoDamping(threshold=0.2, damping_max=0.04)
    assert law.damping(0.0) == pytest.approx(0.04)
    assert law.damping(0.2) == 0.0 and law.damping(1.0) == 0.0
    near = law.damping(0.1999999)
    assert near == pytest.approx(0.04 * (1 - (0.1999999 / 0.2) ** 2), rel=1e-6) and near < 1e-7
    vals = np.array([law.damping(s) for s in np.linspace(0.0, 0.3, 61)])
    assert np.all(np.diff(vals) <= 0.0)


def test_auto_damping_uses_the_projected_singular_value(rng):
    """A task singular only *after* projection onto the higher level's null space is damped."""
    n = 3
    A1 = np.array([[1.0, 0.0, 0.0]])
    A2 = np.array([[1.0, 1e-4, 0.0]])  # almost parallel to A1: σ of A2 Z is 1e-4
    spec2 = LevelSpec("two", damping=AutoDamping(threshold=0.1, damping_max=1e-2))
    sol = PriorityQP(n, ["one", spec2]).solve([(A1, [0.0]), (A2, [1.0])])
    assert sol.levels[1].damping == pytest.approx(1e-2 * (1 - 1e-6))
    assert np.linalg.norm(sol.x) < 1.0 / (2 * np.sqrt(1e-2 * (1 - 1e-6))) + 1e-9


# ---------------------------------------------------------------- inequalities


def test_box_active_matches_bounded_least_squares(rng):
    n, m = 5, 8
    A, b = rng.standard_normal((m, n)), 5.0 * rng.standard_normal(m)
    lb, ub = -0.5 * np.ones(n), 0.7 * np.ones(n)
    sol = PriorityQP(n, ["task"]).solve([(A, b)], lb=lb, ub=ub)
    ref = lsq_linear(A, b, bounds=(lb, ub), tol=1e-14, method="bvls").x
    assert sol.levels[0].used_qp
    assert np.all(sol.x >= lb - 1e-9) and np.all(sol.x <= ub + 1e-9)
    assert rel(sol.x, ref) < 1e-8


def test_general_inequality_active_is_the_metric_projection(rng):
    n, m = 6, 6
    A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
    x_free = np.linalg.solve(A, b)
    g = rng.standard_normal(n)
    u = float(g @ x_free) - 1.0  # cut the unconstrained optimum off
    sol = PriorityQP(n, ["task"]).solve([(A, b)], G=g[None, :], l=[-np.inf], u=[u])
    Q = A.T @ A
    Qg = np.linalg.solve(Q, g)
    expected = x_free - Qg * (g @ x_free - u) / (g @ Qg)
    assert float(g @ sol.x) <= u + 1e-9
    assert rel(sol.x, expected) < 1e-8
    assert sol.levels[0].used_qp


def test_inactive_inequalities_leave_the_unconstrained_answer(rng):
    n = 7
    H = spd(rng, n)
    A1, b1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    A2, b2 = np.eye(n), rng.standard_normal(n)
    free = PriorityQP(n, ["a", "b"]).solve([(A1, b1), (A2, b2)], W=H)
    G, lo, hi = torque_limit_rows(H, rng.standard_normal(n), 1e3 * np.ones(n))
    for closed_form in (True, False):
        sol = PriorityQP(n, ["a", "b"], closed_form=closed_form).solve(
            [(A1, b1), (A2, b2)], W=H, lb=-1e3 * np.ones(n), ub=1e3 * np.ones(n), G=G, l=lo, u=hi
        )
        assert rel(sol.x, free.x) < 1e-8
        assert all(lev.used_qp is not closed_form for lev in sol.levels)


def test_torque_limits_are_respected_when_active(rng):
    n = 7
    H = spd(rng, n)
    c = rng.standard_normal(n)
    tau_max = 2.0 * np.ones(n)
    G, lo, hi = torque_limit_rows(H, c, tau_max)
    np.testing.assert_array_equal(G, H)
    A, b = rng.standard_normal((6, n)), 20.0 * rng.standard_normal(6)
    sol = PriorityQP(n, ["tip", "posture"]).solve([(A, b), (np.eye(n), np.zeros(n))], W=H, G=G, l=lo, u=hi)
    tau = H @ sol.x + c
    assert np.all(np.abs(tau) <= tau_max + 1e-8)
    assert np.max(np.abs(tau)) > tau_max[0] - 1e-6  # some limit is active
    assert sol.feasible


def test_torque_limit_rows_with_asymmetric_limits(rng):
    n = 3
    H, c = spd(rng, n), rng.standard_normal(n)
    G, lo, hi = torque_limit_rows(H, c, [1.0, 2.0, 3.0], tau_min=[-3.0, -2.0, -1.0])
    np.testing.assert_array_equal(G, H)
    np.testing.assert_allclose(lo, [-3.0, -2.0, -1.0] - c)
    np.testing.assert_allclose(hi, [1.0, 2.0, 3.0] - c)
    with pytest.raises(InvalidParameter, match="tau_min"):
        torque_limit_rows(H, c, [1.0, 1.0, 1.0], tau_min=[0.0, 2.0, 0.0])


def _infeasible_cases(n):
    return {
        "l_above_u": {"G": np.eye(n)[:2], "l": [1.0, 0.0], "u": [0.0, 1.0]},
        "lb_above_ub": {"lb": np.ones(n), "ub": np.zeros(n)},
        "box_vs_rows": {
            "lb": np.ones(n),
            "ub": 2.0 * np.ones(n),
            "G": np.ones((1, n)) + 0.1 * np.arange(n),
            "l": [-np.inf],
            "u": [0.0],
        },
    }


@pytest.mark.parametrize("case", ["l_above_u", "lb_above_ub", "box_vs_rows"])
def test_infeasible_constraints_raise(rng, case):
    n = 4
    kw = _infeasible_cases(n)[case]
    solver = PriorityQP(n, ["tip", "posture"], on_infeasible="raise")
    rows = [(rng.standard_normal((2, n)), np.ones(2)), (np.eye(n), np.zeros(n))]
    with pytest.raises(InfeasibleLevel, match=r"priority level 'tip' is infeasible") as info:
        solver.solve(rows, **kw)
    assert info.value.level == "tip"
    assert info.value.status in ("inconsistent_bounds", "primal_infeasible", "max_iter_reached")


@pytest.mark.parametrize("case", ["l_above_u", "lb_above_ub", "box_vs_rows"])
def test_infeasible_constraints_best_effort(rng, case):
    n = 4
    kw = _infeasible_cases(n)[case]
    solver = PriorityQP(n, ["tip", "posture"])
    rows = [(rng.standard_normal((2, n)), np.ones(2)), (np.eye(n), np.zeros(n))]
    sol = solver.solve(rows, **kw)
    assert sol.best_effort and not sol.feasible
    assert np.all(np.isfinite(sol.x))
    assert not any(lev.feasible for lev in sol.levels)  # solved under relaxed limits, if at all
    assert sol.levels[0].status in ("inconsistent_bounds", "primal_infeasible", "max_iter_reached")
    if case == "box_vs_rows":
        # the rows (torque limits) stay hard, the box gives way by the least amount: x is the point
        # of {G x <= 0} nearest the box [1, 2]^n, i.e. its corner 1 projected onto G x = 0
        g = kw["G"][0]
        x_star = np.ones(n) - (g.sum() / (g @ g)) * g
        assert float(g @ sol.x) <= 1e-7
        np.testing.assert_allclose(sol.x, x_star, atol=1e-5)
        assert [(b.index, b.side, b.box) for b in sol.softened] == [(i, "lower", "outer") for i in range(n)]
        np.testing.assert_allclose([b.value for b in sol.softened], x_star, atol=1e-5)
    else:
        assert sol.softened == ()
    # the solver recovers at once when the constraints become feasible again
    again = solver.solve(rows, lb=-10 * np.ones(n), ub=10 * np.ones(n))
    assert again.feasible and not again.best_effort


def test_best_effort_softens_the_inner_box_before_the_outer_one(rng):
    """Torque-like rows H q̈ ∈ [l, u] that no q̈ of the box meets: the rows hold; the (position) box gives
    way while the outer (velocity) box can hold, and the outer box only when it must."""
    n = 3
    M = rng.standard_normal((n, n))
    H = M @ M.T + n * np.eye(n)
    rows = [(rng.standard_normal((2, n)), np.ones(2)), (np.eye(n), np.zeros(n))]
    lim = 5.0
    l, u = -lim * np.ones(n), lim * np.ones(n)
    lb, ub = np.array([40.0, -1.0, -1.0]), np.array([50.0, 1.0, 1.0])  # joint 0 needs q̈ ≥ 40: H q̈ too large
    solver = PriorityQP(n, ["tip", "posture"])
    # the outer box holds q̈₀ ≥ -100: reachable within the rows, so only the inner bound gives way
    sol = solver.solve(rows, lb=lb, ub=ub, G=H, l=l, u=u, outer_lb=-100 * np.ones(n), outer_ub=100 * np.ones(n))
    assert sol.best_effort and np.all(H @ sol.x >= l - 1e-7) and np.all(H @ sol.x <= u + 1e-7)
    assert [(b.index, b.side, b.box) for b in sol.softened][:1] == [(0, "lower", "inner")]
    assert all(b.box == "inner" for b in sol.softened)
    # the outer box also asks q̈₀ ≥ 30: it has to give way too, the rows still hold
    sol2 = solver.solve(rows, lb=lb, ub=ub, G=H, l=l, u=u, outer_lb=np.array([30.0, -100, -100]),
                        outer_ub=100 * np.ones(n))
    assert np.all(H @ sol2.x >= l - 1e-7) and np.all(H @ sol2.x <= u + 1e-7)
    assert (0, "lower", "outer") in [(b.index, b.side, b.box) for b in sol2.softened]
    # the least violation: no q̈ in the rows comes closer to q̈₀ ≥ 30 than this one
    best = max(x[0] for x in np.linalg.solve(H, np.array(np.meshgrid(*[[-lim, lim]] * n)).reshape(n, -1)).T)
    assert sol2.x[0] >= best - 1e-4
    with pytest.raises(InvalidParameter, match="outer_lb"):
        solver.solve(rows, outer_lb=np.zeros(n))


@HYP
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.floats(-3.0, 3.0))
def test_any_limits_give_a_finite_answer_or_a_clear_error(seed, m_in, shift):
    rng = np.random.default_rng(seed)
    n = 5
    rows = [(rng.standard_normal((3, n)), 5.0 * rng.standard_normal(3)), (np.eye(n), rng.standard_normal(n))]
    lb = rng.uniform(-2.0, 1.0, n) + 0.5 * shift
    ub = lb + rng.uniform(-0.5, 2.0, n)  # may cross
    G = rng.standard_normal((m_in, n))
    lo = rng.uniform(-3.0, 1.0, m_in) + shift
    hi = lo + rng.uniform(-0.5, 2.0, m_in)
    kw = {"lb": lb, "ub": ub, "G": G, "l": lo, "u": hi}
    sol = PriorityQP(n, ["task", "posture"]).solve(rows, **kw)
    assert np.all(np.isfinite(sol.x))
    assert sol.feasible != sol.best_effort
    if sol.feasible:
        assert np.all(sol.x >= lb - 1e-7) and np.all(sol.x <= ub + 1e-7)
        assert np.all(G @ sol.x >= lo - 1e-7) and np.all(G @ sol.x <= hi + 1e-7)
    else:
        with pytest.raises(InfeasibleLevel):
            PriorityQP(n, ["task", "posture"], on_infeasible="raise").solve(rows, **kw)


def test_failing_lower_level_is_dropped_and_higher_levels_kept(rng):
    n = 6
    A1, b1 = rng.standard_normal((2, n)), 0.1 * rng.standard_normal(2)
    A2, b2 = np.eye(n), 10.0 * np.ones(n)  # pushes into the box: needs the QP
    A3, b3 = rng.standard_normal((1, n)), np.ones(1)
    box = {"lb": -np.ones(n), "ub": np.ones(n)}
    rows = [(A1, b1), (A2, b2), (A3, b3)]
    ok = PriorityQP(n, ["one", "two", "three"]).solve(rows, **box)
    assert ok.feasible and ok.levels[1].used_qp
    starved = PriorityQP(n, ["one", "two", "three"], max_iter=1)
    sol = starved.solve(rows, **box)
    assert sol.best_effort and not sol.feasible
    assert [lev.feasible for lev in sol.levels] == [True, False, False]
    assert sol.levels[1].status == "max_iter_reached"
    assert sol.levels[2].status == "not_run"
    assert sol.levels[0].residual < 1e-9  # level 1's optimum is kept
    assert np.all(sol.x >= -1.0 - 1e-9) and np.all(sol.x <= 1.0 + 1e-9)
    with pytest.raises(InfeasibleLevel, match="'two'"):
        PriorityQP(n, ["one", "two", "three"], max_iter=1, on_infeasible="raise").solve(rows, **box)


def test_lower_level_on_a_single_point_feasible_set():
    """A damped level pushed into a corner leaves the next one a single feasible point."""
    n = 2
    spec1 = LevelSpec("sum", damping=1e-3)
    rows = [(np.array([[1.0, 1.0]]), [10.0]), (np.eye(2), [-5.0, 5.0])]
    box = {"lb": -np.ones(n), "ub": np.ones(n)}
    for closed_form in (True, False):
        sol = PriorityQP(n, [spec1, "spread"], closed_form=closed_form).solve(rows, **box)
        assert sol.feasible and not sol.best_effort
        np.testing.assert_allclose(sol.x, [1.0, 1.0], atol=1e-8)


def test_a_stalled_lower_level_is_retried_with_its_active_limits_held(monkeypatch):
    """ProxQP 0.8.0 can stall on such degenerate sets: simulate it, the retry recovers."""
    from hybrid_impedance.qp import _backend

    real = _backend.Slot.solve
    stalled = []

    def stall_once(self, P, g, E, e, *rest):
        if E is not None and not stalled:
            stalled.append(E.shape)
            return False, "max_iter_reached", 300, np.full(P.shape[0], np.nan), np.zeros(0)
        return real(self, P, g, E, e, *rest)

    monkeypatch.setattr(_backend.Slot, "solve", stall_once)
    rows = [(np.array([[1.0, 1.0]]), [10.0]), (np.eye(2), [-5.0, 5.0])]
    solver = PriorityQP(2, [LevelSpec("sum", damping=1e-3), "spread"], closed_form=False, backend="proxqp")
    sol = solver.solve(rows, lb=-np.ones(2), ub=np.ones(2))
    assert stalled == [(1, 2)]
    assert sol.feasible and not sol.best_effort
    assert sol.levels[1].status == "solved" and sol.levels[1].iterations == 300
    np.testing.assert_allclose(sol.x, [1.0, 1.0], atol=1e-8)


def test_minimum_w_norm_among_the_optima_after_a_qp_level(rng):
    n = 3
    H = spd(rng, n)
    rows = [(np.array([[1.0, 0.0, 0.0]]), [5.0])]
    box = {"lb": -np.ones(n), "ub": np.ones(n)}  # x₀ = 1 is the best level 1 can do
    free = np.linalg.solve(H[1:, 1:], -H[1:, 0])  # min ‖x‖_H with x₀ = 1
    for closed_form in (True, False):
        sol = PriorityQP(n, ["first"], closed_form=closed_form).solve(rows, W=H, **box)
        np.testing.assert_allclose(sol.x[0], 1.0, atol=1e-9)
        if np.all(np.abs(free) < 1.0):
            np.testing.assert_allclose(sol.x[1:], free, atol=1e-8)


def test_infinite_bounds_are_no_bounds(rng):
    n = 4
    A, b = rng.standard_normal((2, n)), rng.standard_normal(2)
    free = PriorityQP(n, ["t"]).solve([(A, b)])
    sol = PriorityQP(n, ["t"], closed_form=False).solve(
        [(A, b)], lb=np.full(n, -np.inf), ub=None, G=np.ones((1, n)), l=None, u=[np.inf]
    )
    assert rel(sol.x, free.x) < 1e-8


# ---------------------------------------------------------------- reuse and warm start


class _CountingQP:
    made = 0

    def __init__(self, real):
        self.real = real

    def __call__(self, *args, **kwargs):
        type(self).made += 1
        return self.real(*args, **kwargs)


def test_qp_objects_are_created_once_and_reused(rng, monkeypatch):
    counter = _CountingQP(proxsuite.proxqp.dense.QP)
    _CountingQP.made = 0
    monkeypatch.setattr(proxsuite.proxqp.dense, "QP", counter)
    n = 7
    H0 = spd(rng, n, floor=2.0)
    J0 = rng.standard_normal((3, n))
    solver = PriorityQP(n, [LevelSpec("tip", damping="auto"), "elbow"], closed_form=False, backend="proxqp")
    iterations = []
    for step in range(100):
        t = 0.01 * step
        H = H0 + 0.1 * np.sin(t) * np.eye(n)
        G, lo, hi = torque_limit_rows(H, np.sin(t) * np.ones(n), 1e4 * np.ones(n))
        J = J0 + 0.05 * np.sin(3 * t + np.arange(n))
        rows = [(J, np.sin(2 * t + np.arange(3))), (np.eye(n)[:2], np.cos(t) * np.ones(2))]
        box = {"lb": -1e3 * np.ones(n), "ub": 1e3 * np.ones(n)}
        sol = solver.solve(rows, W=H, G=G, l=lo, u=hi, **box)
        assert sol.feasible and all(lev.used_qp for lev in sol.levels)
        iterations.append(sol.levels[0].iterations)
        if step == 0:
            after_first = _CountingQP.made
    # the two levels and the final minimum-norm stage: created on the first call only
    assert after_first == 3
    assert _CountingQP.made == after_first == solver.qp_count
    assert np.median(iterations[1:]) <= iterations[0]  # warm starts need no more iterations


def test_qp_objects_are_bounded_when_the_active_set_changes(rng, monkeypatch):
    """Active limits become kept equalities, so sizes change: one object per size, not per step."""
    counter = _CountingQP(proxsuite.proxqp.dense.QP)
    _CountingQP.made = 0
    monkeypatch.setattr(proxsuite.proxqp.dense, "QP", counter)
    n = 7
    H0 = spd(rng, n, floor=2.0)
    J0 = rng.standard_normal((4, n))
    solver = PriorityQP(n, [LevelSpec("tip", damping="auto"), "posture"], backend="proxqp")
    counts = []
    for step in range(100):
        t = 0.01 * step
        H = H0 + 0.1 * np.sin(t) * np.eye(n)
        G, lo, hi = torque_limit_rows(H, np.zeros(n), 50.0 * np.ones(n))
        J = J0 + 0.05 * np.sin(3 * t + np.arange(n))
        b1 = 5.0 * np.sin(2 * t + np.arange(4))
        lb, ub = -2.0 * np.ones(n), (1.0 + 0.5 * np.sin(t)) * np.ones(n)
        sol = solver.solve([(J, b1), (np.eye(n), -np.ones(n))], W=H, lb=lb, ub=ub, G=G, l=lo, u=hi)
        assert sol.feasible
        assert np.all(sol.x >= lb - 1e-8) and np.all(sol.x <= ub + 1e-8)
        counts.append(_CountingQP.made)
    assert _CountingQP.made == solver.qp_count <= 2 * (n + 1)
    assert counts[-1] == counts[len(counts) // 2] or counts[-1] < 10


def test_a_size_change_creates_one_more_object_not_one_per_step(rng):
    n = 5
    solver = PriorityQP(n, ["task", "posture"], closed_form=False)
    box = {"lb": -np.ones(n), "ub": np.ones(n)}
    A = rng.standard_normal((3, n))
    for step in range(40):
        rows_1 = A if step % 2 else A[:2]  # the task alternates between 2 and 3 rows
        sol = solver.solve([(rows_1, np.ones(rows_1.shape[0])), (np.eye(n), np.zeros(n))], **box)
        assert sol.feasible
    # one size for the task level, two for the posture level (2 or 3 kept rows)
    assert solver.qp_count == 3


@HYP
@given(st.integers(0, 2**31 - 1), st.integers(1, 3), st.booleans())
def test_closed_form_agrees_with_the_qp(seed, K, weighted):
    rng = np.random.default_rng(seed)
    n = 7
    H = spd(rng, n)
    rows = []
    for _ in range(K):
        m = int(rng.integers(1, 5))
        w = rng.uniform(0.5, 2.0, m) if weighted else None
        rows.append(LevelRows(rng.standard_normal((m, n)), rng.standard_normal(m), w))
    specs = [LevelSpec(f"L{k}", damping=float(rng.choice([0.0, 1e-3]))) for k in range(K)]
    box = {"lb": -1e4 * np.ones(n), "ub": 1e4 * np.ones(n)}
    cf = PriorityQP(n, specs).solve(rows, W=H, **box)
    qp = PriorityQP(n, specs, closed_form=False).solve(rows, W=H, **box)
    assert not any(lev.used_qp for lev in cf.levels)
    assert all(lev.used_qp for lev in qp.levels if lev.iterations)
    assert rel(cf.x, qp.x) < 1e-8


# ---------------------------------------------------------------- joint-limit bounds


def test_fast_joint_is_stopped_before_its_limit():
    q, v = np.array([0.9]), np.array([3.0])
    q_min, q_max, v_max, T = np.array([-1.0]), np.array([1.0]), np.array([4.0]), 0.2
    lb, ub = joint_acceleration_bounds(q, v, q_min, q_max, v_max, T)
    assert lb[0] <= ub[0]
    a = ub[0]
    t = np.linspace(0.0, T, 2001)
    traj = q[0] + v[0] * t + 0.5 * a * t**2
    assert traj.max() <= q_max[0] + 1e-12  # never beyond the limit inside the horizon
    assert v[0] + a * T <= 0.0  # and it has stopped within the horizon
    # the end-point rule alone would overshoot in between
    a_end = 2.0 * (q_max[0] - q[0] - v[0] * T) / T**2
    assert (q[0] + v[0] * t + 0.5 * a_end * t**2).max() > q_max[0] + 0.05


def _push_to_the_limit(T, brake, q=0.0, v=3.0, steps=400):
    """A joint at q moving at v towards q_max = 1 that always takes the largest q̈ its bounds allow (held
    for T): (its positions, the q̈ it took)."""
    qs, accs = [], []
    for _ in range(steps):
        _, ub = joint_acceleration_bounds([q], [v], [-5.0], [1.0], [10.0], T, brake=brake)
        a = float(ub[0])
        t = np.linspace(0.0, T, 51)
        qs.append((q + v * t + 0.5 * a * t**2).max())  # inside the step too
        accs.append(a)
        q, v = q + v * T + 0.5 * a * T**2, v + a * T
    return np.array(qs), np.array(accs)


def test_viable_bounds_never_need_more_than_the_braking_capability():
    """Del Prete's viability (docs/theory.md §9.2): from a state that can stop (3 rad/s, 1 rad from the limit:
    0.45 rad at 10 rad/s²), a joint that always takes its largest allowed q̈ stays inside the limit and is
    never asked to brake harder than 10 rad/s²; under the horizon rule alone the same joint is first let
    run on and then asked for a deceleration its 10 rad/s² cannot give."""
    for T in (0.002, 0.01, 0.05):
        qs, accs = _push_to_the_limit(T, 10.0)
        assert qs.max() <= 1.0 + 1e-9
        assert accs.min() >= -10.0 * (1.0 + 1e-9)
        assert qs[-1] > 0.999  # it does go to the limit (the bound is not merely conservative)
    qs, accs = _push_to_the_limit(0.05, None)
    assert accs.min() < -30.0  # the horizon rule waits, then brakes at three times the capability
    # and with only 10 rad/s² to give, the joint it let run on passes its limit
    q, v = 0.0, 3.0
    for _ in range(400):
        _, ub = joint_acceleration_bounds([q], [v], [-5.0], [1.0], [10.0], 0.05)
        a = max(float(ub[0]), -10.0)
        q, v = q + v * 0.05 + 0.5 * a * 0.05**2, v + a * 0.05
        if q > 1.0 + 1e-3:
            break
    assert q > 1.0 + 1e-3


def test_viable_bound_is_tight():
    """The largest q̈ after which braking at a_b stops exactly at the limit: a little more does not."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        q, v, T, a_b = rng.uniform(-0.5, 0.8), rng.uniform(0.0, 4.0), rng.uniform(1e-3, 0.05), rng.uniform(1.0, 50.0)
        _, ub = joint_acceleration_bounds([q], [v], [-1.0], [1.0], [np.inf], T, brake=a_b)
        for a, inside in ((ub[0], True), (ub[0] + 1e-6 * (1.0 + abs(ub[0])), False)):
            q1, v1 = q + v * T + 0.5 * a * T * T, v + a * T
            stop = q1 + max(v1, 0.0) ** 2 / (2.0 * a_b)
            if inside:
                assert stop <= 1.0 + 1e-9
            elif v1 > 0 and ub[0] > -v / T:  # the viability bound binds (not the stop-in-one-step branch)
                horizon = joint_acceleration_bounds([q], [v], [-1.0], [1.0], [np.inf], T)[1][0]
                if ub[0] < horizon:
                    assert stop > 1.0


def test_bounds_in_the_middle_of_the_range_are_the_velocity_limits():
    lb, ub = joint_acceleration_bounds([0.0], [0.5], [-10.0], [10.0], [1.0], 0.1)
    np.testing.assert_allclose([lb[0], ub[0]], [(-1.0 - 0.5) / 0.1, (1.0 - 0.5) / 0.1])


@st.composite
def joint_states(draw):
    n = draw(st.integers(1, 4))
    fl = st.floats(-3.0, 3.0, allow_nan=False)
    q_min = np.array([draw(st.floats(-2.0, 0.0)) for _ in range(n)])
    span = np.array([draw(st.floats(0.01, 3.0)) for _ in range(n)])
    q = np.array([draw(fl) for _ in range(n)])  # may be outside the limits
    v = np.array([draw(st.floats(-10.0, 10.0)) for _ in range(n)])
    v_max = np.array([draw(st.floats(0.0, 5.0)) for _ in range(n)])
    T = draw(st.floats(1e-3, 1.0))
    return q, v, q_min, q_min + span, v_max, T


@HYP
@given(joint_states())
def test_joint_bounds_are_always_consistent_and_safe(state):
    for brake in (None, 0.5, 20.0):  # the horizon rule, and the viable bounds for a weak and a strong joint
        _consistent_and_safe(*state, brake)


def _consistent_and_safe(q, v, q_min, q_max, v_max, T, brake):
    lb, ub = joint_acceleration_bounds(q, v, q_min, q_max, v_max, T, brake=brake)
    assert np.all(np.isfinite(lb)) and np.all(np.isfinite(ub))
    assert np.all(lb <= ub)
    t = np.linspace(0.0, T, 201)[:, None]
    inside = (q > q_min) & (q < q_max) & (np.abs(v) <= v_max)
    resolved = lb == ub  # the limits could not all be met: a single braking value
    for a in (lb, ub, 0.5 * (lb + ub)):
        traj = q + v * t + 0.5 * a * t**2
        below_max = traj.max(axis=0) <= q_max + 1e-9
        above_min = traj.min(axis=0) >= q_min - 1e-9
        vel_ok = np.abs(v + a * T) <= v_max + 1e-9
        # where the limits can be met, every admissible a meets all of them over the horizon
        ok = inside & ~resolved
        assert np.all((below_max & above_min & vel_ok)[ok])
        # where they cannot, the limit being approached still holds over the whole horizon
        braking = inside & resolved
        assert np.all(below_max[braking & (v > 0)]) and np.all(above_min[braking & (v < 0)])


def test_joint_bounds_outside_the_limits_brake_back():
    # beyond the upper limit and still moving outwards: the bound pulls it back
    lb, ub = joint_acceleration_bounds([1.2], [1.0], [-1.0], [1.0], [2.0], 0.5)
    assert lb[0] <= ub[0] < 0.0
    assert 1.2 + 1.0 * 0.5 + 0.5 * ub[0] * 0.25 <= 1.0 + 1e-12
    lb, ub = joint_acceleration_bounds([-1.2], [0.0], [-1.0], [1.0], [2.0], 0.5)
    assert 0.0 < lb[0] <= ub[0]


def test_joint_bounds_with_acceleration_capability():
    lb, ub = joint_acceleration_bounds([0.99], [5.0], [-1.0], [1.0], [5.0], 0.2, a_max=10.0)
    assert -10.0 <= lb[0] <= ub[0] <= 10.0
    assert ub[0] == -10.0  # brakes with everything it has


def test_unbounded_joint():
    lb, ub = joint_acceleration_bounds([100.0], [1.0], [-np.inf], [np.inf], [2.0], 0.1)
    np.testing.assert_allclose([lb[0], ub[0]], [-30.0, 10.0])


# ---------------------------------------------------------------- bad input


def test_bad_shapes_raise_dimension_error(rng):
    n = 4
    solver = PriorityQP(n, ["a", "b"])
    A, b = rng.standard_normal((2, n)), np.ones(2)
    ok = (np.eye(n), np.zeros(n))
    cases = [
        ([(A[:, :3], b), ok], {}, r"levels\[0\]\.A: expected shape \(m, 4\), got \(2, 3\)"),
        ([(A, np.ones(3)), ok], {}, r"levels\[0\]\.b: expected shape \(2,\), got \(3,\)"),
        ([(A, b, np.ones(5)), ok], {}, r"levels\[0\]\.weights: expected shape \(2,\), got \(5,\)"),
        ([(A, b)], {}, r"levels: expected shape \(2,\) \(one entry per level\), got \(1,\)"),
        ([(A, b), ok], {"W": np.eye(3)}, r"W: expected shape \(4, 4\), got \(3, 3\)"),
        ([(A, b), ok], {"lb": np.zeros(3)}, r"lb: expected shape \(4,\), got \(3,\)"),
        ([(A, b), ok], {"G": np.ones((2, 3)), "u": np.ones(2)}, r"G: expected shape \(m, 4\), got"),
        ([(A, b), ok], {"G": np.ones((2, 4)), "u": np.ones(3)}, r"u: expected shape \(2,\), got \(3,\)"),
    ]
    for rows, kw, msg in cases:
        with pytest.raises(DimensionError, match=msg):
            solver.solve(rows, **kw)
    with pytest.raises(DimensionError, match=r"q_max: expected shape \(2,\), got \(3,\)"):
        joint_acceleration_bounds(np.zeros(2), np.zeros(2), -np.ones(2), np.ones(3), np.ones(2), 0.1)
    with pytest.raises(DimensionError, match=r"c: expected shape \(3,\), got \(2,\)"):
        torque_limit_rows(np.eye(3), np.zeros(2), np.ones(3))


def test_bad_parameters_raise_invalid_parameter(rng):
    with pytest.raises(InvalidParameter, match=r"damping of level 'a' = -0.1 is invalid"):
        LevelSpec("a", damping=-0.1)
    with pytest.raises(InvalidParameter, match="damping"):
        LevelSpec("a", damping="strong")
    with pytest.raises(InvalidParameter, match="damping_max"):
        AutoDamping(threshold=0.1, damping_max=-1.0)
    with pytest.raises(InvalidParameter, match="threshold"):
        AutoDamping(threshold=0.0)
    with pytest.raises(InvalidParameter, match="unique level names"):
        PriorityQP(3, ["a", "a"])
    with pytest.raises(InvalidParameter, match="at least one level"):
        PriorityQP(3, [])
    with pytest.raises(InvalidParameter, match="on_infeasible"):
        PriorityQP(3, ["a"], on_infeasible="ignore")  # type: ignore[arg-type]
    with pytest.raises(InvalidParameter, match="n = 0"):
        PriorityQP(0, ["a"])
    solver = PriorityQP(3, ["a"])
    with pytest.raises(InvalidParameter, match=r"weights\[1\]"):
        solver.solve([(np.eye(3), np.zeros(3), [1.0, 0.0, 1.0])])
    with pytest.raises(NonFiniteError, match=r"levels\[0\]\.b"):
        solver.solve([(np.eye(3), [0.0, np.nan, 0.0])])
    with pytest.raises(InvalidParameter, match="horizon"):
        joint_acceleration_bounds([0.0], [0.0], [-1.0], [1.0], [1.0], -0.1)
    with pytest.raises(InvalidParameter, match=r"q_min\[0\]"):
        joint_acceleration_bounds([0.0], [0.0], [1.0], [1.0], [1.0], 0.1)
    with pytest.raises(InvalidParameter, match=r"v_max\[0\]"):
        joint_acceleration_bounds([0.0], [0.0], [-1.0], [1.0], [-1.0], 0.1)


def test_results_are_frozen(rng):
    sol = PriorityQP(3, ["a"]).solve([(np.eye(3), np.ones(3))])
    assert isinstance(sol, StackSolution) and isinstance(sol.levels[0], LevelResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.levels[0].residual = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        sol.x[0] = 2.0
    assert sol.level("a") is sol.levels[0]
    assert sol.levels[0].solve_time > 0.0
    with pytest.raises(KeyError):
        sol.level("b")


def test_both_backends_give_the_same_stack_solution():
    """DAQP (the default) and ProxQP solve the same levels to the tolerance (docs/theory.md §9.3), with the
    box and the inequality rows active, on random 3-level stacks."""
    rng = np.random.default_rng(21)
    worst, active = 0.0, 0
    for _ in range(60):
        n = 6
        rows = [(rng.standard_normal((2, n)), 3 * rng.standard_normal(2)),
                (rng.standard_normal((3, n)), 3 * rng.standard_normal(3)), (np.eye(n), rng.standard_normal(n))]
        M = rng.standard_normal((n, n))
        W = M @ M.T + n * np.eye(n)
        kw = {"lb": -np.ones(n), "ub": np.ones(n), "G": rng.standard_normal((3, n)), "l": -np.ones(3),
              "u": np.ones(3)}
        sols = [PriorityQP(n, ["a", "b", "c"], backend=b).solve(rows, W=W, **kw) for b in ("daqp", "proxqp")]
        assert sols[0].feasible == sols[1].feasible and sols[0].best_effort == sols[1].best_effort
        active += any(lev.used_qp for lev in sols[0].levels)
        worst = max(worst, float(np.abs(sols[0].x - sols[1].x).max() / (1.0 + np.abs(sols[1].x).max())))
    assert active >= 40  # the QPs did the work, not the closed form
    assert worst < 1e-7, worst  # measured: 1.9e-8
    with pytest.raises(InvalidParameter, match="backend"):
        PriorityQP(3, ["a"], backend="osqp")


def test_daqp_exit_flags_are_named_as_the_installed_daqp_returns_them():
    """The DAQP slot names each exit flag (qp._backend.DAQP_STATUS): a time-limited solve returns DAQP's
    time-limit flag (−7 in daqp 0.11), which must read "time_limit_reached"; an infeasible box "primal_infeasible"."""
    import daqp

    from hybrid_impedance.qp._backend import DAQP_STATUS

    rng = np.random.default_rng(7)
    n = 60
    B = rng.standard_normal((n, n))
    A = rng.standard_normal((3 * n, n))
    sense = np.zeros(3 * n, dtype=np.intc)
    flag = daqp.solve(B @ B.T + np.eye(n), 10 * rng.standard_normal(n), A, np.ones(3 * n), -np.ones(3 * n), sense,
                      time_limit=1e-9)[2]
    assert DAQP_STATUS[int(flag)] == "time_limit_reached"
    flag = daqp.solve(np.eye(2), np.zeros(2), np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([-1.0, 2.0]),
                      np.array([-2.0, 1.0]), np.zeros(2, dtype=np.intc))[2]
    assert DAQP_STATUS[int(flag)] == "primal_infeasible"


def test_compiled_daqp_call_is_the_binding_bit_for_bit(monkeypatch):
    """The DAQP slot's compiled call of DAQP's C solver (qp._daqp_c, daqp 0.11's struct layout) gives exactly
    ``daqp.solve``'s solution, status and iterations, and its multipliers where it solves (the stack reads no failed
    solve's), cold and warm-started, with and without
    equalities and a box, on random QPs and on the stacks of random levels (where the kept rows are equalities);
    with another daqp version the slot falls back to the binding."""
    from hybrid_impedance.qp import _backend, _daqp_c

    assert _daqp_c.AVAILABLE  # daqp 0.11.0 is what the project installs
    rng = np.random.default_rng(18)
    for trial in range(120):
        n, n_eq, n_in, box = 7, int(rng.integers(0, 4)), int(rng.integers(0, 8)), bool(trial % 3)
        B = rng.standard_normal((n, n))
        P, g = B @ B.T + 0.1 * np.eye(n), 3 * rng.standard_normal(n)
        E, e = rng.standard_normal((n_eq, n)), rng.standard_normal(n_eq)
        C = rng.standard_normal((n_in, n))
        l, u = -rng.uniform(0.1, 2, n_in), rng.uniform(0.1, 2, n_in)
        lb, ub = -rng.uniform(0.2, 1, n), rng.uniform(0.2, 1, n)
        slots = [_backend.DaqpSlot(n, n_eq, n_in, box, 300) for _ in range(2)]
        for _ in range(3):  # the first solve cold, then warm from the slot's last solution
            out = []
            for use, slot in zip((True, False), slots, strict=True):
                monkeypatch.setattr(_backend, "USE_COMPILED_DAQP", use)
                out.append(slot.solve(P, g, E if n_eq else None, e if n_eq else None, C if n_in else None, l, u,
                                      lb if box else None, ub if box else None))
            (ok1, st1, it1, x1, z1), (ok2, st2, it2, x2, z2) = out
            assert (ok1, st1, it1) == (ok2, st2, it2)
            assert np.array_equal(x1, x2) and (np.array_equal(z1, z2) or not ok1)  # a failed solve's z: not read
            g = g + 0.1 * rng.standard_normal(n)
    worst = 0.0
    for _ in range(40):
        n = 6
        rows = [(rng.standard_normal((2, n)), 3 * rng.standard_normal(2)),
                (rng.standard_normal((3, n)), 3 * rng.standard_normal(3)), (np.eye(n), rng.standard_normal(n))]
        kw = {"lb": -np.ones(n), "ub": np.ones(n), "G": rng.standard_normal((3, n)), "l": -np.ones(3), "u": np.ones(3)}
        sols = []
        for use in (True, False):
            monkeypatch.setattr(_backend, "USE_COMPILED_DAQP", use)
            solver = PriorityQP(n, ["a", "b", "c"], backend="daqp")
            solver._compiled_levels = False  # the Python levels: the slots' call alone differs
            sols.append(solver.solve(rows, **kw))
        assert [lev.status for lev in sols[0].levels] == [lev.status for lev in sols[1].levels]
        worst = max(worst, float(np.abs(sols[0].x - sols[1].x).max()))
    assert worst == 0.0
    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.12.0")
    assert _daqp_c._load() is None  # an unknown layout: the binding


def test_compiled_levels_equal_the_python_levels():
    """The reference stack's levels compiled (``qp.stack_kernel.stack_levels``, DAQP's C solver per QP) give the
    Python levels' (``PriorityQP._stack``) statuses, flags and solution to round-off, on random stacks of 1 to 3
    levels with fixed and automatic damping, W = I and W = H-like, box and rows active or not, solved three times
    in a row as the rows move (the slots' warm starts), best effort included; a reset solver solves as a new one."""
    rng = np.random.default_rng(44)
    worst, qp_levels, best_effort = 0.0, 0, 0
    for trial in range(150):
        n, K = 7, int(rng.integers(1, 4))
        levels = [(rng.standard_normal((m, n)), 3 * rng.standard_normal(m), rng.uniform(0.5, 2.0, m))
                  for m in rng.integers(1, 7, K)]
        specs = [LevelSpec(f"l{k}", damping=AutoDamping(0.05, 1e-3) if rng.random() < 0.5 else 0.0)
                 for k in range(K)]
        B = rng.standard_normal((n, n))
        W = B @ B.T + n * np.eye(n) if trial % 3 else None
        kw = {"lb": -rng.uniform(0.05, 2.0, n), "ub": rng.uniform(0.05, 2.0, n)} if trial % 5 else {}
        if trial % 2:
            kw.update(G=rng.standard_normal((3, n)), l=-rng.uniform(0.1, 2.0, 3), u=rng.uniform(0.1, 2.0, 3))
            if trial % 5 and trial % 3 == 1:  # a row the box cannot meet: best effort softens the box
                kw["G"][0], kw["l"][0], kw["u"][0] = np.eye(n)[0], kw["ub"][0] + 0.5, np.inf
        compiled, python = PriorityQP(n, specs), PriorityQP(n, specs)
        python._compiled_levels = False
        for _ in range(3):
            a, b = compiled.solve(levels, W=W, **kw), python.solve(levels, W=W, **kw)
            assert [lev.status for lev in a.levels] == [lev.status for lev in b.levels]
            assert [lev.used_qp for lev in a.levels] == [lev.used_qp for lev in b.levels]
            assert (a.feasible, a.best_effort) == (b.feasible, b.best_effort)
            worst = max(worst, float(np.abs(a.x - b.x).max() / (1.0 + np.abs(b.x).max())))
            qp_levels += sum(lev.used_qp for lev in a.levels)
            best_effort += a.best_effort
            levels = [(A + 0.02 * rng.standard_normal(A.shape), bk, w) for A, bk, w in levels]
        compiled.reset()
        again = compiled.solve(levels, W=W, **kw)
        fresh = PriorityQP(n, specs).solve(levels, W=W, **kw)
        np.testing.assert_array_equal(again.x, fresh.x)
    assert qp_levels > 300 and best_effort > 20  # the QPs and best effort ran, not only the closed form
    assert worst < 1e-8, worst  # measured: 3.4e-10


def test_compiled_best_effort_equals_the_python_one():
    """Best effort compiled (``qp.stack_kernel.solve_levels``: the least-violation start, the box softened by the
    least amount the rows allow — inner box first, then the outer one — or the rows widened, the levels again)
    reports what the Python ``PriorityQP._solve_checked`` does: the levels' statuses (``not_run`` below a failure),
    QP use and feasibility, the solution's flags, the softened bounds (index, side, box; values to round-off) and
    q̈ to round-off, on random stacks whose box the rows cannot meet, with contradicting rows and outer boxes,
    each from a new solver."""
    rng = np.random.default_rng(45)
    worst, cases, softened, widened = 0.0, 0, 0, 0
    for trial in range(160):
        n, K = 7, int(rng.integers(1, 4))
        levels = [(rng.standard_normal((m, n)), 3 * rng.standard_normal(m), rng.uniform(0.5, 2.0, m))
                  for m in rng.integers(1, 7, K)]
        specs = [LevelSpec(f"l{k}", damping=AutoDamping(0.05, 1e-3) if rng.random() < 0.5 else 0.0)
                 for k in range(K)]
        B = rng.standard_normal((n, n))
        W = B @ B.T + n * np.eye(n) if trial % 3 else None
        lb, ub = -rng.uniform(0.05, 2.0, n), rng.uniform(0.05, 2.0, n)
        G, l, u = rng.standard_normal((3, n)), -rng.uniform(0.1, 2.0, 3), rng.uniform(0.1, 2.0, 3)
        kind = trial % 4
        if kind in (0, 1):  # a row the box cannot meet: the box gives way
            G[0], l[0], u[0] = np.eye(n)[trial % n], ub[trial % n] + 0.5, np.inf
        if kind == 2:  # two rows that contradict each other: they are widened
            G[1], l[1], u[1] = G[2], u[2] + 1.0, np.inf
        kw = {"lb": lb, "ub": ub, "G": G, "l": l, "u": u}
        if kind == 1:
            kw.update(outer_lb=1.3 * lb, outer_ub=1.3 * ub)
        compiled, python = PriorityQP(n, specs), PriorityQP(n, specs)
        python._compiled_levels = False
        a, b = compiled.solve(levels, W=W, **kw), python.solve(levels, W=W, **kw)
        assert [(lev.status, lev.used_qp, lev.feasible) for lev in a.levels] == [
            (lev.status, lev.used_qp, lev.feasible) for lev in b.levels]
        assert (a.feasible, a.best_effort) == (b.feasible, b.best_effort)
        assert [(s.index, s.side, s.box) for s in a.softened] == [(s.index, s.side, s.box) for s in b.softened]
        for sa, sb in zip(a.softened, b.softened, strict=True):
            assert sa.bound == sb.bound and sa.value == pytest.approx(sb.value, rel=1e-9, abs=1e-9)
        worst = max(worst, float(np.abs(a.x - b.x).max() / (1.0 + np.abs(b.x).max())))
        cases += a.best_effort
        softened += bool(a.softened)
        widened += a.best_effort and not a.softened
    assert cases > 100 and softened > 30 and widened > 50, (cases, softened, widened)  # measured: 120, 41, 79
    assert worst < 1e-8, worst  # measured: 3.6e-11
