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
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from ..errors import InvalidParameter, ModelError
from . import kernels

try:
    import coal
except ImportError:  # pragma: no cover - older pinocchio ships hppfcl
    import hppfcl as coal  # type: ignore[no-redef]

__all__ = ["SHAPES", "Closest", "CollisionModel", "CollisionWorkspace", "Distances", "NearBounds", "Obstacle"]

#: The coal shapes an :class:`Obstacle` (or a user's geometry) may have: convex, so that distances are fast and
#: signed. A raw mesh (``coal.BVHModelBase``) is turned into its convex hull once.
SHAPES = (coal.Sphere, coal.Box, coal.Capsule, coal.Cylinder, coal.Halfspace, coal.ConvexBase, coal.Cone,
          coal.Ellipsoid)

_NO_INDEX = np.zeros(0, dtype=np.intp)

#: Whether :func:`settle_coal` has run in this process.
_COAL_SETTLED = False


def settle_coal() -> None:
    """Put coal's process-wide distance state where every process starts from, once per process (the first
    :class:`CollisionModel` calls it).

    coal 3.0 keeps state across all its distance queries, whatever geometry data they use: the first query between
    a many-vertex convex hull and a box sets it, and every later distance depends on it at the level of GJK's
    tolerance (1e-11 m on the Panda's hulls; measured). A controller's collision rows amplify that, up to 5e-7 rad/s²
    in q̈ on a near-degenerate active set, so a step would depend on which query came first in the process. One
    fixed query (a 300-vertex hull against a box) sets the state as the arms' first queries set it, and the distances
    after it are the same bits whatever queries follow (``tests/test_determinism.py``). Queries made through coal
    before the library's first :class:`CollisionModel` are outside this.
    """
    global _COAL_SETTLED
    if _COAL_SETTLED:
        return
    pts = np.random.default_rng(0).normal(size=(300, 3))
    pts *= 0.05 / np.linalg.norm(pts, axis=1)[:, None]
    mesh = coal.BVHModelOBBRSS()
    mesh.beginModel(0, len(pts))
    mesh.addVertices(pts)
    mesh.endModel()
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    req.gjk_tolerance = req.epa_tolerance = 1e-10
    coal.distance(convex_hull(mesh, "settle"), coal.Transform3s(), coal.Box(0.1, 0.1, 0.1),
                  coal.Transform3s(np.eye(3), np.array([0.3, 0.2, 0.1])), req, res)
    _COAL_SETTLED = True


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


