"""Torques a real arm can take: saturation to τ_max by default, and a best effort that never gives up
the torque limits (softened joint bounds instead), each reported as an event naming the joints."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance import tasks as T
from hybrid_impedance.qp.solver import PriorityQP

PANDA_Q = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
FAMILIES = [hi.AHIC, hi.AHICSelfMotion, hi.AdaptiveAHIC]


@pytest.fixture(scope="module")
def panda():
    return hi.load_robot("panda")


def _fast_states(robot, rng, count):
    """States inside the limits with joint velocities of N(0, 2) rad/s (as the issue's)."""
    for _ in range(count):
        q = rng.uniform(robot.q_min + 0.05, robot.q_max - 0.05)
        yield q, rng.normal(0.0, 2.0, robot.nv)


def test_saturation_is_on_by_default_and_names_the_joints(panda):
    rng = np.random.default_rng(11)
    law = hi.ExHIC(panda, task="pose", safety=hi.Safety(saturate=False))
    ctrl = hi.ExHIC(panda, task="pose")
    assert hi.Safety().saturate
    over = 0
    for i, (q, v) in enumerate(_fast_states(panda, rng, 40)):
        raw = law.compute(0.01 * i, q, v, np.zeros(3))
        tau = ctrl.compute(0.01 * i, q, v, np.zeros(3))
        assert np.all(np.abs(tau) <= panda.tau_max)
        hit = np.flatnonzero(np.abs(raw) > panda.tau_max * (1 + 1e-9))
        events = [e for e in ctrl.last.events if e.startswith("torque saturated")]
        if hit.size:
            over += 1
            np.testing.assert_array_equal(tau, np.clip(raw, -panda.tau_max, panda.tau_max))
            assert len(events) == 1
            assert [name for name in panda.joint_names if f"{name} " in events[0]] == [
                panda.joint_names[j] for j in hit]
        else:
            np.testing.assert_array_equal(tau, raw)
            assert not events
    assert over >= 10  # the law did ask for more than τ_max (the test bites)


def test_saturation_events_reach_the_log():
    robot = hi.load_robot("planar_3r", tau_max=[5.0, 5.0, 5.0])  # too weak to hold the arm up
    ctrl = hi.ExHIC(robot, task="xy")
    log = hi.Simulator(robot, dt=1e-3, control_rate=500.0).run(ctrl, np.array([0.3, -1.2, -0.9]), duration=0.1,
                                                                progress=False)
    assert np.abs(log.tau).max() <= 5.0
    events = [e for e in log.meta.get("events", []) if e.startswith("torque saturated")]
    assert len(events) >= 40 and "joint1" in events[0]


def _racing_state(robot):
    """Joint 4 at 1e-4 rad from its upper limit, moving towards it at 2 rad/s: the position bound asks a
    deceleration (2e4 rad/s²) no torque within τ_max gives."""
    q = PANDA_Q.copy()
    q[3] = robot.q_max[3] - 1e-4
    v = np.zeros(robot.nv)
    v[3] = 2.0
    return q, v


@pytest.mark.parametrize("family", FAMILIES, ids=lambda c: c.__name__)
def test_best_effort_keeps_the_torque_limits_and_softens_the_joint_bound(panda, family, monkeypatch):
    q, v = _racing_state(panda)

    def make():
        return family(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(q)]],
                      safety=hi.Safety(saturate=False))  # the law's own torque: no clip behind it

    ctrl = make()
    tau = ctrl.compute(0.0, q, v, np.zeros(3))
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= panda.tau_max * (1 + 1e-9))  # the QP kept the torque rows
    ex, events = ctrl.last.extras, ctrl.last.events
    assert ex["qp_feasible"] == 0.0 and ex["qp_best_effort"] == 1.0
    soft = [e for e in events if e.startswith("joint bounds softened")]
    assert len(soft) == 1 and "panda_joint4 position q̈ <= " in soft[0] and "torque limits kept" in soft[0]
    qdd = ctrl.last.extras["qdd"] if "qdd" in ctrl.last.extras else ctrl.last.extras["qdd_r"]
    assert qdd[3] < -10.0  # it brakes joint 4 as hard as the torques allow

    # bite: the former policy (the torque rows widened, the box kept) asks for far more than τ_max
    monkeypatch.setattr(PriorityQP, "_soften_box", lambda self, L, Wm, cons: None)
    monkeypatch.setattr(PriorityQP, "compiled_levels", property(lambda self: False))  # (the Python levels)
    old = make().compute(0.0, q, v, np.zeros(3))
    assert np.abs(old).max() > 10 * panda.tau_max.max()


