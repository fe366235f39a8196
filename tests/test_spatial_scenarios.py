"""The spatial-arm scenarios (panda_wipe, panda_obstacle, panda_singular, panda_brake): every pass criterion of
SCENARIOS.md for every controller the library offers, placement on other arms, and the errors.

Runs are cached per (scenario, robot, controller, overrides) so that each simulation happens once.
"""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.model import IKError
from hybrid_impedance.scenarios.spatial import (
    DEFAULT_Q0,
    available_controllers,
    find_start_posture,
    place,
    spatial_series,
)

_RUNS: dict[tuple, hi.scenarios.ScenarioResult] = {}


def run(name: str, controller: str, robot: str = "panda", **overrides) -> hi.scenarios.ScenarioResult:
    key = (name, robot, controller, tuple(sorted(overrides.items())))
    if key not in _RUNS:
        _RUNS[key] = hi.scenarios.run(name, robot=robot, controller=controller, progress=False, **overrides)
    return _RUNS[key]


def check(res: hi.scenarios.ScenarioResult, name: str, op: str, limit: float) -> float:
    """Assert one criterion against the limit of SCENARIOS.md (not only the scenario's own verdict)."""
    crit = {c.name: c for c in res.criteria}
    assert name in crit, f"{res.name}: no criterion {name!r} (has {sorted(crit)})"
    value = crit[name].value
    ok = {"<=": value <= limit, ">=": value >= limit, "<": value < limit, ">": value > limit, "==": value == limit}[op]
    who = f"{res.name} on {res.robot.name} with {res.scenario.params.get('controller')}"
    assert ok, f"{who}: {name} = {value:.6g} {crit[name].unit}, expected {op} {limit}"
    return value


def check_contact(res: hi.scenarios.ScenarioResult) -> None:
    """panda_wipe's criteria (steady after 1 s), shared by panda_obstacle."""
    check(res, "force_rms_error", "<=", 0.5)  # N
    check(res, "path_error_max", "<=", 2.0)  # mm
    check(res, "orientation_error_max", "<=", 1.0)  # deg
    check(res, "contact_losses", "==", 0.0)
    check(res, "joint_limit_margin_min", ">=", 0.0)  # deg
    check(res, "torque_limit_margin_min", ">=", 0.0)  # Nm


# -- panda_wipe -------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("controller", available_controllers("panda_wipe"))
def test_wipe_criteria(controller):
    res = run("panda_wipe", controller)
    check_contact(res)
    assert res.passed, res.summary()
    # the steady window really is steady: after 1 s and at least one full circle (0.2 Hz)
    assert res.scenario.duration - 1.0 >= 1.0 / 0.2


@pytest.mark.slow
@pytest.mark.parametrize(("robot", "controller"), [("ur5", "exhic"), ("ur5", "ahic"), ("xarm7", "ahic")])
def test_wipe_on_other_arms(robot, controller):
    """Same criteria on arms placed by the generic method, including the non-redundant UR5 (r = 0);
    4 s (3 s steady after the 1 s transient) to keep the suite short."""
    res = run("panda_wipe", controller, robot=robot, duration=4.0)
    assert res.robot.name == robot
    check_contact(res)
    assert res.passed, res.summary()


def test_ur5_has_no_null_space_and_is_placed_generically():
    sc = hi.scenarios.build("panda_wipe", robot="ur5", controller="exhic")
    assert sc.robot.nv == 6 and "ur5" not in DEFAULT_Q0
    tau = sc.controller.compute(0.0, sc.q0, np.zeros(6), np.array([0.0, 0.0, -10.0]))
    ets = sc.controller.decomposition()
    assert np.all(np.isfinite(tau)) and ets.V.shape == (6, 0) and ets.J_N.shape == (0, 6)


# -- panda_obstacle ---------------------------------------------------------



@pytest.mark.slow
@pytest.mark.parametrize("controller", available_controllers("panda_obstacle"))
def test_obstacle_criteria(controller):
    res = run("panda_obstacle", controller, compare=(controller == "ahic"))
    check(res, "clearance_min", ">=", 0.0)  # mm
    check_contact(res)
    if controller == "ahic":  # the test bites: without avoidance the arm enters the sphere
        check(res, "clearance_min_without", "<", 0.0)
    assert res.passed, res.summary()


def test_obstacle_is_refused_where_it_cannot_be_avoided():
    with pytest.raises(hi.InvalidParameter, match=r"controller = 'nope' is invalid: expected one of"):
        hi.scenarios.build("panda_obstacle", controller="nope")
    with pytest.raises(hi.InvalidParameter, match="redundant arm"):
        hi.scenarios.build("panda_obstacle", robot="ur5")


# -- panda_singular ---------------------------------------------------------


