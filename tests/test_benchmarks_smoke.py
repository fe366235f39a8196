"""Each benchmark body runs once (no timing, no pytest-benchmark fixture), so the benchmarks cannot rot.

The benchmarks themselves live in ``benchmarks/`` and run with ``make bench``, not here.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is a package beside tests/, not installed
    sys.path.insert(0, str(ROOT))

C = importlib.import_module("benchmarks.cases")
report = importlib.import_module("benchmarks.report")
profile_step = importlib.import_module("benchmarks.profile_step")
qp_stress = importlib.import_module("benchmarks.qp_stress")

ROBOT_BODIES = {"floor": C.make_floor, "state": C.make_state, "sim_step": C.make_sim_step, **C.STEP_CASES}


@pytest.mark.parametrize("robot", C.ROBOTS)
@pytest.mark.parametrize("body", sorted(ROBOT_BODIES))
def test_step_bodies_run(body, robot):
    step = ROBOT_BODIES[body](robot)
    out = step()
    arrays = out if isinstance(out, tuple) else (out,)
    for a in arrays:
        if isinstance(a, np.ndarray):
            assert np.all(np.isfinite(a))


@pytest.mark.parametrize("robot", C.ROBOTS)
def test_sim_step_stays_in_contact(robot):
    step = C.make_sim_step(robot)
    for _ in range(8):
        F, tau_ext = step()
        assert np.linalg.norm(F[0]) > 0.0 and np.linalg.norm(tau_ext) > 0.0


@pytest.mark.parametrize("n", C.JOINT_COUNTS)
def test_joint_scaling_bodies_run(n):
    s = C.planar_setup(n)
    for make in (C.make_floor, C.make_exhic_step, C.make_ahic_step):
        make(s)()


@pytest.mark.parametrize("levels", C.LEVEL_COUNTS)
def test_level_scaling_bodies_run(levels):
    step = C.make_ahic_levels_step(levels)
    step()
    sol = step.controller.last.extras["solution"]
    assert len(sol.levels) == levels
    assert all(lev.status == "solved" for lev in sol.levels)
    assert C.qp_usage(step, calls=2).keys() == {"qp_fraction", "best_effort_fraction"}


def test_state_cycle_is_consistent_and_periodic():
    s = C.setup("panda")
    cyc = C.StateCycle(s)
    t0, q0, v0, _ = cyc.next()
    t1, q1, _, _ = cyc.next()
    assert t1 - t0 == pytest.approx(C.CONTROL_PERIOD)
    assert np.allclose((q1 - q0) / C.CONTROL_PERIOD, v0, rtol=0.05, atol=2e-3)  # q̇ is the derivative of q
    assert np.allclose(cyc.q[0], s.q0 + 2e-3 * np.sin(np.arange(7)))
    assert np.max(np.abs(cyc.q[-1] - cyc.q[0])) < 1e-3  # wraps smoothly


def test_wipe_run_body_runs_briefly():
    step, info = C.make_wipe_run(duration=0.01)
    log = step()
    assert info["scenario"] == C.wipe_scenario_name()
    assert len(log) == 5 and np.all(np.isfinite(log.tau))


def test_profile_and_stress_tools_run():
    summary = profile_step.profile_case("exhic_step", "planar_3r", steps=2)
    assert summary.categories.get("pinocchio", 0.0) > 0.0  # the Pinocchio shims were seen
    assert summary.categories.get("compiled kernels (numba)", 0.0) > 0.0  # the ExHIC kernel was seen
    assert "share by category" in summary.format()
    out = qp_stress.run(steps=2, max_iter_in=50)
    assert out["steps"] == 2 and out["worst"] > 0.0


def _fake_json(tmp_path: Path) -> Path:
    def bench(name, params, median, extra=None):
        return {"name": name + ("[" + "-".join(str(v) for v in params.values()) + "]" if params else ""),
                "params": params or None, "group": "g", "options": {"timer": "perf_counter"},
                "stats": {"median": median, "min": 0.8 * median}, "extra_info": extra or {}}

    benches = []
    for rb, floor in (("planar_3r", 5e-6), ("panda", 1e-5)):
        benches.append(bench("test_floor", {"robot": rb}, floor))
        for fn, k in (("test_state", 4), ("test_sim_step", 3), ("test_exhic_step", 2), ("test_ahic_step", 3),
                      ("test_ahic_self_motion_step", 4), ("test_adaptive_step", 9)):
            benches.append(bench(fn, {"robot": rb}, k * floor, {"qp_fraction": 0.25}))
    benches.append(bench("test_wipe_rtf", {}, 0.2, {"scenario": "panda_wipe", "controller": "ExHIC",
                                                    "simulated_time": 6.0, "rtf_median": 30.0,
                                                    "criteria_passed": True, "controller_share": 0.7}))
    for n in C.JOINT_COUNTS:
        for fn in ("test_floor_joints", "test_exhic_joints", "test_ahic_joints"):
            benches.append(bench(fn, {"n": n}, n * 1e-5))
    for lv in C.LEVEL_COUNTS:
        benches.append(bench("test_ahic_levels", {"levels": lv}, lv * 1e-4, {"qp_fraction": 0.0}))
    for c, med, p99, mx in (("ahic", 1.5e-4, 2.5e-4, 9e-4), ("adaptive", 9e-4, 2e-3, 3e-3)):
        benches.append(bench("test_bounded_step", {"controller": c}, med, {"median": med, "p99": p99, "max": mx}))
        benches.append(bench("test_unbounded_reset_step", {"controller": c}, 6e-5, {"median": 6e-5, "p99": 7e-5,
                                                                                   "max": 8e-5}))
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"machine_info": {"hybrid_impedance_bench": {"cpu_model": "test cpu", "nproc": 2}},
                                "benchmarks": benches}), encoding="utf-8")
    return path


def test_report_ratios_and_verdicts(tmp_path):
    path = _fake_json(tmp_path)
    text = report.render([report.load(path), report.load(path)])
    assert "[PASS] ExHIC step ≤ 2.5× floor (panda): 2.0× (min/min: 2.0×)" in text
    assert "[FAIL] AHIC step ≤ 2.5× floor (panda): 3.0×" in text
    assert "[PASS] AHICSelfMotion step ≤ 5× floor (panda): 4.0×" in text
    assert "[FAIL] AdaptiveAHIC step ≤ 8× floor (panda): 9.0×" in text
    assert "[FAIL] simulator RTF ≥ 40 (panda_wipe): 30.00" in text
    assert "Scaling with joints" in text and "Scaling with priority levels" in text
    assert "[PASS] ahic with bounds active: median 2.5× its no-bound step (≤ 3×), p99 250 µs (≤ 300), max 900 µs" \
        in text
    assert "[FAIL] adaptive with bounds active: median 15.0×" in text
    md = report.render([report.load(path)], markdown=True)
    assert "| test_exhic_step |" in md


def test_bounded_bodies_press_their_bounds():
    """The active-bound benchmark's states do what their kinds say (so its times are of the bounded path)."""
    states = C.bound_states("panda")
    assert [k for k, *_ in states[:: C.BOUND_STATES_PER_KIND]] == list(C.BOUND_KINDS)
    step = C.make_bounded_step("ahic")
    ctrl = step.controller
    seen: dict[str, list] = {}
    for kind, *_ in states:
        step()
        last = ctrl.last
        sol = last.extras["solution"]
        seen.setdefault(kind, []).append((any(lev.used_qp for lev in sol.levels) or sol.best_effort,
                                          sol.best_effort, np.abs(last.tau).max()))
    for kind in ("one bound", "several bounds", "torque saturation"):
        assert np.mean([s[0] for s in seen[kind]]) >= 0.5, kind  # the closed form fails: a bound is active
    assert all(s[1] for s in seen["infeasible level"])  # best effort on every one
    base = C.make_unbounded_reset_step("ahic")
    base()
    assert not any(lev.used_qp for lev in base.controller.last.extras["solution"].levels)


def test_report_ignores_a_zero_round_of_a_cpu_time_clock(tmp_path):
    """A round of 0 s (the CPU-time clock read twice the same around a short call) is not the min."""
    path = _fake_json(tmp_path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    for b in doc["benchmarks"]:
        if b["name"] == "test_floor[panda]":
            b["stats"].update(min=0.0, data=[0.0, 1.1e-5, 0.9e-5, 1.0e-5])
    path.write_text(json.dumps(doc), encoding="utf-8")
    run = report.load(path)
    assert run.stats[("test_floor", (("robot", "panda"),))]["min"] == 0.9e-5
    assert "min/min: nan" not in report.render([run])