def test_random_fast_states_stay_within_the_torque_limits(panda):
    """The issue's check on a small scale: fast random states, every family, saturation on (the default)."""
    rng = np.random.default_rng(5)
    states = list(_fast_states(panda, rng, 12))
    for family in FAMILIES:
        ctrl = family(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(PANDA_Q)]])
        for i, (q, v) in enumerate(states):
            tau = ctrl.compute(0.002 * i, q, v, np.zeros(3))
            assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= panda.tau_max), family.__name__


# -- bounded adaptive estimates (issue 18, point 3) ------------------------------------------------------


def _body_values(pi):
    """(masses, centres of mass (nb, 3), eigenvalues of the second moment about the CoM (nb, 3), whether each
    pseudo-inertia is positive definite) of body parameters (10 nb,)."""
    out_m, out_c, out_w, pd = [], [], [], []
    for b in range(pi.size // 10):
        m, h, (ixx, ixy, iyy, ixz, iyz, izz) = pi[10 * b], pi[10 * b + 1: 10 * b + 4], pi[10 * b + 4: 10 * b + 10]
        I = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        S = 0.5 * np.trace(I) * np.eye(3) - I
        c = h / m
        out_m.append(m)
        out_c.append(c)
        out_w.append(np.linalg.eigvalsh(S - m * np.outer(c, c)))
        J = np.block([[S, h[:, None]], [h[None, :], np.array([[m]])]])
        pd.append(np.linalg.eigvalsh(J).min() > 0)
    return np.array(out_m), np.array(out_c), np.array(out_w), np.array(pd)


def test_bound_bodies_keeps_every_body_inside_its_bounds(panda):
    from hybrid_impedance.controllers import _adaptive_kernel as AK

    a0 = panda.dynamic_parameters()
    bounds = hi.EstimateBounds()
    table = bounds.table(a0)
    rng = np.random.default_rng(8)
    m0, c0, _, _ = _body_values(a0)
    for _ in range(200):
        pi = a0 * np.exp(rng.normal(0.0, 1.5, a0.size)) + rng.normal(0.0, 0.5, a0.size)  # far outside, any sign
        ok = np.empty(a0.size // 10, dtype=np.bool_)
        AK.pseudo_inertia_above(pi, 1e-8, ok)
        AK.project_bodies(pi, ok, 1e-8)
        AK.bound_bodies(pi, table)
        m, c, w, pd = _body_values(pi)
        assert np.all(pd)  # still physically consistent
        assert np.all(m >= 0.2 * m0 * (1 - 1e-12)) and np.all(m <= 5.0 * m0 * (1 + 1e-12))
        assert np.all(np.linalg.norm(c - c0, axis=1) <= bounds.com * (1 + 1e-9))
        assert np.all(w.min(axis=1) >= table[:, 6] * (1 - 1e-7)) and np.all(w.max(axis=1) <= table[:, 7] * (1 + 1e-7))
    inside = a0.copy()
    assert AK.bound_bodies(inside, table) == 0 and np.array_equal(inside, a0)  # the nominal model: untouched
    with pytest.raises(hi.InvalidParameter, match="mass"):
        hi.EstimateBounds(mass=(1.5, 2.0))


def _pushed_estimates(panda, bounds, steps=150):
    """AdaptiveAHIC fed fast random states with a large gain, saturation off (so it adapts every step): the
    estimates after each step."""
    rng = np.random.default_rng(2)
    ctrl = hi.AdaptiveAHIC(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(PANDA_Q)]], gamma=50.0,
                           bounds=bounds, safety=hi.Safety(saturate=False))
    out = []
    for i in range(steps):
        q = PANDA_Q + rng.normal(0.0, 0.3, panda.nq)
        q = np.clip(q, panda.q_min, panda.q_max)
        ctrl.compute(0.002 * i, q, rng.normal(0.0, 1.0, panda.nv), np.zeros(3))
        out.append(ctrl.estimates[: ctrl.a0.size].copy())
    return ctrl, np.array(out)


