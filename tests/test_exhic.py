"""ExHIC and the extended task space on real robots (docs/theory.md §1–§4)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hybrid_impedance as hi
from hybrid_impedance.scenarios.seed001 import seed001_arm
from hybrid_impedance.subspaces import (
    Metric,
    NullSpaceBasis,
    compute_extended_task_space,
    compute_null_space_basis,
)
from oracles import fd_extended_drift

PANDA = hi.load_robot("panda")
PLANAR = seed001_arm()
ROWS = {"planar": [0, 1], "panda": [0, 1, 2, 3, 4, 5]}


def config(robot, fractions):
    f = np.asarray(fractions[: robot.nq])
    return robot.q_min + (robot.q_max - robot.q_min) * (0.05 + 0.9 * f)


def decompose(robot, rows, q, v, E_F=None, W="H"):
    s = robot.state(q, v)
    J = s.tip_jacobian[rows]
    Hm = Metric.from_cholesky(s.H_cho)
    met = Hm if W == "H" else Metric.identity(robot.nv)
    V = compute_null_space_basis(J)
    m = len(rows)
    E = np.zeros((0, m)) if E_F is None else E_F
    N = hi.subspaces.compute_motion_basis(E)
    return s, J, compute_extended_task_space(J, met, Hm, V, E, N)


fractions = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7)
near_singular = st.sampled_from(["none", "stretched", "wrist"])


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(fr=fractions, which=st.sampled_from(["planar", "panda"]), sing=near_singular, k=st.integers(0, 1))
def test_extended_task_space_identities_on_robots(fr, which, sing, k):
    robot = PLANAR if which == "planar" else PANDA
    rows = ROWS[which]
    q = config(robot, fr)
    if sing == "stretched":
        q[1:] = 1e-3 if which == "planar" else q[1:]
        if which == "panda":
            q[3] = robot.q_max[3]  # elbow as stretched as the limit allows
    elif sing == "wrist" and which == "panda":
        q[5] = 1e-3 + robot.q_min[5] * 0 + 0.02  # joints 5 and 7 nearly aligned
    v = np.linspace(-0.5, 0.5, robot.nv)
    m = len(rows)
    E_F = np.eye(m)[[1]] if k else None
    _, J, ets = decompose(robot, rows, q, v, E_F)
    n = robot.nv
    scale = np.linalg.norm(ets.J_E) * np.linalg.norm(ets.J_E_inv)
    assert np.abs(ets.J_E @ ets.J_E_inv - np.eye(n)).max() <= 1e-9 * scale
    assert ets.coupling() <= 1e-9
    assert np.abs(J @ ets.V).max() <= 1e-10 * np.linalg.norm(J)
    np.testing.assert_allclose(ets.J_N @ ets.V, np.eye(n - m), atol=1e-9)
    assert np.abs(ets.J_N @ ets.J_pinv).max() <= 1e-9 * np.linalg.norm(ets.J_N) * np.linalg.norm(ets.J_pinv)
    xdot = J @ v
    np.testing.assert_allclose(ets.J_pinv @ xdot + ets.V @ (ets.J_N @ v), v, atol=1e-9 * (1 + scale))


def test_identities_fail_with_identity_metric():
    q = config(PANDA, np.full(7, 0.4))
    _, _, ets_H = decompose(PANDA, ROWS["panda"], q, np.zeros(7), np.eye(6)[[2]], "H")
    _, _, ets_I = decompose(PANDA, ROWS["panda"], q, np.zeros(7), np.eye(6)[[2]], "I")
    assert ets_H.coupling() < 1e-12 and ets_I.coupling() > 1e-3


@pytest.mark.parametrize("rows", [slice(0, 6), slice(0, 3)])
def test_null_space_basis_is_continuous_along_a_panda_trajectory(rows):
    basis = NullSpaceBasis()
    q0 = PANDA.neutral() + 0.3
    dt = 2e-3
    steps, jumps_raw = [], []
    prev_q, prev_V, prev_raw = None, None, None
    for i in range(1000):  # 2 s
        t = i * dt
        q = q0 + 0.6 * np.sin(np.array([1.0, 1.3, 0.7, 1.1, 1.7, 0.9, 1.5]) * t)
        J = PANDA.state(q).tip_jacobian[rows]
        V = basis.compute(J)
        raw = np.linalg.svd(J)[2][J.shape[0]:].T  # naive SVD basis
        if prev_V is not None:
            motion = np.linalg.norm(q - prev_q)
            steps.append(np.linalg.norm(V - prev_V) / motion)
            jumps_raw.append(np.linalg.norm(raw - prev_raw))
        prev_q, prev_V, prev_raw = q, V, raw
    assert max(steps) < 10.0  # ‖ΔV‖ is of the order of ‖Δq‖
    if rows.stop == 3:  # r = 4: the raw SVD basis rotates inside the null space (the test bites)
        assert max(jumps_raw) > 0.5


PANDA_Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
PLANAR_Q0 = np.array([0.3, -1.2, -0.9])


def spatial_gains(task="pose"):
    """Explicit target inertias: M = Λ is far too fast for a light wrist at 500 Hz."""
    rows = slice(0, 6 if task == "pose" else 3)
    M = np.array([2.0, 2, 2, 0.2, 0.2, 0.2])[rows]
    K = np.array([400.0, 400, 400, 40, 40, 40])[rows]
    return hi.ExHICGains(M_P=M, K_P=K, B_P=2 * np.sqrt(K * M))


def free_motion_controller(robot, task, **kw):
    p0 = robot.state(PLANAR_Q0 if robot.planar else PANDA_Q0).tip_position
    traj = hi.trajectories.Polyline([p0, p0 + np.array([0.05, -0.04, 0.03 if not robot.planar else 0.0])], [1.0])
    if not robot.planar:
        kw["gains"] = spatial_gains(task)
    return hi.ExHIC(robot, trajectory=traj, task=task, damping=(0.0, 0.0), **kw)


@pytest.mark.parametrize("which,task", [("planar", "xy"), ("panda", "pose"), ("panda", "position")])
def test_closed_loop_accelerations_equal_the_targets(which, task):
    """Exact model, no contact: J_E q̈ + h_E = a_E at every control step (docs/theory.md §4.2)."""
    robot = PLANAR if which == "planar" else PANDA
    ctrl = free_motion_controller(robot, task)
    q0 = PLANAR_Q0 if robot.planar else PANDA_Q0
    data = robot.create_data()
    worst = []

    class Check(hi.ControllerBase):
        def compute(self, t, q, v, f_meas=None):
            tau = ctrl.compute(t, q, v, f_meas)
            ex = ctrl.last.extras
            qdd = pin.aba(robot.model, data, q, v, tau)
            lhs = ctrl.decomposition().J_E @ qdd + ex["h_E"]
            worst.append(np.abs(lhs - ex["a_E"]).max() / max(1.0, np.abs(ex["a_E"]).max()))
            return tau

        def reset(self):
            ctrl.reset()

        @property
        def last(self):
            return ctrl.last

    log = hi.Simulator(robot, dt=1e-3, control_rate=500.0).run(Check(robot), q0, duration=1.0, progress=False)
    assert max(worst) < 1e-8, max(worst)
    assert np.abs(log.errors["position"][-1]).max() < 1e-3  # and it tracks


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_force_mode_accelerations_and_drifts_against_finite_differences(which, rng):
    """In force mode on a curved surface: targets hold with the true contact force, and the
    analytic drifts h_E match an independent finite difference of J_E along q̇."""
    robot = PLANAR if which == "planar" else PANDA
    rows = ROWS[which]
    q = config(robot, rng.uniform(0.3, 0.7, 7))
    v = rng.uniform(-0.4, 0.4, robot.nv)
    x = robot.state(q).tip_position
    center = x + np.array([0.0, -0.25, 0.0]) if robot.planar else x + np.array([0.05, 0.0, -0.25])
    ball = hi.Sphere(center=center, radius=float(np.linalg.norm(x - center)) - 1e-4, velocity=(0.02, 0.01, 0))
    ctrl = hi.ExHIC(robot, surface=ball, force=10.0, contact=hi.ContactSwitch(mode="force"), damping=(0, 0),
                    task="xy" if robot.planar else "pose", gains=None if robot.planar else spatial_gains())
    F = -8.0 * (x - center) / np.linalg.norm(x - center)
    t = 0.3
    tau = ctrl.compute(t, q, v, F)
    ex = ctrl.last.extras
    ets = ctrl.decomposition()
    st_ = robot.state(q, v)
    qdd = pin.aba(robot.model, robot.create_data(), q, v, tau - st_.tip_jacobian[:3].T @ F)
    np.testing.assert_allclose(ets.J_E @ qdd + ex["h_E"], ex["a_E"], rtol=1e-8, atol=1e-8)

    # independent finite difference of J_E(t) q̇ along q(t) = q + t q̇, sphere moving, bases transported
    def force_rows(xe, te):
        n = (xe - ball.center_at(te)) / np.linalg.norm(xe - ball.center_at(te))
        E = np.zeros((1, len(rows)))
        E[0, :3 if not robot.planar else 2] = n[:3 if not robot.planar else 2]
        return E

    fd = fd_extended_drift(robot, q, v, t, rows, force_rows, ets)
    np.testing.assert_allclose(ex["h_E"], fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_redundancy_zero_arm_works():
    ur5 = hi.load_robot("ur5")
    q0 = np.array([0.0, -1.2, 1.5, -1.8, -1.5, 0.3])
    ctrl = hi.ExHIC(ur5, task="pose", gains=spatial_gains())
    tau = ctrl.compute(0.0, q0, np.zeros(6), np.zeros(3))
    assert tau.shape == (6,) and np.all(np.isfinite(tau))
    ets = ctrl.decomposition()
    assert ets.V.shape == (6, 0) and ets.J_N.shape == (0, 6) and ets.Lam_N.shape == (0, 0)
    log = hi.Simulator(ur5).run(ctrl, q0, duration=0.5, progress=False)
    assert np.abs(log.errors["position"]).max() < 1e-6  # holds its pose exactly


def test_contact_switch_hysteresis(planar):
    wall = hi.Plane(point=(0, 0, 0), normal=(0, 1, 0))
    ctrl = hi.ExHIC(planar, surface=wall, force=20.0, contact=hi.ContactSwitch(on=1.0, off=0.2, dwell=0.05))
    q = np.deg2rad([60.0, -90.0, -30.0])
    v = np.zeros(3)
    seq = [(0.0, 0.0), (0.002, 5.0), (0.004, 0.0), (0.006, 0.5), (0.008, 0.0), (0.05, 0.0), (0.2, 0.0)]
    modes = []
    for t, f in seq:
        ctrl.compute(t, q, v, np.array([0.0, -f, 0.0]))
        modes.append(ctrl.in_contact)
    # on at 5 N; a short drop (chatter) does not switch off; off after 50 ms below 0.2 N
    assert modes == [False, True, True, True, True, True, False]


def test_exhic_input_errors(planar, panda):
    with pytest.raises(hi.InvalidParameter, match="task"):
        hi.ExHIC(planar, task="pose")
    with pytest.raises(hi.InvalidParameter, match="metric"):
        hi.ExHIC(panda, metric="J")
    with pytest.raises(hi.InvalidGain, match="B_P"):
        hi.ExHIC(panda, gains=hi.ExHICGains(B_P=-1.0))
    with pytest.raises(hi.DimensionError, match="q"):
        hi.ExHIC(panda).compute(0.0, np.zeros(3), np.zeros(7), None)
    q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
    with pytest.raises(hi.DimensionError, match=r"trajectory\(t\)"):  # a callable's outputs: three (3,) arrays
        hi.ExHIC(panda, trajectory=lambda t: (np.zeros(3), np.zeros(3))).compute(0.0, q0, np.zeros(7), None)
    p0 = panda.state(q0).tip_position
    tau = hi.ExHIC(panda, trajectory=lambda t: (p0, np.zeros(3), np.zeros(3))).compute(0.0, q0, np.zeros(7), None)
    assert np.isfinite(tau).all()


def test_exhic_line_scenario_meets_every_criterion():
    res = hi.scenarios.run("exhic_line", progress=False)
    m = res.metrics
    assert res.passed, res.summary()
    assert m["force_error_max"] <= 0.2 and m["force_error_rms"] <= 0.05
    assert m["tangential_error_max"] <= 0.1 and m["coupling_max"] <= 1e-9
    assert m["manipulability_gain"] > 0  # against the κ = 0 comparison run
    assert "kappa0" in res.comparison_logs


def test_exhic_transition_scenario_meets_every_criterion():
    res = hi.scenarios.run("exhic_transition", progress=False)
    m = res.metrics
    assert res.passed, res.summary()
    assert m["contact_events"] == 1 and m["contact_losses"] == 0
    assert m["force_error_max"] <= 1.0 and m["tangential_error_max"] <= 2.0
    assert m["null_disturbance_ratio"] < 1.0  # against the W = I comparison run
    assert np.isfinite(m["impact_force_peak"]) and m["impact_force_peak"] > 20.0


@pytest.mark.parametrize("name", ["exhic_line", "exhic_transition"])
def test_exhic_scenarios_take_gains_and_name_the_fields_they_know(name):
    """``gains=`` replaces ExHICGains fields in the main run and its comparison (recorded in params); an unknown
    field is the library's InvalidParameter, listing the fields there are."""
    sc = hi.scenarios.build(name, gains={"B_F": 80.0, "friction_lead": 0.0})
    other = next(iter(sc.comparisons.values()))()
    for ctrl in (sc.controller, other.controller):
        assert ctrl._B_F[0, 0] == 80.0 and ctrl.friction_lead == 0.0
    assert sc.params["gains"] == {"B_F": 80.0, "friction_lead": 0.0}
    assert hi.scenarios.build(name).controller._B_F[0, 0] == hi.ExHICGains().B_F
    with pytest.raises(hi.InvalidParameter, match=r"gains = \['K_f'\].*friction_lead"):
        hi.scenarios.build(name, gains={"K_f": 1.0})


def test_cli_run_exhic_line_writes_json_and_plot(tmp_path):
    res = subprocess.run([sys.executable, "-m", "hybrid_impedance", "run", "exhic_line", "--json",
                          str(tmp_path / "m.json"), "--plot", str(tmp_path / "p.png"), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert json.loads((tmp_path / "m.json").read_text())["passed"]
    assert (tmp_path / "p.png").stat().st_size > 20_000
