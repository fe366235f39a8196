"""Continuous joints (issue 19, point 1): q has nq entries, q̇, q̈ and τ have nv, everywhere.

The oracle is a *bounded twin*: the same arm with joint 1 revolute and limits far away (±1000 rad). At the
same joint angles both have the same dynamics, so every controller must give the same torque (to rounding)
as long as no bound of the twin is active; where the two must differ (the short way round a continuous
joint, no bound on it) the test says so.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
from hybrid_impedance import tasks as T
from hybrid_impedance.errors import ModelError, TaskDefinitionError
from hybrid_impedance.model.loaders import robots_dir

_GRAVITY = (0.0, -9.81, 0.0)


def _variant(tmp_path, kind: str):
    """planar_3r with joint 1 ``continuous`` or revolute with limits at ±1000 rad (the bounded twin)."""
    text = (robots_dir() / "planar_3r.urdf").read_text()
    head, sep, rest = text.partition('<joint name="joint1" type="revolute">')
    assert sep, "planar_3r.urdf changed: joint1 not found"
    old = '<limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="400" velocity="5.0"/>'
    assert old in rest
    if kind == "continuous":
        rest = rest.replace(old, '<limit effort="400" velocity="5.0"/>', 1)
        joint = '<joint name="joint1" type="continuous">'
    else:
        rest = rest.replace(old, '<limit lower="-1000" upper="1000" effort="400" velocity="5.0"/>', 1)
        joint = sep
    path = tmp_path / f"planar_3r_{kind}.urdf"
    path.write_text(head + joint + rest)
    return hi.load_robot(path, tip="tip", gravity=_GRAVITY)


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("continuous")
    return _variant(tmp, "continuous"), _variant(tmp, "bounded")


def test_sizes_coordinates_and_pinocchio_operations(arms):
    R, twin = arms
    assert (R.nq, R.nv, twin.nq, twin.nv) == (4, 3, 3, 3)
    assert R.continuous_joints == ("joint1",) and twin.continuous_joints == ()
    assert R.q_index.tolist() == [0, 2, 3]
    assert R.joint_min[0] == -np.inf and R.joint_max[0] == np.inf
    np.testing.assert_array_equal(R.joint_min[1:], twin.joint_min[1:])
    assert twin.joint_min is twin.q_min and twin.joint_max is twin.q_max  # nq = nv: the same arrays
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = R.random_configuration(rng)
        assert q.shape == (4,) and math.isclose(q[0] ** 2 + q[1] ** 2, 1.0, rel_tol=1e-14)
        p = R.joint_positions(q)
        assert p.shape == (3,) and -np.pi <= p[0] <= np.pi
        np.testing.assert_allclose(R.configuration(p), q, atol=1e-15)
        q1 = R.random_configuration(rng)
        np.testing.assert_array_equal(R.difference(q, q1), pin.difference(R.model, q, q1))
        np.testing.assert_allclose(R.integrate(q, R.difference(q, q1)), q1, atol=1e-12)
        # the same tip at the same angles
        np.testing.assert_allclose(R.tip_pose(q).translation, twin.tip_pose(p).translation, atol=1e-12)
    # the short way round: from θ = 3 to θ = −3 is +0.283 rad, not −6
    d = R.difference(R.configuration([3.0, 0, 0]), R.configuration([-3.0, 0, 0]))
    assert d[0] == pytest.approx(2 * np.pi - 6.0, abs=1e-12)
    q_flat = twin.random_configuration(rng)
    assert twin.joint_positions(q_flat) is q_flat


def test_unsupported_joint_types_are_refused_with_their_names():
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    model.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    model.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(ModelError, match=r"'ball' is a JointModelSpherical \(3 degrees of freedom\).*RUBZ"):
        hi.RobotModel(model, tip="tip")


def _controllers(R, posture):
    main = {"kind": "xy", "selection": (1, 0), "force": (0, -20), "mass": 5, "damping": (224, 1414),
            "stiffness": (2500, 0)}
    surface = hi.Plane(point=np.zeros(3), normal=np.array([0.0, 1, 0]))
    return {
        "exhic": hi.ExHIC(R, task="xy", surface=surface, force=20, contact=hi.ContactSwitch(mode="force"),
                          null_objective="posture", posture=posture),
        "ahic": hi.AHIC(R, T.HybridTask(R, **main), [[T.PostureTask(posture)]]),
        "ahic_self_motion": hi.AHICSelfMotion(R, T.HybridTask(R, **main), [[T.PostureTask(posture)]]),
        "adaptive": hi.AdaptiveAHIC(R, T.HybridTask(R, **main), [[T.PostureTask(posture)]]),
    }


@pytest.mark.parametrize("family", ["exhic", "ahic", "ahic_self_motion", "adaptive"])
def test_every_controller_gives_the_bounded_twins_torque(arms, family):
    """Same angles, same torques: joint 1 crosses ±π (θ from 2.9 on, at 2 rad/s), where the twin's
    coordinate goes on past π; the posture is near, so its error is the same both ways."""
    R, twin = arms
    posture = np.array([2.8, -1.2, 0.9])
    c_cont = _controllers(R, R.configuration(posture))[family]
    c_twin = _controllers(twin, posture)[family]
    rng = np.random.default_rng(7)
    worst = 0.0
    for k in range(30):
        angles = posture + np.array([0.1 + 0.01 * k, 0.0, 0.0]) + rng.normal(0.0, 0.02, 3)
        v = np.array([2.0, 0.0, 0.0]) + rng.normal(0.0, 0.1, 3)
        F = np.array([0.0, -20.0, 0.0]) + rng.normal(0.0, 0.5, 3)
        t = 0.001 * k
        tau_c = c_cont.compute(t, R.configuration(angles), v, F)
        tau_t = c_twin.compute(t, angles, v, F)
        assert tau_c.shape == (3,)
        worst = max(worst, float(np.max(np.abs(tau_c - tau_t)) / (1.0 + np.max(np.abs(tau_t)))))
    assert angles[0] > np.pi  # the walk crossed π
    assert worst < 1e-8, worst


def test_posture_task_takes_a_continuous_joint_the_short_way(arms):
    R, twin = arms
    q, posture = R.configuration([-3.0, 0.5, 0.2]), R.configuration([3.0, 0.4, 0.2])
    st = R.state(q, np.zeros(3))
    g = T.PostureTask(posture).gradient(st)
    np.testing.assert_allclose(g, [6.0 - 2 * np.pi, -0.1, 0.0], atol=1e-12)
    assert T.PostureTask(posture).value(st) == pytest.approx(-0.5 * float(g @ g))
    # the twin goes the long way: its coordinates are a vector space
    np.testing.assert_allclose(T.PostureTask([3.0, 0.4, 0.2]).gradient(twin.state([-3.0, 0.5, 0.2])),
                               [6.0, -0.1, 0.0], atol=1e-12)


def test_joint_bounds_skip_the_continuous_joint(arms):
    R, _ = arms
    stack = T.TaskStack(R, [[T.HybridTask(R, kind="xy")]], limits=hi.Limits(joints=True, torques=False))
    # joint 1 at its twin's "limit" angle and beyond, heading on at 4 rad/s: no position bound, only v_max's
    for angle in (2.9, np.pi, -3.1):
        q = R.configuration([angle, 2.9, 0.0])  # joint 2 at 0.067 rad from its limit, moving towards it
        v = np.array([4.0, 1.0, 0.0])
        lb, ub, _ = stack.limit_args(q, v)
        v_lb, v_ub = stack._velocity_box(v)
        assert ub[0] == pytest.approx(v_ub[0]) and lb[0] == pytest.approx(v_lb[0])
        assert ub[1] < v_ub[1] - 1.0  # the bounded joint's position bound does act
    with pytest.raises(TaskDefinitionError, match="continuous"):
        T.JointLimitTask(R, "joint1")
    assert T.JointLimitTask(R, "joint2").lower == pytest.approx(R.joint_min[1])


def test_simulation_turns_a_continuous_joint_through_pi(arms):
    """A joint PD drives joint 1 from 2.9 rad on by 0.6 rad, through π: the continuous arm's angles follow the
    twin's (whose coordinate goes past π) to rounding, its configuration stays on the unit circle, and every
    logged array has its own size."""
    R, twin = arms
    start, step = np.array([2.9, 0.3, 0.2]), np.array([0.6, 0.0, 0.0])
    log = hi.Simulator(R).run(hi.JointPD(R, R.configuration(start + step), kp=400.0, kd=60.0),
                              R.configuration(start), duration=1.0, progress=False)
    ref = hi.Simulator(twin).run(hi.JointPD(twin, start + step, kp=400.0, kd=60.0), start, duration=1.0,
                                 progress=False)
    assert log.q.shape[1] == 4 and log.v.shape[1] == 3 and log.tau.shape[1] == 3
    np.testing.assert_allclose(log.q[:, 0] ** 2 + log.q[:, 1] ** 2, 1.0, atol=1e-9)
    assert ref.q[:, 0].max() > np.pi + 0.3  # the twin's joint 1 went well past π
    angles = np.column_stack([np.unwrap(np.arctan2(log.q[:, 1], log.q[:, 0])), log.q[:, 2:]])
    np.testing.assert_allclose(angles, ref.q, atol=1e-8)
    np.testing.assert_allclose(log.v, ref.v, atol=1e-6)
    assert -np.pi < R.joint_positions(log.q[-1])[0] < -2.5  # wrapped: the far side of π


def test_kinova_loads_with_its_continuous_joints_and_every_controller_steps():
    R = hi.load_robot("kinova")
    assert (R.nq, R.nv) == (9, 6) and len(R.continuous_joints) == 3
    rng = np.random.default_rng(0)
    q, v = R.random_configuration(rng), rng.normal(0.0, 0.3, 6)
    for family in ("exhic", "ahic", "ahic_self_motion", "adaptive"):
        from hybrid_impedance.scenarios.fuzz import controller_for

        ctrl = controller_for(family, R)
        for k in range(3):
            tau = ctrl.compute(0.001 * k, q, v, np.zeros(3))
        assert tau.shape == (6,) and np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= R.tau_max + 1e-9)


def test_a_continuous_arms_log_saves_loads_and_draws_in_meshcat(tmp_path):
    """The log keeps q (T, nq) and q̇ (T, nv) through save/load, and the Meshcat recording takes it."""
    from hybrid_impedance.viz.meshcat import export_html

    R = hi.load_robot("kinova")
    q0 = R.configuration([3.0, 2.9, 1.0, 3.1, 2.5, -3.1])  # continuous joints near ±π
    log = hi.Simulator(R).run(hi.JointPD(R, q0), q0, np.full(6, 0.2), duration=0.1, progress=False)
    path = tmp_path / "kinova.npz"
    log.save(path)
    back = hi.sim.Log.load(path)
    assert back.q.shape == (log.q.shape[0], 9) and back.v.shape[1] == 6
    np.testing.assert_array_equal(back.q, log.q)
    html = export_html(back, tmp_path / "kinova.html", robot=R)
    assert html.stat().st_size > 10_000
