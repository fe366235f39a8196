r"""Additional tasks of the AHIC family (docs/theory.md §5.5, Patel & Shadpey §4.3.2).

Each is a coordinate z(q) with its Jacobian and drift, a target acceleration
from its own impedance, and an activation rule:

* :class:`JointLimitTask` — z = q_i, active inside a margin of a limit;
* :class:`ObstacleTask` — z = clearance between the arm's link segments and a
  (possibly moving) sphere/circle, active inside an influence distance;
* :class:`ContactForceTask` — a point on a link pushing on a second surface;
* :class:`GradientTask` and its subclasses :class:`ManipulabilityTask`,
  :class:`CompatibilityTask` (force transmission ratio β) and
  :class:`PostureTask` — objectives for the lowest level, rows
  :math:`L^T` (H = L Lᵀ) and target :math:`L^T\ddot q_0`, :math:`\ddot q_0 = \kappa H^{-1}\nabla w - D_0\dot q`,
  so that the level minimises :math:`\|\ddot q - \ddot q_0\|_H^2`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import numpy as np

from .._validation import as_vector, positive
from ..errors import DimensionError, FrameNotFound, InvalidParameter, TaskDefinitionError
from ..geometry import Plane, Sphere
from ..model import RobotModel, RobotState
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


class ContactForceTask(Task):
    r"""A point on a link pushing with ``force`` [N] on a second surface (docs/theory.md §5.5).

    z = n̂ᵀ(p − p_s) (distance to the plane, > 0 on the free side), J = n̂ᵀ J_p.
    Force-controlled along the normal: :math:`M_z\ddot z + B_z\dot z = -(f_d - f_{meas})`
    with :math:`f_{meas} = -\hat n^T F_{ze}` the measured push, so that before contact
    the point approaches the surface at a speed bounded by f_d / B_z.

    Args:
        robot: the arm; surface: :class:`Plane` the point pushes on.
        frame, offset: the point on the link (a frame and (3,) offset in it [m]).
        force: desired push f_d ≥ 0 [N]. mass M_z [kg], damping B_z [N·s/m].
        sensor_index: row of the simulator's force array measuring this point.
    """

    def __init__(self, robot: RobotModel, surface: Plane, *, frame: str, offset: object = (0.0, 0.0, 0.0),
                 force: float = 100.0, mass: float = 5.0, damping: float = 1000.0, sensor_index: int = 1,
                 name: str = "second_contact", weight: float = 1.0):
        super().__init__(name, weight=weight)
        if not isinstance(surface, Plane):
            raise TypeError(f"surface must be a hi.Plane, got {type(surface).__name__}")
        robot.frame_id(frame)
        self.surface = surface
        self.frame = frame
        self.offset = as_vector("offset", offset, 3)
        self.f_d = positive("force", force, allow_zero=True)
        self.M = positive("mass", mass)
        self.B = positive("damping", damping)
        self.sensor_index = int(sensor_index)

    def kinematics(self, state: RobotState, t: float) -> TaskKinematics:
        pk = state.point(self.frame, self.offset)
        n = self.surface.normal
        return TaskKinematics(z=np.array([n @ (pk.position - self.surface.point)]), J=n[None, :] @ pk.jacobian,
                              drift=np.array([n @ pk.drift]), zdot=np.array([n @ pk.velocity]),
                              force_jacobian=pk.jacobian)

    def measured_push(self, forces: np.ndarray) -> float:
        """Measured normal push f ≥ 0 at the point [N] (0 if that sensor row is absent)."""
        if forces.shape[0] <= self.sensor_index:
            return 0.0
        return float(-(self.surface.normal @ forces[self.sensor_index]))

    def target(self, kin: TaskKinematics, t: float, forces: np.ndarray) -> np.ndarray:
        f = self.measured_push(forces)
        return np.array([(-(self.f_d - f) - self.B * float(kin.zdot[0])) / self.M])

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
