"""Self-motion stabilisation and adaptive AHIC (docs/theory.md §6–§7)."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.scenarios.seed000 import main_task, start_posture

PLANAR = hi.load_robot("planar_3r")
Q0 = start_posture(PLANAR, -60.0)


def joint_reference(t):
    w = np.array([1.3, 0.9, 1.7])
    return (Q0 + 0.3 * np.sin(w * t), 0.3 * w * np.cos(w * t), -0.3 * w**2 * np.sin(w * t))


def test_adaptive_law_is_passive():
    """No contact, wrong model, exact simulator, q̈_r = d/dt q̇_r exactly: V = ½sᵀHs + ½ãᵀΓ⁻¹ã is non-increasing."""
    wrong = PLANAR.with_scaled_inertia(1.3)
    ref = hi.JointReference(joint_reference, gain=5.0)
    ctrl = hi.AdaptiveAHIC(wrong, main_task(wrong), K_D=("H", 10.0), gamma=0.5, reference=ref, limits=None)
    a_true = PLANAR.dynamic_parameters()
    G_inv = np.linalg.inv(ctrl.Gamma)
    log = hi.Simulator(PLANAR, dt=1e-4, control_rate=1e4).run(ctrl, Q0, duration=0.5, progress=False)
    ws = PLANAR.create_workspace()
    V = []
    for q, s, a_hat in zip(log.q, log.errors["s"], log.extras["a_hat"], strict=True):
        H = PLANAR.state(q, workspace=ws).H
        e = a_hat - a_true
        V.append(0.5 * s @ H @ s + 0.5 * e @ G_inv @ e)
    V = np.array(V)
    rel_increase = np.diff(V).max() / V[0]
    assert V[-1] < 0.99 * V[0]  # it does decrease
    assert rel_increase < 1e-6, rel_increase  # never increases beyond the integration error
    print(f"largest relative increase of V per step: {rel_increase:.3e}")


def test_exact_model_zero_gain_equals_self_motion_controller():
    a = hi.AHICSelfMotion(PLANAR, main_task(PLANAR), K_D=("H", 30.0))
    b = hi.AdaptiveAHIC(PLANAR, main_task(PLANAR), K_D=("H", 30.0), gamma=0.0)
    rng = np.random.default_rng(3)
    for k in range(25):
        q, v = Q0 + 0.05 * rng.standard_normal(3), 0.3 * rng.standard_normal(3)
        F = np.array([0.0, -95.0 + k, 0.0])
        ta, tb = a.compute(0.002 * k, q, v, F), b.compute(0.002 * k, q, v, F)
        np.testing.assert_allclose(tb, ta, rtol=1e-10, atol=1e-10)


def test_slotine_li_law_with_christoffel_C_and_friction():
    fr = (np.array([0.5, 0.4, 0.3]), np.array([1.0, 0.5, 0.2]))
    ctrl = hi.AHICSelfMotion(PLANAR, main_task(PLANAR), K_D=20.0, friction=fr,
                             reference=hi.JointReference(joint_reference))
    q, v = Q0 + 0.1, np.array([0.3, -0.2, 0.1])
    tau = ctrl.compute(0.1, q, v, None)
    st = PLANAR.state(q, v)
    qd, qdd = ctrl.last.extras["qd_r"], ctrl.last.extras["qdd_r"]
    expected = st.H @ qdd + st.C @ qd + st.g + fr[0] * v + fr[1] * np.sign(v) - 20.0 * (v - qd)
    np.testing.assert_allclose(tau, expected, atol=1e-10)


def test_physical_consistency_projection():
    pi = PLANAR.dynamic_parameters()
    np.testing.assert_array_equal(hi.controllers.project_consistent(pi), pi)
    bad = pi.copy()
    bad[0] = -1.0  # negative mass of body 1
    fixed = hi.controllers.project_consistent(bad)
    import pinocchio as pin

    for b in range(3):
        J = pin.PseudoInertia.FromDynamicParameters(fixed[10 * b : 10 * b + 10]).toMatrix()
        assert np.linalg.eigvalsh(J).min() > 0
    assert fixed[0] > 0


def _projection_by_pinocchio(pi, eps):
    """The projection of docs/theory.md §7.4 through pinocchio's PseudoInertia conversions (reference)."""
    import pinocchio as pin

    out = pi.copy()
    for b in range(out.size // 10):
        Jm = pin.PseudoInertia.FromDynamicParameters(out[10 * b : 10 * b + 10]).toMatrix()
        w, U = np.linalg.eigh(0.5 * (Jm + Jm.T))
        if w.min() >= eps:
            continue
        out[10 * b : 10 * b + 10] = pin.PseudoInertia.FromMatrix((U * np.maximum(w, eps)) @ U.T).toDynamicParameters()
    return out


@pytest.mark.parametrize("eps", [1e-8, 1e-3])
def test_compiled_projection_equals_pinocchio_conversions(eps):
    """project_consistent (compiled: eigenvalues of each body's 4×4 pseudo-inertia clipped) equals the
    same projection through pinocchio.PseudoInertia, for bodies inside, near and outside the set."""
    rng = np.random.default_rng(17)
    pi = hi.load_robot("panda").dynamic_parameters()
    moved = 0
    for trial in range(60):
        scale = (0.0, 0.02, 0.3, 3.0)[trial % 4]
        x = pi * (1.0 + scale * rng.standard_normal(pi.size)) + 0.01 * scale * rng.standard_normal(pi.size)
        want = _projection_by_pinocchio(x, eps)
        got = hi.controllers.project_consistent(x, eps=eps)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        moved += int(not np.array_equal(want, x))
    assert moved >= 20  # the projection acted in many trials


def test_self_motion_scenario_meets_every_criterion():
    res = hi.scenarios.run("ahic_self_motion", progress=False)
    assert res.passed, res.summary()
    m = res.metrics
    assert m["null_speed_after"] < 1e-3 and m["plain_over_stabilised"] >= 10.0 and m["clearance_min"] >= 0


def test_adaptive_scenario_meets_every_criterion():
    res = hi.scenarios.run("ahic_adaptive", progress=False)
    assert res.passed, res.summary()
    m = res.metrics
    assert m["x_error_ratio"] <= 0.2 and m["force_error_ratio"] <= 0.2
    assert m["mass_min"] > 0 and m["inconsistency"] <= 1e-9 and np.isfinite(m["estimate_norm_max"])


@pytest.mark.slow
def test_adaptive_estimates_stay_bounded_under_force_noise():
    res = hi.scenarios.run("ahic_adaptive", noise=1.0, sigma=0.05, duration=20.0, comparisons=False,
                           progress=False)
    a_hat = res.log.extras["a_hat"]
    a0 = PLANAR.with_scaled_inertia(1.3).dynamic_parameters()
    norm = np.linalg.norm(a_hat, axis=1)
    assert norm.max() < 2.0 * np.linalg.norm(a0)  # bounded
    assert np.abs(norm[-2500:].max() - norm[-5000:-2500].max()) < 0.05 * norm.max()  # no drift in the last 10 s
    assert res.log.extras["masses"].min() > 0
    print(f"max |a_hat| = {norm.max():.3f} (|a0| = {np.linalg.norm(a0):.3f})")
