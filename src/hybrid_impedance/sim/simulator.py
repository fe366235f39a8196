r"""`Simulator`: semi-implicit Euler with ABA, compliant contacts, controller at its own rate.

Per physics step (``docs/theory.md §8``):

.. math::
    \ddot q = \mathrm{ABA}(q, \dot q, \tau - f(\dot q) - \textstyle\sum_p J_p^T F_p),\quad
    \dot q^+ = \dot q + \Delta t\,\ddot q,\quad q^+ = q \oplus \Delta t\,\dot q^+

The controller is called every ``1/control_rate`` seconds and its torque held
(zero-order hold) over the physics substeps in between; the force sensor is
sampled at the control instants.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numba import njit

from .._blas import single_threaded_blas
from .._validation import as_vector, positive
from .._validation import finite_vector as _all_finite
from .._validation import finite_vectors as _all_finite2
from .._version import __version__
from ..controllers.base import ControllerBase
from ..errors import HybridImpedanceError, InvalidParameter, NonFiniteError, UnstableStepError
from ..model import CollisionModel, Obstacle, RobotModel
from ..model.kernels import point_jacobian
from ..tasks import Limits
from .contacts import FRICTION_VELOCITY, ContactPoint, Plane, Surface, force_law
from .log import Log, LogRecorder
from .obstacles import describe_obstacle, pose_series_key, pose_vector
from .sensor import ForceSensor

__all__ = ["STEP_SAFETY", "Simulator", "StepEstimate", "friction_step_bound"]

_LWA = pin.LOCAL_WORLD_ALIGNED

#: Fraction of the stability limit of semi-implicit Euler that a step may use
#: (the effective mass changes with the posture).
STEP_SAFETY = 0.5

#: Wall time after which an automatic progress bar appears [s].
PROGRESS_AFTER = 2.0


@njit(cache=True, nogil=True, inline="always")
def _euler_entry(v: float, a: float, dt: float) -> tuple[float, float]:
    """One entry of the semi-implicit Euler step (docs/theory.md §8.3): (v⁺ = v + Δt·a, Δq = Δt·v⁺), in
    the two roundings of NumPy's ``v + dt * a`` and ``dt * v`` (no fastmath, so no fused multiply-add).
    The one definition: :func:`_euler` and :func:`_euler_flat`, and so every stepper loop, take it."""
    w = v + dt * a
    return w, dt * w


@njit(cache=True, nogil=True)
def _euler(v: np.ndarray, a: np.ndarray, dt: float, dq: np.ndarray, out: np.ndarray) -> None:
    """Semi-implicit Euler velocity update (:func:`_euler_entry`): ``out`` (nv,) = v⁺ = v + Δt·a and ``dq`` (nv,)
    = Δt·v⁺ (``out`` may be ``v``)."""
    for i in range(v.shape[0]):
        out[i], dq[i] = _euler_entry(v[i], a[i], dt)


@njit(cache=True, nogil=True)
def _euler_flat(v: np.ndarray, a: np.ndarray, dt: float, q: np.ndarray, v_out: np.ndarray, q_out: np.ndarray) -> None:
    """:func:`_euler` and ``pinocchio.integrate`` for joints whose configuration is a vector space
    (``_FLAT_JOINTS``: q⁺ = q + Δt·v⁺): v_out = v + Δt·a, q_out = q + Δt·v_out, in the same roundings
    (the outputs may be the inputs)."""
    for i in range(v.shape[0]):
        w, d = _euler_entry(v[i], a[i], dt)
        v_out[i] = w
        q_out[i] = q[i] + d


#: Joints whose ``pinocchio.integrate`` is q + v (1-dof revolute and prismatic joints, bounded).
_FLAT_JOINTS = frozenset(f"JointModel{k}" for k in (
    "RX", "RY", "RZ", "PX", "PY", "PZ", "RevoluteUnaligned", "PrismaticUnaligned"))


@njit(cache=True, nogil=True)
def _plane_point(M, J, off, has_off, v, N, P, prm, Fi, y):
    """One contact point against planes only (the hot path of :meth:`Simulator._contact`, compiled):
    the point x = pos + Rf·off (``has_off``) of a frame at M = [Rf pos; 0 1] (4, 4) with LWA Jacobian J (6, nv),
    planes with outward normals N (S, 3) through points P (S, 3), ``prm`` (S, 3) = (K, D, μ) each.

    Fills Fi (3,) with the sum of :func:`~hybrid_impedance.geometry.force_law` over the planes
    the point is under, and y (nv,) = J_pᵀ Fi when some of them pushes (f_n > 0). Returns 0 (under
    no plane), 1 (forces, none pushing) or 2 (pushing).
    """
    nv = v.shape[0]
    x = np.empty(3)
    r = np.zeros(3)
    for a in range(3):
        if has_off:
            r[a] = M[a, 0] * off[0] + M[a, 1] * off[1] + M[a, 2] * off[2]
        x[a] = M[a, 3] + r[a]
    Jp = np.empty((3, nv))
    xdot = np.zeros(3)
    found = pushes = have = False
    for s in range(N.shape[0]):
        dist = 0.0
        for a in range(3):
            dist += N[s, a] * (x[a] - P[s, a])
        if dist >= 0.0:
            continue
        if not have:
            if has_off:  # J_v − [r]× J_ω
                point_jacobian(J[:3], J[3:], r, Jp)
            else:
                Jp[:] = J[:3]
            for a in range(3):
                acc = 0.0
                for j in range(nv):
                    acc += Jp[a, j] * v[j]
                xdot[a] = acc
            have = True
        fn, f = force_law(prm[s, 0], prm[s, 1], prm[s, 2], -dist, N[s], xdot)
        pushes = pushes or fn > 0.0
        for a in range(3):
            Fi[a] = f[a] if not found else Fi[a] + f[a]
        found = True
    if not found:
        return 0
    if not pushes:
        return 1
    for j in range(nv):
        y[j] = Fi[0] * Jp[0, j] + Fi[1] * Jp[1, j] + Fi[2] * Jp[2, j]
    return 2


@njit(cache=True, nogil=True)
def _plane_substep(M, J, off, has_off, v, N, P, prm, tau, F_out, y, tau_out):
    """:func:`_plane_point` for the tip alone, then the torque of the next physics step:
    F_out (3,) the force (0 under no plane), y (nv,) = J_pᵀ F when a plane pushes, and
    tau_out = τ − y (τ when none pushes; the same rounding as NumPy's ``tau - y``). Returns
    :func:`_plane_point`'s code."""
    code = _plane_point(M, J, off, has_off, v, N, P, prm, F_out, y)
    if code == 0:
        F_out[:] = 0.0
    if code == 2:
        for j in range(tau.shape[0]):
            tau_out[j] = tau[j] - y[j]
    else:
        tau_out[:] = tau
    return code


@dataclass(frozen=True)
class StepEstimate:
    """Largest stable physics step for one contact point against one surface (``friction``: whether the
    friction bound, not the spring's, sets it)."""

    surface: str
    point: str
    stiffness: float
    effective_mass: float
    dt_max: float
    friction: bool = False


def friction_step_bound(effective_mass: float, friction: float, normal_force: float) -> float:
    r"""The largest step [s] semi-implicit Euler resolves regularised Coulomb friction with (docs/theory.md §8.5):
    its tangential damping μ f_n / v_ε on the effective mass m [kg] needs
    :math:`\Delta t < 2 m v_\varepsilon / (\mu f_n)`, times :data:`STEP_SAFETY`; inf without friction or push."""
    if friction <= 0.0 or normal_force <= 0.0:
        return math.inf
    return STEP_SAFETY * 2.0 * effective_mass * FRICTION_VELOCITY / (friction * normal_force)


class Simulator:
    r"""Closed-loop simulation of an arm, a controller and compliant surfaces.

    Args:
        robot: the arm (its own ``pinocchio.Data`` is created here).
        contacts: surfaces the robot can touch (:class:`Plane`, :class:`Sphere`).
        dt: physics step [s], ≤ 1e-2.
        control_rate: controller frequency [Hz]; ``1/control_rate`` must be a
            whole number of physics steps (it is rounded to the nearest).
        contact_points: points of the robot that touch surfaces; default: the tip only.
            Force arrays are (k, 3) in this order.
        sensor: :class:`ForceSensor` (default ideal).
        joint_damping: viscous joint friction f(q̇) = D q̇ [Nm·s/rad], scalar or (nv,).
        substeps: ``"refuse"`` (default): a ``dt`` too large for the stiffest
            contact raises :class:`UnstableStepError`; ``"auto"``: the step is
            divided until it is stable.
        obstacles: things that are *not* physical (the robot touches only ``contacts``) but logged, for views
            and clearance metrics: sphere surfaces (:class:`Sphere`; their centres, ``extras["obstacle<j>_center"]``
            (T, 3) [m], j their index in this list) and :class:`~hybrid_impedance.Obstacle` objects of any coal
            shape (their poses, ``extras["obstacle_pose:<name>"]`` (T, 7): position [m] and quaternion (x, y, z, w),
            world frame; see :mod:`hybrid_impedance.sim.obstacles`). ``log.meta["obstacles"]`` describes each, in
            this order (a sphere's centre, radius, velocity; an ``Obstacle``'s shape, its dimensions and pose at
            t = 0), so that a saved log is drawn again without the objects.
        collisions: a :class:`~hybrid_impedance.CollisionModel` of this robot (the same ``RobotModel`` object)
            whose clearances are logged at every control instant, as ``extras`` (T,) [m]: ``"clearance"``, the
            smallest signed distance over all its pairs, ``"clearance_obstacle"`` over its arm–obstacle pairs and
            ``"clearance_self"`` over its self pairs (NaN where it has no pair of that kind): the minima of
            :meth:`CollisionModel.distances` at the logged (q, t) (computed without its Jacobians), against the
            model's own obstacles, which need not be those of ``obstacles``; and the closest pair
            (:meth:`CollisionModel.closest`, the one whose distance is ``"clearance"``): ``"closest_pair"`` (T,)
            its index in ``log.meta["collisions"]["pair_names"]`` (−1 where the model has no pair) and
            ``"closest_p1"``, ``"closest_p2"`` (T, 3) its witness points on the first and the second object of the
            pair [m], world frame (NaN where there is no pair); Meshcat draws them as a line
            (:mod:`hybrid_impedance.viz.meshcat`). ``log.meta["collisions"]`` counts the pairs, names them
            (``"pair_names"``: [first, second] per pair, ``"pair_kinds"``: "obstacle" or "self") and, when the
            controller's :class:`~hybrid_impedance.Limits` (``controller.stack.limits``) has ``collisions``, gives
            its ``"safety_distance"``, ``"collision_watch"`` and ``"margin"`` = their sum [m] (the distance below
            which a pair gets a safety row). These and the obstacle series replace a controller's ``extras`` of
            the same names.

    Raises:
        InvalidParameter: dt or control_rate out of range; an obstacle neither a :class:`Surface` nor an
            ``Obstacle``, two ``Obstacle`` objects with one name; ``collisions`` not a ``CollisionModel`` of
            ``robot``.
    """

    def __init__(
        self,
        robot: RobotModel,
        contacts: Sequence[Surface] = (),
        *,
        dt: float = 1e-3,
        control_rate: float = 500.0,
        contact_points: Sequence[ContactPoint] | None = None,
        sensor: ForceSensor | None = None,
        joint_damping: object = 0.0,
        substeps: str = "refuse",
        obstacles: Sequence[Surface | Obstacle] = (),
        collisions: CollisionModel | None = None,
    ) -> None:
        self.robot = robot
        self.contacts = list(contacts)
        for c in self.contacts:
            if not isinstance(c, Surface):
                raise TypeError(f"contacts must be hi.Plane or hi.Sphere objects, got {type(c).__name__}")
        self.obstacles = list(obstacles)
        names = []
        for j, ob in enumerate(self.obstacles):
            if isinstance(ob, Obstacle):
                ob.at(0.0)  # a bad pose function fails here, not in the run
                names.append(ob.name)
            elif not isinstance(ob, Surface):
                raise InvalidParameter(f"obstacles[{j}]", type(ob).__name__, "a hi.Sphere (a Surface) or a hi.Obstacle")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InvalidParameter("obstacles", dup, "Obstacle objects with unique names")
        if collisions is not None:
            if not isinstance(collisions, CollisionModel):
                raise InvalidParameter("collisions", type(collisions).__name__, "a hi.CollisionModel or None")
            if collisions.robot is not robot:
                raise InvalidParameter("collisions", f"a CollisionModel of robot {collisions.robot.name!r}",
                                       f"one built on this simulator's robot {robot.name!r} (the same RobotModel)")
        self.collisions = collisions
        self.dt = positive("dt", dt, upper=1e-2)
        rate = positive("control_rate", control_rate, upper=1e5)
        ratio = 1.0 / (rate * self.dt)
        if ratio < 1.0 - 1e-9:
            raise InvalidParameter("control_rate", rate, f"<= 1/dt = {1 / self.dt:g} Hz")
        self.substeps_per_control = max(1, round(ratio))
        self.control_period = self.substeps_per_control * self.dt
        self.control_rate = 1.0 / self.control_period
        self.contact_points = list(contact_points) if contact_points is not None else [ContactPoint()]
        self._point_frames = [
            robot.tip_id if cp.frame is None else robot.frame_id(cp.frame) for cp in self.contact_points
        ]
        self._point_offsets = [np.asarray(cp.offset, dtype=float) for cp in self.contact_points]
        for s in self.contacts:
            for i in s.points or ():
                if not 0 <= i < len(self.contact_points):
                    raise InvalidParameter(f"{s.name or type(s).__name__}.points", s.points,
                                           f"indices of the {len(self.contact_points)} contact points")
        self.sensor = sensor or ForceSensor()
        d = np.broadcast_to(np.asarray(joint_damping, dtype=float), (robot.nv,)).copy()
        if np.any(d < 0) or not np.all(np.isfinite(d)):
            raise InvalidParameter("joint_damping", d.tolist(), "finite values >= 0")
        self.joint_damping = d
        if substeps not in ("refuse", "auto"):
            raise InvalidParameter("substeps", substeps, "'refuse' or 'auto'")
        self.substeps = substeps
        self.data = robot.create_data()
        self.last_log: Log | None = None
        self._plan_for: list[Surface] | None = None  # the surfaces ``_plan`` was made for
        self._plan: list = []
        self._planes: Callable | None = None  # the planes-only path, a function of v (None: general)
        self._plane_points: list[tuple] | None = None  # its points (:meth:`_plane_plan`)
        self._model, self._k, self._nv = robot.model, len(self.contact_points), robot.nv
        model = robot.model
        #: q⁺ = q + Δt·v⁺ in one compiled call (else ``pinocchio.integrate``)
        self._flat_q = all(model.joints[i].shortname() in _FLAT_JOINTS for i in range(1, model.njoints))

    # -- stability --------------------------------------------------------

    def stable_steps(self, q: object, normal_force: float | None = None) -> list[StepEstimate]:
        r"""Largest stable step per (surface, contact point) at configuration q.

        Effective mass at the point: :math:`m = 1/\lambda_{\max}(J_p H^{-1} J_p^T)`
        (the lightest direction); limit of semi-implicit Euler on
        :math:`m\ddot x + D\dot x + Kx = 0`: :math:`\Delta t < (\sqrt{D^2 + 4Km} - D)/K`,
        times :data:`STEP_SAFETY` (``docs/theory.md §8``). With ``normal_force`` (the largest push f_n [N] the
        run expects), a surface with friction also bounds the step by :func:`friction_step_bound`.
        """
        qv = as_vector("q", q, self.robot.nq)
        model, data = self.robot.model, self.data
        M = pin.crba(model, data, qv)
        H = np.triu(M) + np.triu(M, 1).T
        pin.computeJointJacobians(model, data, qv)
        pin.updateFramePlacements(model, data)
        out = []
        for i, cp in enumerate(self.contact_points):
            Jp = self._point_jacobian(i)
            lam_max = float(np.linalg.eigvalsh(Jp @ np.linalg.solve(H, Jp.T)).max())
            m_eff = 1.0 / max(lam_max, 1e-300)
            for s in self.contacts:
                if s.points is not None and i not in s.points:
                    continue
                K, D = s.stiffness, s.damping
                dt_max = STEP_SAFETY * (math.sqrt(D * D + 4 * K * m_eff) - D) / K
                dt_fr = math.inf if normal_force is None else friction_step_bound(m_eff, s.friction, normal_force)
                out.append(StepEstimate(s.name or type(s).__name__, cp.label(), K, m_eff, min(dt_max, dt_fr),
                                        dt_fr < dt_max))
        return out

    def _physics_step(self, q0: np.ndarray) -> tuple[float, int]:
        """(dt, substeps per control period) after the stability check."""
        est = self.stable_steps(q0)
        if not est:
            return self.dt, self.substeps_per_control
        worst = min(est, key=lambda e: e.dt_max)
        if self.dt <= worst.dt_max:
            return self.dt, self.substeps_per_control
        if self.substeps == "refuse":
            raise UnstableStepError(self.dt, worst.dt_max, worst.stiffness,
                                    f"surface {worst.surface!r} at point {worst.point!r}")
        n = math.ceil(self.control_period / worst.dt_max)
        return self.control_period / n, n

    # -- contact forces ---------------------------------------------------

    def _point_jacobian(self, i: int) -> np.ndarray:
        model, data = self.robot.model, self.data
        fid = self._point_frames[i]
        J = pin.getFrameJacobian(model, data, fid, _LWA)
        off = self._point_offsets[i]
        if not off.any():
            return J[:3]
        r = data.oMf[fid].rotation @ off
        return point_jacobian(J[:3], J[3:], r, np.empty((3, J.shape[1])))

    def _make_plan(self) -> None:
        """The contact plan of the current surfaces (:meth:`_contact_plan`, and the planes-only path)."""
        self._plan = self._contact_plan()
        self._plan_for = list(self.contacts)
        planes = self._plane_points = self._plane_plan(self._plan)
        self._planes = None if planes is None else self._contact_planes(planes)

    def _contact_plan(self) -> list[tuple[int, int, np.ndarray | None, list[tuple]]]:
        """Per contact point that some surface acts on: (index, frame id, offset or ``None`` if
        zero, surfaces) with each surface as (kind, surface, normal, point, K, D, μ), kind 0: a
        :class:`Plane` (distance inlined; normal and point are the plane's), 1: another surface
        with the standard force law (one ``geometry`` call), 2: a surface with its own ``contact``."""
        plan = []
        for i, (fid, off) in enumerate(zip(self._point_frames, self._point_offsets, strict=True)):
            surfaces = []
            for s in self.contacts:
                if s.points is not None and i not in s.points:
                    continue
                cls = type(s)
                if cls.contact is not Surface.contact:
                    kind = 2
                elif cls.geometry is Plane.geometry:
                    kind = 0
                else:
                    kind = 1
                n, p = (s.normal, s.point) if kind == 0 else (None, None)
                surfaces.append((kind, s, n, p, s.stiffness, s.damping, s.friction))
            if surfaces:
                plan.append((i, fid, off if off.any() else None, surfaces))
        return plan

    def _plane_plan(self, plan) -> list[tuple] | None:
        """:meth:`_contact_plan` for :func:`_plane_point` when every surface is a :class:`Plane` (standard
        force law): per point (index, frame id, offset, has offset, N (S, 3), P (S, 3), (K, D, μ) (S, 3)),
        or ``None`` (the general path)."""
        out = []
        for i, fid, off, surfaces in plan:
            if any(kind != 0 for kind, *_ in surfaces):
                return None
            N = np.array([n for _, _, n, _, _, _, _ in surfaces], dtype=float)
            P = np.array([p for _, _, _, p, _, _, _ in surfaces], dtype=float)
            prm = np.array([(K, D, mu) for *_, K, D, mu in surfaces], dtype=float)
            has_off = off is not None
            out.append((i, fid, off if has_off else np.zeros(3), has_off, N, P, prm))
        return out

    def _contact_planes(self, planes: list[tuple]) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]:
        """:meth:`_contact` against planes only (the points of :meth:`_plane_plan`) as a function of v,
        the joint Jacobians current: one compiled call per point (:func:`_plane_point`)."""
        model, data, nv, k = self._model, self.data, self._nv, self._k
        placement, jacobian, point, empty = pin.updateFramePlacement, pin.getFrameJacobian, _plane_point, np.empty
        if k == 1 and len(planes) == 1:  # the usual case: the tip
            ((_, fid, off, has_off, N, P, prm),) = planes

            def tip(v: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
                Fi, y = empty(3), empty(nv)
                code = point(placement(model, data, fid).homogeneous, jacobian(model, data, fid, _LWA), off, has_off,
                             v, N, P, prm, Fi, y)
                if code == 0:
                    return np.zeros((1, 3)), None
                return Fi.reshape(1, 3), (y if code == 2 else None)

            return tip

        def points(v: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
            F = JtF = None
            for i, fid, off, has_off, N, P, prm in planes:
                Fi, y = empty(3), empty(nv)
                code = point(placement(model, data, fid).homogeneous, jacobian(model, data, fid, _LWA), off, has_off,
                             v, N, P, prm, Fi, y)
                if code == 0:
                    continue
                if k == 1:
                    F = Fi.reshape(1, 3)
                else:
                    if F is None:
                        F = np.zeros((k, 3))
                    F[i] = Fi
                if code == 2:
                    JtF = y if JtF is None else JtF + y
            return (np.zeros((k, 3)) if F is None else F), JtF

        return points

    def _tip_plane_stepper(self, dt: float, nsub: int) -> Callable | None:
        """The physics steps of one control period in place, for the usual case: every joint flat
        (``_FLAT_JOINTS``), planes only acting on the tip alone, no joint damping. Returns
        ``advance(q, v, tau, pushing)``, which runs ``nsub`` steps of size dt from (q, v) under the
        held torque τ and returns whether a plane pushes at the end (``pushing``: whether one
        pushed at the start); its attributes ``F`` (1, 3) and ``y`` (nv,) hold the force and
        J_pᵀ F of the current state (set them for the first call); or ``None``.
        The same operations, in the same order, as the general loop of :meth:`run` (docs/theory.md
        §8.3, §11)."""
        if self._plan_for != self.contacts:
            self._make_plan()
        planes = self._plane_points if self._plan else None
        if (not self._flat_q or self.joint_damping.any() or planes is None or self._k != 1 or len(planes) != 1
                or planes[0][0] != 0):
            return None
        ((_, fid, off, has_off, N, P, prm),) = planes
        model, data, nv = self._model, self.data, self._nv
        aba, joints = pin.aba, pin.computeJointJacobians
        placement, jacobian = pin.updateFramePlacement, pin.getFrameJacobian
        euler, plane = _euler_flat, _plane_substep
        F = np.zeros((1, 3))
        Fi, y, tau_total = F[0], np.zeros(nv), np.empty(nv)
        steps = range(nsub)

        def advance(q: np.ndarray, v: np.ndarray, tau: np.ndarray, pushing: bool) -> bool:
            if pushing:  # the contact torque of the state at the start
                np.subtract(tau, y, out=tau_total)
            else:
                tau_total[:] = tau
            code = 0
            for _ in steps:
                euler(v, aba(model, data, q, v, tau_total), dt, q, v, q)
                joints(model, data, q)
                code = plane(placement(model, data, fid).homogeneous, jacobian(model, data, fid, _LWA), off, has_off,
                             v, N, P, prm, tau, Fi, y, tau_total)
            return code == 2

        advance.F, advance.y = F, y  # type: ignore[attr-defined]
        return advance

    def contact_forces(self, q: np.ndarray, v: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """True contact forces (k, 3) [N] (robot on environment, world) and their joint torque −Σ J_pᵀ F_p.

        Precondition: none. Afterwards ``self.data`` holds the joint placements and Jacobians
        at q, and the placements of the contact points' frames (not of all frames).
        """
        F, JtF = self._contact(q, v, t)
        return F, (np.zeros(self._nv) if JtF is None else -JtF)

    def _contact(self, q: np.ndarray, v: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`contact_forces` as (F, Σ J_pᵀ F_p), the sum ``None`` when no point pushes (the
        hot path: ``tau - JtF`` is bit for bit ``tau + (−JtF)``, one negation less per step)."""
        if self._plan_for != self.contacts:
            self._make_plan()
        model, data = self._model, self.data
        pin.computeJointJacobians(model, data, q)
        if self._planes is not None:
            return self._planes(v)
        F = JtF = None
        for i, fid, off, surfaces in self._plan:
            pose = pin.updateFramePlacement(model, data, fid)
            if off is None:
                x = pose.translation
            else:
                r = pose.rotation @ off
                x = pose.translation + r
            Jp = xdot = Fi = None
            pushes, own = False, False
            for kind, s, n, p, K, D, mu in surfaces:
                if kind == 0:  # Plane.geometry, inlined; a plane does not move
                    dist = float(n.dot(x - p))
                    if dist >= 0.0:
                        continue
                    u = None
                else:
                    dist, n, u = s.geometry(x, t)
                    if dist >= 0.0:
                        continue
                if Jp is None:
                    J = pin.getFrameJacobian(model, data, fid, _LWA)
                    Jp = J[:3] if off is None else point_jacobian(J[:3], J[3:], r, np.empty((3, J.shape[1])))
                    xdot = Jp.dot(v)  # = Jp @ v (same BLAS call, less dispatch)
                if kind == 2:
                    f = np.asarray(s.contact(x, xdot, t).force, dtype=float)
                    pushes, own = pushes or bool(f.any()), True
                else:
                    fn, f = force_law(K, D, mu, -dist, n, xdot if u is None else xdot - u)
                    pushes = pushes or fn > 0.0
                Fi = f if Fi is None else Fi + f
            if Fi is None:
                continue
            if self._k == 1 and not own:
                F = Fi.reshape(1, 3)  # a fresh array of force_law's
            else:
                if F is None:
                    F = np.zeros((self._k, 3))
                F[i] = Fi
                Fi = F[i]
            if pushes:
                y = Fi.dot(Jp)  # = Jp.T @ Fi
                JtF = y if JtF is None else JtF + y
        return (np.zeros((self._k, 3)) if F is None else F), JtF

    # -- run --------------------------------------------------------------

    def run(
        self,
        controller: Any,
        q0: object,
        v0: object | None = None,
        *,
        duration: float,
        progress: bool | None = None,
        log_path: str | Path | None = None,
        meta: dict[str, Any] | None = None,
        callback: Callable[[float, np.ndarray, np.ndarray], None] | None = None,
    ) -> Log:
        r"""Simulate ``duration`` seconds from (q0, v0) under ``controller``.

        Args:
            controller: anything with ``compute(t, q, v, f_meas)``, ``reset()``, ``last``.
            q0: (nq,) start configuration; v0: (nv,) start velocity (zeros by default).
            duration: simulated time [s], > 0.
            progress: ``True`` always shows a progress bar, ``False`` never,
                ``None`` shows one once the run has taken more than 2 s of wall time.
            log_path: where to save the log; it is saved also when the run stops
                early (exception, KeyboardInterrupt), with ``meta["status"]`` saying why.
            meta: extra metadata stored in the log (scenario, parameters).
            callback: called as ``callback(t, q, v)`` at every control instant (live views).

        Returns:
            The :class:`Log` at the control instants.

        Raises:
            UnstableStepError: ``dt`` too large for a contact (``substeps="refuse"``).
            NonFiniteError: the controller returned a non-finite torque (the partial
                log is attached to the exception as ``.log`` and kept in ``last_log``).
        """
        robot, model = self.robot, self.robot.model
        q = as_vector("q0", q0, robot.nq).copy()
        v = np.zeros(robot.nv) if v0 is None else as_vector("v0", v0, robot.nv).copy()
        T = positive("duration", duration)
        dt, nsub = self._physics_step(q)
        period = dt * nsub
        n_control = max(1, round(T / period))
        k = len(self.contact_points)
        rec = LogRecorder(robot.nq, robot.nv, k, {
            "library_version": __version__,
            "robot": robot.name,
            "robot_source": str(robot.source) if robot.source else None,
            "tip": robot.tip,
            "dt": dt,
            "control_rate": 1.0 / period,
            "duration": T,
            "contact_points": [cp.label() for cp in self.contact_points],
            "contacts": [_describe(s) for s in self.contacts],
            "obstacles": [describe_obstacle(s) if isinstance(s, Obstacle) else _describe(s) for s in self.obstacles],
            **({} if self.collisions is None else {"collisions": _describe_collisions(self.collisions, controller)}),
            **(meta or {}),
        }, capacity=n_control)
        self.sensor.reset()
        controller.reset()
        bar = None
        wall0 = time.perf_counter()
        status = "complete"
        t = 0.0
        tau = np.zeros(robot.nv)
        # hot-path locals (the loop body runs 1e3-1e4 times per simulated second)
        data, contact, perf_counter = self.data, self._contact, time.perf_counter
        aba, integrate, asarray = pin.aba, pin.integrate, np.asarray
        sensor = self.sensor
        ideal = type(sensor).sample is ForceSensor.sample and sensor.ideal  # sample() would copy F
        damping = self.joint_damping if self.joint_damping.any() else None  # D q̇ = 0 exactly
        nv_shape = (robot.nv,)
        dq = np.empty(robot.nv)  # Δt·v⁺, only read by integrate
        # v (and q, for flat joints) are updated in place unless a callback may keep them: everything
        # else reads them at once (aba, contact) or gets a copy (controller, log)
        fresh_v = callback is not None
        empty, nv, nq, flat = np.empty, robot.nv, robot.nq, self._flat_q
        record = self._recorder(rec, controller)
        # a library controller's own compute: its input checks are the loop's (finite float state)
        checked = controller._compute_checked if (isinstance(controller, ControllerBase) and getattr(
            controller.compute, "__func__", None) is ControllerBase.compute) else None
        blas = single_threaded_blas()
        blas.__enter__()
        try:
            if progress:
                bar = _make_bar(n_control)
            F, JtF = contact(q, v, t)  # the contact torque is −JtF
            fast = None if fresh_v else self._tip_plane_stepper(dt, nsub)
            if fast is not None:  # F and JtF live in its buffers
                fast.F[:] = F
                pushing = JtF is not None
                if pushing:
                    fast.y[:] = JtF
                F = fast.F
            for step in range(n_control):
                t = step * period
                f_meas = F.copy() if ideal else sensor.sample(F if fast is None else F.copy(), period)
                c0 = perf_counter()
                if checked is not None:  # the state is finite (checked below) and float64
                    tau = checked(t, q.copy(), v.copy(), f_meas)
                else:
                    tau = asarray(controller.compute(t, q.copy(), v.copy(), f_meas), dtype=float)
                c1 = perf_counter()
                if tau.shape != nv_shape:
                    from ..errors import DimensionError

                    raise DimensionError("controller torque", nv_shape, tau.shape)
                if not _all_finite(tau):
                    raise NonFiniteError("controller torque", f"at t = {t:.4f} s: {tau}")
                record(t, q, v, tau, f_meas, F, c1 - c0)
                if callback is not None:
                    callback(t, q, v)
                if fast is not None:
                    pushing = fast(q, v, tau, pushing)
                    t += period
                for _ in range(nsub if fast is None else 0):
                    tau_total = tau if JtF is None else tau - JtF
                    if damping is not None:
                        tau_total = tau_total - damping * v
                    v_next = empty(nv) if fresh_v else v
                    if flat:
                        q_next = empty(nq) if fresh_v else q
                        _euler_flat(v, aba(model, data, q, v, tau_total), dt, q, v_next, q_next)
                        q = q_next
                    else:
                        _euler(v, aba(model, data, q, v, tau_total), dt, dq, v_next)
                        q = integrate(model, q, dq)
                    v = v_next
                    t_phys = t + dt
                    F, JtF = contact(q, v, t_phys)
                    t = t_phys
                if not _all_finite2(q, v):
                    raise HybridImpedanceError(f"simulation diverged at t = {t:.4f} s (non-finite state)")
                if bar is not None:
                    bar.update(1)
                elif progress is None and perf_counter() - wall0 > PROGRESS_AFTER:
                    bar = _make_bar(n_control, initial=step + 1)
        except BaseException as err:
            status = f"stopped at t = {t:.4f} s by {type(err).__name__}: {err}"
            log = rec.build(status)
            self.last_log = log
            if log_path is not None:
                log.save(log_path)
            err.log = log  # type: ignore[attr-defined]
            raise
        finally:
            blas.__exit__(None, None, None)
            if bar is not None:
                bar.close()
        log = rec.build(status)
        log.meta["wall_time"] = time.perf_counter() - wall0
        self.last_log = log
        if log_path is not None:
            log.save(log_path)
        return log

    def _recorder(self, rec: LogRecorder, controller: Any) -> Callable[..., None]:
        """``record(t, q, v, tau, f_meas, F, step_time)``: one log row at a control instant, written
        straight into ``rec``'s arrays, with the controller's ``last`` diagnostics."""
        model, data, tip_id = self._model, self.data, self.robot.tip_id
        update_placement = pin.updateFramePlacement  # the joint placements are current (contact_forces)
        k = len(self.contact_points)
        nan_fd = np.full((k, 3), np.nan)
        fd = nan_fd.copy()
        fd_shape = fd.shape
        centers = [(f"obstacle{j}_center", ob) for j, ob in enumerate(self.obstacles) if hasattr(ob, "center_at")]
        poses = [(pose_series_key(ob.name), ob.at) for ob in self.obstacles if isinstance(ob, Obstacle)]
        clearances = None if self.collisions is None else _clearances(self.collisions)
        own = bool(centers or poses or clearances)  # the simulator's own series (decided once per run)
        events = None

        def record(t: float, q: np.ndarray, v: np.ndarray, tau: np.ndarray, f_meas: np.ndarray, F: np.ndarray,
                   step_time: float) -> None:
            nonlocal events
            pose = update_placement(model, data, tip_id)
            last = getattr(controller, "last", None)
            force_desired = nan_fd
            errors = extras = None
            packed = getattr(last, "_packed", None)
            if packed is not None and not own:  # the diagnostics as one vector (ControlStep.packed)
                given = last.force_desired
                if given is not None:
                    force_desired = given if type(given) is np.ndarray and given.shape == fd_shape else _rows(
                        fd, given, k)
                if last.events:
                    if events is None:
                        events = rec.meta.setdefault("events", [])
                    events.extend(last.events)
                rec.record(t, q, v, tau, pose.translation, pose.rotation, f_meas, F, force_desired, step_time,
                           packed=packed)
                return
            if last is not None:
                given = getattr(last, "force_desired", None)
                if given is not None:
                    if type(given) is np.ndarray and given.shape == fd_shape:
                        force_desired = given  # copied into the log row as it is
                    else:
                        force_desired = _rows(fd, given, k)
                errors = getattr(last, "errors", None)
                if errors and not isinstance(errors, dict):
                    errors = dict(errors)
                for event in getattr(last, "events", ()) or ():
                    if events is None:
                        events = rec.meta.setdefault("events", [])
                    events.append(event)
                extras = getattr(last, "extras", None)
            if own:
                extras = dict(extras or {})
                for key, ob in centers:
                    extras[key] = ob.center_at(t)
                for key, at in poses:
                    extras[key] = pose_vector(at(t)[0])
                if clearances is not None:
                    extras.update(clearances(t, q, v))
            rec.record(t, q, v, tau, pose.translation, pose.rotation, f_meas, F, force_desired, step_time,
                       errors, extras, numeric_extras=True)

        return record


def _rows(fd: np.ndarray, given: object, k: int) -> np.ndarray:
    """``fd`` (k, 3) filled with the first k rows of the desired forces ``given`` (NaN beyond them)."""
    given = np.asarray(given, dtype=float).reshape(-1, 3)
    fd.fill(np.nan)
    fd[: min(k, given.shape[0])] = given[:k]
    return fd


def _make_bar(total: int, initial: int = 0):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="step", desc="simulating", leave=False)


def _clearances(cm: CollisionModel) -> Callable[[float, np.ndarray, np.ndarray], dict[str, float | np.ndarray]]:
    """``clearances(t, q, v)`` → the simulator's collision series at (q, t): {"clearance", "clearance_obstacle",
    "clearance_self"} [m], the smallest signed distance of ``cm`` over all its pairs, its arm–obstacle pairs, its
    self pairs (NaN: none), and the closest pair's {"closest_pair"} (its index in ``cm.pairs`` as a float, −1:
    none), {"closest_p1", "closest_p2"} ((3,) witness points, world frame [m]; NaN: none).

    The closest pair is :meth:`CollisionModel.closest`; its distance is the clearance, and that of its kind. The
    minimum of the other kind (when ``cm`` has both) is :meth:`CollisionModel.signed_distances`: one computation
    of every pair's distance per control instant, in the model's default workspace (a controller queries its own)."""
    kinds = np.array(cm.kinds, dtype=object)
    has = {kind: bool((kinds == kind).any()) for kind in ("obstacle", "self")}
    other = {"obstacle": "self", "self": "obstacle"}
    mask = {kind: kinds == kind for kind in has}
    nan = float("nan")
    none = {"clearance": nan, "clearance_obstacle": nan, "clearance_self": nan, "closest_pair": -1.0,
            "closest_p1": np.full(3, nan), "closest_p2": np.full(3, nan)}

    def clearances(t: float, q: np.ndarray, v: np.ndarray) -> dict[str, float | np.ndarray]:
        c = cm.closest(q, t)
        if c is None:  # a model without pairs
            return dict(none)  # the log copies the arrays
        rest = other[c.kind]
        d_rest = float(cm.signed_distances(q, t)[mask[rest]].min()) if has[rest] else nan
        by_kind = {c.kind: c.d, rest: d_rest}
        return {"clearance": c.d, "clearance_obstacle": by_kind["obstacle"], "clearance_self": by_kind["self"],
                "closest_pair": float(c.index), "closest_p1": c.p1, "closest_p2": c.p2}

    return clearances


def _describe_collisions(cm: CollisionModel, controller: Any = None) -> dict[str, Any]:
    """``log.meta["collisions"]``: the pairs' count by kind, their names and kinds, the model's link geometries
    and obstacles' names, and, when ``controller.stack.limits`` is a :class:`~hybrid_impedance.Limits` with
    ``collisions``, its safety distance, watch band and their sum, the ``"margin"`` [m]."""
    out: dict[str, Any] = {
        "pairs": len(cm.kinds), "obstacle_pairs": cm.kinds.count("obstacle"), "self_pairs": cm.kinds.count("self"),
        "links": list(cm.links), "obstacles": [o.name for o in cm.obstacles],
        "pair_names": [list(pair) for pair in cm.pairs], "pair_kinds": list(cm.kinds)}
    limits = getattr(getattr(controller, "stack", None), "limits", None)
    if isinstance(limits, Limits) and limits.collisions is not None:
        out["safety_distance"] = float(limits.safety_distance)
        out["collision_watch"] = float(limits.collision_watch)
        out["margin"] = limits.collision_margin
    return out


def _describe(s: Surface) -> dict[str, Any]:
    out: dict[str, Any] = {"type": type(s).__name__, "name": s.name, "stiffness": s.stiffness,
                           "damping": s.damping, "friction": s.friction}
    for attr in ("point", "normal", "center", "radius", "velocity", "axis"):
        if hasattr(s, attr):
            val = getattr(s, attr)
            out[attr] = val.tolist() if isinstance(val, np.ndarray) else val
    return out
