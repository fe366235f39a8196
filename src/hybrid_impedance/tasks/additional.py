r"""Additional tasks of the AHIC family (docs/theory.md §5.5, Patel & Shadpey §4.3.2).

Each is a coordinate z(q) with its Jacobian and drift, a target acceleration
from its own impedance, and an activation rule:

* :class:`JointLimitTask` — z = q_i, active inside a margin of a limit;
* :class:`ObstacleTask` — z = clearance between the arm's link segments and a
  (possibly moving) sphere/circle, active inside an influence distance;
* :class:`ContactForceTask` — a point on a link pushing on a second surface: one force row along its
  normal, or a selection S_z over the axes of a constraint frame (force on some, position on the others);
* :class:`GradientTask` and its subclasses :class:`ManipulabilityTask`,
  :class:`CompatibilityTask` (force transmission ratio β) and
  :class:`PostureTask` — objectives for the lowest level, rows
  :math:`L^T` (H = L Lᵀ) and target :math:`L^T\ddot q_0`, :math:`\ddot q_0 = \kappa H^{-1}\nabla w - D_0\dot q`,
  so that the level minimises :math:`\|\ddot q - \ddot q_0\|_H^2`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import numpy as np

from .._validation import as_matrix, as_vector, positive
from ..errors import DimensionError, FrameNotFound, InvalidParameter, TaskDefinitionError
from ..geometry import Plane, Sphere
from ..model import RobotModel, RobotState
from ..trajectories import Constant, Trajectory
from . import kernels
from .base import Task, TaskKinematics, trusted_kinematics

__all__ = [
    "CollisionTask",
    "CompatibilityTask",
    "ContactForceTask",
    "GradientTask",
    "JointLimitTask",
    "ManipulabilityTask",
    "ObstacleTask",
    "PostureTask",
    "Segment",
    "chain_segments",
    "closest_point_on_segment",
    "plane_frame",
]


class JointLimitTask(Task):
    r"""Joint-limit avoidance: z = q_i, active within ``margin`` of a limit.

    When :math:`q_i < q_{lo} + q_m` (or :math:`> q_{hi} - q_m`) the target
    :math:`\ddot z_t = K (z^* - z) - B\dot z` pulls q_i back to the edge of the
    margin :math:`z^* = q_{lo} + q_m` (unit inertia).

    Args:
        robot: the arm; joint: joint name or velocity index (a bounded joint: a continuous one is refused).
        lower, upper: limits to avoid [rad] (default: the robot's ``joint_min``, ``joint_max``).
        margin: activation margin q_m [rad]; stiffness K [1/s²]; damping B [1/s].
    """

    def __init__(self, robot: RobotModel, joint: str | int, *, lower: float | None = None, upper: float | None = None,
                 margin: float = np.deg2rad(10.0), stiffness: float = 400.0, damping: float = 40.0,
                 name: str | None = None, weight: float = 1.0):
        if isinstance(joint, str):
            if joint not in robot.joint_names:
                raise FrameNotFound(joint, robot.joint_names)
            idx = robot.joint_names.index(joint)
        else:
            idx = int(joint)
            if not 0 <= idx < robot.nv:
                raise TaskDefinitionError(f"joint index {idx} out of range 0..{robot.nv - 1}")
        if robot.joint_names[idx] in robot.continuous_joints:
            raise TaskDefinitionError(
                f"joint {robot.joint_names[idx]!r} is continuous (no position limits): a JointLimitTask needs a "
                f"bounded joint; the continuous ones are {list(robot.continuous_joints)}")
        super().__init__(name or f"jla_{robot.joint_names[idx]}", weight=weight)
        self.index = idx
        self._q = int(robot.q_index[idx])  # where the joint's coordinate lies in q
        self.lower = float(robot.joint_min[idx] if lower is None else lower)
        self.upper = float(robot.joint_max[idx] if upper is None else upper)
        self.margin = positive("margin", margin)
        self.K = positive("stiffness", stiffness)
        self.B = positive("damping", damping, allow_zero=True)
        self._e = np.zeros((1, robot.nv))
        self._e[0, idx] = 1.0

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        i, j = self.index, self._q
        return TaskKinematics(z=state.q[j : j + 1].copy(), J=self._e, drift=np.zeros(1), zdot=state.v[i : i + 1].copy())

    def active(self, kin: TaskKinematics, t: float) -> bool:
        z = float(kin.z[0])
        return z < self.lower + self.margin or z > self.upper - self.margin

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        z = float(kin.z[0])
        edge = self.lower + self.margin if z < 0.5 * (self.lower + self.upper) else self.upper - self.margin
        return np.array([self.K * (edge - z) - self.B * float(kin.zdot[0])])


@dataclass(frozen=True)
class Segment:
    """A straight link segment between two frame origins fixed on the same body, with a capsule radius [m]."""

    frame_a: str
    frame_b: str
    radius: float = 0.0


def chain_segments(robot: RobotModel, radius: float = 0.0) -> list[Segment]:
    """Segments joint₁ → joint₂ → … → tip along the arm's kinematic chain (joint frames)."""
    model = robot.model
    frames = [f.name for f in model.frames]
    chain = []
    j = int(model.frames[robot.tip_id].parentJoint)
    while j > 0:
        chain.append(model.names[j])
        j = int(model.parents[j])
    chain.reverse()
    points = [n for n in chain if n in frames] + [robot.tip]
    return [Segment(a, b, radius) for a, b in pairwise(points)]


def closest_point_on_segment(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Parameter s ∈ [0, 1] of the point a + s (b − a) closest to c."""
    d = b - a
    dd = float(d @ d)
    if dd < 1e-16:
        return 0.0
    return float(np.clip((c - a) @ d / dd, 0.0, 1.0))


class ObstacleTask(Task):
    r"""Obstacle avoidance (SOCA / MOCA): keep the arm's segments off a sphere (a circle for planar arms).

    z = ‖p − c(t)‖ − ρ − r_link at the closest point p over all segments;
    :math:`J_c = \hat n^T J_p`, :math:`\dot z = \hat n^T(J_p\dot q - u)` and drift
    :math:`\hat n^T a_p + (\dot p - u)^T(I - \hat n\hat n^T)(\dot p - u)/\|p - c\|`
    (docs/theory.md §5.5), p held fixed on its link. Active when z < ``influence``;
    target :math:`\ddot z_t = K(d_i - z) - B\dot z`.

    Args:
        robot: the arm; obstacle: :class:`Sphere` (centre c₀, radius ρ, velocity u).
        segments: the link segments to protect (default :func:`chain_segments`).
        influence: d_i [m]; stiffness K [1/s²]; damping B [1/s].
    """

    def __init__(self, robot: RobotModel, obstacle: Sphere, *, segments: Sequence[Segment] | None = None,
                 influence: float = 0.1, stiffness: float = 400.0, damping: float = 40.0,
                 name: str | None = None, weight: float = 1.0):
        super().__init__(name or f"obstacle_{obstacle.name or 'sphere'}", weight=weight)
        if not isinstance(obstacle, Sphere):
            raise TypeError(f"obstacle must be a hi.Sphere, got {type(obstacle).__name__}")
        self.robot = robot
        self.obstacle = obstacle
        self.segments = list(segments) if segments is not None else chain_segments(robot)
        for s in self.segments:
            robot.frame_id(s.frame_a)
            robot.frame_id(s.frame_b)
        self.influence = positive("influence", influence)
        self.K = positive("stiffness", stiffness)
        self.B = positive("damping", damping, allow_zero=True)

    def clearances(self, state: RobotState, t: float) -> np.ndarray:
        """(segments,) clearance of each segment to the obstacle surface at time t [m] (< 0: inside)."""
        c = self.obstacle.center_at(t)
        out = []
        for seg in self.segments:
            a, b = state.point(seg.frame_a).position, state.point(seg.frame_b).position
            s = closest_point_on_segment(a, b, c)
            out.append(float(np.linalg.norm(a + s * (b - a) - c)) - self.obstacle.radius - seg.radius)
        return np.array(out)

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        c = self.obstacle.center_at(t)
        u = self.obstacle.velocity
        best = None
        for seg in self.segments:
            pa, pb = state.point(seg.frame_a), state.point(seg.frame_b)
            s = closest_point_on_segment(pa.position, pb.position, c)
            p = (1 - s) * pa.position + s * pb.position
            dist = float(np.linalg.norm(p - c))
            z = dist - self.obstacle.radius - seg.radius
            if best is None or z < best[0]:
                best = (z, s, pa, pb, p, dist)
        z, s, pa, pb, p, dist = best  # type: ignore[misc]
        n = (p - c) / max(dist, 1e-12)
        Jp = (1 - s) * pa.jacobian + s * pb.jacobian
        ap = (1 - s) * pa.drift + s * pb.drift
        rel = Jp @ state.v - u
        drift = float(n @ ap) + float(rel @ rel - (n @ rel) ** 2) / max(dist, 1e-12)
        return TaskKinematics(z=np.array([z]), J=n[None, :] @ Jp, drift=np.array([drift]), zdot=np.array([n @ rel]),
                              extras={"point": p, "normal": n, "segment": s})

    def active(self, kin: TaskKinematics, t: float) -> bool:
        return float(kin.z[0]) < self.influence

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        return np.array([self.K * (self.influence - float(kin.z[0])) - self.B * float(kin.zdot[0])])


class CollisionTask(Task):
    r"""Collision avoidance on a priority level (SOCA / MOCA for any shapes): the book's obstacle task with the
    distances of a :class:`~hybrid_impedance.model.CollisionModel` (coal's witness points).

    z = (d_k) over the pairs closer than ``influence`` (each such pair is a row; the closest pair alone when none
    is, then inactive; with ``closest`` always the closest pair alone, as the book's task), with J_c, ż and the
    drift of :meth:`CollisionModel.distances` (docs/theory.md §5.5);
    target :math:`\ddot z_t = K(d_i - z) - B\dot z`: each near pair pushed back to d_i.

    Args:
        collisions: the arm's :class:`~hybrid_impedance.model.CollisionModel` (its obstacles and self pairs).
        influence: d_i [m]; stiffness K [1/s²]; damping B [1/s].
        kinds: which pairs: ``("obstacle", "self")`` (default) or one of them.
    """

    def __init__(self, collisions: Any, *, influence: float = 0.1, stiffness: float = 400.0, damping: float = 40.0,
                 kinds: Sequence[str] = ("obstacle", "self"), closest: bool = False, name: str = "collisions",
                 weight: float = 1.0):
        from ..model import CollisionModel

        super().__init__(name, weight=weight)
        if not isinstance(collisions, CollisionModel):
            raise TypeError(f"collisions must be a hi.model.CollisionModel, got {type(collisions).__name__}")
        bad = set(kinds) - {"obstacle", "self"}
        if bad or not kinds:
            raise InvalidParameter("kinds", list(kinds), "a non-empty subset of ('obstacle', 'self')")
        self.collisions = collisions
        self._ws = (collisions, collisions.workspace())  # its own distance queries (a model may serve several)
        self.kinds = tuple(kinds)
        self.closest = bool(closest)
        self._rows = np.array([k in self.kinds for k in collisions.kinds], dtype=bool)
        if not self._rows.any():
            raise InvalidParameter("kinds", list(kinds),
                                   f"kinds the model has pairs of ({sorted(set(collisions.kinds))})")
        self.influence = positive("influence", influence)
        self.K = positive("stiffness", stiffness)
        self.B = positive("damping", damping, allow_zero=True)

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        if self._ws[0] is not self.collisions:
            self._ws = (self.collisions, self.collisions.workspace())
        D = self.collisions.distances(state.q, state.v, t, self._ws[1])
        idx = np.flatnonzero(self._rows & (D.d < self.influence))
        if idx.size == 0 or self.closest:
            sel = np.flatnonzero(self._rows)
            idx = sel[[int(np.argmin(D.d[sel]))]]
        return TaskKinematics(z=D.d[idx].copy(), J=D.J[idx], drift=D.drift[idx].copy(), zdot=D.d_dot[idx].copy(),
                              extras={"pairs": [D.pairs[i] for i in idx], "distances": D})

    def active(self, kin: TaskKinematics, t: float) -> bool:
        return bool(np.any(kin.z < self.influence))

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        return self.K * (self.influence - kin.z) - self.B * kin.zdot

    def report(self, kin: TaskKinematics) -> np.ndarray:
        """The smallest distance of the pairs watched [m] (the rows vary in number; this does not)."""
        return np.array([float(kin.z.min())])


def plane_frame(normal: object) -> np.ndarray:
    r"""(3, 3) rotation world ← constraint frame whose first axis is the unit ``normal``: the
    :class:`ContactForceTask`'s default frame (docs/theory.md §5.5).

    Columns :math:`(\hat n,\ t_1,\ \hat n\times t_1)` with :math:`t_1 = e_z\times\hat n/\|e_z\times\hat n\|`
    (horizontal; for a normal in the x–y plane of a planar arm the third axis is :math:`e_z`, so the
    in-plane axes are the first two), or :math:`t_1 = e_x` projected on the plane when
    :math:`\hat n = \pm e_z`.

    Args:
        normal: (3,) the plane's normal (world); normalised here.

    Raises:
        DimensionError, NonFiniteError: not a finite (3,) vector. TaskDefinitionError: zero.
    """
    n = as_vector("normal", normal, 3)
    norm = float(np.linalg.norm(n))
    if norm < 1e-12:
        raise TaskDefinitionError("normal must be a non-zero (3,) vector")
    n = n / norm
    t1 = np.cross((0.0, 0.0, 1.0), n)
    if np.linalg.norm(t1) < 1e-9:  # a horizontal plane: the tangent e_x
        t1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    t1 = t1 / np.linalg.norm(t1)
    return np.column_stack([n, t1, np.cross(n, t1)])


def _per_axis(name: str, value: object, m: int, *, allow_zero: bool) -> np.ndarray:
    """A scalar or (m,) gain as an (m,) vector of finite numbers > 0 (≥ 0 with ``allow_zero``).

    Raises:
        DimensionError: neither a scalar nor (m,). InvalidParameter: an entry out of range.
    """
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    elif arr.shape != (m,):
        raise DimensionError(name, f"scalar or ({m},)", arr.shape)
    for i in range(m):
        positive(f"{name}[{i}]", arr[i], allow_zero=allow_zero)
    return arr


class ContactForceTask(Task):
    r"""A point on a link in contact with a second surface: force-controlled on some axes of a
    constraint frame, position-controlled on the others (the book's :math:`S_z`; docs/theory.md §5.5,
    Patel & Shadpey §4.3.2).

    **One-row form** (no ``selection``; the book's Figs. 4.12–4.13): a single force row along the plane's
    normal n̂, the tangential motion free. z = n̂ᵀ(p − p_s) (the distance to the plane, > 0 on the free
    side), :math:`J_c = \hat n^T J_p`, drift :math:`\hat n^T\dot J_p\dot q`, and

    .. math:: M_z\ddot z + B_z\dot z = -(f_d - f_{meas}),\qquad f_{meas} = -\hat n^T F_{ze},

    so that before contact the point approaches the surface at a speed bounded by f_d / B_z.

    **With a selection** S_z = diag(s): one row per axis a_i of the constraint frame R (world ← constraint,
    columns a_i; a planar arm: its two in-plane axes, m = 2, else m = 3):

    .. math::
        z_i = a_i^T(p - p_s),\quad J_{c,i} = a_i^T J_p,\quad \text{drift}_i = a_i^T\dot J_p\dot q,\quad
        \dot z_i = a_i^T\dot p,

    and the CTA of §5.2 per axis (:math:`F_{e,i} = a_i^T F_{ze}`, the force the point exerts;
    :math:`z_{d,i} = a_i^T(p_d(t) - p_s)`, :math:`\dot z_{d,i} = a_i^T\dot p_d`,
    :math:`\ddot z_{d,i} = a_i^T\ddot p_d`):

    .. math::
        \ddot z_{t,i} = \begin{cases}
          M_i^{-1}\big(F_{d,i} - F_{e,i} - B_i\dot z_i\big) & s_i = 0\ \text{(force)}\\
          \ddot z_{d,i} + M_i^{-1}\big(B_i(\dot z_{d,i} - \dot z_i) + K_i(z_{d,i} - z_i)\big)
            & s_i = 1\ \text{(position)}.
        \end{cases}

    Args:
        robot: the arm; surface: :class:`Plane` the point touches (p_s its point, n̂ its normal).
        frame, offset: the point on the link (a frame and (3,) offset in it [m]).
        force: a push f_d ≥ 0 [N] into the surface along n̂ (F_d = −f_d n̂, its components on the
            force axes), or, with a selection, (m,) F_d along each constraint axis [N] (the force the
            point exerts, the library's sign: pushing into the surface is F_d · n̂ < 0).
        mass, damping: M_z [kg], B_z [N·s/m] > 0: scalars, or with a selection scalar or (m,) per axis.
        stiffness: K_z [N/m] ≥ 0 of the position axes, scalar or (m,) (selection only; default 5·10⁴, critically
            damped with the default M_z and B_z: B² = 4 M K).
        selection: (m,) 1 = position-controlled axis, 0 = force-controlled (constraint frame); ``None``: the
            one-row form.
        frame_rotation: (3, 3) rotation world ← constraint frame (selection only; default
            :func:`plane_frame` of n̂: first axis n̂). Planar arms: it must keep e_z (a rotation about z,
            or a flip of z).
        trajectory: desired point position ``traj(t) -> (p, ṗ, p̈)`` ((3,) each, world [m, m/s, m/s²]; a
            :class:`~hybrid_impedance.trajectories.Trajectory` or a callable), read on the position axes
            (selection only; default: hold the point where it is at the first step).
        sensor_index: row of the simulator's force array measuring this point.

    Raises:
        TypeError: ``surface`` not a Plane. FrameNotFound: unknown ``frame``. DimensionError: a
        ``selection``, ``force``, gain or ``frame_rotation`` of the wrong shape. TaskDefinitionError: a
        selection with entries other than 0 and 1, a ``frame_rotation`` that is not a rotation (or does not
        keep a planar arm's plane), a frame, trajectory or stiffness without a selection, a trajectory with
        no position axis. InvalidParameter: a gain or push out of range.
    """

    def __init__(self, robot: RobotModel, surface: Plane, *, frame: str, offset: object = (0.0, 0.0, 0.0),
                 force: object = 100.0, mass: object = 5.0, damping: object = 1000.0, sensor_index: int = 1,
                 name: str = "second_contact", weight: float = 1.0, selection: object = None,
                 frame_rotation: object = None, trajectory: Trajectory | Callable | None = None,
                 stiffness: object = None):
        super().__init__(name, weight=weight)
        if not isinstance(surface, Plane):
            raise TypeError(f"surface must be a hi.Plane, got {type(surface).__name__}")
        robot.frame_id(frame)
        self.surface = surface
        self.frame = frame
        self.offset = as_vector("offset", offset, 3)
        self.sensor_index = int(sensor_index)
        self.planar = bool(robot.planar)
        n = surface.normal
        self.selection: np.ndarray | None  # (m,) S_z's diagonal, None: the one-row form
        self.M: Any  # M_z [kg], B_z [N·s/m], K_z [N/m]: floats (K None) in the one-row form, else (m,) per axis
        self.B: Any
        self.K: Any
        self.force_desired: np.ndarray | None  # (m,) F_d per axis when given so, else from the push f_d
        if selection is None:  # the one-row form, exactly as before the selection
            extra = [k for k, v in (("frame_rotation", frame_rotation), ("trajectory", trajectory),
                                    ("stiffness", stiffness)) if v is not None]
            if extra:
                raise TaskDefinitionError(f"{', '.join(extra)} given without a selection: the one-row "
                                          "ContactForceTask is force-controlled along the normal only; pass "
                                          "selection=(...) (1 = position, 0 = force per axis) to use them")
            self.selection = None
            self.f_d = positive("force", force, allow_zero=True)
            self.M = positive("mass", mass)
            self.B = positive("damping", damping)
            self.K = None
            self.frame_rotation = None
            self.axes = n[None, :]  # (1, 3): the row n̂ᵀ
            self.force_desired = None
            self.trajectory = None
        else:
            m = 2 if self.planar else 3
            sel = as_vector("selection", selection, m)
            if not np.all(np.isin(sel, (0.0, 1.0))):
                raise TaskDefinitionError(f"selection must contain only 0 and 1, got {sel.tolist()}")
            R = plane_frame(n) if frame_rotation is None else as_matrix("frame_rotation", frame_rotation, (3, 3))
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0.0:
                raise TaskDefinitionError(f"frame_rotation must be a rotation matrix (RᵀR = I, det R = +1), "
                                          f"got {R.tolist()}")
            if self.planar and not (abs(abs(R[2, 2]) - 1.0) < 1e-9):
                raise TaskDefinitionError(
                    "frame_rotation must keep the planar arm's plane (its third axis ±e_z, rows: the first two "
                    f"axes); got third axis {R[:, 2].tolist()}"
                    + ("" if frame_rotation is not None else f" from the surface normal {n.tolist()}"))
            if trajectory is not None and not sel.any():
                raise TaskDefinitionError("trajectory given but the selection has no position-controlled axis")
            self.selection = sel
            self.frame_rotation = R
            self.axes = np.ascontiguousarray(R[:, :m].T)  # (m, 3): rows a_iᵀ
            self.M = _per_axis("mass", mass, m, allow_zero=False)
            self.B = _per_axis("damping", damping, m, allow_zero=False)
            self.K = _per_axis("stiffness", 5e4 if stiffness is None else stiffness, m, allow_zero=True)
            if np.ndim(np.asarray(force, dtype=float)) == 0:
                self.f_d = positive("force", force, allow_zero=True)
                self.force_desired = None  # F_d = −f_d (a_iᵀ n̂), from f_d at each step
            else:
                self.force_desired = as_vector("force", force, m)
                self.f_d = float(-(n @ (self.axes.T @ ((1.0 - sel) * self.force_desired))))
            self.trajectory = trajectory
        self.m = self.axes.shape[0]  # rows: 1 in the one-row form, else the frame's axes (2 planar, 3 spatial)
        self.reset()

    def reset(self) -> None:
        self._traj = self.trajectory

    def _init(self, pk: Any) -> None:
        if self._traj is None and self.selection is not None:
            self._traj = Constant(pk.position.copy())

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        """(m,) z = A(p − p_s), J = A J_p (m, nv), drift A J̇_p q̇, ż = A ṗ, A (m, 3) the rows a_iᵀ
        (docs/theory.md §5.5); ``force_jacobian`` J_p (3, nv) for the Jᵀ F_ze feed-forward."""
        pk = state.point(self.frame, self.offset)
        self._init(pk)
        A = self.axes
        d = pk.position - self.surface.point
        # row by row (the one-row form's own operations: n̂ @ x for each vector)
        return TaskKinematics(z=np.array([a @ d for a in A]), J=A @ pk.jacobian,
                              drift=np.array([a @ pk.drift for a in A]),
                              zdot=np.array([a @ pk.velocity for a in A]), force_jacobian=pk.jacobian)

    def measured_push(self, forces: np.ndarray) -> float:
        """Measured normal push f ≥ 0 at the point [N] (0 if that sensor row is absent)."""
        if forces.shape[0] <= self.sensor_index:
            return 0.0
        return float(-(self.surface.normal @ forces[self.sensor_index]))

    def measured_force(self, forces: np.ndarray) -> np.ndarray:
        """(m,) F_e = A F_ze [N]: the measured force the point exerts along each row (zeros without that sensor row)."""
        if forces.shape[0] <= self.sensor_index:
            return np.zeros(self.m)
        F = forces[self.sensor_index]
        return np.array([a @ F for a in self.axes])

    def desired_force(self, t: float = 0.0) -> np.ndarray:
        """(m,) F_d along each row [N] (library sign; used on the force rows): −f_d (A n̂), or the given vector."""
        if self.selection is None:
            return np.array([-self.f_d])
        if self.force_desired is not None:
            return self.force_desired
        return -self.f_d * (self.axes @ self.surface.normal)

    def desired_force_world(self, t: float = 0.0) -> np.ndarray:
        """(3,) desired force of the point in the world on its force axes, Aᵀ (I − S_z) F_d (for logs;
        NaN without a force axis)."""
        if self.selection is None:
            return -self.f_d * self.surface.normal
        free = 1.0 - self.selection
        if not free.any():
            return np.full(3, np.nan)
        return self.axes.T @ (free * self.desired_force(t))

    def desired(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m,) z_d, ż_d, z̈_d of every row at t [m, m/s, m/s²] (read on the position rows; after the first
        :meth:`kinematics` when no trajectory was given).

        Raises:
            TaskDefinitionError: the one-row form (no position rows), or no target yet.
        """
        if self.selection is None or self._traj is None:
            raise TaskDefinitionError(f"task {self.name!r} has no position target "
                                      + ("(the one-row form)" if self.selection is None else "yet (no step taken)"))
        p, v, a = self._traj(t)
        A = self.axes
        return A @ (np.asarray(p, dtype=float) - self.surface.point), A @ np.asarray(v, dtype=float), \
            A @ np.asarray(a, dtype=float)

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        """(m,) z̈_t: the force law on the force rows, the impedance about z_d on the position rows."""
        if self.selection is None:
            f = self.measured_push(forces)
            return np.array([(-(self.f_d - f) - self.B * float(kin.zdot[0])) / self.M])
        z, zdot = np.asarray(kin.z, dtype=float), np.asarray(kin.zdot, dtype=float)
        pos = self.selection == 1.0
        out = np.empty(self.m)
        free = ~pos
        if free.any():
            Fe = self.measured_force(forces)
            out[free] = (self.desired_force(t)[free] - Fe[free] - self.B[free] * zdot[free]) / self.M[free]
        if pos.any():
            zd, zd_dot, zd_ddot = self.desired(t)
            out[pos] = zd_ddot[pos] + (self.B[pos] * (zd_dot[pos] - zdot[pos])
                                       + self.K[pos] * (zd[pos] - z[pos])) / self.M[pos]
        return out

    def force(self, kin: TaskKinematics, forces: np.ndarray) -> np.ndarray | None:
        if forces.shape[0] <= self.sensor_index:
            return None
        return forces[self.sensor_index].copy()


class GradientTask(Task):
    r"""An objective w(q) for the lowest level: rows Lᵀ (H = L Lᵀ), target Lᵀ q̈₀,
    :math:`\ddot q_0 = \kappa H^{-1}\nabla w - D_0 \dot q` (D₀ in 1/s; docs/theory.md §4.4, §5.5).
    ``AHICSelfMotion`` and ``AdaptiveAHIC`` use the rows with the velocity target Lᵀ q̇₀,
    q̇₀ = κ H⁻¹∇w, and ignore D₀ (their K_D damps instead).

    The level then minimises :math:`\|\ddot q - \ddot q_0\|_H^2`: the
    dynamically consistent projection of the gradient step onto what the higher
    levels leave free. Subclasses implement :meth:`gradient` and :meth:`value`.

    Args:
        gain: κ > 0; damping: D₀ ≥ 0 [1/s] (joint damping of the self-motion, scaled by H).
    """

    def __init__(self, name: str | None = None, *, gain: float = 1.0, damping: float = 0.0, weight: float = 1.0):
        super().__init__(name, weight=weight)
        self.gain = positive("gain", gain, allow_zero=True)
        self.damping = positive("damping", damping, allow_zero=True)

    def gradient(self, state: RobotState) -> np.ndarray:
        raise NotImplementedError

    def value(self, state: RobotState) -> float:
        raise NotImplementedError

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        L = state.H_cho[0]  # (lower, with a clean upper triangle)
        n = state.robot.nv
        qdd0, qd0 = np.empty(n), np.empty(n)
        kernels.gradient_step(L, _gradient(self, state, n), state.v, self.gain, self.damping, qdd0, qd0)
        return TaskKinematics(z=np.array([self.value(state)]), J=L.T.copy(), drift=np.zeros(n), zdot=np.zeros(n),
                              extras={"qdd0": qdd0})

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        return kin.J @ kin.extras["qdd0"]

    def _kinematics_chol(self, state: RobotState, t: float, L: np.ndarray) -> TaskKinematics:
        """:meth:`kinematics` with the given lower Cholesky factor L of H (clean
        upper triangle): the same rows Lᵀ and q̈₀, without ``state.H_cho``."""
        n = state.robot.nv
        qdd0, qd0 = np.empty(n), np.empty(n)
        kernels.gradient_step(L, _gradient(self, state, n), state.v, self.gain, self.damping, qdd0, qd0)
        return trusted_kinematics(np.array([self.value(state)]), L.T, np.zeros(n), np.zeros(n), None,
                                  {"qdd0": qdd0, "qd0": qd0})


def _gradient(task: GradientTask, state: RobotState, n: int) -> np.ndarray:
    """A gradient task's ∇w (n,) as a float64 array, checked (a subclass's own gradient is user code)."""
    g = np.asarray(task.gradient(state), dtype=float)
    if g.shape != (n,):
        raise DimensionError(f"{type(task).__name__}.gradient(state)", (n,), g.shape)
    return g


class ManipulabilityTask(GradientTask):
    """Increase Yoshikawa's manipulability √det(J Jᵀ) of the tip rows ``rows``."""

    def __init__(self, *, rows: tuple[int, ...] | None = None, gain: float = 1.0, damping: float = 0.0,
                 name: str = "manipulability", weight: float = 1.0):
        super().__init__(name, gain=gain, damping=damping, weight=weight)
        self.task_rows = rows

    def gradient(self, state: RobotState) -> np.ndarray:
        return state.manipulability_gradient(self.task_rows)

    def value(self, state: RobotState) -> float:
        return state.manipulability(self.task_rows)


class CompatibilityTask(GradientTask):
    """Task compatibility: increase the force transmission ratio β along ``direction`` (3,)."""

    def __init__(self, direction: object, *, gain: float = 1.0, damping: float = 0.0, name: str = "compatibility",
                 weight: float = 1.0):
        super().__init__(name, gain=gain, damping=damping, weight=weight)
        u = as_vector("direction", direction, 3)
        if np.linalg.norm(u) < 1e-12:
            raise TaskDefinitionError("direction must be a non-zero (3,) vector")
        self.direction = u / np.linalg.norm(u)

    def gradient(self, state: RobotState) -> np.ndarray:
        return state.force_transmission_gradient(self.direction)

    def value(self, state: RobotState) -> float:
        return state.force_transmission_ratio(self.direction)


class PostureTask(GradientTask):
    """Pull towards a posture: w(q) = −½ ‖q_ref ⊖ q‖², i.e. q̈₀ = H⁻¹(κ (q_ref ⊖ q)) − D₀ q̇.

    ``posture`` is a configuration (nq,); q_ref ⊖ q = ``RobotModel.difference(q, q_ref)`` (nv,) is
    q_ref − q when nq = nv, and takes a continuous joint the short way round."""

    def __init__(self, posture: object, *, gain: float = 1.0, damping: float = 0.0, name: str = "posture",
                 weight: float = 1.0):
        super().__init__(name, gain=gain, damping=damping, weight=weight)
        self.posture = np.asarray(posture, dtype=float)

    def gradient(self, state: RobotState) -> np.ndarray:
        if state.robot.nq == state.robot.nv:
            return self.posture - state.q
        return state.robot.difference(state.q, self.posture)

    def value(self, state: RobotState) -> float:
        d = self.gradient(state)
        return -0.5 * float(d @ d)

    def _kinematics_chol(self, state: RobotState, t: float, L: np.ndarray) -> TaskKinematics:
        cls = type(self)
        if (cls.gradient is not PostureTask.gradient or cls.value is not PostureTask.value
                or self.posture.shape != state.q.shape or state.q.shape != state.v.shape):
            return super()._kinematics_chol(state, t, L)
        n = state.robot.nv
        qdd0, qd0 = np.empty(n), np.empty(n)
        w = kernels.posture_step(L, state.q, self.posture, state.v, self.gain, self.damping, qdd0, qd0)
        return trusted_kinematics(np.array([w]), L.T, np.zeros(n), np.zeros(n), None, {"qdd0": qdd0, "qd0": qd0})
