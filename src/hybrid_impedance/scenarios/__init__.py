"""The reference scenarios: named, reproducible simulations with pass criteria.

``build(name, ...)`` returns an inspectable :class:`Scenario`; ``run(name, ...)``
simulates it and evaluates its criteria on the log (:class:`ScenarioResult`).
"""

from .core import (
    Criterion,
    Scenario,
    ScenarioResult,
    build,
    describe,
    keywords,
    names,
    register,
    resolve_friction,
    run,
    with_friction,
)

__all__ = ["Criterion", "Scenario", "ScenarioResult", "build", "describe", "keywords", "names", "register",
           "resolve_friction", "run", "with_friction"]
