"""AHIC and the prioritised stack on robots (docs/theory.md §5, §9)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hybrid_impedance as hi
from hybrid_impedance import tasks as T
from hybrid_impedance.qp import LevelSpec, PriorityQP
from hybrid_impedance.subspaces import Metric

PANDA = hi.load_robot("panda")
PANDA_Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_stack_reproduces_the_closed_form_exhic_solution(which):
    """No inequality, W = H, ε = 0: [J_P; J_F] then J_N gives ExHIC's q̈ to 1e-8 (docs/theory.md §9.5)."""
    if which == "planar":
        from hybrid_impedance.scenarios.seed001 import seed001_arm

        robot = seed001_arm()
        q, task, gains = np.array([0.3, -1.2, -0.9]), "xy", None
        surface = hi.Plane(point=(0, 0, 0), normal=(0, 1, 0))
    else:
        robot, q, task = PANDA, PANDA_Q0, "pose"
        gains = hi.ExHICGains(M_P=[2, 2, 2, 0.2, 0.2, 0.2], K_P=[400, 400, 400, 40, 40, 40], B_P=60.0)
        surface = hi.Plane(point=(0, 0, 0), normal=(0, 0, 1))
    v = np.linspace(-0.3, 0.4, robot.nv)
    ctrl = hi.ExHIC(robot, task=task, gains=gains, surface=surface, force=10.0,
                    contact=hi.ContactSwitch(mode="force"), damping=(0.0, 0.0))
    F = -8.0 * surface.normal
    tau = ctrl.compute(0.0, q, v, F)
    st_ = robot.state(q, v)
    qdd_exhic = pin.aba(robot.model, robot.create_data(), q, v, tau - st_.tip_jacobian[:3].T @ F)
    ex = ctrl.last.extras
    ets, b = ctrl.decomposition(), ex["a_E"] - ex["h_E"]
    m = ets.m
    solver = PriorityQP(robot.nv, [LevelSpec("task"), LevelSpec("null")])
    sol = solver.solve([(np.vstack([ets.J_P, ets.J_F]), b[:m]), (ets.J_N, b[m:])],
                       W=Metric.from_cholesky(st_.H_cho))
    np.testing.assert_allclose(sol.x, qdd_exhic, rtol=1e-8, atol=1e-8 * np.abs(qdd_exhic).max())
    # a single level is the dynamically consistent J⁺_H b
    one = PriorityQP(robot.nv, ["task"]).solve([(ets.J_P, b[: ets.J_P.shape[0]])], W=st_.H)
    J = ets.J_P
    Hinv_Jt = np.linalg.solve(st_.H, J.T)
    np.testing.assert_allclose(one.x, Hinv_Jt @ np.linalg.solve(J @ Hinv_Jt, b[: J.shape[0]]), rtol=1e-8,
                               atol=1e-10)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(fr=st.lists(st.floats(0.1, 0.9), min_size=7, max_size=7), seed=st.integers(0, 10_000))
def test_lower_levels_never_change_a_higher_level(fr, seed):
    rng = np.random.default_rng(seed)
    q = PANDA.q_min + (PANDA.q_max - PANDA.q_min) * np.asarray(fr)
    s = PANDA.state(q)
    A1, b1 = s.tip_jacobian[:3], rng.normal(size=3)
    A2, b2 = s.point("panda_joint4").jacobian[:2], rng.normal(size=2)
    A3, b3 = np.eye(7), rng.normal(size=7)
    W = Metric.from_cholesky(s.H_cho)
    lb, ub = -np.full(7, 50.0), np.full(7, 50.0)
    alone = PriorityQP(7, ["l1"]).solve([(A1, b1)], W=W, lb=lb, ub=ub)
    full = PriorityQP(7, ["l1", "l2", "l3"]).solve([(A1, b1), (A2, b2), (A3, b3)], W=W, lb=lb, ub=ub)
    other = PriorityQP(7, ["l1", "l2", "l3"]).solve([(A1, b1), (A2, b2), (A3, 10 * b3)], W=W, lb=lb, ub=ub)
    r1 = alone.levels[0].residual
    assert abs(full.levels[0].residual - r1) <= 1e-6 * (1 + np.linalg.norm(b1))
    assert abs(other.levels[0].residual - r1) <= 1e-6 * (1 + np.linalg.norm(b1))
    assert abs(other.levels[1].residual - full.levels[1].residual) <= 1e-6 * (1 + np.linalg.norm(b2))


