r"""Spatial-arm scenarios: wiping a table, obstacles at the elbow, a singular path, the hand into its shoulder.

Default arm: the 7-dof Panda (``load_robot("panda")``); ``robot=`` takes any
fixed-base spatial arm (``"ur5"``, ``"xarm7"``, a URDF). Everything is placed
relative to the start pose q₀, so the scenarios run on any arm:

* q₀: the scenario default for a known arm (:data:`DEFAULT_Q0`), else found
  automatically by :func:`find_start_posture` — the tool z-axis pointing along
  gravity, the tip in front of the base at a reachable height, the seed with the
  best σ_min and joint margins;
* the table: a plane through the tip at q₀, normal −g (``up``), pressed
  f/K_s deep so that the run starts at the desired normal force;
* the circle (wipe), the sphere's path (obstacle) and the singular line are
  built from q₀'s tip, its orientation and the arm's kinematics.

A scenario that cannot be placed in the arm's workspace raises
:class:`~hybrid_impedance.model.IKError` (a ``HybridImpedanceError`` and a
``ValueError``) saying what did not fit; a planar arm raises
:class:`~hybrid_impedance.errors.InvalidParameter`.

Physics 1 kHz, control 500 Hz. Controllers (``controller=``): ``"exhic"``
(docs/theory.md §4) and the AHIC family on the prioritised stack
(docs/theory.md §5–§7: ``"ahic"`` and, when the library provides them,
``"ahic_self_motion"`` and ``"adaptive"``), all built by the factories of
:func:`_controller_factories` (the family's classes and their own gains:
``_AHIC_FAMILY``). Numbers are ours where SCENARIOS.md gives none; each
builder's docstring says which.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .. import controllers as _controllers
from ..controllers import ContactSwitch, ExHIC, ExHICGains, Limits, SensedNormal
from ..errors import InvalidParameter
from ..model import IKError, RobotModel, load_robot, solve_ik
from ..qp import AutoDamping
from ..sim import Cylinder, Log, Plane, Sphere
from ..tasks import HybridTask, ObstacleTask, PostureTask, chain_segments
from ..trajectories import Circle, Helix, Polyline, Trajectory
from .core import Criterion, Scenario, ScenarioResult, register, steady, steady_max, steady_rms

__all__ = [
    "DEFAULT_Q0",
    "Placement",
    "available_controllers",
    "find_start_posture",
    "panda_box_obstacle",
    "panda_brake",
    "panda_corner",
    "panda_cylinder_wipe",
    "panda_obstacle",
    "panda_self_collision",
    "panda_singular",
    "panda_unknown_tilt",
    "panda_wipe",
    "place",
    "spatial_series",
]

#: Scenario defaults: start postures of known arms (hand pointing down, tip about
#: 0.5 m in front of the base at z = 0.3 m for the Panda). Any other arm gets
#: :func:`find_start_posture`.
DEFAULT_Q0: dict[str, tuple[float, ...]] = {
    "panda": (0.0, -0.11, 0.0, -2.273, 0.0, 2.163, 0.785),
}

K_TABLE = 5e4  # N/m
F_PRESS = 10.0  # N
SETTLE = 1.0  # s: "steady after 1 s"

#: Target impedance of the motion directions in task space (constraint frame):
#: 2 kg and 0.2 kg·m² (a light wrist at 500 Hz needs explicit inertias, not M = Λ),
#: stiffness for ω = 25 rad/s, critically damped.
M_LIN, M_ROT = 2.0, 0.2  # kg, kg·m²
OMEGA = 25.0  # rad/s
#: Normal (force) direction of the AHIC family: M_n z̈ + B_n ż = F_d − F_e against
#: K_s: ω = √(K_s / M_n) = 158 rad/s, B_n = 2 √(K_s M_n) (critically damped).
M_NORMAL = 2.0  # kg


# -- placement --------------------------------------------------------------


@dataclass(frozen=True)
class Placement:
    """Where a spatial scenario sits, all derived from the start posture.

    Attributes:
        q0: (nq,) start posture. tip: (3,) tip position at q0 (world) [m].
        rotation: (3, 3) tip orientation at q0 (held by the scenarios).
        up: (3,) unit vector against gravity (the table normal).
        axes: (2, 3) unit axes (u, w) spanning the table plane, u pointing away from the base.
        base: (3,) origin of the first joint [m]. reach: summed link lengths along the chain [m].
    """

    q0: np.ndarray
    tip: np.ndarray
    rotation: np.ndarray
    up: np.ndarray
    axes: np.ndarray
    base: np.ndarray
    reach: float

    @property
    def frame(self) -> np.ndarray:
        """(3, 3) constraint frame world ← (u, w, up)."""
        return np.column_stack([self.axes[0], self.axes[1], self.up])


def _spatial_robot(robot: RobotModel | str | None, scenario: str) -> RobotModel:
    if robot is None:
        robot = load_robot("panda")
    elif isinstance(robot, str):
        robot = load_robot(robot)
    if robot.planar:
        raise InvalidParameter("robot", robot.name, f"a spatial arm ({scenario} holds a 6-D pose in 3-D space; "
                               f"{robot.name!r} is planar)")
    if robot.nv < 6:
        raise InvalidParameter("robot", robot.name,
                               f"an arm with at least 6 joints ({scenario} holds a 6-D pose; it has {robot.nv})")
    return robot


def _up(robot: RobotModel) -> np.ndarray:
    g = np.asarray(robot.model.gravity.linear, dtype=float)
    n = float(np.linalg.norm(g))
    return -g / n if n > 0 else np.array([0.0, 0.0, 1.0])


def _chain_points(robot: RobotModel, q: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Frame names and (p, 3) world positions of the chain's joint origins and the tip."""
    segs = chain_segments(robot)
    names = [segs[0].frame_a] + [s.frame_b for s in segs] if segs else [robot.tip]
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    return names, np.array([data.oMf[robot.frame_id(n)].translation for n in names])


def _reach(robot: RobotModel) -> float:
    """Summed distances between consecutive chain points (constant for revolute chains) [m]."""
    _, P = _chain_points(robot, robot.neutral())
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def _scaled_jacobian(robot: RobotModel, q: np.ndarray, length: float) -> np.ndarray:
    """(6, nv) tip Jacobian (LWA) with the angular rows times ``length``: both in metres."""
    J = robot.state(q).tip_jacobian.copy()
    J[3:] *= length
    return J


def _sigma_min(robot: RobotModel, q: np.ndarray, length: float) -> float:
    """Smallest singular value of the scaled 6-row tip Jacobian, per metre of reach [-]."""
    return float(np.linalg.svd(_scaled_jacobian(robot, q, length), compute_uv=False)[-1]) / length


def _joint_margin(robot: RobotModel, q: np.ndarray) -> float:
    """Smallest distance to a finite joint limit [rad] (inf when every joint is unlimited)."""
    return float(np.min(robot.joint_margins(robot.joint_positions(q))))