def check_singular(res: hi.scenarios.ScenarioResult) -> None:
    check(res, "velocity_peak_ratio", "<=", 1.0)  # peak |q̇_i| / v_max_i
    check(res, "torque_peak_ratio", "<=", 1.0)  # peak |τ_i| / τ_max_i
    check(res, "non_finite_samples", "==", 0.0)
    check(res, "recovered_position_error", "<=", 2.0)  # mm
    check(res, "recovered_orientation_error", "<=", 1.0)  # deg
    check(res, "sigma_min_ratio", "<=", 0.03)  # the singularity is reached: σ_min down to < 3 % of its start
    check(res, "joint_limit_margin_min", ">=", 0.0)  # no branch flip past a limit
    log = res.log
    assert np.isfinite(log.q).all() and np.isfinite(log.v).all() and np.isfinite(log.tau).all()


@pytest.mark.slow
@pytest.mark.parametrize("controller", available_controllers("panda_singular"))
def test_singular_criteria(controller):
    res = run("panda_singular", controller)
    check_singular(res)
    assert res.passed, res.summary()
    p = res.scenario.params
    # the reference really ends at the singularity: the far point is 0.1 mm short of the edge, where
    # J (6 × 7) has lost rank (σ_min < 0.1 % of its start value) and σ_min is down to ~2 %
    assert p["overshoot"] == pytest.approx(-1e-4)
    assert p["sigma_min_edge"] < 1e-3 * p["sigma_min_start"]
    assert p["sigma_min_far"] < 0.03 * p["sigma_min_start"]
    # ... and the arm goes there: the stretched elbow (the singular region) is reached after the way out
    sig = spatial_series(res.log, res.scenario)["sigma_min"]
    t_low = res.log.t[int(np.argmin(sig))]
    assert abs(t_low - (0.5 + 2.0)) < 0.1


