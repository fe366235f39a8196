"""The compiled hot path of the QP stack equals the reference Python computation."""

from __future__ import annotations

import numpy as np
import pytest

import oracles
from hybrid_impedance import linalg
from hybrid_impedance.controllers import _adaptive_kernel, _ahic_kernel, _self_motion_kernel
from hybrid_impedance.qp import AutoDamping, LevelSpec, PriorityQP, joint_acceleration_bounds
from hybrid_impedance.qp import kernels as kern
from hybrid_impedance.subspaces import factor_metric
from hybrid_impedance.tasks import kernels as task_kernels


def _random_stack(rng, n, sizes):
    levels = []
    for m in sizes:
        A = rng.standard_normal((m, n))
        if m > 1 and rng.random() < 0.3:
            A[-1] = A[0] * 2.0  # a dependent row
        levels.append((A, rng.standard_normal(m), rng.uniform(0.5, 2.0, m)))
    return levels


def _pair(n, K, damping):
    specs = [LevelSpec(f"l{k}", damping=damping) for k in range(K)]
    fast, ref = PriorityQP(n, specs), PriorityQP(n, specs)
    ref._use_kernel = False
    return fast, ref


@pytest.mark.parametrize("damping", [0.0, 1e-3, "auto", AutoDamping(threshold=5.0, damping_max=0.1)])
@pytest.mark.parametrize("metric", ["I", "W"])
def test_kernel_equals_reference_stack(damping, metric):
    rng = np.random.default_rng(7)
    used = 0
    for trial in range(60):
        n = int(rng.integers(2, 9))
        K = int(rng.integers(1, 4))
        sizes = [int(rng.integers(0, n + 1)) for _ in range(K)]
        levels = _random_stack(rng, n, sizes)
        W = None
        if metric == "W":
            B = rng.standard_normal((n, n))
            W = B @ B.T + n * np.eye(n)
        kw = {}
        if trial % 3:
            width = rng.uniform(0.5, 50.0)
            kw = dict(lb=-width * np.ones(n), ub=width * np.ones(n))
        if trial % 2:
            G = rng.standard_normal((n, n))
            kw.update(G=G, l=-rng.uniform(1, 50, n), u=rng.uniform(1, 50, n))
        fast, ref = _pair(n, K, damping)
        a, b = fast.solve(levels, W=W, **kw), ref.solve(levels, W=W, **kw)
        np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-9)
        assert a.feasible == b.feasible and a.best_effort == b.best_effort
        for la, lb_ in zip(a.levels, b.levels, strict=True):
            assert (la.name, la.status, la.used_qp, la.feasible) == (lb_.name, lb_.status, lb_.used_qp, lb_.feasible)
            assert la.damping == pytest.approx(lb_.damping, rel=1e-9, abs=1e-12)
            assert la.residual == pytest.approx(lb_.residual, rel=1e-9, abs=1e-9)
        used += not any(lev.used_qp for lev in b.levels)
    assert used > 20  # most trials stay in closed form, so the kernel is exercised


def test_kernel_reports_fallback_and_inconsistency():
    n = 3
    A, b, w = np.eye(n), np.array([10.0, 0.0, 0.0]), np.ones(n)
    offs = np.array([0, n], dtype=np.int64)
    metric, damping = (np.zeros((1, 1)), False), (np.zeros(1, np.int64), np.zeros(1), np.zeros(1))
    rows = (np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros((0, n)), np.zeros(0))
    from hybrid_impedance.qp.solver import svd_cache

    def run(lb, ub):
        x, eps, res = np.empty(n), np.empty(1), np.empty(1)
        return kern.closed_form_stack((A, b, w, offs), metric, damping, (True, lb, ub, *rows),
                                      np.array([1e-9, 1e-8, 1e-8]), (x, eps, res), svd_cache(n)), x, res

    assert run(-np.ones(n), np.ones(n))[0] == kern.FALLBACK  # x = 10 leaves the box: ProxQP's job
    assert run(np.ones(n), -np.ones(n))[0] == kern.INCONSISTENT
    st, x, res = run(-20 * np.ones(n), 20 * np.ones(n))
    assert st == kern.OK and np.allclose(x, b) and res[0] < 1e-12


@pytest.mark.parametrize("shape", [(6, 7), (7, 1), (1, 7), (3, 3), (7, 7), (2, 5), (5, 2)])
def test_jacobi_svd_matches_lapack(shape):
    rng = np.random.default_rng(5)
    for trial in range(20):
        A = rng.standard_normal(shape)
        if trial % 4 == 1 and min(shape) > 1:
            A[-1] = 3.0 * A[0]  # rank deficient
        if trial % 4 == 2:
            A = A * np.logspace(0, -9, shape[1])  # graded columns
        ok, U, s, V = linalg.svd(A, 1e-11)
        assert ok
        s_ref = np.linalg.svd(A, compute_uv=False)
        k = min(shape)
        big = s_ref > 1e-10 * s_ref[0]  # numerically null directions are only resolved to ~1e-11 ‖A‖
        np.testing.assert_allclose(s[:k][big], s_ref[big], rtol=1e-10)
        assert np.all(s[:k][~big] <= 1e-10 * s_ref[0]) and np.all(s[k:] <= 1e-10 * s_ref[0])
        np.testing.assert_allclose(V.T @ V, np.eye(shape[1]), atol=1e-13)
        np.testing.assert_allclose(A @ V, U * s, atol=1e-12 * s_ref[0])


def test_trusted_entry_equals_public_solve():
    rng = np.random.default_rng(3)
    n = 7
    levels = _random_stack(rng, n, [6, 7])
    B = rng.standard_normal((n, n))
    W = B @ B.T + n * np.eye(n)
    M = factor_metric(W)
    lb, ub = -100 * np.ones(n), 100 * np.ones(n)
    G, l, u = W, -80 * np.ones(n), 80 * np.ones(n)
    for use_kernel in (True, False):
        s1, s2 = PriorityQP(n, ["a", "b"]), PriorityQP(n, ["a", "b"])
        s1._use_kernel = s2._use_kernel = use_kernel
        ref = s1.solve(levels, W=M, lb=lb, ub=ub, G=G, l=l, u=u)
        A = np.vstack([lev[0] for lev in levels])
        bb = np.concatenate([lev[1] for lev in levels])
        w = np.concatenate([lev[2] for lev in levels])
        offs = np.array([0, 6, 13], dtype=np.int64)
        got = s2.solve_trusted(A, bb, w, offs, np.asfortranarray(M.L), lb, ub, G, l, u)
        np.testing.assert_allclose(got.x, ref.x, rtol=1e-10, atol=1e-10)
        assert [lev.used_qp for lev in got.levels] == [lev.used_qp for lev in ref.levels]


def test_svd_cache_returns_the_same_decomposition():
    from hybrid_impedance.qp.solver import svd_cache

    rng = np.random.default_rng(9)
    cache = svd_cache(7)
    A = rng.standard_normal((6, 7))
    first = linalg.svd_cached(A, 1e-11, *cache)
    assert cache[4][0] == 1
    again = linalg.svd_cached(A.copy(), 1e-11, *cache)  # a hit: equal bits
    for x, y in zip(first[1:], again[1:], strict=True):
        np.testing.assert_array_equal(x, y)
    B = A.copy()
    B[2, 3] += 1e-15
    for _ in range(30):  # misses, each started from the last V (the next steps' rows): SVDs of B
        B = B + 1e-3 * rng.standard_normal(B.shape)
        ok, U, s, V = linalg.svd_cached(B, 1e-11, *cache)
        assert ok
        np.testing.assert_array_equal(cache[0][:6], B)  # stored
        cold = linalg.svd(B, 1e-11)
        np.testing.assert_allclose(s, cold[2], rtol=1e-12, atol=1e-10 * s[0])
        np.testing.assert_allclose((U * s) @ V.T, B, atol=1e-13 * s[0])
        np.testing.assert_allclose(V.T @ V, np.eye(7), atol=1e-13)
        np.testing.assert_allclose(np.abs(U[:, :6].T @ cold[1][:, :6]), np.eye(6), atol=1e-9)  # up to sign
    big = rng.standard_normal((20, 7))  # larger than the buffers: computed, not stored
    np.testing.assert_array_equal(linalg.svd_cached(big, 1e-11, *cache)[2], linalg.svd(big, 1e-11)[2])
    np.testing.assert_array_equal(cache[0][:6], B)


