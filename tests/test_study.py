"""Studies (issue 22): specs, rows, the Dask runner against a plain loop, resuming a killed study, failed runs,
and the force loop's bound of docs/theory.md §8.6 against a simulated loop."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.study import Row, StudySpec, load_rows, row_key, run_study, write_row
from hybrid_impedance.study.bounds import force_loop_radius

#: A short study of exhic_line: 2 × 2 points × 2 seeds = 8 runs of 0.6 s.
SHORT = {
    "name": "short", "scenario": "exhic_line", "seeds": 2,
    "metrics": ["force_error_rms", "force_swing_last"],
    "fixed": {"duration": 0.6},
    "parameters": {"gains.K_F": [0.8, 3.0], "control_rate": [250, 500]},
}


# -- the bound (§8.6) -----------------------------------------------------------------


def _simulated_growth(K_F, B_F, K_s, D_s, mass, T, h, periods=400):
    """Independent oracle: the sampled loop stepped by hand, the per-period growth of ‖z‖ at the end."""
    x, v = 1e-3, 0.0  # a deviation from the equilibrium (f_d = 0 without loss of generality: linear)
    N = round(T / h)
    norms = []
    for _ in range(periods):
        f_k = K_s * x + D_s * v
        u = f_k + K_F * (0.0 - f_k) - B_F * v
        for _ in range(N):
            v = v + h * (u - K_s * x - D_s * v) / mass
            x = x + h * v
        norms.append(math.hypot(x * math.sqrt(K_s), v * math.sqrt(mass)))
    a, b = norms[-101], norms[-1]
    return (b / a) ** (1 / 100) if a > 0 else 0.0


@pytest.mark.parametrize(("K_F", "K_s", "rate"), [(0.8, 1e5, 500), (2.0, 3e5, 250), (10.0, 1e6, 1000),
                                                   (0.1, 3e6, 250), (20.0, 1e4, 1000), (1.0, 2e5, 500)])
def test_force_loop_radius_is_the_growth_of_a_simulated_loop(K_F, K_s, rate):
    rho = force_loop_radius(K_F, 100.0, K_s, 5.0, 1.34, 1.0 / rate, 2.5e-4)
    growth = _simulated_growth(K_F, 100.0, K_s, 5.0, 1.34, 1.0 / rate, 2.5e-4)
    assert growth == pytest.approx(rho, rel=2e-2)  # the dominant mode's modulus per period


def test_force_loop_bound_limits():
    # fast sampling: stable for any K_F > 0 (the continuous loop); K_F > 1 at a stiff wall and a slow rate: not
    assert force_loop_radius(5.0, 100.0, 1e4, 0.0, 1.34, 1e-3, 1e-4) < 1.0
    assert force_loop_radius(5.0, 100.0, 1e6, 0.0, 1.34, 4e-3, 2.5e-4) > 1.0
    # the bound moves with the rate: the same gains, stable at 1 kHz, unstable at 250 Hz
    assert force_loop_radius(2.0, 100.0, 1e5, 0.0, 1.34, 1e-3, 2.5e-4) < 1.0 < force_loop_radius(
        2.0, 100.0, 1e5, 0.0, 1.34, 4e-3, 2.5e-4)
    with pytest.raises(InvalidParameter, match="whole number"):
        force_loop_radius(1.0, 100.0, 1e5, 0.0, 1.34, 1e-3, 3e-4)


# -- specs and rows --------------------------------------------------------------------


def test_spec_samplers_and_errors():
    grid = StudySpec.from_dict({**SHORT})
    assert len(grid.runs()) == 8 and len({r.key for r in grid.runs()}) == 8
    ranged = StudySpec.from_dict({"scenario": "exhic_line", "parameters": {"stiffness": {"low": 1e3, "high": 1e5,
                                                                                       "num": 3, "log": True}}})
    np.testing.assert_allclose([p["stiffness"] for p in ranged.points()], [1e3, 1e4, 1e5])
    for sampler in ("random", "lhs"):
        spec = StudySpec.from_dict({"scenario": "exhic_line", "sampler": sampler, "samples": 16,
                                    "parameters": {"stiffness": {"low": 1e3, "high": 1e5, "log": True},
                                                   "control_rate": [250, 500, 1000]}})
        pts = spec.points()
        assert len(pts) == 16 and all(1e3 <= p["stiffness"] <= 1e5 for p in pts)
        assert {p["control_rate"] for p in pts} == {250, 500, 1000}
        assert pts == spec.points()  # seeded: the same draws every time
    lhs = StudySpec.from_dict({"scenario": "exhic_line", "sampler": "lhs", "samples": 10,
                               "parameters": {"a": {"low": 0.0, "high": 1.0}}})
    strata = sorted(int(p["a"] * 10) for p in lhs.points())
    assert strata == list(range(10))  # a Latin hypercube: one point per stratum
    for bad, match in [({"scenario": "x", "sampler": "sobol"}, "sampler"),
                       ({"scenario": "x", "bogus": 1}, "bogus"),
                       ({"parameters": {}}, "scenario"),
                       ({"scenario": "x", "sampler": "random"}, "samples"),
                       ({"scenario": "x", "parameters": {"a": {"low": 2, "high": 1}}}, "low <= high"),
                       ({"scenario": "x", "fixed": {"a": 1}, "parameters": {"a": [1, 2]}}, "each name once")]:
        with pytest.raises(InvalidParameter, match=match):
            StudySpec.from_dict(bad)


def test_rows_round_trip_bit_for_bit_and_ignore_partial_files(tmp_path):
    params = {"gains.K_F": 0.1 + 0.2, "control_rate": 250, "controller": "adaptive", "flag": True}
    row = Row(key=row_key(params, 3), params=params, seed=3, criteria={"a": 1 / 3, "b": math.nan}, passed=False,
              wall_time=0.125, error=None)
    write_row(tmp_path, row)
    (tmp_path / "rows" / ".x.csv.123.tmp").write_text("key,seed\nhalf")  # what a kill leaves: ignored
    (tmp_path / "rows" / "0123456789abcdef.csv").write_text("garbage")
    back = load_rows(tmp_path)
    assert len(back) == 1 and back[0].same_result(row)
    assert back[0].criteria["a"] == 1 / 3 and back[0].params["gains.K_F"] == 0.1 + 0.2  # repr: exact
    assert back[0].params["control_rate"] == 250 and back[0].params["flag"] is True
    assert row_key(params, 3) != row_key(params, 4) != row_key({**params, "control_rate": 500}, 3)
    assert row_key({"a": 1.0}, 0) != row_key({"a": 1}, 0)


# -- running ---------------------------------------------------------------------------


def test_failed_runs_are_rows_and_unknown_parameters_are_refused(tmp_path):
    spec = StudySpec.from_dict({"name": "bad", "scenario": "exhic_line", "fixed": {"duration": 0.7},
                                "parameters": {"stiffness": [2e5, -1.0]}})
    res = run_study(spec, tmp_path / "a", workers=0, progress=False)
    assert len(res.rows) == 2 and len(res.failed) == 1
    bad = res.failed[0]
    assert bad.params["stiffness"] == -1.0 and bad.passed is None and "stiffness" in bad.error
    assert "InvalidParameter" in bad.error
    good = next(r for r in res.rows if not r.failed)
    assert good.passed is not None and math.isfinite(good.criteria["force_error_rms"])
    with pytest.raises(InvalidParameter, match=r"'stifness'.*stiffness.*study knob"):
        run_study(StudySpec.from_dict({"scenario": "exhic_line", "parameters": {"stifness": [1e5]}}),
                  tmp_path / "b", workers=0, progress=False)
    with pytest.raises(InvalidParameter, match=r"use another --out"):
        other = StudySpec.from_dict({"name": "bad", "scenario": "exhic_line", "fixed": {"duration": 0.5},
                                     "parameters": {"stiffness": [2e5]}})
        run_study(other, tmp_path / "a", workers=0, progress=False)


@pytest.mark.slow
def test_two_worker_local_cluster_gives_the_plain_loops_rows(tmp_path):
    spec = StudySpec.from_dict(SHORT)
    t0 = time.perf_counter()
    plain = run_study(spec, tmp_path / "loop", workers=0, progress=False)
    t_loop = time.perf_counter() - t0
    t0 = time.perf_counter()
    dask = run_study(spec, tmp_path / "dask", workers=2, progress=False)
    t_dask = time.perf_counter() - t0
    assert plain.ran == dask.ran == 8 and not plain.failed
    by_key = {r.key: r for r in plain.rows}
    assert sorted(by_key) == sorted(r.key for r in dask.rows)
    for r in dask.rows:
        assert r.same_result(by_key[r.key]), (r, by_key[r.key])
    assert {r.params["gains.K_F"] for r in plain.rows} == {0.8, 3.0}
    print(f"8 runs: plain loop {t_loop:.1f} s, 2-worker LocalCluster {t_dask:.1f} s (with its start)")
    again = run_study(spec, tmp_path / "dask", workers=2, progress=False)  # nothing left to run
    assert again.ran == 0 and again.skipped == 8


def _spec_file(tmp_path: Path, runs_of: list[float]) -> Path:
    path = tmp_path / "resume.toml"
    path.write_text(f"""name = "resume"