def _down_rotation(up: np.ndarray, x_axis: np.ndarray) -> np.ndarray:
    """Rotation whose z-axis is −up and x-axis is ``x_axis`` (made orthogonal)."""
    z = -up
    x = x_axis - (x_axis @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _horizontal(v: np.ndarray, up: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    h = v - (v @ up) * up
    n = float(np.linalg.norm(h))
    if n < 1e-6:
        h = fallback - (fallback @ up) * up
        n = float(np.linalg.norm(h))
    return h / n


#: Automatic placement: fractions of the reach L (forward distance, height above
#: the first joint), tried in this order; a posture must keep every joint this far
#: from its limits [rad] and every moving joint origin this far above the table [m].
_FORWARD = (0.5, 0.4, 0.6)
_HEIGHT = (0.0, -0.1, 0.15)
_MIN_MARGIN = 0.15  # rad
_MIN_CLEARANCE = 0.02  # m
#: Chain points this close to the tip belong to the hand and are not checked [m].
_HAND = 0.05  # m
#: Placement accuracy of the IK [m, rad]: far below anything the criteria resolve.
_IK_TOL = 1e-8
#: Iterations per IK try of the automatic placement: a reachable target converges in far
#: fewer; an unreachable one (most tries on an arm that cannot be placed) stops early.
_IK_ITER = 150


def find_start_posture(robot: RobotModel, *, scenario: str = "scenario", seeds: int = 4) -> np.ndarray:
    r"""A non-singular posture with the tool axis along gravity and the tip in front of the base.

    The generic method for arms without a scenario default: targets at a
    fraction of the reach L in front of the first joint (world x projected on the
    horizontal) and at heights around it (:data:`_FORWARD`, :data:`_HEIGHT`), four
    yaws of the hand about the vertical, and seeds (the neutral posture clipped
    into the limits, the middle of the limits, ``seeds`` deterministic random
    postures); :func:`~hybrid_impedance.model.solve_ik` for each. Among the
    solutions of the first target that has any, the one with the largest
    :math:`\sigma_{\min}(J_s)\,\min(1, m/0.5)` (J_s: the tip Jacobian with its
    angular rows scaled by L; m: the smallest joint margin [rad]) is returned; a
    solution qualifies when every joint is at least 0.15 rad from its limits and
    every moving joint origin (but those within 5 cm of the tip) is 2 cm above the tip.
    The tool axis is the tip frame's z-axis; when no posture qualifies with it, the
    tip frame's axis along which the wrist approaches the tip (:func:`_approach_axis`:
    Kinova's and Unitree Z1's tool frames point along x, TALOS's along −z) is tried too,
    and last, postures sampled over the whole workspace (:func:`_sampled_start_posture`).

    Raises:
        IKError: no target admits such a posture (the message says what was tried).
    """
    narrow = np.flatnonzero(robot.joint_max - robot.joint_min < 2 * _MIN_MARGIN)
    if narrow.size:
        j = int(narrow[0])
        raise IKError(f"{scenario}: no start posture can be found for robot {robot.name!r}: joint "
                      f"{robot.joint_names[j]!r} has a range of {robot.joint_max[j] - robot.joint_min[j]:.3g} rad, "
                      f"less than twice the {_MIN_MARGIN} rad margin kept from each limit")
    up = _up(robot)
    L = _reach(robot)
    base = _chain_points(robot, robot.neutral())[1][0]
    fwd = _horizontal(np.array([1.0, 0.0, 0.0]), up, np.array([0.0, 1.0, 0.0]))
    side = np.cross(up, fwd)
    lo, hi = robot.sampling_box(np.pi, clip=True)
    rng = np.random.default_rng(0)
    starts = [robot.neutral(), np.clip(robot.configuration(0.5 * (lo + hi)), robot.q_min, robot.q_max)]
    starts += [robot.configuration(rng.uniform(lo, hi)) for _ in range(seeds)]
    names, _ = _chain_points(robot, robot.neutral())
    moving = _moving_points(robot, names)
    axes = [np.array([0.0, 0.0, 1.0])]
    approach = _approach_axis(robot)
    if not np.allclose(approach, axes[0]):
        axes.append(approach)
    tried = []
    for k, tool in enumerate(axes):  # the tip frame's z-axis first, then the axis its wrist approaches it along
        turn = None if k == 0 else pin.Quaternion.FromTwoVectors(tool, axes[0]).matrix()  # turn @ tool = e_z
        yaws = [_down_rotation(up, x) if turn is None else _down_rotation(up, x) @ turn
                for x in (fwd, side, -fwd, -side)]
        for a in _FORWARD:
            for h in _HEIGHT:
                target = base + a * L * fwd + h * L * up
                tried.append(target.round(3).tolist())
                best, best_score = None, -np.inf
                for R in yaws:
                    for q_init in starts:
                        try:
                            q = solve_ik(robot, target, q_init, rotation=R, tol=_IK_TOL, max_iter=_IK_ITER)
                        except IKError:
                            continue
                        margin = _joint_margin(robot, q)
                        _, P = _chain_points(robot, q)
                        height = (P[moving] - target) @ up
                        if margin < _MIN_MARGIN or (height.size and height.min() < _MIN_CLEARANCE):
                            continue
                        score = _sigma_min(robot, q, L) * min(1.0, margin / 0.5)
                        if score > best_score:
                            best, best_score = q, score
                if best is not None:
                    return best
    sampled = _sampled_start_posture(robot, axes[-1], up, moving, L)
    if sampled is not None:
        return sampled
    raise IKError(
        f"{scenario}: no start posture found for robot {robot.name!r} with the tool axis (the tip frame's z-axis"
        f"{'' if len(axes) == 1 else f', then {np.round(approach, 3).tolist()}'}) pointing down, the tip in front "
        f"of the base within its reach "
        f"({L:.3g} m), every joint {_MIN_MARGIN} rad inside its limits and the arm above the tip (targets tried "
        f"[m]: {tried[: len(tried) // len(axes)]}, and {_SAMPLES} sampled postures)"
    )


#: Seeded random configurations the last stage of :func:`find_start_posture` samples.
_SAMPLES = 4000


def _sampled_start_posture(robot: RobotModel, tool: np.ndarray, up: np.ndarray, moving: np.ndarray,
                           L: float) -> np.ndarray | None:
    """The last stage of :func:`find_start_posture`, for arms whose workspace in front of the base has no such
    posture (TALOS's arm reaches down and to its side): :data:`_SAMPLES` seeded configurations within the limits;
    those with the tool axis within 10° of down, the margins and the clearance are turned exactly down by the IK
    at their own tip position, and the best score wins (``None``: none qualifies)."""
    rng = np.random.default_rng(2)
    lo, hi = robot.sampling_box(np.pi, clip=True)
    down = -up
    best, best_score, refined = None, -np.inf, 0
    for _ in range(_SAMPLES):
        q0 = robot.configuration(rng.uniform(lo, hi))
        pose = robot.tip_pose(q0)
        a = pose.rotation @ tool
        if a @ down < np.cos(np.radians(10.0)) or _joint_margin(robot, q0) < _MIN_MARGIN:
            continue
        R_d = pin.Quaternion.FromTwoVectors(a, down).matrix() @ pose.rotation  # the nearest exactly-down hand
        try:
            q = solve_ik(robot, pose.translation, q0, rotation=R_d, tol=_IK_TOL, max_iter=_IK_ITER)
        except IKError:
            continue
        margin = _joint_margin(robot, q)
        _, P = _chain_points(robot, q)
        height = (P[moving] - pose.translation) @ up
        if margin < _MIN_MARGIN or (height.size and height.min() < _MIN_CLEARANCE):
            continue
        score = _sigma_min(robot, q, L) * min(1.0, margin / 0.5)
        if score > best_score:
            best, best_score = q, score
        refined += 1
        if refined >= 20:
            break
    return best


def _approach_axis(robot: RobotModel) -> np.ndarray:
    """The tip frame's axis (a unit ±e_x, ±e_y or ±e_z) closest to the direction from the last joint origin
    before the tip to the tip, at the neutral posture: the tool's axis of an arm whose tip frame's z is not."""
    model, data = robot.model, robot.model.createData()
    pin.framesForwardKinematics(model, data, robot.neutral())
    tip = data.oMf[robot.tip_id]
    j = int(model.frames[robot.tip_id].parentJoint)
    while j > 0 and np.linalg.norm(data.oMi[j].translation - tip.translation) < 1e-3:
        j = int(model.parents[j])
    d = tip.rotation.T @ (tip.translation - data.oMi[j].translation)
    if j == 0 or np.linalg.norm(d) < 1e-6:
        return np.array([0.0, 0.0, 1.0])
    i = int(np.argmax(np.abs(d)))
    axis = np.zeros(3)
    axis[i] = np.sign(d[i])
    return axis


def _moving_points(robot: RobotModel, names: list[str]) -> np.ndarray:
    """Indices of the chain points (not the tip) whose position depends on q."""
    rng = np.random.default_rng(1)
    _, P1 = _chain_points(robot, robot.random_configuration(rng))
    _, P2 = _chain_points(robot, robot.random_configuration(rng))
    moved = np.linalg.norm(P1 - P2, axis=1) > 1e-6
    moved &= np.linalg.norm(P1 - P1[-1], axis=1) > _HAND  # the tip and the hand touch the table
    return np.flatnonzero(moved)


def place(robot: RobotModel, q0: object = None, *, scenario: str = "scenario") -> Placement:
    """The :class:`Placement` of a spatial scenario: q₀ (given, default, or found) and its frames.

    Raises:
        IKError: no start posture can be found (see :func:`find_start_posture`).
        DimensionError, NonFiniteError: a bad ``q0``.
    """
    if q0 is None:
        default = DEFAULT_Q0.get(robot.name)
        q = np.array(default, dtype=float) if default is not None and len(default) == robot.nq else None
        if q is None:
            q = find_start_posture(robot, scenario=scenario)
    else:
        q = robot.check_configuration(q0, "q0")
    up = _up(robot)
    pose = robot.tip_pose(q)
    base = _chain_points(robot, q)[1][0]
    u = _horizontal(pose.translation - base, up, np.array([1.0, 0.0, 0.0]))
    w = np.cross(up, u)
    return Placement(q0=q, tip=pose.translation.copy(), rotation=pose.rotation.copy(), up=up,
                     axes=np.array([u, w]), base=base, reach=_reach(robot))


def _check_reachable(robot: RobotModel, pl: Placement, points: np.ndarray, what: str, scenario: str) -> None:
    """Solve the IK (orientation held) at every point of a path, continuing from q0.

    Raises:
        IKError: a point is out of reach within the joint limits (the message names it).
    """
    q = pl.q0
    for p in points:
        try:
            q = solve_ik(robot, p, q, rotation=pl.rotation, tol=_IK_TOL)
        except IKError as err:
            raise IKError(
                f"{scenario} cannot be placed on robot {robot.name!r}: {what} leaves the workspace at "
                f"{np.round(p, 3).tolist()} m (start tip {np.round(pl.tip, 3).tolist()} m, orientation held, "
                f"within the joint limits); choose another q0 or a smaller path"
            ) from err


# -- controllers ------------------------------------------------------------


def _spatial_gains(force_stiffness: float) -> dict[str, np.ndarray]:
    """Task-space impedance of the constraint-frame axes (u, w, n, rot_u, rot_w, rot_n)."""
    M = np.array([M_LIN, M_LIN, M_NORMAL, M_ROT, M_ROT, M_ROT])
    K = OMEGA**2 * M
    K[2] = 0.0  # force-controlled
    B = 2.0 * OMEGA * M
    B[2] = 2.0 * np.sqrt(force_stiffness * M_NORMAL)
    return {"mass": M, "stiffness": K, "damping": B}


#: The AHIC family: scenario name → (class name in ``hybrid_impedance.controllers``, its own
#: keyword arguments). One line per controller; a class the library does not (yet) have is skipped.
#: The self-motion damping is dynamically consistent, K_D = k H(q): a joint-space K_D of
#: tens of N·m·s/rad is far too stiff for a light wrist at 500 Hz (K_D/I·T ≫ 2).
_AHIC_FAMILY: dict[str, tuple[str, dict[str, Any]]] = {
    "ahic": ("AHIC", {}),
    "ahic_self_motion": ("AHICSelfMotion", {"K_D": ("H", 20.0), "reference_gain": 20.0}),
    "adaptive": ("AdaptiveAHIC", {"K_D": ("H", 20.0), "reference_gain": 20.0}),
}


def _ahic_family() -> dict[str, tuple[type, dict[str, Any]]]:
    """The AHIC-family controllers the library provides (constructor ``cls(robot, main, levels, ...)``)."""
    family = {}
    for key, (attr, kwargs) in _AHIC_FAMILY.items():
        cls = getattr(_controllers, attr, None)
        if cls is not None:
            family[key] = (cls, kwargs)
    return family


#: Gain k of ExHIC's obstacle repulsion in panda_obstacle [1/m²-like, on top of the posture gradient].
EXHIC_REPULSION = 1000.0


def available_controllers(scenario: str) -> list[str]:
    """Controller names ``scenario`` (``"panda_wipe"``, ``"panda_obstacle"``, ``"panda_singular"``) accepts."""
    return ["exhic", *_ahic_family()]


def _controller_factories(robot: RobotModel, *, exhic: Callable[[], ExHIC] | None,
                          main: Callable[[], HybridTask], levels: Callable[[], list[list[Any]]],
                          limits: Limits | None, damping: Any = "auto") -> dict[str, Callable[[], Any]]:
    """Name → factory of every controller a spatial scenario offers.

    The AHIC family shares the main task, the additional levels, the inequality
    limits (joint position/velocity bounds and torque rows) and ``damping`` (ε of
    every level: ``"auto"`` unless the scenario says otherwise).
    """
    out: dict[str, Callable[[], Any]] = {}
    if exhic is not None:
        out["exhic"] = exhic

    def factory(cls: type, kwargs: dict[str, Any]) -> Callable[[], Any]:
        return lambda: cls(robot, main(), levels(), damping=damping, limits=limits, **kwargs)

    for key, (cls, kwargs) in _ahic_family().items():
        out[key] = factory(cls, kwargs)
    return out


def _choose(controller: Any, options: dict[str, Callable[[], Any]], default: str, scenario: str) -> Any:
    if controller is None:
        controller = default
    if isinstance(controller, str):
        if controller not in options:
            raise InvalidParameter("controller", controller, f"one of {sorted(options)} for {scenario}")
        return options[controller]()
    return controller


def _apparent_masses(robot: RobotModel, q: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(k,) the tip's apparent mass 1/(nᵀΛ⁻¹n) [kg] along each row n of ``directions`` (k, 3) at q, with
    Λ⁻¹ = J H⁻¹ Jᵀ the tip's (6, 6) inverse inertia (docs/theory.md §3.2: Λ_F for one force row)."""
    s = robot.state(q)
    J = s.tip_jacobian[:3]
    inv = J @ np.linalg.solve(s.H, J.T)
    return np.array([1.0 / float(n @ inv @ n) for n in directions])


def _exhic_gains(force_stiffness: float) -> ExHICGains:
    """ExHIC's gains for the contact scenarios (docs/theory.md §4.5), in task space like the AHIC family's.

    Null space (M_N = Λ_N): ẋ_Nd = κ Λ_N⁻¹ Vᵀ∇w with κ = 10, B_N = 2 (time constant Λ_N / B_N well
    under a second; the source's B_N = 0.03 is for its planar arm).
    """
    g = _spatial_gains(force_stiffness)
    M = np.array([M_LIN, M_LIN, M_LIN, M_ROT, M_ROT, M_ROT])
    K = OMEGA**2 * M
    B = 2.0 * OMEGA * M
    # force direction: M_F r̈_F + B_F ṙ_F = K_F (−f_d − λ_F), λ_F ≈ −K_s δ: critically damped
    K_F = 1.0
    return ExHICGains(M_P=M, K_P=K, B_P=B, M_F=M_NORMAL, K_F=K_F,
                      B_F=float(g["damping"][2]) * np.sqrt(K_F), B_N=2.0, kappa=10.0)


# -- evaluation -------------------------------------------------------------


def _rotation_angles(log: Log, R_d: np.ndarray) -> np.ndarray:
    """(T,) angle of R_d Rᵀ [rad] at every logged step."""
    return np.array([np.linalg.norm(pin.log3(R_d @ R.T)) for R in log.tip_rotation])


def _joint_margins(robot: RobotModel, log: Log) -> np.ndarray:
    """(T, nv) distance to the nearer joint limit [rad] (negative: violated; inf: unlimited)."""
    p = log.q if robot.nq == robot.nv else np.array([robot.joint_positions(q) for q in log.q])
    return robot.joint_margins(p)


def spatial_series(log: Log, sc: Scenario) -> dict[str, np.ndarray]:
    """Series of a spatial run (T, ...): what the criteria and :func:`~hybrid_impedance.viz.plots.plot_spatial` use.

    Keys: ``normal_force`` and ``normal_force_desired`` [N] (wipe/obstacle),
    ``p_desired`` (T, 3) [m], ``path_error`` (T,) in-plane (or full, free motion)
    tracking error [m], ``orientation_error`` [rad], ``joint_margin`` (T, nv) [rad],
    ``torque_margin`` (T, nv) [Nm], ``clearance`` [m] (obstacle), ``sigma_min`` (singular), ``wall_force``
    [N] (corner; ``path_error`` is then along the edge).
    """
    p = sc.params
    robot = sc.robot
    traj: Trajectory = p["_trajectory"]
    pl: Placement = p["_placement"]
    pd = np.array([traj(t)[0] for t in log.t])
    err = log.tip_position - pd
    out: dict[str, np.ndarray] = {"p_desired": pd}
    table: Plane | None = p.get("_table")
    if table is not None:
        n = table.normal
        out["normal_force"] = -(log.force_true[:, 0] @ n)
        out["normal_force_desired"] = np.full(len(log), float(p["force"]))
        err = err - np.outer(err @ n, n)
    cyl: Cylinder | None = p.get("_cylinder")
    if cyl is not None:  # the force along the cylinder's normal at the tip, the error in its tangent plane
        normals = np.array([cyl.geometry(x, 0.0)[1] for x in log.tip_position])
        out["normal_force"] = -np.einsum("ij,ij->i", log.force_true[:, 0], normals)
        out["normal_force_desired"] = np.full(len(log), float(p["force"]))
        err = err - normals * np.einsum("ij,ij->i", err, normals)[:, None]
    walls = p.get("_walls")
    if walls is not None:  # a corner: the wall's push too, and the path error along the edge only
        wall = walls[1]
        out["wall_force"] = -(log.force_true[:, 0] @ wall.normal)
        err = err - np.outer(err @ wall.normal, wall.normal)
    out["path_error"] = np.linalg.norm(err, axis=1)
    out["orientation_error"] = _rotation_angles(log, pl.rotation)
    out["joint_margin"] = _joint_margins(robot, log)
    out["torque_margin"] = robot.tau_max - np.abs(log.tau)
    ball: Sphere | None = p.get("_obstacle")
    if ball is not None:
        task = ObstacleTask(robot, ball, segments=p["_segments"])
        ws = robot.create_workspace()
        out["clearance"] = np.array([task.clearances(robot.state(q, workspace=ws), t).min()
                                     for t, q in zip(log.t, log.q, strict=True)])
    if p.get("_singular"):
        out["sigma_min"] = np.array([_sigma_min(robot, q, pl.reach) for q in log.q])
    return out


def _limit_criteria(series: dict[str, np.ndarray]) -> list[Criterion]:
    jm = series["joint_margin"]
    tm = series["torque_margin"]
    j_worst = int(np.argmin(jm.min(axis=0)))
    t_worst = int(np.argmin(tm.min(axis=0)))
    return [
        Criterion("joint_limit_margin_min", float(np.rad2deg(jm.min())), 0.0, op=">=", unit="deg",
                  description=f"closest approach to a joint limit over the run (joint {j_worst + 1})"),
        Criterion("torque_limit_margin_min", float(tm.min()), 0.0, op=">=", unit="Nm",
                  description=f"smallest tau_max - |tau| over the run (joint {t_worst + 1})"),
    ]


def _contact_criteria(log: Log, series: dict[str, np.ndarray], force: float) -> list[Criterion]:
    st = steady(log, SETTLE)
    ferr = (series["normal_force"] - force)[st]
    return [
        Criterion("force_rms_error", steady_rms(ferr), 0.5, unit="N",
                  description=f"normal force RMS error after {SETTLE:g} s"),
        Criterion("force_error_max", steady_max(np.abs(ferr)), float("inf"), unit="N",
                  description="largest normal force error after 1 s (reported)"),
        Criterion("path_error_max", 1e3 * steady_max(series["path_error"][st]), 2.0, unit="mm",
                  description="in-plane distance to the desired circle point after 1 s"),
        Criterion("orientation_error_max", float(np.rad2deg(steady_max(series["orientation_error"][st]))), 1.0,
                  unit="deg", description="angle of R0 R^T after 1 s"),
        Criterion("contact_losses", float(np.sum(series["normal_force"][st] <= 0.0)), 0.0,
                  description="samples without contact after 1 s"),
        *_limit_criteria(series),
    ]


# -- the contact scenarios --------------------------------------------------


def _table_and_circle(robot: RobotModel, pl: Placement, *, scenario: str, force: float, stiffness: float,
                      friction: float, radius: float, frequency: float, ramp: float) -> tuple[Plane, Circle]:
    table = Plane(point=pl.tip + (force / stiffness) * pl.up, normal=pl.up, stiffness=stiffness,
                  friction=friction, name="table")
    u, w = pl.axes
    circle = Circle(pl.tip - radius * u, radius, frequency, axes=pl.axes, phase=0.0, ramp=ramp)
    ring = np.array([pl.tip - radius * u + radius * (np.cos(a) * u + np.sin(a) * w)
                     for a in np.linspace(0.0, 2 * np.pi, 13)[1:]])
    _check_reachable(robot, pl, ring, f"the {radius * 100:g} cm circle", scenario)
    return table, circle


def _contact_controllers(robot: RobotModel, pl: Placement, table: Plane, circle: Circle, *, force: float,
                         stiffness: float, null: str, extra_levels: Callable[[], list[Any]] = list,
                         with_exhic: bool = True, limits: Limits | None = None) -> dict[str, Callable[[], Any]]:
    if null not in ("posture", "manipulability"):
        raise InvalidParameter("null", null, "'posture' or 'manipulability'")
    gains = _spatial_gains(stiffness)

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=circle, task="pose", orientation=pl.rotation, surface=table, force=force,
                     gains=_exhic_gains(stiffness), null_objective=null, posture=pl.q0,
                     contact=ContactSwitch(mode="force"))

    def main() -> HybridTask:
        return HybridTask(robot, kind="pose", trajectory=circle, frame=pl.frame, orientation=pl.rotation,
                          selection=(1.0, 1.0, 0.0, 1.0, 1.0, 1.0), force=(0.0, 0.0, -force, 0.0, 0.0, 0.0),
                          mass=gains["mass"], damping=gains["damping"], stiffness=gains["stiffness"])

    def levels() -> list[list[Any]]:
        from ..tasks import ManipulabilityTask

        lowest = (PostureTask(pl.q0, gain=20.0, damping=10.0) if null == "posture"
                  else ManipulabilityTask(gain=20.0, damping=10.0))
        return [lev for lev in (extra_levels(), [lowest]) if lev]

    return _controller_factories(robot, exhic=exhic if with_exhic else None, main=main, levels=levels,
                                 limits=Limits(joints=True, torques=True) if limits is None else limits)


_CONTACT_DEFAULTS = {"force": F_PRESS, "stiffness": K_TABLE, "radius": 0.05, "frequency": 0.2, "ramp": 1.0}


@register("panda_wipe", family="spatial (Panda)",
          description="hand down presses a table with 10 N while tracing a 5 cm circle at 0.2 Hz")
def panda_wipe(robot=None, q0=None, controller=None, *, duration: float = 6.0, force: float = F_PRESS,
               stiffness: float = K_TABLE, radius: float = 0.05, frequency: float = 0.2, ramp: float = 1.0,
               friction: float = 0.0, null: str = "posture") -> Scenario:
    """Wiping a table (SCENARIOS.md, Panda): normal force, circle in the plane, orientation held.

    The table lies just under the tip at q₀ (normal −g, K_s = 5·10⁴ N/m, pressed
    f/K_s = 0.2 mm so the run starts at 10 N); the tip presses 10 N while tracing
    a circle of radius 5 cm at 0.2 Hz that starts at the tip (frequency ramped
    over 1 s, ours, so it starts at rest), orientation of q₀ held; null space:
    posture q₀ (or ``null="manipulability"``); the AHIC family has joint
    position/velocity and torque limits as QP inequalities. 6 s (ours): one full
    circle after the 1 s transient. Frictionless table (ours; ``friction=``).
    Controllers: ``"ahic"`` (default: it has the limits as inequalities), the
    rest of the AHIC family, and ``"exhic"``; with friction μ = 0.3 (at the step
    that resolves it, ``scenarios.resolve_friction``) every one keeps the force
    RMS error at 0.0007–0.0013 N. Task-space impedance of every controller: 2 kg / 0.2 kg·m²,
    ω = 25 rad/s, critically damped; the normal direction critically damped
    against K_s (M_n = 2 kg).

    Criteria (steady after 1 s): normal force RMS error ≤ 0.5 N, in-plane path
    error ≤ 2 mm, orientation error ≤ 1°; over the run: joint-limit and
    torque-limit margins ≥ 0 (reported); no loss of contact.
    """
    robot = _spatial_robot(robot, "panda_wipe")
    pl = place(robot, q0, scenario="panda_wipe")
    table, circle = _table_and_circle(robot, pl, scenario="panda_wipe", force=force, stiffness=stiffness,
                                      friction=friction, radius=radius, frequency=frequency, ramp=ramp)
    options = _contact_controllers(robot, pl, table, circle, force=force, stiffness=stiffness, null=null)
    ctrl = _choose(controller, options, "ahic", "panda_wipe")
    params = {"force": force, "stiffness": stiffness, "radius": radius, "frequency": frequency, "ramp": ramp,
              "friction": friction, "null": null, "q0": pl.q0, "controller": _name(controller, "ahic"),
              "_trajectory": circle, "_placement": pl, "_table": table}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        return _contact_criteria(log, spatial_series(log, sc), force)

    return Scenario(name="panda_wipe", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[table], dt=1e-3, control_rate=500.0,
                    description=f"wipe: {force:g} N on a table, {radius * 100:g} cm circle at {frequency:g} Hz",
                    params=params, evaluate=evaluate, plot=_plot)


@register("panda_corner", family="spatial (Panda)",
          description="10 N into each of two perpendicular walls (table and a vertical wall) while sliding 10 cm "
                      "along their edge")
def panda_corner(robot=None, q0=None, controller=None, *, duration: float = 4.0, force: float = F_PRESS,
                 stiffness: float = K_TABLE, length: float = 0.10, travel: float = 2.0, start: float = 0.5,
                 friction: float = 0.0) -> Scenario:
    """A corner (issue 21, point 6): two force directions at once, motion along the edge.

    The table (normal up) and a vertical wall (normal −w, w the table axis across the reach) meet in an edge
    along u through the tip at q₀; both lie f/K_s = 0.2 mm into the tip, so the run starts at 10 N on each.
    The tip pushes 10 N into each wall while sliding 10 cm along the edge towards the base (a quintic over
    2 s from t = 0.5 s), orientation of q₀ held, posture q₀ in the null space. ExHIC takes both surfaces
    (k = 2 force rows, E_F = (upᵀ; −wᵀ), docs/theory.md §2.1); the AHIC family's main task has the
    constraint frame (u, w, up) with S_x = diag(1, 0, 0, 1, 1, 1) and F_d = (0, f, −f) on the linear axes
    (the tip's force on the wall is −f n̂ = +f w). Frictionless (ours; ``friction=`` or
    ``scenarios.with_friction``).

    Criteria (steady after 1 s): each wall's normal force RMS error ≤ 0.5 N, path error along the edge
    ≤ 2 mm, orientation error ≤ 1°, no loss of contact on either wall; joint and torque margins ≥ 0.
    """
    robot = _spatial_robot(robot, "panda_corner")
    pl = place(robot, q0, scenario="panda_corner")
    u, w = pl.axes
    delta = force / stiffness
    table = Plane(point=pl.tip + delta * pl.up, normal=pl.up, stiffness=stiffness, friction=friction, name="table")
    wall = Plane(point=pl.tip - delta * w, normal=-w, stiffness=stiffness, friction=friction, name="wall")
    end = pl.tip - length * u
    path = Polyline([pl.tip, end], [travel], start=start)
    _check_reachable(robot, pl, np.linspace(pl.tip, end, 6)[1:], f"the {length * 100:g} cm slide", "panda_corner")
    g = _spatial_gains(stiffness)
    for key in ("mass", "stiffness", "damping"):
        g[key][1] = g[key][2]  # the wall's axis is force-controlled like the table's
    # Force axes' target mass no lighter than the tip's apparent mass Λ_n = 1/(nᵀΛ⁻¹n) along each normal
    # at q₀ (4.4 kg along up, 1.2 kg along w on the Panda): the computed torque τ = Jᵀ(Λ Ẍ_t + F_e) feeds the
    # measured force back with the gain K_F = Λ_n/M_x (docs/theory.md §8.6), and a sticking wall's friction
    # (a damper c = μf_n/v_ε along the other wall's normal) in F_e is then stable for every c only if
    # M_x > (Λ_n + B_x T)/2; M_x = Λ_n (K_F = 1, ExHIC's M_F = Λ_F) meets it with B_x = 2√(K_s M_x).
    lam_n = _apparent_masses(robot, pl.q0, np.stack([w, pl.up]))
    for i, m_n in zip((1, 2), lam_n, strict=True):
        g["mass"][i] = max(g["mass"][i], m_n)
        g["damping"][i] = 2.0 * np.sqrt(stiffness * g["mass"][i])
    limits = Limits(joints=True, torques=True)

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=path, task="pose", orientation=pl.rotation, surface=[table, wall],
                     force=force, gains=_exhic_gains(stiffness), null_objective="posture", posture=pl.q0,
                     contact=ContactSwitch(mode="force"))

    def main() -> HybridTask:
        return HybridTask(robot, kind="pose", trajectory=path, frame=pl.frame, orientation=pl.rotation,
                          selection=(1.0, 0.0, 0.0, 1.0, 1.0, 1.0), force=(0.0, force, -force, 0.0, 0.0, 0.0),
                          mass=g["mass"], damping=g["damping"], stiffness=g["stiffness"])

    def levels() -> list[list[Any]]:
        return [[PostureTask(pl.q0, gain=20.0, damping=10.0)]]

    options = _controller_factories(robot, exhic=exhic, main=main, levels=levels, limits=limits)
    ctrl = _choose(controller, options, "ahic", "panda_corner")
    name = _name(controller, "ahic")
    params = {"force": force, "stiffness": stiffness, "length": length, "travel": travel, "friction": friction,
              "q0": pl.q0, "controller": name, "_trajectory": path, "_placement": pl, "_table": table,
              "_walls": (table, wall)}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        st = steady(log, SETTLE)
        crit = []
        for surf in (table, wall):
            f_n = -(log.force_true[:, 0] @ surf.normal)
            crit += [Criterion(f"{surf.name}_force_rms_error", steady_rms((f_n - force)[st]), 0.5, unit="N",
                               description=f"normal force on the {surf.name}, RMS error after {SETTLE:g} s"),
                     Criterion(f"{surf.name}_contact_losses", float(np.sum(f_n[st] <= 0.0)), 0.0,
                               description=f"samples without contact on the {surf.name} after {SETTLE:g} s")]
        crit += [Criterion("path_error_max", 1e3 * steady_max(series["path_error"][st]), 2.0, unit="mm",
                           description="distance to the desired point along the edge after 1 s"),
                 Criterion("slide", 1e3 * float(abs((log.tip_position[-1] - pl.tip) @ u)), 0.98e3 * length,
                           op=">=", unit="mm", description="distance slid along the edge"),
                 Criterion("orientation_error_max", float(np.rad2deg(steady_max(series["orientation_error"][st]))),
                           1.0, unit="deg", description="angle of R0 R^T after 1 s"),
                 *_limit_criteria(series)]
        return crit

    return Scenario(name="panda_corner", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[table, wall], dt=1e-3, control_rate=500.0,
                    description=f"corner: {force:g} N into a table and a wall, {length * 100:g} cm along the edge",
                    params=params, evaluate=evaluate, plot=_plot)


@register("panda_cylinder_wipe", family="spatial (Panda)",
          description="10 N along a helix on a horizontal cylinder of radius 0.1 m (a curved surface)")
def panda_cylinder_wipe(robot=None, q0=None, controller=None, *, duration: float = 4.5, force: float = F_PRESS,
                        stiffness: float = K_TABLE, radius: float = 0.1, length: float = 0.08,
                        angle: float = 45.0, travel: float = 3.0, start: float = 0.5,
                        friction: float = 0.0) -> Scenario:
    """A curved surface (issue 21, point 3): ExHIC with E_F = ∇φᵀ/‖∇φ‖ and Ė_F from the cylinder's Hessian.

    A horizontal cylinder of radius 0.1 m, its axis along u (away from the base) under the tip at q₀, the tip
    on its top line pressed f/K_s = 0.2 mm in (so the run starts at 10 N). The tip pushes 10 N along the
    normal while following a helix on the mantle: 8 cm along the axis and 45° about it (a quintic over 3 s
    from t = 0.5 s), orientation of q₀ held, posture q₀ in the null space. Controller: ``"exhic"`` (the AHIC
    family's main task has a fixed constraint frame, which a normal turning by 45° does not fit).
    Frictionless (ours; ``friction=`` or ``scenarios.with_friction``).

    Criteria (steady after 1 s): normal force RMS error ≤ 0.5 N (the force along the cylinder's normal at the
    tip), path error ≤ 2 mm (tip to the helix point, in the tangent plane), orientation error ≤ 1°, no loss of
    contact; joint and torque margins ≥ 0.
    """
    robot = _spatial_robot(robot, "panda_cylinder_wipe")
    pl = place(robot, q0, scenario="panda_cylinder_wipe")
    u = pl.axes[0]
    delta = force / stiffness
    axis_point = pl.tip - (radius - delta) * pl.up
    cyl = Cylinder(point=axis_point, axis=u, radius=radius, stiffness=stiffness, friction=friction, name="cylinder")
    helix = Helix(axis_point, u, pl.up, radius, -length, np.deg2rad(angle), travel, start=start)
    _check_reachable(robot, pl, np.array([helix(start + travel * f)[0] for f in np.linspace(0.2, 1.0, 5)]),
                     f"the helix ({length * 100:g} cm, {angle:g} deg)", "panda_cylinder_wipe")

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=helix, task="pose", orientation=pl.rotation, surface=cyl, force=force,
                     gains=_exhic_gains(stiffness), null_objective="posture", posture=pl.q0,
                     contact=ContactSwitch(mode="force"))

    ctrl = _choose(controller, {"exhic": exhic}, "exhic", "panda_cylinder_wipe")
    params = {"force": force, "stiffness": stiffness, "radius": radius, "length": length, "angle": angle,
              "travel": travel, "friction": friction, "q0": pl.q0, "controller": _name(controller, "exhic"),
              "_trajectory": helix, "_placement": pl, "_cylinder": cyl}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        return _contact_criteria(log, series, force)

    return Scenario(name="panda_cylinder_wipe", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[cyl], dt=1e-3, control_rate=500.0,
                    description=f"cylinder wipe: {force:g} N along a helix on a {radius * 100:g} cm cylinder",
                    params=params, evaluate=evaluate, plot=_plot)


