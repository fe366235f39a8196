r"""Augmented hybrid impedance control (AHIC), docs/theory.md §5 (Patel & Shadpey §4.3.2).

Outer loop: each task's target acceleration (the main task's CTA, the
additional tasks' own impedances). Resolution: a prioritised,
singularity-robust QP on q̈ (:class:`~hybrid_impedance.qp.PriorityQP`) with
joint position/velocity limits as acceleration bounds and torque limits as
rows. Inner loop — computed torque:

.. math::
    \tau = H\ddot q^* + C\dot q + g + J_e^T F_e + J_c^T F_{ze}.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._revision import revision
from .._validation import all_finite, positive
from ..bundle import Bundle, bundle
from ..linalg import cholesky, fit_arena, new_arena
from ..model import RobotModel, RobotState
from ..model.state import tip_dynamics, tip_terms
from ..qp import LevelResult, PriorityQP, SoftenedBound, StackSolution
from ..qp.solver import LEVEL_NOT_RUN, LEVEL_SOLVED, closed_form_solution, level_status
from ..status import FALLBACK, OK, ROWS_NEEDED
from ..tasks import (
    CompatibilityTask,
    HybridTask,
    ManipulabilityTask,
    PostureTask,
    Task,
    trusted_context,
)
from ..tasks.kernels import KIND_CODES
from ..tasks.stack import DEFAULT_LIMITS, Limits, TaskStack
from . import _ahic_kernel
from .base import ControllerBase, ControlStep, DiagnosticsLayout, Safety

#: Logged "active:<task>" flags (shared, read-only 0-d arrays).
_ONE, _ZERO = np.array(1.0), np.array(0.0)
_ONE.flags.writeable = _ZERO.flags.writeable = False

#: The additional tasks the compiled AHIC step evaluates (exact classes; docs/theory.md §11).
_COMPILED_GRADIENT_TASKS = (PostureTask, ManipulabilityTask, CompatibilityTask)
# The kernel argument in place of a missing force reading. Never written, but left writable: a
# read-only array is another numba type, and each type compiles the kernel once more.
_NO_FORCE = np.zeros(3)


@dataclass(frozen=True, eq=False)
class _CompiledPlan:
    """What the compiled AHIC step needs of one task stack, fixed while the stack's tasks are.

    ``gradient``: the additional tasks in stacking order with their kind (0: a posture,
    1: another gradient task, its gradient and value from Python); ``offs`` (K+1,) the
    levels' row offsets; ``rows`` the main task's tip rows; ``keys``: each additional
    task's ("task:<name>", "active:<name>") log keys; the rest: per-step buffers.
    """

    gradient: tuple[tuple[Task, int], ...]
    offs: np.ndarray
    rows: np.ndarray
    kind: int
    keys: tuple[tuple[str, str], ...]
    grad: np.ndarray  # (P, n + 3): q_ref or ∇w, gain, damping, weight
    gkind: np.ndarray
    stateless: bool  # no task reads a RobotState
    layout: DiagnosticsLayout | None = None  # of the packed ControlStep (:func:`_stack_layout`)
    out: np.ndarray | None = None  # (6,) int64: where the kernel writes err, ferr, gval, q̈, ε, residuals
    slots: tuple[int, int] = (0, 0)  # the solve time's and the level time share's entries
    no_rows: tuple = ()  # (G (0, n), l (0,)): no collision rows
    no_bounds: tuple = ()  # no bounded collision rows (TaskStack.certified_rows' form)


@dataclass(frozen=True, eq=False)
class _StepArgs:
    """The arguments of the compiled AHIC step that stay while the configuration does
    (:func:`~hybrid_impedance._revision.revision`), for one :class:`_CompiledPlan`.

    ``ready``: the step needs no :class:`RobotState` (posture tasks only, the main task's targets
    taken, M diagonal) and reads ``consts``, ``stack`` and ``orientation`` from here (else it
    gathers them each step); ``postures``: (row, posture array) copied into the plan's gradient
    rows each step; ``force``: a constant F_d (m,) (``None``: a callable, asked each step) and
    ``force_rows`` its logged desired forces; ``levels``: the number of levels; ``more``: a
    subclass's own constants (:meth:`AHIC._constant_args`).
    """

    revision: int
    plan: _CompiledPlan
    ready: bool
    consts: tuple | None
    stack: tuple | None
    orientation: tuple
    postures: tuple
    force: np.ndarray | None
    force_rows: np.ndarray | None
    levels: int
    more: tuple

    @classmethod
    def gather(cls, ctrl: AHIC, plan: _CompiledPlan, q: np.ndarray, v: np.ndarray) -> _StepArgs:
        rev = revision()  # (before the accessors: a change they make is seen by the next step)
        main, stack = ctrl.main, ctrl.stack
        solver = stack.solver
        params = main.kernel_params()
        ready = params is not None and plan.stateless and main.targets_ready
        consts = stack_args = None
        postures: tuple = ()
        more: tuple = ()
        if ready:
            ctrl._gradient_inputs(plan, None)  # the gains, damping and weights of plan.grad: constant until a change
            postures = tuple((i, task.posture) for i, (task, _) in enumerate(plan.gradient))
            consts = (params, plan.gkind)
            stack_args = (plan.offs, stack.metric == "H", stack.kernel_limits(q, v), solver.kernel_params())
            more = ctrl._constant_args()
        f = main.force_desired
        force = None if callable(f) else main.desired_force(0.0)
        rows = None
        if force is not None:
            rows = ctrl._force_desired_rows(0.0, 1, ())
        return cls(rev, plan, ready, consts, stack_args, main.orientation_target(), postures, force, rows,
                   len(solver.names), more)

    def gradient_rows(self) -> np.ndarray:
        """The plan's (P, n + 3) gradient rows of this step: the gains gathered, each posture copied in
        (read each step: a posture changed in place is seen)."""
        grad = self.plan.grad
        for i, posture in self.postures:
            grad[i, : posture.shape[0]] = posture
        return grad


def softened_bounds(values: np.ndarray, soft: int, xstar: int, lbub: int, n: int) -> tuple[SoftenedBound, ...]:
    """The :class:`~hybrid_impedance.qp.SoftenedBound` entries of a compiled best-effort step from its diagnostics
    vector: per joint the lower/upper/inner flags at ``soft`` (3n), x* at ``xstar`` (n), (lb, ub) at ``lbub``
    (2n) (``qp.stack_kernel.solve_levels``), as ``PriorityQP._soften_box`` lists them."""
    flags = values[soft : soft + 3 * n].reshape(n, 3)
    if not flags[:, :2].any():
        return ()
    x, lb, ub = values[xstar : xstar + n], values[lbub : lbub + n], values[lbub + n : lbub + 2 * n]
    out = []
    for i in np.flatnonzero(flags[:, 0]).tolist() + np.flatnonzero(flags[:, 1]).tolist():
        lower = x[i] < lb[i]
        out.append(SoftenedBound(int(i), "lower" if lower else "upper", float(lb[i] if lower else ub[i]), float(x[i]),
                                 "inner" if flags[i, 2] else "outer"))
    return tuple(sorted(out))


def _same_items(a: object, b: object) -> bool:
    """Whether two nested tuples hold the same objects: arrays by identity, tuples element by element (the same
    tuple object at once), numbers by value."""
    if a is b:
        return True
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same_items(x, y) for x, y in zip(a, b, strict=True))
    return isinstance(a, (bool, int, float)) and type(a) is type(b) and a == b


def best_effort_events(t: float, values: np.ndarray, o: np.ndarray, stack: TaskStack) -> tuple[str, ...]:
    """The events of a compiled step whose QP levels ended in best effort (:meth:`AHIC._step_record`'s): from its
    diagnostics vector ``values`` at the offsets ``o`` of :func:`_stack_layout`; none otherwise."""
    if values[o[10] + 1] != 1.0:
        return ()
    events: tuple[str, ...] = (f"QP best effort at t = {t:.4f} s",)
    soft = softened_bounds(values, o[11], o[12], o[13], stack.robot.nv)
    if soft:
        events += (stack.softened_event(t, soft),)
    return events


def _stack_layout(m: int, n: int, keys: tuple[tuple[str, str], ...], names: list[str],
                  more_errors: tuple[tuple[str, int], ...] = (),
                  more_extras: tuple[tuple[str, int | str | None], ...] = ()) -> tuple:
    """(layout, kernel offsets (6,) int64, (solve-time entry, time-share entry), the starts of the further
    items) of the packed :class:`ControlStep` of a closed-form AHIC step: the entries of
    :meth:`AHIC._step_record` for a main task of m rows, the gradient tasks' ``keys`` and the levels
    ``names`` (n joints); then a subclass's ``more_errors`` (key, size) arrays and ``more_extras``
    (key, size) arrays, (key, ``"float"``) floats (zero unless written) or (key, ``None``) constant zeros, before
    ``safe_mode``."""
    P, K = len(keys), len(names)
    sizes = {"err": m, "ferr": m, "gval": P, "qdd": n, "eps": K, "res": K, "used": K, "iters": K, "solved": K,
             "codes": K, "flags": 2, "soft": 3 * n, "xstar": n, "lbub": 2 * n, "feas": K, "time": 1, "share": 1,
             "safe": 1, "one": 1, "zero": 1}
    for key, size in (*more_errors, *more_extras):
        if size is not None:
            sizes[f"+{key}"] = 1 if size == "float" else size
    at, pos = {}, 0
    for name, size in sizes.items():
        at[name], pos = pos, pos + size
    template = np.zeros(pos)
    template[at["one"]] = 1.0
    # a closed-form step: every level solved without a QP, feasible (the QP levels write their own)
    template[at["solved"] : at["solved"] + K] = 1.0
    template[at["codes"] : at["codes"] + K] = LEVEL_SOLVED
    template[at["flags"]] = 1.0
    template[at["feas"] : at["feas"] + K] = 1.0
    one, zero = at["one"], at["zero"]
    errors = [("main", at["err"], (m,), "array"), ("main_force", at["ferr"], (m,), "array")]
    for i, (k_task, k_active) in enumerate(keys):
        errors += [(k_task, at["gval"] + i, (1,), "array"), (k_active, one, (), "array")]
    extras = [("qp_feasible", at["flags"], (), "float"), ("qp_best_effort", at["flags"] + 1, (), "float"),
              ("solve_time", at["time"], (), "float"), ("qdd", at["qdd"], (n,), "array"), ("solution", 0, (), "object")]
    for k in range(K):
        extras += [(f"level{k}_qp", at["used"] + k, (), "float"), (f"level{k}_solved", at["solved"] + k, (), "float")]
    for k in range(K):
        extras += [(f"level{k}_residual", at["res"] + k, (), "float"), (f"level{k}_time", at["share"], (), "float")]
    errors += [(key, at[f"+{key}"], (size,), "array") for key, size in more_errors]
    extras += [(key, zero, (), "float") if size is None else (key, at[f"+{key}"], (), "float") if size == "float"
               else (key, at[f"+{key}"], (size,), "array") for key, size in more_extras]
    extras.append(("safe_mode", at["safe"], (), "float"))
    q0, r0, e0, s0, u0, i0 = at["qdd"], at["res"], at["eps"], at["share"], at["used"], at["iters"]
    c0, f0, k0 = at["codes"], at["flags"], at["feas"]

    def objects(values: np.ndarray) -> tuple:
        x, share = values[q0 : q0 + n].copy(), float(values[s0])
        res, eps, used = values[r0 : r0 + K].tolist(), values[e0 : e0 + K].tolist(), values[u0 : u0 + K]
        best = values[f0 + 1] == 1.0
        if not used.any() and not best:
            return (closed_form_solution(names, x, res, eps, share),)
        x.flags.writeable = False  # the levels solved with QPs in the compiled step, best effort included
        iters, codes = values[i0 : i0 + K].tolist(), values[c0 : c0 + K].tolist()
        levels = tuple(
            LevelResult(name=name, status=level_status(int(c)), residual=r,
                        solve_time=0.0 if c == LEVEL_NOT_RUN else share, iterations=int(it), damping=e,
                        used_qp=bool(u), feasible=bool(values[k0 + k]))
            for k, (name, r, e, u, it, c) in enumerate(zip(names, res, eps, used.tolist(), iters, codes, strict=True)))
        return (StackSolution(x=x, levels=levels, feasible=not best, best_effort=best,
                              softened=softened_bounds(values, at["soft"], at["xstar"], at["lbub"], n)),)

    layout = DiagnosticsLayout(errors, extras, template, objects)
    offs = np.array([at[k] for k in ("err", "ferr", "gval", "qdd", "eps", "res", "used", "iters", "solved", "codes",
                                     "flags", "soft", "xstar", "lbub", "feas")], dtype=np.int64)
    more = {key: at[f"+{key}"] for key, size in (*more_errors, *more_extras) if size is not None}
    return layout, offs, (at["time"], at["share"]), more


__all__ = ["AHIC"]


class AHIC(ControllerBase):
    r"""Computed-torque AHIC on a prioritised task stack (docs/theory.md §5).

    Args:
        robot: the arm.
        main: the :class:`~hybrid_impedance.tasks.HybridTask` (highest priority).
        tasks: the additional levels, highest first; each a task or a list of tasks
            (e.g. ``[[JointLimitTask(...)], [PostureTask(...)]]``).
        damping, metric, limits, formulation, on_infeasible: see :class:`TaskStack`.
        safety: :class:`~hybrid_impedance.controllers.Safety` (force faults, saturation, rate limit).

    ``last.extras`` holds per-level QP status, residual and solve time; errors
    hold the main task's error (X_d − X per constraint axis), the force error on
    force-controlled axes, and every task's coordinate (NaN while inactive).
    """

    def __init__(self, robot: RobotModel, main: HybridTask, tasks: Sequence[Task | Sequence[Task]] = (), *,
                 damping: object = "auto", metric: str = "H", limits: Limits | None = DEFAULT_LIMITS,
                 formulation: str = "prioritized", on_infeasible: str = "best_effort",
                 safety: Safety | None = None) -> None:
        super().__init__(robot, safety=safety)
        if not isinstance(main, HybridTask):
            raise TypeError(f"main must be a hi.tasks.HybridTask, got {type(main).__name__}")
        self.main = main
        self.stack = TaskStack(robot, [[main], *tasks], damping=damping, metric=metric, limits=limits,
                               formulation=formulation, on_infeasible=on_infeasible)
        if limits is not None:
            positive("limits.horizon", limits.horizon)
        self._level_keys: list[tuple[str, str, str, str]] = []
        self._task_keys: dict[str, tuple[str, str]] = {}
        self._fd_cache: tuple | None = None
        self._plan_cache: tuple | None = None
        self._use_compiled = True  # False: the reference path only (tests compare the two)
        self._arena = new_arena()  # the compiled step's intermediate arrays (grown to fit by its first step)
        self._extras_template: tuple | None = None
        self._args: _StepArgs | None = None  # the compiled step's constant arguments
        self._qp_cache: tuple | None = None  # ((revision, n_in, box), the QP tables' Bundle, what it holds)

    def reset(self) -> None:
        super().reset()
        self.stack.reset()
        self.stack.solver.reset()  # no warm start from the last run: a reset controller repeats it exactly

    def _feedforward(self, rows) -> np.ndarray:
        """Σ Jᵀ F over the tasks that measure a contact force (J_eᵀ F_e + J_cᵀ F_ze)."""
        tau = None
        seen_tip = False
        forces = self._forces
        for level in rows:
            for task, r, kin in level:
                if kin.force_jacobian is None:
                    continue
                F = r.force if r is not None else task.force(kin, forces)  # r.force = task.force(kin, forces)
                if F is None or not all_finite(F):
                    continue
                if isinstance(task, HybridTask):
                    if seen_tip:
                        continue
                    seen_tip = True
                term = kin.force_jacobian.T @ F
                tau = term if tau is None else tau + term
        return np.zeros(self.robot.nv) if tau is None else tau

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Torque (nv,) [Nm] from q, v and the force readings (k, 3) [N] (docs/theory.md §5.4)."""
        t0 = time.perf_counter()
        plan = self._compiled_plan()
        if plan is not None:
            tau = self._compute_compiled(t, q, v, forces, plan, t0)
            if tau is not None:
                return tau
        st = self._state(q, v)
        L = cholesky(st.H)
        self._forces = forces
        ctx = trusted_context(t, st, forces)
        rows = self.stack.rows_trusted(ctx, L)
        ff = self._feedforward(rows)
        sol = self.stack.solve_trusted(st, L, rows, ff)
        c = np.ascontiguousarray
        tau = _ahic_kernel.computed_torque(c(st.H), c(sol.x, dtype=float), c(st.nle), c(ff, dtype=float),
                                           np.empty(self.robot.nv))  # (docs/theory.md §5.4)
        self._last = self._diagnostics(t, st, rows, sol, tau, time.perf_counter() - t0)
        return tau

    # -- the compiled step (library tasks only) ------------------------------

    def _compiled_plan(self) -> _CompiledPlan | None:
        """The :class:`_CompiledPlan` of the current stack, or ``None`` when the compiled step does not
        apply: a subclass that changes the law or its diagnostics, a task other than the main
        :class:`~hybrid_impedance.tasks.HybridTask` (alone first in level 0) and the library's gradient
        tasks (posture, manipulability, compatibility), or a solver that is not the closed form's."""
        if not self._use_compiled:
            return None
        stack = self.stack
        key = tuple(map(tuple, stack.levels))
        cached = self._plan_cache
        if cached is not None and cached[0] == key and cached[1] is stack.solver:
            return cached[2]
        plan = self._make_plan(key)
        self._plan_cache = (key, stack.solver, plan)
        return plan

    def _make_plan(self, levels: tuple[tuple[Task, ...], ...]) -> _CompiledPlan | None:
        cls, stack, main, n = type(self), self.stack, self.main, self.robot.nv
        if (cls._feedforward is not AHIC._feedforward or cls._diagnostics is not AHIC._diagnostics
                or cls._state is not ControllerBase._state or type(stack) is not TaskStack
                or type(stack.solver) is not PriorityQP or type(main) is not HybridTask
                or not levels or levels[0][0] is not main):
            return None
        gradient, offs, m = [], [0], main.m
        for k, level in enumerate(levels):
            rows = m if k == 0 else 0
            for task in level[1:] if k == 0 else level:
                if type(task) not in _COMPILED_GRADIENT_TASKS or task is main:
                    return None
                posture = type(task) is PostureTask and self.robot.nq == n and np.shape(task.posture) == (n,)
                gradient.append((task, 0 if posture else 1))
                rows += n
            offs.append(offs[-1] + rows)
        P = len(gradient)
        keys = tuple((f"task:{t.name}", f"active:{t.name}") for t, _ in gradient)
        layout, out, slots, _ = _stack_layout(m, n, keys, stack.solver.names)
        return _CompiledPlan(
            gradient=tuple(gradient), offs=np.array(offs, dtype=np.int64),
            rows=np.array(main.task_rows, dtype=np.int64), kind=KIND_CODES[main.kind], keys=keys,
            grad=np.zeros((P, n + 3)), gkind=np.array([k for _, k in gradient], dtype=np.int64),
            stateless=all(k == 0 for _, k in gradient), layout=layout, out=out, slots=slots,
            no_rows=(np.zeros((0, n)), np.zeros(0)),
            no_bounds=(np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros(0), 0.0, np.inf))

    def _compute_compiled(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray, plan: _CompiledPlan,
                          t0: float) -> np.ndarray | None:
        """:meth:`_compute` in one compiled call (``_ahic_kernel.ahic_step``): the same rows, stack and law
        as the reference path, which runs instead (``None`` returned) when the main task's M is not
        diagonal or the stack needs ProxQP (or H is not positive definite: it then raises there).
        Without gradient tasks that read a :class:`RobotState`, none is built after the first step
        (:func:`~hybrid_impedance.model.state.tip_terms`), and the step's constant arguments are
        gathered once per configuration (:class:`_StepArgs`)."""
        main, stack = self.main, self.stack
        solver = stack.solver
        if not solver.compiled:
            return None
        args = self._step_args(plan, q, v)
        if args.ready:  # the Pinocchio terms, no state; the constants of args
            st, (x, R, J6, dJ6, H, nle) = None, tip_terms(self.robot, self.workspace, q, v)
            grad = args.gradient_rows()
            consts, stack_args, (R_d, theta_d) = args.consts, args.stack, args.orientation
        else:
            terms = self._compiled_terms(q, v, plan, dynamics=False)
            if terms is None:
                return None
            st, (x, R, J6, dJ6, H, nle) = terms
            grad = self._gradient_inputs(plan, st)
            R_d, theta_d = main.orientation_target()
            consts = (main.kernel_params(), plan.gkind)
            stack_args = (plan.offs, stack.metric == "H", stack.kernel_limits(q, v), solver.kernel_params())
        f0 = forces[0] if forces.size else _NO_FORCE
        Fd = args.force if args.force is not None else main.desired_force(t)
        # the collision rows through bounds first; exact where those do not certify them (ROWS_NEEDED)
        bounded = stack.certified_rows(q, v, t)
        no_rows, no_bounds = plan.no_rows, plan.no_bounds
        clearance = (*no_rows, no_bounds if bounded is None else bounded)
        tau, values, ar = np.empty(self.robot.nv), plan.layout.new_values(), self._arena
        state = (H, nle, J6, dJ6, self.robot.joint_positions(q), v, x, R, f0)
        target = (main.desired_pva(t), R_d, theta_d, Fd, grad)
        k0 = time.perf_counter()
        status = _ahic_kernel.ahic_step(state, target, consts, (*stack_args, clearance), (tau, values, plan.out, ar))
        if status == ROWS_NEEDED:
            G_c, l_c, _ = stack.collision_rows(q, v, t)  # type: ignore[misc]
            status = _ahic_kernel.ahic_step(state, target, consts, (*stack_args, (G_c, l_c, no_bounds)),
                                            (tau, values, plan.out, ar))
        elif status == FALLBACK and bounded is None and solver.compiled_levels:  # the QP stack, compiled here
            status = _ahic_kernel.ahic_step(state, target, consts, (*stack_args, clearance),
                                            (tau, values, plan.out, ar), self._qp_tables(stack_args[2]))
        k1 = time.perf_counter()
        if bounded is not None:  # room for a row per pair, however many come near later
            room = int(ar[1]) + 2 * len(stack.limits.collisions) * (self.robot.nv + 3)  # type: ignore[union-attr]
            if ar.shape[0] < room:
                self._arena = new_arena(room)
        elif ar[1] > ar.shape[0]:
            self._arena = fit_arena(ar)
        if status != OK:
            return None
        s_time, s_share = plan.slots
        values[s_share] = (k1 - k0) / args.levels
        values[s_time] = k1 - t0
        if not plan.stateless:
            g0 = plan.out[2]
            for i, (task, kind) in enumerate(plan.gradient):
                if kind != 0:
                    values[g0 + i] = task.value(st)
        self._forces = forces
        k = forces.shape[0]
        fd = args.force_rows if args.force_rows is not None and k == args.force_rows.shape[0] else (
            self._force_desired_rows(t, k, ()))
        self._last = ControlStep.packed(t, tau, plan.layout, values, fd, best_effort_events(t, values, plan.out, stack))
        return tau

    def _qp_tables(self, limits: tuple) -> Bundle:
        """The compiled QP levels' tables for the step's ``limits`` (:meth:`~hybrid_impedance.tasks.TaskStack.
        kernel_limits`: with the torque rows or not, with the box or not), :meth:`_qp_items` in one
        :class:`~hybrid_impedance.bundle.Bundle` (one argument instead of some 60 arrays: ≈ 2 µs a call instead
        of ≈ 10), made again only after a configuration change."""
        n_in, box = (self.robot.nv if limits[3] else 0), bool(limits[0])
        key, cached = (revision(), n_in, box), self._qp_cache
        if cached is None or cached[0] != key:
            items = self._qp_items(n_in, box)  # (a reset moves the revision on, and keeps the same tables)
            same = cached is not None and cached[0][1:] == key[1:] and _same_items(cached[2], items)
            cached = self._qp_cache = (key, cached[1] if same else bundle(items), items)
        return cached[1]

    def _qp_items(self, n_in: int, box: bool) -> tuple:
        """What :meth:`_qp_tables` holds: the stack solver's :meth:`~hybrid_impedance.qp.PriorityQP.qp_tables`."""
        return self.stack.solver.qp_tables(n_in, box)

    def _constant_args(self) -> tuple:
        """A subclass's own constant arguments of its compiled step, gathered with :class:`_StepArgs`
        (from objects whose changes move :func:`~hybrid_impedance._revision.revision` on; none here)."""
        return ()

    def _step_args(self, plan: _CompiledPlan, q: np.ndarray, v: np.ndarray) -> _StepArgs:
        """This configuration's :class:`_StepArgs` (gathered again after a change)."""
        args = self._args
        if args is None or args.revision != revision() or args.plan is not plan:
            args = self._args = _StepArgs.gather(self, plan, q, v)
        return args

    def _compiled_terms(self, q: np.ndarray, v: np.ndarray, plan: _CompiledPlan, dynamics: bool,
                        state: bool = False) -> tuple | None:
        """(state or ``None``, the Pinocchio terms) of a compiled step: (x, R, J, J̇, H, C q̇ + g), or with
        ``dynamics`` (x, R, J, J̇, H, C, g); ``None`` when the main task's M is not diagonal (the step
        then declines). Unless ``state``, without gradient tasks that read a :class:`RobotState` and
        once the main task has its targets, no state is built (:func:`~hybrid_impedance.model.state.tip_terms`)."""
        main = self.main
        if main.kernel_params() is None:  # M not diagonal
            return None
        if not state and plan.stateless and main.targets_ready:
            fn = tip_dynamics if dynamics else tip_terms
            return None, fn(self.robot, self.workspace, q, v)
        st = self._state(q, v)
        main.start(st)
        tip = (st.tip_position, st.tip_rotation, st.tip_jacobian, st.tip_jacobian_dot, st.H)
        return st, (*tip, st.C, st.g) if dynamics else (*tip, st.nle)

    def _gradient_inputs(self, plan: _CompiledPlan, st: RobotState | None) -> np.ndarray:
        """The plan's (P, n + 3) gradient rows [q_ref or ∇w | κ | D₀ | weight] of this step."""
        grad, n = plan.grad, self.robot.nv
        for i, (task, kind) in enumerate(plan.gradient):
            grad[i, :n] = task.posture if kind == 0 else task.gradient(st)
            grad[i, n], grad[i, n + 1], grad[i, n + 2] = task.gain, task.damping, task.weight
        return grad

    def _compiled_errors(self, plan: _CompiledPlan, st: RobotState | None, err: np.ndarray, ferr: np.ndarray,
                         gval: np.ndarray) -> dict[str, np.ndarray]:
        """The errors of a compiled step: the main task's, then each gradient task's value and flag."""
        errors: dict[str, np.ndarray] = {"main": err, "main_force": ferr}
        for i, ((task, kind), (k_task, k_active)) in enumerate(zip(plan.gradient, plan.keys, strict=True)):
            errors[k_task] = gval[i : i + 1] if kind == 0 else np.array([task.value(st)])
            errors[k_active] = _ONE
        return errors

    def _compiled_extras(self, sol: StackSolution, qdd: np.ndarray, share: float, elapsed: float) -> dict:
        """The extras of :meth:`_step_record` for a closed-form solution, from a template."""
        keys = self._level_keys_for(len(sol.closed_form[1]))
        template = self._extras_template
        if template is None or template[0] is not keys:
            ex = {"qp_feasible": 1.0, "qp_best_effort": 0.0, "solve_time": 0.0, "qdd": None, "solution": None}
            for _, _, k_qp, k_ok in keys:
                ex[k_qp], ex[k_ok] = 0.0, 1.0
            template = self._extras_template = (keys, ex)
        extras = template[1].copy()
        extras["solve_time"], extras["qdd"], extras["solution"] = elapsed, qdd.copy(), sol
        for (k_res, k_time, _, _), r in zip(keys, sol.closed_form[1], strict=True):
            extras[k_res] = r
            extras[k_time] = share
        return extras

    def _level_keys_for(self, K: int) -> list[tuple[str, str, str, str]]:
        """The extras keys (residual, time, qp, solved) of each of K levels (the same list while K is)."""
        keys = self._level_keys
        if len(keys) != K:
            keys = self._level_keys = [(f"level{k}_residual", f"level{k}_time", f"level{k}_qp", f"level{k}_solved")
                                       for k in range(K)]
        return keys

    def _step_record(self, t: float, errors: dict[str, np.ndarray], sol: StackSolution, tau: np.ndarray,
                     elapsed: float, fd: np.ndarray) -> ControlStep:
        """The :class:`ControlStep` of one step: the errors, the stack's status per level, q̈."""
        extras: dict[str, object] = {
            "qp_feasible": float(sol.feasible), "qp_best_effort": float(sol.best_effort), "solve_time": elapsed,
            "qdd": sol.x.copy(), "solution": sol,
        }
        cascade = sol.closed_form  # a closed-form solution: its levels without building them
        keys = self._level_keys_for(len(cascade[0]) if cascade is not None else len(sol.levels))
        if cascade is not None:
            share = cascade[3]
            for (k_res, k_time, k_qp, k_ok), r in zip(keys, cascade[1], strict=True):
                extras[k_res] = r
                extras[k_time] = share
                extras[k_qp] = 0.0
                extras[k_ok] = 1.0
        else:
            for (k_res, k_time, k_qp, k_ok), lev in zip(keys, sol.levels, strict=True):
                extras[k_res] = lev.residual
                extras[k_time] = lev.solve_time
                extras[k_qp] = float(lev.used_qp)
                extras[k_ok] = float(lev.status == "solved")
        events: tuple[str, ...] = ()
        if not sol.feasible:
            events = (f"QP best effort at t = {t:.4f} s",)
            if sol.softened:
                events += (self.stack.softened_event(t, sol.softened),)
        return ControlStep(t=t, tau=tau, errors=errors, force_desired=fd, extras=extras, events=events)

    def _force_desired_rows(self, t: float, k: int, fd_rows) -> np.ndarray:
        """(max(k, 1), 3) desired forces in the world for the log (NaN where none); a constant
        F_d gives the same read-only array every step."""
        main = self.main
        f = main.force_desired
        constant = not fd_rows and not callable(f)
        cache = self._fd_cache
        axes = main.force_axes  # (a new array whenever S or M is replaced)
        if constant and cache is not None and cache[0] == k and cache[1] is axes and cache[2] is f:
            return cache[3]
        fd = np.full((max(k, 1), 3), np.nan)
        if axes.any():
            fd[0] = main.desired_force_world(t)
        for idx, task in fd_rows:
            if idx < fd.shape[0]:  # a second contact's F_d on its force axes (ContactForceTask.desired_force_world)
                world = getattr(task, "desired_force_world", None)
                fd[idx] = world(t) if world is not None else -task.f_d * task.surface.normal
        if constant:
            fd.flags.writeable = False
            self._fd_cache = (k, axes, f, fd)
        return fd

    def _diagnostics(self, t: float, st: RobotState, rows, sol: StackSolution, tau: np.ndarray,
                     elapsed: float) -> ControlStep:
        main = self.main
        forces = self._forces
        err = None
        errors: dict[str, np.ndarray] = {}
        fd_rows = []
        for level in rows:
            for task, r, kin in level:
                if task is main:
                    if err is None:
                        err = -kin.z  # kin.z = −main.error(st, t)
                    continue
                keys = self._task_keys.get(task.name)
                if keys is None:
                    keys = self._task_keys[task.name] = (f"task:{task.name}", f"active:{task.name}")
                errors[keys[0]] = np.array(task.report(kin), dtype=float, ndmin=1)
                errors[keys[1]] = _ONE if r is not None else _ZERO
                idx = getattr(task, "sensor_index", None)
                if idx is not None:
                    fd_rows.append((idx, task))
        if err is None:  # pragma: no cover - the main task is always in the stack
            err = main.error(st, t)
        force_err = main.desired_force(t) - main.measured_force(forces)
        force_err[main.motion_axes] = np.nan  # np.where(S == 0, F_d − F_e, nan)
        errors = {"main": err, "main_force": force_err, **errors}
        return self._step_record(t, errors, sol, tau, elapsed, self._force_desired_rows(t, forces.shape[0], fd_rows))
