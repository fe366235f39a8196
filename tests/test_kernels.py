"""The compiled kernels (linalg.py, subspaces/kernels.py, controllers/_exhic_kernel.py) against
independent references: LAPACK/NumPy factorisations, ``pinocchio.log3``, and the ExHIC
law composed from the library's pure-Python building blocks
(``compute_extended_task_space``, ``compute_drifts``; docs/theory.md §1–§4)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
import oracles
from hybrid_impedance import linalg
from hybrid_impedance.linalg import log3
from hybrid_impedance.scenarios.seed001 import seed001_arm
from hybrid_impedance.subspaces import Metric, compute_drifts, compute_extended_task_space
from hybrid_impedance.subspaces import kernels as K
from hybrid_impedance.tasks.kernels import KIND_CODES, task_error
from hybrid_impedance.trajectories import Circle

PANDA = hi.load_robot("panda")
PLANAR = seed001_arm()
PANDA_Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
PLANAR_Q0 = np.array([0.3, -1.2, -0.9])


# -- factorisations -----------------------------------------------------------


@pytest.mark.parametrize("shape", [(7, 6), (13, 6), (6, 6), (5, 1), (9, 4)])
def test_householder_qr_matches_lapack(rng, shape):
    X = rng.normal(size=shape)
    Q, R, R_inv, ok = linalg.qr_factor(X)
    Q_ref, R_ref = np.linalg.qr(X)  # LAPACK dgeqrf/dorgqr: same sign convention
    assert ok
    np.testing.assert_allclose(R, R_ref, atol=1e-12 * np.abs(R_ref).max())
    np.testing.assert_allclose(Q, Q_ref, atol=1e-12)
    np.testing.assert_allclose(R @ R_inv, np.eye(shape[1]), atol=1e-12)
    assert np.all(np.tril(R, -1) == 0.0)


def _product_in_order(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B with each entry summed over k in order from 0.0, in plain Python floats (the roundings ``mm``
    promises)."""
    out = np.empty((A.shape[0], B.shape[1]))
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += float(A[i, k]) * float(B[k, j])
            out[i, j] = s
    return out


def test_small_product_is_the_in_order_sum_bit_for_bit(rng):
    """``linalg.mm`` below BLAS's threshold: 96 shapes with p ≤ 6, q ≤ 7, s ≤ 9 (the 4-column blocks and the
    remainder), strided operands and signed zeros, bit for bit the in-order sum."""
    for p, q, s in [(p, q, s) for p in (0, 1, 3, 6) for q in (0, 1, 5, 7) for s in (0, 1, 2, 4, 5, 9)]:
        A, B = rng.normal(size=(q, p)).T, rng.normal(size=(q, s)) * 10.0 ** rng.integers(-6, 6, size=(q, s))
        if q and s:
            A[:, 0], B[0, 0] = 0.0, -0.0  # −0.0 + 0.0 terms: the sign of an exact zero sum
        for a in (A, np.ascontiguousarray(A)):
            got, ref = linalg.mm(a, B), _product_in_order(a, B)
            assert got.shape == (p, s)
            assert np.array_equal(got, ref) and np.array_equal(np.signbit(got), np.signbit(ref)), (p, q, s)


def test_qr_factor_flags_rank_deficiency(rng):
    X = rng.normal(size=(7, 3))
    X[:, 2] = X[:, 0] - 2 * X[:, 1]
    assert not linalg.qr_factor(X)[3]
    assert not linalg.qr_factor(np.full((4, 2), np.nan))[3]
    assert linalg.qr_factor(np.zeros((4, 0)))[3]  # no columns: trivially full rank


