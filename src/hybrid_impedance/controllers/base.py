r"""The controller protocol every controller follows, and shared input handling.

``tau = controller.compute(t, q, v, f_meas)`` with ``f_meas`` the force the
robot exerts on the environment at each contact point, world frame [N],
shape (k, 3) in the simulator's contact-point order (tip first) or (3,) when
the tip is the only contact. ``controller.last`` holds the diagnostics of the
last step as a :class:`ControlStep`; ``controller.reset()`` clears internal state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numba import njit

from .._validation import finite_matrix, finite_vector, state_vectors
from ..errors import DimensionError, NonFiniteError
from ..model import RobotModel, RobotState, Workspace

__all__ = ["ControlStep", "Controller", "ControllerBase", "DiagnosticsLayout", "Safety", "as_force_array"]

_F64 = np.dtype(np.float64)


class DiagnosticsLayout:
    """Where the named diagnostics of a *packed* :class:`ControlStep` lie in its value vector.

    A packed step holds one fresh float vector (``size``,) per step instead of two dicts: the
    simulator logs it in one row write, and the dicts are made only when ``errors`` or ``extras``
    is read. Items are (key, start, shape, kind): ``kind`` ``"array"`` (a view of
    ``values[start : start + prod(shape)]`` in ``shape``) or ``"float"`` (``float(values[start])``,
    shape ()); ``objects(values, *lazy)``, if given, returns the non-numeric extras (not logged) in
    the order of the ``"object"`` items (start and shape unused). ``template`` (``size``,) holds
    the constant entries: a step's vector starts as its copy (:meth:`new_values`).

    Every layout has the extras item ``safe_mode`` (``"float"``), which
    :meth:`ControllerBase.compute` sets (docs/theory.md §11, "Packed diagnostics").
    """

    __slots__ = ("errors", "extras", "objects", "safe_mode", "size", "template")

    def __init__(self, errors, extras, template: np.ndarray, objects: Any = None) -> None:
        self.errors = tuple(errors)
        self.extras = tuple(extras)
        self.template = np.asarray(template, dtype=float)
        self.size = self.template.shape[0]
        self.objects = objects
        starts = [start for key, start, _, kind in self.extras if key == "safe_mode" and kind == "float"]
        if len(starts) != 1:
            raise ValueError("a DiagnosticsLayout needs one 'safe_mode' float item in its extras")
        self.safe_mode = starts[0]
        for key, start, shape, kind in (*self.errors, *self.extras):
            if kind == "object":
                continue
            size = int(np.prod(shape, dtype=np.int64))
            if kind not in ("array", "float") or (kind == "float" and shape != ()) or not (
                    0 <= start and start + size <= self.size):
                raise ValueError(f"bad layout item {key!r}: start {start}, shape {shape}, kind {kind!r}")

    def new_values(self) -> np.ndarray:
        """A fresh value vector (``size``,) holding the template's constants."""
        return self.template.copy()

    def unpack(self, values: np.ndarray, lazy: tuple) -> tuple[dict[str, Any], dict[str, Any]]:
        """(errors, extras) dicts of a step's ``values`` (views of it for the arrays)."""
        errors = {key: _item(values, start, shape, kind) for key, start, shape, kind in self.errors}
        objects = iter(self.objects(values, *lazy)) if self.objects is not None else iter(())
        extras = {key: next(objects) if kind == "object" else _item(values, start, shape, kind)
                  for key, start, shape, kind in self.extras}
        return errors, extras


def _item(values: np.ndarray, start: int, shape: tuple, kind: str) -> Any:
    if kind == "float":
        return float(values[start])
    size = int(np.prod(shape, dtype=np.int64))
    return values[start : start + size].reshape(shape)