def test_singular_reference_is_a_seventh_order_out_and_back():
    """Flat to fourth order at both ends (so bounded joint accelerations into a boundary singularity)."""
    from hybrid_impedance.scenarios.spatial import _OutAndBack, _septic

    taus = np.linspace(0.0, 1.0, 201)
    s = np.array([_septic(t) for t in taus])
    np.testing.assert_allclose(s[[0, -1], 0], [0.0, 1.0])
    np.testing.assert_allclose(s[[0, -1], 1:], 0.0, atol=1e-12)
    assert np.all(np.diff(s[:, 0]) > 0)  # monotone
    np.testing.assert_allclose(np.gradient(s[:, 0], taus)[5:-5], s[5:-5, 1], rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(np.gradient(s[:, 1], taus)[5:-5], s[5:-5, 2], rtol=0.0, atol=1e-2)  # |s''| ≤ 7.5
    for tau in (1e-2, 2e-2):  # 1 − s ∝ (1 − τ)⁴ near the end: the quartic ratio of two distances
        assert (1 - _septic(1 - tau)[0]) / tau**4 == pytest.approx(35.0, rel=0.1)
    a, b = np.zeros(3), np.array([0.3, 0.0, 0.0])
    line = _OutAndBack(a, b, 2.0, start=0.5)
    np.testing.assert_allclose(line(0.0)[0], a)
    np.testing.assert_allclose(line(2.5)[0], b)
    np.testing.assert_allclose(line(1.5)[0], 0.5 * b)
    np.testing.assert_allclose(line(3.5)[0], 0.5 * b)
    np.testing.assert_allclose(line(4.5)[0], a)
    assert line(1.5)[1][0] > 0 > line(3.5)[1][0]
    assert line.duration == 4.5
    with pytest.raises(hi.InvalidParameter, match="travel"):
        _OutAndBack(a, b, 0.0)


@pytest.mark.slow
def test_exhic_torques_stay_bounded_through_the_exact_rank_drop():
    """The far point on the edge itself: J loses rank during the run. With the rank-drop handling of
    NullSpaceBasis the transported basis stays continuous and ExHIC's velocities and torques stay
    within limits (before it, the basis swapped with the lost direction and the run diverged at
    t ≈ 2.57 s). The other criteria are not asserted: on the edge the return branch is undetermined."""
    res = run("panda_singular", "exhic", overshoot=0.0, sigma0=0.005, lambda_max=0.002)
    check(res, "non_finite_samples", "==", 0.0)
    check(res, "velocity_peak_ratio", "<=", 1.0)
    check(res, "torque_peak_ratio", "<=", 1.0)
    check(res, "sigma_min_ratio", "<=", 1e-3)  # the rank drop is reached


# -- panda_brake ------------------------------------------------------------


@pytest.mark.slow
def test_brake_criteria_and_the_horizon_rule_overshoots():
    """Issue "Torques a real arm can take", point 4: the elbow at 0.8 v_max towards its limit while the stroke
    asks to go on. With the viable bounds it stops at the limit within the torques; the horizon rule overshoots."""
    res = run("panda_brake", "ahic")
    check(res, "torque_peak_ratio", "<=", 1.0 + 1e-9)
    check(res, "limit_overshoot", "<=", 0.1)  # mrad
    check(res, "non_finite_samples", "==", 0.0)
    check(res, "recovered_path_error", "<=", 2.0)  # mm
    check(res, "recovered_force_rms_error", "<=", 0.5)  # N
    check(res, "limit_overshoot_horizon_rule", ">", 1.0)  # mrad: the comparison bites
    assert res.passed, res.summary()
    p = res.scenario.params
    v0 = p["v0"]
    assert v0[p["joint"]] == pytest.approx(-0.8 * res.robot.v_max[p["joint"]])  # racing towards q_min
    assert np.all(np.abs(v0) <= res.robot.v_max)
    log = res.log
    assert log.q[:, p["joint"]].min() < p["limit"] + 0.01  # it did reach the limit (the bound was needed)
    events = log.meta.get("events", [])
    assert not any(e.startswith("torque saturated") for e in events)  # the QP kept the torques itself


def test_brake_is_refused_for_bad_arguments():
    with pytest.raises(hi.InvalidParameter, match="joint"):
        hi.scenarios.build("panda_brake", joint=9)
    with pytest.raises(hi.InvalidParameter, match="rule"):
        hi.scenarios.build("panda_brake", rule="nope")


# -- placement and errors ---------------------------------------------------


def test_default_placement_of_the_panda(panda):
    pl = place(panda)
    np.testing.assert_allclose(pl.q0, DEFAULT_Q0["panda"])
    assert abs(pl.tip[2] - 0.3) < 0.01 and pl.tip[0] > 0.4  # roughly z = 0.3 m in front of the robot
    assert pl.rotation[:, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999  # hand pointing down
    sc = hi.scenarios.build("panda_wipe", robot=panda)
    table = sc.contacts[0]
    # the table lies just under the tip: pressed f/K_s deep, so the run starts at 10 N
    assert table.distance(pl.tip) == pytest.approx(-10.0 / 5e4, abs=1e-9)
    assert table.stiffness == 5e4


@pytest.mark.parametrize("name", ["ur5", "xarm7"])
def test_generic_start_posture(name):
    robot = hi.load_robot(name)
    q = find_start_posture(robot)
    pose = robot.tip_pose(q)
    assert pose.rotation[:, 2] @ np.array([0.0, 0.0, -1.0]) > 1 - 1e-6  # tool z-axis along gravity
    assert np.all(q - robot.q_min >= 0.15) and np.all(robot.q_max - q >= 0.15)
    s = np.linalg.svd(robot.state(q).tip_jacobian, compute_uv=False)
    assert s[-1] > 0.05  # not singular


def test_unplaceable_scenario_raises_a_library_error():
    with pytest.raises(IKError, match=r"panda_wipe cannot be placed on robot 'panda': the 150 cm circle leaves"):
        hi.scenarios.build("panda_wipe", radius=1.5)
    with pytest.raises(hi.HybridImpedanceError):
        hi.scenarios.build("panda_obstacle", radius=1.5)
    assert issubclass(IKError, hi.HybridImpedanceError) and issubclass(IKError, ValueError)


def test_arm_without_a_start_posture_raises_a_library_error():
    """Joints within ±0.4 rad of zero (the UR5 stretched out): its tool cannot point down anywhere."""
    robot = hi.load_robot("ur5", q_min=np.full(6, -0.4), q_max=np.full(6, 0.4))
    with pytest.raises(IKError, match=r"panda_wipe: no start posture found for robot 'ur5' with the tool axis "
                                      r"\(the tip frame's z-axis\) pointing down.*and 4000 sampled postures"):
        hi.scenarios.build("panda_wipe", robot=robot)
    narrow = hi.load_robot("ur5", q_min=np.full(6, -0.1), q_max=np.full(6, 0.1))
    with pytest.raises(IKError, match=r"joint 'shoulder_pan_joint' has a range of 0\.2 rad"):
        find_start_posture(narrow, scenario="panda_wipe")


@pytest.mark.parametrize("name", ["panda_wipe", "panda_singular", "panda_self_collision"])
def test_planar_arm_is_refused(planar, name):
    """Every spatial scenario refuses a planar arm, naming the scenario and what it needs (not a table it may not
    have: panda_singular moves in free space)."""
    with pytest.raises(hi.InvalidParameter, match=rf"a spatial arm \({name} holds a 6-D pose in 3-D space; "
                                                  r"'planar_3r' is planar\)"):
        hi.scenarios.build(name, robot=planar)


def test_cli_reports_a_placement_error(capsys):
    from hybrid_impedance.cli import main

    assert main(["run", "panda_obstacle", "--robot", "ur5", "--no-progress"]) == 2
    assert "redundant arm" in capsys.readouterr().err


@pytest.mark.slow
def test_figure_and_series(tmp_path):
    from hybrid_impedance.viz.plots import plot_spatial

    res = run("panda_wipe", "ahic")
    series = spatial_series(res.log, res.scenario)
    T = len(res.log)
    assert series["p_desired"].shape == (T, 3) and series["joint_margin"].shape == (T, 7)
    pl = res.scenario.params["_placement"]
    out = plot_spatial(res.log, tmp_path / "wipe.png", series=series, origin=pl.tip, axes=pl.axes)
    assert out.stat().st_size > 10_000