def test_adaptive_estimates_stay_bounded_whatever_the_states(panda):
    ctrl, est = _pushed_estimates(panda, hi.EstimateBounds())
    m0 = ctrl.a0[::10]
    masses = est[:, ::10]
    assert np.all(masses >= 0.2 * m0 * (1 - 1e-12)) and np.all(masses <= 5.0 * m0 * (1 + 1e-12))
    assert np.all(np.isfinite(est))
    # bite: with the consistent set only, the same states drive some mass out of [0.2, 5] m₀
    _, free = _pushed_estimates(panda, None)
    assert (free[:, ::10] / m0).max() > 5.0 or (free[:, ::10] / m0).min() < 0.2


def test_adaptation_pauses_while_the_torque_is_saturated(panda):
    q, v = PANDA_Q.copy(), np.full(panda.nv, 1.5)  # asks for far more than τ_max (no torque rows: limits off)
    ctrl = hi.AdaptiveAHIC(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(PANDA_Q)]], gamma=10.0,
                           limits=None)
    ctrl.compute(0.0, q, v, np.zeros(3))
    assert any(e.startswith("torque saturated") for e in ctrl.last.events)
    assert any(e.startswith("adaptation paused") for e in ctrl.last.events)
    before = ctrl.estimates.copy()
    ctrl.compute(0.002, q, v, np.zeros(3))  # follows a saturated step: no update
    np.testing.assert_array_equal(ctrl.estimates, before)
    free = hi.AdaptiveAHIC(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(PANDA_Q)]], gamma=10.0,
                           limits=None, safety=hi.Safety(saturate=False))
    free.compute(0.0, q, v, np.zeros(3))
    first = free.estimates.copy()
    free.compute(0.002, q, v, np.zeros(3))
    assert not np.array_equal(free.estimates, first)  # unsaturated, the same step does adapt (the test bites)


def test_the_stack_uses_the_viable_bounds_by_default(panda):
    """Limits() is the viable rule with the derived braking capability; rule="horizon" is the former box."""
    from hybrid_impedance.qp import joint_acceleration_bounds

    q, v = _racing_state(panda)
    q[3] = panda.q_max[3] - 0.1  # 0.1 rad from the limit at 2 rad/s: the viable bound brakes, the horizon rule not yet
    viable = hi.AHIC(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(q)]])
    horizon = hi.AHIC(panda, T.HybridTask(panda, kind="pose"), [[T.PostureTask(q)]],
                      limits=hi.Limits(rule="horizon"))
    brake = viable.stack._brake()
    assert brake is not None and np.all(brake > 0) and horizon.stack._brake() is None
    _, ub, _ = viable.stack.limit_args(q, v)
    ref = joint_acceleration_bounds(q, v, panda.q_min, panda.q_max, panda.v_max, 0.05, brake=brake)
    np.testing.assert_array_equal(ub, ref.ub)
    ub_h = horizon.stack.limit_args(q, v)[1]
    assert ub[3] < ub_h[3] - 1.0  # the viable bound starts braking joint 4 earlier
    with pytest.raises(hi.InvalidParameter, match="rule"):
        hi.Limits(rule="late")
    with pytest.raises(hi.InvalidParameter, match="brake"):
        hi.Limits(brake=-1.0)