class ControlStep:
    """Diagnostics of one control step.

    Attributes:
        t: time [s]; tau: (nv,) torque [Nm].
        errors: named task errors (arrays), logged by the simulator.
        force_desired: (k, 3) desired forces (world) [N] or ``None``.
        extras: other named diagnostics (QP status per level, estimates, ...).
        events: human-readable events of this step (mode switches, faults).

    The library's compiled steps make *packed* steps (:meth:`packed`): their ``errors`` and
    ``extras`` are made from one value vector when first read (the simulator logs the vector
    itself). Reading or assigning either turns the step into an ordinary one: the dicts may be
    changed in place, and the simulator then logs them.
    """

    __slots__ = ("_errors", "_extras", "_lazy", "_packed", "events", "force_desired", "t", "tau")

    def __init__(self, t: float, tau: np.ndarray, errors: dict[str, np.ndarray] | None = None,
                 force_desired: np.ndarray | None = None, extras: dict[str, Any] | None = None,
                 events: tuple[str, ...] = ()) -> None:
        self.t, self.tau, self.force_desired, self.events = t, tau, force_desired, events
        self._errors = {} if errors is None else errors
        self._extras = {} if extras is None else extras
        self._packed: tuple[DiagnosticsLayout, np.ndarray] | None = None
        self._lazy: tuple = ()

    @classmethod
    def packed(cls, t: float, tau: np.ndarray, layout: DiagnosticsLayout, values: np.ndarray,
               force_desired: np.ndarray | None = None, events: tuple[str, ...] = (), lazy: tuple = ()) -> ControlStep:
        """A packed step: ``values`` (``layout.size``,), fresh for this step (it is not copied),
        and ``lazy``, the further arguments of ``layout.objects``."""
        step = cls.__new__(cls)
        step.t, step.tau, step.force_desired, step.events = t, tau, force_desired, events
        step._errors = step._extras = None
        step._packed, step._lazy = (layout, values), lazy
        return step

    def _unpack(self) -> None:
        if self._packed is not None:
            layout, values = self._packed
            self._errors, self._extras = layout.unpack(values, self._lazy)
            self._packed, self._lazy = None, ()

    @property
    def errors(self) -> dict[str, np.ndarray]:
        self._unpack()
        return self._errors  # type: ignore[return-value]

    @errors.setter
    def errors(self, value: dict[str, np.ndarray]) -> None:
        self._unpack()
        self._errors = value

    @property
    def extras(self) -> dict[str, Any]:
        self._unpack()
        return self._extras  # type: ignore[return-value]

    @extras.setter
    def extras(self, value: dict[str, Any]) -> None:
        self._unpack()
        self._extras = value

    def __repr__(self) -> str:
        errors, extras = (self._errors, self._extras) if self._packed is None else self._packed[0].unpack(
            self._packed[1], self._lazy)  # without unpacking the step
        return (f"ControlStep(t={self.t!r}, tau={self.tau!r}, errors={errors!r}, "
                f"force_desired={self.force_desired!r}, extras={extras!r}, events={self.events!r})")


@runtime_checkable
class Controller(Protocol):
    """What a simulator needs from a controller."""

    def compute(self, t: float, q: np.ndarray, v: np.ndarray, f_meas: np.ndarray | None) -> np.ndarray: ...

    def reset(self) -> None: ...

    @property
    def last(self) -> ControlStep | None: ...


def as_force_array(f_meas: object, k: int | None = None) -> np.ndarray:
    """Return force readings as a (k, 3) array; a (3,) array means the tip only.

    NaN entries are kept (a dropped sensor sample); the controller decides what to do.
    """
    if f_meas is None:
        return np.zeros((k or 1, 3))
    arr = np.asarray(f_meas, dtype=float)
    if arr.ndim == 1:
        if arr.shape[0] == 2:  # planar arms may pass (fx, fy)
            arr = np.array([arr[0], arr[1], 0.0])
        if arr.shape != (3,):
            raise DimensionError("f_meas", "(3,) or (k, 3)", arr.shape)
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3 or (k is not None and arr.shape[0] < k):
        raise DimensionError("f_meas", f"({k if k is not None else 'k'}, 3)", arr.shape)
    return arr


