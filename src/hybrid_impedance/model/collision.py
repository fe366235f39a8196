r"""Distances between the arm, its obstacles and itself (coal, through Pinocchio), with their Jacobians and drifts.

A :class:`CollisionModel` holds the arm's collision geometry — the URDF's, with every mesh replaced once by its
convex hull (coal's distance on a raw mesh BVH takes milliseconds, on its hull microseconds), or capsules along
the links (:meth:`CollisionModel.capsules`), or the user's own ``pinocchio.GeometryModel`` — and the
:class:`Obstacle` objects (any coal shape: sphere, box, capsule, cylinder, half-space, convex mesh; fixed, or
moving with a pose and twist given as functions of t). Its pairs are every link against every obstacle and,
with ``self_collision``, the link pairs that are neither adjacent in the tree nor disabled by the robot's SRDF.

:meth:`CollisionModel.distances` returns, per pair at (q, q̇, t) (docs/theory.md §5.5, §9.2):

* the signed distance d (negative: penetrating; coal's EPA), the witness points p₁ on the first object and p₂
  on the second, and the unit normal n from p₁ to p₂ (world frame);
* the distance Jacobian, the row J (nv,) with ḋ = J q̇ + nᵀ v₂ (v₂: the obstacle's velocity at p₂, zero for a
  link), J = nᵀ (J_{p₂} − J_{p₁}) with J_{pᵢ} the linear Jacobian of the witness point held fixed in its body;
* the drift h with d̈ = J q̈ + h, for the centre points c₁ = p₁ − ρ₁n, c₂ = p₂ + ρ₂n held fixed in their bodies
  (ρ: a sphere's or a capsule's radius, 0 for every other shape):

.. math::
    h = n^{\mathsf T}(\ddot c_2 - \ddot c_1)\big|_{\ddot q = 0} + \dot n^{\mathsf T}(\dot c_2 - \dot c_1),\qquad
    \dot n = \frac{(I - nn^{\mathsf T})(\dot c_2 - \dot c_1)}{\|c_2 - c_1\|}\ \text{(both shapes round)},\quad
    \dot n = 0\ \text{(one of them flat-faced)},

  with an obstacle's point moving with its twist and twist rate. The first derivative is exact for convex shapes
  (the witness points' sliding does not change the distance to first order). The second is exact for two
  spheres (and the sphere–segment pairs of ``ObstacleTask``); for a flat face it holds the face's normal, and at a
  polytope's edge or vertex it leaves out the positive curvature term, so the safety rows (§9.2) err on the safe
  side.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import InvalidParameter, ModelError

try:
    import coal
except ImportError:  # pragma: no cover - older pinocchio ships hppfcl
    import hppfcl as coal  # type: ignore[no-redef]

__all__ = ["SHAPES", "Closest", "CollisionModel", "Distances", "Obstacle"]

#: The coal shapes an :class:`Obstacle` (or a user's geometry) may have: convex, so that distances are fast and
#: signed. A raw mesh (``coal.BVHModelBase``) is turned into its convex hull once.
SHAPES = (coal.Sphere, coal.Box, coal.Capsule, coal.Cylinder, coal.Halfspace, coal.ConvexBase, coal.Cone,
          coal.Ellipsoid)

_LWA = pin.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class Obstacle:
    """A rigid obstacle of any convex coal shape.

    Args:
        name: unique name.
        shape: ``coal.Sphere``, ``Box``, ``Capsule``, ``Cylinder``, ``Halfspace``, ``Convex`` (from a mesh:
            :func:`convex_hull`), ... (:data:`SHAPES`; a ``coal.BVHModel`` mesh becomes its convex hull).
        pose: where it is: a ``pinocchio.SE3`` (fixed), or a function ``t -> (SE3, twist)`` or
            ``t -> (SE3, twist, twist_rate)`` with the twist (6,) = (linear velocity of the shape's origin,
            angular velocity) in the world frame [m/s, rad/s] and its time derivative [m/s², rad/s²]
            (zero when not returned).
    """

    name: str
    shape: Any
    pose: Any = field(default_factory=pin.SE3.Identity)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InvalidParameter("Obstacle.name", self.name, "a non-empty string")
        if isinstance(self.shape, coal.BVHModelBase):
            object.__setattr__(self, "shape", convex_hull(self.shape, self.name))
        if not isinstance(self.shape, SHAPES):
            raise InvalidParameter(f"Obstacle {self.name!r}: shape", type(self.shape).__name__,
                                   f"a convex coal shape ({', '.join(s.__name__ for s in SHAPES)}) or a mesh")
        if not (isinstance(self.pose, pin.SE3) or callable(self.pose)):
            raise InvalidParameter(f"Obstacle {self.name!r}: pose", type(self.pose).__name__,
                                   "a pinocchio.SE3 or a function t -> (SE3, twist[, twist_rate])")

    @property
    def moving(self) -> bool:
        """Whether the pose is a function of time."""
        return not isinstance(self.pose, pin.SE3)

    def at(self, t: float) -> tuple[pin.SE3, np.ndarray, np.ndarray]:
        """(pose, twist (6,), twist rate (6,)) at time t [s] (world frame; zeros for a fixed obstacle)."""
        if not self.moving:
            return self.pose, np.zeros(6), np.zeros(6)
        out = self.pose(t)
        if not isinstance(out, tuple) or len(out) not in (2, 3) or not isinstance(out[0], pin.SE3):
            raise InvalidParameter(f"Obstacle {self.name!r}: pose({t})", type(out).__name__,
                                   "(SE3, twist (6,)) or (SE3, twist, twist_rate)")
        twist = np.asarray(out[1], dtype=float).reshape(6)
        rate = np.asarray(out[2], dtype=float).reshape(6) if len(out) == 3 else np.zeros(6)
        return out[0], twist, rate


def convex_hull(mesh: Any, name: str = "mesh") -> Any:
    """The convex hull (``coal.ConvexBase``) of a coal mesh (``BVHModelBase``), built once with Qhull.

    Raises:
        ModelError: coal cannot build it (the message names the geometry).
    """
    try:
        mesh.buildConvexHull(True, "Qt")
        hull = mesh.convex
    except Exception as err:  # coal raises bare RuntimeErrors
        raise ModelError(f"geometry {name!r}: coal could not build the convex hull of its mesh ({err})") from err
    if hull is None:
        raise ModelError(f"geometry {name!r}: coal built no convex hull of its mesh (too few vertices?)")
    return hull


@dataclass(frozen=True)
class Distances:
    """Every pair of a :class:`CollisionModel` at one (q, q̇, t) (P pairs, nv joints; world frame, metres).

    Attributes:
        pairs: (P,) (first, second) names; kinds: (P,) "obstacle" or "self".
        d: (P,) signed distances [m]; p1, p2: (P, 3) witness points; n: (P, 3) unit normals from p1 to p2.
        J: (P, nv) distance Jacobians (ḋ = J q̇ + nᵀ v₂); d_dot: (P,) ḋ [m/s]; drift: (P,) h with d̈ = J q̈ + h.
    """

    pairs: tuple[tuple[str, str], ...]
    kinds: tuple[str, ...]
    d: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    n: np.ndarray
    J: np.ndarray
    d_dot: np.ndarray
    drift: np.ndarray

    def closest(self, kind: str | None = None) -> int:
        """Index of the smallest distance (of ``kind`` pairs only if given); -1 without pairs."""
        idx = [i for i, k in enumerate(self.kinds) if kind is None or k == kind]
        return -1 if not idx else idx[int(np.argmin(self.d[idx]))]


@dataclass(frozen=True)
class Closest:
    """The closest pair of a :class:`CollisionModel` at one (q, t) (:meth:`CollisionModel.closest`).

    Attributes:
        index: the pair's index in ``CollisionModel.pairs``; pair: its (first, second) names; kind: "obstacle"
            or "self"; d: its signed distance [m]; p1, p2: (3,) its witness points on the first and the second
            object (world frame [m]).
    """

    index: int
    pair: tuple[str, str]
    kind: str
    d: float
    p1: np.ndarray
    p2: np.ndarray


class CollisionModel:
    """The arm's collision geometry, its obstacles and the pairs whose distances are watched.

    Args:
        robot: the arm (:class:`~hybrid_impedance.model.RobotModel`).
        obstacles: :class:`Obstacle` objects.
        geometry: the arm's geometry: ``None`` for the robot's collision model (meshes as convex hulls), or a
            ``pinocchio.GeometryModel`` of this robot's model (e.g. :meth:`capsules`).
        self_collision: also watch the link pairs that are not adjacent and that the SRDF does not disable.
        srdf: the robot's SRDF (default: ``robot.srdf``, the one example-robot-data ships); ``None`` for none.

    Raises:
        ModelError: the robot has no collision geometry (use :meth:`capsules`), or a shape is not convex.
    """

    def __init__(self, robot: Any, obstacles: Sequence[Obstacle] = (), *, geometry: pin.GeometryModel | None = None,
                 self_collision: bool = True, srdf: str | Path | bool | None = True) -> None:
        self.robot = robot
        src = robot.collision_model if geometry is None else geometry
        if src is None or src.ngeoms == 0:
            raise ModelError(f"robot {robot.name!r} has no collision geometry: give one (CollisionModel.capsules("
                             "robot, radius) builds capsules along its links)")
        gm = pin.GeometryModel()
        for go in src.geometryObjects:
            if go.parentJoint == 0:
                continue  # fixed to the base: it cannot move away from anything
            copy = go.copy()
            if isinstance(copy.geometry, coal.BVHModelBase):
                copy.geometry = convex_hull(copy.geometry, copy.name)
            elif not isinstance(copy.geometry, SHAPES):
                raise ModelError(f"geometry {copy.name!r} of robot {robot.name!r} is a {type(copy.geometry).__name__}"
                                 f": a convex coal shape or a mesh was expected")
            gm.addGeometryObject(copy)
        self.links = tuple(go.name for go in gm.geometryObjects)
        names = [o.name for o in obstacles]
        dup = sorted({n for n in names if names.count(n) > 1} | (set(names) & set(self.links)))
        if dup:
            raise InvalidParameter("obstacles", dup, "unique names, none a link geometry's")
        self.obstacles = tuple(obstacles)
        self._obstacle_ids = []
        for o in self.obstacles:
            M, _, _ = o.at(0.0)
            self._obstacle_ids.append(gm.addGeometryObject(pin.GeometryObject(o.name, 0, 0, M, o.shape)))
        nlinks = len(self.links)
        pairs: list[tuple[int, int]] = []
        if self_collision:
            gm.addAllCollisionPairs()
            path = getattr(robot, "srdf", None) if srdf is True else (None if srdf is False else srdf)
            if path is not None:
                pin.removeCollisionPairs(robot.model, gm, str(path), False)
            model = robot.model
            for cp in list(gm.collisionPairs):
                a, b = gm.geometryObjects[cp.first], gm.geometryObjects[cp.second]
                ja, jb = a.parentJoint, b.parentJoint
                if cp.first >= nlinks or cp.second >= nlinks or ja == jb or model.parents[ja] == jb or \
                        model.parents[jb] == ja:
                    continue
                pairs.append((cp.first, cp.second))
            gm.removeAllCollisionPairs()
        obstacle_pairs = [(i, k) for k in self._obstacle_ids for i in range(nlinks)]
        self._pairs = obstacle_pairs + pairs
        for a, b in self._pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        self.geometry = gm
        self.data = gm.createData()
        for req in self.data.distanceRequests:
            req.gjk_tolerance = req.epa_tolerance = 1e-10  # witness points to rounding (their FD checks need it)
        self._pin = robot.model.createData()
        self._last: tuple | None = None  # (q, t, q̇, Distances) of the last distances() call
        self.pairs = tuple((gm.geometryObjects[a].name, gm.geometryObjects[b].name) for a, b in self._pairs)
        # each pair's two bodies: a joint index, or njoints + i for obstacle i
        body = {gid: robot.model.njoints + i for i, gid in enumerate(self._obstacle_ids)}
        radius = [_rounding(go.geometry) for go in gm.geometryObjects]
        self._rounding = np.array([[radius[a] or 0.0, radius[b] or 0.0] for a, b in self._pairs]).reshape(-1, 2)
        self._round = np.array([radius[a] is not None and radius[b] is not None for a, b in self._pairs], dtype=bool)
        self._bodies = np.array([[body.get(g, gm.geometryObjects[g].parentJoint) for g in pair]
                                 for pair in self._pairs], dtype=np.intp).reshape(-1, 2)
        self.kinds = tuple("obstacle" if b in self._obstacle_ids else "self" for _, b in self._pairs)

    @classmethod
    def capsules(cls, robot: Any, radius: float, obstacles: Sequence[Obstacle] = (), **kw: Any) -> CollisionModel:
        """A model whose link geometry is a capsule of ``radius`` [m] along each segment joint → next joint
        (→ tip) of the chain (``tasks.chain_segments``' segments), each on the joint that moves it (radius 0: the
        segments themselves)."""
        if not radius >= 0:
            raise InvalidParameter("radius", radius, ">= 0 [m]")
        model, data = robot.model, robot.model.createData()
        q0 = robot.neutral()
        pin.framesForwardKinematics(model, data, q0)
        gm = pin.GeometryModel()
        chain, j = [], int(model.frames[robot.tip_id].parentJoint)
        while j > 0:
            chain.append(j)
            j = int(model.parents[j])
        chain.reverse()
        ends = [data.oMi[j].translation for j in chain[1:]] + [data.oMf[robot.tip_id].translation]
        for j, end in zip(chain, ends, strict=True):
            Mj = data.oMi[j]
            a, b = np.zeros(3), Mj.actInv(end)  # in the joint frame
            length = float(np.linalg.norm(b - a))
            if length < 1e-9:
                continue
            z = (b - a) / length
            R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), z).matrix()
            placement = pin.SE3(R, 0.5 * (a + b))
            gm.addGeometryObject(pin.GeometryObject(f"{model.names[j]}_capsule", j, 0, placement,
                                                    coal.Capsule(radius, length)))
        return cls(robot, obstacles, geometry=gm, **kw)

    def __len__(self) -> int:
        return len(self._pairs)

    def _place(self, t: float) -> list[tuple[pin.SE3, np.ndarray, np.ndarray]]:
        """Put every obstacle where it is at t; its (pose, twist, twist rate)."""
        out = []
        for o, gid in zip(self.obstacles, self._obstacle_ids, strict=True):
            M, twist, rate = o.at(t)
            self.geometry.geometryObjects[gid].placement = M
            out.append((M, twist, rate))
        return out

    def signed_distances(self, q: np.ndarray, t: float = 0.0) -> np.ndarray:
        """(P,) every pair's signed distance [m] at (q, t), without Jacobians or drifts: those of the last
        :meth:`distances` call when it had the same q and t (a controller's and a simulator's view of one
        control step share one computation)."""
        q = np.asarray(q, dtype=float)
        last = self._last
        if last is not None and last[1] == float(t) and np.array_equal(last[0], q):
            return last[3].d
        self._place(t)
        pin.computeDistances(self.robot.model, self._pin, self.geometry, self.data, q)
        return np.array([res.min_distance for res in self.data.distanceResults])

    def closest(self, q: np.ndarray, t: float = 0.0, kind: str | None = None) -> Closest | None:
        """The closest pair at (q, t) (of ``kind`` pairs only, "obstacle" or "self", if given) with its witness
        points (world frame [m]); ``None`` when the model has no such pair. Shares :meth:`signed_distances`'
        computation."""
        if kind not in (None, "obstacle", "self"):
            raise InvalidParameter("kind", kind, "None, 'obstacle' or 'self'")
        d = self.signed_distances(q, t)
        idx = [i for i, k in enumerate(self.kinds) if kind is None or k == kind]
        if not idx:
            return None
        k = idx[int(np.argmin(d[idx]))]
        last = self._last
        if last is not None and last[1] == float(t) and np.array_equal(last[0], np.asarray(q, dtype=float)):
            p1, p2 = last[3].p1[k].copy(), last[3].p2[k].copy()
        else:
            res = self.data.distanceResults[k]
            p1, p2 = np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())
        return Closest(k, self.pairs[k], self.kinds[k], float(d[k]), p1, p2)

    def distances(self, q: np.ndarray, v: np.ndarray | None = None, t: float = 0.0) -> Distances:
        """Every pair's distance, witness points, normal, Jacobian, ḋ and drift at (q, q̇, t) (module docstring).
        A second call with the same (q, q̇, t) (the safety rows and a :class:`CollisionTask` of one step) returns
        the first one's (read-only) result.

        q: (nq,) configuration; v: (nv,) velocity (zeros by default); t: time [s] (moving obstacles)."""
        robot, gm, gd, model, data = self.robot, self.geometry, self.data, self.robot.model, self._pin
        nv, nj = robot.nv, model.njoints
        q = np.asarray(q, dtype=float)
        v = np.zeros(nv) if v is None else np.asarray(v, dtype=float)
        last = self._last
        if last is not None and last[1] == float(t) and np.array_equal(last[0], q) and np.array_equal(last[2], v):
            return last[3]
        # the motion of every body: joints (LWA at their origin, q̈ = 0), then the obstacles
        nb = nj + len(self.obstacles)
        O, V, W, A, AL = (np.zeros((nb, 3)) for _ in range(5))
        Jl, Ja = np.zeros((nb, 3, nv)), np.zeros((nb, 3, nv))
        for i, (M, twist, rate) in enumerate(self._place(t)):
            b = nj + i
            O[b], V[b], W[b], A[b], AL[b] = M.translation, twist[:3], twist[3:], rate[:3], rate[3:]
        pin.forwardKinematics(model, data, q, v, np.zeros(nv))
        pin.computeJointJacobians(model, data, q)
        pin.computeDistances(model, data, gm, gd, q)
        for j in range(1, nj):
            O[j] = data.oMi[j].translation
            vel = pin.getVelocity(model, data, j, _LWA)
            acc = pin.getClassicalAcceleration(model, data, j, _LWA)
            V[j], W[j], A[j], AL[j] = vel.linear, vel.angular, acc.linear, acc.angular
            Jj = pin.getJointJacobian(model, data, j, _LWA)
            Jl[j], Ja[j] = Jj[:3], Jj[3:]
        P = len(self._pairs)
        d, p1, p2, n = np.empty(P), np.empty((P, 3)), np.empty((P, 3)), np.empty((P, 3))
        for k in range(P):
            res = gd.distanceResults[k]
            d[k] = res.min_distance
            p1[k], p2[k] = res.getNearestPoint1(), res.getNearestPoint2()
            n[k] = res.normal
        b1, b2 = self._bodies[:, 0], self._bodies[:, 1]
        # the centre points c₁ = p₁ − ρ₁n, c₂ = p₂ + ρ₂n (ρ: a sphere's or capsule's radius, 0 for the others),
        # held fixed in their bodies: their velocities and accelerations at q̈ = 0
        rho1, rho2 = self._rounding[:, 0], self._rounding[:, 1]
        r1, r2 = p1 - rho1[:, None] * n - O[b1], p2 + rho2[:, None] * n - O[b2]
        v1 = V[b1] + _cross(W[b1], r1)
        v2 = V[b2] + _cross(W[b2], r2)
        a1 = A[b1] + _cross(AL[b1], r1) + _cross(W[b1], _cross(W[b1], r1))
        a2 = A[b2] + _cross(AL[b2], r2) + _cross(W[b2], _cross(W[b2], r2))
        # J_p = J_lin − [r]× J_ang; J = nᵀ (J_p2 − J_p1)
        Jp1 = Jl[b1] - _skew_times(r1, Ja[b1])
        Jp2 = Jl[b2] - _skew_times(r2, Ja[b2])
        J = np.einsum("pi,pij->pj", n, Jp2 - Jp1)
        rel = v2 - v1
        d_dot = np.einsum("pi,pi->p", n, rel)
        # ṅᵀ(ċ₂ − ċ₁) with ṅ = (I − nnᵀ)(ċ₂ − ċ₁)/|c₂ − c₁| for two round shapes; 0 when one is flat-faced
        gap = d + rho1 + rho2
        curved = self._round & (gap > 1e-9)
        inv = np.where(curved, 1.0 / np.where(curved, gap, 1.0), 0.0)
        n_dot_rel = (np.einsum("pi,pi->p", rel, rel) - d_dot**2) * inv
        drift = np.einsum("pi,pi->p", n, a2 - a1) + n_dot_rel
        for arr in (d, p1, p2, n, J, d_dot, drift):
            arr.flags.writeable = False  # shared by the callers of one step
        out = Distances(self.pairs, self.kinds, d, p1, p2, n, J, d_dot, drift)
        self._last = (q.copy(), float(t), v.copy(), out)
        return out


def _rounding(shape: Any) -> float | None:
    """A round shape's radius (a sphere's, a capsule's: its surface is its centre set grown by it), ``None`` for
    a shape with flat faces (box, convex, half-space, cylinder, cone, ellipsoid: their normal is held)."""
    if isinstance(shape, coal.Sphere | coal.Capsule):
        return float(shape.radius)
    return None


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (P, 3) arrays (numpy's ``cross`` costs tens of µs per call at these sizes)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _skew_times(r: np.ndarray, M: np.ndarray) -> np.ndarray:
    """[r]× M row-wise: r (P, 3), M (P, 3, nv) → (P, 3, nv)."""
    out = np.empty_like(M)
    out[:, 0] = r[:, 1, None] * M[:, 2] - r[:, 2, None] * M[:, 1]
    out[:, 1] = r[:, 2, None] * M[:, 0] - r[:, 0, None] * M[:, 2]
    out[:, 2] = r[:, 0, None] * M[:, 1] - r[:, 1, None] * M[:, 0]
    return out
