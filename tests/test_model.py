"""Model layer: finite-difference checks of every Jacobian and drift, the (check)
identities of docs/theory.md §0 and §7, closed forms of the planar arm, loaders."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
from conftest import random_state
from hybrid_impedance.model import state as state_mod

EPS = 1e-6


def fd_along(robot, q, v, fun, eps=EPS):
    """Central difference of fun(q) along the velocity v: d/dt fun(q(t))."""
    qp = pin.integrate(robot.model, q, eps * v)
    qm = pin.integrate(robot.model, q, -eps * v)
    return (fun(qp) - fun(qm)) / (2 * eps)


def states_along(robot, q, v, eps=EPS):
    """States at q ± eps v with velocity v (for time derivatives at constant velocity)."""
    return (
        robot.state(pin.integrate(robot.model, q, eps * v), v),
        robot.state(pin.integrate(robot.model, q, -eps * v), v),
    )


@pytest.mark.parametrize("trial", range(5))
def test_tip_jacobian_velocity_and_drift_match_finite_differences(robot, rng, trial):
    q, v = random_state(robot, rng)
    st = robot.state(q, v)
    # J v is the tip velocity: FD of the tip position (linear) and of the rotation (angular)
    dpos = fd_along(robot, q, v, lambda x: robot.tip_pose(x).translation)
    np.testing.assert_allclose(st.tip_jacobian[:3] @ v, dpos, atol=1e-7)
    Rp = robot.tip_pose(pin.integrate(robot.model, q, EPS * v)).rotation
    Rm = robot.tip_pose(pin.integrate(robot.model, q, -EPS * v)).rotation
    w = pin.log3(Rp @ Rm.T) / (2 * EPS)
    np.testing.assert_allclose(st.tip_jacobian[3:] @ v, w, atol=1e-7)
    # dJ/dt and the drift dJ/dt v (classical acceleration at qdd = 0)
    sp, sm = states_along(robot, q, v)
    dJ = (sp.tip_jacobian - sm.tip_jacobian) / (2 * EPS)
    np.testing.assert_allclose(st.tip_jacobian_dot, dJ, atol=1e-6)
    np.testing.assert_allclose(st.tip_drift, dJ @ v, atol=1e-6)
    # classical acceleration identity (docs/theory.md §0)
    data = robot.create_data()
    pin.forwardKinematics(robot.model, data, q, v, np.zeros(robot.nv))
    pin.updateFramePlacements(robot.model, data)
    ca = pin.getFrameClassicalAcceleration(robot.model, data, robot.tip_id, pin.LOCAL_WORLD_ALIGNED)
    np.testing.assert_allclose(st.tip_drift, ca.vector, atol=1e-12)


@pytest.mark.parametrize("trial", range(3))
def test_point_on_link_jacobian_and_drift(robot, rng, trial):
    q, v = random_state(robot, rng)
    frame = robot.frame_names[len(robot.frame_names) // 2]
    offset = rng.uniform(-0.2, 0.2, 3)
    st = robot.state(q, v)
    pk = st.point(frame, offset)

    def pos(x):
        pose = robot.frame_pose(x, frame)
        return pose.translation + pose.rotation @ offset

    np.testing.assert_allclose(pk.position, pos(q), atol=1e-12)
    np.testing.assert_allclose(pk.jacobian @ v, fd_along(robot, q, v, pos), atol=1e-7)
    sp, sm = states_along(robot, q, v)
    dJ = (sp.point(frame, offset).jacobian - sm.point(frame, offset).jacobian) / (2 * EPS)
    np.testing.assert_allclose(pk.jacobian_dot, dJ, atol=1e-6)
    # second derivative of the position along a constant velocity = drift
    h = 1e-4
    acc = (pos(pin.integrate(robot.model, q, h * v)) - 2 * pos(q) + pos(pin.integrate(robot.model, q, -h * v))) / h**2
    np.testing.assert_allclose(pk.drift, acc, atol=1e-5)


@pytest.mark.parametrize("trial", range(3))
def test_manipulability_gradient_matches_finite_differences(robot, rng, trial):
    q, _ = random_state(robot, rng, margin=0.3)
    st = robot.state(q)
    grad = st.manipulability_gradient()
    fd = np.array([
        (robot.state(q + EPS * e).manipulability() - robot.state(q - EPS * e).manipulability()) / (2 * EPS)
        for e in np.eye(robot.nv)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)
    J = st.tip_jacobian[[0, 1]] if robot.planar else st.tip_jacobian
    assert st.manipulability() == pytest.approx(np.sqrt(np.linalg.det(J @ J.T)), rel=1e-12)


@pytest.mark.parametrize("trial", range(3))
def test_christoffel_identities(robot, rng, trial):
    q, v = random_state(robot, rng)
    st = robot.state(q, v)
    H, C = st.H, st.C
    np.testing.assert_allclose(H, H.T, atol=0)  # symmetrised
    assert np.linalg.eigvalsh(H).min() > 0
    # Hdot - 2C is skew, with Hdot by finite differences
    sp, sm = states_along(robot, q, v)
    Hdot = (sp.H - sm.H) / (2 * EPS)
    S = Hdot - 2 * C
    np.testing.assert_allclose(S + S.T, 0, atol=1e-6 * max(1.0, np.abs(Hdot).max()))
    np.testing.assert_allclose(st.H_dot, Hdot, atol=1e-6 * max(1.0, np.abs(Hdot).max()))
    # C(q,u) w = C(q,w) u (the Christoffel form's symmetry used by polarisation)
    u, w = rng.standard_normal((2, robot.nv))
    Cu = robot.state(q, u).C
    Cw = robot.state(q, w).C
    np.testing.assert_allclose(Cu @ w, Cw @ u, atol=1e-10)
    # nonlinear effects and gravity against RNEA
    data = robot.create_data()
    np.testing.assert_allclose(st.nle, pin.nonLinearEffects(robot.model, data, q, v), atol=1e-10)
    np.testing.assert_allclose(st.g, pin.rnea(robot.model, data, q, 0 * v, 0 * v), atol=1e-10)


@pytest.mark.parametrize("trial", range(3))
def test_regressors(robot, rng, trial):
    q, v = random_state(robot, rng)
    a, v_r, a_r = rng.standard_normal((3, robot.nv))
    st = robot.state(q, v)
    pi = robot.dynamic_parameters()
    assert pi.shape == (10 * (robot.model.njoints - 1),)
    Y = st.regressor(v, a)
    np.testing.assert_allclose(Y @ pi, st.H @ a + st.C @ v + st.g, atol=1e-9)
    Ysl = st.slotine_li_regressor(v_r, a_r)
    np.testing.assert_allclose(Ysl @ pi, st.H @ a_r + st.C @ v_r + st.g, atol=1e-9)
    # linear in the parameters: doubling the masses doubles the wrong part only through pi
    np.testing.assert_allclose(Ysl @ (2 * pi), 2 * (st.H @ a_r + st.C @ v_r + st.g), atol=1e-8)


def test_planar_arm_matches_urdf_and_closed_form(planar, rng):
    built = hi.planar_arm(lengths=(1.0, 0.7, 0.5), masses=(5.0, 3.5, 2.5))
    lengths, masses = np.array([1.0, 0.7, 0.5]), np.array([5.0, 3.5, 2.5])
    assert built.planar and planar.planar
    for _ in range(10):
        q, v = random_state(planar, rng)
        a, b = planar.state(q, v), built.state(q, v)
        np.testing.assert_allclose(a.H, b.H, atol=1e-12)
        np.testing.assert_allclose(a.g, b.g, atol=1e-12)
        np.testing.assert_allclose(a.C, b.C, atol=1e-12)
        np.testing.assert_allclose(a.tip_position, b.tip_position, atol=1e-12)
        # closed form: tip position and gravity torque (gravity -y, 9.81)
        th = np.cumsum(q)
        joints = np.vstack([[0, 0], np.cumsum(lengths[:, None] * np.c_[np.cos(th), np.sin(th)], axis=0)])
        np.testing.assert_allclose(a.tip_position[:2], joints[-1], atol=1e-12)
        assert a.tip_angle == pytest.approx(np.arctan2(np.sin(th[-1]), np.cos(th[-1])))
        com_x = joints[:-1, 0] + 0.5 * lengths * np.cos(th)
        g_closed = np.array([9.81 * np.sum(masses[i:] * (com_x[i:] - joints[i, 0])) for i in range(3)])
        np.testing.assert_allclose(a.g, g_closed, atol=1e-10)
        assert a.task_jacobian.shape == (3, 3)
        np.testing.assert_allclose(a.task_jacobian[2], np.ones(3))


def test_planar_arm_any_size_and_base():
    arm = hi.planar_arm(lengths=(0.5, 0.4, 0.3), masses=(2, 1.5, 1), base=(0, 0.5))
    st = arm.state(np.zeros(3))
    np.testing.assert_allclose(st.tip_position, [1.2, 0.5, 0])
    big = hi.planar_arm(lengths=[0.1] * 15, masses=[0.5] * 15)
    assert big.nv == 15 and big.planar
    with pytest.raises(hi.DimensionError, match="masses"):
        hi.planar_arm(lengths=(1, 1), masses=(1,))
    with pytest.raises(hi.InvalidParameter, match=r"lengths\[1\]"):
        hi.planar_arm(lengths=(1, -1), masses=(1, 1))


def test_registry_and_limits(panda):
    assert panda.nv == 7 and panda.tip == "panda_hand_tcp" and not panda.planar
    np.testing.assert_allclose(panda.tau_max, [87, 87, 87, 87, 12, 12, 12])
    assert panda.q_min.shape == (7,) and np.all(panda.q_min < panda.q_max)
    planar = hi.load_robot("planar_3r")
    np.testing.assert_allclose(planar.q_max, np.deg2rad(170) * np.ones(3))
    np.testing.assert_allclose(planar.tau_max, 400)
    np.testing.assert_allclose(planar.model.gravity.linear, [0, -9.81, 0])
    custom = hi.load_robot("planar_3r", tau_max=[100, 50, 10], q_min=[-1, -1, -1])
    np.testing.assert_allclose(custom.tau_max, [100, 50, 10])
    np.testing.assert_allclose(custom.q_min, -1)
    ur5 = hi.load_robot("ur5")
    assert ur5.nv == 6 and ur5.tip == "tool0"
    assert "panda" in hi.registered_robots() and "xarm7" in hi.registered_robots()


def test_load_urdf_path_with_tip_and_locked_joint(tmp_path):
    src = hi.model.robots_dir() / "planar_3r.urdf"
    r = hi.load_robot(src, tip="link3", locked_joints=("joint3",))
    assert r.nv == 2 and r.tip == "link3"
    r3 = hi.load_robot(str(src))
    assert r3.nv == 3 and r3.tip == "tip"  # default tip: last frame


def test_loader_errors(tmp_path):
    with pytest.raises(hi.RobotNotFound, match=r"planar_3r.*panda|panda.*planar_3r"):
        hi.load_robot("no_such_robot")
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x">\n  <link name="a">\n  </lnk>\n</robot>\n')
    with pytest.raises(hi.ModelError, match=r"bad\.urdf.*line 3"):
        hi.load_robot(bad)
    with pytest.raises(hi.FrameNotFound, match=r"no_frame.*available frames.*tip"):
        hi.load_robot("planar_3r", tip="no_frame")
    with pytest.raises(hi.FrameNotFound, match="no_joint"):
        hi.load_robot("planar_3r", locked_joints=("no_joint",))
    with pytest.raises(hi.ModelError, match="FreeFlyer"):
        hi.load_robot("solo12")
    with pytest.raises(hi.InvalidParameter, match="tau_max"):
        hi.load_robot("planar_3r", tau_max=[1, 0, 1])


def test_state_input_errors(planar):
    with pytest.raises(hi.DimensionError, match=r"q: expected shape \(3,\), got \(2,\)"):
        planar.state([0, 0])
    with pytest.raises(hi.NonFiniteError, match="v contains NaN"):
        planar.state([0, 0, 0], [0, np.nan, 0])
    with pytest.raises(hi.FrameNotFound, match="available frames"):
        planar.state([0, 0, 0]).point("nowhere")


def test_each_quantity_computed_once(planar, monkeypatch):
    calls: dict[str, int] = {}
    for name in ("crba", "computeCoriolisMatrix", "computeGeneralizedGravity", "computeJointJacobiansTimeVariation"):
        real = getattr(pin, name)

        def counted(*args, _real=real, _name=name):
            calls[_name] = calls.get(_name, 0) + 1
            return _real(*args)

        monkeypatch.setattr(state_mod.pin, name, counted)
    st = hi.RobotState(planar, [0.1, 0.2, 0.3], [0.3, 0.2, 0.1])
    for _ in range(3):
        seen = (st.H, st.C, st.g, st.nle, st.H_dot, st.H_cho, st.task_jacobian, st.tip_drift)
        assert all(x is not None for x in seen)
        st.point("link2", (0.1, 0, 0))
    assert calls == {"crba": 1, "computeCoriolisMatrix": 1, "computeGeneralizedGravity": 1,
                     "computeJointJacobiansTimeVariation": 1}


def test_stale_state_raises(planar):
    ws = planar.create_workspace()
    old = planar.state([0.1, 0.2, 0.3], workspace=ws)
    planar.state([0.0, 0.0, 0.0], workspace=ws)
    with pytest.raises(hi.HybridImpedanceError, match="stale"):
        old.point("link2")


def test_nle_with_and_without_C(planar):
    """nle by RNEA (C not formed) equals C q̇ + g (C and g computed first)."""
    q, v = [0.1, 0.2, 0.3], [0.3, -0.2, 0.5]
    alone = hi.RobotState(planar, q, v)
    first = hi.RobotState(planar, q, v)
    Cv_g = first.C @ first.v + first.g
    np.testing.assert_allclose(alone.nle, Cv_g, rtol=1e-12, atol=1e-12)
    assert "C" not in alone.__dict__  # the RNEA pass did not need the Coriolis matrix
    np.testing.assert_array_equal(first.nle, Cv_g)


def test_tip_terms_equal_the_state_and_make_older_states_stale():
    """``tip_terms`` (the compiled steps' Pinocchio terms) are the RobotState's, and a state built
    on the same workspace before them is stale afterwards."""
    import hybrid_impedance as hi
    from hybrid_impedance.model.state import Workspace, tip_terms

    R = hi.load_robot("panda")
    rng = np.random.default_rng(8)
    q, v = R.neutral() + 0.3 * rng.standard_normal(7), rng.standard_normal(7)
    st = hi.RobotState(R, q, v)
    ws = Workspace(R)
    old = hi.RobotState(R, q, v, workspace=ws)
    x, Rot, J, dJ, H, nle = tip_terms(R, ws, q, v)
    np.testing.assert_allclose(x, st.tip_position, atol=1e-15)
    np.testing.assert_allclose(Rot, st.tip_rotation, atol=1e-15)
    np.testing.assert_allclose(J, st.tip_jacobian, atol=1e-15)
    np.testing.assert_allclose(dJ, st.tip_jacobian_dot, atol=1e-15)
    np.testing.assert_allclose(np.triu(H), np.triu(st.H), atol=1e-14)
    np.testing.assert_allclose(nle, st.nle, atol=1e-12)
    with pytest.raises(hi.HybridImpedanceError, match="stale"):
        old.point(R.tip)  # it would read tip_terms' kinematics


@pytest.mark.parametrize("robot", ["panda", "ur10", "planar_3r"])
def test_tip_dynamics_reads_the_tip_off_the_coriolis_pass_bit_for_bit(robot):
    """``tip_dynamics`` takes the tip kinematics from ``computeCoriolisMatrix``'s pass (no
    ``computeJointJacobiansTimeVariation`` sweep): bit for bit the RobotState's x, R, J, J̇ and its C, g,
    H's upper triangle; a state built on the same workspace before it is stale afterwards."""
    import hybrid_impedance as hi
    from hybrid_impedance.model.state import Workspace, tip_dynamics

    R = hi.load_robot(robot)
    rng = np.random.default_rng(81)
    ws = Workspace(R)
    for _ in range(20):
        q, v = R.random_configuration(rng), 2.0 * rng.standard_normal(R.nv)
        st = hi.RobotState(R, q, v)
        old = hi.RobotState(R, q, v, workspace=ws)
        x, Rot, J, dJ, H, C, g = tip_dynamics(R, ws, q, v)
        for got, want in ((x, st.tip_position), (Rot, st.tip_rotation), (J, st.tip_jacobian),
                          (dJ, st.tip_jacobian_dot), (np.triu(H), np.triu(st.H)), (C, st.C), (g, st.g)):
            np.testing.assert_array_equal(got, want)
        with pytest.raises(hi.HybridImpedanceError, match="stale"):
            old.point(R.tip)