@register("panda_unknown_tilt", family="spatial (Panda)",
          description="the wipe on a table tilted 10 deg about an axis the controller is not told, with friction "
                      "0.3: the force direction from the sensor")
def panda_unknown_tilt(robot=None, q0=None, controller=None, *, duration: float = 6.0, force: float = F_PRESS,
                       stiffness: float = K_TABLE, tilt: float = 10.0, tilt_axis: float = 30.0,
                       friction: float = 0.3, radius: float = 0.05, frequency: float = 0.2, ramp: float = 1.0,
                       sensed: bool = True) -> Scenario:
    """A normal from the sensor (issue 21, point 4; docs/theory.md §4.7).

    ``panda_wipe``'s table, tilted by ``tilt`` = 10° about a horizontal axis at ``tilt_axis`` = 30° from u, with
    Coulomb friction μ = 0.3 — but the controller is told a level table (its prior) and a circle in the level
    plane. ExHIC with :class:`SensedNormal` (defaults) takes the force direction from the measured force
    without its part along the tip's velocity, and projects the circle on the plane through the tip with that
    normal. Comparison ``model`` (``sensed=False``): the same run with the level table's normal.

    Criteria (steady after 1 s): the normal force on the real table, RMS error ≤ 1 N; no loss of contact;
    the estimate's angle to the real normal (reported); the comparison's force RMS error > 1 N (it must fail);
    joint and torque margins ≥ 0. The path and orientation errors are reported (the controller's circle
    lies in the level plane, projected on the estimate).
    """
    robot = _spatial_robot(robot, "panda_unknown_tilt")
    pl = place(robot, q0, scenario="panda_unknown_tilt")
    u, w = pl.axes
    a = np.cos(np.deg2rad(tilt_axis)) * u + np.sin(np.deg2rad(tilt_axis)) * w
    n_true = pin.exp3(np.deg2rad(tilt) * a) @ pl.up
    delta = force / stiffness
    table = Plane(point=pl.tip + delta * n_true, normal=n_true, stiffness=stiffness, friction=friction,
                  name="table")
    told = Plane(point=pl.tip + delta * pl.up, normal=pl.up, stiffness=stiffness, name="level table (told)")
    circle = Circle(pl.tip - radius * u, radius, frequency, axes=pl.axes, phase=0.0, ramp=ramp)

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=circle, task="pose", orientation=pl.rotation, surface=told, force=force,
                     gains=_exhic_gains(stiffness), null_objective="posture", posture=pl.q0,
                     contact=ContactSwitch(mode="force"), sensed_normal=SensedNormal() if sensed else None)

    ctrl = _choose(controller, {"exhic": exhic}, "exhic", "panda_unknown_tilt")
    params = {"force": force, "stiffness": stiffness, "tilt": tilt, "tilt_axis": tilt_axis, "friction": friction,
              "radius": radius, "frequency": frequency, "sensed": sensed, "q0": pl.q0,
              "controller": _name(controller, "exhic"), "_trajectory": circle, "_placement": pl, "_table": table}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        st = steady(log, SETTLE)
        ferr = (series["normal_force"] - force)[st]
        crit = [Criterion("force_rms_error", steady_rms(ferr), 1.0, unit="N",
                          description=f"normal force on the tilted table, RMS error after {SETTLE:g} s"),
                Criterion("force_error_max", steady_max(np.abs(ferr)), float("inf"), unit="N",
                          description="largest normal force error after 1 s (reported)"),
                Criterion("contact_losses", float(np.sum(series["normal_force"][st] <= 0.0)), 0.0,
                          description="samples without contact after 1 s"),
                Criterion("path_error_max", 1e3 * steady_max(series["path_error"][st]), float("inf"), unit="mm",
                          description="in-plane distance to the level circle's point (reported)"),
                Criterion("orientation_error_max", float(np.rad2deg(steady_max(series["orientation_error"][st]))),
                          float("inf"), unit="deg", description="angle of R0 R^T after 1 s (reported)")]
        if "normal_estimate" in log.extras:
            est = np.asarray(log.extras["normal_estimate"])[st]
            ang = np.degrees(np.arccos(np.clip(est @ n_true, -1.0, 1.0)))
            crit.append(Criterion("normal_estimate_error_max", steady_max(ang), float("inf"), unit="deg",
                                  description="angle of the sensed normal to the table's after 1 s (reported)"))
        if "model" in others:
            o = others["model"]
            fo = -(o.force_true[:, 0] @ n_true) - force
            crit.append(Criterion("force_rms_error_model", steady_rms(fo[steady(o, SETTLE)]), 1.0, op=">",
                                  unit="N", description="the level table's normal instead of the sensed one "
                                                        "(must fail)"))
        return crit + _limit_criteria(series)

    comparisons = {}
    if sensed and _name(controller, "exhic") == "exhic":
        comparisons["model"] = lambda: panda_unknown_tilt(
            robot, pl.q0, "exhic", duration=duration, force=force, stiffness=stiffness, tilt=tilt,
            tilt_axis=tilt_axis, friction=friction, radius=radius, frequency=frequency, ramp=ramp, sensed=False)
    return Scenario(name="panda_unknown_tilt", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[table], dt=1e-3, control_rate=500.0,
                    description=f"unknown tilt: {force:g} N on a table tilted {tilt:g} deg, mu = {friction:g}",
                    params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons)


