"""No allocation in the hot path: once warm, a compiled controller step allocates nothing.

Every compiled variant of the suite (the cases of ``test_determinism``) is stepped along a seeded
walk of states. After a warm-up (the first steps size each controller's arena,
``hybrid_impedance.linalg``), every call a controller makes to one of its kernels is measured with
numba's runtime allocation statistics: the allocations of the call, less those of a do-nothing
compiled function given the same arguments (numba allocates a small record for each NumPy array
it receives from Python, which is the boundary's cost, not the kernel's). A step that ran the QP
levels (a bounded step the closed form cannot solve, ``qp.stack_kernel.solve_levels``: AHIC's, and
the self-motion steps') allocates and is counted apart.
"""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest
from numba import njit
from numba._dispatcher import compute_fingerprint
from numba.core.runtime import _nrt_python, rtsys

import hybrid_impedance as hi
import test_determinism as td
import test_qp_kernels as tq
from hybrid_impedance import linalg
from hybrid_impedance.bundle import Bundle, bundle

#: The kernels each controller module calls: (controller module, name it uses, functions).
_ENTRY_POINTS = (
    ("exhic", None, ("exhic_step",)),
    ("ahic", "_ahic_kernel", ("ahic_step",)),
    ("self_motion", "_self_motion_kernel", ("self_motion_task_step", "self_motion_task_front", "self_motion_step",
                                            "acceleration_stage", "acceleration_stage_after")),
    ("self_motion", "qp_kernels", ("closed_form_stack",)),
    ("adaptive", "_adaptive_kernel", ("adaptive_stage", "adaptive_update")),
)


@njit(cache=True)
def _boundary(*args):
    """Receives the arguments and does nothing: what crossing into compiled code allocates."""
    return 0


def _allocations() -> int:
    return rtsys.get_allocation_stats().alloc


class _Meter:
    """Wraps one kernel: records (name, allocations of the call − those of the boundary) per call, and shows
    each call's arguments to ``look(name, args)`` when given."""

    def __init__(self, name, fn, calls, look=None):
        self.name, self.fn, self.calls, self.look = name, fn, calls, look

    def __call__(self, *args):
        if self.look is not None:
            self.look(self.name, args)
        a0 = _allocations()
        _boundary(*args)
        a1 = _allocations()
        out = self.fn(*args)
        a2 = _allocations()
        # a step that ran the QP levels (a bounded step the closed form cannot solve: qp.stack_kernel.solve_levels)
        # allocates: counted apart, not part of the no-allocation guarantee
        name = f"{self.name} (QP levels)" if _ran_qp_levels(self.name, args) else self.name
        self.calls.append((name, (a2 - a1) - (a1 - a0)))
        return out


def _ran_qp_levels(name: str, args: tuple) -> bool:
    """Whether a kernel call ran the QP levels: AHIC's step when given its ``qp`` argument (only where the closed
    form declined); the self-motion kernels when given the steps' QP bundle and their diagnostics then say that a
    level used a QP, the velocity stack did (``velocity_qp``) or best effort ran."""
    if name == "ahic_step":
        return len(args) > 5 and args[5] is not None
    diag = {"self_motion_task_step": lambda: args[9][7], "adaptive_stage": lambda: args[9][4],
            "self_motion_task_front": lambda: args[7][4],
            "acceleration_stage_after": lambda: args[7][2]}.get(name, lambda: None)()
    if diag is None:
        return False
    values, o, slot = diag
    return bool(values[o[6] : o[7]].any() or values[slot] == 1.0 or values[o[10] + 1] == 1.0)


def _meter_kernels(monkeypatch, calls, look=None) -> None:
    """Replace, in each controller module only, its reference to the kernels by meters."""
    for controller, attr, names in _ENTRY_POINTS:
        module = importlib.import_module(f"hybrid_impedance.controllers.{controller}")
        if attr is None:
            for name in names:
                monkeypatch.setattr(module, name, _Meter(name, getattr(module, name), calls, look))
        else:
            kernels = getattr(module, attr)
            meters = {name: _Meter(name, getattr(kernels, name), calls, look) for name in names}
            monkeypatch.setattr(module, attr, tq._KernelSpy(kernels, **meters))


@pytest.fixture(scope="module", autouse=True)
def _statistics():
    was = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()  # (NUMBA_NRT_STATS=1 at start-up does the same)
    yield
    if not was:
        _nrt_python.memsys_disable_stats()


@pytest.mark.parametrize("name", sorted(td._cases()))
def test_a_warm_compiled_step_allocates_nothing(name, monkeypatch):
    build, q0, F = td._cases()[name]
    walk = td._walk(q0)
    ctrl = build()
    for t, q, v in walk[:10]:  # warm-up: compiles, and the arenas grow to fit
        ctrl.compute(t, q, v, F)
    calls: list[tuple[str, int]] = []
    _meter_kernels(monkeypatch, calls)
    for t, q, v in walk[10:]:
        ctrl.compute(t, q, v, F)
    assert calls, "no compiled kernel ran"
    allocating = [(kernel, count) for kernel, count in calls if count != 0 and not kernel.endswith("(QP levels)")]
    assert not allocating, f"{len(allocating)} of {len(calls)} kernel calls allocated: {allocating[:5]}"


def _typed_fast(arg) -> bool:
    """Whether numba types ``arg`` from Python without going back to the interpreter: it has a type fingerprint
    (arrays, numbers, None and tuples of them), or it is a :class:`~hybrid_impedance.bundle.Bundle` (typed from its
    own attribute). A tuple holding a bundle has neither: numba then types the whole tuple in Python, which costs
    milliseconds for a step's arguments."""
    if isinstance(arg, Bundle):
        return True
    try:
        compute_fingerprint(arg)
    except NotImplementedError:
        return False
    return True


