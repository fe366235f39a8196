"""Friction at the contact (issue 21, point 2): ExHIC's force loop reads the force along the force direction only,
λ_F = (E_F E_Fᵀ)⁻¹ E_F F (docs/theory.md §2.3), and every wipe scenario meets its force and path criteria with
μ = 0.3 wherever it meets them without friction."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
import oracles
from hybrid_impedance import scenarios
from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.subspaces import Metric, compute_extended_task_space

PANDA_Q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])


def _leaky(ctrl: hi.ExHIC, q: np.ndarray, F: np.ndarray) -> float:
    """E_F^#ᵀ F (Oh et al., eq. (17)) with the bases ExHIC used at its last step: the reading the force loop had."""
    st = ctrl.robot.state(q)
    J = st.tip_jacobian[list(ctrl.task.rows)]
    n_hat, _ = ctrl.surfaces[0].normal_rate(st.tip_position, st.tip_velocity[:3], 0.0)
    E_F = ctrl._task_vector(n_hat)[None, :]
    H = Metric.from_cholesky(st.H_cho)
    ets = compute_extended_task_space(J, H, H, ctrl.null_space_basis, E_F, ctrl._N.basis,
                                      damping=ctrl.last.extras["damping"])
    return float((ets.E_F_sharp.T @ ctrl._task_vector(F))[0])


@pytest.mark.parametrize("tangential", [(2.0, 0.0), (0.0, 2.0), (-1.5, 2.5)])
def test_lambda_F_is_the_normal_force_whatever_the_friction(tangential):
    """On a table (n = +z) pushed with 10 N and dragged tangentially, λ_F reads −10 N whatever the friction; the
    duality's E_F^#ᵀF of the same step does not (the leak: −8.0 N in issue #3's case)."""
    ctrl = hi.ExHIC(hi.load_robot("panda"), task="pose", surface=hi.Plane(point=(0, 0, 0.0), normal=(0, 0, 1.0)),
                    force=10.0, contact=hi.ContactSwitch(mode="force"))
    F = np.array([*tangential, -10.0])
    ctrl.compute(0.0, PANDA_Q0, np.zeros(7), F)
    assert ctrl.last.extras["lambda_F"] == pytest.approx(-10.0, abs=1e-12)
    assert abs(_leaky(ctrl, PANDA_Q0, F) + 10.0) > 0.05  # this state shows the leak
    ctrl.compute(0.002, PANDA_Q0, np.zeros(7), np.array([0.0, 0.0, -10.0]))
    assert _leaky(ctrl, PANDA_Q0, np.array([0.0, 0.0, -10.0])) == pytest.approx(-10.0, abs=1e-9)  # frictionless: equal


#: The wipe scenarios and the controllers they pass with (without friction too): panda_wipe_faults with the
#: self-motion and adaptive controllers and panda_brake with them fail without friction already (issue 18).
WIPES = [("panda_wipe", c) for c in ("exhic", "ahic", "ahic_self_motion", "adaptive")] + [
    ("panda_wipe_faults", "exhic"), ("panda_wipe_faults", "ahic"), ("panda_box_obstacle", "ahic"),
    ("panda_brake", "ahic")] + [("panda_obstacle", c) for c in ("exhic", "ahic", "ahic_self_motion", "adaptive")]


@pytest.mark.slow
@pytest.mark.parametrize("name, controller", WIPES)
def test_wipes_meet_their_criteria_with_friction(name, controller):
    """μ = 0.3 on the table (``scenarios.with_friction``, ``run --friction 0.3``): every criterion passes; before the
    λ_F fix ExHIC's panda_wipe read the friction into its force loop (force RMS error 2.4 N)."""
    sc = scenarios.with_friction(scenarios.build(name, controller=controller), 0.3)
    assert all(s.friction == 0.3 for s in sc.contacts) and sc.params["friction"] == 0.3
    res = scenarios.run(sc, progress=False, comparisons=False)
    failed = [f"{c.name} = {c.value:.4g}" for c in res.criteria if not c.passed]
    assert not failed, failed
    # the contact really drags: the logged tangential force reaches μ f_n
    F = res.log.force_true[:, 0, :]
    assert np.max(np.hypot(F[:, 0], F[:, 1])) > 0.25 * 10.0


def test_with_friction_checks_its_input_and_reaches_the_comparisons():
    sc = scenarios.with_friction(scenarios.build("panda_box_obstacle"), 0.2)
    assert all(s.friction == 0.2 for s in sc.comparisons["without"]().contacts)
    with pytest.raises(InvalidParameter, match="Coulomb"):
        scenarios.with_friction(scenarios.build("panda_wipe"), -0.1)
    with pytest.raises(InvalidParameter):
        scenarios.with_friction(scenarios.build("panda_wipe"), float("nan"))


