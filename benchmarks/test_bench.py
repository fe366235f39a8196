"""Timings of one control step, its Pinocchio floor, the simulator and their scaling.

Run with ``make bench`` (writes ``out/bench.json``, then prints ``benchmarks/report.py``'s
table). Nothing here asserts a time: the report compares the medians with the targets.
The bodies live in :mod:`benchmarks.cases`; see ``benchmarks/README.md``.
"""

from __future__ import annotations

import statistics
import time

import pytest

from benchmarks import cases as C


@pytest.fixture(params=C.ROBOTS)
def robot(request) -> str:
    return request.param


def _run(benchmark, step, group: str, **info) -> None:
    benchmark.group = group
    benchmark.extra_info.update(info)
    benchmark(step)
    benchmark.extra_info.update(C.qp_usage(step))


# -- one control step, per robot -------------------------------------------------


def test_floor(benchmark, robot):
    """Pinocchio calls of one control step (the denominator of the ratios)."""
    _run(benchmark, C.make_floor(robot), f"step: {robot}", robot=robot, kind="floor")


def test_state(benchmark, robot):
    """``RobotState`` + H, C, g, H_cho."""
    _run(benchmark, C.make_state(robot), f"step: {robot}", robot=robot, kind="state")


def test_exhic_step(benchmark, robot):
    _run(benchmark, C.make_exhic_step(robot), f"step: {robot}", robot=robot, kind="controller",
         controller="ExHIC")


def test_ahic_step(benchmark, robot):
    _run(benchmark, C.make_ahic_step(robot), f"step: {robot}", robot=robot, kind="controller",
         controller="AHIC")


def test_ahic_self_motion_step(benchmark, robot):
    _run(benchmark, C.make_ahic_self_motion_step(robot), f"step: {robot}", robot=robot, kind="controller",
         controller="AHICSelfMotion")


def test_adaptive_step(benchmark, robot):
    _run(benchmark, C.make_adaptive_step(robot), f"step: {robot}", robot=robot, kind="controller",
         controller="AdaptiveAHIC")


@pytest.mark.parametrize("boxes", (0, *C.COLLISION_BOXES))
def test_ahic_collision_step(benchmark, boxes):
    """``AHIC.compute`` on the Panda with self-collision and ``boxes`` box obstacles (issue 20, point 6)."""
    step = C.make_ahic_collision_step(boxes)
    _run(benchmark, step, "collisions: AHIC (panda)", robot="panda", kind="controller", controller="AHIC",
         boxes=boxes)
    benchmark.extra_info.update(C.collision_usage(step))


def test_sim_step(benchmark, robot):
    """One physics step (contact forces + ABA + semi-implicit Euler), as in ``Simulator.run``."""
    _run(benchmark, C.make_sim_step(robot), f"step: {robot}", robot=robot, kind="sim")


# -- whole run: real-time factor --------------------------------------------------


#: Timed whole runs of the real-time-factor benchmark (the RTF is of their median).
RTF_ROUNDS = 5


def test_wipe_rtf(benchmark):
    """A whole wipe run through ``Simulator.run``; RTF = simulated time / wall time.

    The RTF uses each run's wall time (``perf_counter``) whatever ``--benchmark-timer`` is;
    the benchmark's own stats are in that timer's units (CPU seconds under ``thread_time``).
    """
    step, info = C.make_wipe_run()
    walls: list[float] = []

    def run():
        t0 = time.perf_counter()
        out = step()
        walls.append(time.perf_counter() - t0)
        return out

    benchmark.group = "run: real-time factor"
    # one untimed run first (as the step benchmarks are primed): a process's first run also loads
    # numba's type system and the cached kernels, a one-off of ≈ 0.3 s
    benchmark.pedantic(run, rounds=RTF_ROUNDS, iterations=1, warmup_rounds=1)
    del walls[0]  # the warm-up's
    log = info.pop("log")
    sc = step.scenario
    criteria = sc.evaluate(log, sc, {}) if sc.evaluate else []
    sim_t = info["simulated_time"]
    benchmark.extra_info.update(
        info, kind="rtf", control_steps=len(log), wall_times=walls,
        rtf_median=sim_t / statistics.median(walls), rtf_best=sim_t / min(walls),
        rtf_cpu_median=sim_t / benchmark.stats.stats.median,
        criteria_passed=all(c.passed for c in criteria),
        # of the last run: the controller calls' share of the wall time (the rest: physics, logging)
        controller_share=float(log.step_time.sum()) / float(log.meta["wall_time"]),
    )


# -- steps with active bounds (issue 18, point 6) ------------------------------------------

BOUNDED = ("ahic", "ahic_self_motion", "adaptive")
#: Passes over the fixed active-bound states (each state one timed round).
BOUNDED_PASSES = 4


def _per_call(benchmark, step, rounds: int) -> None:
    """Time each call as one round; record the median, p99 and max [s] of the calls in ``extra_info``."""
    benchmark.pedantic(step, rounds=rounds, iterations=1, warmup_rounds=0)
    data = sorted(benchmark.stats.stats.data)
    benchmark.extra_info.update(p99=data[min(len(data) - 1, int(0.99 * len(data)))], max=data[-1],
                                median=statistics.median(data))


@pytest.mark.parametrize("controller", BOUNDED)
def test_bounded_step(benchmark, controller):
    """One step from a fresh start on a fixed set of Panda states with active bounds (``cases.bound_states``)."""
    step = C.make_bounded_step(controller)
    benchmark.group = "bounds active (panda)"
    benchmark.extra_info.update(kind="bounded", controller=controller, states=len(step.states))
    _per_call(benchmark, step, BOUNDED_PASSES * len(step.states))


@pytest.mark.parametrize("controller", BOUNDED)
def test_unbounded_reset_step(benchmark, controller):
    """The same controller's step from a fresh start on the plain cycle (no bound active): the reference of
    the active-bound median target."""
    step = C.make_unbounded_reset_step(controller)
    benchmark.group = "bounds active (panda)"
    benchmark.extra_info.update(kind="unbounded_reset", controller=controller)
    _per_call(benchmark, step, 256)


# -- scaling ------------------------------------------------------------------------


@pytest.mark.parametrize("n", C.JOINT_COUNTS)
def test_floor_joints(benchmark, n):
    _run(benchmark, C.make_floor(C.planar_setup(n)), "scaling: joints (floor)", n=n, kind="floor")


@pytest.mark.parametrize("n", C.JOINT_COUNTS)
def test_exhic_joints(benchmark, n):
    _run(benchmark, C.make_exhic_step(C.planar_setup(n)), "scaling: joints (ExHIC)", n=n, kind="controller",
         controller="ExHIC")


@pytest.mark.parametrize("n", C.JOINT_COUNTS)
def test_ahic_joints(benchmark, n):
    _run(benchmark, C.make_ahic_step(C.planar_setup(n)), "scaling: joints (AHIC)", n=n, kind="controller",
         controller="AHIC")


@pytest.mark.parametrize("levels", C.LEVEL_COUNTS)
def test_ahic_levels(benchmark, levels):
    _run(benchmark, C.make_ahic_levels_step(levels), f"scaling: levels (AHIC, planar {C.LEVELS_ARM_JOINTS}R)",
         levels=levels, n=C.LEVELS_ARM_JOINTS, kind="controller", controller="AHIC")