@dataclass(frozen=True)
class Safety:
    r"""Run-time protection every controller applies around its law (docs/theory.md §10).

    Attributes:
        force_hold: how long [s] the last valid force reading is held when a reading is
            NaN, infinite or missing; after that the controller enters **safe mode**
            (τ = g(q) − D_safe q̇: gravity compensation plus joint damping) until a valid
            reading arrives. The law never sees an invalid reading.
        safe_damping: D_safe [N·m·s/rad] of safe mode.
        saturate: clip τ to ±τ_max of the model (URDF limits); on by default (a drive such as
            Franka's rejects a command beyond its limits and stops the arm). Each step that clips
            is an event in ``controller.last.events`` (and the simulator's log) naming the
            joints, the law's torque and the limit (a clip below 1e-9 τ_max, a solver's rounding at an
            active torque bound, is applied without one). ``False`` passes the law's torque through.
        rate_limit: largest torque change per second [N·m/s] (the Franka interface allows
            1000 N·m/s, i.e. 1 N·m/ms); ``None``: no limit.
        tare: for t < ``tare`` [s] the mean of the valid readings is taken as the sensor's
            bias and subtracted from every reading afterwards (the usual zeroing of a
            force/torque sensor in free space: use it only when the run starts out of contact).

    A law that fails numerically (``LinAlgError``, a non-finite torque) also falls back
    to safe mode for that step; the event is in ``controller.last.events``.
    """

    force_hold: float = 0.05
    safe_damping: float = 5.0
    saturate: bool = True
    rate_limit: float | None = None
    tare: float = 0.0

    def __post_init__(self) -> None:
        from .._validation import positive

        positive("tare", self.tare, allow_zero=True)
        positive("force_hold", self.force_hold, allow_zero=True)
        positive("safe_damping", self.safe_damping, allow_zero=True)
        if self.rate_limit is not None:
            positive("rate_limit", self.rate_limit)


#: A clip of less than this (relative to τ_max) is a solver's rounding at an active torque bound: applied,
#: not reported.
SATURATION_REPORT_TOL = 1e-9


@njit(cache=True, nogil=True)
def clip_symmetric(x: np.ndarray, limit: np.ndarray, tol: float, out: np.ndarray) -> int:
    """out (n,) ← x (n,) clipped into [−limit, limit] (n,) (out may be x); returns how many entries it moved
    by more than ``tol``·limit (compiled: one pass, no temporaries)."""
    count = 0
    for i in range(x.shape[0]):
        xi = x[i]
        if xi > limit[i]:
            if xi > limit[i] * (1.0 + tol):
                count += 1
            xi = limit[i]
        elif xi < -limit[i]:
            if xi < -limit[i] * (1.0 + tol):
                count += 1
            xi = -limit[i]
        out[i] = xi
    return count


