r"""Where a control step's time goes: cProfile, folded into the library's parts.

Usage::

    python -m benchmarks.profile_step adaptive_step panda --steps 500 --top 15

Runs the benchmark body (:mod:`benchmarks.cases`) ``--steps`` times under cProfile
inside :func:`hybrid_impedance.single_threaded_blas` and prints

* the share of the step per category: Pinocchio calls, the compiled (numba) kernels, ProxSuite (the QP solves
  themselves), the QP stack's Python, subspace factorisations, state (RobotState),
  tasks, controller law, diagnostics (``ControlStep``/extras), input validation,
  and other; time spent inside NumPy/SciPy/functools helpers is charged to the
  library function that called them (split over callers by their cumulative time);
* the top functions by own time and the library functions by cumulative time.

cProfile adds a fixed cost per Python call, so it over-weights call-heavy parts
(validation, small helpers) relative to a plain run; read the shares, not the µs.
cProfile does not see Boost.Python functions (Pinocchio's), so while profiling the
Pinocchio algorithms the library calls are replaced by thin Python shims (restored
afterwards) that make them visible; each shim adds one Python call.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import pstats
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pinocchio as pin

import hybrid_impedance as hi

from . import cases as C

__all__ = ["CATEGORIES", "PIN_FUNCTIONS", "ProfileSummary", "categorise", "main", "pinocchio_visible", "profile_case"]

#: Report order of the categories.
CATEGORIES = (
    "pinocchio",
    "compiled kernels (numba)",
    "proxsuite (QP solve)",
    "QP stack (Python)",
    "subspaces",
    "state (RobotState)",
    "tasks",
    "controller law",
    "diagnostics",
    "validation",
    "benchmark harness",
    "other",
)

_VALIDATION_NAMES = {"as_vector", "as_matrix", "as_gain", "positive", "as_force_array", "_rows", "_matrix",
                     "_vector", "_constraints", "_metric", "_vec", "_clean", "_clean_forces", "rows_from"}
_DIAGNOSTIC_NAMES = {"_diagnostics", "_step", "_finish"}

Func = tuple[str, int, str]

#: Pinocchio algorithms the library calls per step (shimmed while profiling).
PIN_FUNCTIONS = ("computeJointJacobiansTimeVariation", "updateFramePlacements", "updateFramePlacement",
                 "getFrameJacobian",
                 "getFrameJacobianTimeVariation", "crba", "computeCoriolisMatrix", "computeGeneralizedGravity",
                 "computeJointTorqueRegressor", "computeJointJacobians", "aba", "integrate", "log3",
                 "computeAllTerms", "framesForwardKinematics", "forwardKinematics")


def _pin_shim(fn):
    @functools.wraps(fn)
    def pinocchio_call(*args, **kw):
        return fn(*args, **kw)

    return pinocchio_call


@contextmanager
def pinocchio_visible() -> Iterator[None]:
    """Replace ``pin.<algorithm>`` by Python shims so that cProfile times them; restore on exit."""
    saved = {name: getattr(pin, name) for name in PIN_FUNCTIONS if hasattr(pin, name)}
    try:
        for name, fn in saved.items():
            setattr(pin, name, _pin_shim(fn))
        yield
    finally:
        for name, fn in saved.items():
            setattr(pin, name, fn)


def _library_category(func: Func) -> str | None:
    """Category of a function defined in hybrid_impedance (or the harness); None for external code."""
    path, _, name = func
    path = path.replace("\\", "/")
    if "/hybrid_impedance/" not in path:
        return "benchmark harness" if "/benchmarks/" in path else None
    if path.endswith(("kernels.py", "_kernel.py", "/linalg.py")):  # numba dispatchers: the compiled code's own time
        return "compiled kernels (numba)"
    if name in _VALIDATION_NAMES or path.endswith("/_validation.py"):
        return "validation"
    if (name in _DIAGNOSTIC_NAMES and "/controllers/" in path) or (name == "_finish" and "/qp/" in path):
        return "diagnostics"
    for part, cat in (("/qp/", "QP stack (Python)"), ("/subspaces/", "subspaces"), ("/model/", "state (RobotState)"),
                      ("/tasks/", "tasks"), ("/controllers/", "controller law")):
        if part in path:
            return cat
    return "other"


def categorise(func: Func) -> str | None:
    """Category of a profiled function, or None when its time is to be charged to its callers."""
    path, _, name = func
    if name == "pinocchio_call":
        return "pinocchio"
    if path == "~":  # built-ins and C methods
        if "pinocchio" in name:
            return "pinocchio"
        if "proxsuite" in name:
            return "proxsuite (QP solve)"
        return None
    return _library_category(func)


@dataclass(frozen=True)
class ProfileSummary:
    """Per-step seconds per category, the top own-time and cumulative entries, the call count."""

    case: str
    robot: str
    steps: int
    total: float
    categories: dict[str, float]
    top_own: list[tuple[str, int, float]]
    top_cumulative: list[tuple[str, int, float]]
    calls_per_step: float

    def format(self, top: int = 15) -> str:
        lines = [f"cProfile of {self.case}[{self.robot}] over {self.steps} steps: "
                 f"{self.total / self.steps * 1e6:.0f} µs/step under the profiler, "
                 f"{self.calls_per_step:.0f} Python-level calls/step", "", "share by category:"]
        for cat in CATEGORIES:
            sec = self.categories.get(cat, 0.0)
            if sec > 0:
                lines.append(f"  {cat:<22} {100 * sec / self.total:5.1f} %  {sec / self.steps * 1e6:8.1f} µs/step")
        lines += ["", f"top {top} by own time (µs/step, calls/step):"]
        for label, calls, sec in self.top_own[:top]:
            lines.append(f"  {sec / self.steps * 1e6:8.1f}  {calls / self.steps:6.1f}  {label}")
        lines += ["", f"top {top} library functions by cumulative time (µs/step, calls/step):"]
        for label, calls, sec in self.top_cumulative[:top]:
            lines.append(f"  {sec / self.steps * 1e6:8.1f}  {calls / self.steps:6.1f}  {label}")
        return "\n".join(lines)


def _label(func: Func) -> str:
    path, line, name = func
    if name == "pinocchio_call":
        return "pinocchio (all shimmed algorithms)"
    if path == "~":
        return name
    short = path.split("/hybrid_impedance/")[-1] if "/hybrid_impedance/" in path else path.rsplit("/", 2)[-1]
    return f"{short}:{line}({name})"


def _fold(stats: dict) -> dict[str, float]:
    """Own time per category; external functions are charged to their callers by cumulative share."""
    memo: dict[Func, dict[str, float]] = {}
    active: set[Func] = set()

    def shares(func: Func) -> dict[str, float]:
        cat = categorise(func)
        if cat is not None:
            return {cat: 1.0}
        if func in memo:
            return memo[func]
        if func in active or func not in stats:
            return {"other": 1.0}
        active.add(func)
        callers = stats[func][4]
        total = sum(v[3] for v in callers.values())
        out: dict[str, float] = defaultdict(float)
        if not callers or total <= 0:
            out["other"] = 1.0
        else:
            for caller, v in callers.items():
                for cat, w in shares(caller).items():
                    out[cat] += w * v[3] / total
        active.discard(func)
        memo[func] = dict(out)
        return memo[func]

    result: dict[str, float] = defaultdict(float)
    for func, (_, _, tt, _, _) in stats.items():
        for cat, w in shares(func).items():
            result[cat] += w * tt
    return dict(result)


def profile_case(case: str, robot: str = "panda", steps: int = 300) -> ProfileSummary:
    """Profile ``steps`` calls of a benchmark body (``exhic_step``, ``ahic_step``,
    ``ahic_self_motion_step``, ``adaptive_step``, ``floor``, ``state``, ``sim_step``)."""
    makers = {**C.STEP_CASES, "floor": C.make_floor, "state": C.make_state, "sim_step": C.make_sim_step}
    if case not in makers:
        raise ValueError(f"case must be one of {sorted(makers)}, got {case!r}")
    with hi.single_threaded_blas(), pinocchio_visible():
        step = makers[case](robot)
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(steps):
            step()
        prof.disable()
    st = pstats.Stats(prof)
    stats = st.stats  # type: ignore[attr-defined]
    categories = _fold(stats)
    harness = categories.pop("benchmark harness", 0.0)
    total = sum(categories.values())
    own = sorted(((_label(f), v[1], v[2]) for f, v in stats.items()), key=lambda r: -r[2])
    cum = sorted(((_label(f), v[1], v[3]) for f, v in stats.items() if _library_category(f) not in (None,
                  "benchmark harness")), key=lambda r: -r[2])
    calls = sum(v[1] for v in stats.values()) / steps
    categories["benchmark harness"] = harness
    return ProfileSummary(case, robot, steps, total, categories, own, cum, calls)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("case", nargs="?", default="adaptive_step")
    ap.add_argument("robot", nargs="?", default="panda", choices=C.ROBOTS)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)
    print(profile_case(args.case, args.robot, args.steps).format(args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