def _slow_arguments(ctrl, states, monkeypatch) -> tuple[int, list[tuple[str, int]]]:
    """(kernel calls, sorted (kernel, argument position) numba typed in Python) over ``ctrl.compute`` of
    each (t, q, v, F) of ``states``, each run from a reset when ``reset``."""
    calls: list[tuple[str, int]] = []
    slow: set[tuple[str, int]] = set()
    _meter_kernels(monkeypatch, calls, lambda kernel, args: slow.update(
        (kernel, i) for i, a in enumerate(args) if not _typed_fast(a)))
    for reset, t, q, v, F in states:
        if reset:
            ctrl.reset()
        ctrl.compute(t, q, v, F)
    return len(calls), sorted(slow)


@pytest.mark.parametrize("name", sorted(td._cases()))
def test_every_kernel_argument_is_typed_without_the_interpreter(name, monkeypatch):
    """Each kernel call of a warm compiled step along the walk passes arguments numba types on its fast path."""
    build, q0, F = td._cases()[name]
    walk = td._walk(q0)
    ctrl = build()
    for t, q, v in walk[:10]:
        ctrl.compute(t, q, v, F)
    calls, slow = _slow_arguments(ctrl, [(False, t, q, v, F) for t, q, v in walk[10:]], monkeypatch)
    assert calls, "no compiled kernel ran"
    assert not slow, f"arguments typed in Python (kernel, position): {slow}"


@pytest.mark.parametrize("family", ["AHIC", "AHICSelfMotion", "AdaptiveAHIC"])
def test_bounded_steps_pass_their_qp_tables_typed_without_the_interpreter(family, monkeypatch):
    """The same on the benchmarks' bounded states from a reset (``benchmarks.cases.bound_states``), where the
    kernels take the QP tables' bundles and run the QP levels."""
    from benchmarks import cases as C

    s = C.setup("panda")
    ctrl = getattr(hi, family)(s.robot, C._main_task(s), [[hi.tasks.PostureTask(s.q0)]])
    states = [(True, t, q, v, F) for _, t, q, v, F in C.bound_states(s)]
    qp_runs = []
    _ran = _ran_qp_levels

    def ran(name, args):
        out = _ran(name, args)
        qp_runs.append(out)
        return out

    monkeypatch.setattr(sys.modules[__name__], "_ran_qp_levels", ran)
    calls, slow = _slow_arguments(ctrl, states, monkeypatch)
    assert calls and sum(qp_runs) >= 20, (calls, sum(qp_runs))  # the QP levels ran, with the tables
    assert not slow, f"arguments typed in Python (kernel, position): {slow}"


def test_a_bundle_inside_a_tuple_is_typed_in_python():
    """The check above bites: a bundle is fast as an argument of its own and slow inside a tuple."""
    b = bundle((np.zeros(3),))
    assert _typed_fast(b) and _typed_fast((np.zeros(2), 1.0, None))
    assert not _typed_fast((np.zeros(2), b))


def test_the_meter_sees_an_allocation():
    """The measurement bites: a kernel that makes one array per call is counted once per call."""
    @njit
    def makes_one(x):
        return np.empty(x.shape[0])

    calls: list[tuple[str, int]] = []
    meter = _Meter("makes_one", makes_one, calls)
    x = np.zeros(3)
    meter(x)
    meter(x)
    assert calls == [("makes_one", 1), ("makes_one", 1)]


def test_a_step_without_its_arena_allocates(monkeypatch):
    """The test bites: the same AHIC step with an arena that never grows (every intermediate array
    then comes from the allocator) is caught."""
    from hybrid_impedance.controllers import ahic

    monkeypatch.setattr(ahic, "fit_arena", lambda ar: ar)
    build, q0, F = td._cases()["AHIC panda"]
    walk = td._walk(q0)
    ctrl = build()
    for t, q, v in walk[:10]:
        ctrl.compute(t, q, v, F)
    calls: list[tuple[str, int]] = []
    _meter_kernels(monkeypatch, calls)
    for t, q, v in walk[10:20]:
        ctrl.compute(t, q, v, F)
    assert len(calls) == 10 and all(count > 20 for _, count in calls), calls


@njit(cache=True)
def _two_views(ar):
    return linalg.take(ar, 3), linalg.take2(ar, 2, 2)


def test_arena_views_hold_no_reference_to_the_arena():
    """``take`` and ``take2`` hand out views of the arena with no meminfo (so the kernels count no
    references to them): returned to Python they have no base, yet they are the arena's memory, one
    after the other; without an arena they are ordinary arrays, owned by their meminfo."""
    ar = linalg.new_arena(16)
    v1, v2 = _two_views(ar)
    assert v1.base is None and v2.base is None
    assert v1.shape == (3,) and v2.shape == (2, 2) and v2.flags.c_contiguous
    v1[:] = 1.0
    v2[:] = 2.0
    head = linalg.ARENA_HEAD
    assert np.array_equal(ar[head: head + 7], [1, 1, 1, 2, 2, 2, 2]) and ar[0] == head + 7
    o1, o2 = _two_views(None)
    assert o1.base is not None and o2.base is not None  # numba's MemInfo: owned
    full = linalg.new_arena(2)  # too small: the arrays come from the allocator, the largest end asked is recorded
    f1, f2 = _two_views(full)
    assert f1.base is not None and f2.base is not None and full[0] == head and full[1] == head + 4
