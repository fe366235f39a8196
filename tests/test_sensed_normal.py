"""A normal from the sensor (issue 21, point 4; docs/theory.md §4.7): ExHIC's force direction from the measured
force without its part along the tip's velocity, low-passed, for a surface whose pose the controller is not told;
scenario panda_unknown_tilt with and without the estimate."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.controllers.exhic import sensed_normal
from hybrid_impedance.errors import InvalidParameter

PANDA = hi.load_robot("panda")
Q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])


def _tilted(deg, axis=(1.0, 0.0, 0.0)):
    import pinocchio as pin

    return pin.exp3(np.deg2rad(deg) * np.asarray(axis) / np.linalg.norm(axis)) @ np.array([0.0, 0.0, 1.0])


def test_sensed_normal_removes_the_friction_along_the_velocity(rng):
    for _ in range(5):
        n = rng.standard_normal(3)
        n /= np.linalg.norm(n)
        v = rng.standard_normal(3)
        v -= n * (n @ v)  # sliding on the surface
        f_n, mu = rng.uniform(2.0, 20.0), rng.uniform(0.0, 1.0)
        F = -f_n * n + mu * f_n * v / np.linalg.norm(v)  # Coulomb: along the sliding velocity
        np.testing.assert_allclose(sensed_normal(F, v, 1e-3), n, atol=1e-12)
        assert np.linalg.norm(-F / np.linalg.norm(F) - n) > 0.05 or mu < 0.05  # the raw force direction is off
        np.testing.assert_allclose(sensed_normal(F, 1e-4 * v / np.linalg.norm(v), 1e-3), -F / np.linalg.norm(F))


def test_the_estimate_is_a_low_pass_from_the_prior_held_below_min_force():
    """The prior (the level plane's normal) starts it; each push ≥ min_force moves it by a = 1 − exp(−Δt/τ)
    towards the measurement; a push below min_force holds it; the rows of E_F follow it."""
    n_true = _tilted(10.0)
    sn = hi.SensedNormal(time_constant=0.05, min_force=2.0)
    ctrl = hi.ExHIC(PANDA, task="pose", surface=hi.Plane(normal=(0, 0, 1.0)), force=10.0, sensed_normal=sn,
                    contact=hi.ContactSwitch(mode="force"))
    v = np.zeros(7)
    F = -10.0 * n_true
    ctrl.compute(0.0, Q0, v, F)  # Δt = 0: the prior
    np.testing.assert_allclose(ctrl.normal_estimate, [0.0, 0.0, 1.0])
    ctrl.compute(0.002, Q0, v, F)
    a = 1.0 - np.exp(-0.002 / 0.05)
    expect = np.array([0.0, 0.0, 1.0]) + a * (n_true - np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(ctrl.normal_estimate, expect / np.linalg.norm(expect), atol=1e-15)
    np.testing.assert_allclose(ctrl.decomposition().E_F[0, :3], ctrl.normal_estimate, atol=1e-15)
    np.testing.assert_allclose(ctrl.last.extras["normal_estimate"], ctrl.normal_estimate)
    held = ctrl.normal_estimate
    ctrl.compute(0.004, Q0, v, -1.0 * n_true)  # 1 N < min_force
    np.testing.assert_array_equal(ctrl.normal_estimate, held)
    for i in range(200):  # 0.4 s = 8 τ
        ctrl.compute(0.006 + 0.002 * i, Q0, v, F)
    assert np.degrees(np.arccos(ctrl.normal_estimate @ n_true)) < 10.0 * np.exp(-7.0)
    ctrl.reset()
    assert ctrl.normal_estimate is None


def test_sensed_normal_is_validated():
    walls = [hi.Plane(normal=(1.0, 0, 0)), hi.Plane(normal=(0, 1.0, 0))]
    with pytest.raises(InvalidParameter, match="one surface"):
        hi.ExHIC(PANDA, surface=walls, sensed_normal=hi.SensedNormal())
    with pytest.raises(InvalidParameter, match="one surface"):
        hi.ExHIC(PANDA, sensed_normal=hi.SensedNormal())
    with pytest.raises(TypeError, match="SensedNormal"):
        hi.ExHIC(PANDA, surface=walls[0], sensed_normal=0.05)
    with pytest.raises(InvalidParameter):
        hi.SensedNormal(time_constant=0.0)
    with pytest.raises(InvalidParameter):
        hi.SensedNormal(min_force=-1.0)


@pytest.mark.slow
def test_panda_unknown_tilt_keeps_10_N_only_with_the_estimate():
    """Scenario panda_unknown_tilt: a table tilted 10° about an axis the controller is not told, μ = 0.3: with
    the sensed normal the normal force RMS error stays ≤ 1 N after 1 s; with the level table's normal
    (comparison ``model``) the same run fails."""
    res = hi.scenarios.run("panda_unknown_tilt", progress=False)
    crit = {c.name: c.value for c in res.criteria}
    assert crit["force_rms_error"] <= 1.0 and crit["contact_losses"] == 0
    assert crit["force_rms_error_model"] > 1.0  # without the estimate it fails
    assert crit["normal_estimate_error_max"] < 1.0  # deg
    assert res.passed, res.summary()
    sc = res.scenario
    assert sc.contacts[0].friction == 0.3 and sc.params["tilt"] == 10.0
    n_told = sc.controller.surfaces[0].normal
    assert np.degrees(np.arccos(n_told @ sc.contacts[0].normal)) == pytest.approx(10.0)