class Distances(NamedTuple):
    """Every pair of a :class:`CollisionModel` at one (q, q̇, t) (P pairs, nv joints; world frame, metres).

    Attributes:
        pairs: (P,) (first, second) names; kinds: (P,) "obstacle" or "self".
        d: (P,) signed distances [m]; p1, p2: (P, 3) witness points; n: (P, 3) unit normals from p1 to p2.
        J: (P, nv) distance Jacobians (ḋ = J q̇ + nᵀ v₂); d_dot: (P,) ḋ [m/s]; drift: (P,) h with d̈ = J q̈ + h.
        index: (P,) int the pairs' indices in ``CollisionModel.pairs`` (all of them from
            :meth:`CollisionModel.distances`, the near ones from :meth:`CollisionModel.near`).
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
    index: np.ndarray = _NO_INDEX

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


class NearBounds(NamedTuple):
    """The pairs of :meth:`CollisionModel.near_bounds` (k pairs, nv joints): ``index`` (k,) int64 in
    ``CollisionModel.pairs``, ``d`` (k,) their distances [m], and bounds of what :meth:`CollisionModel.near` would
    give: ``weights`` (k, nv) ≥ abs(J) entrywise, ``rate`` (k,) ≥ abs(ḋ) [m/s], ``drift`` (k,) ≥ abs(h) [m/s²]."""

    index: np.ndarray
    d: np.ndarray
    weights: np.ndarray
    rate: np.ndarray
    drift: np.ndarray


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
        settle_coal()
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
        self.pairs = tuple((gm.geometryObjects[a].name, gm.geometryObjects[b].name) for a, b in self._pairs)
        # each pair's two bodies: a joint index, or njoints + i for obstacle i
        nj = robot.model.njoints
        body = {gid: nj + i for i, gid in enumerate(self._obstacle_ids)}
        radius = [_rounding(go.geometry) for go in gm.geometryObjects]
        self._rounding = np.array([[radius[a] or 0.0, radius[b] or 0.0] for a, b in self._pairs]).reshape(-1, 2)
        self._round = np.array([radius[a] is not None and radius[b] is not None for a, b in self._pairs], dtype=bool)
        self._bodies = np.array([[body.get(g, gm.geometryObjects[g].parentJoint) for g in pair]
                                 for pair in self._pairs], dtype=np.intp).reshape(-1, 2)
        self.kinds = tuple("obstacle" if b in self._obstacle_ids else "self" for _, b in self._pairs)
        kinds = np.array(self.kinds, dtype=object)
        self._kind_index = {None: np.arange(len(self.kinds)), "obstacle": np.flatnonzero(kinds == "obstacle"),
                            "self": np.flatnonzero(kinds == "self")}
        nv = robot.nv
        obstacle = [b - nj if b >= nj else -1 for b in self._bodies[:, 1]]
        self._consts = np.hstack([_reach_weights(robot, gm, self._pairs, self._bodies),
                                  np.array(obstacle, dtype=float).reshape(-1, 1), self._rounding,
                                  self._round.astype(float).reshape(-1, 1), self._bodies.astype(float)])
        self._radius = np.array([_extent(o.shape) for o in self.obstacles]).reshape(-1)
        self._shared = _shared_joints(robot, self._bodies)
        self._support = _support(robot.model, nv)
        self._zero_v = np.zeros(nv)
        self._no_bounds = NearBounds(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, nv)), np.zeros(0),
                                     np.zeros(0))
        self._no_pairs = _frozen(Distances((), (), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)),
                                           np.zeros((0, nv)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.intp)))
        self._fixed_state = None if any(o.moving for o in self.obstacles) else self._obstacle_state(0.0)
        self._default = CollisionWorkspace(self)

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

    def workspace(self) -> CollisionWorkspace:
        """A new :class:`CollisionWorkspace` for this model's queries (a controller's stack keeps its own)."""
        return CollisionWorkspace(self)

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

    def _obstacle_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Place the obstacles at t: their poses (m, 12) [O, R row-major] and motions (m, 15) [O V W A α]
        (world frame; the kernels' inputs). Computed once for fixed obstacles."""
        fixed = getattr(self, "_fixed_state", None)
        if fixed is not None:
            return fixed
        m = len(self.obstacles)
        poses, motion = np.zeros((m, 12)), np.zeros((m, 15))
        for i, (M, twist, rate) in enumerate(self._place(t)):
            poses[i, :3], poses[i, 3:] = M.translation, M.rotation.reshape(-1)
            motion[i, :3], motion[i, 3:9], motion[i, 9:] = M.translation, twist, rate
        return poses, motion

    def _broad_phase(self, ws: CollisionWorkspace, q: np.ndarray, t: float,
                     threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """The broad phase of :meth:`near` and :meth:`near_bounds` in ``ws``: the joint positions, the obstacles'
        poses and motion at t, and the number of candidate pairs (``ws.work[0, :nc]``,
        :func:`~hybrid_impedance.model.kernels.distance_bounds`), whose coal pairs it activates (the others off)."""
        qj = np.ascontiguousarray(self.robot.joint_positions(q))
        poses, motion = self._obstacle_state(t)
        work = ws.work
        nc, nt = kernels.distance_bounds(qj, poses, ws.refs, self._consts, self._radius, threshold, ws.active,
                                         work)
        if nt:
            gd, active = ws.near_data, ws.active
            for k in work[1, :nt].tolist():
                (gd.activateCollisionPair if active[k] else gd.deactivateCollisionPair)(k)
        return qj, poses, motion, nc

    def near(self, q: np.ndarray, v: np.ndarray | None = None, t: float = 0.0, threshold: float = 0.2,
             workspace: CollisionWorkspace | None = None) -> Distances:
        """:meth:`distances` of the pairs closer than ``threshold`` [m] only (in the order of :attr:`pairs`;
        ``Distances.index`` says which), at a cost that grows with their number, not with all pairs'.

        A broad phase bounds every pair's distance from below by the last distance computed for it and how far its
        points can have moved since (:func:`~hybrid_impedance.model.kernels.distance_bounds`); coal computes the
        pairs whose bound is below ``threshold``, and their Jacobians and drifts follow for those whose distance is
        (:func:`~hybrid_impedance.model.kernels.distance_rows`). The bound being conservative, the result is the
        pairs of :meth:`distances` with d < threshold whatever came before. A second call with the same arguments
        returns the first one's result (its arrays are shared by the callers of one step: read them, do not
        write them; they are not flagged read-only, which would cost the control step more than the rest of this
        bookkeeping)."""
        ws = self._default if workspace is None else workspace
        robot = self.robot
        nv = robot.nv
        q = np.asarray(q, dtype=float)
        v = self._zero_v if v is None else np.asarray(v, dtype=float)
        key = (q.tobytes(), v.tobytes(), float(t), float(threshold))
        last = ws.near_last
        if last is not None and last[0] == key:
            return last[1]
        t, threshold = key[2], key[3]
        qj, poses, motion, nc = self._broad_phase(ws, q, t, threshold)
        work, gd = ws.work, ws.near_data
        if nc == 0:
            out = self._no_pairs
        else:
            model, data, gm = robot.model, ws.pin, self.geometry
            pin.computeJointJacobiansTimeVariation(model, data, q, v)
            coal_key = (key[0], key[2], key[3])
            if ws.coal_key != coal_key:  # (near_bounds at this q, t computed every candidate already)
                pin.updateGeometryPlacements(model, data, gm, gd)
                pin.computeDistances(gm, gd)
                ws.coal_key = coal_key
            res = ws.near_results
            cand = work[0, :nc]
            sub = [res[k] for k in cand.tolist()]
            d_all = [r.min_distance for r in sub]
            pts = []
            for r in sub:
                pts.append(r.getNearestPoint1())
                pts.append(r.getNearestPoint2())
            normals = ws.normals
            if min(d_all) <= 1e-3:
                for a, dist in enumerate(d_all):
                    if dist <= 1e-3:  # close or penetrating: coal's normal (EPA's when penetrating)
                        normals[a] = sub[a].normal
            arrays = (np.empty(nc, dtype=np.int64), np.empty(nc), np.empty((nc, 3)), np.empty((nc, 3)),
                      np.empty((nc, 3)), np.empty((nc, nv)), np.empty(nc), np.empty(nc))
            k = kernels.distance_rows(cand, (np.array(d_all), np.array(pts), normals),
                                      (qj, poses, v, (self._support, data.J, data.dJ, motion)),
                                      (ws.refs, self._consts), threshold, arrays, ws.scratch)
            if k < nc:
                arrays = tuple([a[:k] for a in arrays])
            il = arrays[0].tolist()
            pairs, kinds = self.pairs, self.kinds
            out = Distances(tuple([pairs[i] for i in il]), tuple([kinds[i] for i in il]), *arrays[1:], arrays[0])
        ws.near_last = (key, out)
        return out

    def near_bounds(self, q: np.ndarray, v: np.ndarray | None = None, t: float = 0.0,
                    threshold: float = 0.2, workspace: CollisionWorkspace | None = None) -> NearBounds:
        """The pairs of :meth:`near` (closer than ``threshold`` [m]) with their distances and, instead of their
        witness points, Jacobians and drifts, bounds of them (:func:`~hybrid_impedance.model.kernels.rate_bounds`,
        ``near_bound_rows``): abs(J_i) ≤ ``weights[:, i]``, abs(ḋ) ≤ ``rate``, abs(h) ≤ ``drift``. Costs coal's
        distances of the broad phase's candidates only; a following :meth:`near` at the same q and t reuses them."""
        ws = self._default if workspace is None else workspace
        robot = self.robot
        q = np.asarray(q, dtype=float)
        v = self._zero_v if v is None else np.asarray(v, dtype=float)
        t, threshold = float(t), float(threshold)
        qj, poses, motion, nc = self._broad_phase(ws, q, t, threshold)
        work, gd = ws.work, ws.near_data
        if nc == 0:
            return self._no_bounds
        pin.computeDistances(robot.model, ws.pin, self.geometry, gd, q)
        ws.coal_key = (q.tobytes(), t, threshold)
        res = ws.near_results
        cand = work[0, :nc]
        d_all = np.array([res[k].min_distance for k in cand.tolist()])
        nv = robot.nv
        arrays = (np.empty(nc, dtype=np.int64), np.empty(nc), np.empty((nc, nv)), np.empty(nc), np.empty(nc))
        k = kernels.near_bound_rows(cand, d_all, (qj, poses, v, motion, self._radius),
                                    (ws.refs, self._consts, self._shared), threshold, arrays)
        if k < nc:
            arrays = tuple([a[:k] for a in arrays])
        return NearBounds(*arrays)

    def signed_distances(self, q: np.ndarray, t: float = 0.0,
                         workspace: CollisionWorkspace | None = None) -> np.ndarray:
        """(P,) every pair's signed distance [m] at (q, t), without Jacobians or drifts (read-only). A second call
        at the same q and t, or one after :meth:`distances` there, shares the first one's computation (a
        controller's and a simulator's view of one control step)."""
        ws = self._default if workspace is None else workspace
        q = np.asarray(q, dtype=float)
        t = float(t)
        last = ws.last
        if last is not None and last[1] == t and np.array_equal(last[0], q):
            return last[3].d
        signed = ws.signed
        if signed is not None and signed[1] == t and np.array_equal(signed[0], q):
            return signed[2]
        self._place(t)
        pin.computeDistances(self.robot.model, ws.pin, self.geometry, ws.data, q)
        d = np.array([res.min_distance for res in ws.results])
        d.flags.writeable = False
        ws.signed = (q.copy(), t, d)
        ws.data_at = ws.signed
        return d

    def closest(self, q: np.ndarray, t: float = 0.0, kind: str | None = None,
                workspace: CollisionWorkspace | None = None) -> Closest | None:
        """The closest pair at (q, t) (of ``kind`` pairs only, "obstacle" or "self", if given) with its witness
        points (world frame [m]); ``None`` when the model has no such pair. Shares :meth:`signed_distances`'
        computation (one per (q, t) whatever the kinds asked)."""
        ws = self._default if workspace is None else workspace
        idx = self._kind_index.get(kind)
        if idx is None:
            raise InvalidParameter("kind", kind, "None, 'obstacle' or 'self'")
        d = self.signed_distances(q, t, ws)
        if not idx.size:
            return None
        k = int(idx[int(np.argmin(d[idx]))])
        at = ws.data_at  # the (q, t) whose results ws.data holds
        last = ws.last
        if last is not None and last[1] == float(t) and np.array_equal(last[0], np.asarray(q, dtype=float)):
            p1, p2 = last[3].p1[k].copy(), last[3].p2[k].copy()
        elif at is not None and at[1] == float(t) and np.array_equal(at[0], np.asarray(q, dtype=float)):
            res = ws.results[k]
            p1, p2 = np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())
        else:  # (ws.data was overwritten since: compute again)
            ws.signed = None
            return self.closest(q, t, kind)
        return Closest(k, self.pairs[k], self.kinds[k], float(d[k]), p1, p2)

    def distances(self, q: np.ndarray, v: np.ndarray | None = None, t: float = 0.0,
                  workspace: CollisionWorkspace | None = None) -> Distances:
        """Every pair's distance, witness points, normal, Jacobian, ḋ and drift at (q, q̇, t) (module docstring;
        :func:`~hybrid_impedance.model.kernels.distance_terms`). A second call with the same (q, q̇, t) returns the
        first one's (read-only) result; :meth:`near` computes only the pairs closer than a threshold.

        q: (nq,) configuration; v: (nv,) velocity (zeros by default); t: time [s] (moving obstacles)."""
        ws = self._default if workspace is None else workspace
        robot, gm, gd, model, data = self.robot, self.geometry, ws.data, self.robot.model, ws.pin
        q = np.asarray(q, dtype=float)
        v = np.zeros(robot.nv) if v is None else np.asarray(v, dtype=float)
        last = ws.last
        if last is not None and last[1] == float(t) and np.array_equal(last[0], q) and np.array_equal(last[2], v):
            return last[3]
        _, motion = self._obstacle_state(t)
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        pin.updateGeometryPlacements(model, data, gm, gd)
        pin.computeDistances(gm, gd)
        P = len(self._pairs)
        d, p1, p2, n = np.empty(P), np.empty((P, 3)), np.empty((P, 3)), np.empty((P, 3))
        for k, res in enumerate(ws.results):
            d[k] = res.min_distance
            p1[k], p2[k] = res.getNearestPoint1(), res.getNearestPoint2()
            n[k] = res.normal
        idx = np.arange(P, dtype=np.int64)
        J, d_dot, drift = np.empty((P, robot.nv)), np.empty(P), np.empty(P)
        kernels.distance_terms(idx, d, (p1, p2), self._consts, (self._support, data.J, data.dJ, motion), v,
                               (J, d_dot, drift, n), ws.scratch)
        out = _frozen(Distances(self.pairs, self.kinds, d, p1, p2, n, J, d_dot, drift, idx))
        ws.last = (q.copy(), float(t), v.copy(), out)
        ws.data_at = (ws.last[0], ws.last[1])
        return out


