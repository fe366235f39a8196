"""Scenario machinery: definition, pass criteria, registry, build and run."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import json_safe
from ..errors import ScenarioNotFound
from ..model import RobotModel
from ..sim import ContactPoint, ForceSensor, Log, Simulator, Surface

__all__ = [
    "Criterion",
    "Scenario",
    "ScenarioResult",
    "build",
    "describe",
    "names",
    "register",
    "resolve_friction",
    "run",
    "with_friction",
]


@dataclass(frozen=True)
class Criterion:
    """One pass criterion evaluated on a log: ``value`` compared with ``limit``.

    Attributes:
        name: short identifier (JSON key); description: what is measured.
        value: the measured number; limit: the bound; op: one of ``<= >= < > ==``
            (a limit of ``inf`` with ``<=`` marks a value that is only reported; JSON writes it ``null``).
        unit: unit of value and limit.
    """

    name: str
    value: float
    limit: float
    op: str = "<="
    unit: str = ""
    description: str = ""

    @property
    def passed(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return {
            "<=": self.value <= self.limit,
            ">=": self.value >= self.limit,
            "<": self.value < self.limit,
            ">": self.value > self.limit,
            "==": self.value == self.limit,
        }[self.op]

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "limit": self.limit, "op": self.op, "unit": self.unit,
                "passed": self.passed, "description": self.description}


@dataclass
class Scenario:
    """A reproducible simulation: robot, controller, surfaces, start, duration, criteria.

    ``evaluate(log, scenario, comparison_logs)`` returns the criteria; the
    comparison logs come from ``comparisons`` (label → builder of the
    comparison run, e.g. κ = 0). ``plot(result, path)`` draws the figure.
    """

    name: str
    robot: RobotModel
    controller: Any
    q0: np.ndarray
    duration: float
    contacts: list[Surface] = field(default_factory=list)
    obstacles: list[Any] = field(default_factory=list)  # Sphere surfaces or hi.Obstacle (not physical: views)
    collisions: Any = None  # a hi.CollisionModel: the simulator logs its clearance series
    contact_points: list[ContactPoint] | None = None
    dt: float = 1e-3
    control_rate: float = 500.0
    sensor: ForceSensor | None = None
    v0: np.ndarray | None = None
    description: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    evaluate: Callable[[Log, Scenario, dict[str, Log]], list[Criterion]] | None = None
    plot: Callable[[ScenarioResult, Path], None] | None = None
    comparisons: dict[str, Callable[[], Scenario]] = field(default_factory=dict)

    def simulator(self) -> Simulator:
        return Simulator(
            self.robot, self.contacts, dt=self.dt, control_rate=self.control_rate,
            contact_points=self.contact_points, sensor=self.sensor, obstacles=self.obstacles,
            collisions=self.collisions,
        )


@dataclass
class ScenarioResult:
    """Outcome of :func:`run`: the log, the criteria and their verdict."""

    name: str
    scenario: Scenario
    log: Log
    criteria: list[Criterion]
    comparison_logs: dict[str, Log] = field(default_factory=dict)

    @property
    def robot(self) -> RobotModel:
        return self.scenario.robot

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.criteria)

    @property
    def metrics(self) -> dict[str, float]:
        return {c.name: c.value for c in self.criteria}

    def summary(self) -> str:
        """One-screen text summary: each criterion, measured value, limit, verdict."""
        lines = [f"scenario {self.name} on {self.robot.name} — {self.scenario.description}".rstrip(" —")]
        width = max([len(c.name) for c in self.criteria] + [8])
        for c in self.criteria:
            mark = "PASS" if c.passed else "FAIL"
            lines.append(f"  [{mark}] {c.name:<{width}}  {c.value:.6g} {c.unit} ({c.op} {c.limit:.6g})"
                         + (f"  {c.description}" if c.description else ""))
        wall = self.log.meta.get("wall_time")
        extra = f", wall {wall:.2f} s" if wall else ""
        lines.append(f"  {'PASSED' if self.passed else 'FAILED'} ({len(self.log)} control steps{extra})")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """The criteria summary as strict-JSON data (what ``run --json`` writes): the verdict, each
        criterion's value, limit, op, unit and verdict, the parameters, the wall time. A non-finite
        number is ``None``: a criterion without a bound (limit ``inf``) has ``"limit": None``, a value
        the run could not measure (NaN) ``"value": None``."""
        return json_safe({
            "scenario": self.name,
            "robot": self.robot.name,
            "passed": self.passed,
            "criteria": {c.name: c.as_dict() for c in self.criteria},
            "params": _plain(self.scenario.params),
            "wall_time": self.log.meta.get("wall_time"),
            "duration": self.scenario.duration,
        })


@dataclass(frozen=True)
class _Entry:
    builder: Callable[..., Scenario]
    family: str
    description: str


_REGISTRY: dict[str, _Entry] = {}


def register(
    name: str, *, family: str, description: str
) -> Callable[[Callable[..., Scenario]], Callable[..., Scenario]]:
    """Decorator registering a scenario builder ``f(robot=None, q0=None, controller=None, **kw)``."""

    def deco(fn: Callable[..., Scenario]) -> Callable[..., Scenario]:
        _REGISTRY[name] = _Entry(fn, family, description)
        return fn

    return deco


def names() -> list[str]:
    """Names of the registered scenarios, in registration order."""
    _load_all()
    return list(_REGISTRY)


def describe() -> list[tuple[str, str, str]]:
    """(name, family, description) of every scenario."""
    _load_all()
    return [(n, e.family, e.description) for n, e in _REGISTRY.items()]


def keywords(name: str) -> list[str]:
    """The keyword overrides the builder of scenario ``name`` takes (``build(name, **overrides)``), sorted.

    Raises:
        ScenarioNotFound: unknown name (the message lists the scenarios).
    """
    import inspect

    sig = inspect.signature(_entry(name).builder)
    return sorted(n for n, p in sig.parameters.items() if p.kind is p.KEYWORD_ONLY)


def _entry(name: str) -> _Entry:
    _load_all()
    if name not in _REGISTRY:
        raise ScenarioNotFound(name, list(_REGISTRY))
    return _REGISTRY[name]


def build(name: str, robot: RobotModel | str | None = None, q0: object = None, controller: Any = None,
          **overrides: Any) -> Scenario:
    """Build the scenario ``name`` with optional overrides of its defaults.

    Raises:
        ScenarioNotFound: unknown name (the message lists the scenarios).
    """
    return _entry(name).builder(robot=robot, q0=q0, controller=controller, **overrides)


def with_friction(sc: Scenario, friction: float) -> Scenario:
    """``sc`` with every contact surface's Coulomb coefficient μ set to ``friction`` (its comparison runs too;
    recorded as ``params["friction"]``) and a physics step that resolves it (:func:`resolve_friction`, which
    :func:`run` applies to every scenario). Returns ``sc``, changed in place.

    Raises:
        InvalidParameter: ``friction`` not a finite number ≥ 0.
    """
    from dataclasses import replace

    from ..errors import InvalidParameter

    mu = float(friction)
    if not (math.isfinite(mu) and mu >= 0.0):
        raise InvalidParameter("friction", friction, "a finite Coulomb coefficient >= 0")
    sc.contacts = [replace(s, friction=mu) for s in sc.contacts]
    sc.comparisons = {k: (lambda f=f: with_friction(f(), mu)) for k, f in sc.comparisons.items()}
    sc.params = {**sc.params, "friction": mu}
    resolve_friction(sc)
    return sc


#: The push [N] :func:`resolve_friction` sizes the step for, per newton of the scenario's ``params["force"]``.
FRICTION_FORCE_MARGIN = 2.0


def resolve_friction(sc: Scenario) -> Scenario:
    r"""Shorten ``sc.dt`` (an integer number of physics steps per control period) so that the simulator resolves
    the friction of its contacts (docs/theory.md §8.5, :func:`~hybrid_impedance.sim.simulator.friction_step_bound`)
    for a push of :data:`FRICTION_FORCE_MARGIN` × ``params["force"]`` (10 N when the scenario names none) at q₀;
    recorded as ``params["dt"]``. Without friction, or with ``params["dt"]`` already set (a step chosen before,
    e.g. a study's ``dt`` knob), nothing changes. Returns ``sc``, changed in place."""
    if "dt" in sc.params or not any(s.friction > 0.0 for s in sc.contacts):
        return sc
    f_n = FRICTION_FORCE_MARGIN * float(sc.params.get("force", 10.0))
    dt_max = min((e.dt_max for e in sc.simulator().stable_steps(sc.q0, normal_force=f_n)), default=math.inf)
    if sc.dt > dt_max:
        period = 1.0 / sc.control_rate
        sc.dt = period / math.ceil(period / dt_max)
    sc.params = {**sc.params, "dt": sc.dt}
    return sc


def run(name: str | Scenario, robot: RobotModel | str | None = None, controller: Any = None, *,
        progress: bool | None = None, log_path: str | Path | None = None, comparisons: bool = True,
        callback: Callable[[float, np.ndarray, np.ndarray], None] | None = None,
        **overrides: Any) -> ScenarioResult:
    """Build (if given a name), simulate and evaluate a scenario.

    Args:
        comparisons: also run the comparison runs the scenario names (e.g. κ = 0),
            which some criteria need.

    A scenario with friction runs at the physics step that resolves it (:func:`resolve_friction`).
        callback: ``callback(t, q, v)`` at every control instant of the main run (live views).
    """
    sc = name if isinstance(name, Scenario) else build(name, robot=robot, controller=controller, **overrides)
    resolve_friction(sc)
    meta = {"scenario": sc.name, "params": _plain(sc.params)}
    log = sc.simulator().run(sc.controller, sc.q0, sc.v0, duration=sc.duration, progress=progress,
                             log_path=log_path, meta=meta, callback=callback)
    return evaluate_run(sc, log, progress=progress, comparisons=comparisons)


def evaluate_run(sc: Scenario, log: Log, *, progress: bool | None = None, comparisons: bool = True) -> ScenarioResult:
    """Run the scenario's comparison runs (if any) and evaluate its criteria on ``log``."""
    others: dict[str, Log] = {}
    if comparisons:
        for label, make in sc.comparisons.items():
            other = resolve_friction(make())
            others[label] = other.simulator().run(other.controller, other.q0, other.v0, duration=other.duration,
                                                  progress=progress, meta={"scenario": f"{sc.name}:{label}"})
    criteria = sc.evaluate(log, sc, others) if sc.evaluate else []
    return ScenarioResult(sc.name, sc, log, criteria, others)


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


_LOADED = False


def _load_all() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from . import basic, faults, seed000, seed001, spatial  # noqa: F401


def steady(log: Log, after: float) -> np.ndarray:
    """Boolean mask of the samples with t ≥ ``after`` [s]."""
    return log.t >= after - 1e-9


def resolve_robot(robot: RobotModel | str | None, default: str) -> RobotModel:
    from ..model import load_robot

    if robot is None:
        return load_robot(default)
    if isinstance(robot, str):
        return load_robot(robot)
    return robot


def steady_max(values: np.ndarray) -> float:
    """Largest value, NaN (a failed criterion) when the run was too short to have any sample."""
    return float(np.max(values)) if np.size(values) else float("nan")


def steady_rms(values: np.ndarray) -> float:
    """Root mean square, NaN when there is no sample."""
    return float(np.sqrt(np.mean(np.square(values)))) if np.size(values) else float("nan")


def choose_controller(controller: Any, options: dict[str, Callable[[], Any]], default: str) -> Any:
    """A controller instance as given, or built from its name among ``options``.

    Raises:
        InvalidParameter: unknown name (the message lists the choices).
    """
    from ..errors import InvalidParameter

    if controller is None:
        controller = default
    if isinstance(controller, str):
        if controller not in options:
            raise InvalidParameter("controller", controller, f"one of {sorted(options)}")
        return options[controller]()
    return controller


def as_q0(robot: RobotModel, q0: object, default: Sequence[float] | np.ndarray) -> np.ndarray:
    return robot.check_configuration(default if q0 is None else q0, "q0")
