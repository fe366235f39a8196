r"""The task interface: a coordinate z(q), its Jacobian and drift, a target, an activation rule.

A task contributes rows to one level of the prioritised stack
(docs/theory.md §5.3, §9): at the acceleration level
:math:`J_c \ddot q \approx \ddot z_t - \dot J_c \dot q`, at the velocity level
:math:`J_c \dot q \approx \dot z_r`.

To write a task, subclass :class:`Task` and implement :meth:`Task.kinematics`
and :meth:`Task.target` (and optionally :meth:`Task.active`)::

    class Height(hi.tasks.Task):
        def kinematics(self, state, t):
            p = state.tip_position
            J = state.tip_jacobian[2:3]
            return hi.tasks.TaskKinematics(z=p[2:3], J=J, drift=state.tip_drift[2:3], zdot=J @ state.v)

        def target(self, kin, t, forces):
            return 25.0 * (0.4 - kin.z) - 10.0 * kin.zdot   # a PD pull to z = 0.4 m
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._revision import Revisioned
from ..errors import DimensionError
from ..model import RobotState

__all__ = ["Task", "TaskContext", "TaskKinematics", "TaskRows"]


@dataclass(frozen=True)
class TaskKinematics:
    r"""Coordinate of a task at one state.

    Attributes:
        z: coordinate value (p,) (a gradient objective reports its scalar value).
        J: (p, nv) rows of the task, ż = J q̇ plus any explicit time dependence.
        drift: (p,) :math:`\dot J \dot q` (plus any term from moving geometry).
        zdot: (p,) coordinate velocity.
        force_jacobian: (3, nv) Jacobian of the task's contact point, for the
            feed-forward Jᵀ F of a force-controlled task (``None`` otherwise).
        extras: anything the target needs (normals, closest points, ...).
    """

    z: np.ndarray
    J: np.ndarray
    drift: np.ndarray
    zdot: np.ndarray
    force_jacobian: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskContext:
    """What a task sees at one control step: time, state and force readings (k, 3) [N]."""

    t: float
    state: RobotState
    forces: np.ndarray


@dataclass(frozen=True)
class TaskRows:
    r"""Rows a task contributes to its level.

    Attributes:
        name: the task's name. A: (p, nv) = J. b: (p,) = z̈_t − J̇ q̇ (acceleration level).
        weights: (p,) row weights > 0. kin: the :class:`TaskKinematics`. target: (p,) z̈_t.
        force: (3,) force the task's point exerts (world) for the Jᵀ F feed-forward, or None.
    """

    name: str
    A: np.ndarray
    b: np.ndarray
    weights: np.ndarray
    kin: TaskKinematics
    target: np.ndarray
    force: np.ndarray | None = None


_new = object.__new__


def trusted_kinematics(z, J, drift, zdot, force_jacobian=None, extras=None) -> TaskKinematics:
    """A :class:`TaskKinematics` built without the frozen dataclass's ``__init__`` (the same
    object, several times cheaper: the controllers' hot path builds a few per step).

    For controllers and tasks that pass fields of the right shapes (z (m,), J (m, n), drift (m,),
    zdot (m,)); nothing is checked. Use ``TaskKinematics(...)`` everywhere else."""
    k = _new(TaskKinematics)
    d = k.__dict__
    d["z"] = z
    d["J"] = J
    d["drift"] = drift
    d["zdot"] = zdot
    d["force_jacobian"] = force_jacobian
    d["extras"] = {} if extras is None else extras
    return k


def trusted_context(t, state, forces) -> TaskContext:
    """A :class:`TaskContext` built without the frozen dataclass's ``__init__`` (see :func:`trusted_kinematics`)."""
    c = _new(TaskContext)
    d = c.__dict__
    d["t"] = t
    d["state"] = state
    d["forces"] = forces
    return c


def trusted_rows(name, A, b, weights, kin, target, force) -> TaskRows:
    """A :class:`TaskRows` built without the frozen dataclass's ``__init__`` (see :func:`trusted_kinematics`)."""
    r = _new(TaskRows)
    d = r.__dict__
    d["name"] = name
    d["A"] = A
    d["b"] = b
    d["weights"] = weights
    d["kin"] = kin
    d["target"] = target
    d["force"] = force
    return r