class CollisionWorkspace:
    """The mutable state of a :class:`CollisionModel`'s queries: Pinocchio's and coal's data (coal starts each pair's
    GJK from where that pair's last call ended, so a distance depends at rounding level on the calls before it), the
    broad phase's references and the memos of the last calls. A model has a default one; each controller's stack
    makes its own (:meth:`CollisionModel.workspace`), so that its steps depend on its own calls only."""

    def __init__(self, model: CollisionModel) -> None:
        gm, P, nv = model.geometry, len(model), model.robot.nv
        self.pin = model.robot.model.createData()
        self.data = _geometry_data(gm)  # every pair: distances(), signed_distances(), closest()
        self.results = list(self.data.distanceResults)  # references into data (indexing it costs ~1 µs)
        self.last: tuple | None = None  # (q, t, q̇, Distances) of the last distances() call
        self.signed: tuple | None = None  # (q, t, d) of the last signed_distances() computation
        self.data_at: tuple | None = None  # (q, t) of the results data holds
        # the near pairs' own data: only the pairs the broad phase keeps are active in it (near(), near_bounds())
        self.near_data = _geometry_data(gm)
        self.near_data.deactivateAllCollisionPairs()
        self.near_results = list(self.near_data.distanceResults)
        self.near_last: tuple | None = None  # ((q, v, t, threshold) key, Distances) of the last near() call
        self.coal_key: tuple | None = None  # (q bytes, t, threshold) of near_data's last coal computation
        self.active = np.zeros(P, dtype=bool)
        self.work = np.zeros((2, P), dtype=np.int64)
        self.refs = np.zeros((P, nv + 13))
        self.refs[:, nv + kernels.REF_D] = -np.inf
        self.normals = np.zeros((P, 3))
        self.scratch = np.zeros(6 * nv + 18)