def test_joint_bounds_kernel_equals_reference():
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = 5
        lo = rng.uniform(-3, -0.5, n)
        hi = rng.uniform(0.5, 3, n)
        if rng.random() < 0.2:
            lo[0], hi[1] = -np.inf, np.inf
        q = rng.uniform(-3.5, 3.5, n)
        v = rng.uniform(-5, 5, n) * (rng.random(n) < 0.9)
        vm = rng.uniform(0.0, 4.0, n)
        if rng.random() < 0.2:
            vm[2] = np.inf
        T = float(rng.uniform(0.002, 0.2))
        Tv = float(rng.uniform(0.002, 0.2))
        ref_lb, ref_ub = oracles.joint_acceleration_bounds(q, v, lo, hi, vm, T, Tv)
        lb, ub = np.empty(n), np.empty(n)
        kern.joint_bounds(q, v, lo, hi, vm, np.full(n, np.inf), T, Tv, lb, ub)  # the horizon rule: bit for bit
        np.testing.assert_array_equal(lb, ref_lb)
        np.testing.assert_array_equal(ub, ref_ub)
        public = joint_acceleration_bounds(q, v, lo, hi, vm, T, velocity_horizon=Tv)  # the kernel, validated
        np.testing.assert_array_equal(public.lb, ref_lb)
        np.testing.assert_array_equal(public.ub, ref_ub)
        brake = rng.uniform(1.0, 100.0, n)  # viable bounds: the roots differ from the oracle's in rounding only
        if rng.random() < 0.2:
            brake[3] = np.inf
        ref_lb, ref_ub = oracles.joint_acceleration_bounds(q, v, lo, hi, vm, T, Tv, brake)
        kern.joint_bounds(q, v, lo, hi, vm, brake, T, Tv, lb, ub)
        np.testing.assert_allclose(lb, ref_lb, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ub, ref_ub, rtol=1e-9, atol=1e-9)
        public = joint_acceleration_bounds(q, v, lo, hi, vm, T, velocity_horizon=Tv, brake=brake)
        np.testing.assert_array_equal(public.lb, lb)
        np.testing.assert_array_equal(public.ub, ub)


# -- the controllers' compiled pieces against their reference computations ---------------------------


def _panda_case():
    import hybrid_impedance as hi
    from hybrid_impedance import tasks as T

    R = hi.load_robot("panda")
    q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
    return hi, R, q0, _panda_main(R), [[T.PostureTask(q0)]]


def _panda_main(R):
    """The Panda benchmark's pose task: 10 N down, the other five axes in motion control."""
    from hybrid_impedance import tasks as T

    return T.HybridTask(R, kind="pose", selection=(1, 1, 0, 1, 1, 1), force=(0, 0, -10, 0, 0, 0),
                        mass=[2, 2, 2, 0.2, 0.2, 0.2], damping=[60, 60, 200, 6, 6, 6],
                        stiffness=[400, 400, 0, 40, 40, 40])


@pytest.mark.parametrize("metric", ["H", "I"])
def test_self_motion_level_kernel_equals_reference(metric):
    hi, R, q0, main, extra = _panda_case()
    from hybrid_impedance.linalg import cholesky as cholesky_lower

    ctrl = hi.AHICSelfMotion(R, main, extra, metric=metric)
    rng = np.random.default_rng(2)
    q = q0.copy()
    ctrl.compute(0.0, q, np.zeros(7), np.array([0, 0, -10.0]))  # the first step: the reference, canonical V
    for _ in range(1, 30):
        q = q + 0.01 * rng.standard_normal(7)
        v = 0.3 * rng.standard_normal(7)
        st = hi.RobotState(R, q, v)
        qd_r = 0.2 * rng.standard_normal(7)
        prev = ctrl._V_sm.copy()
        J_N, b_N = ctrl._self_motion_rows(st, qd_r, cholesky_lower(st.H))
        V_fast = ctrl._V_sm.copy()
        ctrl._V_sm = prev
        J_ref, b_ref, _ = ctrl._self_motion_level(st, qd_r)
        np.testing.assert_allclose(ctrl._V_sm, V_fast, atol=1e-10)
        # both from SVDs of J equal to rounding (the kernel's warm-started from the last step's V):
        # J_N = D⁻¹(W V)ᵀ carries their difference amplified by the conditioning (≈ 1e-9 here)
        np.testing.assert_allclose(J_N, J_ref, rtol=1e-8, atol=1e-8 * np.abs(J_ref).max())
        np.testing.assert_allclose(b_N, b_ref, rtol=1e-8, atol=1e-9 * (1 + np.abs(b_ref).max()))


@pytest.mark.parametrize("friction", [False, True])
def test_adaptive_torque_affine_equals_regressor_form(friction):
    hi, R, q0, main, extra = _panda_case()
    wrong = R.with_scaled_inertia([1.3, 0.8, 1.1, 0.9, 1.2, 0.7, 1.05])
    ctrl = hi.AdaptiveAHIC(wrong, main, extra, friction=friction)
    rng = np.random.default_rng(4)
    q, v = q0.copy(), np.zeros(7)
    for k in range(20):
        ctrl.compute(0.002 * k, q, v, np.array([0, 0, -10.0]))
        q = q + 0.002 * v
        v = v + 0.05 * rng.standard_normal(7)
        st = hi.RobotState(wrong, q, v)
        qd_r = 0.2 * rng.standard_normal(7)
        G, c = ctrl._torque_affine(st, qd_r)
        G_ref, c_ref = ctrl._torque_affine_reference(st, qd_r)
        np.testing.assert_allclose(G, G_ref, rtol=1e-10, atol=1e-11)
        np.testing.assert_allclose(c, c_ref, rtol=1e-10, atol=1e-10)
    assert not np.array_equal(ctrl.estimates[:70], ctrl.a0)  # the estimates moved


def test_pseudo_inertia_kernel_matches_pinocchio():
    import pinocchio as pin

    rng = np.random.default_rng(8)
    pi = rng.standard_normal(10 * 200)
    pi[::10] = np.abs(pi[::10]) + 0.1
    ok = np.empty(200, dtype=np.bool_)
    _adaptive_kernel.pseudo_inertia_above(pi, 1e-8, ok)
    for b in range(200):
        Jm = pin.PseudoInertia.FromDynamicParameters(pi[10 * b : 10 * b + 10]).toMatrix()
        assert ok[b] == (np.linalg.eigvalsh(Jm).min() > 1e-8)


@pytest.mark.parametrize("cls", ["AHIC", "AHICSelfMotion", "AdaptiveAHIC"])
def test_controller_fast_path_equals_reference_solves(cls):
    """The controllers with the compiled cascade give the torques of the Python reference stack.

    AHIC also on steps where tight torque limits are active (ProxQP through the trusted entry).
    The self-motion controllers are compared on a gentle cycle where every level is in closed
    form: with tight limits their first level runs ProxQP to ``max_iter`` (as before this fast
    path), whose unconverged output amplifies the last-bit differences of any two computations.
    """
    hi, R, q0, _, _ = _panda_case()
    from hybrid_impedance import tasks as T

    limits = hi.Limits(tau_scale=0.2) if cls == "AHIC" else hi.Limits()

    def make(use_kernel):
        m = _panda_main(R)
        c = getattr(hi, cls)(R, m, [[T.PostureTask(q0)]], limits=limits)
        solvers = [c.stack.solver] + [getattr(c, a) for a in ("_vel_solver", "_acc_solver") if hasattr(c, a)]
        for s in solvers:
            s._use_kernel = use_kernel
        return c

    fast, ref = make(True), make(False)
    rng = np.random.default_rng(6)
    q, v = q0.copy(), np.zeros(7)
    omega = 2 * np.pi * (1 + np.arange(7) % 3) / 1.024
    used_qp = 0
    for k in range(40):
        F = np.array([0.0, 0.0, -10.0]) * (1 + 0.05 * rng.standard_normal())
        tau_f = fast.compute(0.002 * k, q, v, F)
        tau_r = ref.compute(0.002 * k, q, v, F)
        np.testing.assert_allclose(tau_f, tau_r, rtol=1e-8, atol=1e-8)
        used_qp += any(lev.used_qp for lev in fast.last.extras["solution"].levels)
        if cls == "AHIC":
            q = q + 0.002 * v
            v = v + 0.2 * rng.standard_normal(7)
        else:
            phase = omega * 0.002 * (k + 1) + np.arange(7)
            q, v = q0 + 2e-3 * np.sin(phase), 2e-3 * omega * np.cos(phase)
    if cls == "AHIC":
        assert used_qp > 0  # the ProxQP branch of the trusted entry ran too