def _name(controller: Any, default: str) -> str:
    if controller is None:
        return default
    return controller if isinstance(controller, str) else type(controller).__name__


def _elbow_obstacle(robot: RobotModel, pl: Placement, *, radius: float, link_radius: float, offset: float,
                    speed: float, t_pass: float, scenario: str) -> Sphere:
    r"""A sphere passing the elbow at ``t_pass``: its centre line runs through
    elbow − offset·u, where u is the elbow's self-motion direction at q₀, along the
    chain's base → tip direction (orthogonalised to u)."""
    names, P = _chain_points(robot, pl.q0)
    a0, tip = P[0], P[-1]
    d = tip - a0
    d /= np.linalg.norm(d)
    rel = P[1:-1] - a0
    dist = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
    k = 1 + int(np.argmax(dist))  # the elbow: the chain point farthest from the base–tip line
    st = robot.state(pl.q0)
    J = st.tip_jacobian
    Vt = np.linalg.svd(J)[2]
    V = Vt[6:].T  # (nv, r) null space of the 6-row tip Jacobian
    if V.shape[1] == 0:
        raise InvalidParameter("robot", robot.name, f"a redundant arm (more than 6 joints): {scenario} dodges "
                               "the sphere with the self-motion, which a 6-joint arm does not have")
    Je = st.point(names[k]).jacobian @ V
    col = int(np.argmax(np.linalg.norm(Je, axis=0)))
    u = Je[:, col] / np.linalg.norm(Je[:, col])
    a = d - (d @ u) * u
    a /= np.linalg.norm(a)
    c_pass = P[k] - offset * u
    return Sphere(center=c_pass - speed * t_pass * a, radius=radius, velocity=speed * a, stiffness=1e3,
                  name="obstacle")


