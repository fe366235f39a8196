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
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import lapack

from .._validation import as_gain, positive
from ..model import RobotModel, RobotState
from ..qp import LevelSpec, PriorityQP, StackSolution, _kernels
from ..subspaces import (
    Metric,
    NullSpaceBasis,
    compute_drifts,
    compute_extended_task_space,
    compute_null_space_basis,
    damping_from_sigma,
    weighted_sigma_min,
)
from ..tasks import GradientTask, HybridTask, Task, TaskContext, TaskKinematics
from ..tasks.base import _context, _kinematics
from .ahic import AHIC, DEFAULT_LIMITS, Limits, cholesky_lower
from .base import ControlStep

__all__ = ["AHICSelfMotion", "JointReference", "References", "TargetState"]

_NO_MATRIX = np.zeros((1, 1))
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
    velocity: StackSolution | None = None
    acceleration: StackSolution | None = None
    extras: dict = field(default_factory=dict)


class JointReference:
    r"""A joint-space reference pair with :math:`\ddot q_r = \tfrac{d}{dt}\dot q_r` exactly:
    :math:`\dot q_r = \dot q_d - \Lambda(q - q_d)`, :math:`\ddot q_r = \ddot q_d - \Lambda(\dot q - \dot q_d)`
    (docs/theory.md §6.6) — for tests of passivity and joint-space tracking.

    Args:
        trajectory: ``f(t) -> (q_d, q̇_d, q̈_d)`` (nv,) each [rad, rad/s, rad/s²].
        gain: Λ > 0 [1/s], scalar or (nv,).
    """

    def __init__(self, trajectory, gain: object = 5.0):
        self.trajectory = trajectory
        self.gain = gain

    def __call__(self, t: float, st: RobotState) -> References:
        qd, qd_dot, qd_ddot = (np.asarray(x, dtype=float) for x in self.trajectory(t))
        lam = as_gain("gain", self.gain, st.robot.nv)
        return References(qd_r=qd_dot - lam @ (st.q - qd), qdd_r=qd_ddot - lam @ (st.v - qd_dot))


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
    active additional task uses its drift at q̇ (:math:`\dot J_c\dot q`) instead of
    at q̇_r, a mismatch :math:`\dot J_c s` that vanishes with s; active damping or
    inequalities make the resolution map nonlinear, and the remaining mismatch
    enters as a bounded disturbance of :math:`H\dot s + Cs + K_Ds = 0`.
    """

    def __init__(self, robot: RobotModel, main: HybridTask, tasks: Sequence[Task | Sequence[Task]] = (), *,
                 K_D: object = 50.0, reference_gain: float = 20.0, damping: object = "auto", metric: str = "H",
                 limits: Limits | None = DEFAULT_LIMITS, friction: tuple[object, object] | None = None,
                 reference=None, on_infeasible: str = "best_effort", safety=None) -> None:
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
        self._svd_cache = self._vel_solver._svd_cache
        self._acc_solver._svd_cache = self._svd_cache
        self._levels = levels
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._targets: dict[str, TargetState] = {}
        self._t_prev: float | None = None
        self._null.reset()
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
            zdd = task._advance_target(z, zdot, t, dt, self._forces)
            if zdd is not None:
                tgt.z, tgt.zdot = z, zdot
                return tgt, zdd
            return self._target_kin_steps(task, kin, tgt, t, dt)
        elif dt > 0:
            return self._target_kin_steps(task, kin, tgt, t, dt)
        at = _kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)
        zdd = np.asarray(task.target(at, t, self._forces), float)
        return tgt, zdd

    def _target_kin_steps(self, task: Task, kin: TaskKinematics, tgt: TargetState, t: float,
                          dt: float) -> tuple[TargetState, np.ndarray]:
        """The target update of :meth:`_target_kin` by the task's own :meth:`~Task.target`."""
        at = _kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)  # kin at the target
        zdd_prev = np.asarray(task.target(at, t - dt, self._forces), float)
        tgt.zdot = tgt.zdot + dt * zdd_prev  # semi-implicit Euler at the control rate
        tgt.z = tgt.z + dt * self._coordinate_rate(task, tgt.zdot, t)
        at = _kinematics(tgt.z, kin.J, kin.drift, tgt.zdot, kin.force_jacobian, kin.extras)
        zdd = np.asarray(task.target(at, t, self._forces), float)
        return tgt, zdd

    def _coordinate_rate(self, task: Task, zdot: np.ndarray, t: float) -> np.ndarray:
        """ż of the coordinate z (for the main task z = X − X_d, so ż = Ẋ − Ẋ_d)."""
        if isinstance(task, HybridTask):
            return zdot - task._E @ task._traj(t)[1]  # Ẋ_d = desired(t)[1]
        return zdot

    def _references(self, ctx: TaskContext, rows, L: np.ndarray | None = None) -> References:
        """q̇_r and q̈_r of this step (docs/theory.md §6.3, §6.6); L: the lower Cholesky factor
        of H (computed here when not given)."""
        st, t = ctx.state, ctx.t
        if L is None:
            L = cholesky_lower(st.H)
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        n = self.robot.nv
        lam = self.reference_gain
        vel_levels, acc_levels = [], []
        active_names = set()
        for level in rows:
            vel: list = []
            acc: list = []
            for task, r, kin in level:
                if r is None:
                    continue
                active_names.add(task.name)
                if isinstance(task, GradientTask):
                    qd0 = task.gain * _cho_solve(L, task.gradient(st))  # gain · H⁻¹ ∇w
                    vel.append((r.A, r.A @ qd0, r.weights))
                    acc.append((r.A, np.zeros(n), r.weights))  # drift 0
                    continue
                tgt, zdd_t = self._target_kin(task, kin, t, dt)
                zdot = np.asarray(kin.zdot, float)
                # Ż_r = Ż_t − Λ(Z − Z_t), Z̈_r = Z̈_t − Λ(Ż − Ż_t) (docs/theory.md §6.3); for the main task
                # z = X − X_d and the target state holds X_t − X_d, so z − z_t = X − X_t
                zr_dot = tgt.zdot - lam * (np.asarray(kin.z, float) - tgt.z)
                zr_ddot = zdd_t - lam * (zdot - tgt.zdot)
                # rows act on q̇: A q̇ = ż − (explicit time rate, e.g. a moving obstacle's)
                vel.append((r.A, zr_dot - (zdot - r.A @ st.v), r.weights))
                acc.append((task, r, kin, zr_ddot))
            vel_levels.append(vel)
            acc_levels.append(acc)
        for name in list(self._targets):  # a task that deactivated restarts from the measured state
            if name not in active_names:
                del self._targets[name]
        # joint velocity references never exceed the velocity limits (a nearly dependent task pair would
        # otherwise ask for hundreds of rad/s where the metric's damping threshold is not reached)
        vmax = self.robot.v_max
        if self._vbox[0] is not vmax:
            self._vbox = (vmax, -vmax)
        Lm = L if self.stack.metric == "H" else None
        A, b, w, offs = self.stack._stacked(vel_levels)
        vsol = self._vel_solver._solve_trusted(A, b, w, offs, Lm, self._vbox[1], vmax, None, None, None)
        qd_r = vsol.x
        # acceleration level: drifts at q̇_r for the main task, at q̇ for the others (docs/theory.md §6.6)
        Jdot_qr = None
        for k, level in enumerate(acc_levels):
            out = []
            for item in level:
                if len(item) == 3:  # a gradient task's rows, drift 0
                    out.append(item)
                    continue
                task, r, kin, zr_ddot = item
                if isinstance(task, HybridTask):
                    if Jdot_qr is None:
                        Jdot_qr = st.tip_jacobian_dot @ qd_r
                    drift = Jdot_qr[task._row_list] if not task._all_rows else Jdot_qr
                    if not task._T_eye:
                        drift = task._T @ drift
                else:
                    drift = np.asarray(kin.drift, float)
                out.append((r.A, zr_ddot - drift, r.weights))
            acc_levels[k] = out
        J_N, b_N = self._self_motion_rows(st, qd_r, L)
        acc_levels.append([(J_N, b_N, np.ones(J_N.shape[0]))] if J_N.shape[0] else [])
        H_t, c = self._torque_affine(st, qd_r)
        asol = self.stack._solve_levels(st, L, acc_levels, H_t, c, solver=self._acc_solver)
        return References(qd_r=qd_r, qdd_r=asol.x, velocity=vsol, acceleration=asol)

    def _self_motion_rows(self, st: RobotState, qd_r: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""(J_N, −J̇_N q̇_r) of the lowest level by the compiled kernel (the reference computation,
        :meth:`_self_motion_level`, on the first step, after a reset and if the kernel declines)."""
        main = self.main
        J = st.tip_jacobian if main._all_rows else st.tip_jacobian[main._row_list]
        Jdot = st.tip_jacobian_dot if main._all_rows else st.tip_jacobian_dot[main._row_list]
        if not main._T_eye:
            J, Jdot = main._T @ J, main._T @ Jdot
        n, m = self.robot.nv, J.shape[0]
        prev = self._V_sm
        if n == m or prev is None or prev.shape != (n, n - m):
            lev = self._self_motion_level(st, qd_r)
            return lev[0], lev[1]
        r = n - m
        V, J_N, h_N = np.empty((n, r)), np.empty((r, n)), np.empty(r)
        H_metric = self.stack.metric == "H"
        ok = _kernels.self_motion_level(J, Jdot, L, H_metric, st.H_dot if H_metric else _NO_MATRIX, H_metric,
                                        qd_r, prev, 1e-3, 0.05, 1e-11, V, J_N, h_N, *self._svd_cache)
        if not ok:  # pragma: no cover - a non-converged Jacobi sweep
            lev = self._self_motion_level(st, qd_r)
            return lev[0], lev[1]
        self._V_sm = V
        return J_N, -h_N

    def _self_motion_level(self, st: RobotState, qd_r: np.ndarray):
        r"""Lowest level :math:`J_N \ddot q = -\dot J_N \dot q_r` of the main task (docs/theory.md §6.6)."""
        main = self.main
        rows_ = list(main.task_rows)
        J = main._T @ st.tip_jacobian[rows_]
        n, m = self.robot.nv, J.shape[0]
        if n == m:
            return (np.zeros((0, n)), np.zeros(0), np.ones(0))
        Jdot = main._T @ st.tip_jacobian_dot[rows_]
        Hm = Metric.from_cholesky(st.H_cho)
        W = Hm if self.stack.metric == "H" else Metric.identity(n)
        # the null-space basis, transported from the previous step's (canonical after a reset)
        V = self._V_sm = compute_null_space_basis(J, self._V_sm if self._V_sm is not None
                                                  and self._V_sm.shape == (n, n - m) else None)
        lam = damping_from_sigma(weighted_sigma_min(J, W), threshold=1e-3, lambda_max=0.05)
        ets = compute_extended_task_space(J, W, Hm, V, np.zeros((0, m)), np.eye(m), damping=lam)
        dr = compute_drifts(ets, Jdot, qd_r, Wdot=st.H_dot if self.stack.metric == "H" else None)
        return (ets.J_N, -dr.h_N, np.ones(n - m))

    def _torque_affine(self, st: RobotState, qd_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, c) with τ = G q̈_r + c for the law's torque (the torque-limit rows, docs/theory.md §9.2)."""
        c = st.C @ qd_r + st.g - self._damping(st, st.v - qd_r) + self._ff
        if self.friction is not None:  # + f(q̇) (adding the zeros of no friction changes nothing)
            c = c + self._friction(st.v)
        return st.H, c

    def _friction(self, v: np.ndarray) -> np.ndarray:
        if self.friction is None:
            return np.zeros(self.robot.nv)
        fv, fc = self.friction
        return fv * v + fc * np.sign(v)

    # -- control law ------------------------------------------------------

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Torque (nv,) [Nm] (docs/theory.md §6.5)."""
        t0 = time.perf_counter()
        self._t_now = float(t)
        st = self._state(q, v)
        L = cholesky_lower(st.H)
        self._forces = forces
        ctx = _context(t, st, forces)
        rows = self.stack._rows_fast(ctx, L)
        self._ff = self._feedforward(rows)
        ref = self.reference(t, st) if self.reference is not None else self._references(ctx, rows, L)
        s = st.v - ref.qd_r
        tau = self._law(st, ref, s)
        self._last = self._step(t, st, rows, ref, s, tau, time.perf_counter() - t0)
        return tau

    def _damping(self, st: RobotState, s: np.ndarray) -> np.ndarray:
        """K_D s [N·m]."""
        return self._kd_inertia * (st.H @ s) if self.K_D is None else self.K_D @ s

    def _law(self, st: RobotState, ref: References, s: np.ndarray) -> np.ndarray:
        tau = st.H @ ref.qdd_r + st.C @ ref.qd_r + st.g
        if self.friction is not None:  # + f(q̇) (adding the zeros of no friction changes nothing)
            tau = tau + self._friction(st.v)
        return tau - self._damping(st, s) + self._ff

    def _step(self, t, st, rows, ref: References, s, tau, elapsed) -> ControlStep:
        sol = ref.acceleration or ref.velocity
        if sol is None:  # joint-space reference: no stack
            return ControlStep(t=t, tau=tau, errors={"s": s.copy()},
                               extras={"qd_r": ref.qd_r.copy(), "qdd_r": ref.qdd_r.copy(), "solve_time": elapsed})
        base = self._diagnostics(t, st, rows, sol, tau, elapsed)  # a fresh step: extend its dicts in place
        base.extras.update(qd_r=ref.qd_r.copy(), qdd_r=ref.qdd_r.copy())
        base.errors["s"] = s.copy()
        return base

