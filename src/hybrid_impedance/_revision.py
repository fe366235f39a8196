"""One counter of configuration changes, for the caches of the compiled steps.

A compiled step gathers its constant arguments (gains, limits, solver settings, targets
already taken) once and reuses them while :func:`revision` stays: assigning a public
attribute of a :class:`Revisioned` object (tasks, stacks, solvers, robot models) or calling
:func:`bump` (a method that changes what those arguments are made of) moves it on. Arrays
changed in place are read in place by the steps, never copied into their caches.
"""

from __future__ import annotations

__all__ = ["Revisioned", "bump", "revision"]

_counter = [0]


def revision() -> int:
    """The number of configuration changes so far in this process."""
    return _counter[0]


def bump() -> None:
    """Record a configuration change that is not a public attribute assignment."""
    _counter[0] += 1


class Revisioned:
    """Mixin: assigning an attribute whose name does not start with ``_`` calls :func:`bump`."""

    __slots__ = ()

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        if name[0] != "_":
            _counter[0] += 1