@register("panda_obstacle", family="spatial (Panda)",
          description="panda_wipe plus a sphere passing the elbow; AHIC-family obstacle avoidance")
def panda_obstacle(robot=None, q0=None, controller=None, *, duration: float = 6.0, force: float = F_PRESS,
                   stiffness: float = K_TABLE, radius: float = 0.05, frequency: float = 0.2, ramp: float = 1.0,
                   friction: float = 0.0, obstacle_radius: float = 0.05, link_radius: float = 0.05,
                   offset: float = 0.05, speed: float = 0.1, t_pass: float = 3.5, influence: float = 0.06,
                   with_task: bool = True, compare: bool = True) -> Scenario:
    """``panda_wipe`` plus a sphere moving past the elbow (ours where SCENARIOS.md gives no number).

    The elbow is the chain joint farthest from the line first joint → tip at q₀;
    u is its self-motion direction there (the null space of the 6-row tip
    Jacobian). A sphere of radius 5 cm moves at 0.1 m/s along the base → tip
    direction (orthogonalised to u) and passes the elbow at t = 3.5 s with its
    centre 5 cm from the elbow along −u; the links are capsules of radius 5 cm
    (:func:`~hybrid_impedance.tasks.chain_segments`), so without avoidance the arm
    enters the sphere (clearance −5 cm). Avoidance: an
    :class:`~hybrid_impedance.tasks.ObstacleTask` (MOCA, influence 6 cm, K = 400 s⁻²,
    B = 40 s⁻¹) in the level under the contact task, above the posture level.

    Controllers: the AHIC family, and ExHIC, which avoids through its null-space
    objective (docs/theory.md §4.4): w(q, t) = −½‖q − q₀‖² − ½ k (d_i − z)² while the
    clearance z is inside the influence distance d_i, k = 1000 (ours), so that
    ∇w = (q₀ − q) + k (d_i − z) J_cᵀ pushes the closest link away within the self-motion.

    Criteria: clearance ≥ 0 over the run with avoidance; the contact task keeps
    the ``panda_wipe`` criteria; without avoidance (comparison run) the
    clearance is negative, so the test bites. Needs a redundant arm (nv > 6).
    """
    robot = _spatial_robot(robot, "panda_obstacle")
    pl = place(robot, q0, scenario="panda_obstacle")
    table, circle = _table_and_circle(robot, pl, scenario="panda_obstacle", force=force, stiffness=stiffness,
                                      friction=friction, radius=radius, frequency=frequency, ramp=ramp)
    ball = _elbow_obstacle(robot, pl, radius=obstacle_radius, link_radius=link_radius, offset=offset,
                           speed=speed, t_pass=t_pass, scenario="panda_obstacle")
    segments = chain_segments(robot, link_radius)

    def avoid() -> list[Any]:
        if not with_task:
            return []
        return [ObstacleTask(robot, ball, segments=segments, influence=influence, stiffness=400.0, damping=40.0)]

    options = _contact_controllers(robot, pl, table, circle, force=force, stiffness=stiffness, null="posture",
                                   extra_levels=avoid, with_exhic=False)
    repel = ObstacleTask(robot, ball, segments=segments, influence=influence)

    def avoidance_objective(st, t: float) -> np.ndarray:
        grad = pl.q0 - st.q
        if with_task:
            kin = repel.kinematics(st, t)
            z = float(kin.z[0])
            if z < influence:
                grad = grad + EXHIC_REPULSION * (influence - z) * kin.J[0]
        return grad

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=circle, task="pose", orientation=pl.rotation, surface=table, force=force,
                     gains=_exhic_gains(stiffness), null_objective=avoidance_objective,
                     contact=ContactSwitch(mode="force"))

    options = {"exhic": exhic, **options}
    ctrl = _choose(controller, options, "ahic", "panda_obstacle")
    name = _name(controller, "ahic")
    params = {"force": force, "stiffness": stiffness, "radius": radius, "frequency": frequency, "ramp": ramp,
              "friction": friction, "q0": pl.q0, "controller": name, "obstacle_center": ball.center,
              "obstacle_radius": obstacle_radius, "obstacle_velocity": ball.velocity, "link_radius": link_radius,
              "influence": influence, "with_task": with_task,
              "_trajectory": circle, "_placement": pl, "_table": table, "_obstacle": ball, "_segments": segments}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        crit = [Criterion("clearance_min", 1e3 * float(series["clearance"].min()), 0.0, op=">=", unit="mm",
                          description="closest approach of a link capsule to the sphere")]
        crit += _contact_criteria(log, series, force)
        if "without" in others:
            other = spatial_series(others["without"], sc)
            crit.append(Criterion("clearance_min_without", 1e3 * float(other["clearance"].min()), 0.0, op="<",
                                  unit="mm", description="without avoidance the arm enters the sphere"))
        return crit

    comparisons = {}
    if with_task and compare and isinstance(controller, (str, type(None))):
        comparisons["without"] = lambda: panda_obstacle(
            robot=robot, q0=pl.q0, controller=name, duration=duration, force=force, stiffness=stiffness,
            radius=radius, frequency=frequency, ramp=ramp, friction=friction, obstacle_radius=obstacle_radius,
            link_radius=link_radius, offset=offset, speed=speed, t_pass=t_pass, influence=influence,
            with_task=False, compare=False)
    return Scenario(name="panda_obstacle", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[table], obstacles=[ball], dt=1e-3, control_rate=500.0,
                    description="wipe with a sphere passing the elbow" + ("" if with_task else " (no avoidance)"),
                    params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons)


@register("panda_box_obstacle", family="spatial (Panda)",
          description="panda_wipe plus a 20 cm box crossing the path of the elbow; coal distances, safety rows")
def panda_box_obstacle(robot=None, q0=None, controller=None, *, duration: float = 6.0, force: float = F_PRESS,
                       stiffness: float = K_TABLE, radius: float = 0.05, frequency: float = 0.2, ramp: float = 1.0,
                       friction: float = 0.0, side: float = 0.2, offset: float = 0.2, speed: float = 0.1,
                       t_pass: float = 3.5, safety_distance: float = 0.02, influence: float = 0.08,
                       avoid: bool = True, compare: bool = True) -> Scenario:
    """``panda_wipe`` plus a box of side 20 cm moving past the elbow, avoided through coal (issue 20, point 4).

    The box moves like ``panda_obstacle``'s sphere (along the base → tip direction at 0.1 m/s, past the elbow at
    t = 3.5 s), its centre 20 cm from the elbow's joint origin along −u (u: the elbow's self-motion direction at
    q₀), turning slowly about the vertical (0.2 rad/s). The arm is its URDF collision geometry (the meshes'
    convex hulls); the distances are coal's (:class:`~hybrid_impedance.model.CollisionModel`). Avoidance: the
    safety rows of ``Limits(collisions=...)`` keep every link ≥ d_s = 2 cm from the box on every level, and a
    :class:`~hybrid_impedance.tasks.CollisionTask` (influence 8 cm) between the contact task and the posture
    moves the elbow away early. Without them (comparison run) the arm enters the box.

    Controller: AHIC (the collision rows bound its q̈). Criteria: the smallest arm–box distance ≥ d_s − 1 mm, the
    ``panda_wipe`` criteria; without avoidance the smallest distance is negative.
    """
    from ..model import CollisionModel, Obstacle
    from ..tasks import CollisionTask

    try:
        import coal
    except ImportError:  # pragma: no cover
        import hppfcl as coal  # type: ignore[no-redef]

    robot = _spatial_robot(robot, "panda_box_obstacle")
    pl = place(robot, q0, scenario="panda_box_obstacle")
    table, circle = _table_and_circle(robot, pl, scenario="panda_box_obstacle", force=force, stiffness=stiffness,
                                      friction=friction, radius=radius, frequency=frequency, ramp=ramp)
    path = _elbow_obstacle(robot, pl, radius=side / 2, link_radius=0.0, offset=offset, speed=speed, t_pass=t_pass,
                           scenario="panda_box_obstacle")
    c0, vel, spin = np.asarray(path.center, dtype=float), np.asarray(path.velocity, dtype=float), 0.2

    def box_pose(t: float):
        return pin.SE3(pin.utils.rotate("z", spin * t), c0 + vel * t), np.concatenate([vel, [0.0, 0.0, spin]])

    box = Obstacle("box", coal.Box(side, side, side), box_pose)
    collisions = CollisionModel(robot, [box], self_collision=False)
    if controller not in (None, "ahic") and isinstance(controller, str):
        raise InvalidParameter("controller", controller, "'ahic' for panda_box_obstacle (its collision rows bound "
                               "AHIC's q̈)")
    limits = Limits(joints=True, torques=True, collisions=collisions if avoid else None,
                    safety_distance=safety_distance)

    def levels() -> list[Any]:
        return [CollisionTask(collisions, influence=influence, stiffness=400.0, damping=40.0, name="avoid")] \
            if avoid else []

    options = _contact_controllers(robot, pl, table, circle, force=force, stiffness=stiffness, null="posture",
                                   extra_levels=levels, with_exhic=False, limits=limits)
    ctrl = _choose(controller, {"ahic": options["ahic"]}, "ahic", "panda_box_obstacle")
    params = {"force": force, "stiffness": stiffness, "radius": radius, "frequency": frequency, "ramp": ramp,
              "friction": friction, "q0": pl.q0, "controller": "ahic", "side": side, "offset": offset,
              "speed": speed, "t_pass": t_pass, "safety_distance": safety_distance, "influence": influence,
              "avoid": avoid, "_trajectory": circle, "_placement": pl, "_table": table, "_collisions": collisions}

    def clearance(log: Log) -> float:
        return float(np.min(log.extras["clearance_obstacle"]))  # the simulator's, at every logged step

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        crit = [Criterion("box_distance_min", 1e3 * clearance(log), 1e3 * (safety_distance - 1e-3), op=">=",
                          unit="mm", description="smallest arm–box distance (coal, convex hulls) over the run")]
        crit += _contact_criteria(log, spatial_series(log, sc), force)
        if "without" in others:
            crit.append(Criterion("box_distance_min_without", 1e3 * clearance(others["without"]), 0.0, op="<",
                                  unit="mm", description="without avoidance the arm enters the box"))
        return crit

    comparisons = {}
    if avoid and compare:
        comparisons["without"] = lambda: panda_box_obstacle(
            robot=robot, q0=pl.q0, controller="ahic", duration=duration, force=force, stiffness=stiffness,
            radius=radius, frequency=frequency, ramp=ramp, friction=friction, side=side, offset=offset, speed=speed,
            t_pass=t_pass, safety_distance=safety_distance, influence=influence, avoid=False, compare=False)
    return Scenario(name="panda_box_obstacle", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    contacts=[table], obstacles=[box], collisions=collisions, dt=1e-3, control_rate=500.0,
                    description="wipe with a 20 cm box passing the elbow" + ("" if avoid else " (no avoidance)"),
                    params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons)