def test_joint_and_torque_limits_hold_in_closed_loop():
    """The main task asks for a tip position beyond a (tightened) joint limit with little torque."""
    robot = hi.load_robot("planar_3r", q_max=[2.9, 0.6, 2.9], tau_max=[200.0, 60.0, 400.0])
    q0 = np.array([0.3, 0.2, 0.3])
    far = robot.state([0.3, 1.2, 0.6]).tip_position  # needs q2 = 1.2 > 0.6
    main = T.HybridTask(robot, kind="xy", trajectory=hi.trajectories.Polyline([robot.state(q0).tip_position, far],
                                                                              [0.6]),
                        mass=1.0, damping=60.0, stiffness=900.0)
    ctrl = hi.AHIC(robot, main, [[T.PostureTask(q0, gain=1.0, damping=5.0)]])
    log = hi.Simulator(robot, dt=1e-3, control_rate=500.0).run(ctrl, q0, duration=1.5, progress=False)
    joint_margin = float((robot.q_max - log.q).min())
    torque_margin = float((robot.tau_max - np.abs(log.tau)).min())
    assert joint_margin >= -1e-3, joint_margin  # the joint stops at its limit (1e-3 rad: one physics step)
    assert torque_margin >= -1e-6, torque_margin
    assert log.q[:, 1].max() > 0.55  # it did press against the joint limit
    assert np.abs(log.tau[:, 1]).max() > 0.95 * 60.0  # and against a torque limit
    # without the limits the same command violates both (the test bites)
    free = hi.AHIC(robot, T.HybridTask(robot, kind="xy", trajectory=main.trajectory, mass=1.0, damping=60.0,
                                       stiffness=900.0),
                   [[T.PostureTask(q0, gain=1.0, damping=5.0)]], limits=None, safety=hi.Safety(saturate=False))
    log2 = hi.Simulator(robot, dt=1e-3, control_rate=500.0).run(free, q0, duration=1.5, progress=False)
    assert log2.q[:, 1].max() > 0.7 and np.abs(log2.tau[:, 1]).max() > 60.0 and np.abs(log2.tau[:, 0]).max() > 200


def test_infeasible_stack_is_reported():
    # joint 2 at 0.59 rad racing at 3 rad/s towards its 0.6 rad limit: braking needs ~450 rad/s², far more
    # than 1 % of the torque limits can give — the bounds and the torque rows contradict each other
    robot = hi.load_robot("planar_3r", q_max=[2.9, 0.6, 2.9])
    q, v = np.array([0.3, 0.59, 0.3]), np.array([0.0, 3.0, 0.0])
    raising = hi.AHIC(robot, T.HybridTask(robot, kind="xy"), limits=hi.Limits(tau_scale=1e-2), on_infeasible="raise")
    with pytest.raises(hi.InfeasibleLevel, match="level0"):
        raising.compute(0.0, q, v, None)
    flagged = hi.AHIC(robot, T.HybridTask(robot, kind="xy"), limits=hi.Limits(tau_scale=1e-2))
    tau = flagged.compute(0.0, q, v, None)
    assert np.all(np.isfinite(tau))
    assert flagged.last.extras["qp_feasible"] == 0.0 and flagged.last.extras["qp_best_effort"] == 1.0
    assert "best effort" in flagged.last.events[0]


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_damping_keeps_accelerations_bounded_near_singularity(which):
    if which == "planar":
        robot = hi.load_robot("planar_3r")
        kind, qs = "xy", [np.array([0.2, e, e]) for e in (1e-2, 1e-3, 1e-4, 1e-5)]  # stretched arm
    else:
        robot = PANDA
        kind = "pose"
        # q4 = -0.4670024 puts the wrist centre on the axis of joint 1 (σ_min(J) ≈ 3e-10)
        qs = [np.array([0.0, -0.3, 0.0, -0.4670024 + e, 0.0, 2.0, 0.785]) for e in (1e-2, 1e-3, 1e-4, 1e-5)]
    def norms(damping):
        out = []
        for q in qs:
            main = T.HybridTask(robot, kind=kind, trajectory=hi.trajectories.Constant(
                robot.state(q).tip_position + np.array([0.01, 0.01, 0.0])), mass=1.0, damping=20.0, stiffness=100.0)
            c = hi.AHIC(robot, main, limits=None, damping=damping)
            tau = c.compute(0.0, q, np.zeros(robot.nv), None)
            out.append((np.linalg.norm(c.last.extras["qdd"]), np.linalg.norm(tau)))
        return np.array(out)

    on, off = norms("auto"), norms(0.0)
    assert on.max(axis=0)[0] < 1e3 and np.all(np.isfinite(on))
    assert off[-1, 0] > 100 * on[-1, 0]  # without damping q̈ blows up as the arm approaches the singularity