class Task(Revisioned):
    """Base class of every task. Subclasses implement :meth:`kinematics` and :meth:`target`.

    Args:
        name: label used in logs and QP results.
        weight: row weight inside its level (> 0).
    """

    def __init__(self, name: str | None = None, *, weight: float = 1.0):
        self.name = name or type(self).__name__
        self.weight = float(weight)

    # -- to implement ------------------------------------------------------

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        """Coordinate, Jacobian, drift and velocity at the current state."""
        raise NotImplementedError

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        """(p,) target acceleration z̈_t."""
        raise NotImplementedError

    def active(self, kin: TaskKinematics, t: float) -> bool:
        """Whether the task contributes rows now (default: always)."""
        return True

    def force(self, kin: TaskKinematics, forces: np.ndarray) -> np.ndarray | None:
        """(3,) measured force at the task's contact point for the Jᵀ F feed-forward (default: none)."""
        return None

    def report(self, kin: TaskKinematics) -> np.ndarray:
        """What the controller logs of this task as ``task:<name>`` (a fixed size from step to step): z."""
        return kin.z

    def reset(self) -> None:
        """Clear any internal state (targets, activation memory)."""

    # -- used by the stack -------------------------------------------------

    def rows(self, ctx: TaskContext) -> TaskRows | None:
        """The task's rows at this step, or ``None`` when inactive."""
        return self.rows_from(self.kinematics(ctx.state, ctx.t), ctx)

    def rows_from(self, kin: TaskKinematics, ctx: TaskContext) -> TaskRows | None:
        """Rows from already computed kinematics (``None`` when inactive)."""
        nv = ctx.state.robot.nv
        if kin.J.ndim != 2 or kin.J.shape[1] != nv or kin.J.shape[0] != np.size(kin.drift):
            raise DimensionError(f"task {self.name!r} Jacobian", (np.size(kin.drift), nv), kin.J.shape)
        if not self.active(kin, ctx.t):
            return None
        zdd = np.asarray(self.target(kin, ctx.t, ctx.forces), dtype=float).reshape(-1)
        if zdd.shape != (kin.J.shape[0],):
            raise DimensionError(f"task {self.name!r} target", (kin.J.shape[0],), zdd.shape)
        return TaskRows(
            name=self.name, A=kin.J, b=zdd - kin.drift, weights=np.full(kin.J.shape[0], self.weight), kin=kin,
            target=zdd, force=self.force(kin, ctx.forces),
        )

    # -- the controllers' hot path ------------------------------------------

    #: Set by the library's own tasks whose kinematics and targets have the right shapes by
    #: construction (exact class, not subclasses): their rows skip the shape checks.
    _trusted_types: frozenset[type] = frozenset()

    def _kinematics_chol(self, state: RobotState, t: float, L: np.ndarray) -> TaskKinematics:
        """:meth:`kinematics` given the lower Cholesky factor L of H (`linalg.cholesky`); the
        gradient tasks use it instead of ``state.H_cho``, the others ignore it."""
        return self.kinematics(state, t)

    def _rows_fast(self, kin: TaskKinematics, ctx: TaskContext, target: bool = True) -> TaskRows | None:
        """:meth:`rows_from` for the controllers: without the shape checks for trusted tasks.
        ``target=False``: a trusted task's rows without its target (``b`` and ``target`` ``None``:
        for controllers that set their own, as the self-motion ones do)."""
        if type(self) not in Task._trusted_types:
            return self.rows_from(kin, ctx)
        if not self.active(kin, ctx.t):
            return None
        if not target:
            m = kin.J.shape[0]
            return trusted_rows(self.name, kin.J, None, self._weights(m), kin, None, self.force(kin, ctx.forces))
        zdd = self.target(kin, ctx.t, ctx.forces)
        return trusted_rows(self.name, kin.J, zdd - kin.drift, self._weights(zdd.shape[0]), kin, zdd,
                          self.force(kin, ctx.forces))

    def _weights(self, m: int) -> np.ndarray:
        """(m,) row weights, the same read-only array between steps while m and the weight stay."""
        w = self.__dict__.get("_weight_row")
        if w is None or w.shape[0] != m or (m and w[0] != self.weight):
            w = np.full(m, self.weight)
            w.flags.writeable = False
            self.__dict__["_weight_row"] = w
        return w

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"