def test_fast_task_rows_equal_validated_rows():
    hi, R, q0, main, extra = _panda_case()
    from hybrid_impedance.linalg import cholesky as cholesky_lower
    from hybrid_impedance.tasks import TaskContext

    ctrl = hi.AHIC(R, main, [[extra[0][0]], [hi.tasks.JointLimitTask(R, 3, upper=-2.1, margin=0.2)]])
    rng = np.random.default_rng(1)
    for k in range(10):
        q = q0 + 0.01 * rng.standard_normal(7)
        st = hi.RobotState(R, q, 0.1 * rng.standard_normal(7))
        ctx = TaskContext(0.01 * k, st, np.array([[0.0, 0.0, -9.0]]))
        slow, fast = ctrl.stack.rows(ctx), ctrl.stack.rows_trusted(ctx, cholesky_lower(st.H))
        for ls, lf in zip(slow, fast, strict=True):
            for (ts, rs, ks), (tf, rf, kf) in zip(ls, lf, strict=True):
                assert ts is tf and (rs is None) == (rf is None)
                np.testing.assert_allclose(kf.z, ks.z, rtol=1e-12, atol=1e-14)
                np.testing.assert_allclose(kf.J, ks.J, rtol=1e-12, atol=1e-14)
                if rs is not None:
                    np.testing.assert_allclose(rf.A, rs.A, rtol=1e-12, atol=1e-14)
                    np.testing.assert_allclose(rf.b, rs.b, rtol=1e-11, atol=1e-12)
                    np.testing.assert_array_equal(rf.weights, rs.weights)


