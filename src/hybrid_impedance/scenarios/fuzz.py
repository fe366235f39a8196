r"""Fuzzing the controllers: random, singular and faulty inputs, one table per controller and robot.

``python -m hybrid_impedance fuzz --states N`` (or :func:`fuzz`) feeds every controller family
(ExHIC, AHIC, AHICSelfMotion, AdaptiveAHIC) on ``planar_3r``, the Panda and the UR10 with N states:

* joint positions drawn inside the limits (unbounded joints: ±π), one state in eight at an exact
  singular posture of the main task (found once per robot by minimising σ_min of its rows from
  seeded starts: a stretched elbow, aligned wrist axes) and one in eight with a joint 1e-4 rad from a
  limit, moving towards it;
* joint velocities up to 1.5 v_max (uniform in ±1.5 v_max);
* force readings: N(0, 10 N) per axis, with one reading in twelve NaN somewhere, one in twenty
  infinite, one in twenty missing (``None``);
* time steps drawn from 0.1–10 ms, with a repeated time and a 1 s jump now and then.

Each row of the table: the states, the non-finite torques, the exceptions that are not the library's
(a bug), the library's own errors (documented refusals), the largest |τ_i|/τ_max,i, the largest ‖q̈‖
the torque gives the free arm (``pin.aba``), how many steps softened a joint bound or saturated the
torque (their events), the 99th percentile and the slowest step time (the slowest includes the first use
of each compiled piece: numba's cache load) and, for AdaptiveAHIC, the range of its estimated masses
relative to the nominal ones. Everything is seeded: the same call gives the same table (but the times).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from functools import cache

import numpy as np
import pinocchio as pin

from .. import tasks as T
from ..controllers import AHIC, AdaptiveAHIC, AHICSelfMotion, ExHIC
from ..errors import HybridImpedanceError, InvalidParameter
from ..model import RobotModel, load_robot

__all__ = ["FAMILIES", "ROBOTS", "FuzzRow", "controller_for", "fuzz", "fuzz_states", "singular_postures", "table"]

#: Controller families the fuzz runs, by the scenarios' names.
FAMILIES = ("exhic", "ahic", "ahic_self_motion", "adaptive")
#: Robots of the default table.
ROBOTS = ("planar_3r", "panda", "ur10")


@dataclass(frozen=True)
class FuzzRow:
    """What one controller did with the fuzz states on one robot (see the module docstring)."""

    controller: str
    robot: str
    states: int
    non_finite: int  # torques with NaN or inf
    foreign: int  # exceptions that are not HybridImpedanceError
    library_errors: int  # the library's own errors
    tau_ratio_max: float  # max_i |τ_i| / τ_max,i
    qdd_max: float  # the largest ‖q̈‖ the torque gives the free arm [rad/s²]
    softened: int  # steps that softened a joint bound
    saturated: int  # steps whose torque was clipped to τ_max
    step_time_max: float  # the slowest step [s] (with the first use of each compiled piece: numba's cache load)
    step_time_p99: float  # the 99th percentile of the step times [s]
    first_foreign: str = ""  # the first foreign exception, for the report
    mass_ratio: tuple[float, float] = (math.nan, math.nan)  # AdaptiveAHIC: min, max of m̂_b / m₀,b over the run

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _task_kind(robot: RobotModel) -> str:
    return "xy" if robot.planar else "pose"


def controller_for(family: str, robot: RobotModel) -> ExHIC | AHIC:
    """A default controller of the family for any arm: the main task on the tip (``"xy"`` for a planar
    arm, ``"pose"`` otherwise), a posture task (or null objective) at the limits' middle, defaults otherwise."""
    lo, hi = robot.joint_min, robot.joint_max
    both = np.isfinite(lo) & np.isfinite(hi)
    mid = np.zeros(robot.nv)
    mid[both] = 0.5 * (lo[both] + hi[both])
    mid = robot.configuration(mid)
    kind = _task_kind(robot)
    if family == "exhic":
        return ExHIC(robot, task=kind, null_objective="posture", posture=mid)
    classes = {"ahic": AHIC, "ahic_self_motion": AHICSelfMotion, "adaptive": AdaptiveAHIC}
    if family not in classes:
        raise InvalidParameter("controller", family, f"one of {list(FAMILIES)}")
    return classes[family](robot, T.HybridTask(robot, kind=kind), [[T.PostureTask(mid)]])


