"""Scenario ``panda_self_collision`` (issue 20, point 4): a reference that drives the hand into its own shoulder.
With the safety rows the arm keeps every self pair ≥ d_s − 1 mm and the task resumes when the reference clears;
without them (the comparison run) the fingers enter the shoulder."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.errors import InvalidParameter


@pytest.fixture(scope="module")
def result() -> hi.scenarios.ScenarioResult:
    return hi.scenarios.run("panda_self_collision", progress=False)


@pytest.mark.slow
def test_the_rows_keep_the_hand_off_the_shoulder_and_the_task_resumes(result):
    m = result.metrics
    d_s = 1e3 * result.scenario.params["safety_distance"]  # mm
    assert result.passed, {c.name: c.value for c in result.criteria if not c.passed}
    assert m["self_distance_min"] >= d_s - 1.0
    assert m["torque_peak_ratio"] <= 1.0 + 1e-9 and m["non_finite_samples"] == 0.0
    assert m["recovered_position_error"] <= 2.0 and m["recovered_orientation_error"] <= 1.0
    assert m["recovery_time"] < result.scenario.params["settle"]
    assert m["held_off_error_peak"] > 20.0  # the reference did push: the task yielded to the rows
    assert np.all(np.abs(result.log.tau).max(axis=0) <= result.robot.tau_max + 1e-9)
    assert result.log.extras["clearance_self"].shape == (len(result.log),)


@pytest.mark.slow
def test_without_avoidance_the_fingers_enter_the_shoulder(result):
    """The comparison run (no collision rows) fails the self-distance criterion: it bites. It tracks the
    reference, so its deepest point is the reference posture's."""
    free = result.comparison_logs["without"]
    m = result.metrics
    d_s = 1e3 * result.scenario.params["safety_distance"]
    assert m["self_distance_min_without"] < 0.0 < d_s - 1.0
    sc = hi.scenarios.build("panda_self_collision", avoid=False)
    assert not sc.comparisons
    crit = {c.name: c for c in sc.evaluate(free, sc, {})}
    assert not crit["self_distance_min"].passed
    assert crit["self_distance_min"].value == pytest.approx(m["self_distance_min_without"])
    assert crit["self_distance_min"].value == pytest.approx(1e3 * sc.params["reference_distance_min"], abs=1.0)
    assert crit["recovered_position_error"].passed  # only the distance tells the two runs apart


def test_the_reference_clears_after_its_deepest_point():
    sc = hi.scenarios.build("panda_self_collision")
    p = sc.params
    assert p["reference_distance_min"] < 0.0 < p["safety_distance"]  # tracked exactly, the fingers go in
    assert 0.0 < p["clear_depth"] < p["depth"]
    assert p["hold"] + p["travel"] < p["clear_time"] < p["hold"] + 2 * p["travel"]
    line = p["_trajectory"]
    back = np.linalg.norm(line(p["clear_time"])[0] - p["_placement"].tip)
    assert back == pytest.approx(p["clear_depth"], abs=1e-9)
    assert np.allclose(p["axis"], [-1.0, 0.0, 0.0], atol=1e-3)  # the hand points back at the shoulder
    assert set(sc.comparisons) == {"without"}


def test_bad_arguments_are_refused():
    with pytest.raises(InvalidParameter, match="'ahic'"):
        hi.scenarios.build("panda_self_collision", controller="ahic_self_motion")
    with pytest.raises(InvalidParameter, match="depth"):
        hi.scenarios.build("panda_self_collision", depth=0.05)  # never within d_s
    with pytest.raises(InvalidParameter, match="duration"):
        hi.scenarios.build("panda_self_collision", duration=3.0)
    with pytest.raises(InvalidParameter, match="q0"):
        hi.scenarios.build("panda_self_collision", robot="ur5")
