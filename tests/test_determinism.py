"""Same inputs, same outputs: a controller step is a pure function of its inputs and its own state.

Every compiled variant the suite has (ExHIC's compiled step, AHIC's, AHICSelfMotion's and
AdaptiveAHIC's whole step and their stages around the task rows) is built several times and fed one
seeded walk of states: the torques and the diagnostics of each step are bit-identical across
instances built in one process (stepped one after the other and interleaved), and in a fresh process
that runs the variants in the reverse order. Wall-clock diagnostics (``*time``) are left out.

The root cause this guards against: ProxSuite's AVX builds round differently depending on where a
QP object's work arrays land in memory (``hybrid_impedance.qp._backend``), and the cascade amplified
those last bits to 40 N·m between two AHICSelfMotion instances. A second one: coal's process-wide
distance state, set by the first hull–box query (``model.collision.settle_coal``), which made the AHIC
collision case differ between a process that had run tests/test_collision.py and one that had not.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.qp import StackSolution

HERE = Path(__file__).resolve().parent


@functools.cache
def _robot(name: str) -> hi.RobotModel:
    return _LOAD(name)


_LOAD = hi.load_robot


@functools.cache
def _cases() -> dict[str, tuple]:
    """name → (build() → controller, q0, force reading): every compiled variant of the suite. The
    controllers of one robot share one :class:`~hybrid_impedance.RobotModel` (and its workspace)."""
    with mock.patch.object(hi, "load_robot", _robot):
        return _make_cases()


def _make_cases() -> dict[str, tuple]:
    import test_kernels as tk
    import test_qp_kernels as tq
    from hybrid_impedance.trajectories import Circle

    cases: dict[str, tuple] = {}
    for name, robot, q0, kw in tk._cases():
        def exhic(robot=robot, q0=q0, kw=kw):
            ctrl = hi.ExHIC(robot, contact=hi.ContactSwitch(mode="force" if "surface" in kw else "motion"),
                            **copy.deepcopy(kw))
            if not robot.planar:
                ctrl.trajectory = Circle(robot.state(q0).tip_position, 0.02, 0.5)
            ctrl.reset()
            return ctrl
        cases[f"ExHIC {name}"] = (exhic, q0, np.array([1.0, -2.0, -10.0]))
    for variant in tq._AHIC_VARIANTS:
        R, q0, main, levels, kw, F = tq._ahic_case(variant)
        cases[f"AHIC {variant}"] = (
            lambda R=R, main=main, levels=levels, kw=kw: hi.AHIC(R, copy.deepcopy(main), copy.deepcopy(levels), **kw),
            q0, F)
    for variant, extra in tq._FUSED_VARIANTS.items():
        adaptive = variant.startswith("adaptive ")
        R, q0, main, levels, kw, F = tq._ahic_case(variant.removeprefix("adaptive "))
        kw = {**kw, **extra}
        if variant == "panda tight torques":
            kw["limits"] = hi.Limits(tau_scale=0.85)
        cls = hi.AdaptiveAHIC if adaptive else hi.AHICSelfMotion
        cases[f"{cls.__name__} fused {variant}"] = (
            lambda cls=cls, R=R, main=main, levels=levels, kw=kw: cls(R, copy.deepcopy(main), copy.deepcopy(levels),
                                                                      **kw), q0, F)
    for variant, (robot, cls_name, kw) in tq._COMPILED_VARIANTS.items():
        _, R, q0, main, extra = tq._panda_case() if robot == "panda" else tq._planar_square_case()
        F = np.array([0.0, 0.0, -10.0]) if robot == "panda" else np.array([0.0, -20.0, 0.0])

        family = getattr(hi, cls_name)

        def staged(cls=family, R=R, main=main, extra=extra, kw=kw):
            ctrl = cls(R, copy.deepcopy(main), copy.deepcopy(extra), **kw)
            ctrl._fused = False  # the compiled stages around the task rows
            return ctrl
        cases[f"{cls_name} stages {variant}"] = (staged, q0, F)
    return cases


def _walk(q0: np.ndarray, steps: int = 40):
    import test_qp_kernels as tq

    return list(tq._walk(q0, 5, steps))


def _feed(h, value) -> None:
    """Add one diagnostic's bits to the hash h (wall-clock entries are skipped by the caller)."""
    if isinstance(value, StackSolution):
        _feed(h, value.x)
        for lev in value.levels:
            h.update(repr((lev.name, lev.status, lev.used_qp, lev.feasible)).encode())
            _feed(h, np.array([lev.residual, lev.damping], dtype=float))
    elif isinstance(value, dict):
        for key in sorted(value):
            if not key.endswith("time"):
                h.update(key.encode())
                _feed(h, value[key])
    elif value is None or isinstance(value, str):
        h.update(repr(value).encode())
    else:
        arr = np.ascontiguousarray(np.asarray(value, dtype=float))
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())


def _step_digest(ctrl, t, q, v, F) -> str:
    h = hashlib.sha256()
    _feed(h, ctrl.compute(t, q, v, F))
    last = ctrl.last
    _feed(h, last.errors)
    _feed(h, last.extras)
    _feed(h, last.force_desired)
    h.update(repr(last.events).encode())
    return h.hexdigest()