# -- the singular path ------------------------------------------------------

#: panda_singular: the lowest σ_min over the run must fall below this fraction of its value at q₀.
SIGMA_RATIO_MAX = 0.03


def _stretch_line(robot: RobotModel, pl: Placement, *, step: float, tol: float,
                  scenario: str) -> tuple[float, np.ndarray]:
    """Distance [m] along u (away from the base, orientation held) to the edge of the reachable
    workspace within the joint limits, and the posture (nq,) there (the last IK solution).

    Continues the IK from q₀ in steps of ``step`` [m] until it fails, then bisects the last
    step down to ``tol`` [m]: the edge is where the elbow is stretched (or stopped by a limit).

    Raises:
        IKError: the tip cannot move 5 cm away from the base.
    """
    u = pl.axes[0]

    def reach_from(q: np.ndarray, s: float) -> np.ndarray | None:
        try:
            return solve_ik(robot, pl.tip + s * u, q, rotation=pl.rotation, tol=_IK_TOL)
        except IKError:
            return None

    q, s = pl.q0, 0.0
    for _ in range(int(2 * pl.reach / step)):
        nxt = reach_from(q, s + step)
        if nxt is None:
            break
        q, s = nxt, s + step
    if s < 0.05:
        raise IKError(f"{scenario} cannot be placed on robot {robot.name!r}: the tip cannot move 5 cm away from "
                      f"the base from {np.round(pl.tip, 3).tolist()} m with its orientation held")
    lo, hi = s, s + step
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        nxt = reach_from(q, mid)
        if nxt is None:
            hi = mid
        else:
            q, lo = nxt, mid
    return lo, q


