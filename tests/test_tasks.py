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


# ------------------------------------------------ the second contact with a selection S_z (docs/theory.md §5.5)


def _rotation_about_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_frame(robot, rng):
    """A random constraint frame (world ← constraint): a turn about z for a planar arm, any rotation else."""
    import pinocchio as pin

    return _rotation_about_z(rng.uniform(-np.pi, np.pi)) if robot.planar else pin.exp3(rng.normal(size=3))


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_contact_task_with_a_selection_matches_finite_differences(name, rng):
    """z, ż = J q̇ and the drift J̇ q̇ of every row (force and position rows alike) against central differences
    along q + τ q̇, and each column of J against ∂z/∂q_i, at seeded random states, frames and selections."""
    robot = hi.load_robot(name)
    frame = T.chain_segments(robot)[2].frame_a
    wall = hi.Plane(point=(-0.5, 0.1, 0.0 if robot.planar else 0.2), normal=(1.0, 0.3, 0.0 if robot.planar else 0.2))
    m = 2 if robot.planar else 3
    for _ in range(3):
        q = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
        v = rng.uniform(-0.5, 0.5, robot.nv)
        sel = rng.integers(0, 2, m).astype(float)
        task = T.ContactForceTask(robot, wall, frame=frame, offset=(0.05, 0.02, 0.0), selection=sel,
                                  frame_rotation=_random_frame(robot, rng), force=30.0)
        kin = check_task(robot, task, q, v, 0.0)
        assert kin.J.shape == (m, robot.nv) and kin.z.shape == (m,)
        _, d1, _ = along(robot, q, v, 0.0, lambda x, tt, task=task, v=v: task.kinematics(robot.state(x, v), tt).z)
        np.testing.assert_allclose(kin.J @ v, d1, rtol=1e-6, atol=1e-7)  # a static plane: ż = J q̇ exactly
        z_of = lambda x, task=task: task.kinematics(robot.state(x), 0.0).z  # noqa: E731
        J_fd = np.column_stack([(z_of(q + EPS * e) - z_of(q - EPS * e)) / (2 * EPS) for e in np.eye(robot.nv)])
        np.testing.assert_allclose(kin.J, J_fd, rtol=1e-6, atol=1e-8)
        # the rows are the constraint axes: z = A (p − p_s)
        p = robot.state(q).point(frame, (0.05, 0.02, 0.0)).position
        np.testing.assert_allclose(kin.z, task.axes @ (p - wall.point), atol=1e-14)


def test_contact_task_target_is_the_cta_per_axis(panda, rng):
    """Force rows M z̈ + B ż = F_d − F_e, position rows M(z̈ − z̈_d) + B(ż − ż_d) + K(z − z_d) = 0 (§5.2 per axis)."""
    import pinocchio as pin

    q = rng.uniform(panda.q_min + 0.3, panda.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, panda.nv)
    R = pin.exp3(rng.normal(size=3))
    wall = hi.Plane(point=(0.5, 0.0, 0.2), normal=(0.0, 0.0, 1.0))
    p_d, v_d, a_d = rng.normal(size=(3, 3))
    M, B, K = np.array([2.0, 3.0, 4.0]), np.array([100.0, 200.0, 300.0]), np.array([1e3, 2e3, 3e3])
    F_d = np.array([-10.0, 4.0, 7.0])
    task = T.ContactForceTask(panda, wall, frame="panda_link5", selection=(0, 1, 1), frame_rotation=R, force=F_d,
                              mass=M, damping=B, stiffness=K, trajectory=lambda t: (p_d, v_d, a_d))
    kin = task.kinematics(panda.state(q, v), 0.3)
    forces = np.zeros((2, 3))
    forces[1] = rng.normal(size=3) * 20.0  # the force the point exerts (world)
    got = task.target(kin, 0.3, forces)
    A = R.T  # constraint ← world
    Fe = A @ forces[1]
    zd, zd_dot, zd_ddot = A @ (p_d - wall.point), A @ v_d, A @ a_d
    np.testing.assert_allclose(got[0], (F_d[0] - Fe[0] - B[0] * kin.zdot[0]) / M[0], rtol=1e-12)
    ref = zd_ddot + (B * (zd_dot - kin.zdot) + K * (zd - kin.z)) / M
    np.testing.assert_allclose(got[1:], ref[1:], rtol=1e-12)
    np.testing.assert_allclose(task.desired_force_world(), A[0] * F_d[0], rtol=1e-14)  # Aᵀ (I − S) F_d
    np.testing.assert_allclose(task.measured_force(forces), Fe, rtol=1e-14)
    # a scalar push f_d is F_d = −f_d n̂ seen on each axis
    push = T.ContactForceTask(panda, wall, frame="panda_link5", selection=(0, 1, 1), frame_rotation=R, force=25.0)
    np.testing.assert_allclose(push.desired_force(), -25.0 * (A @ wall.normal), rtol=1e-14)