def digests(name: str) -> list[list[str]]:
    """Per-step digests of four instances of one case: two stepped one after the other, two interleaved."""
    build, q0, F = _cases()[name]
    walk = _walk(q0)
    runs = []
    for _ in range(2):
        ctrl = build()
        runs.append([_step_digest(ctrl, t, q, v, F) for t, q, v in walk])
    c, d = build(), build()
    inter_c, inter_d = [], []
    for t, q, v in walk:
        inter_d.append(_step_digest(d, t, q, v, F))  # d first, though built second
        inter_c.append(_step_digest(c, t, q, v, F))
    return [*runs, inter_c, inter_d]


CASES = sorted(_cases())


@pytest.fixture(scope="module")
def in_process() -> dict[str, list[list[str]]]:
    return {name: digests(name) for name in CASES}


@pytest.mark.parametrize("name", CASES)
def test_instances_in_one_process_are_bit_identical(in_process, name):
    runs = in_process[name]
    for k, run in enumerate(runs[1:], start=1):
        diff = [i for i, (a, b) in enumerate(zip(runs[0], run, strict=True)) if a != b]
        assert not diff, f"{name}: instance {k} differs from instance 0 at steps {diff}"


def test_a_fresh_process_in_the_reverse_order_gives_the_same_bits(in_process):
    script = (
        "import json, sys\n"
        f"sys.path.insert(0, {str(HERE)!r})\n"
        "import hybrid_impedance\n"
        "import test_determinism as td\n"
        "print(json.dumps({n: td.digests(n)[0] for n in reversed(td.CASES)}))\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900,
                         check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    other = json.loads(out.stdout.strip().splitlines()[-1])
    assert sorted(other) == CASES
    bad = {n: [i for i, (a, b) in enumerate(zip(in_process[n][0], other[n], strict=True)) if a != b]
           for n in CASES}
    bad = {n: steps for n, steps in bad.items() if steps}
    assert not bad, f"differ in a fresh process (case: steps): {bad}"


def test_the_walk_reaches_proxqp_and_the_closed_form():
    """The cases exercise both solvers: some steps need ProxQP (where the instance-to-instance
    difference came from), most are closed-form."""
    build, q0, F = _cases()["AHICSelfMotion fused panda manipulability"]
    ctrl = build()
    used = []
    for t, q, v in _walk(q0):
        ctrl.compute(t, q, v, F)
        sol = ctrl.last.extras["solution"]
        used.append(ctrl.last.extras["velocity_qp"] == 1.0 or any(lev.used_qp for lev in sol.levels))
    assert 0 < sum(used) < len(used)


def test_proxsuite_build_is_the_portable_one():
    """Imported by the library first, ProxSuite runs its portable build (the AVX builds round by address)."""
    from hybrid_impedance.qp import _backend

    assert _backend.DETERMINISTIC
    assert _backend.proxqp.__name__.split(".")[1] == "proxsuite_pywrap"
    script = "import proxsuite, warnings; warnings.simplefilter('error')\nimport hybrid_impedance"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=False)
    vectorised = "avx" in subprocess.run(
        [sys.executable, "-c", "import proxsuite; print(proxsuite.proxqp.__name__)"],
        capture_output=True, text=True, timeout=120, check=True).stdout
    if vectorised:  # imported before the library, the vectorised build stays: the library says so
        assert out.returncode != 0 and "not bit-reproducible" in out.stderr
    else:
        assert out.returncode == 0, out.stderr


_COAL_PROBE = """
import hashlib, sys
import numpy as np, coal, pinocchio as pin
import hybrid_impedance as hi
from hybrid_impedance.model import collision as col
settle, other_first = sys.argv[1] == "1", sys.argv[2] == "1"
if not settle:
    col._COAL_SETTLED = True  # the bite: skip settle_coal
if other_first:  # another model's queries first, as tests/test_collision.py makes them
    R = hi.load_robot("panda")
    cm = col.CollisionModel(R, [col.Obstacle("ball", coal.Sphere(0.08), pin.SE3(np.eye(3), np.array([0.3, 0.3, 0.6])))])
    cm.distances(R.random_configuration(np.random.default_rng(8)))
R = hi.load_robot("panda")
box = col.Obstacle("box", coal.Box(0.2, 0.2, 0.2), pin.SE3(np.eye(3), np.array([0.55, -0.25, 0.3])))
cm = col.CollisionModel(R, [box])
D = cm.distances(np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7]))
print(hashlib.sha256(D.d.tobytes() + D.p1.tobytes() + D.p2.tobytes()).hexdigest())
"""


def test_coal_is_settled_so_distances_do_not_depend_on_earlier_queries():
    """coal keeps process-wide state that its first hull–box distance query sets (``model.collision.settle_coal``):
    a fresh process that first queries another Panda model at a random configuration gives the same distances
    bit for bit as one that does not, and as one without the settling (the state the arms' first queries set);
    without the settling, the earlier queries change the distances (the bite: the AHIC collision case of this
    module then differed between processes)."""
    def digest(settle: bool, other_first: bool) -> str:
        out = subprocess.run([sys.executable, "-c", _COAL_PROBE, str(int(settle)), str(int(other_first))],
                             capture_output=True, text=True, timeout=300, check=False)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout.strip().splitlines()[-1]

    plain = digest(True, False)
    assert digest(True, True) == plain
    assert digest(False, False) == plain
    assert digest(False, True) != plain