def _septic(tau: float) -> tuple[float, float, float]:
    r"""Seventh-order time law on τ ∈ [0, 1]: (s, ds/dτ, d²s/dτ²), clamped outside.

    .. math:: s(\tau) = 35\tau^4 - 84\tau^5 + 70\tau^6 - 20\tau^7

    Velocity, acceleration and jerk vanish at both ends, so 1 − s ∝ (1 − τ)⁴ at the end.
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t3 = tau**3
    return (t3 * tau * (35.0 - 84.0 * tau + 70.0 * tau**2 - 20.0 * t3),
            t3 * (140.0 - 420.0 * tau + 420.0 * tau**2 - 140.0 * t3),
            tau**2 * (420.0 - 1680.0 * tau + 2100.0 * tau**2 - 840.0 * t3))


class _OutAndBack(Trajectory):
    r"""From ``a`` to ``b`` and back along the straight line, each leg in ``travel`` [s] with :func:`_septic`.

    p(t) = a + s(τ)(b − a) with τ = (t − start)/travel on the way out and
    p(t) = b − s(τ)(b − a), τ = (t − start − travel)/travel, on the way back; ``a`` is
    held before ``start`` and after ``start + 2 travel`` [m, m/s, m/s²].

    Args:
        a, b: (3,) end points [m]. travel: duration of one leg [s], > 0. start: [s].
    """

    def __init__(self, a: object, b: object, travel: float, *, start: float = 0.0):
        self.a = np.asarray(a, dtype=float).reshape(3)
        self.b = np.asarray(b, dtype=float).reshape(3)
        self.travel = float(travel)
        if not self.travel > 0.0:
            raise InvalidParameter("travel", travel, "> 0 s")
        self.start = float(start)
        self.duration = self.start + 2.0 * self.travel

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.b - self.a
        T = self.travel
        tau = (t - self.start) / T
        if tau <= 1.0:
            s, ds, dds = _septic(tau)
        else:
            s, ds, dds = _septic(tau - 1.0)
            s, ds, dds = 1.0 - s, -ds, -dds
        return self.a + s * d, (ds / T) * d, (dds / T**2) * d


@register("panda_singular", family="spatial (Panda)",
          description="free-motion line into the stretched-elbow singularity (sigma_min -> 2 %) and back")
def panda_singular(robot=None, q0=None, controller=None, *, duration: float = 6.0, overshoot: float = -1e-4,
                   hold: float = 0.5, travel: float = 2.0, sigma0: float = 0.03, lambda_max: float = 0.01,
                   stack_damping: tuple[float, float] = (0.05, 1e-4), edge_tol: float = 1e-7) -> Scenario:
    r"""A reference into the stretched-elbow singularity and back (SCENARIOS.md, Panda; numbers ours).

    From q₀ (after 0.5 s at rest) the tip moves horizontally away from the base,
    orientation held, over 2 s to the edge of the workspace plus ``overshoot``
    (default −0.1 mm: just short of it), and back over 2 s; free motion (no table).
    The edge is found by continuing the IK from q₀ in 1 cm steps until it fails,
    then bisecting to ``edge_tol`` = 0.1 µm: there the elbow is stretched (for the
    Panda q₄ = −0.467 rad, inside its limits) and J loses rank; σ_min of the scaled
    tip Jacobian is 0.06 % of its value at q₀ at the edge and about 2 % at the far
    point. The arm is driven onto the singularity itself: this is a boundary
    singularity (the whole self-motion manifold of the far pose is stretched), so
    no redundancy resolution can avoid it.

    Time law: :func:`_septic` (:class:`_OutAndBack`). Near a boundary singularity the
    joints' distance to the stretched posture goes as the square root of the
    tip's distance to the edge, so a law with 1 − s ∝ (T − t)^k at the far point
    needs joint velocities ∝ (T − t)^{k/2−1} and accelerations ∝ (T − t)^{k/2−2}
    on the way into the edge: the fifth-order law (k = 3) demands unbounded joint
    accelerations there, the seventh-order one (k = 4) bounded ones.

    Damping: ExHIC ``damping=(σ₀, λ_max) = (0.03, 0.01)`` on the H-weighted σ_min
    (0.30 at q₀); the AHIC family ``AutoDamping(*stack_damping)`` = (σ₀ = 0.05,
    ε_max = 10⁻⁴) with joint/velocity/torque limits as inequalities. Findings (not
    criteria, measured): with heavier damping (ExHIC (0.1, 0.03) or (0.15, 0.1);
    the stack's ε_max = 10⁻³ or its default 10⁻²) the damped inverse stops
    decelerating the joints along the lost direction, the tip overshoots the last
    0.1 mm and the arm coasts through the stretched posture into the other elbow
    branch (ExHIC returns 81° past joint 4's limit, AHIC is stopped at it, 244 mm
    off). With the far point on the edge itself (``overshoot=0``) the branch taken
    back is decided by numerical noise (ExHIC with damping (0.001, 0.0005) passes
    with 2 s legs and flips with 3 s legs), and 10 µm beyond it AHIC (ε = 0) flips.
    Before the rank-drop handling of :class:`~hybrid_impedance.subspaces.NullSpaceBasis`,
    ExHIC's transported null-space basis swapped with the lost direction at the
    exact rank drop (``overshoot=0``, damping (0.005, 0.002)) and the run diverged.

    Criteria: peak |q̇_i| / v_max,i ≤ 1 and peak |τ_i| / τ_max,i ≤ 1 (peaks
    reported), no NaN; from 1 s after the return (t ≥ 5.5 s) position error
    ≤ 2 mm and orientation error ≤ 1° (recovery); no joint limit crossed (no
    branch flip); σ_min at its lowest ≤ 0.03 × its value at q₀ (the run does
    reach the singularity).
    """
    robot = _spatial_robot(robot, "panda_singular")
    pl = place(robot, q0, scenario="panda_singular")
    s_edge, q_edge = _stretch_line(robot, pl, step=0.01, tol=edge_tol, scenario="panda_singular")
    sig_edge = _sigma_min(robot, q_edge, pl.reach)
    u = pl.axes[0]
    far = pl.tip + (s_edge + overshoot) * u
    line = _OutAndBack(pl.tip, far, travel, start=hold)
    t_back = hold + 2 * travel
    recover = t_back + 1.0
    if duration < recover + 0.25:
        raise InvalidParameter("duration", duration, f">= {recover + 0.25:g} s (the recovery window)")
    try:
        q_far = solve_ik(robot, far, q_edge, rotation=pl.rotation, tol=_IK_TOL)
        sig_far = _sigma_min(robot, q_far, pl.reach)
    except IKError:  # overshoot > 0: the far point is out of reach
        sig_far = float("nan")
    M = np.array([M_LIN, M_LIN, M_LIN, M_ROT, M_ROT, M_ROT])
    K, B = OMEGA**2 * M, 2.0 * OMEGA * M

    def exhic() -> ExHIC:
        return ExHIC(robot, trajectory=line, task="pose", orientation=pl.rotation,
                     gains=ExHICGains(M_P=M, K_P=K, B_P=B, B_N=2.0, kappa=10.0), null_objective="posture",
                     posture=pl.q0, damping=(sigma0, lambda_max))

    def main() -> HybridTask:
        return HybridTask(robot, kind="pose", trajectory=line, orientation=pl.rotation, mass=M, damping=B,
                          stiffness=K)

    options = _controller_factories(robot, exhic=exhic, main=main,
                                    levels=lambda: [[PostureTask(pl.q0, gain=20.0, damping=10.0)]],
                                    limits=Limits(joints=True, torques=True), damping=AutoDamping(*stack_damping))
    ctrl = _choose(controller, options, "ahic", "panda_singular")
    sig0 = _sigma_min(robot, pl.q0, pl.reach)
    params = {"q0": pl.q0, "controller": _name(controller, "ahic"), "edge_distance": s_edge,
              "overshoot": overshoot, "sigma_min_start": sig0, "sigma_min_edge": sig_edge,
              "sigma_min_far": sig_far, "damping": (sigma0, lambda_max), "stack_damping": tuple(stack_damping),
              "recover_after": recover, "_trajectory": line, "_placement": pl, "_singular": True}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        finite = np.isfinite(log.q).all(axis=1) & np.isfinite(log.v).all(axis=1) & np.isfinite(log.tau).all(axis=1)
        series = spatial_series(log, sc)
        v_ratio = np.abs(log.v) / robot.v_max
        t_ratio = np.abs(log.tau) / robot.tau_max
        iv = np.unravel_index(int(np.argmax(v_ratio)), v_ratio.shape)
        it = np.unravel_index(int(np.argmax(t_ratio)), t_ratio.shape)
        late = steady(log, recover)
        return [
            Criterion("velocity_peak_ratio", float(v_ratio.max()), 1.0,
                      description=f"max |qdot_i| / v_max_i: {abs(log.v[iv]):.3g} rad/s at joint {iv[1] + 1}, "
                                  f"t = {log.t[iv[0]]:.2f} s"),
            Criterion("torque_peak_ratio", float(t_ratio.max()), 1.0,
                      description=f"max |tau_i| / tau_max_i: {abs(log.tau[it]):.3g} Nm at joint {it[1] + 1}, "
                                  f"t = {log.t[it[0]]:.2f} s"),
            Criterion("non_finite_samples", float(np.sum(~finite)), 0.0, description="steps with NaN or inf"),
            Criterion("recovered_position_error", 1e3 * steady_max(series["path_error"][late]), 2.0, unit="mm",
                      description=f"tip position error from t = {recover:g} s"),
            Criterion("recovered_orientation_error", float(np.rad2deg(steady_max(series["orientation_error"][late]))),
                      1.0, unit="deg", description=f"orientation error from t = {recover:g} s"),
            Criterion("sigma_min_ratio", float(series["sigma_min"].min() / sig0), SIGMA_RATIO_MAX,
                      description="lowest sigma_min over the run / at q0 (the singularity is reached)"),
            Criterion("position_error_peak", 1e3 * float(series["path_error"].max()), float("inf"), unit="mm",
                      description="largest tip error (in the singular region; reported)"),
            *_limit_criteria(series)[:1],
        ]

    return Scenario(name="panda_singular", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    dt=1e-3, control_rate=500.0,
                    description="free motion into the stretched-elbow singularity and back",
                    params=params, evaluate=evaluate, plot=_plot)


#: Start postures of ``panda_brake``: the hand down over a table close to the base, the elbow (joint 4) 0.32 rad
#: from its lower limit.
BRAKE_Q0: dict[str, tuple[float, ...]] = {
    "panda": (0.0, 0.2, 0.0, -2.75, 0.0, 2.95, 0.785),
}


@register("panda_brake", family="spatial (Panda)",
          description="the elbow races at 0.8 v_max towards its limit while the wipe stroke asks to go on")
def panda_brake(robot=None, q0=None, controller=None, *, duration: float = 2.5, joint: int = 3,
                speed_ratio: float = 0.8, out: float = 0.4, back: float = 0.8, horizon: float = 0.002,
                rule: str = "viable", force: float = F_PRESS, stiffness: float = K_TABLE,
                compare: bool = True) -> Scenario:
    """A joint heading fast for its limit while the task asks to go on (issue "Torques a real arm can take").

    The hand presses a table with 10 N; at t = 0 the arm already moves so that the tip slides along the
    table towards the base with joint ``joint`` (the elbow) at ``speed_ratio`` · v_max towards its nearer
    limit and the rest of the arm consistent with it (the minimum-norm joint velocity of that tip motion,
    orientation held), and the wipe stroke goes on at that speed for ``out`` s, beyond what the joint's
    limit allows, then returns to the start in ``back`` s. AHIC family, joint and torque limits as QP
    inequalities with the joint bounds' horizon at the control period (2 ms, the discrete-time setting of
    Del Prete's bounds). Criteria: |τ_i| ≤ τ_max,i throughout; the joint stops at its limit (beyond it by at
    most 0.1 mrad, the simulator's integration); no non-finite sample; after the stroke has returned
    (0.5 s later) the in-plane path error ≤ 2 mm and the normal force RMS error ≤ 0.5 N (the task resumes).
    The comparison run (``compare``) uses the horizon rule (``Limits(rule="horizon")``) with the same horizon:
    it brakes only when the joint must stop within 2 ms, too late for the torques it has, and overshoots the
    limit by more than 1 mrad (measured 9.7 mrad; the viable bounds 0.02 mrad).
    """
    robot = _spatial_robot(robot, "panda_brake")
    if q0 is None and robot.name in BRAKE_Q0:
        q0 = np.array(BRAKE_Q0[robot.name])
    pl = place(robot, q0, scenario="panda_brake")
    if not (isinstance(joint, (int, np.integer)) and 0 <= joint < robot.nv):
        raise InvalidParameter("joint", joint, f"a joint index in [0, {robot.nv})")
    if not 0.0 < speed_ratio <= 1.0:
        raise InvalidParameter("speed_ratio", speed_ratio, "a number in (0, 1]")
    if rule not in ("viable", "horizon"):
        raise InvalidParameter("rule", rule, "'viable' or 'horizon'")
    u = pl.axes[0]
    J = robot.state(pl.q0).tip_jacobian
    d = np.linalg.pinv(J) @ np.concatenate([u, np.zeros(3)])  # joint velocity per m/s of tip motion along u
    j = int(joint)
    down = (pl.q0[j] - robot.q_min[j]) < (robot.q_max[j] - pl.q0[j])  # heading for the nearer limit
    if abs(d[j]) < 1e-9:
        raise InvalidParameter("joint", joint, "a joint that the tip's motion along the table moves")
    s = (-1.0 if down else 1.0) * speed_ratio * robot.v_max[j] / d[j]  # tip speed along u [m/s]
    v0 = s * d
    table = Plane(point=pl.tip + (force / stiffness) * pl.up, normal=pl.up, stiffness=stiffness, name="table")
    stroke = Polyline([pl.tip, pl.tip + s * out * u, pl.tip], [out, back])
    gains = _spatial_gains(stiffness)

    def main() -> HybridTask:
        return HybridTask(robot, kind="pose", trajectory=stroke, frame=pl.frame, orientation=pl.rotation,
                          selection=(1.0, 1.0, 0.0, 1.0, 1.0, 1.0), force=(0.0, 0.0, -force, 0.0, 0.0, 0.0),
                          mass=gains["mass"], damping=gains["damping"], stiffness=gains["stiffness"])

    def levels() -> list[list[Any]]:
        return [[PostureTask(pl.q0, gain=20.0, damping=10.0)]]

    options = _controller_factories(robot, exhic=None, main=main, levels=levels,
                                    limits=Limits(joints=True, torques=True, horizon=horizon, rule=rule))
    ctrl = _choose(controller, options, "ahic", "panda_brake")
    name = _name(controller, "ahic")
    limit = robot.q_min[j] if down else robot.q_max[j]
    params = {"force": force, "stiffness": stiffness, "q0": pl.q0, "v0": v0, "controller": name, "joint": j,
              "joint_name": robot.joint_names[j], "limit": float(limit), "speed_ratio": speed_ratio,
              "tip_speed": float(s), "out": out, "back": back, "horizon": horizon, "rule": rule,
              "_trajectory": stroke, "_placement": pl, "_table": table}
    settle = out + back + 0.5

    def overshoot(log: Log) -> float:
        qj = log.q[:, j]
        return float((limit - qj).max() if down else (qj - limit).max())

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        late = log.t >= settle
        ferr = series["normal_force"][late] - force
        finite = np.isfinite(log.tau).all(axis=1) & np.isfinite(log.q).all(axis=1)
        crit = [
            Criterion("torque_peak_ratio", float(np.max(np.abs(log.tau) / robot.tau_max)), 1.0 + 1e-9,
                      description="largest |τ_i| / τ_max,i over the run"),
            Criterion("limit_overshoot", 1e3 * overshoot(log), 0.1, unit="mrad",
                      description=f"how far {robot.joint_names[j]} passes its limit (≤ the integration)"),
            Criterion("non_finite_samples", float(np.sum(~finite)), 0.0, description="steps with NaN or inf"),
            Criterion("recovered_path_error", 1e3 * float(series["path_error"][late].max()), 2.0, unit="mm",
                      description=f"in-plane path error from t = {settle:g} s"),
            Criterion("recovered_force_rms_error", float(np.sqrt(np.mean(ferr**2))), 0.5, unit="N",
                      description=f"normal force RMS error from t = {settle:g} s"),
        ]
        if "horizon" in others:
            crit.append(Criterion("limit_overshoot_horizon_rule", 1e3 * overshoot(others["horizon"]), 1.0, op=">",
                                  unit="mrad", description="the horizon rule brakes too late and overshoots"))
        return crit

    comparisons = {}
    if compare and rule == "viable" and isinstance(controller, (str, type(None))):
        comparisons["horizon"] = lambda: panda_brake(
            robot=robot, q0=pl.q0, controller=name, duration=duration, joint=j, speed_ratio=speed_ratio, out=out,
            back=back, horizon=horizon, rule="horizon", force=force, stiffness=stiffness, compare=False)
    return Scenario(name="panda_brake", robot=robot, controller=ctrl, q0=pl.q0, v0=v0, duration=duration,
                    contacts=[table], dt=1e-3, control_rate=500.0,
                    description=f"{robot.joint_names[j]} at {speed_ratio:g} v_max towards its limit, stroke on",
                    params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons)


# -- the hand into its own shoulder -----------------------------------------

#: Start postures of ``panda_self_collision``: the elbow folded, the hand level with the shoulder and pointing
#: horizontally back at it (the tip 20 cm in front of the first joint's axis, 0.36 m high).
SELF_COLLISION_Q0: dict[str, tuple[float, ...]] = {
    "panda": (0.0, -0.03, 0.0, -2.35, 0.0, 0.75, 0.785),
}

#: panda_self_collision: the tip error below which the task counts as resumed [m] (panda_wipe's path bound).
RESUMED_ERROR = 2e-3


def _reference_clearance(robot: RobotModel, collisions: Any, pl: Placement, axis: np.ndarray, depth: float, *,
                         step: float, scenario: str) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) (n,): the smallest self distance d [m] of the reference posture at s [m] along ``axis`` from q₀'s
    tip, every ``step`` [m] up to ``depth``: the IK of the reference (orientation held) continued from q₀, the
    posture an arm tracking the reference exactly (no avoidance) passes through.

    Raises:
        IKError: a point of the reference is out of reach within the joint limits (the message names it).
    """
    s = np.linspace(0.0, depth, max(2, int(np.ceil(depth / step)) + 1))
    d = np.empty(s.size)
    q = pl.q0
    for i, si in enumerate(s):
        p = pl.tip + si * axis
        try:
            q = solve_ik(robot, p, q, rotation=pl.rotation, tol=_IK_TOL)
        except IKError as err:
            raise IKError(
                f"{scenario} cannot be placed on robot {robot.name!r}: the reference leaves the workspace at "
                f"{np.round(p, 3).tolist()} m ({si * 100:.3g} cm along the tool axis from the start tip, "
                f"orientation held, within the joint limits); choose another q0 or a smaller depth"
            ) from err
        d[i] = collisions.closest(q, kind="self").d
    return s, d


def _return_time(fraction: float, hold: float, travel: float) -> float:
    """The time [s] at which :class:`_OutAndBack` (``start=hold``, legs of ``travel``) is back at ``fraction`` of
    its way out (bisection on :func:`_septic`, to 1e-12 of a leg)."""
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if 1.0 - _septic(mid)[0] > fraction:
            lo = mid
        else:
            hi = mid
    return hold + travel * (1.0 + hi)


@register("panda_self_collision", family="spatial (Panda)",
          description="the hand is driven along its axis into its own shoulder and back; self-collision rows")
def panda_self_collision(robot=None, q0=None, controller=None, *, duration: float = 4.5, depth: float = 0.18,
                         travel: float = 1.5, hold: float = 0.5, safety_distance: float = 0.02,
                         settle: float = 0.5, avoid: bool = True, compare: bool = True) -> Scenario:
    """A reference that drives the hand into its own shoulder, then clears (issue 20, point 4; numbers ours).

    Start (Panda, :data:`SELF_COLLISION_Q0`): the elbow folded (q₄ = −2.35 rad), the hand level with the shoulder
    (tip at 0.2 m in front of the first joint's axis, 0.36 m high) and pointing horizontally back at it. After
    ``hold`` = 0.5 s at rest the tip moves along its tool axis (the axis the wrist approaches the tip along),
    orientation held, ``depth`` = 18 cm in ``travel`` = 1.5 s and back in 1.5 s (:class:`_OutAndBack`, the
    seventh-order law); free motion, no contact. Tracked exactly, that reference folds the arm (q₂ → −0.61 rad,
    q₄ → −2.90 rad) until the fingers are 32 mm deep in the shoulder's link (``panda_link2``; the distances are
    coal's between the URDF meshes' convex hulls, the self pairs of
    :class:`~hybrid_impedance.model.CollisionModel`: neither adjacent nor disabled by the SRDF).

    Controller: AHIC, a 6-D pose task (2 kg / 0.2 kg·m², ω = 25 rad/s, critically damped) over a posture level
    (q₀), with joint and torque limits and the safety rows of ``Limits(collisions=CollisionModel(robot),
    safety_distance=d_s)`` on every level (docs/theory.md §9.2). d_s = 2 cm, the library default (as in
    ``panda_box_obstacle``): the convex hulls already enclose the meshes, so d_s is only the reserve the rows keep.
    With avoidance the hand stops at d_s while the reference goes on (the task yields on its highest level), and
    follows the reference again once it has come back out.

    The reference clears when it is back, on its return, at the first point of its way out where the reference
    posture (the IK of the reference, orientation held, continued from q₀ every 2 mm) comes within d_s of itself:
    ``params["clear_time"]`` (2.64 s for the Panda).

    Criteria: the smallest self distance over the run ≥ d_s − 1 mm; |τ_i| ≤ τ_max,i; no NaN; from ``settle`` =
    0.5 s after the reference cleared (a 1 cm lag of the ω = 25 rad/s impedance has decayed to below 1 µm by then)
    tip position error ≤ 2 mm and orientation error ≤ 1°; no joint limit crossed. Reported: the largest tip error
    (while held off), the time from clearing until the error stays within 2 mm. Without avoidance (the comparison
    run, the same controller without the collision rows) the smallest self distance is negative: the fingers
    enter the shoulder.
    """
    from ..model import CollisionModel

    robot = _spatial_robot(robot, "panda_self_collision")
    if q0 is None:
        default = SELF_COLLISION_Q0.get(robot.name)
        if default is None or len(default) != robot.nq:
            raise InvalidParameter("q0", None, f"a start posture of robot {robot.name!r} with the hand pointing at "
                                   f"the arm itself (panda_self_collision has one for {sorted(SELF_COLLISION_Q0)})")
        q0 = np.array(default, dtype=float)
    if controller not in (None, "ahic") and isinstance(controller, str):
        raise InvalidParameter("controller", controller, "'ahic' for panda_self_collision (its collision rows "
                               "bound AHIC's q̈)")
    for key, value in (("depth", depth), ("travel", travel), ("safety_distance", safety_distance)):
        if not value > 0.0:
            raise InvalidParameter(key, value, "> 0")
    if not (hold >= 0.0 and settle >= 0.0):
        raise InvalidParameter("hold, settle", (hold, settle), ">= 0 s")
    pl = place(robot, q0, scenario="panda_self_collision")
    collisions = CollisionModel(robot)
    if "self" not in collisions.kinds:
        raise InvalidParameter("robot", robot.name, "an arm with self-collision pairs (its collision geometry has "
                               "none that are neither adjacent nor disabled by its SRDF)")
    axis = pl.rotation @ _approach_axis(robot)
    s, d_ref = _reference_clearance(robot, collisions, pl, axis, depth, step=0.002, scenario="panda_self_collision")
    below = np.flatnonzero(d_ref < safety_distance)
    if below.size == 0 or below[0] == 0:
        what = (f"a reference deep enough to bring the arm within d_s = {safety_distance * 1e3:g} mm of itself "
                f"(its closest self distance along this one is {d_ref.min() * 1e3:.1f} mm)") if below.size == 0 \
            else f"a start posture farther than d_s = {safety_distance * 1e3:g} mm from itself"
        raise InvalidParameter("depth" if below.size == 0 else "q0", depth if below.size == 0 else None, what)
    i = int(below[0])
    s_clear = float(s[i - 1] + (s[i] - s[i - 1]) * (d_ref[i - 1] - safety_distance) / (d_ref[i - 1] - d_ref[i]))
    t_clear = _return_time(s_clear / depth, hold, travel)
    recover = t_clear + settle
    if duration < recover + 0.25:
        raise InvalidParameter("duration", duration, f">= {recover + 0.25:.3g} s (the recovery window)")
    line = _OutAndBack(pl.tip, pl.tip + depth * axis, travel, start=hold)
    M = np.array([M_LIN, M_LIN, M_LIN, M_ROT, M_ROT, M_ROT])
    K, B = OMEGA**2 * M, 2.0 * OMEGA * M
    limits = Limits(joints=True, torques=True, collisions=collisions if avoid else None,
                    safety_distance=safety_distance)

    def main() -> HybridTask:
        return HybridTask(robot, kind="pose", trajectory=line, orientation=pl.rotation, mass=M, damping=B,
                          stiffness=K)

    options = _controller_factories(robot, exhic=None, main=main,
                                    levels=lambda: [[PostureTask(pl.q0, gain=20.0, damping=10.0)]], limits=limits)
    ctrl = _choose(controller, {"ahic": options["ahic"]}, "ahic", "panda_self_collision")
    params = {"q0": pl.q0, "controller": "ahic", "depth": depth, "travel": travel, "hold": hold,
              "safety_distance": safety_distance, "settle": settle, "avoid": avoid, "axis": axis,
              "reference_distance_min": float(d_ref.min()), "clear_depth": s_clear, "clear_time": t_clear,
              "recover_after": recover, "_trajectory": line, "_placement": pl, "_collisions": collisions}

    def distance(log: Log) -> float:
        return float(np.min(log.extras["clearance_self"]))  # the simulator's, at every logged step

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        series = spatial_series(log, sc)
        err = series["path_error"]
        late = steady(log, recover)
        finite = np.isfinite(log.q).all(axis=1) & np.isfinite(log.v).all(axis=1) & np.isfinite(log.tau).all(axis=1)
        ratio = np.abs(log.tau) / robot.tau_max
        it = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        off = np.flatnonzero((log.t >= t_clear) & ~(err <= RESUMED_ERROR))  # NaN counts as off
        resumed = t_clear if off.size == 0 else (float(log.t[off[-1] + 1]) if off[-1] + 1 < len(log) else np.inf)
        crit = [
            Criterion("self_distance_min", 1e3 * distance(log), 1e3 * (safety_distance - 1e-3), op=">=", unit="mm",
                      description="smallest distance between two links of the arm (coal, convex hulls) over the run"),
            Criterion("torque_peak_ratio", float(ratio.max()), 1.0 + 1e-9,
                      description=f"max |tau_i| / tau_max_i: {abs(log.tau[it]):.3g} Nm at joint {it[1] + 1}, "
                                  f"t = {log.t[it[0]]:.2f} s"),
            Criterion("non_finite_samples", float(np.sum(~finite)), 0.0, description="steps with NaN or inf"),
            Criterion("recovered_position_error", 1e3 * steady_max(err[late]), 1e3 * RESUMED_ERROR, unit="mm",
                      description=f"tip position error from t = {recover:.3g} s ({settle:g} s after the reference "
                                  "cleared)"),
            Criterion("recovered_orientation_error", float(np.rad2deg(steady_max(series["orientation_error"][late]))),
                      1.0, unit="deg", description=f"orientation error from t = {recover:.3g} s"),
            Criterion("recovery_time", resumed - t_clear, float("inf"), unit="s",
                      description=f"from the reference clearing (t = {t_clear:.3g} s) until the tip error stays "
                                  f"within {1e3 * RESUMED_ERROR:g} mm (reported)"),
            Criterion("held_off_error_peak", 1e3 * float(np.max(err)), float("inf"), unit="mm",
                      description="largest tip position error, the hand held off the shoulder (reported)"),
            *_limit_criteria(series)[:1],
        ]
        if "without" in others:
            crit.append(Criterion("self_distance_min_without", 1e3 * distance(others["without"]), 0.0, op="<",
                                  unit="mm", description="without avoidance the fingers enter the shoulder"))
        return crit

    comparisons = {}
    if avoid and compare:
        comparisons["without"] = lambda: panda_self_collision(
            robot=robot, q0=pl.q0, controller="ahic", duration=duration, depth=depth, travel=travel, hold=hold,
            safety_distance=safety_distance, settle=settle, avoid=False, compare=False)
    return Scenario(name="panda_self_collision", robot=robot, controller=ctrl, q0=pl.q0, duration=duration,
                    collisions=collisions, dt=1e-3, control_rate=500.0,
                    description=f"the hand {depth * 100:g} cm along its axis into its shoulder and back"
                                + ("" if avoid else " (no avoidance)"),
                    params=params, evaluate=evaluate, plot=_plot_self_collision, comparisons=comparisons)


def _plot(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_spatial, run_title

    sc = result.scenario
    series = spatial_series(result.log, sc)
    other = result.comparison_logs.get("without")
    clearance_without = None
    if "clearance" in series and other is not None:
        clearance_without = (other.t, spatial_series(other, sc)["clearance"])
    pl = sc.params["_placement"]
    plot_spatial(result.log, path, series=series, origin=pl.tip, axes=pl.axes,
                 clearance_without=clearance_without,
                 title=run_title(result.name, result.robot.name, result.passed))


def _plot_self_collision(result: ScenarioResult, path: Path) -> None:
    """``plot_spatial`` with the smallest self distance (and the run without avoidance) in its last panel."""
    from ..viz.plots import plot_spatial, run_title

    sc = result.scenario
    series = dict(spatial_series(result.log, sc))
    series["clearance"] = np.asarray(result.log.extras["clearance_self"])
    other = result.comparison_logs.get("without")
    without = None if other is None else (other.t, np.asarray(other.extras["clearance_self"]))
    pl = sc.params["_placement"]
    plot_spatial(result.log, path, series=series, origin=pl.tip, axes=pl.axes, clearance_without=without,
                 clearance_title="smallest self distance (coal)", safety_distance=sc.params["safety_distance"],
                 title=run_title(result.name, result.robot.name, result.passed))
