r"""The hybrid motion/force main task in a constraint frame (docs/theory.md §5.1–§5.2).

Cartesian target acceleration (CTA), per constraint-frame axis:

.. math::
    \ddot X_t = S_x\ddot X_d + M_x^{-1}\big[B_x(S_x\dot X_d - \dot X) + K_x S_x(X_d - X)
               + (I - S_x)(F_d - F_e)\big]

with S_x = 1 on position-controlled axes and 0 on force-controlled axes, and
F_e the measured force the tip exerts (library sign convention).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._revision import bump
from .._validation import as_gain, as_matrix, as_vector
from ..errors import TaskDefinitionError
from ..geometry import Plane
from ..linalg import mv
from ..model import RobotModel, RobotState
from ..trajectories import Constant, Trajectory
from . import kernels
from .base import Task, TaskKinematics, trusted_kinematics

__all__ = ["TASK_ROWS", "HybridTask", "contact_frame"]

_NO_FORCE = np.zeros(3)
_EYE3 = np.eye(3)  # the orientation target of the kinds without one (not read)

#: Task kinds → rows of the 6-row LOCAL_WORLD_ALIGNED tip quantities.
TASK_ROWS = {"xy": (0, 1), "xytheta": (0, 1, 5), "position": (0, 1, 2), "pose": (0, 1, 2, 3, 4, 5)}


def contact_frame(normals: object) -> np.ndarray:
    r"""(3, 3) rotation world ← constraint frame whose first k axes span the k ≤ 3 contact normals (orthonormalised
    in their order, Gram–Schmidt), the other axes completing a right-handed frame (docs/theory.md §5.1): the
    frame in which a :class:`HybridTask` controls the force on k surfaces at once with S_x = 0 on its first k
    axes — a corner, a groove (the normals need not be orthogonal), a vertex.

    Args:
        normals: (k, 3) the surfaces' normals (world), linearly independent.

    Raises:
        TaskDefinitionError: not 1 to 3 linearly independent (3,) normals.
    """
    Nm = np.atleast_2d(np.asarray(normals, dtype=float))
    if Nm.ndim != 2 or Nm.shape[1] != 3 or not 1 <= Nm.shape[0] <= 3 or not np.all(np.isfinite(Nm)):
        raise TaskDefinitionError(f"normals must be 1 to 3 finite (3,) vectors, got shape {Nm.shape}")
    axes: list[np.ndarray] = []
    for c, n in enumerate(Nm):
        v = n - sum((a @ n) * a for a in axes) if axes else n.copy()
        if np.linalg.norm(v) < 1e-9 * max(1.0, float(np.linalg.norm(n))):
            raise TaskDefinitionError(f"normal {c} {n.tolist()} depends on the ones before it: one tip cannot "
                                      "push on these surfaces independently")
        axes.append(v / np.linalg.norm(v))
    ez = np.array([0.0, 0.0, 1.0])
    for e in (np.cross(ez, axes[0]), ez, np.eye(3)[0], np.eye(3)[1]):  # e_z last for in-plane normals (planar)
        if len(axes) == 3:
            break
        v = e - sum((a @ e) * a for a in axes)
        if np.linalg.norm(v) > 1e-6:
            axes.append(v / np.linalg.norm(v))
    R = np.column_stack(axes)
    if np.linalg.det(R) < 0.0:  # right-handed (F_d is given in these axes, so a flipped axis changes nothing)
        R[:, 2] = -R[:, 2]
    return R


class HybridTask(Task):
    r"""Tip task X in a constraint frame with selection S_x (docs/theory.md §5.1).

    Args:
        robot: the arm.
        kind: ``"xy"``/``"xytheta"`` (planar) or ``"position"``/``"pose"`` (spatial);
            default ``"xy"`` for planar arms, ``"pose"`` else.
        trajectory: desired tip position ``traj(t) -> (p, ṗ, p̈)`` (world) [m];
            default: hold the position at the first step. Orientation target: the
            first step's (SO(3) log error, or the angle for ``"xytheta"``).
        frame: (3, 3) rotation world ← constraint frame (default identity); the
            same rotation is applied to the angular rows of ``"pose"``.
        selection: (m,) 1 = position-controlled axis, 0 = force-controlled (constraint frame).
        force: (m,) desired force F_d the tip exerts along each axis of the constraint
            frame [N] (used on force-controlled axes only), or a callable of t.
        mass, damping, stiffness: M_x, B_x, K_x — scalar, (m,) diagonal or (m, m), in
            the constraint frame [kg, N·s/m, N/m; angular rows in kg·m², N·m·s/rad, N·m/rad].
    """

    def __init__(
        self,
        robot: RobotModel,
        *,
        kind: str | None = None,
        trajectory: Trajectory | Callable | None = None,
        frame: object = None,
        selection: object = None,
        force: object = 0.0,
        mass: object = 1.0,
        damping: object = 40.0,
        stiffness: object = 400.0,
        orientation: object = None,
        name: str = "main",
    ) -> None:
        super().__init__(name)
        kind = kind or ("xy" if robot.planar else "pose")
        if kind not in TASK_ROWS:
            raise TaskDefinitionError(f"task kind {kind!r} unknown; expected one of {sorted(TASK_ROWS)}")
        if robot.planar != (kind in ("xy", "xytheta")):
            arm = "a planar" if robot.planar else "a spatial"
            raise TaskDefinitionError(f"task kind {kind!r} does not fit {arm} arm")
        self.robot = robot
        self.kind = kind
        self._kind_code = kernels.KIND_CODES[kind]
        self.task_rows = TASK_ROWS[kind]
        m = len(self.task_rows)
        self.m = m
        R = np.eye(3) if frame is None else as_matrix("frame", frame, (3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9):
            raise TaskDefinitionError("frame must be a rotation matrix (RᵀR = I)")
        self.frame = R
        self._T = self._row_transform(R)  # constraint ← world on the task rows
        sel = np.ones(m) if selection is None else as_vector("selection", selection, m)
        if not np.all(np.isin(sel, (0.0, 1.0))):
            raise TaskDefinitionError(f"selection must contain only 0 and 1, got {sel.tolist()}")
        self.S = np.diag(sel)
        self.force_desired = force if callable(force) else np.broadcast_to(np.asarray(force, float), (m,)).copy()
        self.M = as_gain("mass", mass, m)
        self.B = as_gain("damping", damping, m, definite=False)
        self.K = as_gain("stiffness", stiffness, m, definite=False)
        self.trajectory = trajectory
        self._orientation_arg = orientation
        # constant pieces of the hot path: X = E p embeds a world 3-vector in the task rows
        pos = [(i, r) for i, r in enumerate(self.task_rows) if r < 3]
        P = np.zeros((m, 3))
        for i, r in pos:
            P[i, r] = 1.0
        self._E = self._T @ P
        self._T_eye = bool(np.array_equal(self._T, np.eye(m)))
        self._all_rows = self.task_rows == (0, 1, 2, 3, 4, 5)
        self._row_list = list(self.task_rows)
        self._derive()
        self.reset()

    @classmethod
    def on_surfaces(cls, robot: RobotModel, surfaces: object, force: object, **kwargs: object) -> HybridTask:
        r"""A task pushing on k ≤ 3 planes at once (issue 21: a corner, a groove, a vertex), moving along the rest.

        The constraint frame is :func:`contact_frame` of the planes' normals, S_x = 0 on its first k axes (the
        span of the normals) and 1 elsewhere, and F_d = −R^T Σ_c f_c n̂_c on the linear axes (the tip's force on
        the planes, library sign), so that, frictionless, the measured force equals F_d exactly when each plane
        takes its push f_c.

        Args:
            robot: the arm. surfaces: a :class:`~hybrid_impedance.Plane` or a sequence of 1 to 3 of them.
            force: the push f_c ≥ 0 [N] on each plane (one number for all, or one per plane).
            kwargs: the other :class:`HybridTask` arguments (kind, trajectory, gains in the constraint frame...).

        Raises:
            TaskDefinitionError: not planes, dependent normals, more planes than linear task rows, or
                ``frame``/``selection`` given too.
        """
        planes = list(surfaces) if isinstance(surfaces, (list, tuple)) else [surfaces]
        if not all(isinstance(p, Plane) for p in planes):
            raise TaskDefinitionError("on_surfaces takes hi.Plane surfaces (a fixed constraint frame); got "
                                      f"{[type(p).__name__ for p in planes]}")
        if "frame" in kwargs or "selection" in kwargs:
            raise TaskDefinitionError("on_surfaces builds the frame and the selection: do not pass them")
        k = len(planes)
        pushes = np.broadcast_to(np.asarray(force, dtype=float), (k,))
        if not np.all(np.isfinite(pushes)) or np.any(pushes < 0.0):
            raise TaskDefinitionError(f"force must be pushes >= 0 [N], one per plane, got {np.asarray(force).tolist()}")
        kind = kwargs.pop("kind", None) or ("xy" if robot.planar else "pose")
        rows = TASK_ROWS.get(str(kind))
        if rows is None:
            raise TaskDefinitionError(f"task kind {kind!r} unknown; expected one of {sorted(TASK_ROWS)}")
        linear = [i for i, r in enumerate(rows) if r < 3]
        if k > len(linear):
            raise TaskDefinitionError(f"{k} planes need {k} linear task rows; a {kind!r} task has {len(linear)}")
        normals = np.array([p.normal for p in planes])
        R = contact_frame(normals)
        sel = np.ones(len(rows))
        sel[linear[:k]] = 0.0
        F_frame = -R.T @ (pushes @ normals)
        F = np.zeros(len(rows))
        F[linear] = F_frame[[rows[i] for i in linear]]
        return cls(robot, kind=kind, frame=R, selection=sel, force=F, **kwargs)  # type: ignore[arg-type]

    def _derive(self) -> None:
        """Cache the selection vector and whether M is diagonal (recomputed if S or M is replaced)."""
        self._S_src, self._M_src = self.S, self.M
        self._sel = np.diag(self.S).copy()
        self._free = 1.0 - self._sel
        self._force_axes = self._sel == 0
        self._motion_axes = ~self._force_axes
        self._any_force = bool(self._force_axes.any())
        M = self.M
        self._Mdiag = np.diag(M).copy() if np.count_nonzero(M - np.diag(np.diag(M))) == 0 else None
        # [T | E | sel | free | Mdiag] (m, m + 6): the compiled AHIC step's view of the constant pieces
        self._pack = None if self._Mdiag is None else np.hstack(
            [self._T, self._E, self._sel[:, None], self._free[:, None], self._Mdiag[:, None]])

    def _row_transform(self, R: np.ndarray) -> np.ndarray:
        """(m, m) rotation of the task rows from world to constraint axes."""
        if self.kind == "xy":
            return R[:2, :2].T
        if self.kind == "xytheta":
            T = np.eye(3)
            T[:2, :2] = R[:2, :2].T
            return T
        if self.kind == "position":
            return R.T
        return np.kron(np.eye(2), R.T)

    def reset(self) -> None:
        self._traj = self.trajectory
        self._R_d: np.ndarray | None = None
        self._theta_d: float | None = None
        bump()  # the targets are taken again (the compiled steps' cached ones are stale)

    def _init(self, state: RobotState) -> None:
        if self.targets_ready:
            return
        if self._traj is None:
            self._traj = Constant(state.tip_position.copy())
        if self.kind == "pose" and self._R_d is None:
            o = self._orientation_arg
            self._R_d = state.tip_rotation.copy() if o is None else as_matrix("orientation", o, (3, 3))
        if self.kind == "xytheta" and self._theta_d is None:
            self._theta_d = state.tip_angle if self._orientation_arg is None else float(self._orientation_arg)
        bump()

    def desired(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m,) X_d, Ẋ_d, Ẍ_d in the constraint frame (orientation rows: zero velocity/acceleration)."""
        p, v, a = self._traj(t)  # type: ignore[misc]
        E = self._E
        return E @ p, E @ v, E @ a

    def _embed(self, v3: np.ndarray) -> np.ndarray:
        return self._E @ v3

    def error(self, state: RobotState, t: float) -> np.ndarray:
        """(m,) X_d − X in the constraint frame (orientation: SO(3) log of R_d Rᵀ, or the angle)."""
        self._init(state)
        p, _, _ = self._traj(t)  # type: ignore[misc]
        p = p if type(p) is np.ndarray and p.dtype == np.float64 else np.asarray(p, dtype=float)
        R = state.tip_rotation
        if self.kind == "pose":  # T [p_d − x; log3(R_d Rᵀ)]
            out = np.empty(6)
            kernels.pose_error(p, state.tip_position, self._R_d, R, self._T, self._T_eye, out)
            return out
        e = kernels.task_error(self._kind_code, p, state.tip_position, _EYE3, R,
                               0.0 if self._theta_d is None else float(self._theta_d))
        return e if self._T_eye else self._T @ e

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        """The rows J = T J_tip[rows], drift T J̇_tip[rows] q̇, velocity J q̇ and coordinate z = X − X_d
        (docs/theory.md §5.1), by :func:`~hybrid_impedance.tasks.kernels.main_terms`, the compiled steps' own."""
        self._init(state)
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        p, _, _ = self._traj(t)  # type: ignore[misc]
        p = p if type(p) is np.ndarray and p.dtype == np.float64 else np.asarray(p, dtype=float)
        rows = self.__dict__.get("_rows_i64")
        if rows is None:
            rows = self._rows_i64 = np.array(self.task_rows, dtype=np.int64)
        err = np.empty(self.m)
        R_d = self._R_d if self._R_d is not None else _EYE3
        theta_d = 0.0 if self._theta_d is None else float(self._theta_d)
        J, Jd, zdot = kernels.main_terms(state.tip_jacobian, state.tip_jacobian_dot, state.v, state.tip_position,
                                         state.tip_rotation, (rows, self._kind_code, self._T, self._T_eye),
                                         (p, R_d, theta_d), err)
        # z = X − X_d: the task coordinate relative to its target
        return trusted_kinematics(-err, J, mv(Jd, state.v), zdot, state.tip_jacobian[:3])

    def measured_force(self, forces: np.ndarray) -> np.ndarray:
        """(m,) measured tip force in the constraint frame (zeros on orientation rows)."""
        return self._E @ forces[0] if forces.size else np.zeros(self.m)

    def desired_force(self, t: float) -> np.ndarray:
        """(m,) F_d in the constraint frame."""
        f = self.force_desired
        if callable(f):
            return np.asarray(f(t), dtype=float)
        return f if type(f) is np.ndarray and f.dtype == np.float64 else np.asarray(f, dtype=float)

    def desired_force_world(self, t: float) -> np.ndarray:
        """(3,) desired tip force in the world on the force-controlled axes (for logs)."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        # (I − S) F_d rotated to the world, its position rows scattered into x, y, z: Eᵀ = Pᵀ Tᵀ
        return self._E.T @ (self._free * self.desired_force(t))

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        """CTA (docs/theory.md §5.2)."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        sel = self._sel  # S = diag(sel): S x = sel * x exactly
        _, v, a = self._traj(t)  # type: ignore[misc]
        E = self._E
        params = self.cta_params()
        if params is not None:
            c = np.asarray
            out = np.empty(self.m)
            kernels.hybrid_target(params, c(v, float), c(a, float), c(kin.zdot, float), c(kin.z, float),
                                  self.desired_force(t), forces[0] if forces.size else _NO_FORCE, out)
            return out
        c = np.ascontiguousarray
        out = np.empty(self.m)
        kernels.hybrid_target_full((self.B, self.K, sel, self._free, self._free, E), c(self.M, float), c(v, float),
                                   c(a, float), c(kin.zdot, float), c(kin.z, float), c(self.desired_force(t), float),
                                   forces[0] if forces.size else _NO_FORCE, out)
        return out

    def cta_params(self) -> tuple | None:
        """The CTA's constants as :func:`hybrid_impedance.tasks.kernels.hybrid_target` takes them:
        (B (m, m), K (m, m), sel (m,) = diag S, free (m,) = 1 − sel, Mdiag (m,), E (m, 3) the
        embedding of a world 3-vector in the task rows); ``None`` when M is not diagonal. The same
        tuple while S, M, B and K stay."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        if self._Mdiag is None:
            return None
        p = self.__dict__.get("_cta_params")
        if p is None or p[0] is not self.B or p[1] is not self.K or p[2] is not self._sel or p[5] is not self._E:
            p = self._cta_params = (self.B, self.K, self._sel, self._free, self._Mdiag, self._E)
        return p

    def kernel_params(self) -> tuple | None:
        """The task's constants as the compiled controller steps take them (docs/theory.md §11):
        (rows (m,) int64 the tip rows of :data:`TASK_ROWS`, kind (:data:`~hybrid_impedance.tasks.kernels.KIND_CODES`),
        pack (m, m + 6) = [T | E | sel | free | Mdiag] (T (m, m) world → constraint rows, E (m, 3) the
        embedding of a world 3-vector, sel = diag S, free = 1 − sel, Mdiag = diag M), T_eye (T = I),
        B, K (m, m), weight); ``None`` when M is not diagonal. The same tuple while S, M, B, K and
        the weight stay."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        if self._pack is None:
            return None
        p = self.__dict__.get("_kernel_params")
        if p is None or p[2] is not self._pack or p[4] is not self.B or p[5] is not self.K or p[6] != self.weight:
            rows = np.array(self.task_rows, dtype=np.int64)
            p = self._kernel_params = (rows, self._kind_code, self._pack, self._T_eye, self.B, self.K,
                                       float(self.weight))
        return p

    @property
    def targets_ready(self) -> bool:
        """Whether the trajectory and the orientation target are set (else the next
        :meth:`start` takes them from the state)."""
        return self._traj is not None and (self._R_d is not None or self.kind != "pose") and (
            self._theta_d is not None or self.kind != "xytheta")

    def start(self, state: RobotState) -> None:
        """Take the targets not given from ``state``: the tip position (no trajectory), its rotation
        (a pose without ``orientation``) or angle (``xytheta``). Nothing once they are set."""
        self._init(state)

    def desired_pva(self, t: float) -> np.ndarray:
        """(3, 3) rows p_d [m], ṗ_d [m/s], p̈_d [m/s²] of the tip's desired motion at t [s], world axes
        (after :meth:`start`)."""
        traj = self._traj
        return traj.pva(t) if isinstance(traj, Trajectory) else np.array(traj(t), dtype=float)  # type: ignore[misc]

    def orientation_target(self) -> tuple[np.ndarray, float]:
        """(R_d (3, 3), θ_d [rad]) of the orientation rows: the identity and 0 where the kind has none."""
        return (self._R_d if self._R_d is not None else _EYE3,
                float(self._theta_d) if self._theta_d is not None else 0.0)

    @property
    def force_axes(self) -> np.ndarray:
        """(m,) bool: the force-controlled rows (S = 0), a new array whenever S or M is replaced."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        return self._force_axes

    @property
    def motion_axes(self) -> np.ndarray:
        """(m,) bool: the motion-controlled rows (S = 1)."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        return self._motion_axes

    @property
    def embedding(self) -> np.ndarray:
        """E (m, 3): X = E p puts a world 3-vector into the task rows (constraint axes; zero orientation rows)."""
        return self._E

    @property
    def transform(self) -> np.ndarray:
        """T (m, m): the rotation of the task rows from world to constraint axes."""
        return self._T

    def rows_of(self, J6: np.ndarray, dJ6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, J̇) (m, n) = (T J6[rows], T J̇6[rows]) of the tip's 6-row Jacobian and its derivative
        (LOCAL_WORLD_ALIGNED, (6, n) each)."""
        J = J6 if self._all_rows else J6[self._row_list]
        Jdot = dJ6 if self._all_rows else dJ6[self._row_list]
        if not self._T_eye:
            J, Jdot = self._T @ J, self._T @ Jdot
        return J, Jdot

    def advance_target(self, z_t: np.ndarray, zdot_t: np.ndarray, t: float, dt: float,
                        forces: np.ndarray) -> np.ndarray | None:
        """The integrated target of AHICSelfMotion over one period, compiled (diagonal M only):
        (z_t, ż_t) advanced in place, returns z̈_t at t; ``None`` where it does not apply (the
        caller then uses :meth:`target` step by step, the same computation)."""
        if self.S is not self._S_src or self.M is not self._M_src:
            self._derive()
        if self._Mdiag is None or z_t.dtype != np.float64 or zdot_t.dtype != np.float64:
            return None
        c = np.asarray
        _, v0, a0 = self._traj(t - dt)  # type: ignore[misc]
        _, v1, a1 = self._traj(t)  # type: ignore[misc]
        out = np.empty(self.m)
        kernels.hybrid_target_step(self.cta_params(), (c(v0, float), c(a0, float), self.desired_force(t - dt)),
                                   (c(v1, float), c(a1, float), self.desired_force(t)),
                                   forces[0] if forces.size else _NO_FORCE, float(dt), z_t, zdot_t, out)
        return out

    def force(self, kin: TaskKinematics, forces: np.ndarray) -> np.ndarray | None:
        return forces[0].copy() if forces.size else None