scenario = "exhic_line"
metrics = ["force_error_rms"]
[fixed]
duration = 0.7
[parameters]
"gains.K_F" = {runs_of!r}
control_rate = [250, 500, 1000]
""")
    return path


@pytest.mark.slow
def test_a_killed_study_started_again_ends_with_every_row_once(tmp_path):
    spec_path = _spec_file(tmp_path, [0.5, 0.8, 1.2, 2.0])  # 12 runs
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hybrid_impedance", "study", str(spec_path), "--workers", "2", "--out", str(out),
           "--no-progress", "--no-report"]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and len(list((out / "rows").glob("*.csv"))) < 3:
            if proc.poll() is not None:
                pytest.fail(f"the study ended before it was killed: {proc.communicate()}")
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI, its scheduler and its workers
        proc.wait(timeout=60)
    first = load_rows(out)
    assert 3 <= len(first) < 12, len(first)
    assert len(list((out / "rows").glob("*.csv"))) == len(first)  # every file a whole row
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"({12 - len(first)} run now, {len(first)} already there)" in res.stdout
    rows = load_rows(out)
    keys = [r.key for r in rows]
    spec = StudySpec.load(spec_path)
    assert sorted(keys) == sorted(r.key for r in spec.runs()) and len(set(keys)) == 12
    kept = {r.key: r for r in first}
    for r in rows:  # the rows written before the kill are the ones kept
        if r.key in kept:
            assert r.same_result(kept[r.key])
    table = (out / "rows.csv").read_text().splitlines()
    assert len(table) == 13


def test_cli_runs_a_study_in_process_reports_it_and_exits_1_when_a_run_raised(tmp_path, capsys):
    from hybrid_impedance.cli import main

    spec = tmp_path / "cli.toml"
    spec.write_text('scenario = "exhic_line"\n[fixed]\nduration = 0.7\n[parameters]\nstiffness = [2e5, -1.0]\n')
    out = tmp_path / "out"
    assert main(["study", str(spec), "--workers", "0", "--out", str(out), "--no-progress"]) == 1
    text = capsys.readouterr().out
    assert "2 rows" in text and "1 raised" in text and "InvalidParameter" in text
    html = (out / "report.html").read_text()
    assert "stiffness" in html and "InvalidParameter" in html
    assert main(["study", "report", str(out)]) == 0
    assert main(["study", "report"]) == 2  # no folder: a clear error
    assert "a study folder" in capsys.readouterr().err
    assert main(["study", "report", str(tmp_path)]) == 2  # not a study's folder


@pytest.mark.slow
def test_a_study_sent_to_an_existing_scheduler(tmp_path):
    """--scheduler ADDRESS: the same runs on a cluster the study did not start (here a LocalCluster of the
    test's), with the plain loop's rows."""
    import logging

    from distributed import LocalCluster

    spec = StudySpec.from_dict({**SHORT, "seeds": 1})
    plain = run_study(spec, tmp_path / "loop", workers=0, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        res = run_study(spec, tmp_path / "remote", scheduler=cluster.scheduler_address, progress=False)
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    assert res.ran == 4 and not res.failed
    ref = {r.key: r for r in plain.rows}
    assert all(r.same_result(ref[r.key]) for r in res.rows)


def test_knobs_apply_to_the_built_scenario_and_builder_keywords_win():
    """The study's knobs (control rate, physics step, sensor noise with the run's seed, the surfaces' stiffness,
    damping and friction μ) set the scenario built; a keyword of the builder with a knob's name goes to the builder."""
    from hybrid_impedance.study import apply_parameters

    sc = apply_parameters("exhic_line", {"control_rate": 250, "dt": 5e-4, "noise": 0.7, "friction": 0.3,
                                         "surface_damping": 12.0, "gains.K_F": 2.0}, seed=5)
    assert sc.control_rate == 250.0 and sc.dt == 5e-4
    assert sc.sensor.noise_std == 0.7 and sc.sensor.seed == 5
    wall = sc.contacts[0]
    assert (wall.friction, wall.damping, wall.stiffness) == (0.3, 12.0, 2e5)  # stiffness: the builder's default
    assert sc.controller.gains.K_F == 2.0
    stiff = apply_parameters("exhic_line", {"stiffness": 5e4}, seed=0)  # exhic_line's own keyword (its pre-load)
    assert stiff.contacts[0].stiffness == 5e4 and stiff.params["stiffness"] == 5e4
    # a scenario whose builder has no such keyword: the knob
    adaptive = apply_parameters("ahic_adaptive", {"stiffness": 3e4, "model_error": 0.5, "noise": 1.0}, seed=3)
    assert all(c.stiffness == 3e4 for c in adaptive.contacts)
    assert adaptive.sensor.noise_std == 1.0 and adaptive.sensor.seed == 3  # the builder's noise, the run's seed
    assert adaptive.controller.robot.name.endswith("_x0.5")  # model_error: the builder's wrong model
    with pytest.raises(InvalidParameter, match="gains of scenario 'ahic_adaptive'"):
        apply_parameters("ahic_adaptive", {"gains.K_F": 1.0}, seed=0)