class ControllerBase:
    """Shared plumbing: robot, own workspace, input checks, force-fault handling, safety, ``last``.

    Subclasses implement ``_compute(t, q, v, forces) -> tau`` (and set ``self._last``);
    :meth:`compute` validates the inputs, cleans the force readings, applies :class:`Safety`
    and guarantees a finite torque.
    """

    #: Whether the law reads the force sensor (baselines do not: no safe mode on sensor loss).
    uses_force = True

    def __init__(self, robot: RobotModel, *, safety: Safety | None = None) -> None:
        if not isinstance(robot, RobotModel):
            raise TypeError(f"robot must be a RobotModel (from hi.load_robot), got {type(robot).__name__}")
        self.robot = robot
        self.workspace = Workspace(robot)
        self.safety = safety or Safety()
        self._last: ControlStep | None = None
        self._reset_safety()

    @property
    def last(self) -> ControlStep | None:
        """Diagnostics of the last call to :meth:`compute` (``None`` before the first)."""
        return self._last

    def reset(self) -> None:
        """Clear internal state."""
        self._last = None
        self._reset_safety()

    def _reset_safety(self) -> None:
        self._valid_forces: np.ndarray | None = None
        self._valid_time: float | None = None
        self._tau_prev: np.ndarray | None = None
        self._t_prev_cmd: float | None = None
        self._bias_sum: np.ndarray | None = None
        self._bias_count = 0
        self.safe_mode = False

    @property
    def force_bias(self) -> np.ndarray | None:
        """The tared sensor bias (k, 3) [N], or ``None`` (see :attr:`Safety.tare`)."""
        return None if self._bias_sum is None else self._bias_sum / max(self._bias_count, 1)

    def _state(self, q: object, v: object) -> RobotState:
        return RobotState(self.robot, q, v, workspace=self.workspace, _checked=True)

    # -- the public step ----------------------------------------------------

    def compute(self, t: float, q: np.ndarray, v: np.ndarray, f_meas: np.ndarray | None = None) -> np.ndarray:
        """Joint torques (nv,) [N·m] at time t [s] from q (nq,), v (nv,) and the force readings.

        Raises:
            DimensionError, NonFiniteError: bad t, q or v (force readings are never an error:
                invalid ones are held, then trigger safe mode — see :class:`Safety`).
        """
        t = float(t)
        if not math.isfinite(t):
            raise NonFiniteError("t", str(t))
        qv, vv = state_vectors(q, v, self.robot.nq, self.robot.nv)
        return self._compute_checked(t, qv, vv, f_meas)

    def _compute_checked(self, t: float, qv: np.ndarray, vv: np.ndarray, f_meas: object) -> np.ndarray:
        """:meth:`compute` on checked inputs: t a finite float, qv (nq,) and vv (nv,) finite float64
        arrays the controller may keep (the simulator's copies of its state). Returns τ (nv,) float64."""
        events: list[str] = []
        forces, fault = self._clean(t, f_meas, events)
        tau = None
        prev = self._last
        if not fault:
            try:
                tau = self._compute(t, qv, vv, forces)
                if type(tau) is not np.ndarray or tau.dtype is not _F64:
                    tau = np.asarray(tau, dtype=float)
                if tau.shape != (self.robot.nv,) or not finite_vector(tau):
                    events.append(f"non-finite torque from the law at t = {t:.4f} s: safe mode for this step")
                    tau = None
            except (np.linalg.LinAlgError, NonFiniteError, FloatingPointError) as err:
                # the inputs were finite (checked above): a non-finite value inside the law is a numerical failure
                events.append(f"numerical failure at t = {t:.4f} s ({err}): safe mode for this step")
                tau = None
        if tau is None:
            tau = self._safe_torque(qv, vv)
            if self._last is None or self._last.t != t:
                self._last = ControlStep(t=t, tau=tau, extras={"safe_mode": 1.0})
        tau = self._limit(t, tau, events)
        self.safe_mode = fault
        last = self._last
        safe = 1.0 if (fault or (events and "safe mode" in " ".join(events))) else 0.0
        packed = None if last is prev or last is None else getattr(last, "_packed", None)
        if packed is not None:  # this step's packed record: completed in place
            packed[1][packed[0].safe_mode] = safe
            last.t, last.tau = t, tau
            if events:
                last.events = last.events + tuple(events)
            return tau
        # this step's own record (fresh from _compute): completed in place; a kept one: copied
        extras = {} if last is None else last.extras if last is not prev and type(last.extras) is dict else dict(
            last.extras)
        extras["safe_mode"] = safe
        if last is None or last is prev:  # no record of this step yet: a new one, from the last
            last = ControlStep(t=t, tau=tau) if last is None else ControlStep(
                t=t, tau=tau, errors=last.errors, force_desired=last.force_desired, events=last.events)
            self._last = last
        last.t, last.tau, last.extras = t, tau, extras  # this step's record, completed in place
        if events:
            last.events = last.events + tuple(events)
        return tau

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _clean(self, t: float, f_meas: object, events: list[str]) -> tuple[np.ndarray, bool]:
        """(forces (k, 3) with invalid rows replaced by the last valid ones, safe-mode flag)."""
        if type(f_meas) is np.ndarray and f_meas.dtype is _F64 and f_meas.ndim == 2 and f_meas.shape[1] == 3:
            F = f_meas.copy()  # the simulator's (k, 3) readings
        elif f_meas is None:
            F = np.full((1, 3), np.nan) if self.uses_force else np.zeros((1, 3))
        else:
            F = np.array(f_meas, dtype=float, ndmin=2)  # a copy; (1, 3) for a (3,) reading
            if F.ndim != 2 or F.shape[1] != 3:
                F = as_force_array(f_meas).copy()  # planar (2,) readings; wrong shapes raise
        if self.safety.tare <= 0 and finite_matrix(F):  # the usual case: valid readings, no tare
            self._valid_forces, self._valid_time = F, t
            if self.safe_mode:
                events.append(f"force readings valid again at t = {t:.4f} s: leaving safe mode")
            return F, False
        bad = ~np.all(np.isfinite(F), axis=1)
        if self.safety.tare > 0 and f_meas is not None:
            if t < self.safety.tare and not bad.any():
                self._bias_sum = F.copy() if self._bias_sum is None else self._bias_sum + F
                self._bias_count += 1
            bias = self.force_bias
            if bias is not None and bias.shape == F.shape:
                F = F - bias
        if not bad.any():
            self._valid_forces, self._valid_time = F.copy(), t
            if self.safe_mode:
                events.append(f"force readings valid again at t = {t:.4f} s: leaving safe mode")
            return F, False
        if not self.uses_force:
            F[bad] = 0.0
            return F, False
        held = self._valid_forces
        if held is not None and held.shape == F.shape and t - float(self._valid_time) <= self.safety.force_hold:
            F[bad] = held[bad]
            events.append(f"invalid force reading at t = {t:.4f} s: holding the last valid one")
            return F, False
        if held is None and f_meas is None:
            # no sensor at all: the law runs with zero force (free motion)
            return np.zeros((1, 3)), False
        if not self.safe_mode:
            events.append(f"no valid force reading for more than {self.safety.force_hold:g} s at t = {t:.4f} s: "
                          "safe mode (gravity compensation + joint damping)")
        F[bad] = 0.0
        return F, True

    def _safe_torque(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        st = self._state(q, v)
        return st.g - self.safety.safe_damping * st.v

    def _limit(self, t: float, tau: np.ndarray, events: list[str]) -> np.ndarray:
        s = self.safety
        out = tau
        if s.rate_limit is not None and self._tau_prev is not None and self._t_prev_cmd is not None:
            step = s.rate_limit * max(t - self._t_prev_cmd, 0.0)
            out = np.minimum(np.maximum(out, self._tau_prev - step), self._tau_prev + step)
        if s.saturate:
            law = out
            out = np.empty(law.shape[0])
            if clip_symmetric(law, self.robot.tau_max, SATURATION_REPORT_TOL, out):
                events.append(self._saturation_event(t, law, out))
        # the command the rate limit starts from (a copy when it is on: the caller may change the returned array)
        self._tau_prev, self._t_prev_cmd = (out if s.rate_limit is None else out.copy()), t
        return out

    def _saturation_event(self, t: float, tau: np.ndarray, out: np.ndarray) -> str:
        """The event of a step whose torque was clipped to ±τ_max: each clipped joint, by name, with the
        law's torque and the limit [N·m]."""
        names, lim = self.robot.joint_names, self.robot.tau_max
        hit = np.flatnonzero(np.abs(tau) > lim * (1.0 + SATURATION_REPORT_TOL))
        return (f"torque saturated at t = {t:.4f} s: " +
                ", ".join(f"{names[i]} {tau[i]:+.4g} -> {out[i]:+.4g} N·m (tau_max {lim[i]:.4g})" for i in hit))