def test_cholesky_and_solves(rng):
    A = rng.normal(size=(6, 6))
    S = A @ A.T + 0.1 * np.eye(6)
    L, ok = linalg.cholesky_lower(S)
    assert ok
    np.testing.assert_allclose(L, np.linalg.cholesky(S), atol=1e-12)
    b = rng.normal(size=6)
    np.testing.assert_allclose(linalg.spd_solve(S, b), np.linalg.solve(S, b), rtol=1e-10)
    assert not linalg.cholesky_lower(-S)[1]
    B = rng.normal(size=(6, 3))
    np.testing.assert_allclose(linalg.solve_lower(L, B), np.linalg.solve(L, B), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(linalg.solve_lower_t(L, B), np.linalg.solve(L.T, B), rtol=1e-10, atol=1e-12)


def test_aligned_null_basis_is_the_procrustes_transport(rng):
    J = rng.normal(size=(6, 7))
    prev = hi.subspaces.canonical_null_space_basis(J)
    J2 = J + 1e-3 * rng.normal(size=J.shape)
    V = K.null_basis_aligned(J2, prev, 0.0)
    np.testing.assert_allclose(V, hi.subspaces.compute_null_space_basis(J2, prev), atol=1e-12)
    J3 = rng.normal(size=(4, 7))  # r = 3: polar factor by SVD
    prev3 = hi.subspaces.canonical_null_space_basis(J3)
    J4 = J3 + 1e-3 * rng.normal(size=J3.shape)
    np.testing.assert_allclose(K.null_basis_aligned(J4, prev3, 0.0),
                               hi.subspaces.compute_null_space_basis(J4, prev3), atol=1e-12)


@pytest.mark.parametrize("robot", ["panda", "planar"])
@pytest.mark.parametrize("metric", ["H", "I"])
@pytest.mark.parametrize("k", [0, 1, 2])
@pytest.mark.parametrize("lam", [0.0, 0.05])
def test_extended_task_space_equals_the_dense_formulas(rng, robot, metric, k, lam):
    """``compute_extended_task_space`` (the kernel behind it) against the textbook formulas of
    docs/theory.md §1–§3 (``tests/oracles.py``), for W = H and W = I, k force rows, with and
    without damping."""
    R, q0 = (PANDA, PANDA_Q0) if robot == "panda" else (PLANAR, PLANAR_Q0)
    st = R.state(q0 + 0.1 * rng.normal(size=R.nq), rng.normal(size=R.nv) * 0.3)
    J = st.tip_jacobian[:2] if robot == "planar" else st.tip_jacobian  # planar: the xy rows (n − m = 1)
    m = J.shape[0]
    H = st.H
    W = Metric.from_cholesky(st.H_cho) if metric == "H" else Metric.identity(R.nv)
    V = hi.subspaces.canonical_null_space_basis(J)
    E = rng.normal(size=(k, m))
    N = hi.subspaces.canonical_null_space_basis(E) if k else np.eye(m)
    got = compute_extended_task_space(J, W, W if metric == "H" else H, V, E, N, damping=lam)
    ref = oracles.extended_task_space(J, W.W, H, V, E, N, damping=lam, consistent=metric == "H")
    assert got.dynamically_consistent == (metric == "H")
    for name in ("J_pinv M M_inv W_inv_Jt J_N WV E_P E_F_sharp J_P J_F J_E J_E_inv Lam_P Lam_F Lam_N").split():
        expected = getattr(ref, name)
        np.testing.assert_allclose(getattr(got, name), expected, rtol=1e-9,
                                   atol=1e-9 * max(1.0, np.abs(expected).max(initial=0.0)), err_msg=name)


# -- SO(3) log and task errors --------------------------------------------------


def test_log3_matches_pinocchio(rng):
    angles = np.concatenate([rng.uniform(0, np.pi, 200), [0.0, 1e-9, 1e-5, 1e-3, np.pi - 1e-4, np.pi - 1e-7]])
    for theta in angles:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.exp3(theta * axis)
        w_ref = pin.log3(R)
        w = log3(np.ascontiguousarray(R))
        if theta > np.pi - 1e-3:  # ±axis·π are the same rotation: compare the rotations
            np.testing.assert_allclose(pin.exp3(w), R, atol=1e-6)
            assert abs(np.linalg.norm(w) - np.linalg.norm(w_ref)) < 1e-6
        else:
            np.testing.assert_allclose(w, w_ref, atol=1e-10)


def test_task_error_kinds():
    R = pin.exp3(np.array([0.0, 0.0, 0.3]))
    x, p_d = np.array([0.1, 0.2, 0.3]), np.array([0.15, 0.1, 0.2])
    R_d = pin.exp3(np.array([0.1, -0.2, 0.4]))
    np.testing.assert_allclose(task_error(KIND_CODES["xy"], p_d, x, R_d, R, 0.0), (p_d - x)[:2])
    e1 = task_error(KIND_CODES["xytheta"], p_d, x, R_d, R, 0.3 + 2 * np.pi - 0.1)  # wrapped angle
    np.testing.assert_allclose(e1, [*(p_d - x)[:2], -0.1], atol=1e-12)
    np.testing.assert_allclose(task_error(KIND_CODES["position"], p_d, x, R_d, R, 0.0), p_d - x)
    np.testing.assert_allclose(task_error(KIND_CODES["pose"], p_d, x, R_d, R, 0.0)[3:], pin.log3(R_d @ R.T), atol=1e-12)


# -- the compiled ExHIC step against the law composed in Python ---------------------


def reference_torque(ctrl: hi.ExHIC, t, q, v, F, F_prev=None) -> np.ndarray:
    """ExHIC's τ (docs/theory.md §4.2) from the public pure-Python blocks, with the bases the
    controller used at that step; ``F_prev``: the previous step's reading (``None``: the first step with
    these surfaces in contact), whose tangential change the fed-forward force F̂ leads by."""
    st = ctrl.robot.state(q, v)
    rows = list(ctrl.task.rows)
    J, Jdot = st.tip_jacobian[rows], st.tip_jacobian_dot[rows]
    x = st.tip_position
    active = [c for c, on in enumerate(ctrl.contacts) if on]
    k = len(active)
    E_F, E_Fdot = np.zeros((0, ctrl.m)), None
    if k:  # a row n̂_cᵀ per surface in contact (Ė_F = ṅ_cᵀ)
        geo = [ctrl.surfaces[c].normal_rate(x, st.tip_velocity[:3], t) for c in active]
        E_F = np.array([ctrl._task_vector(n) for n, _ in geo])
        if any(not isinstance(ctrl.surfaces[c], hi.Plane) for c in active):
            E_Fdot = np.array([ctrl._task_vector(nd) for _, nd in geo])
    H = Metric.from_cholesky(st.H_cho)
    W = H if ctrl.metric == "H" else Metric.identity(ctrl.robot.nv)
    V, N = ctrl.null_space_basis, ctrl._N.basis
    lam = ctrl.last.extras["damping"]
    ets = compute_extended_task_space(J, W, H, V, E_F, N, damping=lam)
    p_d, pd_dot, pd_ddot = ctrl._traj(t)
    if k == 1:  # the closest point of the controller's surface model
        surf = ctrl.surfaces[active[0]]
        if isinstance(surf, hi.Plane):
            p_d = p_d - float(surf.normal @ (p_d - surf.point)) * surf.normal
        elif isinstance(surf, hi.Cylinder):  # the axis point plus ρ along the radial direction
            a = surf.axis
            on_axis = surf.point + a * (a @ (p_d - surf.point))
            p_d = on_axis + surf.radius * (p_d - on_axis) / np.linalg.norm(p_d - on_axis)
        else:  # a sphere (or the ImplicitSurface of one, SPHERE_PHI)
            c, rho = (surf.center_at(t), surf.radius) if isinstance(surf, hi.Sphere) else SPHERE_PHI[1:]
            p_d = c + rho * (p_d - c) / np.linalg.norm(p_d - c)
    elif k > 1:  # the nearest point of the surfaces' intersection
        planes = [ctrl.surfaces[c] for c in active if isinstance(ctrl.surfaces[c], hi.Plane)]
        Nm = np.array([pl.normal for pl in planes])  # planes: min ‖p − p_d‖ s.t. n̂_cᵀ(p − a_c) = 0
        b = np.array([pl.normal @ pl.point for pl in planes])
        p_d = p_d - Nm.T @ np.linalg.solve(Nm @ Nm.T, Nm @ p_d - b)
        balls = [ctrl.surfaces[c] for c in active if isinstance(ctrl.surfaces[c], hi.Sphere)]
        if balls:  # one plane and a sphere: the circle of centre o (c on the plane), radius √(ρ² − h²)
            assert len(planes) == 1 and len(balls) == 1
            pl, ball = planes[0], balls[0]
            c = ball.center_at(t)
            h = float(pl.normal @ (c - pl.point))
            o = c - h * pl.normal
            p_d = o + np.sqrt(ball.radius**2 - h * h) * (p_d - o) / np.linalg.norm(p_d - o)
    xd_dot, xd_ddot = ctrl._task_vector(pd_dot), ctrl._task_vector(pd_ddot)
    if k:
        xd_dot, xd_ddot = N @ N.T @ xd_dot, N @ N.T @ xd_ddot
    dr = compute_drifts(ets, Jdot, v, Wdot=st.H_dot if ctrl.metric == "H" else None, E_Fdot=E_Fdot, extra=xd_dot)
    dp = p_d - x
    xe = {"xy": lambda: dp[:2], "position": lambda: dp,
          "xytheta": lambda: np.array([*dp[:2], np.angle(np.exp(1j * (ctrl._theta_d - st.tip_angle)))]),
          "pose": lambda: np.concatenate([dp, pin.log3(ctrl._R_d @ st.tip_rotation.T)])}[ctrl.task.kind]()
    x_dot = J @ v

    def solve(block, Lam, wrench, proj=None):
        if wrench.size == 0:
            return wrench
        M = ctrl._M[block]
        M = Lam if M is None else (proj.T @ M @ proj if proj is not None else M)
        return np.linalg.solve(M, wrench)

    e_P, e_P_dot = N.T @ xe, ets.E_P @ (xd_dot - x_dot)
    a_P = ets.E_P @ xd_ddot + dr.E_P_dot_extra + solve(
        "P", ets.Lam_P, (N.T @ ctrl._B_P @ N) @ e_P_dot + (N.T @ ctrl._K_P @ N) @ e_P, N)
    lam_F = np.linalg.solve(ets.E_F @ ets.E_F.T, ets.E_F @ ctrl._task_vector(F))  # along the force directions
    e_F = -ctrl._forces_desired(t, tuple(active)) - lam_F
    K_F, B_F, M_F = ctrl._K_F[0, 0], ctrl._B_F[0, 0], ctrl._M["F"]  # scalars times I_k
    w_F = K_F * e_F - B_F * (ets.E_F @ x_dot)
    a_F = w_F / M_F[0, 0] if M_F is not None else np.linalg.solve(ets.Lam_F, w_F) if k else w_F
    r = ctrl.robot.nv - ctrl.m
    x_Nd = np.zeros(r)
    if r and ctrl.null_objective is not None:
        x_Nd = ctrl.kappa * np.linalg.solve(ets.Lam_N, V.T @ ctrl._objective_gradient(st, t))
    a_N = solve("N", ets.Lam_N, ctrl._B_N @ (x_Nd - ets.J_N @ v))
    F_hat = oracles.fed_forward_force(F, F_prev, [n for n, _ in geo] if k else np.zeros((0, 3)),
                                      ctrl.friction_lead)
    return (ets.J_P.T @ (ets.Lam_P @ (a_P - dr.h_P)) + ets.J_F.T @ (ets.Lam_F @ (a_F - dr.h_F))
            + ets.J_N.T @ (ets.Lam_N @ (a_N - dr.h_N)) + st.nle + st.tip_jacobian[:3].T @ F_hat)


#: A sphere written as a user's φ(x) = ‖x − c‖ − ρ: (the surface, c, ρ).
_C, _RHO = np.array([0.3, 0.05, 0.2]), 0.22
SPHERE_PHI = (hi.ImplicitSurface(phi_of=lambda x: float(np.linalg.norm(x - _C)) - _RHO,
                                 gradient_of=lambda x: (x - _C) / np.linalg.norm(x - _C),
                                 hessian_of=lambda x: (np.eye(3) - np.outer(x - _C, x - _C) / ((x - _C) @ (x - _C)))
                                 / np.linalg.norm(x - _C)), _C, _RHO)


def _cases():
    plane = hi.Plane(point=(0, 0, 0.0), normal=(0, 0.6, 0.8))
    ball = hi.Sphere(center=(0.3, 0.0, 0.2), radius=0.25, velocity=(0.0, 0.05, 0.0))
    gains = hi.ExHICGains(M_P=[2, 2, 2, 0.2, 0.2, 0.2], K_P=[400, 400, 400, 40, 40, 40], B_P=20.0)
    yield "panda pose plane", PANDA, PANDA_Q0, dict(task="pose", gains=gains, surface=plane, force=10.0,
                                                    null_objective="posture")
    yield "panda pose sphere", PANDA, PANDA_Q0, dict(task="pose", gains=gains, surface=ball, force=5.0,
                                                     null_objective="manipulability")
    yield "panda position free, W=I", PANDA, PANDA_Q0, dict(task="position", metric="I", null_objective="posture",
                                                            gains=hi.ExHICGains(M_P=2.0, K_P=400.0, M_N=0.5))
    yield "panda damped", PANDA, PANDA_Q0, dict(task="pose", gains=gains, damping=(10.0, 0.2))
    yield "panda position damped, W=I", PANDA, PANDA_Q0, dict(task="position", metric="I", damping=(10.0, 0.2),
                                                              surface=plane, force=10.0, null_objective="posture")
    yield "planar xy plane", PLANAR, PLANAR_Q0, dict(surface=hi.Plane(point=(0.5, 0, 0), normal=(-1, 0, 0)),
                                                     force=20.0)
    yield "planar xytheta", PLANAR, PLANAR_Q0, dict(task="xytheta", gains=hi.ExHICGains(M_F=2.0))
    # several force rows (issue 21, point 1): a corner (k = 2), a groove at 60° with M_F, a vertex (k = 3), a
    # wall and a ball, and the planar corner (k = m: no motion rows)
    walls = [hi.Plane(point=(0.5, 0, 0), normal=(-1, 0, 0)), hi.Plane(point=(0, 0.1, 0), normal=(0, -1, 0)),
             hi.Plane(point=(0, 0, 0.3), normal=(0, 0, 1.0))]
    groove = [hi.Plane(point=(0, 0, 0.2), normal=(0, np.sin(np.pi / 6), np.cos(np.pi / 6))),
              hi.Plane(point=(0, 0, 0.2), normal=(0, -np.sin(np.pi / 6), np.cos(np.pi / 6)))]
    yield "panda pose corner k=2", PANDA, PANDA_Q0, dict(task="pose", gains=gains, surface=walls[:2],
                                                         force=[10.0, 5.0], null_objective="posture")
    yield "panda position groove k=2, M_F", PANDA, PANDA_Q0, dict(
        task="position", surface=groove, force=8.0, gains=hi.ExHICGains(M_P=2.0, K_P=400.0, M_F=1.5))
    yield "panda pose vertex k=3", PANDA, PANDA_Q0, dict(task="pose", gains=gains, surface=walls,
                                                         force=[10.0, 5.0, lambda t: 2.0 + t])
    yield "panda position wall and ball k=2, W=I", PANDA, PANDA_Q0, dict(
        task="position", metric="I", surface=[walls[2], ball], force=4.0, null_objective="posture")
    yield "panda pose cylinder", PANDA, PANDA_Q0, dict(
        task="pose", gains=gains, surface=hi.Cylinder(point=(0.3, 0.0, 0.1), axis=(1.0, 0.3, 0.0), radius=0.15),
        force=10.0, null_objective="posture")
    yield "panda position user's phi", PANDA, PANDA_Q0, dict(task="position", surface=SPHERE_PHI[0], force=6.0,
                                                             gains=hi.ExHICGains(M_P=2.0, K_P=400.0))
    yield "planar corner k=2", PLANAR, PLANAR_Q0, dict(surface=[hi.Plane(point=(0.5, 0, 0), normal=(-1, 0, 0)),
                                                                hi.Plane(point=(0, 0.2, 0), normal=(0, -1, 0))],
                                                       force=[20.0, 10.0])


@pytest.mark.parametrize("name, robot, q0, kw", list(_cases()), ids=[c[0] for c in _cases()])
def test_compiled_step_equals_the_python_composition(rng, name, robot, q0, kw):
    # the law itself (saturation off: these random states ask for more than τ_max)
    ctrl = hi.ExHIC(robot, contact=hi.ContactSwitch(mode="force" if "surface" in kw else "motion"),
                    safety=hi.Safety(saturate=False), **kw)
    st0 = robot.state(q0)
    ctrl.trajectory = Circle(st0.tip_position, 0.02, 0.5) \
        if not robot.planar else None
    ctrl.reset()
    worst, F_prev = 0.0, None
    for i in range(5):
        q = q0 + 0.05 * rng.normal(size=robot.nq)
        v = 0.3 * rng.normal(size=robot.nv)
        F = rng.normal(size=3) * 5.0
        t = 0.1 * i
        tau = ctrl.compute(t, q, v, F).copy()
        ref = reference_torque(ctrl, t, q, v, F, F_prev)
        F_prev = F
        worst = max(worst, float(np.abs(tau - ref).max() / max(1.0, np.abs(ref).max())))
    assert worst < 1e-9, worst


def test_aligned_null_basis_through_a_rank_drop_matches_nullspace():
    """The kernel's rank-drop handling (σ_i ≤ rank_tol σ₁ searched too) equals NullSpaceBasis's."""
    from hybrid_impedance.subspaces.nullspace import RANK_TOL

    eps = 1e-9
    basis, V = hi.subspaces.NullSpaceBasis(), None
    for t in np.linspace(-0.01, 0.01, 401):
        A = np.array([[1.0, 0.0, 0.0], [0.0, t, eps]])
        ref = basis.compute(A)
        if V is not None:
            V = K.null_basis_aligned(A, V, RANK_TOL)
            np.testing.assert_allclose(V, ref, atol=1e-10)
        else:
            V = ref.copy()
    rng = np.random.default_rng(4)
    J = rng.standard_normal((4, 7))
    U, s, Vt = np.linalg.svd(J)
    J_lost = (U * np.array([*s[:3], 0.0])) @ Vt[:4]
    prev = hi.subspaces.compute_null_space_basis(J)
    np.testing.assert_allclose(K.null_basis_aligned(J_lost, prev, RANK_TOL),
                               hi.subspaces.compute_null_space_basis(J_lost, prev), atol=1e-12)


@pytest.mark.parametrize("objective, states", [("posture", 1), (None, 1), ("manipulability", 6)])
def test_exhic_builds_a_state_only_where_a_step_reads_one(rng, objective, states):
    """With the posture objective (or none) the steps after the first take the Pinocchio terms from the
    workspace (``tip_dynamics``); the manipulability gradient reads a RobotState every step."""
    ctrl = hi.ExHIC(PANDA, task="pose", surface=hi.Plane(point=(0, 0, 0.0), normal=(0, 0, 1.0)), force=10.0,
                    null_objective=objective)
    built = []
    original = ctrl._state
    ctrl._state = lambda q, v: built.append(1) or original(q, v)
    for i in range(6):
        ctrl.compute(0.01 * i, PANDA_Q0 + 0.01 * rng.normal(size=7), 0.1 * rng.normal(size=7), np.array([0, 0, -5.0]))
    assert len(built) == states


def test_status_codes_are_one_set_of_distinct_named_values():
    """Every kernel status code means one thing: the values of ``hybrid_impedance.status`` are
    distinct, ``describe`` names each, and no kernel module defines codes of its own."""
    import ast
    from pathlib import Path

    from hybrid_impedance import status

    codes = {name: getattr(status, name) for name in status.__all__ if name.isupper()}
    assert len(set(codes.values())) == len(codes), codes
    assert all(status.describe(code) == name for name, code in codes.items())
    assert status.describe(99) == "unknown status 99"
    package = Path(hi.__file__).resolve().parent
    for path in package.rglob("*kernel*.py"):
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.Assign):
                names = {t.id for t in node.targets if isinstance(t, ast.Name)}
                assert not names & set(codes), f"{path.name} defines status codes {names & set(codes)}"