def _geometry_data(gm: pin.GeometryModel) -> pin.GeometryData:
    """The geometry data of gm, with each pair's witness points to rounding (GJK and EPA tolerances 1e-10, which
    their finite-difference checks need). coal starts each pair's GJK from where its last call ended (about half
    the cost on the arms' convex hulls): a distance depends on the placements and, at rounding level (~1e-16 m),
    on that pair's previous call, the same for the same sequence of calls."""
    gd = gm.createData()
    for req in gd.distanceRequests:
        req.gjk_tolerance = req.epa_tolerance = 1e-10
    return gd


def _frozen(D: Distances) -> Distances:
    """D with its arrays read-only (shared by the callers of one step)."""
    for arr in (D.d, D.p1, D.p2, D.n, D.J, D.d_dot, D.drift, D.index):
        arr.flags.writeable = False
    return D


def _support(model: pin.Model, nv: int) -> np.ndarray:
    """(njoints, nv): 1.0 where velocity column j moves joint body b (b's supporting joints)."""
    out = np.zeros((model.njoints, nv))
    for b in range(1, model.njoints):
        for j in model.supports[b]:
            if j > 0:
                out[b, model.joints[j].idx_v : model.joints[j].idx_v + model.joints[j].nv] = 1.0
    return out


def _shared_joints(robot: Any, bodies: np.ndarray) -> np.ndarray:
    """(P, nv): 1.0 where a revolute (or continuous) joint moves both bodies of a pair (their common ancestors;
    none for an obstacle pair)."""
    model = robot.model
    nj = model.njoints
    out = np.zeros((bodies.shape[0], robot.nv))
    for k, (b1, b2) in enumerate(bodies):
        if b1 >= nj or b2 >= nj:
            continue
        for j in set(int(a) for a in model.supports[int(b1)]) & set(int(a) for a in model.supports[int(b2)]):
            if j > 0 and "P" not in model.joints[j].shortname().replace("JointModel", ""):
                out[k, model.joints[j].idx_v] = 1.0
    return out