def _bounded(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """The box (nv,) the fuzz draws each joint's coordinate from: its limits, or ±π where it has none."""
    return robot.sampling_box(np.pi)


@cache
def _singular(name: str, starts: int = 12) -> tuple[np.ndarray, ...]:
    from scipy.optimize import minimize

    robot = load_robot(name)
    rows = [0, 1] if robot.planar else list(range(6))
    lo, hi = _bounded(robot)
    rng = np.random.default_rng(1)

    def sigma(q: np.ndarray) -> float:
        J = robot.state(robot.configuration(np.clip(q, lo, hi))).tip_jacobian[rows]
        return float(np.linalg.svd(J, compute_uv=False)[-1])

    found: list[np.ndarray] = []
    for _ in range(starts):
        res = minimize(sigma, rng.uniform(lo, hi), method="Powell", bounds=list(zip(lo, hi, strict=True)),
                       options={"xtol": 1e-12, "ftol": 1e-14, "maxfev": 4000})
        q = np.clip(res.x, lo, hi)
        if sigma(q) < 1e-6:
            found.append(robot.configuration(q))
    return tuple(found)


def singular_postures(robot: str) -> tuple[np.ndarray, ...]:
    """Postures (nq,) within the limits of the registered robot ``robot`` where the main task's rows lose
    rank (σ_min < 1e-6): local minima of σ_min from 12 seeded starts (cached per robot)."""
    return _singular(robot)


def fuzz_states(robot: RobotModel, count: int, seed: int = 0, singular: tuple[np.ndarray, ...] = ()
                ) -> Iterator[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]]:
    """``count`` seeded (t, q, q̇, force reading) for ``robot`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lo, hi = _bounded(robot)
    vmax = np.where(np.isfinite(robot.v_max), robot.v_max, 10.0)
    t = 0.0
    for _ in range(count):
        r = rng.random()
        q = rng.uniform(lo, hi)
        v = rng.uniform(-1.5, 1.5, robot.nv) * vmax
        if r < 0.125 and singular:
            q = singular[int(rng.integers(len(singular)))].copy()
        elif r < 0.25:
            j = int(rng.integers(robot.nv))
            up = rng.random() < 0.5
            q[j] = hi[j] - 1e-4 if up else lo[j] + 1e-4
            v[j] = (1.0 if up else -1.0) * rng.uniform(0.0, 1.5) * vmax[j]
        if not r < 0.125 or not singular:
            q = robot.configuration(q)  # the joint coordinates drawn, as a configuration (nq,)
        f: np.ndarray | None = rng.normal(0.0, 10.0, 3)
        u = rng.random()
        if u < 1 / 12:
            f[int(rng.integers(3))] = np.nan  # type: ignore[index]
        elif u < 1 / 12 + 1 / 20:
            f[int(rng.integers(3))] = np.inf * rng.choice([-1.0, 1.0])  # type: ignore[index]
        elif u < 1 / 12 + 1 / 10:
            f = None
        w = rng.random()
        t += 0.0 if w < 0.02 else 1.0 if w < 0.03 else float(rng.uniform(1e-4, 1e-2))
        yield t, q, v, f


def fuzz(robot: str, controller: str, states: int, *, seed: int = 0,
         progress: Callable[[int], None] | None = None) -> FuzzRow:
    """Run ``states`` fuzz states (:func:`fuzz_states`) through a fresh ``controller`` (:data:`FAMILIES`) on the
    registered ``robot`` and return its :class:`FuzzRow`. ``progress(i)`` is called every 100 states."""
    if isinstance(states, bool) or int(states) != states or states < 1:
        raise InvalidParameter("states", states, "an integer >= 1")
    R = load_robot(robot)
    ctrl = controller_for(controller, R)
    model, data = R.model, R.model.createData()
    lo, hi = _bounded(R)
    # warm-up: a process's first call loads the compiled kernels (≈ 0.3 s), which is not the controller's step time
    ctrl.compute(0.0, R.configuration(0.5 * (lo + hi)), np.zeros(R.nv), np.zeros(3))
    ctrl.reset()
    non_finite = foreign = library = softened = saturated = 0
    tau_ratio = qdd = 0.0
    times: list[float] = []
    first = ""
    m0 = getattr(ctrl, "a0", None)
    m0 = None if m0 is None else m0[::10]
    m_lo, m_hi = math.inf, -math.inf
    for i, (t, q, v, f) in enumerate(fuzz_states(R, int(states), seed, singular_postures(robot))):
        t0 = time.perf_counter()
        try:
            tau = ctrl.compute(t, q, v, f)
        except HybridImpedanceError:
            library += 1
            continue
        except Exception as err:
            foreign += 1
            first = first or f"{type(err).__name__}: {err}"
            continue
        finally:
            times.append(time.perf_counter() - t0)
        if not np.all(np.isfinite(tau)):
            non_finite += 1
            continue
        tau_ratio = max(tau_ratio, float(np.max(np.abs(tau) / R.tau_max)))
        qdd = max(qdd, float(np.linalg.norm(pin.aba(model, data, q, v, tau))))
        events = ctrl.last.events if ctrl.last is not None else ()
        softened += any(e.startswith("joint bounds softened") for e in events)
        saturated += any(e.startswith("torque saturated") for e in events)
        if m0 is not None:
            ratio = ctrl.estimates[: m0.size * 10 : 10] / m0  # type: ignore[attr-defined]
            m_lo, m_hi = min(m_lo, float(ratio.min())), max(m_hi, float(ratio.max()))
        if progress is not None and (i + 1) % 100 == 0:
            progress(i + 1)
    masses = (m_lo, m_hi) if m0 is not None and m_lo <= m_hi else (math.nan, math.nan)
    return FuzzRow(controller, robot, int(states), non_finite, foreign, library, tau_ratio, qdd, softened, saturated,
                   max(times), float(np.percentile(times, 99)), first, masses)


def table(rows: list[FuzzRow]) -> str:
    """The rows as a fixed-width text table."""
    head = (f"{'controller':18s} {'robot':10s} {'states':>7s} {'non-finite':>10s} {'foreign':>7s} {'lib err':>7s} "
            f"{'|τ|/τmax':>9s} {'max‖q̈‖':>10s} {'softened':>8s} {'saturated':>9s} {'p99':>9s} {'slowest':>9s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.controller:18s} {r.robot:10s} {r.states:7d} {r.non_finite:10d} {r.foreign:7d} "
                     f"{r.library_errors:7d} {r.tau_ratio_max:9.4f} {r.qdd_max:10.3g} {r.softened:8d} "
                     f"{r.saturated:9d} {1e3 * r.step_time_p99:7.2f}ms {1e3 * r.step_time_max:7.2f}ms")
        if r.first_foreign:
            lines.append(f"    first foreign exception: {r.first_foreign}")
        if math.isfinite(r.mass_ratio[0]):
            lines.append(f"    estimated masses over the run: {r.mass_ratio[0]:.3f}–{r.mass_ratio[1]:.3f} × nominal")
    return "\n".join(lines)