def test_cli_run_with_friction_sets_every_contact(tmp_path):
    """``run NAME --friction MU``: the log's contacts carry μ; a negative μ is refused with the library's message."""
    import subprocess
    import sys

    log = tmp_path / "wipe.npz"
    res = subprocess.run([sys.executable, "-m", "hybrid_impedance", "run", "panda_wipe", "--duration", "0.2",
                          "--friction", "0.3", "--log", str(log), "--no-progress"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode in (0, 1), res.stderr  # (0.2 s is too short for the steady criteria)
    assert [c["friction"] for c in hi.Log.load(log).meta["contacts"]] == [0.3]
    res = subprocess.run([sys.executable, "-m", "hybrid_impedance", "run", "panda_wipe", "--friction", "-1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "Coulomb" in res.stderr


def test_resolve_friction_sizes_the_step_for_the_friction_bound():
    """docs/theory.md §8.5: regularised friction needs Δt < 2 m_p v_ε/(μ f_n); ``resolve_friction`` (which
    ``with_friction`` and ``run`` apply) shortens the step to an integer division of the control period that
    meets it at q₀ for twice the scenario's push, keeps a frictionless scenario's step and a step chosen before."""
    from hybrid_impedance.geometry import FRICTION_VELOCITY
    from hybrid_impedance.sim.simulator import STEP_SAFETY, friction_step_bound

    assert friction_step_bound(0.6, 0.3, 20.0) == pytest.approx(STEP_SAFETY * 2 * 0.6 * FRICTION_VELOCITY / 6.0)
    assert friction_step_bound(0.6, 0.0, 20.0) == np.inf
    sc = scenarios.build("panda_wipe")
    assert sc.dt == 1e-3 and scenarios.resolve_friction(sc).dt == 1e-3  # frictionless: unchanged
    scenarios.with_friction(sc, 0.3)
    period = 1.0 / sc.control_rate
    assert sc.dt < 1e-3 and period / sc.dt == pytest.approx(round(period / sc.dt), abs=1e-9)
    m_p = min(e.effective_mass for e in sc.simulator().stable_steps(sc.q0))
    assert sc.dt <= friction_step_bound(m_p, 0.3, 2.0 * sc.params["force"]) and sc.params["dt"] == sc.dt
    chosen = scenarios.build("panda_wipe")
    chosen.params["dt"] = chosen.dt = 5e-4
    assert scenarios.with_friction(chosen, 0.3).dt == 5e-4  # a step chosen before wins


@pytest.mark.slow
def test_the_unresolved_step_shows_numerical_friction_and_the_resolved_one_does_not():
    """exhic_transition with μ = 0.3: at the 1 ms step (hc/m_p ≈ 20 against the §8.5 bound 2) the friction chatters
    and the force error reaches ~3.9 N; at the step resolve_friction chooses it stays under its 1 N criterion."""
    coarse = scenarios.build("exhic_transition")
    coarse.contacts = [type(s)(**{**s.__dict__, "friction": 0.3}) for s in coarse.contacts]
    coarse.params["dt"] = coarse.dt  # keep 1 ms
    bad = {c.name: c.value for c in scenarios.run(coarse, progress=False, comparisons=False).criteria}
    good = {c.name: c.value for c in scenarios.run(scenarios.with_friction(scenarios.build("exhic_transition"), 0.3),
                                                   progress=False, comparisons=False).criteria}
    assert bad["force_error_max"] > 2.0 and good["force_error_max"] <= 1.0


@pytest.mark.slow
def test_exhic_line_with_friction_meets_every_criterion_with_the_friction_lead():
    """exhic_line with μ = 0.3: while the tip sticks and breaks away, the friction reading changes within a control
    period, and the feed-forward of a one-period-old reading leaks that change into the force loop (E_F^#ᵀ t̂ ≠ 0).
    The lead F̂ = F + ½ P_t (F − F_prev) (docs/theory.md §4.2) keeps |F_n − 20| under 0.2 N; without it (ℓ = 0) the
    breakaway's force error is above it (0.229 N when measured)."""
    res = scenarios.run(scenarios.with_friction(scenarios.build("exhic_line"), 0.3), progress=False,
                        comparisons=False)
    assert res.passed, res.summary()
    plain = scenarios.run(scenarios.with_friction(scenarios.build("exhic_line", gains={"friction_lead": 0.0}), 0.3),
                          progress=False, comparisons=False)
    crit = {c.name: c for c in plain.criteria}
    assert not crit["force_error_max"].passed and crit["tangential_error_max"].value > \
        {c.name: c for c in res.criteria}["tangential_error_max"].value


def test_friction_lead_feeds_forward_the_tangential_change_only():
    """``feedforward_force`` (docs/theory.md §4.2): F̂ − F = ℓ P_t (F − F_prev) lies off every normal in contact, the
    normal part is fed forward as read (a frictionless push changes nothing), ℓ = 0 or k = 0 give F; ExHICGains
    refuses an ℓ outside [0, 1]."""
    from hybrid_impedance.controllers._exhic_kernel import feedforward_force

    rng = np.random.default_rng(21)
    for k in (1, 2, 3):
        normals = np.linalg.qr(rng.normal(size=(3, 3)))[0][:k] * 1.0
        normals = np.ascontiguousarray(normals + 0.1 * rng.normal(size=(k, 3)))  # not orthonormal
        F, F_prev = rng.normal(size=3) * 5, rng.normal(size=3) * 5
        F_hat = feedforward_force(F, F_prev, normals, k, 0.5)
        np.testing.assert_allclose(F_hat, oracles.fed_forward_force(F, F_prev, normals, 0.5), atol=1e-12)
        np.testing.assert_allclose(normals @ (F_hat - F), 0.0, atol=1e-12)
        pushed = F_prev + normals.T @ rng.normal(size=k)  # only the normal forces changed
        np.testing.assert_allclose(feedforward_force(pushed, F_prev, normals, k, 0.5), pushed, atol=1e-12)
        assert (feedforward_force(F, F_prev, normals, k, 0.0) == F).all()
    assert (feedforward_force(F, F_prev, np.zeros((0, 3)), 0, 0.5) == F).all()
    for bad in (-0.1, 1.5, float("nan"), "half"):
        with pytest.raises(InvalidParameter, match="friction_lead"):
            hi.ExHIC(hi.load_robot("planar_3r"), task="xy", gains=hi.ExHICGains(friction_lead=bad))
