"""`RobotModel`: the constant description of an arm (Pinocchio model, tip, limits)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .._revision import Revisioned
from .._validation import as_vector
from ..errors import DimensionError, FrameNotFound, InvalidParameter, ModelError

if TYPE_CHECKING:
    from .state import RobotState, Workspace

__all__ = ["PLANAR_ROWS", "SPATIAL_ROWS", "RobotModel"]

#: Rows of a 6-row LOCAL_WORLD_ALIGNED Jacobian used by planar tasks: x, y, angle about z.
PLANAR_ROWS = (0, 1, 5)
SPATIAL_ROWS = (0, 1, 2, 3, 4, 5)


class RobotModel(Revisioned):
    r"""A fixed-base arm: Pinocchio model, geometry, tip frame and limits.

    The model is constant: read ``robot.model``, never mutate it. Per-step
    quantities live in :class:`~hybrid_impedance.model.RobotState`
    (see ``docs/theory.md §0``), computed from a :class:`pinocchio.Data` that
    each user (controller, simulator) owns, created with :meth:`create_data`.

    Attributes:
        name: robot name.
        model: the ``pinocchio.Model``.
        visual_model, collision_model: ``pinocchio.GeometryModel`` or ``None``.
        tip: name of the tip frame; ``tip_id`` its index.
        planar: True when every joint moves the arm in the world x–y plane
            (revolute about z or prismatic in the plane); tasks then use the
            rows (x, y, angle about z) of spatial quantities.
        q_min, q_max: (nq,) configuration limits [rad or m] (Pinocchio's; a continuous joint's
            (cos θ, sin θ) entries have ±1.01).
        joint_min, joint_max: (nv,) limits of each joint's coordinate (:meth:`joint_positions`):
            ±inf for a continuous joint or a URDF joint without limits; the arrays q_min and
            q_max themselves when nq = nv. The joint-limit bounds and tasks read these.
        continuous_joints: names of the continuous joints (nq = nv + their number).
        q_index: (nv,) where each joint's coordinate lies in q.
        v_max: (nv,) joint velocity limits [rad/s or m/s].
        tau_max: (nv,) joint torque limits [Nm or N], symmetric.
        source: URDF path, or ``None`` for a programmatic model.
        srdf: the SRDF whose disabled collision pairs a :class:`~hybrid_impedance.model.CollisionModel` drops
            (example-robot-data's, or ``load_robot(..., srdf=)``), or ``None``.
        package_dirs: directories used to resolve ``package://`` meshes.
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        tip: str,
        name: str | None = None,
        visual_model: pin.GeometryModel | None = None,
        collision_model: pin.GeometryModel | None = None,
        source: str | Path | None = None,
        package_dirs: Sequence[str | Path] = (),
        q_min: object = None,
        q_max: object = None,
        v_max: object = None,
        tau_max: object = None,
        srdf: str | Path | None = None,
    ) -> None:
        if not isinstance(model, pin.Model):
            raise ModelError(f"model must be a pinocchio.Model, got {type(model).__name__}")
        if model.nv == 0:
            raise ModelError(f"model {model.name!r} has no degree of freedom")
        _check_joint_types(model)
        self.model = model
        self._nq, self._nv = int(model.nq), int(model.nv)  # the model is constant
        self.name = name or model.name
        self.visual_model = visual_model
        self.collision_model = collision_model
        self.source = None if source is None else Path(source)
        self.srdf = None if srdf is None else Path(srdf)
        self.package_dirs = tuple(str(p) for p in package_dirs)
        self.tip_id = self.frame_id(tip)
        self.tip = tip
        self.planar = _is_planar(model)
        self.task_rows = PLANAR_ROWS if self.planar else SPATIAL_ROWS
        self.joint_names = [model.names[i] for i in range(1, model.njoints)]
        joints = [model.joints[i] for i in range(1, model.njoints)]
        #: Names of the continuous (unbounded revolute) joints: q holds (cos θ, sin θ) for each.
        self.continuous_joints = tuple(name for name, j in zip(self.joint_names, joints, strict=True) if j.nq == 2)
        #: (nv,) int: where each joint's coordinate (its cos θ for a continuous joint) lies in q.
        self.q_index = np.array([j.idx_q for j in joints], dtype=np.int64)
        self._continuous = tuple(i for i, j in enumerate(joints) if j.nq == 2)
        self._data = model.createData()
        self.q_min = self.q_max = self.v_max = self.tau_max = np.zeros(0)
        self.set_limits(
            q_min=model.lowerPositionLimit if q_min is None else q_min,
            q_max=model.upperPositionLimit if q_max is None else q_max,
            v_max=model.velocityLimit if v_max is None else v_max,
            tau_max=model.effortLimit if tau_max is None else tau_max,
        )

    # -- sizes and frames -------------------------------------------------

    @property
    def nq(self) -> int:
        """Number of position coordinates."""
        return self._nq

    @property
    def nv(self) -> int:
        """Number of velocity coordinates (joints)."""
        return self._nv

    @property
    def frame_names(self) -> list[str]:
        """Names of every frame of the model, in index order."""
        return [f.name for f in self.model.frames]

    def frame_id(self, name: str) -> int:
        """Index of the frame ``name``.

        Raises:
            FrameNotFound: no such frame (the message lists the frames that exist).
        """
        if not isinstance(name, str) or not self.model.existFrame(name):
            raise FrameNotFound(str(name), self.frame_names)
        return _frame_index(self.model, name)

    def create_data(self) -> pin.Data:
        """A new ``pinocchio.Data`` workspace for this model."""
        return self.model.createData()

    @property
    def regressor_models(self) -> tuple[pin.Model, pin.Model]:
        """(model with gravity 0, model with gravity 4g): copies of :attr:`model` for the Slotine–Li
        regressor's three-call form (docs/theory.md §7.2); made on first use. Any of this model's
        ``pinocchio.Data`` serves them (same structure)."""
        models = self.__dict__.get("_regressor_models")
        if models is None:
            g0, g4 = pin.Model(self.model), pin.Model(self.model)
            g0.gravity.linear[:] = 0.0
            g4.gravity.linear[:] = 4.0 * self.model.gravity.linear
            models = self.__dict__["_regressor_models"] = (g0, g4)
        return models

    # -- limits -----------------------------------------------------------

    def set_limits(
        self,
        *,
        q_min: object = None,
        q_max: object = None,
        v_max: object = None,
        tau_max: object = None,
    ) -> None:
        """Override joint limits (arguments left ``None`` keep their value).

        Non-finite position limits mean "unlimited" (continuous joints) and
        are kept as ``±inf``; velocity and torque limits must be finite and > 0.

        Raises:
            DimensionError: wrong shape; InvalidParameter: q_min > q_max or
            non-positive velocity/torque limits.
        """
        if q_min is not None:
            self.q_min = _limit_vector("q_min", q_min, self.nq)
        if q_max is not None:
            self.q_max = _limit_vector("q_max", q_max, self.nq)
        if q_min is not None or q_max is not None:
            self._joint_limits()
        if v_max is not None:
            self.v_max = as_vector("v_max", v_max, self.nv)
        if tau_max is not None:
            self.tau_max = as_vector("tau_max", tau_max, self.nv)
        if np.any(self.q_min > self.q_max):
            i = int(np.argmax(self.q_min > self.q_max))
            raise InvalidParameter(
                f"q_min[{i}] ({self.joint_names[i]})", float(self.q_min[i]), f"<= q_max[{i}] = {self.q_max[i]}"
            )
        for label, arr in (("v_max", self.v_max), ("tau_max", self.tau_max)):
            if np.any(arr <= 0):
                i = int(np.argmax(arr <= 0))
                raise InvalidParameter(f"{label}[{i}] ({self.joint_names[i]})", float(arr[i]), "> 0")

    def _joint_limits(self) -> None:
        """joint_min, joint_max (nv,) from q_min, q_max: the same arrays when nq = nv; else each joint's
        entry, ±inf for a continuous joint."""
        if self.nq == self.nv:
            self.joint_min, self.joint_max = self.q_min, self.q_max
            return
        lo, hi = np.full(self.nv, -np.inf), np.full(self.nv, np.inf)
        for i, j in enumerate(self.q_index):
            if self.model.joints[i + 1].nq == 1:
                lo[i], hi[i] = self.q_min[j], self.q_max[j]
        self.joint_min, self.joint_max = lo, hi

    # -- configurations (docs/theory.md §0: q has nq entries, q̇, q̈ and τ have nv) ------------

    def joint_positions(self, q: np.ndarray) -> np.ndarray:
        """Each joint's coordinate (nv,) [rad or m] at the configuration q (nq,): q itself (the same array)
        when nq = nv; a continuous joint's angle atan2(sin θ, cos θ) ∈ (−π, π] otherwise. The coordinates
        :attr:`joint_min` and :attr:`joint_max` bound (trusted q: no check)."""
        if self.nq == self.nv:
            return q
        out = q[self.q_index].copy()
        for i in self._continuous:
            j = self.q_index[i]
            out[i] = np.arctan2(q[j + 1], q[j])
        return out

    def configuration(self, positions: object) -> np.ndarray:
        """The configuration q (nq,) with the joint coordinates ``positions`` (nv,) [rad or m]: the inverse
        of :meth:`joint_positions` (a continuous joint's angle θ becomes (cos θ, sin θ))."""
        p = as_vector("positions", positions, self.nv)
        if self.nq == self.nv:
            return p.copy()
        q = np.zeros(self.nq)
        q[self.q_index] = p
        for i in self._continuous:
            j = self.q_index[i]
            q[j], q[j + 1] = np.cos(p[i]), np.sin(p[i])
        return q

    def difference(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """q1 ⊖ q0 (nv,): the velocity that takes q0 to q1 in unit time (``pinocchio.difference``; q1 − q0
        when nq = nv, a continuous joint's angle difference wrapped into (−π, π])."""
        if self.nq == self.nv:
            return q1 - q0
        return pin.difference(self.model, q0, q1)

    def integrate(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """q ⊕ dq (nq,): the configuration reached from q (nq,) with the velocity dq (nv,) in unit time
        (``pinocchio.integrate``; q + dq when nq = nv)."""
        if self.nq == self.nv:
            return q + dq
        return pin.integrate(self.model, q, dq)

    def sampling_box(self, unbounded: float = np.pi, clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (nv,): each joint coordinate's limits, ±``unbounded`` where a joint has none (continuous
        joints; URDF joints without limits); with ``clip`` also within ±``unbounded`` everywhere."""
        lo = np.where(np.isfinite(self.joint_min), self.joint_min, -unbounded)
        hi = np.where(np.isfinite(self.joint_max), self.joint_max, unbounded)
        if clip:
            lo, hi = np.maximum(lo, -unbounded), np.minimum(hi, unbounded)
        return lo, hi

    def joint_margins(self, positions: np.ndarray) -> np.ndarray:
        """Distance of joint coordinates (..., nv) to the nearer finite limit [rad or m] (negative: beyond it;
        inf: a joint without limits)."""
        lo = np.where(np.isfinite(self.joint_min), positions - self.joint_min, np.inf)
        hi = np.where(np.isfinite(self.joint_max), self.joint_max - positions, np.inf)
        return np.minimum(lo, hi)

    def random_configuration(self, rng: np.random.Generator, unbounded: float = np.pi) -> np.ndarray:
        """A configuration (nq,) with each joint coordinate uniform within :meth:`sampling_box` (``unbounded``)."""
        return self.configuration(rng.uniform(*self.sampling_box(unbounded)))

    # -- kinematics -------------------------------------------------------

    def check_configuration(self, q: object, name: str = "q") -> np.ndarray:
        """Return ``q`` as a finite (nq,) array, or raise DimensionError/NonFiniteError."""
        return as_vector(name, q, self.nq)

    def tip_pose(self, q: object) -> pin.SE3:
        """Pose of the tip frame in the world (``pinocchio.SE3``) at configuration ``q`` (nq,)."""
        qv = self.check_configuration(q)
        pin.framesForwardKinematics(self.model, self._data, qv)
        return pin.SE3(self._data.oMf[self.tip_id])

    def frame_pose(self, q: object, frame: str) -> pin.SE3:
        """Pose of any frame in the world at ``q``."""
        fid = self.frame_id(frame)
        pin.framesForwardKinematics(self.model, self._data, self.check_configuration(q))
        return pin.SE3(self._data.oMf[fid])

    def neutral(self) -> np.ndarray:
        """The model's neutral configuration, clipped into the position limits."""
        q = pin.neutral(self.model)
        return np.clip(q, self.q_min, self.q_max)  # a continuous joint's (1, 0) is inside its ±1.01

    def create_workspace(self) -> Workspace:
        """A new :class:`Workspace` (two ``pinocchio.Data``) for building states."""
        from .state import Workspace

        return Workspace(self)

    def state(self, q: object, v: object | None = None, workspace: Workspace | None = None) -> RobotState:
        """Build the :class:`RobotState` at (q, v); see ``docs/theory.md §0``."""
        from .state import RobotState

        return RobotState(self, q, v, workspace=workspace)

    def dynamic_parameters(self) -> np.ndarray:
        """(10·nbodies,) inertial parameters π, Pinocchio's ``toDynamicParameters`` order per body:
        (m, m·c_x, m·c_y, m·c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz), inertia about the joint frame."""
        return np.concatenate([self.model.inertias[i].toDynamicParameters() for i in range(1, self.model.njoints)])

    def with_scaled_inertia(self, scale: object, *, name: str | None = None) -> RobotModel:
        """A copy whose link masses and inertias are multiplied by ``scale`` (scalar or one per body),
        e.g. the wrong model a controller is given in robustness and adaptation studies.
        Kinematics, limits and geometry are unchanged."""
        n = self.model.njoints - 1
        s = np.broadcast_to(np.asarray(scale, dtype=float), (n,))
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise InvalidParameter("scale", s.tolist(), "finite factors > 0")
        model = pin.Model(self.model)
        for i in range(1, model.njoints):
            Y = model.inertias[i]
            model.inertias[i] = pin.Inertia(Y.mass * s[i - 1], Y.lever.copy(), Y.inertia * s[i - 1])
        return RobotModel(model, tip=self.tip, name=name or f"{self.name}_scaled", visual_model=self.visual_model,
                          collision_model=self.collision_model, source=self.source, package_dirs=self.package_dirs,
                          q_min=self.q_min, q_max=self.q_max, v_max=self.v_max, tau_max=self.tau_max, srdf=self.srdf)

    def __repr__(self) -> str:
        return (
            f"RobotModel({self.name!r}, nv={self.nv}, tip={self.tip!r}, planar={self.planar}, "
            f"source={str(self.source) if self.source else None!r})"
        )


def _limit_vector(name: str, value: object, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or arr.shape[0] != size:
        raise DimensionError(name, (size,), arr.shape)
    if np.any(np.isnan(arr)):
        raise InvalidParameter(name, arr.tolist(), "no NaN (use ±inf for unlimited joints)")
    # URDF continuous joints come in as ±DBL_MAX: treat as unlimited.
    return np.where(np.abs(arr) > 1e300, np.copysign(np.inf, arr), arr)


#: Which frame a name means when several share it (a URDF link and the joint that carries it often do):
#: an operational frame first, then the body, a fixed joint, a joint.
_FRAME_PREFERENCE = (pin.FrameType.OP_FRAME, pin.FrameType.BODY, pin.FrameType.FIXED_JOINT, pin.FrameType.JOINT,
                     pin.FrameType.SENSOR)


def _frame_index(model: pin.Model, name: str) -> int:
    """Index of the frame ``name`` (an existing name): the only one, or by :data:`_FRAME_PREFERENCE`."""
    found = [i for i, f in enumerate(model.frames) if f.name == name]
    if len(found) == 1:
        return found[0]
    for kind in _FRAME_PREFERENCE:
        for i in found:
            if model.frames[i].type == kind:
                return i
    return found[0]


#: Joint types a :class:`RobotModel` takes: one degree of freedom each, bounded or continuous.
JOINT_TYPES = frozenset(f"JointModel{k}" for k in (
    "RX", "RY", "RZ", "RevoluteUnaligned", "PX", "PY", "PZ", "PrismaticUnaligned",
    "RUBX", "RUBY", "RUBZ", "RevoluteUnboundedUnaligned"))


def _check_joint_types(model: pin.Model) -> None:
    """Refuse a joint that is not one of :data:`JOINT_TYPES` (a floating base, a spherical joint, ...)."""
    for i in range(1, model.njoints):
        kind = model.joints[i].shortname()
        if kind not in JOINT_TYPES:
            raise ModelError(
                f"model {model.name!r}: joint {model.names[i]!r} is a {kind} ({model.joints[i].nv} degrees of "
                f"freedom); hybrid_impedance controls fixed-base arms whose joints each have one degree of freedom "
                f"(revolute, prismatic or continuous: {', '.join(sorted(JOINT_TYPES))}); lock that joint "
                "(load_robot(..., locked_joints=[...])) or load a fixed-base variant")


def _is_planar(model: pin.Model) -> bool:
    """True when every joint's motion keeps the arm in the world x–y plane at neutral."""
    data = model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    for j in range(1, model.njoints):
        S = pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED)
        idx = model.joints[j].idx_v
        cols = S[:, idx : idx + model.joints[j].nv]
        # allowed: angular velocity about z only, linear velocity in x-y only
        if np.abs(cols[[2, 3, 4], :]).max() > 1e-9:
            return False
    # the whole arm must lie in the plane z = const of the base at neutral
    z = [data.oMi[j].translation[2] for j in range(1, model.njoints)]
    return bool(np.ptp(z) < 1e-9)
