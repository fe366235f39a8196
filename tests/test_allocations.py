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

import numpy as np
import pytest
from numba import njit
from numba.core.runtime import _nrt_python, rtsys

import test_determinism as td
import test_qp_kernels as tq
from hybrid_impedance import linalg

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
    """Wraps one kernel: records (name, allocations of the call − those of the boundary) per call."""

    def __init__(self, name, fn, calls):
        self.name, self.fn, self.calls = name, fn, calls

    def __call__(self, *args):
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
    qp = {"self_motion_task_step": lambda: args[9][7], "adaptive_stage": lambda: args[9][4],
          "self_motion_task_front": lambda: args[10] if len(args) > 10 else None,
          "acceleration_stage_after": lambda: args[10] if len(args) > 10 else None}.get(name, lambda: None)()
    if qp is None:
        return False
    values, o, slot = qp[2], qp[3], qp[4]
    return bool(values[o[6] : o[7]].any() or values[slot] == 1.0 or values[o[10] + 1] == 1.0)


def _meter_kernels(monkeypatch, calls) -> None:
    """Replace, in each controller module only, its reference to the kernels by meters."""
    for controller, attr, names in _ENTRY_POINTS:
        module = importlib.import_module(f"hybrid_impedance.controllers.{controller}")
        if attr is None:
            for name in names:
                monkeypatch.setattr(module, name, _Meter(name, getattr(module, name), calls))
        else:
            kernels = getattr(module, attr)
            meters = {name: _Meter(name, getattr(kernels, name), calls) for name in names}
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
