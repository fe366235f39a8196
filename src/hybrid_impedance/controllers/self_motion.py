r"""AHIC with self-motion stabilisation (docs/theory.md §6, Patel & Shadpey §4.3.3).

Each task's impedance is integrated online as a target trajectory (the
augmented Cartesian target, ACT) from the measured start, reference
velocities and accelerations follow from it,

.. math::
    \dot Z_r = \dot Z_t - \Lambda_z (Z - Z_t), \qquad \ddot Z_r = \ddot Z_t - \Lambda_z(\dot Z - \dot Z_t),

joint references :math:`\dot q_r, \ddot q_r` come from the same prioritised,
singularity-robust stack at the velocity and acceleration level, and the
Slotine–Li law damps the sliding variable :math:`s = \dot q - \dot q_r`, which
contains the self-motion:

.. math::
    \tau = H\ddot q_r + C(q,\dot q)\dot q_r + g + f(\dot q) - K_D s + J_e^T F_e + J_c^T F_{ze}.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import lapack

from .._validation import as_gain, positive
from ..errors import InvalidParameter
from ..linalg import ARENA_HEAD, cholesky, fit_arena, mv, new_arena
from ..model import RobotModel, RobotState
from ..model.state import tip_dynamics
from ..qp import LevelSpec, PriorityQP, StackSolution
from ..qp import kernels as qp_kernels
from ..status import OK
from ..subspaces import (
    Metric,
    NullSpaceBasis,
    canonical_null_space_basis,
    compute_drifts,
    compute_extended_task_space,
    compute_null_space_basis,
    damping_from_sigma,
    weighted_sigma_min,
)
from ..tasks import GradientTask, HybridTask, Task, TaskContext, TaskKinematics, trusted_context, trusted_kinematics
from ..tasks import kernels as task_kernels
from ..tasks.stack import DEFAULT_LIMITS, Limits
from . import _self_motion_kernel
from .ahic import _NO_FORCE, AHIC, _stack_layout, best_effort_events
from .base import ControlStep

__all__ = ["AHICSelfMotion", "JointReference", "References", "TargetState"]

_NO_MATRIX = np.zeros((1, 1))
#: The self-motion level's damping (σ₀, λ_max of ``damping_from_sigma``) and its SVDs' tolerance.
_SM_SIGMA0, _SM_LAMBDA_MAX = 1e-3, 0.05
_POTRS = lapack.dpotrs


def _cho_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """H⁻¹ b from the lower Cholesky factor L of H (LAPACK potrs)."""
    x, info = _POTRS(L, b, lower=1)
    if info != 0:  # pragma: no cover - L comes from a successful potrf
        raise np.linalg.LinAlgError(f"potrs failed (info {info})")
    return x


@dataclass
class TargetState:
    """The integrated target (z_t, ż_t) of one task (ACT, docs/theory.md §6.2)."""

    z: np.ndarray
    zdot: np.ndarray


@dataclass(frozen=True)
class References:
    """Joint references of one step: q̇_r (nv,), q̈_r (nv,) and the solutions that produced them."""

    qd_r: np.ndarray
    qdd_r: np.ndarray
    #: the velocity stack's solution (``None`` when the compiled step solved it in closed form)
    velocity: StackSolution | None = None
    acceleration: StackSolution | None = None
    extras: dict = field(default_factory=dict)
    #: the law's torque (nv,) [Nm] when the compiled step computed it (``None``: the law computes it)
    tau: np.ndarray | None = None


class JointReference:
    r"""A joint-space reference pair with :math:`\ddot q_r = \tfrac{d}{dt}\dot q_r` exactly:
    :math:`\dot q_r = \dot q_d - \Lambda(q - q_d)`, :math:`\ddot q_r = \ddot q_d - \Lambda(\dot q - \dot q_d)`
    (docs/theory.md §6.6) — for tests of passivity and joint-space tracking.

    Args:
        trajectory: ``f(t) -> (q_d, q̇_d, q̈_d)``: q_d a configuration (nq,) [rad], q̇_d, q̈_d (nv,) [rad/s, rad/s²]
            (q − q_d is ``RobotModel.difference(q_d, q)``: the vector difference when nq = nv).
        gain: Λ > 0 [1/s], scalar or (nv,).
    """

    def __init__(self, trajectory, gain: object = 5.0):
        self.trajectory = trajectory
        self.gain = gain

    def __call__(self, t: float, st: RobotState) -> References:
        qd, qd_dot, qd_ddot = (np.asarray(x, dtype=float) for x in self.trajectory(t))
        lam = as_gain("gain", self.gain, st.robot.nv)
        e = st.q - qd if st.robot.nq == st.robot.nv else st.robot.difference(qd, st.q)
        return References(qd_r=qd_dot - lam @ e, qdd_r=qd_ddot - lam @ (st.v - qd_dot))


def _vec(x: object) -> np.ndarray:
    """x as a contiguous float64 array (the compiled law's operands)."""
    return np.ascontiguousarray(x, dtype=np.float64)


class AHICSelfMotion(AHIC):
    r"""AHIC with self-motion stabilisation (Slotine–Li form; docs/theory.md §6).

    Args:
        robot: the controller's model of the arm (may differ from the simulated one).
        main, tasks, damping, metric, limits: as :class:`AHIC`.
        K_D: damping of the sliding variable s: a joint-space gain [N·m·s/rad] (scalar,
            (nv,) or (nv, nv), PD), or ``("H", k)`` for K_D = k H(q) [1/s]: dynamically
            consistent, so damping the self-motion part of s exerts no acceleration in the
            task space (the Lyapunov argument of docs/theory.md §6.5 holds for any PD K_D(q)).
        reference_gain: Λ_x = Λ_z > 0 [1/s] of the reference trajectories.
        friction: optional (viscous (nv,), Coulomb (nv,)) joint friction f(q̇) = D q̇ + F_c sign(q̇)
            the law compensates [N·m·s/rad, N·m].
        reference: replace the task-space references by a callable ``(t, state) -> References``
            (e.g. :class:`JointReference`).

    How close q̈_r is to d/dt q̇_r (the passivity condition, docs/theory.md §6.6): with
    only the main task active it is exact up to the damping — the acceleration
    level uses the drift at q̇_r, :math:`\dot J_e \dot q_r`, and a lowest level
    :math:`J_N \ddot q = -\dot J_N \dot q_r` with the analytic :math:`\dot J_N`. An
    active additional task other than a gradient task uses its drift at q̇
    (:math:`\dot J_c\dot q`) instead of at q̇_r, a mismatch :math:`\dot J_c s` that
    vanishes with s; active damping or inequalities make the resolution map
    nonlinear, and the remaining mismatch enters as a bounded disturbance of
    :math:`H\dot s + Cs + K_Ds = 0`. A gradient task (posture, manipulability) fills the
    null space at both levels, so the mismatch on the self-motion part does not vanish
    with s: s is then only ultimately bounded (a lag behind the gradient flow).

    ``last.extras`` holds :class:`AHIC`'s entries for the acceleration stack, and ``qd_r``,
    ``qdd_r`` (nv,) and ``velocity_qp`` (1.0 when the velocity stack needed ProxQP this step).
    """

    def __init__(self, robot: RobotModel, main: HybridTask, tasks: Sequence[Task | Sequence[Task]] = (), *,
                 K_D: object = 50.0, reference_gain: float = 20.0, damping: object = "auto", metric: str = "H",
                 limits: Limits | None = DEFAULT_LIMITS, friction: tuple[object, object] | None = None,
                 reference=None, on_infeasible: str = "best_effort", safety=None) -> None:
        if limits is not None and limits.collisions is not None:
            raise InvalidParameter("limits.collisions", "a CollisionModel",
                                   f"None for {type(self).__name__} (its stacks bound q̈_r; the collision rows act on "
                                   "AHIC's q̈: use hi.AHIC, or a CollisionTask on a level)")
        super().__init__(robot, main, tasks, damping=damping, metric=metric, limits=limits,
                         on_infeasible=on_infeasible, safety=safety)
        if isinstance(K_D, tuple) and len(K_D) == 2 and K_D[0] == "H":
            self._kd_inertia = positive("K_D[1]", K_D[1])
            self.K_D = None
        else:
            self._kd_inertia = None
            self.K_D = as_gain("K_D", K_D, robot.nv)
        self.reference_gain = positive("reference_gain", reference_gain)
        self.friction = None
        if friction is not None:
            fv, fc = friction
            self.friction = (np.broadcast_to(np.asarray(fv, float), (robot.nv,)).copy(),
                             np.broadcast_to(np.asarray(fc, float), (robot.nv,)).copy())
        self.reference = reference
        levels = self.stack.levels
        specs = [replace(s) for s in self.stack.solver.levels]
        self._vel_solver = PriorityQP(robot.nv, specs, on_infeasible=on_infeasible)  # type: ignore[arg-type]
        acc_specs = [*specs, LevelSpec("self_motion")]
        self._acc_solver = PriorityQP(robot.nv, acc_specs, on_infeasible=on_infeasible)  # type: ignore[arg-type]
        self._null = NullSpaceBasis("J_e")
        # one SVD cache for both stacks and the self-motion level: they whiten the same main-task rows
        self._acc_solver.share_svd_cache(self._vel_solver)
        self._svd_cache = self._vel_solver.kernel_params()[2]
        self._caches = (self._svd_cache,)
        self._packed_cache: tuple | None = None  # (plan, its packed layout) of _packed_layout
        self._arena = new_arena()  # the compiled stages' intermediate arrays (grown to fit between steps)
        self._levels = levels
        # the compiled stages: the whole step ("step") unless a subclass changes the torque model, the
        # law or the damping; both stacks around its Python torque model ("stages") if only that changes
        cls = type(self)
        same = [getattr(cls, k) is getattr(AHICSelfMotion, k) for k in ("_law", "_damping", "_friction")]
        if cls._self_motion_rows is not AHICSelfMotion._self_motion_rows:
            self._compiled: str | None = None
        elif cls._torque_affine is AHICSelfMotion._torque_affine and all(same):
            self._compiled = "step"
        else:
            self._compiled = "stages"
        # the task rows compiled too (library tasks): in the whole step (_self_motion_kernel.self_motion_task_step), or
        # with the velocity stack before a torque model from Python (_self_motion_kernel.self_motion_task_front)
        own = ("_references", "_target_kin", "_step", "_main_rows", "_rate_offset", "_target_kin_steps",
               "_references_compiled")
        self._fused = self._compiled is not None and all(getattr(cls, k) is getattr(AHICSelfMotion, k) for k in own)
        self._friction_pack = np.zeros((2, robot.nv))
        self._sm_params = np.array([_SM_SIGMA0, _SM_LAMBDA_MAX])
        self._no_vec, self._no_rows = np.zeros(0), np.zeros((0, robot.nv))
        self._no_gain, self._no_basis = np.zeros((robot.nv, robot.nv)), np.zeros((robot.nv, 0))
        self.reset()

    def reset(self) -> None:
        super().reset()
        for solver in (self._vel_solver, self._acc_solver):  # (their SVD cache is shared)
            solver.reset()
        self._targets: dict[str, TargetState] = {}
        self._t_prev: float | None = None
        self._null.reset()
        self._declined = False  # the whole compiled step declined this step (its stacks need ProxQP)
        self._V_sm: np.ndarray | None = None  # the self-motion level's null-space basis V of J
        self._vbox: tuple = (None, None)  # (v_max, −v_max) of the velocity stack's box

    # -- augmented targets (ACT) ------------------------------------------

    def _target_kin(self, task: Task, kin: TaskKinematics, t: float, dt: float) -> tuple[TargetState, np.ndarray]:
        """Advance the task's target state by one control period; returns (state, z̈_t)."""
        tgt = self._targets.get(task.name)
        if tgt is None:  # start from the measured state (docs/theory.md §6.2)
            tgt = TargetState(np.atleast_1d(np.asarray(kin.z, float)).copy(), np.asarray(kin.zdot, float).copy())
            self._targets[task.name] = tgt
        elif dt > 0 and type(task) is HybridTask:
            z, zdot = tgt.z.copy(), tgt.zdot.copy()  # new arrays, as the step-by-step update makes
            zdd = task.advance_target(z, zdot, t, dt, self._forces)
            if zdd is not None:
                tgt.z, tgt.zdot = z, zdot
                return tgt, zdd
            return self._target_kin_steps(task, kin, tgt, t, dt)
        elif dt > 0:
            return self._target_kin_steps(task, kin, tgt, t, dt)
        at = trusted_kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)
        zdd = np.asarray(task.target(at, t, self._forces), float)
        return tgt, zdd

    def _target_kin_steps(self, task: Task, kin: TaskKinematics, tgt: TargetState, t: float,
                          dt: float) -> tuple[TargetState, np.ndarray]:
        """The target update of :meth:`_target_kin` by the task's own :meth:`~Task.target`."""
        at = trusted_kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)  # kin at the target
        zdd_prev = _vec(task.target(at, t - dt, self._forces))
        z, zdot = _vec(tgt.z).copy(), _vec(tgt.zdot).copy()  # new arrays, as the compiled update makes
        task_kernels.target_euler(z, zdot, zdd_prev, self._rate_offset(task, zdot.shape[0], t), float(dt))
        tgt.z, tgt.zdot = z, zdot  # semi-implicit Euler at the control rate (docs/theory.md §6.2)
        at = trusted_kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)
        zdd = np.asarray(task.target(at, t, self._forces), float)
        return tgt, zdd

    @staticmethod
    def _rate_offset(task: Task, m: int, t: float) -> np.ndarray:
        """r (m,) of ż = ż_t − r for the coordinate z: E Ẋ_d(t) for a hybrid task (z = X − X_d), zeros else."""
        if isinstance(task, HybridTask):
            return _vec(task.embedding @ task.desired_pva(t)[1])  # Ẋ_d = desired(t)[1]
        return np.zeros(m)

    def _references(self, ctx: TaskContext, rows, L: np.ndarray | None = None) -> References:
        """q̇_r and q̈_r of this step (docs/theory.md §6.3, §6.6); L: the lower Cholesky factor
        of H (computed here when not given).

        Every active task contributes the same rows A to both stacks: at the velocity level
        A q̇ = Ż_r − (ż − A q̇) (the explicit time rate, e.g. a moving obstacle's, stays out),
        at the acceleration level A q̈ = Z̈_r − drift, the drift of the hybrid tasks taken at
        q̇_r (J̇ q̇_r), of the others at q̇. The compiled stages (``_self_motion_kernel.self_motion_step``,
        or ``closed_form_stack`` and ``acceleration_stage`` around an overridden
        :meth:`_torque_affine`) solve both; :meth:`_references_reference` when they decline.
        """
        st, t = ctx.state, ctx.t
        if L is None:
            L = cholesky(st.H)
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        n = self.robot.nv
        lam = self.reference_gain
        v = st.v
        As, bvs, bas, ws, hybrid = [], [], [], [], []
        offs = [0]
        m = 0
        active_names = set()
        for level in rows:
            for task, r, kin in level:
                if r is None:
                    continue
                active_names.add(task.name)
                A = r.A
                if isinstance(task, GradientTask):
                    qd0 = kin.extras.get("qd0")  # q̇₀ = gain · H⁻¹ ∇w, from the task's kinematics when given
                    bv = A @ (task.gain * _cho_solve(L, task.gradient(st)) if qd0 is None else qd0)
                    ba = np.zeros(A.shape[0])  # drift 0
                else:
                    tgt, zdd_t = self._target_kin(task, kin, t, dt)
                    # Ż_r = Ż_t − Λ(Z − Z_t), Z̈_r = Z̈_t − Λ(Ż − Ż_t) (docs/theory.md §6.3); for the main task
                    # z = X − X_d and the target state holds X_t − X_d, so z − z_t = X − X_t
                    bv, ba = np.empty(A.shape[0]), np.empty(A.shape[0])
                    _self_motion_kernel.reference_targets(
                        (_vec(np.atleast_1d(kin.z)), _vec(kin.zdot), _vec(A @ v)),
                        (_vec(tgt.z), _vec(tgt.zdot), _vec(zdd_t)), float(lam), bv, ba)
                    if isinstance(task, HybridTask):
                        hybrid.append((m, task))
                    else:
                        ba = ba - np.asarray(kin.drift, float)
                As.append(A)
                bvs.append(bv)
                bas.append(ba)
                ws.append(r.weights)
                m += A.shape[0]
            offs.append(m)
        for name in list(self._targets):  # a task that deactivated restarts from the measured state
            if name not in active_names:
                del self._targets[name]
        offs_a = np.array(offs, dtype=np.int64)
        if As:
            A, bv, ba, w = np.concatenate(As), np.concatenate(bvs), np.concatenate(bas), np.concatenate(ws)
        else:
            A, bv, ba, w = np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros(0)
        J, Jdot = self._main_rows(st)
        Dh = np.zeros((m, n))  # the hybrid tasks' J̇ rows: their drift J̇ q̇_r once q̇_r is known
        for row, task in hybrid:
            Dh[row: row + J.shape[0]] = Jdot if task is self.main else self._main_rows(st, task)[1]
        ref = self._references_compiled(st, L, A, bv, ba, Dh, w, offs_a, J, Jdot)
        if ref is None:
            ref = self._references_reference(st, L, A, bv, ba, Dh, w, offs_a)
        return ref

    def _main_rows(self, st: RobotState, task: HybridTask | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(J, J̇) (m, n) of a hybrid task's rows (the main task's by default): T J_tip[rows], T J̇_tip[rows]."""
        main = self.main if task is None else task
        return main.rows_of(st.tip_jacobian, st.tip_jacobian_dot)

    def _references_compiled(self, st, L, A, bv, ba, Dh, w, offs, J, Jdot) -> References | None:
        """Both stacks by the compiled stages; ``None`` when they do not apply or decline (the
        caller then runs :meth:`_references_reference`, which does what these skipped)."""
        vs, acs = self._vel_solver, self._acc_solver
        n, me = self.robot.nv, J.shape[0]
        prev = self._V_sm if n > me else self._no_basis
        declined, self._declined = self._declined, False
        if (declined or self._compiled is None or not (vs.compiled and acs.compiled)
                or prev is None or prev.shape != (n, n - me)):
            return None
        t0 = time.perf_counter()
        H_metric = self.stack.metric == "H"
        Lm = L if H_metric else _NO_MATRIX
        lb, ub, hi = self.stack.limit_args(st.q, st.v)
        has_box, has_tau = lb is not None, hi is not None
        if not has_box:
            lb = ub = self._no_vec
        if not has_tau:
            hi = self._no_vec
        qd_r, qdd_r, V = np.empty(n), np.empty(n), np.empty((n, n - me))
        vparams, aparams, ar = vs.kernel_params(), acs.kernel_params(), self._arena
        rows, level = (A, bv, ba, Dh, w, offs), (J, Jdot, Lm, H_metric, st.C, H_metric)
        sm, box, torque = (prev, self._sm_params), (has_box, lb, ub), (hi, has_tau)
        if self._compiled == "step":
            tau = np.empty(n)
            K_D, kd = (self._no_gain, self._kd_inertia) if self.K_D is None else (self.K_D, 0.0)
            fr = self._friction_pack
            if self.friction is not None:
                fr[0], fr[1] = self.friction
            status = _self_motion_kernel.self_motion_step(
                rows, (st.H, st.C, st.g, st.v), level, sm, (self._vmax(), vparams, aparams[1]), aparams, box,
                (K_D, kd, self._ff, fr, self.friction is not None), torque, (qd_r, qdd_r, tau, V), self._caches, ar)
        else:  # an overridden torque model (AdaptiveAHIC): G, c from Python between the stages
            vmax = self._vmax()
            ar[0] = ARENA_HEAD  # rewind: the stages below continue on it
            status = qp_kernels.closed_form_stack(
                (A, bv, w, offs), (Lm, H_metric), vparams[0],
                (True, self._vbox[1], vmax, self._no_rows, self._no_vec, self._no_vec, self._no_rows, self._no_vec),
                aparams[1],
                (qd_r, *vparams[3][:2]), self._svd_cache, ar)
            if status == OK:
                G, c = self._torque_affine(st, qd_r)
                status = _self_motion_kernel.acceleration_stage(
                    qd_r, rows, level, sm, aparams, box, (G, c, hi, has_tau), (qdd_r, V), self._caches, ar)
            tau = None
        if ar[1] > ar.shape[0]:
            self._arena = fit_arena(ar)
        if status != OK:
            return None
        share = (time.perf_counter() - t0) / len(acs.names)  # the call split over the reported levels
        if n > me:
            self._V_sm = V
        qd_r.flags.writeable = False  # as the solution objects' x
        asol = acs.closed_form_result(qdd_r, share)
        # the velocity stack took the closed form: nothing of it is reported (velocity=None, velocity_qp 0)
        return References(qd_r=qd_r, qdd_r=qdd_r, velocity=None, acceleration=asol, tau=tau)

    def _vmax(self) -> np.ndarray:
        """v_max (n,) [rad/s]: the velocity stack's box is −v_max ≤ q̇_r ≤ v_max."""
        vmax = self.robot.v_max
        if self._vbox[0] is not vmax:
            self._vbox = (vmax, -vmax)
        return vmax

    def _references_reference(self, st, L, A, bv, ba, Dh, w, offs) -> References:
        """Both stacks through :class:`PriorityQP` (ProxQP where the closed form declines) and the
        reference self-motion level (docs/theory.md §6.3, §6.6); arguments as stacked by :meth:`_references`."""
        # joint velocity references never exceed the velocity limits (a nearly dependent task pair would
        # otherwise ask for hundreds of rad/s where the metric's damping threshold is not reached)
        vmax = self._vmax()
        Lm = L if self.stack.metric == "H" else None
        vsol = self._vel_solver.solve_trusted(A, bv, w, offs, Lm, self._vbox[1], vmax, None, None, None)
        qd_r = vsol.x
        # acceleration level: drifts at q̇_r for the hybrid tasks, at q̇ for the others (docs/theory.md §6.6)
        b = ba - Dh @ qd_r if Dh.shape[0] else ba
        J_N, b_N = self._self_motion_rows(st, qd_r, L)
        if J_N.shape[0]:
            A = np.vstack([A, J_N])
            b = np.concatenate([b, b_N])
            w = np.concatenate([w, np.ones(J_N.shape[0])])
        offs = np.append(offs, A.shape[0]).astype(np.int64)
        H_t, c = self._torque_affine(st, qd_r)
        asol = self.stack.solve_stacked(st, L, A, b, w, offs, H_t, c, solver=self._acc_solver)
        return References(qd_r=qd_r, qdd_r=asol.x, velocity=vsol, acceleration=asol)

    def _self_motion_rows(self, st: RobotState, qd_r: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""(J_N, −J̇_N q̇_r) of the lowest level by the compiled kernel (the reference computation,
        :meth:`_self_motion_level`, on the first step, after a reset and if the kernel declines)."""
        J, Jdot = self._main_rows(st)
        n, m = self.robot.nv, J.shape[0]
        prev = self._V_sm
        if n == m or prev is None or prev.shape != (n, n - m):
            lev = self._self_motion_level(st, qd_r)
            return lev[0], lev[1]
        r = n - m
        V, J_N, h_N = np.empty((n, r)), np.empty((r, n)), np.empty(r)
        H_metric = self.stack.metric == "H"
        ok = _self_motion_kernel.self_motion_level(
            J, Jdot, (L, H_metric, st.H_dot if H_metric else _NO_MATRIX, H_metric), qd_r, prev, self._sm_params,
            (V, J_N, h_N), self._caches, None)
        if not ok:  # pragma: no cover - a non-converged Jacobi sweep
            lev = self._self_motion_level(st, qd_r)
            return lev[0], lev[1]
        self._V_sm = V
        return J_N, -h_N

    def _self_motion_level(self, st: RobotState, qd_r: np.ndarray):
        r"""Lowest level :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task (docs/theory.md §6.6)."""
        main = self.main
        rows_ = list(main.task_rows)
        J = main.transform @ st.tip_jacobian[rows_]
        n, m = self.robot.nv, J.shape[0]
        if n == m:
            return (np.zeros((0, n)), np.zeros(0), np.ones(0))
        Jdot = main.transform @ st.tip_jacobian_dot[rows_]
        Hm = Metric.from_cholesky(st.H_cho)
        W = Hm if self.stack.metric == "H" else Metric.identity(n)
        # the null-space basis, transported from the previous step's (canonical after a reset)
        V = self._V_sm = compute_null_space_basis(J, self._V_sm if self._V_sm is not None
                                                  and self._V_sm.shape == (n, n - m) else None)
        lam = damping_from_sigma(weighted_sigma_min(J, W), threshold=_SM_SIGMA0, lambda_max=_SM_LAMBDA_MAX)
        ets = compute_extended_task_space(J, W, Hm, V, np.zeros((0, m)), np.eye(m), damping=lam)
        dr = compute_drifts(ets, Jdot, qd_r, Wdot=st.H_dot if self.stack.metric == "H" else None)
        return (ets.J_N, -dr.h_N, np.ones(n - m))

    def _torque_affine(self, st: RobotState, qd_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, c) with τ = G q̈_r + c for the law's torque (the torque-limit rows, docs/theory.md §9.2):
        G = H, c = C q̇_r + g − K_D s + J_eᵀF_e + f(q̇) (``_self_motion_kernel.torque_offset``)."""
        damp = self._damping(st, st.v - qd_r)
        c = _self_motion_kernel.torque_offset(mv(st.C, _vec(qd_r)), st.g, self._friction(st.v), _vec(damp),
                                              _vec(self._ff), np.empty(self.robot.nv))
        return st.H, c

    def _friction(self, v: np.ndarray) -> np.ndarray:
        """f(q̇) = F_v q̇ + F_c sign(q̇) (nv,) [N·m] (``_self_motion_kernel.friction_torque``; zeros without friction)."""
        fr = self._friction_pack
        if self.friction is not None:
            fr[0], fr[1] = self.friction
        return _self_motion_kernel.friction_torque(fr, self.friction is not None, _vec(v), np.empty(self.robot.nv))

    # -- control law ------------------------------------------------------

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Torque (nv,) [Nm] (docs/theory.md §6.5)."""
        t0 = time.perf_counter()
        self._t_now = float(t)
        if self._fused and self.reference is None:
            plan = self._compiled_plan()
            if plan is not None:
                tau = self._compute_fused(t, q, v, forces, plan, t0)
                if tau is not None:
                    return tau
        st = self._state(q, v)
        L = cholesky(st.H)
        self._forces = forces
        ctx = trusted_context(t, st, forces)
        rows = self.stack.rows_trusted(ctx, L, targets=False)  # the references set their own targets
        self._ff = self._feedforward(rows)
        ref = self.reference(t, st) if self.reference is not None else self._references(ctx, rows, L)
        s = st.v - ref.qd_r
        tau = ref.tau if ref.tau is not None else self._law(st, ref, s)
        self._last = self._step(t, st, rows, ref, s, tau, time.perf_counter() - t0)
        return tau

    def _compute_fused(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray, plan, t0: float
                       ) -> np.ndarray | None:
        """:meth:`_compute` in one compiled call (``_self_motion_kernel.self_motion_task_step``) for the library's
        own tasks (:meth:`AHIC._compiled_plan`): the rows, integrated target, both stacks and the law of
        the reference path, which runs instead (``None`` returned, nothing changed) when the main task's M is
        not diagonal or a stack needs ProxQP. On the first step after a reset the self-motion level's basis is
        aligned to the canonical one (``subspaces.canonical_null_space_basis``, the reference path's first)."""
        vs, acs = self._vel_solver, self._acc_solver
        main, stack = self.main, self.stack
        n, m = self.robot.nv, main.m
        prev = self._V_sm if n > m else self._no_basis
        if (prev is not None and prev.shape != (n, n - m)) or not (vs.compiled and acs.compiled):
            return None
        args, needs_state = self._step_args(plan, q, v), self._fused_needs_state()
        if args.ready and not needs_state:  # the Pinocchio terms, no state
            st, (x, R, J6, dJ6, H, C, g) = None, tip_dynamics(self.robot, self.workspace, q, v)
        else:
            terms = self._compiled_terms(q, v, plan, dynamics=True, state=needs_state)
            if terms is None:
                return None
            st, (x, R, J6, dJ6, H, C, g) = terms
        if prev is None:  # after a reset: the canonical basis, as the reference path's first
            prev = canonical_null_space_basis(main.rows_of(J6, dJ6)[0])
        if args.ready:  # the constants of args
            grad = args.gradient_rows()
            main_params, limits, (R_d, theta_d) = args.consts[0], args.stack[2], args.orientation
            aparams, vel = args.more
        else:
            grad = self._gradient_inputs(plan, st)
            main_params, limits = main.kernel_params(), stack.kernel_limits(q, v)
            R_d, theta_d = main.orientation_target()
            aparams, vel = self._constant_args()
        tgt = self._targets.get(main.name)
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        if tgt is None:
            mode, zt, zdt = 0, np.empty(m), np.empty(m)
        else:  # new arrays, as the reference path's update makes
            mode, zt, zdt = (2 if dt > 0 else 1), tgt.z.copy(), tgt.zdot.copy()
        pva = main.desired_pva(t)
        pva_prev = main.desired_pva(t - dt) if mode == 2 else pva
        if args.force is not None:
            Fd = Fd_prev = args.force
        else:
            Fd = main.desired_force(t)
            Fd_prev = main.desired_force(t - dt) if mode == 2 else Fd
        tau, V, P = np.empty(n), np.empty((n, n - m)), len(plan.gradient)
        packed = self._packed_layout(plan)
        if packed is not None:  # the kernel writes its results into this step's diagnostics vector
            layout, o, _, more = packed
            values = layout.new_values()
            err, ferr, gval = values[o[0] : o[0] + m], values[o[1] : o[1] + m], values[o[2] : o[2] + P]
            qd_r, qdd_r = values[more["qd_r"] : more["qd_r"] + n], values[o[3] : o[3] + n]
        else:
            values, qd_r, qdd_r = None, np.empty(n), np.empty(n)
            err, ferr, gval = np.empty(m), np.empty(m), np.empty(P)
        f0 = forces[0] if forces.size else _NO_FORCE
        state = (H, C, g, J6, dJ6, self.robot.joint_positions(q), v, x, R, f0)  # the joints' coordinates (bounds)
        target = (pva, pva_prev, R_d, theta_d, Fd, Fd_prev, mode, float(dt), self.reference_gain, zt, zdt)
        grads, has_L = (plan.gkind, grad, plan.offs), stack.metric == "H"
        ar = self._arena
        k0 = time.perf_counter()
        if self._compiled == "step":
            K_D, kd = (self._no_gain, self._kd_inertia) if self.K_D is None else (self.K_D, 0.0)
            fr = self._friction_pack
            if self.friction is not None:
                fr[0], fr[1] = self.friction
            tables, diag = self._qp_bundle(limits, values, packed)
            status = _self_motion_kernel.self_motion_task_step(
                state, main_params, target, grads, vel, aparams, limits,
                (K_D, kd, fr, self.friction is not None), (has_L, prev, self._sm_params),
                (qd_r, qdd_r, tau, err, ferr, gval, V, diag), (self._caches, ar), tables)
        else:  # a torque model of its own (AdaptiveAHIC): from Python between the stages
            qp = self._qp_bundle(limits, values, packed)
            status, record = _self_motion_kernel.self_motion_task_front(
                state, main_params, target, grads, vel, limits, has_L, (qd_r, err, ferr, gval, qp[1]),
                (self._caches, ar), qp[0])
            front = (record, plan.offs)
            if status == OK:
                self._forces = forces
                status, tau = self._fused_stage(st, q, v, C, qd_r, front, (
                    has_L, prev, limits[0], limits[4], limits[3], qdd_r, V, qp))
        if ar[1] > ar.shape[0]:
            self._arena = fit_arena(ar)
        if status != OK:
            self._declined = True  # the same stacks would decline in the compiled stages: skip them
            return None
        k1 = time.perf_counter()
        self._t_prev = t
        targets = self._targets
        if tgt is None:
            targets[main.name] = TargetState(zt, zdt)
        elif mode == 2:
            tgt.z, tgt.zdot = zt, zdt
        if len(targets) > 1:  # only the main task has a target: the others deactivated
            for name in [k for k in targets if k != main.name]:
                del targets[name]
        if n > m:
            self._V_sm = V
        self._forces = forces
        share = (k1 - k0) / len(acs.names)  # the call split over the reported levels
        if packed is not None:
            return self._packed_step(t, st, q, v, forces, plan, packed, values, tau, share, t0)
        qd_r.flags.writeable = False  # as the solution objects' x
        sol = acs.closed_form_result(qdd_r, share)
        s_ = v - qd_r
        if self._compiled != "step":
            tau = self._fused_law(st, q, v, qd_r, qdd_r, lambda: sol, s_, tau)
        errors = self._compiled_errors(plan, st, err, ferr, gval)
        errors["s"] = s_
        extras = self._compiled_extras(sol, qdd_r, share, time.perf_counter() - t0)
        extras.update(qd_r=qd_r.copy(), qdd_r=qdd_r.copy(), velocity_qp=0.0)
        self._extend_extras(extras)
        self._last = ControlStep(t, tau, errors, self._force_desired_rows(t, forces.shape[0], ()), extras, ())
        return tau

    def _qp_bundle(self, limits: tuple, values: np.ndarray | None, packed: tuple | None) -> tuple:
        """The QP bundle of a whole compiled step as its kernels take it (``_self_motion_kernel``'s ``qp``):
        (both solvers' QP tables in one :class:`~hybrid_impedance.bundle.Bundle` (:meth:`_qp_items`), (the step's
        diagnostics vector, its offsets, the index of ``velocity_qp``)); (``None``, ``None``) for a step without
        packed diagnostics or where a solver has no compiled levels (the reference path then solves a stack that
        needs a QP)."""
        if packed is None or not (self._vel_solver.compiled_levels and self._acc_solver.compiled_levels):
            return None, None
        return self._qp_tables(limits), (values, packed[1], packed[3]["velocity_qp"])

    def _qp_items(self, n_in: int, box: bool) -> tuple:
        """(the velocity solver's QP tables for its box, the acceleration solver's for n_in torque rows and the
        box or not), each :meth:`~hybrid_impedance.qp.PriorityQP.qp_tables`."""
        return self._vel_solver.qp_tables(0, True), self._acc_solver.qp_tables(n_in, box)

    def _packed_layout(self, plan) -> tuple | None:
        """(layout, kernel offsets, (time, share) entries, the further items' starts) of this plan's
        packed steps (``ahic._stack_layout`` over the acceleration stack's levels, with ``s``, ``qd_r``,
        ``qdd_r``, ``velocity_qp`` and a subclass's :meth:`_packed_extras`); ``None`` when a subclass
        extends the extras without saying how to pack them (its steps keep the dicts)."""
        cached = self._packed_cache
        if cached is not None and cached[0] is plan:
            return cached[1]
        mro = type(self).__mro__
        owner = [next(c for c in mro if name in c.__dict__) for name in ("_extend_extras", "_fill_packed_extras")]
        out = None
        if owner[0] is owner[1]:
            n = self.robot.nv
            layout, o, slots, more = _stack_layout(
                self.main.m, n, plan.keys, list(self._acc_solver.names), more_errors=(("s", n),),
                more_extras=(("qd_r", n), ("qdd_r", n), ("velocity_qp", "float"), *self._packed_extras()))
            out = (layout, o, slots, more)
        self._packed_cache = (plan, out)
        return out

    def _packed_extras(self) -> tuple[tuple[str, int], ...]:
        """(key, size) of a subclass's own array extras in a packed step (none here)."""
        return ()

    def _fill_packed_extras(self, values: np.ndarray, more: dict[str, int]) -> None:
        """Write :meth:`_packed_extras` into a packed step's ``values`` at their starts ``more`` (none here)."""

    def _packed_step(self, t: float, st: RobotState | None, q: np.ndarray, v: np.ndarray, forces: np.ndarray, plan,
                     packed: tuple, values: np.ndarray, tau: np.ndarray | None, share: float, t0: float) -> np.ndarray:
        """The end of :meth:`_compute_fused` for a packed step: the kernel wrote err, ferr, gval, q̇_r and
        q̈_r into ``values``; here the levels' ε and residuals, s = q̇ − q̇_r, the copies the extras hold,
        the times and a subclass's extras, then the step's :class:`ControlStep`."""
        layout, o, (s_time, s_share), more = packed
        acs, n, K = self._acc_solver, self.robot.nv, len(self._acc_solver.names)
        eps, res = acs.kernel_params()[3][:2]
        values[o[4] : o[4] + K] = eps
        values[o[5] : o[5] + K] = res
        qd_r = values[more["qd_r"] : more["qd_r"] + n]
        qdd_r = values[o[3] : o[3] + n]
        values[more["qdd_r"] : more["qdd_r"] + n] = qdd_r
        s_ = np.subtract(v, qd_r, out=values[more["s"] : more["s"] + n])
        g0 = o[2]
        for i, (task, kind) in enumerate(plan.gradient):
            if kind != 0:
                values[g0 + i] = task.value(st)
        if self._compiled != "step":  # (the solution object made only for a law that reads it)
            solution = lambda: acs.closed_form_result(qdd_r.copy(), share)  # noqa: E731
            tau = self._fused_law(st, q, v, qd_r.copy(), qdd_r.copy(), solution, s_.copy(), tau)
        self._fill_packed_extras(values, more)
        values[s_share] = share
        values[s_time] = time.perf_counter() - t0
        self._last = ControlStep.packed(t, tau, layout, values, self._force_desired_rows(t, forces.shape[0], ()),
                                        best_effort_events(t, values, o, self.stack))
        return tau  # type: ignore[return-value]

    def _fused_stage(self, st: RobotState | None, q: np.ndarray, v: np.ndarray, C: np.ndarray, qd_r: np.ndarray,
                     front: tuple, stage: tuple) -> tuple[int, np.ndarray | None]:
        """The acceleration stage of :meth:`_compute_fused` after ``_self_motion_kernel.self_motion_task_front``
        (``front`` = (its record, the rows' offsets)) for a torque model of the controller's own: (G, c) of
        :meth:`_torque_affine` (``st`` a :class:`RobotState`), the stack by
        ``_self_motion_kernel.acceleration_stage_after``. ``stage``: (has_L, previous basis, has_box, τ_hi,
        has_tau, q̈_r out, basis out, the QP bundle (tables, diag), each ``None`` without). Returns (status, τ or
        ``None``: by :meth:`_fused_law`)."""
        has_L, prev, has_box, tau_hi, has_tau, qdd_r, V, qp = stage
        record = front[0]
        at = _self_motion_kernel.front_starts(int(record[0]), int(record[1]), int(record[2]))
        self._ff = record[at[9] : at[10]].copy()  # J_eᵀ f₀ (the record is a view of the arena)
        G, c = self._torque_affine(st, qd_r)
        status = _self_motion_kernel.acceleration_stage_after(
            front, qd_r, (has_L, C), (prev, self._sm_params), self._acc_solver.kernel_params(), has_box,
            (G, c, tau_hi, has_tau), (qdd_r, V, qp[1]), (self._caches, self._arena), qp[0])
        return status, None

    def _fused_law(self, st: RobotState | None, q: np.ndarray, v: np.ndarray, qd_r: np.ndarray, qdd_r: np.ndarray,
                   solution: Callable[[], StackSolution], s: np.ndarray, tau: np.ndarray | None) -> np.ndarray:
        """The torque of a step by :meth:`_fused_stage` once it is taken (``tau`` when that gave one);
        ``solution()`` gives the acceleration stack's :class:`StackSolution` (made when asked)."""
        if tau is not None:
            return tau
        return self._law(st, References(qd_r=qd_r, qdd_r=qdd_r, acceleration=solution()), s)

    def _constant_args(self) -> tuple:
        """(the acceleration solver's kernel parameters, the velocity stage's (v_max, the velocity solver's
        kernel parameters, the acceleration solver's settings)) of the compiled step."""
        aparams = self._acc_solver.kernel_params()
        return aparams, (self._vmax(), self._vel_solver.kernel_params(), aparams[1])

    def _fused_needs_state(self) -> bool:
        """Whether :meth:`_fused_stage` reads a :class:`RobotState` (the whole compiled step does not)."""
        return self._compiled != "step"

    def _extend_extras(self, extras: dict) -> None:
        """Add a subclass's own entries to a step's extras (in place; none here)."""

    def _damping(self, st: RobotState, s: np.ndarray) -> np.ndarray:
        """K_D s [N·m] (``_self_motion_kernel.damping_times``)."""
        K_D, kd = (self._no_gain, self._kd_inertia) if self.K_D is None else (self.K_D, 0.0)
        return _self_motion_kernel.damping_times(st.H, K_D, kd, _vec(s))

    def _law(self, st: RobotState, ref: References, s: np.ndarray) -> np.ndarray:
        """τ = H q̈_r + C q̇_r + g + f(q̇) − K_D s + J_eᵀF_e (docs/theory.md §6.5;
        ``_self_motion_kernel.slotine_li_torque``)."""
        return _self_motion_kernel.slotine_li_torque(
            st.H, mv(st.C, _vec(ref.qd_r)), st.g, _vec(ref.qdd_r), self._friction(st.v), _vec(self._damping(st, s)),
            _vec(self._ff), np.empty(self.robot.nv))

    def _step(self, t, st, rows, ref: References, s, tau, elapsed) -> ControlStep:
        sol = ref.acceleration or ref.velocity
        if sol is None:  # joint-space reference: no stack
            extras = {"qd_r": ref.qd_r.copy(), "qdd_r": ref.qdd_r.copy(), "solve_time": elapsed}
            self._extend_extras(extras)
            return ControlStep(t=t, tau=tau, errors={"s": s.copy()}, extras=extras)
        base = self._diagnostics(t, st, rows, sol, tau, elapsed)  # a fresh step: extend its dicts in place
        vel = ref.velocity
        base.extras.update(qd_r=ref.qd_r.copy(), qdd_r=ref.qdd_r.copy(),
                           velocity_qp=float(vel is not None and vel.closed_form is None  # closed form: no QP
                                             and any(lev.used_qp for lev in vel.levels)))
        base.errors["s"] = s.copy()
        self._extend_extras(base.extras)
        return base