def test_the_one_row_contact_task_gives_the_same_rows_as_before(robot, rng):
    """Without a selection the task is the original one-row task, bit for bit: z = n̂ᵀ(p − p_s), J = n̂ᵀJ_p,
    drift n̂ᵀJ̇_p q̇, ż = n̂ᵀṗ and z̈_t = (−(f_d − f) − B_z ż)/M_z with f = −n̂ᵀF_ze; and its row is the normal
    row of the selection task in the default frame (first axis n̂)."""
    frame = T.chain_segments(robot)[2].frame_a
    wall = hi.Plane(point=(-0.5, 0.1, 0.2), normal=(1.0, 0.3, 0.2 if not robot.planar else 0.0))
    q = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
    v = rng.uniform(-0.5, 0.5, robot.nv)
    st = robot.state(q, v)
    task = T.ContactForceTask(robot, wall, frame=frame, force=40.0, mass=4.0, damping=800.0)
    kin = task.kinematics(st, 0.0)
    pk = st.point(frame)
    n = wall.normal
    np.testing.assert_array_equal(kin.z, np.array([n @ (pk.position - wall.point)]))
    np.testing.assert_array_equal(kin.J, n[None, :] @ pk.jacobian)
    np.testing.assert_array_equal(kin.drift, np.array([n @ pk.drift]))
    np.testing.assert_array_equal(kin.zdot, np.array([n @ pk.velocity]))
    np.testing.assert_array_equal(kin.force_jacobian, pk.jacobian)
    forces = np.array([[0.0, 0.0, 0.0], [-30.0, 2.0, 1.0]])
    f = float(-(n @ forces[1]))
    np.testing.assert_array_equal(task.target(kin, 0.0, forces),
                                  np.array([(-(40.0 - f) - 800.0 * float(kin.zdot[0])) / 4.0]))
    np.testing.assert_array_equal(task.target(kin, 0.0, forces[:1]),  # no sensor row: f = 0
                                  np.array([(-(40.0 - 0.0) - 800.0 * float(kin.zdot[0])) / 4.0]))
    np.testing.assert_array_equal(task.desired_force_world(), -40.0 * n)
    assert task.m == 1 and task.selection is None
    sel = (0.0, 1.0) if robot.planar else (0.0, 1.0, 1.0)
    full = T.ContactForceTask(robot, wall, frame=frame, force=40.0, mass=4.0, damping=800.0, selection=sel)
    kin_full = full.kinematics(st, 0.0)
    np.testing.assert_allclose(kin_full.J[0], kin.J[0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(kin_full.drift[0], kin.drift[0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(full.target(kin_full, 0.0, forces)[0], task.target(kin, 0.0, forces)[0], rtol=1e-13)


@pytest.mark.parametrize("normal", [(0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.3, -0.4, 0.0), (0.0, 0.0, 1.0),
                                    (0.0, 0.0, -2.0), (0.2, 0.5, -0.7)])
def test_plane_frame_is_a_rotation_with_the_normal_first(normal):
    R = T.plane_frame(normal)
    n = np.asarray(normal) / np.linalg.norm(normal)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(R[:, 0], n, atol=1e-15)
    if n[2] == 0.0:  # a normal in a planar arm's plane: the third axis is e_z, the first two are in the plane
        np.testing.assert_allclose(R[:, 2], (0.0, 0.0, 1.0), atol=1e-15)


def test_contact_task_with_a_selection_refuses_bad_input(planar, panda):
    wall = hi.Plane(point=(1.0, 0.0, 0.0), normal=(-1.0, 0.0, 0.0))
    cft = T.ContactForceTask
    with pytest.raises(hi.DimensionError, match="selection"):
        cft(planar, wall, frame="link3", selection=(0, 1, 1))  # a planar arm has two in-plane axes
    with pytest.raises(hi.DimensionError, match="selection"):
        cft(panda, wall, frame="panda_link5", selection=(0, 1))
    with pytest.raises(hi.TaskDefinitionError, match="only 0 and 1"):
        cft(planar, wall, frame="link3", selection=(0, 0.5))
    with pytest.raises(hi.DimensionError, match="frame_rotation"):
        cft(planar, wall, frame="link3", selection=(0, 1), frame_rotation=np.eye(2))
    with pytest.raises(hi.TaskDefinitionError, match="rotation matrix"):
        cft(panda, wall, frame="panda_link5", selection=(0, 1, 1), frame_rotation=2 * np.eye(3))
    with pytest.raises(hi.TaskDefinitionError, match="rotation matrix"):  # a reflection
        cft(panda, wall, frame="panda_link5", selection=(0, 1, 1), frame_rotation=np.diag([1.0, 1.0, -1.0]))
    tilted = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # a turn about x
    with pytest.raises(hi.TaskDefinitionError, match="planar arm's plane"):
        cft(planar, wall, frame="link3", selection=(0, 1), frame_rotation=tilted)
    with pytest.raises(hi.TaskDefinitionError, match=r"planar arm's plane.*surface normal"):
        cft(planar, hi.Plane(normal=(1.0, 0.0, 1.0)), frame="link3", selection=(0, 1))
    with pytest.raises(hi.TaskDefinitionError, match="trajectory given without a selection"):
        cft(planar, wall, frame="link3", trajectory=hi.trajectories.Constant((1.0, 0.0, 0.0)))
    with pytest.raises(hi.TaskDefinitionError, match="frame_rotation, stiffness given without a selection"):
        cft(planar, wall, frame="link3", frame_rotation=np.eye(3), stiffness=1e3)
    with pytest.raises(hi.TaskDefinitionError, match="no position-controlled axis"):
        cft(planar, wall, frame="link3", selection=(0, 0), trajectory=hi.trajectories.Constant((1.0, 0.0, 0.0)))
    with pytest.raises(hi.InvalidParameter, match=r"stiffness\[1\]"):
        cft(planar, wall, frame="link3", selection=(0, 1), stiffness=(1e3, -1.0))
    with pytest.raises(hi.InvalidParameter, match=r"mass\[0\]"):
        cft(planar, wall, frame="link3", selection=(0, 1), mass=0.0)
    with pytest.raises(hi.DimensionError, match="damping"):
        cft(planar, wall, frame="link3", selection=(0, 1), damping=(1.0, 2.0, 3.0))
    with pytest.raises(hi.DimensionError, match="force"):
        cft(planar, wall, frame="link3", selection=(0, 1), force=(1.0, 2.0, 3.0))
    with pytest.raises(hi.InvalidParameter, match="force"):
        cft(planar, wall, frame="link3", selection=(0, 1), force=-5.0)  # a push is ≥ 0
    with pytest.raises(hi.TaskDefinitionError, match="non-zero"):
        T.plane_frame((0.0, 0.0, 0.0))
    with pytest.raises(hi.TaskDefinitionError, match="no position target"):
        cft(planar, wall, frame="link3").desired(0.0)