def _extent(shape: Any) -> float:
    """How far a shape's points reach from its origin [m] (its local AABB's bounding sphere; inf for a
    half-space)."""
    shape.computeLocalAABB()
    r = float(np.linalg.norm(np.asarray(shape.aabb_center)) + shape.aabb_radius)
    return r if np.isfinite(r) else np.inf


def _reach_weights(robot: Any, gm: pin.GeometryModel, pairs: list[tuple[int, int]], bodies: np.ndarray) -> np.ndarray:
    """(P, nv) the broad phase's weights: how far [m per rad, or 1 per m] a point of either of a pair's bodies can
    move per unit of each joint that moves one body and not the other (a joint moving both changes nothing).

    For a revolute joint i and a geometry g on joint b: the lengths of the joint placements from i to b (a
    prismatic joint between them adds its largest |q|) plus g's reach from b's origin (its placement and
    extent); 1 for a prismatic joint i; inf where it cannot be bounded (an unbounded prismatic joint on the way)."""
    model = robot.model
    nj, nv = model.njoints, robot.nv
    qmin, qmax = robot.joint_min, robot.joint_max

    def prismatic(j: int) -> bool:
        return "P" in model.joints[j].shortname().replace("JointModel", "")

    def chain(j: int) -> list[int]:
        return [int(a) for a in model.supports[j] if a > 0]

    def reach(i: int, b: int, g: int) -> float:
        """A point of geometry g (on joint b) per unit of joint i (an ancestor of b)."""
        if prismatic(i):
            return 1.0
        path = chain(b)
        length = 0.0
        for k in path[path.index(i) + 1 :]:
            length += float(np.linalg.norm(model.jointPlacements[k].translation))
            if prismatic(k):
                iv = model.joints[k].idx_v
                length += float(max(abs(qmin[iv]), abs(qmax[iv])))
        go = gm.geometryObjects[g]
        return length + float(np.linalg.norm(go.placement.translation)) + _extent(go.geometry)

    out = np.zeros((len(pairs), nv))
    for k, ((g1, g2), (b1, b2)) in enumerate(zip(pairs, bodies, strict=True)):
        s1 = set(chain(int(b1))) if b1 < nj else set()
        s2 = set(chain(int(b2))) if b2 < nj else set()
        for g, b, own, other in ((g1, b1, s1, s2), (g2, b2, s2, s1)):
            for i in own - other:
                out[k, model.joints[i].idx_v] += reach(i, int(b), g)
    return out


def _rounding(shape: Any) -> float | None:
    """A round shape's radius (a sphere's, a capsule's: its surface is its centre set grown by it), ``None`` for
    a shape with flat faces (box, convex, half-space, cylinder, cone, ellipsoid: their normal is held)."""
    if isinstance(shape, coal.Sphere | coal.Capsule):
        return float(shape.radius)
    return None
