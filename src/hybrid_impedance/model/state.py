r"""`RobotState`: every dynamic quantity at one (q, q̇), computed once per control step.

The kinematics (joint placements, Jacobians and their time variation) are
computed eagerly by one ``computeJointJacobiansTimeVariation`` call; the
dynamics (H, C, g), regressors and manipulability lazily, each at most once
(``docs/theory.md §0``). A state reads and writes the two ``pinocchio.Data``
of a :class:`Workspace`; it stays valid until that workspace is used to build
the next state (a stale access raises instead of returning wrong numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .._validation import as_vector
from ..errors import HybridImpedanceError
from ..linalg import cholesky, mv, symmetrize_upper
from .kernels import inertia_rate, manipulability, point_jacobian, slotine_li_sum, slotine_li_velocity_part
from .robot import RobotModel

__all__ = ["PointKinematics", "RobotState", "Workspace", "skew"]


class cached_property:
    """A lazily computed attribute: the first access stores the value in the instance.

    ``functools.cached_property`` takes a lock on every first access (Python 3.11),
    which costs microseconds per quantity in a 1 kHz loop.
    """

    def __init__(self, func):
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        value = self.func(obj)
        obj.__dict__[self.name] = value
        return value

_LWA = pin.LOCAL_WORLD_ALIGNED


class Workspace:
    """Two ``pinocchio.Data`` (kinematics and dynamics scratch) owned by one user."""

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.kin = robot.create_data()
        self.dyn = robot.create_data()
        self.generation = 0


@dataclass(frozen=True)
class PointKinematics:
    r"""Position, Jacobian and drift of a point on a link (world frame).

    Attributes:
        position: (3,) point position in the world [m].
        velocity: (3,) point velocity in the world [m/s].
        jacobian: (3, nv) linear Jacobian, LOCAL_WORLD_ALIGNED: ``velocity = jacobian @ v``.
        drift: (3,) classical acceleration at q̈ = 0 [m/s²]: :math:`\dot J \dot q`.
        jacobian_dot: (3, nv) time derivative of ``jacobian``.
    """

    position: np.ndarray
    velocity: np.ndarray
    jacobian: np.ndarray
    drift: np.ndarray
    jacobian_dot: np.ndarray


def skew(r: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``skew(r) @ x == np.cross(r, x)``."""
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _tip_kinematics(robot: RobotModel, ws: Workspace, q: np.ndarray, v: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tip position, rotation, Jacobian and its derivative of :func:`tip_terms` (bumps ``ws.generation``)."""
    model, tip = robot.model, robot.tip_id
    ws.generation += 1
    kin = ws.kin
    pin.computeJointJacobiansTimeVariation(model, kin, q, v)
    oMf = pin.updateFramePlacement(model, kin, tip)
    return (oMf.translation, oMf.rotation, pin.getFrameJacobian(model, kin, tip, _LWA),
            pin.getFrameJacobianTimeVariation(model, kin, tip, _LWA))


def tip_terms(robot: RobotModel, ws: Workspace, q: np.ndarray, v: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What a tip-task step reads of a :class:`RobotState`, without building one (the controllers'
    compiled steps; trusted q (nq,), v (nv,)): tip position (3,) and rotation (3, 3), the tip
    Jacobian and its derivative (6, nv, LOCAL_WORLD_ALIGNED), H (nv, nv) with at least its upper
    triangle filled, and C q̇ + g (nv,). The same Pinocchio calls as the state's; the arrays may
    be views of ``ws``'s data, valid until its next use (states built before become stale)."""
    model, dyn = robot.model, ws.dyn
    return (*_tip_kinematics(robot, ws, q, v), pin.crba(model, dyn, q), pin.nonLinearEffects(model, dyn, q, v))


def tip_dynamics(robot: RobotModel, ws: Workspace, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`tip_terms` with the Christoffel Coriolis matrix C (nv, nv) and the gravity torque g (nv,)
    [Nm] in place of C q̇ + g: (x, R, J, J̇, H, C, g), as the state's ``C`` and ``g``. One sweep fewer than
    :func:`tip_terms`: the tip kinematics come from ``computeCoriolisMatrix``'s pass over ``ws.dyn``
    (views of it, valid until its next use)."""
    model, dyn, tip = robot.model, ws.dyn, robot.tip_id
    ws.generation += 1
    H, g = pin.crba(model, dyn, q), pin.computeGeneralizedGravity(model, dyn, q)
    C = pin.computeCoriolisMatrix(model, dyn, q, v)  # last: it also fills the joint Jacobians and their
    oMf = pin.updateFramePlacement(model, dyn, tip)  # derivatives, so the tip's are read off this pass, bit for
    return (oMf.translation, oMf.rotation, pin.getFrameJacobian(model, dyn, tip, _LWA),  # bit those of
            pin.getFrameJacobianTimeVariation(model, dyn, tip, _LWA), H, C, g)  # jointJacobiansTimeVariation


class RobotState:
    r"""Dynamic quantities of a robot at (q, q̇), each computed at most once.

    Frames: every Jacobian is LOCAL_WORLD_ALIGNED (linear rows: velocity of
    the point in world axes; angular rows: angular velocity in world axes).
    Drifts are classical accelerations at q̈ = 0 (``docs/theory.md §0``).

    Args:
        robot: the :class:`RobotModel`.
        q: (nq,) joint positions [rad or m].
        v: (nv,) joint velocities [rad/s or m/s]; zeros when omitted.
        workspace: the :class:`Workspace` to compute in (a new one if omitted).

    Raises:
        DimensionError, NonFiniteError: bad q or v.
    """

    def __init__(
        self,
        robot: RobotModel,
        q: object,
        v: object | None = None,
        *,
        workspace: Workspace | None = None,
        _checked: bool = False,
    ) -> None:
        self.robot = robot
        model = robot.model
        if _checked:  # q, v already validated float arrays (controllers' hot path)
            self.q, self.v = q, v  # type: ignore[assignment]
        else:
            self.q = as_vector("q", q, robot.nq)
            self.v = np.zeros(robot.nv) if v is None else as_vector("v", v, robot.nv)
        ws = workspace if workspace is not None else Workspace(robot)
        ws.generation += 1
        self._ws = ws
        self._gen = ws.generation
        self._points: dict[tuple, PointKinematics] = {}
        kin = ws.kin
        pin.computeJointJacobiansTimeVariation(model, kin, self.q, self.v)
        tip = robot.tip_id
        oMf = pin.updateFramePlacement(model, kin, tip)  # other frames: on request (frame_jacobian)
        #: (3,) tip position in the world [m].
        self.tip_position: np.ndarray = oMf.translation.copy()
        #: (3, 3) tip orientation (world ← tip).
        self.tip_rotation: np.ndarray = oMf.rotation.copy(order="K")  # Fortran order, as the workspace view
        #: (6, nv) tip Jacobian, LOCAL_WORLD_ALIGNED.
        self.tip_jacobian: np.ndarray = pin.getFrameJacobian(model, kin, tip, _LWA)
        #: (6, nv) its time derivative.
        self.tip_jacobian_dot: np.ndarray = pin.getFrameJacobianTimeVariation(model, kin, tip, _LWA)

    # -- bookkeeping ------------------------------------------------------

    def _kin(self) -> pin.Data:
        if self._ws.generation != self._gen:
            raise HybridImpedanceError(
                "this RobotState is stale: its workspace has since been used for another state; "
                "request every quantity before building the next state"
            )
        return self._ws.kin

    # -- tip --------------------------------------------------------------

    @cached_property
    def tip_pose(self) -> pin.SE3:
        """The tip's placement in the world (world ← tip)."""
        return pin.SE3(self.tip_rotation, self.tip_position)

    @cached_property
    def tip_velocity(self) -> np.ndarray:
        """(6,) tip twist J q̇, LOCAL_WORLD_ALIGNED [m/s, rad/s]."""
        return self.tip_jacobian @ self.v

    @cached_property
    def tip_drift(self) -> np.ndarray:
        """(6,) classical tip acceleration at q̈ = 0: J̇ q̇ [m/s², rad/s²] (docs/theory.md §0.5; J̇ is Pinocchio's
        LOCAL_WORLD_ALIGNED ``getFrameJacobianTimeVariation``, the product :func:`hybrid_impedance.linalg.mv`
        as in the compiled steps)."""
        return mv(self.tip_jacobian_dot, self.v)

    @cached_property
    def task_jacobian(self) -> np.ndarray:
        """Tip Jacobian restricted to the task rows: (3, nv) (x, y, θ) for planar arms, (6, nv) else."""
        return self.tip_jacobian[list(self.robot.task_rows)]

    @cached_property
    def task_drift(self) -> np.ndarray:
        """Tip drift J̇ q̇ restricted to the task rows [m/s², rad/s²]."""
        return self.tip_drift[list(self.robot.task_rows)]

    @cached_property
    def task_jacobian_dot(self) -> np.ndarray:
        """Time derivative of :attr:`task_jacobian`."""
        return self.tip_jacobian_dot[list(self.robot.task_rows)]

    @cached_property
    def tip_angle(self) -> float:
        """Planar arms: tip orientation angle about z [rad]."""
        R = self.tip_rotation
        return float(np.arctan2(R[1, 0], R[0, 0]))

    @cached_property
    def task_position(self) -> np.ndarray:
        """Planar arms: (3,) (x, y, θ) of the tip; spatial arms: (3,) tip position."""
        if self.robot.planar:
            p = self.tip_position
            return np.array([p[0], p[1], self.tip_angle])
        return self.tip_position.copy()

    # -- any frame or point on a link -------------------------------------

    def frame_jacobian(self, frame: str | int) -> tuple[pin.SE3, np.ndarray, np.ndarray]:
        """Pose, (6, nv) Jacobian and (6, nv) Jacobian time derivative of a frame (LWA)."""
        fid = self.robot.frame_id(frame) if isinstance(frame, str) else int(frame)
        kin = self._kin()
        model = self.robot.model
        pose = pin.SE3(pin.updateFramePlacement(model, kin, fid))
        J = pin.getFrameJacobian(model, kin, fid, _LWA)
        dJ = pin.getFrameJacobianTimeVariation(model, kin, fid, _LWA)
        return pose, J, dJ

    def point(self, frame: str | int, offset: object = (0.0, 0.0, 0.0)) -> PointKinematics:
        r"""Kinematics of the point ``p = o_f + R_f · offset`` fixed on a link.

        Uses the frame's LWA Jacobian :math:`[J_v; J_\omega]` with
        :math:`r = R_f\,\mathrm{offset}`:
        :math:`J_p = J_v - [r]_\times J_\omega` and
        :math:`\dot J_p \dot q = a_o + \alpha \times r + \omega \times (\omega \times r)`
        (``docs/theory.md §0``).

        Args:
            frame: frame name or index (e.g. a link or joint frame).
            offset: (3,) point coordinates in the frame [m].
        """
        off = as_vector("offset", offset, 3)
        key = (frame, float(off[0]), float(off[1]), float(off[2]))
        hit = self._points.get(key)
        if hit is not None:
            return hit
        pose, J, dJ = self.frame_jacobian(frame)
        r = pose.rotation @ off
        Jv, Jw = J[:3], J[3:]
        dJv, dJw = dJ[:3], dJ[3:]
        w = Jw @ self.v
        rdot = np.cross(w, r)
        nv = self.robot.nv
        Jp = point_jacobian(Jv, Jw, r, np.empty((3, nv)))  # J_v − [r]× J_ω
        dJp = point_jacobian(point_jacobian(dJv, dJw, r, np.empty((3, nv))), Jw, rdot, np.empty((3, nv)))
        pk = PointKinematics(
            position=pose.translation + r,
            velocity=Jp @ self.v,
            jacobian=Jp,
            drift=dJp @ self.v,
            jacobian_dot=dJp,
        )
        self._points[key] = pk
        return pk

    # -- dynamics ---------------------------------------------------------

    @cached_property
    def H(self) -> np.ndarray:
        """(nv, nv) joint-space inertia, symmetrised (``crba`` fills the upper triangle only)."""
        return symmetrize_upper(pin.crba(self.robot.model, self._ws.dyn, self.q))

    @cached_property
    def H_cho(self) -> tuple[np.ndarray, bool]:
        """(L, True): the lower Cholesky factor of H (:func:`hybrid_impedance.linalg.cholesky`), in the
        ``(c, lower)`` layout of ``scipy.linalg.cho_factor``."""
        return (cholesky(self.H), True)

    @cached_property
    def C(self) -> np.ndarray:
        r"""(nv, nv) Coriolis matrix in Christoffel form (:math:`\dot H - 2C` is skew)."""
        return pin.computeCoriolisMatrix(self.robot.model, self._ws.dyn, self.q, self.v).copy()

    @cached_property
    def g(self) -> np.ndarray:
        """(nv,) gravity torque [Nm]."""
        return pin.computeGeneralizedGravity(self.robot.model, self._ws.dyn, self.q).copy()

    @cached_property
    def nle(self) -> np.ndarray:
        """(nv,) nonlinear effects C q̇ + g [Nm]: from C and g when both are already computed, else by
        one RNEA pass (``nonLinearEffects``: the same vector up to round-off, without forming C)."""
        d = self.__dict__
        if "C" in d and "g" in d:
            return self.C @ self.v + self.g
        return pin.nonLinearEffects(self.robot.model, self._ws.dyn, self.q, self.v).copy()

    @cached_property
    def H_dot(self) -> np.ndarray:
        r"""(nv, nv) time derivative of H: :math:`\dot H = C + C^T` (Christoffel form;
        :func:`~hybrid_impedance.model.kernels.inertia_rate`)."""
        C = self.C
        return inertia_rate(C, np.empty(C.shape))

    # -- regressors -------------------------------------------------------

    def regressor(self, v: object, a: object) -> np.ndarray:
        r"""Torque regressor Y(q, v, a), (nv, 10·nbodies): :math:`Y\pi = H a + C(q, v) v + g`.

        π is :meth:`RobotModel.dynamic_parameters` order (``docs/theory.md §7``).
        """
        return pin.computeJointTorqueRegressor(
            self.robot.model, self._ws.dyn, self.q, np.asarray(v, float), np.asarray(a, float)
        ).copy()

    def slotine_li_regressor(self, v_r: object, a_r: object) -> np.ndarray:
        r"""Slotine–Li regressor (nv, 10·nbodies): :math:`Y_{SL}\,\pi = H \ddot q_r + C(q, \dot q)\dot q_r + g`.

        By polarisation of the quadratic velocity term (``docs/theory.md §7.2``), in three regressor
        calls on the models of :attr:`RobotModel.regressor_models` (gravity 0 and 4g):
        :math:`Y_{SL} = \mathcal Y_0(q,0,\ddot q_r) + \tfrac14[\mathcal Y_{4g}(q,\dot q+\dot q_r,0)
        - \mathcal Y_0(q,\dot q-\dot q_r,0)]` (``model.kernels.slotine_li_velocity_part``, ``slotine_li_sum``).

        Args:
            v_r: (nv,) reference velocity q̇_r; a_r: (nv,) reference acceleration q̈_r.
        """
        vr = as_vector("v_r", v_r, self.robot.nv)
        ar = as_vector("a_r", a_r, self.robot.nv)
        zero = np.zeros(self.robot.nv)
        g0, g4 = self.robot.regressor_models
        reg, dyn = pin.computeJointTorqueRegressor, self._ws.dyn
        Y4 = reg(g4, dyn, self.q, self.v + vr, zero).copy()  # (the next call overwrites the data's regressor)
        S = slotine_li_velocity_part(Y4, reg(g0, dyn, self.q, self.v - vr, zero), np.empty_like(Y4))
        return slotine_li_sum(reg(g0, dyn, self.q, zero, ar), S, np.empty_like(Y4))

    # -- manipulability ---------------------------------------------------

    def _rows(self, rows: tuple[int, ...] | None) -> tuple[int, ...]:
        if rows is not None:
            return tuple(rows)
        return (0, 1) if self.robot.planar else (0, 1, 2, 3, 4, 5)

    def manipulability(self, rows: tuple[int, ...] | None = None) -> float:
        r"""Yoshikawa's manipulability :math:`m = \sqrt{\det(J J^T)}` of the tip Jacobian rows (docs/theory.md §0.6;
        :func:`~hybrid_impedance.model.kernels.manipulability`: 0 where J J^T is numerically singular).

        Args:
            rows: rows of the 6-row tip Jacobian; default (x, y) for planar arms, all six else.
        """
        return float(manipulability(self.tip_jacobian, np.array(self._rows(rows), dtype=np.int64)))

    def tip_jacobian_partials(self) -> np.ndarray:
        r"""(nv, 6, nv) partial derivatives :math:`\partial J/\partial q_i` of the tip Jacobian (LWA).

        Computed exactly as the time variation of J along the unit velocity
        :math:`e_i` (``docs/theory.md §0.6``): nv kinematic passes in the dynamics
        workspace, once per state and only when asked.
        """
        cached = self._points.get(("partials",))
        if cached is not None:
            return cached  # type: ignore[return-value]
        model, dyn, n = self.robot.model, self._ws.dyn, self.robot.nv
        out = np.empty((n, 6, n))
        e = np.zeros(n)
        for i in range(n):
            e[:] = 0.0
            e[i] = 1.0
            pin.computeJointJacobiansTimeVariation(model, dyn, self.q, e)
            out[i] = pin.getFrameJacobianTimeVariation(model, dyn, self.robot.tip_id, _LWA)
        self._points[("partials",)] = out  # type: ignore[assignment]
        return out

    def manipulability_gradient(self, rows: tuple[int, ...] | None = None) -> np.ndarray:
        r"""(nv,) gradient :math:`\partial m/\partial q_i = m\,\mathrm{tr}(J^+ \partial J/\partial q_i)`
        (``docs/theory.md §0.6``), from :meth:`tip_jacobian_partials`."""
        r = list(self._rows(rows))
        J = self.tip_jacobian[r]
        X = np.linalg.solve(J @ J.T, J)  # (J J^T)^-1 J, so tr(J^+ dJ) = sum(X * dJ)
        dJ = self.tip_jacobian_partials()[:, r, :]
        return self.manipulability(rows) * np.einsum("ij,kij->k", X, dJ)

    def force_transmission_ratio(self, direction: object) -> float:
        r"""β(q) = (uᵀ J Jᵀ u)^(−1/2) along the unit direction u (3,) of the tip's linear Jacobian
        (docs/theory.md §5.5): the force per unit torque norm the arm transmits along u."""
        u = self._unit(direction)
        Jt = self.tip_jacobian[:3].T @ u
        return float(1.0 / np.sqrt(Jt @ Jt))

    def force_transmission_gradient(self, direction: object) -> np.ndarray:
        r"""(nv,) gradient :math:`\partial\beta/\partial q_i = -\beta^3 u^T J'_i J^T u` (docs/theory.md §5.5)."""
        u = self._unit(direction)
        beta = self.force_transmission_ratio(u)
        JTu = self.tip_jacobian[:3].T @ u
        dJ = self.tip_jacobian_partials()[:, :3, :]
        return -(beta**3) * np.einsum("j,kjl,l->k", u, dJ, JTu)

    @staticmethod
    def _unit(direction: object) -> np.ndarray:
        u = as_vector("direction", direction, 3)
        norm = float(np.linalg.norm(u))
        if norm < 1e-12:
            from ..errors import InvalidParameter

            raise InvalidParameter("direction", u.tolist(), "a non-zero (3,) vector")
        return u / norm