SCENARIOS = ["ahic_jla", "ahic_soca", "ahic_moca", "ahic_tc", "ahic_second_contact"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_seed000_scenario_meets_every_criterion(name):
    res = hi.scenarios.run(name, progress=False)
    assert res.passed, res.summary()
    m = res.metrics
    if name == "ahic_jla":
        assert m["q3_min"] >= -80.5 and m["q3_min_without"] < -80.0
        assert m["force_error_max"] <= 2.0 and m["x_error_max"] <= 1.0
    elif name in ("ahic_soca", "ahic_moca"):
        assert m["clearance_min"] >= 0.0 and m["clearance_min_without"] < 0.0
        assert m["force_error_max"] <= 3.0 and m["x_error_max"] <= 2.0
    elif name == "ahic_tc":
        assert m["torque_reduction"] >= 0.2 and m["beta_drop_max"] <= 1e-6 and m["force_error_max"] <= 2.0
        assert m["torque_reduction_without"] < 0.2
    else:
        assert m["z_force_error_max"] <= 3.0 and m["force_error_max"] <= 3.0 and m["x_error_max"] <= 2.0
        assert m["z_start_gap"] > 0 and m["z_impact_speed"] <= 0.15
        assert m["z_force_error_max_without"] > 3.0
    # the QP reported a status for every level at every step
    assert np.all(res.log.extras["level0_solved"] == 1.0)


def test_second_contact_slide_meets_every_criterion():
    """``ahic_second_contact_slide`` (issue 21, point 5): Z pushes 50 N (force error ≤ 2 N after the approach) while
    sliding 5 cm along the wall (slide error ≤ 2 mm); the one-row task (no selection) pushes but does not slide."""
    res = hi.scenarios.run("ahic_second_contact_slide", progress=False)
    assert res.passed, res.summary()
    m = res.metrics
    assert res.robot.nv == 4 and res.robot.planar
    assert m["z_force_error_max"] <= 2.0 and m["slide_error_max"] <= 2.0 and m["slide_reached"] >= 48.0
    assert m["force_error_max"] <= 3.0 and m["x_error_max"] <= 2.0 and m["z_start_gap"] > 0
    assert m["slide_error_max_without"] > 2.0
    without = res.comparison_logs["without"]
    fz_o = without.force_true[without.t >= 0.5, 1, 0]  # the one-row task still pushes its 50 N
    assert np.abs(fz_o - 50.0).max() <= 2.0
    # the second point's desired force in the log: Aᵀ(I − S_z)F_d = 50 N along +x, into the wall
    np.testing.assert_allclose(res.log.force_desired[-1, 1], (50.0, 0.0, 0.0), atol=1e-12)
    task = res.scenario.controller.stack.levels[1][0]
    assert isinstance(task, T.ContactForceTask) and task.m == 2 and tuple(task.selection) == (0.0, 1.0)
    assert res.log.errors["task:second_contact"].shape == (len(res.log), 2)
    with pytest.raises(hi.InvalidParameter, match="at least 4 joints"):
        hi.scenarios.build("ahic_second_contact_slide", robot="planar_3r")

def test_weighted_single_level_formulation(planar):
    main = T.HybridTask(planar, kind="xy", selection=(1, 0), force=(0, -100.0))
    stack = hi.TaskStack(planar, [[main], [T.PostureTask(np.zeros(3), weight=1e-3)]], formulation="weighted")
    assert len(stack.levels) == 1 and len(stack.levels[0]) == 2
    with pytest.raises(hi.InvalidParameter, match="formulation"):
        hi.TaskStack(planar, [[main]], formulation="magic")
