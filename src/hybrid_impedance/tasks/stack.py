r"""Priority levels of tasks and the limits they are solved under (docs/theory.md §5.3, §9).

:class:`TaskStack` turns levels of :class:`~hybrid_impedance.tasks.Task` into the rows of one
reusable :class:`~hybrid_impedance.qp.PriorityQP`, with joint position/velocity limits as
acceleration bounds and torque limits as rows (:class:`Limits`). The AHIC family of controllers
solves its stacks through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._revision import Revisioned
from ..errors import InvalidParameter
from ..model import RobotModel, RobotState
from ..qp import LevelSpec, PriorityQP, StackSolution, joint_acceleration_bounds, torque_limit_rows
from ..qp import kernels as qp_kernels
from ..subspaces import Metric
from .base import Task, TaskContext, TaskKinematics, TaskRows

__all__ = ["DEFAULT_LIMITS", "Limits", "TaskStack"]


@dataclass(frozen=True)
class Limits:
    """Which limits become QP inequalities (docs/theory.md §9.2).

    Attributes:
        joints: joint position and velocity limits as bounds on q̈ over ``horizon`` [s].
        torques: ``|τ| ≤ τ_max`` as rows linear in q̈.
        horizon: look-ahead of the joint-limit bounds [s].
        tau_scale: fraction of the URDF torque limits used (≤ 1).
        rule: ``"viable"`` (default): the position bounds also keep each joint able to stop before its
            limit braking at ``brake`` (Del Prete's viability bounds, docs/theory.md §9.2);
            ``"horizon"``: the horizon rule alone (braking starts only when the joint must stop
            within ``horizon``: a fast joint can then need more than its torques give, and overshoot).
        brake: the braking deceleration of the viable bounds [rad/s²], a number or one per joint;
            ``None`` (default): half what each joint's own torque limit gives it in the worst of 64
            seeded configurations within the limits, ½·tau_scale·τ_max,i / max_q H_ii(q) (the other
            half left to gravity, Coriolis and the coupling of the joints).
        collisions: a :class:`~hybrid_impedance.model.CollisionModel` of the arm: every pair closer than
            ``safety_distance + collision_watch`` becomes a row on every level keeping its distance above
            ``safety_distance`` (docs/theory.md §9.2): J_c q̈ + h ≥ the bound of :func:`joint_acceleration_bounds`
            on the distance (d ≥ d_s over ``horizon``, braking at ``collision_brake``).
        safety_distance: d_s [m]; collision_watch: the band above d_s whose pairs get rows [m].
        collision_brake: the deceleration [m/s²] the distance bound keeps in reserve (the viable rule); ``None``:
            the horizon rule, J_c q̈ + h ≥ 2(d_s − d − ḋT)/T².
    """

    joints: bool = True
    torques: bool = True
    horizon: float = 0.05
    tau_scale: float = 1.0
    rule: str = "viable"
    brake: object = None
    collisions: Any = None
    safety_distance: float = 0.02
    collision_watch: float = 0.2
    collision_brake: float | None = None

    @property
    def collision_brake_or_inf(self) -> float:
        """``collision_brake`` [m/s²], inf for ``None`` (the horizon rule), as the kernels take it."""
        return np.inf if self.collision_brake is None else float(self.collision_brake)

    @property
    def collision_margin(self) -> float:
        """d_s + ``collision_watch`` [m]: the distance below which a pair gets a safety row."""
        return float(self.safety_distance + self.collision_watch)

    def __post_init__(self) -> None:
        if self.rule not in ("viable", "horizon"):
            raise InvalidParameter("Limits.rule", self.rule, "'viable' or 'horizon'")
        if self.brake is not None:
            b = np.asarray(self.brake, dtype=float)
            if b.ndim > 1 or np.any(~(b > 0.0)):
                raise InvalidParameter("Limits.brake", self.brake, "a number > 0 or one per joint, or None")
        if self.collisions is not None:
            from ..model import CollisionModel

            if not isinstance(self.collisions, CollisionModel):
                raise InvalidParameter("Limits.collisions", type(self.collisions).__name__,
                                       "a hi.model.CollisionModel or None")
            if not (self.safety_distance >= 0.0 and self.collision_watch > 0.0):
                raise InvalidParameter("Limits.safety_distance, collision_watch",
                                       (self.safety_distance, self.collision_watch), ">= 0 and > 0 [m]")
            if self.collision_brake is not None and not self.collision_brake > 0.0:
                raise InvalidParameter("Limits.collision_brake", self.collision_brake, "> 0 [m/s²] or None")


#: Joint and torque limits over a 50 ms horizon.
DEFAULT_LIMITS = Limits()


class TaskStack(Revisioned):
    r"""Priority levels of tasks, resolved by one reusable :class:`PriorityQP`.

    Level 0 is the highest priority. ``formulation="weighted"`` puts every task in
    one level with its weight (Patel & Shadpey's weighted damped least squares,
    docs/theory.md §5.3); ``"prioritized"`` keeps the levels.

    Args:
        robot: the arm. levels: list of levels, each a task or a list of tasks.
        damping: ε per level (a number, ``"auto"``), one value for all levels or one per level.
        metric: ``"H"`` (dynamically consistent) or ``"I"``.
        limits: :class:`Limits` (``None``: none).
        on_infeasible: ``"best_effort"`` or ``"raise"`` (see :class:`PriorityQP`).
    """

    def __init__(self, robot: RobotModel, levels: Sequence[Task | Sequence[Task]], *,
                 damping: object = "auto", metric: str = "H", limits: Limits | None = DEFAULT_LIMITS,
                 formulation: str = "prioritized", on_infeasible: str = "best_effort") -> None:
        groups = [[lev] if isinstance(lev, Task) else list(lev) for lev in levels]
        if not groups or any(not g for g in groups):
            raise InvalidParameter("levels", levels, "a non-empty list of non-empty levels of tasks")
        for g in groups:
            for task in g:
                if not isinstance(task, Task):
                    raise TypeError(f"levels must hold hi.tasks.Task objects, got {type(task).__name__}")
        if formulation not in ("prioritized", "weighted"):
            raise InvalidParameter("formulation", formulation, "'prioritized' or 'weighted'")
        if formulation == "weighted":
            groups = [[t for g in groups for t in g]]
        if metric not in ("H", "I"):
            raise InvalidParameter("metric", metric, "'H' or 'I'")
        names = [t.name for g in groups for t in g]
        if len(set(names)) != len(names):
            raise InvalidParameter("task names", names, "unique names")
        if limits is not None and limits.collisions is not None and limits.collisions.robot is not robot:
            raise InvalidParameter("Limits.collisions", limits.collisions.robot.name,
                                   f"a CollisionModel of this stack's robot {robot.name!r}")
        self.robot = robot
        self.levels = groups
        self.metric = metric
        self.limits = limits
        self._time = 0.0  # the time of the rows last made (moving obstacles' pose in the collision rows)
        self._last_distances = None
        self._last_bounds = None
        self._collision_ws: tuple | None = None  # (CollisionModel, its workspace for this stack)
        self.formulation = formulation
        damp = list(damping) if isinstance(damping, (list, tuple)) else [damping] * len(groups)
        if len(damp) != len(groups):
            raise InvalidParameter("damping", damping, f"one value or {len(groups)} values (one per level)")
        specs = [LevelSpec(f"level{k}:" + "+".join(t.name for t in g), damping=d)
                 for k, (g, d) in enumerate(zip(groups, damp, strict=True))]
        self.solver = PriorityQP(robot.nv, specs, on_infeasible=on_infeasible)  # type: ignore[arg-type]
        self._bounds_key: tuple | None = None
        self._bounds_args: tuple = ()
        self._bounds_pack = np.zeros((4, robot.nv))  # the same, (4, n)
        self._brake_cache: tuple | None = None  # (limits, τ_max, the default braking capability)
        self._tau_box: tuple = (None, None, None, None)  # (tau_max, tau_scale, −hi, hi)
        self._inputs: tuple | None = None  # _limit_inputs' last answer and what it was for
        self._kernel_limits: tuple | None = None  # kernel_limits' last answer and what it was for

    @property
    def last_distances(self) -> Any:
        """The :class:`~hybrid_impedance.model.Distances` of the pairs of the last :meth:`collision_rows` (``None``
        before the first, or without collision limits)."""
        return self._last_distances

    @property
    def last_bounds(self) -> Any:
        """The :class:`~hybrid_impedance.model.NearBounds` of the last :meth:`certified_rows` (``None`` before the
        first, or without collision limits)."""
        return self._last_bounds

    @property
    def tasks(self) -> list[Task]:
        return [t for g in self.levels for t in g]

    def reset(self) -> None:
        for t in self.tasks:
            t.reset()

    def rows(self, ctx: TaskContext) -> list[list[tuple[Task, TaskRows | None, object]]]:
        """Per level, per task: (task, rows or None if inactive, kinematics)."""
        self._time = float(ctx.t)
        out = []
        for g in self.levels:
            level = []
            for task in g:
                kin = task.kinematics(ctx.state, ctx.t)
                level.append((task, task.rows_from(kin, ctx), kin))
            out.append(level)
        return out

    def solve(self, ctx: TaskContext, rows, *, extra_torque: np.ndarray) -> StackSolution:
        """q̈ for this step: the levels' rows, the metric and the limits (docs/theory.md §9)."""
        st, n = ctx.state, self.robot.nv
        levels = []
        for level in rows:
            active = [r for _, r, _ in level if r is not None]
            if active:
                levels.append((np.vstack([r.A for r in active]), np.concatenate([r.b for r in active]),
                               np.concatenate([r.weights for r in active])))
            else:
                levels.append((np.zeros((0, n)), np.zeros(0)))
        W = Metric.from_cholesky(st.H_cho) if self.metric == "H" else None
        kw: dict[str, object] = {}
        lim = self.limits
        if lim is not None and lim.joints:
            b = joint_acceleration_bounds(self.robot.joint_positions(st.q), st.v, self.robot.joint_min,
                                          self.robot.joint_max, self.robot.v_max, horizon=lim.horizon,
                                          brake=self._brake())
            v_lb, v_ub = np.empty(n), np.empty(n)
            qp_kernels.velocity_bounds(st.v, np.ascontiguousarray(self.robot.v_max, dtype=float), float(lim.horizon),
                                       v_lb, v_ub)
            kw.update(lb=b.lb, ub=b.ub, outer_lb=v_lb, outer_ub=v_ub)
        if lim is not None and lim.torques:
            tr = torque_limit_rows(st.H, st.nle + extra_torque, lim.tau_scale * self.robot.tau_max)
            kw.update(G=tr.G, l=tr.l, u=tr.u)
        rows = self.collision_rows(st.q, st.v, ctx.t)
        if rows is not None:
            G0, l0, u0 = kw.get("G"), kw.get("l"), kw.get("u")
            kw.update(G=rows[0] if G0 is None else np.vstack([G0, rows[0]]),
                      l=rows[1] if l0 is None else np.concatenate([l0, rows[1]]),
                      u=rows[2] if u0 is None else np.concatenate([u0, rows[2]]))
        return self.solver.solve(levels, W=W, **kw)  # type: ignore[arg-type]

    def collision_rows(self, q: np.ndarray, v: np.ndarray, t: float) -> tuple[np.ndarray, ...] | None:
        """The safety rows of ``Limits.collisions`` at (q, q̇, t): (G (p, nv), l (p,), u (p,) = +inf) with
        l ≤ G q̈ for every pair closer than d_s + watch (docs/theory.md §9.2; ``qp.kernels.clearance_rows``), or
        ``None`` without collision limits. The pairs' distances (``CollisionModel.near``) are :attr:`last_distances`."""
        lim = self.limits
        if lim is None or lim.collisions is None:
            return None
        D = self._last_distances = lim.collisions.near(q, v, t, lim.collision_margin, self._workspace(lim))
        p = D.d.shape[0]
        lb = qp_kernels.clearance_rows(D.d, D.d_dot, D.drift, float(lim.safety_distance), lim.collision_brake_or_inf,
                                       float(lim.horizon), np.empty(p))
        return D.J, lb, np.full(p, np.inf)


    def _workspace(self, lim: Limits) -> Any:
        """This stack's own :class:`~hybrid_impedance.model.CollisionWorkspace` of ``lim.collisions`` (made when the
        model first comes or changes): its steps depend on its own distance queries only."""
        ws = self._collision_ws
        if ws is None or ws[0] is not lim.collisions:
            ws = self._collision_ws = (lim.collisions, lim.collisions.workspace())
        return ws[1]

    def certified_rows(self, q: np.ndarray, v: np.ndarray, t: float) -> tuple | None:
        """The collision rows of :meth:`collision_rows` known through bounds only (``CollisionModel.near_bounds``,
        no witness points or Jacobians): (W (p, nv), d (p,), rate (p,), drift (p,), d_s, a) with abs(J_i) ≤ W_i,
        abs(ḋ) ≤ rate and abs(h) ≤ drift for each pair's row J q̈ ≥ l, from which ``qp.kernels.certified_clearance_rows``
        bounds l (the braking a: inf under the horizon rule). A closed-form step checks them as
        ``qp.kernels.certified_violation`` and asks the exact rows where that cannot certify them; ``None`` without
        collision limits."""
        lim = self.limits
        if lim is None or lim.collisions is None:
            return None
        B = self._last_bounds = lim.collisions.near_bounds(q, v, t, lim.collision_margin, self._workspace(lim))
        return B.weights, B.d, B.rate, B.drift, float(lim.safety_distance), lim.collision_brake_or_inf

    # -- the controllers' hot path (trusted inputs) ---------------------------

    def rows_trusted(self, ctx: TaskContext, L: np.ndarray, targets: bool = True
                   ) -> list[list[tuple[Task, TaskRows | None, TaskKinematics]]]:
        """:meth:`rows` given the lower Cholesky factor L of H (the gradient tasks' rows are Lᵀ);
        ``targets=False``: the library's tasks without their targets (``Task._rows_fast``)."""
        st, t = ctx.state, ctx.t
        self._time = float(t)
        out = []
        for g in self.levels:
            level = []
            for task in g:
                kin = task._kinematics_chol(st, t, L)
                level.append((task, task._rows_fast(kin, ctx, targets), kin))
            out.append(level)
        return out

    def _stacked(self, levels) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every level's (A, b, weights) stacked, with the (K+1,) row offsets.

        ``levels``: per level a list of (A, b, weights) of its active tasks."""
        As, bs, ws = [], [], []
        offs = [0]
        m = 0
        for level in levels:
            for A, b, w in level:
                As.append(A)
                bs.append(b)
                ws.append(w)
                m += A.shape[0]
            offs.append(m)
        if not As:
            z = np.zeros(0)
            return np.zeros((0, self.robot.nv)), z, z, np.array(offs, dtype=np.int64)
        return np.concatenate(As), np.concatenate(bs), np.concatenate(ws), np.array(offs, dtype=np.int64)

    def _joint_bounds(self, q: np.ndarray, v: np.ndarray, horizon: float) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub) of :func:`joint_acceleration_bounds` for the robot's limits at the configuration q (nq,):
        validated by the public function the first time (and whenever the limits change), then the compiled
        kernel. The bounds are on each joint's coordinate (``RobotModel.joint_positions``: none on a
        continuous joint)."""
        R = self.robot
        q = R.joint_positions(q)
        old = self._bounds_key
        if (old is None or old[0] is not R.joint_min or old[1] is not R.joint_max or old[2] is not R.v_max
                or old[3] != horizon or old[4] is not self.limits):
            brake = self._brake()
            b = joint_acceleration_bounds(q, v, R.joint_min, R.joint_max, R.v_max, horizon=horizon, brake=brake)
            c = np.ascontiguousarray
            self._bounds_key = (R.joint_min, R.joint_max, R.v_max, horizon, self.limits)
            self._bounds_args = (c(R.joint_min, dtype=float), c(R.joint_max, dtype=float), c(R.v_max, dtype=float),
                                 np.full(R.nv, np.inf) if brake is None else c(brake, dtype=float))
            self._bounds_pack = np.vstack(self._bounds_args)
            return b.lb, b.ub
        T = float(horizon)
        n = self.robot.nv
        lb, ub = np.empty(n), np.empty(n)
        qp_kernels.joint_bounds(q, v, *self._bounds_args, T, T, lb, ub)  # type: ignore[call-arg]
        return lb, ub

    def solve_trusted(self, st: RobotState, L: np.ndarray, rows, extra_torque: np.ndarray) -> StackSolution:
        """:meth:`solve` on the hot path: the rows of :meth:`rows_trusted`, the factor L of H."""
        levels = [[(r.A, r.b, r.weights) for _, r, _ in level if r is not None] for level in rows]
        return self._solve_levels(st, L, levels, st.H, st.nle + extra_torque)

    def _solve_levels(self, st: RobotState, L: np.ndarray, levels, G: np.ndarray, c: np.ndarray,
                      solver: PriorityQP | None = None) -> StackSolution:
        """Solve stacked levels under the limits with torque rows τ = G q̈ + c (trusted inputs)."""
        A, b, w, offs = self._stacked(levels)
        return self.solve_stacked(st, L, A, b, w, offs, G, c, solver)

    def limit_args(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None,
                                                                 np.ndarray | None]:
        """(lb, ub, τ_hi) of this step's limits: the joint acceleration box (``None`` without joint
        limits) and the torque bound τ_hi = tau_scale · τ_max (``None`` without torque limits)."""
        lb = ub = None
        lim = self.limits
        if lim is not None and lim.joints:
            lb, ub = self._joint_bounds(q, v, lim.horizon)
        return lb, ub, self._tau_hi()

    def _tau_hi(self) -> np.ndarray | None:
        """τ_hi = tau_scale · τ_max (``None`` without torque limits), the same array while neither changes."""
        lim = self.limits
        if lim is None or not lim.torques:
            return None
        tau_max = self.robot.tau_max
        box = self._tau_box
        if box[0] is not tau_max or box[1] != lim.tau_scale:
            hi = lim.tau_scale * tau_max
            box = self._tau_box = (tau_max, lim.tau_scale, -hi, hi)
        return box[3]

    def _limit_inputs(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray | None, float, np.ndarray | None]:
        """What a compiled step needs to form :meth:`limit_args` itself: ((4, n) rows q_min, q_max,
        v_max or ``None`` without joint limits, the horizon [s], τ_hi or ``None``). The limits are
        validated by the public function the first time and whenever they change (as
        :meth:`_joint_bounds`)."""
        lim, R = self.limits, self.robot
        c = self._inputs
        if (c is not None and c[0] is lim and c[1] is R.joint_min and c[2] is R.joint_max and c[3] is R.v_max
                and c[4] is R.tau_max):
            return c[5]
        if lim is None or not lim.joints:
            out = (None, 0.0, self._tau_hi())
        else:
            old = self._bounds_key
            if (old is None or old[0] is not R.joint_min or old[1] is not R.joint_max or old[2] is not R.v_max
                    or old[3] != lim.horizon or old[4] is not lim):
                self._joint_bounds(q, v, lim.horizon)
            out = (self._bounds_pack, float(lim.horizon), self._tau_hi())
        self._inputs = (lim, R.joint_min, R.joint_max, R.v_max, R.tau_max, out)  # Limits is frozen: identity suffices
        return out

    def kernel_limits(self, q: np.ndarray, v: np.ndarray) -> tuple:
        """This step's limits as the compiled steps take them: (has_box, bounds (4, n) = (q_min, q_max,
        v_max), horizon [s], has_tau, τ_hi (n,) = tau_scale · τ_max), with zeros in place of what is
        off. The same tuple while the limits and the robot's bounds stay (validated when they change)."""
        box, horizon, hi = self._limit_inputs(q, v)
        c = self._kernel_limits
        if c is None or c[0] is not box or c[1] != horizon or c[2] is not hi:
            zeros = np.zeros((4, self.robot.nv))
            out = (box is not None, zeros if box is None else box, float(horizon), hi is not None,
                   zeros[0] if hi is None else hi)
            c = self._kernel_limits = (box, horizon, hi, out)
        return c[3]

    def solve_stacked(self, st: RobotState, L: np.ndarray, A: np.ndarray, b: np.ndarray, w: np.ndarray,
                       offs: np.ndarray, G: np.ndarray, c: np.ndarray, solver: PriorityQP | None = None
                       ) -> StackSolution:
        """:meth:`solve` on trusted rows already stacked (A, b, w and the (K+1,) offsets)."""
        lb, ub, hi = self.limit_args(st.q, st.v)
        Gm = l = u = None
        if hi is not None:
            Gm, l, u = qp_kernels.torque_rows(G, c, hi, True)  # the rows −τ_hi − c ≤ G q̈ ≤ τ_hi − c
        rows = self.collision_rows(st.q, st.v, self._time)
        if rows is not None:
            Gm = rows[0] if Gm is None else np.vstack([Gm, rows[0]])
            l = rows[1] if l is None else np.concatenate([l, rows[1]])
            u = rows[2] if u is None else np.concatenate([u, rows[2]])
        solver = self.solver if solver is None else solver
        return solver.solve_trusted(A, b, w, offs, L if self.metric == "H" else None, lb, ub, Gm, l, u,
                                    None if lb is None else self._velocity_box(st.v))

    def _brake(self) -> np.ndarray | None:
        """The braking deceleration (n,) [rad/s²] of the viable joint bounds (:class:`Limits`), ``None`` under
        the horizon rule. The default, ½·tau_scale·τ_max,i / max_q H_ii(q) over 64 seeded configurations
        within the limits, is computed once per robot and limits."""
        lim, R = self.limits, self.robot
        if lim is None or lim.rule == "horizon":
            return None
        cache = self._brake_cache
        if cache is not None and cache[0] is lim and cache[1] is R.tau_max:
            return cache[2]
        if lim.brake is not None:
            brake = np.broadcast_to(np.asarray(lim.brake, dtype=float), (R.nv,)).copy()
        else:
            brake = 0.5 * lim.tau_scale * R.tau_max / _max_inertia_diagonal(R)
        self._brake_cache = (lim, R.tau_max, brake)
        return brake

    def _velocity_box(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocity part (lb_v, ub_v) of this step's joint box (``qp.kernels.velocity_bounds``): what best
        effort gives up only after the position bounds (``PriorityQP.solve``'s outer box)."""
        n = self.robot.nv
        lb, ub = np.empty(n), np.empty(n)
        qp_kernels.velocity_bounds(v, self._bounds_args[2], float(self.limits.horizon), lb, ub)  # type: ignore[union-attr]
        return lb, ub

    def softened_event(self, t: float, softened) -> str:
        """The event of a step whose joint bounds best effort softened (``StackSolution.softened``): each
        joint by name, which bound (position: the box gave way within the velocity bounds; velocity: those
        too), the bound and the q̈ used [rad/s²]; the torque limits held."""
        names = self.robot.joint_names
        parts = [f"{names[b.index]} {'position' if b.box == 'inner' else 'velocity'} "
                 f"{'q̈ >= ' if b.side == 'lower' else 'q̈ <= '}{b.bound:.4g} -> {b.value:.4g} rad/s²" for b in softened]
        return f"joint bounds softened at t = {t:.4f} s (torque limits kept): " + ", ".join(parts)


def _max_inertia_diagonal(robot: RobotModel, samples: int = 64) -> np.ndarray:
    """max_q H_ii(q) (nv,) [kg·m²] over ``samples`` configurations drawn (seeded) within the joint limits
    (unbounded joints: ±π), the start of the viable bounds' default braking capability."""
    rng = np.random.default_rng(0)
    worst = np.zeros(robot.nv)
    for _ in range(samples):
        st = robot.state(robot.random_configuration(rng))
        worst = np.maximum(worst, np.diag(st.H))
    return worst