def test_compiled_target_step_equals_step_by_step():
    from hybrid_impedance.controllers.self_motion import TargetState

    hi, R, q0, main, extra = _panda_case()
    ctrl = hi.AHICSelfMotion(R, main, extra)
    ctrl.compute(0.0, q0, np.zeros(7), np.array([0, 0, -10.0]))
    rng = np.random.default_rng(3)
    kin = main.kinematics(hi.RobotState(R, q0 + 0.01, 0.1 * np.ones(7)), 0.01)
    forces = np.array([[0.0, 0.0, -9.0]])
    ctrl._forces = forces
    for _ in range(10):
        z, zd = rng.standard_normal(6) * 0.01, rng.standard_normal(6) * 0.1
        a = TargetState(z.copy(), zd.copy())
        b = TargetState(z.copy(), zd.copy())
        ctrl._targets[main.name] = a
        _, zdd_fast = ctrl._target_kin(main, kin, 0.01, 0.002)
        _, zdd_ref = ctrl._target_kin_steps(main, kin, b, 0.01, 0.002)
        np.testing.assert_allclose(a.z, b.z, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(a.zdot, b.zdot, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(zdd_fast, zdd_ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("friction", [False, True])
def test_adaptive_law_regressor_equals_slotine_li(friction):
    hi, R, q0, main, extra = _panda_case()
    from hybrid_impedance.controllers.self_motion import References

    ctrl = hi.AdaptiveAHIC(R, main, extra, friction=friction)
    rng = np.random.default_rng(12)
    st = hi.RobotState(R, q0, 0.3 * rng.standard_normal(7))
    ref = References(qd_r=0.2 * rng.standard_normal(7), qdd_r=rng.standard_normal(7))
    ctrl._ff = np.zeros(7)
    ctrl._t_now = 0.0
    ctrl._torque_affine(st, ref.qd_r)  # remembers the polarisation bracket for the law
    seen = {}
    ctrl._adapt = lambda Y, s: seen.setdefault("Y", Y)
    ctrl._law(st, ref, st.v - ref.qd_r)
    Y = ctrl.regressor(st, ref)
    np.testing.assert_allclose(seen["Y"], Y, rtol=1e-12, atol=1e-12 * np.abs(Y).max())


def _planar_square_case():
    """planar_3r with an xytheta main task: m = n = 3, no self-motion (r = 0)."""
    import hybrid_impedance as hi
    from hybrid_impedance import tasks as T

    R = hi.load_robot("planar_3r")
    q0 = np.array([0.3, -1.2, -0.9])
    main = T.HybridTask(R, kind="xytheta", selection=(1, 0, 1), force=(0, -20, 0), mass=5,
                        damping=(224, 1414, 20), stiffness=(2500, 0, 100))
    return hi, R, q0, main, [[T.PostureTask(q0)]]


def _assert_same_levels(fast, ref):
    """Two StackSolutions report the same levels: names, statuses, ProxQP use, residuals, damping."""
    lf, lr = fast.levels, ref.levels
    assert [(a.name, a.status, a.used_qp) for a in lf] == [(b.name, b.status, b.used_qp) for b in lr]
    for a, b in zip(lf, lr, strict=True):
        assert a.residual == pytest.approx(b.residual, rel=1e-6, abs=1e-8)
        assert a.damping == pytest.approx(b.damping, rel=1e-8, abs=1e-12)


def _walk(q0, seed, steps=40):
    """(t, q, v) of a seeded random walk from (q0, 0) at 500 Hz, the states the compiled-step tests replay."""
    rng = np.random.default_rng(seed)
    q, v = q0.copy(), np.zeros(q0.shape[0])
    for k in range(steps):
        yield 0.002 * k, q, v
        q = q + 0.002 * v
        v = 0.9 * v + 0.05 * rng.standard_normal(q0.shape[0])


_COMPILED_VARIANTS = {
    "default": ("panda", "AHICSelfMotion", {}),
    "K_D=H": ("panda", "AHICSelfMotion", {"K_D": ("H", 5.0)}),
    "friction": ("panda", "AHICSelfMotion", {"friction": (0.2, 0.05)}),
    "metric=I": ("panda", "AHICSelfMotion", {"metric": "I"}),
    "no limits": ("panda", "AHICSelfMotion", {"limits": None}),
    "adaptive": ("panda", "AdaptiveAHIC", {"friction": True}),
    "r=0": ("planar", "AHICSelfMotion", {}),
}


@pytest.mark.parametrize("variant", sorted(_COMPILED_VARIANTS))
def test_compiled_self_motion_step_equals_reference_path(variant):
    """The compiled stages (whole step, or both stacks around AdaptiveAHIC's torque model) give
    the torques, references and level results of the reference path, step after step."""
    robot, cls, kw = _COMPILED_VARIANTS[variant]
    hi, R, q0, main, extra = _panda_case() if robot == "panda" else _planar_square_case()
    import copy

    fast = getattr(hi, cls)(R, main, extra, **kw)
    ref = getattr(hi, cls)(R, copy.deepcopy(main), copy.deepcopy(extra), **kw)
    assert fast._compiled == ("stages" if cls == "AdaptiveAHIC" else "step")
    ref._compiled, ref._fused = None, False  # every step by the reference path
    fast._fused = False  # the stages around the task rows (as for a subclass with its own rows)
    calls, needs_qp, vel_qp = [], [], []
    original = fast._references_reference
    fast._references_reference = lambda *a: calls.append(1) or original(*a)
    ref_original = ref._references_reference

    def ref_path(*a):
        out = ref_original(*a)
        needs_qp.append(any(lev.used_qp for sol in (out.velocity, out.acceleration) for lev in sol.levels))
        vel_qp.append(any(lev.used_qp for lev in out.velocity.levels))
        return out

    ref._references_reference = ref_path
    n = R.nv
    F = np.array([0.0, 0.0, -10.0]) if robot == "panda" else np.array([0.0, -20.0, 0.0])
    for t, q, v in _walk(q0, 11):
        tau_f = fast.compute(t, q, v, F)
        tau_r = ref.compute(t, q, v, F)
        np.testing.assert_allclose(tau_f, tau_r, rtol=1e-8, atol=1e-8 * (1 + np.abs(tau_r).max()))
        ef, er = fast.last.extras, ref.last.extras
        assert er["velocity_qp"] == float(vel_qp[-1])  # reported, so that benchmarks count it
        for key in ("qd_r", "qdd_r"):
            np.testing.assert_allclose(ef[key], er[key], rtol=1e-8, atol=1e-8 * (1 + np.abs(er[key]).max()))
        _assert_same_levels(ef["solution"], er["solution"])
    # the reference path ran where ProxQP was needed and, with self-motion (r > 0), at the first step
    # (no previous basis to align to)
    first = int(n > main.m)
    assert len(calls) == first + sum(needs_qp[first:])
    assert sum(needs_qp) < 20  # most steps by the compiled stages


def _ahic_case(variant):
    """(robot, main task, additional levels, AHIC keywords, force reading) of a compiled-step variant."""
    import hybrid_impedance as hi
    from hybrid_impedance import tasks as T

    if variant.startswith("planar"):
        R = hi.load_robot("planar_3r")
        q0 = np.array([0.3, -1.2, -0.9])
        if variant == "planar xytheta":
            main = T.HybridTask(R, kind="xytheta", selection=(1, 0, 1), force=(0, -20, 0), mass=5,
                                damping=(224, 1414, 20), stiffness=(2500, 0, 100))
        else:  # xy in a rotated constraint frame
            c, s = np.cos(0.4), np.sin(0.4)
            main = T.HybridTask(R, kind="xy", frame=[[c, -s, 0], [s, c, 0], [0, 0, 1]], selection=(1, 0),
                                force=(0, -15), mass=3, damping=(100, 300), stiffness=(900, 0))
        return R, q0, main, [[T.PostureTask(q0, gain=5.0, damping=2.0)]], {}, np.array([0.0, -20.0, 0.0])
    R = hi.load_robot("panda")
    q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
    main = _panda_main(R)
    levels = [[T.PostureTask(q0, gain=20.0, damping=10.0)]]
    kw, F = {}, np.array([0.0, 0.0, -10.0])
    if variant == "panda metric=I":
        kw = {"metric": "I"}
    elif variant == "panda weighted":
        kw = {"formulation": "weighted"}
    elif variant == "panda no limits":
        kw, F = {"limits": None}, None
    elif variant == "panda tight torques":
        kw = {"limits": hi.Limits(tau_scale=0.12)}
    elif variant == "panda manipulability":
        levels = [[T.ManipulabilityTask(gain=2.0, damping=1.0, weight=2.0)], levels[0]]
    elif variant.startswith("panda collisions"):
        import coal
        import pinocchio as pin

        box = hi.Obstacle("box", coal.Box(0.2, 0.2, 0.2),
                          lambda t: (pin.SE3(np.eye(3), np.array([0.55, -0.25 + 0.5 * t, 0.3])),
                                     np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])))
        d_s = 0.1338 if variant.endswith("binding") else 0.02  # binding: the hand's pairs with link 5 are at 0.1338 m
        kw = {"limits": hi.Limits(collisions=hi.CollisionModel(R, [box]), safety_distance=d_s)}
    elif variant == "panda position frame":
        c, s = np.cos(0.3), np.sin(0.3)
        main = T.HybridTask(R, kind="position", frame=[[1, 0, 0], [0, c, -s], [0, s, c]], selection=(1, 1, 0),
                            force=(0, 0, -10), mass=2, damping=(60, 60, 200), stiffness=(400, 400, 0))
    return R, q0, main, levels, kw, F


_AHIC_VARIANTS = ["panda", "panda metric=I", "panda weighted", "panda no limits", "panda tight torques",
                  "panda manipulability", "panda position frame", "planar xytheta", "planar xy frame",
                  "panda collisions", "panda collisions binding"]


class _KernelSpy:
    """A kernel module as one controller module sees it, with some of its functions replaced."""

    def __init__(self, module, **spies):
        self._module = module
        self.__dict__.update(spies)

    def __getattr__(self, name):
        return getattr(self._module, name)


def _spy_on_kernels(monkeypatch, controller, kernels, **spies):
    """Replace functions of ``controllers.<kernels>`` for the calls ``controllers.<controller>`` makes.

    Only the controller module's reference is replaced, never the kernel module's globals: the
    other kernels of that module call these functions too, and one compiled while a spy sat in
    the module would try to compile the spy (the result would depend on the compile order)."""
    import importlib

    module = importlib.import_module(f"hybrid_impedance.controllers.{controller}")
    monkeypatch.setattr(module, kernels, _KernelSpy(getattr(module, kernels), **spies))


@pytest.mark.parametrize("variant", _AHIC_VARIANTS)
def test_compiled_ahic_step_equals_reference_path(variant, monkeypatch):
    """AHIC's compiled step (``controllers._ahic_kernel.ahic_step``) gives the reference path's torques, q̈, level
    results, errors and desired forces step after step; where the closed form declines, the compiled step runs
    the QP levels itself (without collision rows; best effort and collision rows: the reference path)."""
    import copy

    import hybrid_impedance as hi

    R, q0, main, levels, kw, F = _ahic_case(variant)
    fast = hi.AHIC(R, main, levels, **kw)
    ref = hi.AHIC(R, copy.deepcopy(main), copy.deepcopy(levels), **kw)
    ref._use_compiled = False
    statuses, qp_statuses = [], []
    original = _ahic_kernel.ahic_step

    def spy(*a):
        (qp_statuses if len(a) > 5 else statuses).append(original(*a))
        return (qp_statuses if len(a) > 5 else statuses)[-1]

    _spy_on_kernels(monkeypatch, "ahic", "_ahic_kernel", ahic_step=spy)
    used_qp = []
    rows_needed = []
    for t, q, v in _walk(q0, 5):
        tau_f = fast.compute(t, q, v, F)
        tau_r = ref.compute(t, q, v, F)
        rows_needed.append(kern.ROWS_NEEDED in statuses)
        statuses[:] = [s for s in statuses if s != kern.ROWS_NEEDED]  # (then called again with the exact rows)
        np.testing.assert_allclose(tau_f, tau_r, rtol=1e-9, atol=1e-9 * (1 + np.abs(tau_r).max()))
        ef, er = fast.last.extras, ref.last.extras
        assert ef.keys() == er.keys()
        np.testing.assert_allclose(ef["qdd"], er["qdd"], rtol=1e-9, atol=1e-9 * (1 + np.abs(er["qdd"]).max()))
        _assert_same_levels(ef["solution"], er["solution"])
        used_qp.append(any(lev.used_qp for lev in er["solution"].levels))
        assert fast.last.errors.keys() == ref.last.errors.keys()
        for key, val in ref.last.errors.items():
            np.testing.assert_allclose(fast.last.errors[key], val, rtol=1e-9, atol=1e-12, equal_nan=True)
        np.testing.assert_array_equal(fast.last.force_desired, ref.last.force_desired)
        assert [e.split(":")[0] for e in fast.last.events] == [e.split(":")[0] for e in ref.last.events]
    assert len(statuses) == 40  # every step tried the closed form
    assert [s != kern.OK for s in statuses] == used_qp  # and left it exactly where a QP was needed
    # there, without collision rows, the compiled step ran the QP levels itself (qp.stack_kernel.stack_levels)
    fallbacks = sum(s == kern.FALLBACK for s in statuses)
    assert len(qp_statuses) == (0 if "collisions" in variant else fallbacks)
    if variant == "panda collisions":
        assert not any(rows_needed)  # the bounds certified the rows at every step
    if variant == "panda collisions binding":
        assert sum(rows_needed) > 0
    if variant in ("panda tight torques", "panda collisions binding"):
        assert 0 < sum(used_qp) < 40
    else:
        assert sum(used_qp) <= 20  # the compiled step did most of them


def _scale(obj, name, factor):
    setattr(obj, name, factor * getattr(obj, name))


#: Configuration changes between two steps (case of :func:`_ahic_case`, applied to a controller), each of
#: which the compiled steps' cached arguments (``_revision``) must see: assignments, arrays changed in
#: place, a reset.
_CHANGES = {
    "main K": ("panda", lambda c: _scale(c.main, "K", 1.5)),
    "main B": ("panda", lambda c: _scale(c.main, "B", 0.7)),
    "main M": ("panda", lambda c: _scale(c.main, "M", 2.0)),
    "main weight": ("panda weighted", lambda c: setattr(c.main, "weight", 3.0)),
    "main S": ("panda", lambda c: setattr(c.main, "S", np.diag([0.0, 1.0, 0.0, 1.0, 1.0, 1.0]))),
    "F_d assigned": ("panda", lambda c: setattr(c.main, "force_desired", 1.5 * c.main.force_desired)),
    "F_d in place": ("panda", lambda c: c.main.force_desired.__imul__(1.5)),
    "K in place": ("panda", lambda c: c.main.K.__imul__(1.2)),
    "posture gain": ("panda", lambda c: setattr(c.stack.levels[1][0], "gain", 35.0)),
    "posture in place": ("panda", lambda c: c.stack.levels[1][0].posture.__iadd__(0.05)),
    "posture assigned": ("panda", lambda c: setattr(c.stack.levels[1][0], "posture",
                                                    c.stack.levels[1][0].posture - 0.05)),
    "limits": ("panda", lambda c: setattr(c.stack, "limits", __import__("hybrid_impedance").Limits(tau_scale=0.12))),
    "reset": ("panda", lambda c: c.reset()),
}


#: Changes the self-motion controllers' torques do not depend on over this walk (none of their paths:
#: the change could not show a stale cache), and the weighted formulation they do not have.
_NO_EFFECT = {("AHICSelfMotion", c) for c in ("main weight", "main K", "main S", "reset", "K in place")} | {
    ("AdaptiveAHIC", c) for c in ("main weight", "main K", "main S", "reset", "K in place")}


@pytest.mark.parametrize(("family", "change"), [
    (family, change) for family in ("AHIC", "AHICSelfMotion", "AdaptiveAHIC") for change in sorted(_CHANGES)
    if (family, change) not in _NO_EFFECT])
def test_compiled_step_sees_configuration_changes(family, change):
    """A change of a task, the stack, the solver or the limits between two steps is seen by the next
    compiled step, whose constant arguments are gathered once per configuration (``ahic._StepArgs``):
    it agrees with the reference path (which reads everything each step) before and after the change,
    and the configuration does not change while the steps run (the arguments are gathered once)."""
    import copy

    import hybrid_impedance as hi
    from hybrid_impedance._revision import revision

    variant, apply = _CHANGES[change]
    R, q0, main, levels, kw, F = _ahic_case(variant)
    F = 1.3 * F  # a force error: the self-motion controllers' integrated targets then move with the gains
    if family == "AHICSelfMotion" and change == "limits":  # 0.12 leaves the closed form in every step here
        apply = lambda c: setattr(c.stack, "limits", hi.Limits(tau_scale=0.85))  # noqa: E731
    pristine = copy.deepcopy((main, levels))
    cls = getattr(hi, family)
    fast = cls(R, main, levels, **kw)
    ref = cls(R, copy.deepcopy(main), copy.deepcopy(levels), **kw)
    if family == "AHIC":
        ref._use_compiled = False
    else:
        ref._fused = False
    taus, gathered = [], []
    for i, (t, q, v) in enumerate(_walk(q0, 9, steps=12)):
        if i == 6:
            apply(fast)
            apply(ref)
        r0 = revision()
        tau_f, tau_r = fast.compute(t, q, v, F), ref.compute(t, q, v, F)
        if i not in (0, 6):
            assert revision() == r0  # a step changes no configuration
        gathered.append(fast._args)
        tol = 1e-5 if family != "AHIC" and change == "limits" else 1e-9  # (ProxQP where the closed form declines)
        np.testing.assert_allclose(tau_f, tau_r, rtol=tol, atol=tol * (1 + np.abs(tau_r).max()))
        np.testing.assert_array_equal(fast.last.force_desired, ref.last.force_desired)
        taus.append(tau_f)
    assert gathered[2] is gathered[5] and gathered[5].ready  # one gathering for steps 1 to 5
    # gathered again after an assignment or reset; an array changed in place is read in place
    assert (gathered[6] is gathered[5]) == ("in place" in change)
    # and the change changed the torque (else the test could not tell a stale cache)
    probe = cls(R, *pristine, **kw)
    for t, q, v in _walk(q0, 9, steps=12):
        tau_p = probe.compute(t, q, v, F)
    assert np.abs(tau_p - taus[-1]).max() > 1e-6


def test_compiled_ahic_step_applies_only_to_library_tasks():
    """A user task, a subclass that changes the law, or a non-diagonal M: the reference path."""
    import hybrid_impedance as hi
    from hybrid_impedance import tasks as T

    R, q0, main, levels, _, F = _ahic_case("panda")
    assert hi.AHIC(R, main, levels)._compiled_plan() is not None

    class Height(T.Task):
        def kinematics(self, state, t):
            J = state.tip_jacobian[2:3]
            return T.TaskKinematics(z=state.tip_position[2:3], J=J, drift=state.tip_drift[2:3], zdot=J @ state.v)

        def target(self, kin, t, forces):
            return 25.0 * (0.4 - kin.z) - 10.0 * kin.zdot

    assert hi.AHIC(R, main, [[Height()], *levels])._compiled_plan() is None

    class Louder(hi.AHIC):
        def _feedforward(self, rows):
            return 2.0 * super()._feedforward(rows)

    assert Louder(R, main, levels)._compiled_plan() is None
    ctrl = hi.AHIC(R, T.HybridTask(R, kind="pose", mass=np.full((6, 6), 0.1) + np.eye(6)), levels)
    ctrl.compute(0.0, q0, np.zeros(7), F)
    assert ctrl._compiled_plan() is not None and ctrl.main._Mdiag is None  # the plan holds, the step declines
    ctrl.stack.levels.append([Height()])  # a level added later is seen
    assert ctrl._compiled_plan() is None


_FUSED_VARIANTS = {
    "panda": {}, "panda K_D=H": {"K_D": ("H", 5.0)}, "panda friction": {"friction": (0.2, 0.05)},
    "panda metric=I": {}, "panda no limits": {}, "panda tight torques": {}, "panda manipulability": {},
    "panda position frame": {}, "planar xytheta": {}, "planar xy frame": {},
    "adaptive panda": {"friction": True, "gamma": 5.0}, "adaptive panda K_D=H": {"K_D": ("H", 5.0)},
    "adaptive planar xytheta": {},
}


@pytest.mark.parametrize("variant", sorted(_FUSED_VARIANTS))
def test_compiled_self_motion_task_step_equals_reference_path(variant, monkeypatch):
    """AHICSelfMotion's whole step in one compiled call
    (``controllers._self_motion_kernel.self_motion_task_step``: task rows, integrated target,
    both stacks, law) gives the reference path's torques, references, level results, errors and
    extras step after step, the first one included (its self-motion basis aligned to the canonical one), and
    finishes every step itself: where the reference path leaves the closed form, the kernel runs DAQP's QP levels
    (with ProxQP, which has none, it declines exactly there)."""
    import copy

    import hybrid_impedance as hi

    adaptive = variant.startswith("adaptive ")
    R, q0, main, levels, kw, F = _ahic_case(variant.removeprefix("adaptive "))
    kw = {**kw, **_FUSED_VARIANTS[variant]}
    if variant == "panda tight torques":  # 0.12 leaves the closed form in every step here
        kw["limits"] = hi.Limits(tau_scale=0.85)
    cls = hi.AdaptiveAHIC if adaptive else hi.AHICSelfMotion
    fast = cls(R, main, levels, **kw)
    ref = cls(R, copy.deepcopy(main), copy.deepcopy(levels), **kw)
    assert fast._fused and fast._compiled == ("stages" if adaptive else "step")
    ref._fused = False
    statuses = []
    name = "self_motion_task_front" if adaptive else "self_motion_task_step"  # (front: then the stage's status)
    original = getattr(_self_motion_kernel, name)
    stage = _self_motion_kernel.acceleration_stage

    def counted(*a):
        out = original(*a)
        statuses.append(out if not adaptive else out[0] if out[0] != kern.OK else None)
        return out

    def counted_stage(*a):
        out = stage(*a)
        if statuses and statuses[-1] is None:
            statuses[-1] = out
        return out

    staged, in_fast = [], [False]  # a step the whole call declined goes straight to the reference path
    stages = _self_motion_kernel.self_motion_step
    _spy_on_kernels(monkeypatch, "self_motion", "_self_motion_kernel", **{
        name: counted, "acceleration_stage": counted_stage,
        "self_motion_step": lambda *a: staged.append(in_fast[0]) or stages(*a)})
    used_qp, finished = [], []
    compute_fused = fast._compute_fused

    def fused(*a, **k):  # whether the compiled step finished the step (else the reference path ran)
        out = compute_fused(*a, **k)
        finished.append(out is not None)
        return out

    fast._compute_fused = fused
    for t, q, v in _walk(q0, 5):
        in_fast[0] = True
        tau_f = fast.compute(t, q, v, F)
        in_fast[0] = False
        tau_r = ref.compute(t, q, v, F)
        ef, er = fast.last.extras, ref.last.extras
        # the reference path left the closed form (ProxQP, or a level it found infeasible without one)
        used_qp.append(er["velocity_qp"] == 1.0
                       or any(lev.used_qp or lev.status != "solved" for lev in er["solution"].levels))
        # closed-form steps agree to rounding; ProxQP on an infeasible level (both controllers run the
        # same Python path there) to its iterative accuracy, up to 1e-6 relative here
        tol = 1e-5 if used_qp[-1] else 1e-9
        np.testing.assert_allclose(tau_f, tau_r, rtol=tol, atol=tol * (1 + np.abs(tau_r).max()))
        assert ef.keys() == er.keys()
        for key in ("qd_r", "qdd_r", "qdd"):
            np.testing.assert_allclose(ef[key], er[key], rtol=tol, atol=tol * (1 + np.abs(er[key]).max()))
        assert ef["velocity_qp"] == er["velocity_qp"]
        if not used_qp[-1]:  # (an infeasible level's ProxQP status may differ from such inputs)
            _assert_same_levels(ef["solution"], er["solution"])
        assert fast.last.errors.keys() == ref.last.errors.keys()
        for key, val in ref.last.errors.items():
            np.testing.assert_allclose(fast.last.errors[key], val, rtol=tol, atol=1e-12 if tol < 1e-6 else tol,
                                       equal_nan=True)
        np.testing.assert_array_equal(fast.last.force_desired, ref.last.force_desired)
        for key, tgt in ref._targets.items():
            np.testing.assert_allclose(fast._targets[key].z, tgt.z, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(fast._targets[key].zdot, tgt.zdot, rtol=1e-9, atol=1e-12)
        if adaptive:
            np.testing.assert_allclose(fast.estimates, ref.estimates, rtol=tol, atol=1e-12)
            np.testing.assert_array_equal(ef["a_hat"], fast.estimates)
    assert len(statuses) == 40
    assert not any(staged)
    in_step = fast._vel_solver.compiled_levels and fast._acc_solver.compiled_levels
    assert [not f for f in finished] == ([False] * 40 if in_step else used_qp)
    assert 40 - sum(used_qp) >= 5  # the closed form ran
    if variant == "panda tight torques":
        assert sum(used_qp) > 0


@pytest.mark.parametrize("gamma", ["diagonal", "full"])
@pytest.mark.parametrize("sigma, dead_zone", [(0.0, 0.0), (0.5, 0.0), (0.0, 10.0), (0.3, 0.05)])
def test_adapt_kernel_equals_python_update(sigma, dead_zone, gamma):
    """The update law (``_adaptive_kernel.adapt_estimates``, behind ``AdaptiveAHIC._adapt``) equals the
    written-out oracle and its projection, for a diagonal and a full Γ."""
    hi, R, _q0, main, extra = _panda_case()
    from hybrid_impedance.controllers.adaptive import project_consistent

    # the law and the consistency projection (bounds=None: EstimateBounds has its own test, and these random
    # estimates, 0.01 off in every parameter, lie outside the default bounds of the Panda's light wrist)
    ctrl = hi.AdaptiveAHIC(R, main, extra, sigma=sigma, dead_zone=dead_zone, gamma=50.0, bounds=None)
    rng = np.random.default_rng(21)
    p, nb = ctrl.estimates.size, ctrl.a0.size
    if gamma == "full":
        A = rng.standard_normal((p, p))
        ctrl.Gamma = ctrl.Gamma + 1e-3 * (A @ A.T) / p
        assert ctrl._gamma_diagonal() is None
    for trial in range(20):
        est = ctrl._a0_full + 0.01 * rng.standard_normal(p)
        Y = rng.standard_normal((7, p))
        s = 0.2 * rng.standard_normal(7)
        dt = 2e-3 * (1 + 40 * (trial % 4 == 3))  # some steps push bodies out of the consistent set
        want = oracles.adaptation_step(est, Y, s, ctrl.Gamma, sigma, ctrl._a0_full, dt, dead_zone)
        want[:nb] = project_consistent(want[:nb])
        ctrl.estimates, ctrl._t_adapt, ctrl._t_now = est.copy(), 0.0, dt
        ctrl._adapt(Y, s)
        np.testing.assert_allclose(ctrl.estimates, want, rtol=1e-12, atol=1e-12)
        if trial == 0 and dead_zone < 1.0:  # the law moved the estimates
            assert np.max(np.abs(ctrl.estimates - est)) > 1e-9
    bad = ctrl.estimates.copy()
    ctrl.dead_zone = 0.0
    ctrl._t_adapt, ctrl._t_now = 0.0, 1e300
    ctrl._adapt(np.full((7, p), 1e300), np.ones(7))  # a non-finite update is refused
    np.testing.assert_array_equal(ctrl.estimates, bad)


def test_pose_error_kernel_matches_pinocchio_log3():
    """The compiled pose error T [p_d − x; log3(R_d Rᵀ)] against NumPy and pinocchio.log3 (also near π)."""
    import pinocchio as pin

    rng = np.random.default_rng(31)
    out = np.empty(6)
    for trial in range(200):
        R_d = pin.exp3(rng.standard_normal(3))
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = np.pi - 10.0 ** rng.uniform(-8, -1) if trial % 4 == 0 else rng.uniform(0, np.pi)
        R = pin.exp3(angle * axis).T @ R_d  # R_d Rᵀ = exp(angle · axis)
        p, x = rng.standard_normal(3), rng.standard_normal(3)
        Rf = pin.exp3(rng.standard_normal(3))
        T = np.kron(np.eye(2), Rf.T)
        want = np.concatenate([p - x, pin.log3(R_d @ R.T)])
        task_kernels.pose_error(p, x, R_d, R, T, False, out)
        np.testing.assert_allclose(out, T @ want, atol=1e-9)
        task_kernels.pose_error(p, x, R_d, R, np.eye(6), True, out)
        np.testing.assert_allclose(out, want, atol=1e-9)


def test_closed_form_solution_levels_are_made_on_first_read():
    """A closed-form StackSolution builds its LevelResults when read; it pickles and prints as any."""
    import pickle

    import hybrid_impedance as hi

    rng = np.random.default_rng(4)
    qp = hi.qp.PriorityQP(5, [hi.qp.LevelSpec("a"), hi.qp.LevelSpec("b", damping="auto")])
    A1, A2 = rng.standard_normal((2, 5)), rng.standard_normal((3, 5))
    b1, b2 = rng.standard_normal(2), rng.standard_normal(3)
    sol = qp.solve([(A1, b1), (A2, b2)])
    assert "_levels" not in sol.__dict__
    assert isinstance(sol, hi.qp.StackSolution)
    assert [lev.name for lev in sol.levels] == ["a", "b"] and sol.levels is sol.levels
    assert all(lev.status == "solved" and not lev.used_qp for lev in sol.levels)
    assert sol.levels[0].residual == pytest.approx(np.linalg.norm(A1 @ sol.x - b1), abs=1e-12)
    assert sol.levels[1].residual == pytest.approx(np.linalg.norm(A2 @ sol.x - b2), rel=1e-12)
    back = pickle.loads(pickle.dumps(sol))
    assert back.levels == sol.levels and np.array_equal(back.x, sol.x)
    assert "levels=(LevelResult(name='a'" in repr(sol)


def test_priority_qp_reset_forgets_the_warm_starts():
    """After ``reset()`` a solver answers exactly as a new one: the first level's SVD no longer starts
    from the last step's (closed-form problems, where the answer is deterministic bit for bit)."""
    from hybrid_impedance.qp import LevelSpec, PriorityQP

    rng = np.random.default_rng(8)
    specs = [LevelSpec("a", damping="auto"), "b"]
    A0 = rng.standard_normal((4, 7))

    def levels():
        return [(A0 + 0.01 * rng.standard_normal((4, 7)), rng.standard_normal(4)), (np.eye(7), rng.standard_normal(7))]

    used = PriorityQP(7, specs)
    for _ in range(5):
        used.solve(levels())
    probe = levels()
    warm = used.solve(probe)
    used.reset()
    again = used.solve(probe)
    new = PriorityQP(7, specs).solve(probe)
    assert all(lev.status == "solved" and not lev.used_qp for lev in new.levels)
    np.testing.assert_array_equal(again.x, new.x)
    # the warm-started answer is the same up to rounding, but not bit for bit: the reset is what makes it so
    np.testing.assert_allclose(warm.x, new.x, rtol=1e-8, atol=1e-10)
    assert not np.array_equal(warm.x, new.x)


@pytest.mark.parametrize("sigma_ratio", [1e-1, 1e-5])
def test_self_motion_level_kernel_keeps_the_basis_through_a_rank_drop(sigma_ratio):
    """The compiled self-motion level's basis V is ``compute_null_space_basis``'s (the reference
    path's ``NullSpaceBasis``) also where J drops rank: with σ_m ≤ RANK_TOL σ_1 the lost row's
    direction joins the candidates and the previous basis is projected onto them (§1.5)."""
    from hybrid_impedance.controllers import _self_motion_kernel
    from hybrid_impedance.qp.solver import svd_cache
    from hybrid_impedance.subspaces import compute_null_space_basis

    rng = np.random.default_rng(11)
    m, n = 3, 7
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    W, _ = np.linalg.qr(rng.normal(size=(n, n)))
    J = U @ np.diag([2.0, 1.0, 2.0 * sigma_ratio]) @ W[:, :m].T  # σ_3 / σ_1 = sigma_ratio
    V_prev = compute_null_space_basis(J + 0.05 * rng.normal(size=(m, n)))  # a nearby earlier basis
    V, J_N, h_N = np.empty((n, n - m)), np.empty((n - m, n)), np.empty(n - m)
    ok = _self_motion_kernel.self_motion_level(
        J, np.zeros((m, n)), (np.zeros((0, 0)), False, np.zeros((0, 0)), False), np.zeros(n), V_prev,
        np.array([0.04, 0.05, 1e-12]), (V, J_N, h_N), (svd_cache(n), svd_cache(n)), None)
    assert ok
    np.testing.assert_allclose(V, compute_null_space_basis(J, V_prev), atol=1e-9)


@pytest.mark.parametrize("variant", ["panda collisions", "panda collisions binding"])
def test_certified_collision_rows_give_the_exact_rows_step_bit_for_bit(variant, monkeypatch):
    """AHIC's compiled step with its collision rows certified through bounds gives, bit for bit, the step of a twin
    whose bounds never certify (every step asks for the exact rows: ROWS_NEEDED, then ``collision_rows``)."""
    import copy

    import hybrid_impedance as hi
    from hybrid_impedance.tasks.stack import TaskStack

    R, q0, main, levels, kw, F = _ahic_case(variant)
    fast = hi.AHIC(R, main, levels, **kw)
    limits = kw["limits"]
    exact = hi.AHIC(R, copy.deepcopy(main), copy.deepcopy(levels),
                    limits=hi.Limits(collisions=hi.CollisionModel(R, list(limits.collisions.obstacles)),
                                     safety_distance=limits.safety_distance))
    original = TaskStack.certified_rows

    def never(self, q, v, t):
        out = original(self, q, v, t)
        if self is exact.stack:
            W, d, rate, drift, d_s, a = out
            return W, np.full_like(d, 1e-4), rate, drift, d_s, a  # within 1 mm: l_max = inf
        return out

    monkeypatch.setattr(TaskStack, "certified_rows", never)
    for t, q, v in _walk(q0, 5):
        np.testing.assert_array_equal(fast.compute(t, q, v, F), exact.compute(t, q, v, F))
        np.testing.assert_array_equal(fast.last.extras["qdd"], exact.last.extras["qdd"])


def _same(a, b):
    """Equal bit for bit: arrays, None, or nested tuples/lists of them and of _Constraints."""
    from hybrid_impedance.qp.solver import _Constraints

    if isinstance(a, _Constraints):
        for name in ("lb", "ub", "G", "l", "u", "outer"):
            _same(getattr(a, name), getattr(b, name))
        return
    if a is None or b is None:
        assert a is None and b is None
        return
    if isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
        return
    np.testing.assert_array_equal(a, b)
    assert a.shape == b.shape


def test_trusted_problem_is_the_checked_one_bit_for_bit_and_refers_bad_inputs_to_the_checks():
    """``PriorityQP._trusted_problem`` (one compiled check) builds what ``_rows``, ``_metric`` and
    ``_constraints`` build from the same inputs, bit for bit, with and without box, outer box, rows and metric;
    any input those checks refuse makes it decline, and ``solve_trusted`` then raises their error."""
    from hybrid_impedance.errors import InvalidParameter, NonFiniteError

    rng = np.random.default_rng(31)
    n = 7
    s = PriorityQP(n, ["a", "b"])
    levels = _random_stack(rng, n, [6, 7])
    A = np.vstack([lev[0] for lev in levels])
    b = np.concatenate([lev[1] for lev in levels])
    w = np.concatenate([lev[2] for lev in levels])
    offs = np.array([0, 6, 13], dtype=np.int64)
    B = rng.standard_normal((n, n))
    Lw = np.linalg.cholesky(B @ B.T + n * np.eye(n))
    lb, ub = -rng.uniform(1, 2, n), rng.uniform(1, 2, n)
    lb[2] = -np.inf
    G, l, u = rng.standard_normal((4, n)), -np.ones(4), np.full(4, np.inf)
    outer = (2 * lb, 2 * ub)
    cases = [(None, lb, ub, G, l, u, outer), (Lw, lb, ub, G, l, u, None), (Lw, None, None, G, l, u, None),
             (None, lb, None, None, None, None, None), (Lw, None, ub, G, None, u, (None, 3 * ub)),
             (None, None, None, None, None, None, None)]
    for L, lb_, ub_, G_, l_, u_, out in cases:
        got = s._trusted_problem(A, b, w, offs, L, lb_, ub_, G_, l_, u_, out)
        assert got is not None
        o_lb, o_ub = (None, None) if out is None else out
        levels_in = [(A[offs[k]:offs[k + 1]], b[offs[k]:offs[k + 1]], w[offs[k]:offs[k + 1]]) for k in range(2)]
        want = (s._rows(levels_in), *s._metric(None if L is None else (L, True)),
                s._constraints(lb_, ub_, G_, l_, u_, o_lb, o_ub))
        _same(got, want)
    bad = {"A": (A.copy(), 3, 4, np.nan, NonFiniteError), "b": (b.copy(), 5, None, np.inf, NonFiniteError),
           "w": (w.copy(), 2, None, 0.0, InvalidParameter), "lb": (lb.copy(), 1, None, np.nan, NonFiniteError),
           "G": (G.copy(), 1, 2, np.inf, NonFiniteError), "L": (Lw.copy(), 0, 6, np.nan, NonFiniteError),
           "Ldiag": (Lw.copy(), 3, 3, -1.0, InvalidParameter)}
    for name, (arr, i, j, value, err) in bad.items():
        if j is None:
            arr[i] = value
        else:
            arr[i, j] = value
        args = dict(A=A, b=b, w=w, offs=offs, L=Lw, lb=lb, ub=ub, G=G, l=l, u=u)
        args["L" if name.startswith("L") else name] = arr
        assert s._trusted_problem(*args.values(), None) is None, name
        with pytest.raises(err):
            s.solve_trusted(*args.values())


def test_reset_keeps_daqp_slots_and_solves_as_a_new_solver():
    """``PriorityQP.reset`` forgets every warm start but keeps DAQP's slots (no new buffers): after it, a solve
    equals a new solver's first solve bit for bit, where without the reset the warm start is used."""
    rng = np.random.default_rng(32)
    n = 7
    levels = _random_stack(rng, n, [6, 7])
    box = (-0.05 * np.ones(n), 0.05 * np.ones(n))  # tight: the levels need the QPs
    s = PriorityQP(n, ["a", "b"], backend="daqp")
    first = s.solve(levels, lb=box[0], ub=box[1])
    assert any(lev.used_qp for lev in first.levels)
    slots = dict(s._cache._slots)
    made = s.qp_count
    moved = [(A + 0.01 * rng.standard_normal(A.shape), b, wt) for A, b, wt in levels]
    s.solve(moved, lb=box[0], ub=box[1])
    s.reset()
    assert s.qp_count == made and all(s._cache._slots[k] is v for k, v in slots.items())
    again = s.solve(levels, lb=box[0], ub=box[1])
    fresh = PriorityQP(n, ["a", "b"], backend="daqp").solve(levels, lb=box[0], ub=box[1])
    np.testing.assert_array_equal(again.x, fresh.x)
    np.testing.assert_array_equal(again.x, first.x)
    assert [lev.iterations for lev in again.levels] == [lev.iterations for lev in fresh.levels]



def _assert_same_report(fast, ref, tau_f, tau_r, tol: float, arrays: bool):
    """A compiled step reports what the reference path does: τ (to 1e-9 relative), every float extra (and with
    ``arrays`` every float-array extra) to ``tol``, the solution's levels (status, QP use, feasibility), flags and
    softened bounds, and the events. Returns the compiled step's solution."""
    np.testing.assert_allclose(tau_f, tau_r, rtol=1e-9, atol=1e-9 * (1 + np.abs(tau_r).max()))
    ef, er = fast.last.extras, ref.last.extras
    assert ef.keys() == er.keys()
    for key, val in er.items():
        if "time" in key:
            continue
        if isinstance(val, float):
            assert ef[key] == pytest.approx(val, rel=tol, abs=tol), key
        elif arrays and isinstance(val, np.ndarray):
            np.testing.assert_allclose(ef[key], val, rtol=tol, atol=tol * (1 + np.abs(val).max()), err_msg=key)
    sf, sr = ef["solution"], er["solution"]
    assert [(lev.status, lev.used_qp, lev.feasible) for lev in sf.levels] == [
        (lev.status, lev.used_qp, lev.feasible) for lev in sr.levels]
    assert (sf.feasible, sf.best_effort) == (sr.feasible, sr.best_effort)
    assert [(b.index, b.side, b.box) for b in sf.softened] == [(b.index, b.side, b.box) for b in sr.softened]
    assert fast.last.events == ref.last.events
    return sf


def test_compiled_ahic_step_runs_best_effort_itself():
    """On the bounded states of the benchmarks (``benchmarks.cases.bound_states``: one bound, several, the torque
    rows, an infeasible level), each from a reset, AHIC's compiled step solves every state itself — the QP levels
    and best effort inside ``ahic_step`` — and reports what the reference path does: torques, q̈, every float
    extra, the solution's levels (status, QP use, feasibility), flags and softened bounds, and the events."""
    from benchmarks import cases as C

    import hybrid_impedance as hi

    s = C.setup("panda")
    fast = hi.AHIC(s.robot, C._main_task(s), [[hi.tasks.PostureTask(s.q0)]])
    ref = hi.AHIC(s.robot, C._main_task(s), [[hi.tasks.PostureTask(s.q0)]])
    ref._use_compiled = False
    calls = []
    original = _ahic_kernel.ahic_step

    def spy(*a):
        calls.append((len(a) > 5, original(*a)))
        return calls[-1][1]

    best = softened = 0
    for _, t, q, v, F in C.bound_states(s):
        fast.reset()
        ref.reset()
        _ahic_kernel.ahic_step = spy
        try:
            tau_f = fast.compute(t, q, v, F)
        finally:
            _ahic_kernel.ahic_step = original
        tau_r = ref.compute(t, q, v, F)
        assert calls[-1] == (calls[-1][0], kern.OK)  # the compiled step finished the step
        sf = _assert_same_report(fast, ref, tau_f, tau_r, 1e-9, arrays=False)
        best += sf.best_effort
        softened += bool(sf.softened)
    assert sum(qp for qp, _ in calls) >= 40 and best >= 16 and softened >= 16, (len(calls), best, softened)


@pytest.mark.parametrize("family", ["AHICSelfMotion", "AdaptiveAHIC"])
def test_compiled_self_motion_steps_solve_bounded_states_themselves(family):
    """The whole compiled steps of AHICSelfMotion and AdaptiveAHIC solve the bounded states of the benchmarks
    (``benchmarks.cases.bound_states``) themselves — the velocity stack's QP levels, the acceleration stack's QP
    levels and best effort inside the kernel — from a reset (the self-motion basis aligned to the canonical one)
    and one step after another state, plus plain states from a reset; and they report what the reference path
    does: torques, every float and float-array extra (``velocity_qp``, the levels, the estimates), the
    solution's levels (status, QP use, feasibility), its flags and softened bounds, and the events."""
    from benchmarks import cases as C

    import hybrid_impedance as hi

    s = C.setup("panda")
    cls = getattr(hi, family)
    fast, ref = (cls(s.robot, C._main_task(s), [[hi.tasks.PostureTask(s.q0)]]) for _ in range(2))
    ref._use_compiled = False
    finished = []
    compute_fused = fast._compute_fused

    def spy(*a, **k):
        out = compute_fused(*a, **k)
        finished.append(out is not None)
        return out

    fast._compute_fused = spy
    cyc = C.StateCycle(s)
    plain = [cyc.next() for _ in range(8)]
    runs = [[(t, q, v, F)] for _, t, q, v, F in C.bound_states(s)]
    runs += [[(t - 1e-3, q, np.zeros_like(v), F), (t, q, v, F)] for _, t, q, v, F in C.bound_states(s)[::2]]
    runs += [[state] for state in plain]
    counts = {"velocity_qp": 0, "best": 0, "softened": 0}
    for run in runs:
        fast.reset()
        ref.reset()
        for t, q, v, F in run:
            tau_f, tau_r = fast.compute(t, q, v, F), ref.compute(t, q, v, F)
        assert finished[-1]  # the compiled step finished the step
        sf = _assert_same_report(fast, ref, tau_f, tau_r, 1e-8, arrays=True)
        counts["velocity_qp"] += fast.last.extras["velocity_qp"] == 1.0
        counts["best"] += sf.best_effort
        counts["softened"] += bool(sf.softened)
    assert counts["velocity_qp"] >= 30 and counts["best"] >= 40 and counts["softened"] >= 40, counts
