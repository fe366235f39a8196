"""Tasks: every Jacobian and drift against finite differences; a user-defined task (docs/theory.md §5.5)."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance import tasks as T

EPS = 1e-6
H2 = 1e-4


def along(robot, q, v, t, fun):
    """(f(0), df/dt, d²f/dt²) of f(q + τ v, t + τ) by central differences."""
    f = lambda tau, h=0.0: np.atleast_1d(fun(q + tau * v, t + tau))  # noqa: E731
    d1 = (f(EPS) - f(-EPS)) / (2 * EPS)
    d2 = (f(H2) - 2 * f(0.0) + f(-H2)) / H2**2
    return f(0.0), d1, d2


def check_task(robot, task, q, v, t, z_fixed=None):
    kin = task.kinematics(robot.state(q, v), t)
    z_of = (lambda x, tt: task.kinematics(robot.state(x, v), tt).z) if z_fixed is None else z_fixed
    z0, d1, d2 = along(robot, q, v, t, z_of)
    np.testing.assert_allclose(kin.z, z0, atol=1e-12)
    np.testing.assert_allclose(kin.zdot, d1, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(kin.J @ v + (kin.zdot - kin.J @ v), d1, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(kin.drift, d2, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(d2).max()))
    return kin


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_obstacle_task_jacobian_and_drift_moving_sphere(name, rng):
    robot = hi.load_robot(name)
    q = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, robot.nv)
    elbow = robot.state(q).point(T.chain_segments(robot)[1].frame_a).position
    ball = hi.Sphere(center=elbow + np.array([0.15, 0.1, 0.0 if robot.planar else 0.05]), radius=0.05,
                     velocity=(0.1, -0.2, 0.0))
    task = T.ObstacleTask(robot, ball)
    kin = task.kinematics(robot.state(q, v), 0.2)
    s, seg = kin.extras["segment"], None
    # which segment: the one achieving the minimum clearance
    seg = task.segments[int(np.argmin(task.clearances(robot.state(q), 0.2)))]

    def z_fixed(x, tt):  # the point held fixed on its link (docs/theory.md §5.5)
        st = robot.state(x)
        p = (1 - s) * st.point(seg.frame_a).position + s * st.point(seg.frame_b).position
        return np.linalg.norm(p - ball.center_at(tt)) - ball.radius

    check_task(robot, task, q, v, 0.2, z_fixed=z_fixed)
    # and the true clearance (closest point sliding) has the same first derivative (envelope)
    _, d1, _ = along(robot, q, v, 0.2, lambda x, tt: task.kinematics(robot.state(x), tt).z)
    np.testing.assert_allclose(kin.zdot, d1, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_contact_force_task_and_joint_limit_task(name, rng):
    robot = hi.load_robot(name)
    q = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, robot.nv)
    frame = T.chain_segments(robot)[2].frame_a
    wall = hi.Plane(point=(-0.5, 0.1, 0.2), normal=(1.0, 0.3, 0.2))
    check_task(robot, T.ContactForceTask(robot, wall, frame=frame, offset=(0.05, 0.02, 0.0)), q, v, 0.0)
    check_task(robot, T.JointLimitTask(robot, 2), q, v, 0.0)


@pytest.mark.parametrize("name,kind", [("planar_3r", "xy"), ("planar_3r", "xytheta"), ("panda", "position")])
def test_hybrid_task_in_a_rotated_constraint_frame(name, kind, rng):
    robot = hi.load_robot(name)
    q = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, robot.nv)
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    task = T.HybridTask(robot, kind=kind, frame=R, trajectory=hi.trajectories.Constant((0.3, 0.2, 0.1)))
    check_task(robot, task, q, v, 0.0)


def test_gradient_tasks_match_finite_differences(panda, rng):
    q = rng.uniform(panda.q_min + 0.3, panda.q_max - 0.3)
    st = panda.state(q)
    for task, fun in [
        (T.ManipulabilityTask(), lambda x: panda.state(x).manipulability()),
        (T.CompatibilityTask((0, 0, 1)), lambda x: panda.state(x).force_transmission_ratio((0, 0, 1))),
        (T.PostureTask(np.zeros(7)), lambda x: -0.5 * float(x @ x)),
    ]:
        fd = np.array([(fun(q + EPS * e) - fun(q - EPS * e)) / (2 * EPS) for e in np.eye(7)])
        np.testing.assert_allclose(task.gradient(st), fd, rtol=1e-6, atol=1e-9)
        rows = task.rows(hi.tasks.TaskContext(0.0, st, np.zeros((1, 3))))
        # rows Lᵀ, target Lᵀ q̈₀: the level minimises ‖q̈ − q̈₀‖²_H
        np.testing.assert_allclose(rows.A.T @ rows.A, st.H, atol=1e-10)
        qdd0 = np.linalg.solve(st.H, task.gain * task.gradient(st))
        np.testing.assert_allclose(np.linalg.solve(rows.A, rows.b), qdd0, atol=1e-9)


def test_activation_rules(planar):
    jla = T.JointLimitTask(planar, "joint3", lower=np.deg2rad(-80), margin=np.deg2rad(10))
    near = planar.state([0.0, 0.0, np.deg2rad(-75)])
    far = planar.state([0.0, 0.0, np.deg2rad(-40)])
    ctx = lambda st: hi.tasks.TaskContext(0.0, st, np.zeros((1, 3)))  # noqa: E731
    assert jla.rows(ctx(near)) is not None and jla.rows(ctx(far)) is None
    assert jla.rows(ctx(near)).target[0] > 0  # pushes q3 back up
    ball = hi.Sphere(center=(5.0, 5.0, 0.0), radius=0.1)
    assert T.ObstacleTask(planar, ball, influence=0.2).rows(ctx(far)) is None


def test_a_user_task_by_subclassing(panda):
    class Height(T.Task):
        def kinematics(self, state, t):
            J = state.tip_jacobian[2:3]
            return T.TaskKinematics(z=state.tip_position[2:3].copy(), J=J, drift=state.tip_drift[2:3],
                                    zdot=J @ state.v)

        def target(self, kin, t, forces):
            return 25.0 * (0.4 - kin.z) - 10.0 * kin.zdot

    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
    st = panda.state(q)
    rows = Height("height").rows(hi.tasks.TaskContext(0.0, st, np.zeros((1, 3))))
    assert rows.name == "height" and rows.A.shape == (1, 7)
    np.testing.assert_allclose(rows.b, 25.0 * (0.4 - st.tip_position[2]) - st.tip_drift[2])

    class Broken(Height):
        def target(self, kin, t, forces):
            return np.zeros(2)

    with pytest.raises(hi.DimensionError, match="target"):
        Broken().rows(hi.tasks.TaskContext(0.0, st, np.zeros((1, 3))))


def test_task_errors(planar):
    with pytest.raises(hi.FrameNotFound, match="available frames"):
        T.ContactForceTask(planar, hi.Plane(), frame="nope")
    with pytest.raises(hi.TaskDefinitionError, match="selection"):
        T.HybridTask(planar, selection=(1, 0.5))
    with pytest.raises(hi.TaskDefinitionError, match="planar"):
        T.HybridTask(planar, kind="pose")
    with pytest.raises(hi.FrameNotFound, match="jointX"):
        T.JointLimitTask(planar, "jointX")


@pytest.mark.parametrize("mass", ["diagonal", "full"])
def test_cartesian_target_acceleration_equals_the_formula(panda, rng, mass):
    """``HybridTask.target`` (``hybrid_target`` for a diagonal M_x, ``hybrid_target_full`` for a full one) against
    the written-out §5.2 formula (``tests/oracles.py``), in a rotated constraint frame with a
    force-controlled axis, full B_x and K_x, a moving target and a measured force."""
    import pinocchio as pin

    import oracles

    q = rng.uniform(panda.q_min + 0.3, panda.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, panda.nv)
    Rc = pin.exp3(rng.normal(size=3))  # world ← constraint frame
    sel = np.array([1.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    A = rng.normal(size=(6, 6))
    M = np.diag(rng.uniform(1.0, 3.0, 6)) if mass == "diagonal" else A @ A.T + np.eye(6)
    Bn, Kn = rng.normal(size=(2, 6, 6))
    B = 20.0 * np.eye(6) + Bn + Bn.T  # symmetric, as the task requires
    K = 300.0 * np.eye(6) + 5.0 * (Kn + Kn.T)
    F_d = rng.normal(size=6) * 5.0
    p_d, v_d, a_d = rng.normal(size=(3, 3))
    task = T.HybridTask(panda, kind="pose", frame=Rc, selection=sel, force=F_d, mass=M, damping=B, stiffness=K,
                        trajectory=lambda t: (p_d, v_d, a_d))
    st = panda.state(q, v)
    kin = task.kinematics(st, 0.0)
    f = rng.normal(size=3) * 10.0  # the force the tip exerts (world)
    got = task.target(kin, 0.0, f[None, :])
    T6 = np.kron(np.eye(2), Rc.T)  # world → constraint rows
    E = np.vstack([Rc.T, np.zeros((3, 3))])  # a world linear vector in the task rows
    ref = oracles.cartesian_target_acceleration(M, B, K, np.diag(sel), -kin.z, T6 @ st.tip_jacobian @ v,
                                                E @ v_d, E @ a_d, F_d, E @ f)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)
