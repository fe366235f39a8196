"""Scenarios of Patel & Shadpey (AHIC family), on ``planar_3r`` (docs/theory.md §5; ``ahic_second_contact_slide``
on a planar 4R, :func:`slide_arm`).

Common set-up (ours where the source is not legible): wall y = 0 (normal +y)
through the tip's start point (1.5, 0) m, K_s = 10⁵ N/m, 1 kHz physics, 500 Hz
control; main task X = (x, y) with S_x = diag(1, 0): hold x, exert −100 N in y.
Main-task impedance M_x = 5 kg, B_x = diag(224, 1414) N·s/m, K_x = 2500 N/m:
critically damped in x (ω = 22 rad/s) and against the wall (ω = √(K_s/M) = 141 rad/s,
well inside the 500 Hz loop). Each scenario adds a self-motion "drift" (a
posture objective at the lowest level) that, without the additional task,
violates what the task protects — so every "without" run fails its criterion.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..controllers import AHIC
from ..errors import InvalidParameter
from ..model import RobotModel, planar_arm, solve_ik
from ..sim import ContactPoint, Log, Plane, Sphere
from ..tasks import (
    CompatibilityTask,
    ContactForceTask,
    HybridTask,
    JointLimitTask,
    ObstacleTask,
    PostureTask,
    Task,
)
from ..trajectories import Polyline
from .core import Criterion, Scenario, ScenarioResult, choose_controller, register, resolve_robot, steady, steady_max

__all__ = ["ahic_jla", "ahic_moca", "ahic_second_contact", "ahic_second_contact_slide", "ahic_soca", "ahic_tc",
           "main_task", "slide_arm", "start_posture"]

K_WALL = 1e5  # N/m
F_PUSH = 100.0  # N


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def start_posture(robot: RobotModel, tip_angle_deg: float, tip=(1.5, 0.0)) -> np.ndarray:
    """Posture with the tip at ``tip`` [m] and the last link at ``tip_angle_deg`` [deg]."""
    return solve_ik(robot, (tip[0], tip[1], 0.0), np.array([0.5, -1.0, -0.5]), rows=(0, 1),
                    rotation=_rz(np.deg2rad(tip_angle_deg)))


def main_task(robot: RobotModel) -> HybridTask:
    """Hold x, push −100 N along y (constraint frame = world)."""
    return HybridTask(robot, kind="xy", selection=(1.0, 0.0), force=(0.0, -F_PUSH), mass=5.0,
                      damping=(224.0, 1414.0), stiffness=(2500.0, 0.0))


def _wall(robot: RobotModel, q0: np.ndarray, points: tuple[int, ...] | None = None) -> Plane:
    y0 = robot.state(q0).tip_position[1]
    return Plane(point=(0.0, y0, 0.0), normal=(0.0, 1.0, 0.0), stiffness=K_WALL, name="wall", points=points)


def _main_criteria(log: Log, x_tol_mm: float, f_tol: float, after: float = 1.0) -> list[Criterion]:
    st = steady(log, after)
    x_err = np.abs(log.errors["main"][:, 0])[st]
    f_err = np.abs(-log.force_true[:, 0, 1] - F_PUSH)[st]
    return [
        Criterion("force_error_max", steady_max(f_err), f_tol, unit="N", description=f"steady after {after} s"),
        Criterion("x_error_max", 1e3 * steady_max(x_err), x_tol_mm, unit="mm", description=f"steady after {after} s"),
    ]


def _build(name: str, robot: RobotModel, q0: np.ndarray, controller, make: Callable[[bool], AHIC], *,
           duration: float, contacts, obstacles=(), contact_points=None, description: str,
           evaluate, params: dict, with_task: bool) -> Scenario:
    ctrl = choose_controller(controller, {"ahic": lambda: make(with_task), "ahic_without": lambda: make(False)},
                             "ahic")
    comparisons = {}
    if with_task:
        comparisons["without"] = lambda: _build(name, robot, q0, "ahic_without", make, duration=duration,
                                                contacts=contacts, obstacles=obstacles,
                                                contact_points=contact_points, description=description,
                                                evaluate=evaluate, params=params, with_task=False)
    return Scenario(name=name, robot=robot, controller=ctrl, q0=q0, duration=duration, contacts=list(contacts),
                    obstacles=list(obstacles), contact_points=contact_points, dt=1e-3, control_rate=500.0,
                    description=description, params={**params, "with_task": with_task}, evaluate=evaluate,
                    plot=_plot, comparisons=comparisons)


def _ahic(robot: RobotModel, levels: Sequence[Sequence[Task]]) -> AHIC:
    return AHIC(robot, main_task(robot), [list(lev) for lev in levels if lev])


@register("ahic_jla", family="seed000 (AHIC)",
          description="joint-limit avoidance q3 >= -80 deg (Patel & Shadpey Fig. 4.8)")
def ahic_jla(robot=None, q0=None, controller=None, *, duration: float = 2.0, with_task: bool = True) -> Scenario:
    """Joint-limit avoidance (Fig. 4.8): q₃ ≥ −80°.

    Start (ours): tip at (1.5, 0) m, last link at −60° (q₃ ≈ −31°); self-motion
    drift: a posture objective pulling q₃ to −120° (κ = 60, D₀ = 8 s⁻¹).
    JLA: activation margin 10°, pulling q₃ back to −70°.

    Criteria: with JLA min q₃ ≥ −80.5°; steady after 1 s force error ≤ 2 N,
    x error ≤ 1 mm. Without JLA: min q₃ < −80° (the comparison run).
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    limit = np.deg2rad(-80.0)
    drift_posture = np.array([q0[0], q0[1], np.deg2rad(-120.0)])

    def make(with_jla: bool) -> AHIC:
        jla = [JointLimitTask(robot, 2, lower=limit, margin=np.deg2rad(10.0), stiffness=400.0, damping=40.0)]
        return _ahic(robot, [jla if with_jla else [], [PostureTask(drift_posture, gain=60.0, damping=8.0)]])

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        crit = [Criterion("q3_min", float(np.rad2deg(log.q[:, 2].min())), -80.5, op=">=", unit="deg",
                          description="lowest q3 over the run")]
        crit += _main_criteria(log, 1.0, 2.0)
        if "without" in others:
            crit.append(Criterion("q3_min_without", float(np.rad2deg(others["without"].q[:, 2].min())), -80.0,
                                  op="<", unit="deg", description="without JLA q3 passes the limit"))
        return crit

    return _build("ahic_jla", robot, q0, controller, make, duration=duration, contacts=[_wall(robot, q0)],
                  description="AHIC with joint-limit avoidance", evaluate=evaluate,
                  params={"limit_deg": -80.0}, with_task=with_task)


def _plot(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_ahic, run_title

    sc = result.scenario
    plot_ahic(result.log, path, robot=result.robot, contacts=sc.contacts, obstacles=sc.obstacles,
              without=result.comparison_logs.get("without"),
              title=run_title(result.name, result.robot.name, result.passed))


def _lowest_joint(robot: RobotModel, log: Log) -> float:
    """Lowest y of the joint origins over the log [m] (planar arms; the wall is y = 0)."""
    ws = robot.create_workspace()
    frames = [seg.frame_a for seg in ObstacleTask(robot, Sphere(radius=1.0)).segments][1:]  # not the base
    return float(min(robot.state(q, workspace=ws).point(f).position[1] for q in log.q for f in frames))


def _clearance(robot: RobotModel, log: Log, obstacle: Sphere) -> np.ndarray:
    """(T,) smallest clearance between the arm's segments and the obstacle over the log [m]."""
    task = ObstacleTask(robot, obstacle)
    ws = robot.create_workspace()
    return np.array([task.clearances(robot.state(q, workspace=ws), t).min() for t, q in zip(log.t, log.q, strict=True)])


def _obstacle_scenario(name: str, robot, q0, controller, *, obstacle: Sphere, drift: np.ndarray, duration: float,
                       with_task: bool, description: str, x_tol_mm: float = 2.0, f_tol: float = 3.0,
                       via: str = "segments") -> Scenario:
    if via not in ("segments", "coal"):
        raise InvalidParameter("via", via, "'segments' (ObstacleTask) or 'coal' (CollisionTask)")

    def make(with_avoid: bool) -> AHIC:
        if via == "coal":  # the same task through coal: the links as segments (capsules of radius 0)
            from ..model import CollisionModel, Obstacle
            from ..tasks import CollisionTask

            try:
                import coal
            except ImportError:  # pragma: no cover
                import hppfcl as coal  # type: ignore[no-redef]
            c0, vel = np.asarray(obstacle.center, dtype=float), np.asarray(obstacle.velocity, dtype=float)
            ball = Obstacle(obstacle.name or "obstacle", coal.Sphere(obstacle.radius),
                            lambda t: (pin.SE3(np.eye(3), c0 + vel * t), np.concatenate([vel, np.zeros(3)])))
            cm = CollisionModel.capsules(robot, 0.0, [ball], self_collision=False)
            avoid = [CollisionTask(cm, influence=0.1, stiffness=400.0, damping=40.0, closest=True,
                                   name=f"obstacle_{obstacle.name or 'sphere'}")]
        else:
            avoid = [ObstacleTask(robot, obstacle, influence=0.1, stiffness=400.0, damping=40.0)]
        return _ahic(robot, [avoid if with_avoid else [], [PostureTask(drift, gain=60.0, damping=8.0)]])

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        crit = [Criterion("clearance_min", 1e3 * float(_clearance(robot, log, obstacle).min()), 0.0, op=">=",
                          unit="mm", description="closest approach of any link segment")]
        crit += _main_criteria(log, x_tol_mm, f_tol)
        if "without" in others:
            crit.append(Criterion("clearance_min_without", 1e3 * float(_clearance(robot, others["without"],
                                                                                   obstacle).min()), 0.0, op="<",
                                  unit="mm", description="without avoidance the arm enters the obstacle"))
        return crit

    return _build(name, robot, q0, controller, make, duration=duration, contacts=[_wall(robot, q0)],
                  obstacles=[obstacle], description=description, evaluate=evaluate,
                  params={"center": obstacle.center, "radius": obstacle.radius, "velocity": obstacle.velocity},
                  with_task=with_task)


@register("ahic_soca", family="seed000 (AHIC)", description="static obstacle avoidance (Patel & Shadpey Fig. 4.9)")
def ahic_soca(robot=None, q0=None, controller=None, *, duration: float = 2.0, with_task: bool = True,
              via: str = "segments") -> Scenario:
    """Static circular obstacle near the links (Fig. 4.9).

    Start (ours): tip at (1.5, 0) m, last link at −60°; a posture drift (q₃ → −120°)
    swings link 2 into a circle of radius 0.08 m at (1.30, 0.60) m. SOCA: influence
    0.1 m. Criteria: clearance ≥ 0 with SOCA; steady x error ≤ 2 mm, force error ≤ 3 N;
    without SOCA the arm enters the circle. ``via="coal"``: the same avoidance with coal's distances
    (``CollisionTask`` on the links as segments).
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    ob = Sphere(center=(1.30, 0.60, 0.0), radius=0.08, name="obstacle")
    return _obstacle_scenario("ahic_soca", robot, q0, controller, obstacle=ob,
                              drift=np.array([q0[0], q0[1], np.deg2rad(-120.0)]), duration=duration,
                              with_task=with_task, description="AHIC with static obstacle avoidance", via=via)


@register("ahic_moca", family="seed000 (AHIC)", description="moving obstacle avoidance (Patel & Shadpey Fig. 4.10)")
def ahic_moca(robot=None, q0=None, controller=None, *, duration: float = 2.0, with_task: bool = True,
              via: str = "segments") -> Scenario:
    """A circle moving across the arm (Fig. 4.10).

    Start (ours): tip at (1.5, 0) m, last link at −60°; posture drift holds the start
    posture; a circle of radius 0.08 m starts at (0.55, 1.1) m and moves at
    (0, −0.3) m/s down through link 1. MOCA: influence 0.1 m, the obstacle's velocity
    in ż and the drift. Criteria as SOCA; ``via="coal"`` as SOCA's.
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    ob = Sphere(center=(0.55, 1.1, 0.0), radius=0.08, velocity=(0.0, -0.3, 0.0), name="moving")
    return _obstacle_scenario("ahic_moca", robot, q0, controller, obstacle=ob, drift=q0.copy(), duration=duration,
                              with_task=with_task, description="AHIC with moving obstacle avoidance", via=via)


@register("ahic_tc", family="seed000 (AHIC)",
          description="task compatibility along the force (Patel & Shadpey Fig. 4.11)")
def ahic_tc(robot=None, q0=None, controller=None, *, duration: float = 4.0, with_task: bool = True) -> Scenario:
    """Task compatibility (Fig. 4.11): maximise β = (uᵀJJᵀu)^(−1/2) along u = −y.

    Start (ours): tip at (1.5, 0) m, last link at −45°, near the posture of least β
    on the elbow-up branch; TC as the lowest level, κ = 400, D₀ = 10 s⁻¹. Criteria:
    torque norm at the end ≥ 20 % below the start; force error ≤ 2 N after 1 s; β
    non-decreasing after 1 s (to 1e-6 relative per step); every joint stays above
    the surface (the links do not cross the wall).
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -45.0) if q0 is None else robot.check_configuration(q0, "q0")
    u = np.array([0.0, -1.0, 0.0])

    def make(with_tc: bool) -> AHIC:
        lowest = CompatibilityTask(u, gain=400.0, damping=10.0) if with_tc else PostureTask(q0, gain=60.0,
                                                                                            damping=10.0)
        return _ahic(robot, [[lowest]])

    def reduction(log: Log) -> tuple[float, float]:
        tau_n = np.linalg.norm(log.tau, axis=1)
        start = float(np.median(tau_n[(log.t > 0.2) & (log.t < 0.3)]))  # after the contact transient
        return 1.0 - float(tau_n[-1]) / start, start

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        st = steady(log, 1.0)
        red, start = reduction(log)
        ws = robot.create_workspace()
        beta = np.array([robot.state(q, workspace=ws).force_transmission_ratio(u) for q in log.q])
        drops = np.diff(beta[st]) / beta[st][1:]
        crit = [
            Criterion("torque_reduction", red, 0.2, op=">=",
                      description=f"1 - |tau(end)| / |tau(start)| (start {start:.1f} Nm)"),
            Criterion("beta_drop_max", float(-drops.min()) if drops.size else np.nan, 1e-6,
                      description="largest relative decrease of β per step after 1 s"),
            Criterion("joint_height_min", 1e3 * _lowest_joint(robot, log), 0.0, op=">=", unit="mm",
                      description="lowest joint above the wall y = 0"),
        ]
        crit += _main_criteria(log, 2.0, 2.0)
        if "without" in others:
            crit.append(Criterion("torque_reduction_without", reduction(others["without"])[0], 0.2, op="<",
                                  description="with a posture objective instead of TC the torque stays"))
        return crit

    return _build("ahic_tc", robot, q0, controller, make, duration=duration, contacts=[_wall(robot, q0)],
                  description="AHIC with task compatibility", evaluate=evaluate, params={"direction": u},
                  with_task=with_task)


@register("ahic_second_contact", family="seed000 (AHIC)",
          description="joint 3 pushes +100 N on a second surface (Patel & Shadpey Figs. 4.12-4.13)")
def ahic_second_contact(robot=None, q0=None, controller=None, *, duration: float = 2.0,
                        with_task: bool = True) -> Scenario:
    """A force-controlled additional task (Figs. 4.12–4.13).

    Start (ours): tip at (1.5, 0) m, last link at −60°. The point Z at joint 3 (frame
    ``link3``) starts 2 cm from a second wall x = x_Z + 0.02 (normal −x, K_s = 10⁵ N/m)
    and pushes +100 N on it (M_z = 5 kg, B_z = 1000 N·s/m, so it approaches at ≤ 0.1 m/s)
    while the tip holds x and −100 N. Criteria (after 1 s): both force errors ≤ 3 N,
    tip x error ≤ 2 mm; Z reaches the wall at ≤ 0.15 m/s.
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    frame = "link3" if "link3" in robot.frame_names else robot.frame_names[-3]
    z0 = robot.state(q0).point(frame).position
    second = Plane(point=(z0[0] + 0.02, z0[1], 0.0), normal=(-1.0, 0.0, 0.0), stiffness=K_WALL, name="second",
                   points=(1,))
    points = [ContactPoint(), ContactPoint(frame, name="Z")]

    def make(with_z: bool) -> AHIC:
        push = [ContactForceTask(robot, second, frame=frame, force=F_PUSH, mass=5.0, damping=1000.0, sensor_index=1)]
        return _ahic(robot, [push if with_z else [], [PostureTask(q0, gain=10.0, damping=5.0)]])

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        st = steady(log, 1.0)
        fz = -(log.force_true[:, 1] @ second.normal)
        touching = fz > 0
        i0 = int(np.argmax(touching)) if touching.any() else None
        ws = robot.create_workspace()
        speed = np.nan
        if i0 is not None:
            pk = robot.state(log.q[i0], log.v[i0], workspace=ws).point(frame)
            speed = float(-(second.normal @ pk.velocity))
        crit = [Criterion("z_force_error_max", steady_max(np.abs(fz[st] - F_PUSH)), 3.0, unit="N",
                          description="second contact, steady after 1 s"),
                Criterion("z_start_gap", 1e3 * float(second.distance(z0)), 0.0, op=">", unit="mm",
                          description="Z starts off the second surface"),
                Criterion("z_impact_speed", speed, 0.15, unit="m/s", description="approach speed at first contact")]
        crit += _main_criteria(log, 2.0, 3.0)
        if "without" in others:
            o = others["without"]
            fz_o = -(o.force_true[:, 1] @ second.normal)
            crit.append(Criterion("z_force_error_max_without", steady_max(np.abs(fz_o[steady(o, 1.0)] - F_PUSH)),
                                  3.0, op=">", unit="N", description="without the task Z never pushes"))
        return crit

    wall = _wall(robot, q0, points=(0,))
    return _build("ahic_second_contact", robot, q0, controller, make, duration=duration, contacts=[wall, second],
                  contact_points=points, description="AHIC with a force-controlled second contact",
                  evaluate=evaluate, params={"force": F_PUSH}, with_task=with_task)


F_SLIDE_PUSH = 50.0  # N
SLIDE = 0.05  # m


def slide_arm() -> RobotModel:
    """The planar 4R arm of ``ahic_second_contact_slide``: ``planar_3r``'s first two links (1.0 / 0.7 m,
    5 / 3.5 kg), then two links of 0.3 m (1.5 / 1.0 kg), gravity −y."""
    return planar_arm(lengths=(1.0, 0.7, 0.3, 0.3), masses=(5.0, 3.5, 1.5, 1.0), name="planar_4r")


def _two_link_ik(target: np.ndarray, base: np.ndarray, l1: float, l2: float) -> tuple[float, float]:
    """(θ₁, θ₂) [rad] of a planar two-link chain from ``base`` reaching ``target`` (x, y) [m], elbow up (θ₂ < 0)."""
    d = np.asarray(target[:2], dtype=float) - np.asarray(base[:2], dtype=float)
    c2 = (d @ d - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not -1.0 < c2 < 1.0:
        raise InvalidParameter("target", target[:2].tolist(), f"a point within reach of links {l1} and {l2} m")
    th2 = -float(np.arccos(c2))
    return float(np.arctan2(d[1], d[0]) - np.arctan2(l2 * np.sin(th2), l1 + l2 * np.cos(th2))), th2


@register("ahic_second_contact_slide", family="seed000 (AHIC)",
          description="joint 3 pushes 50 N on a second wall while sliding 5 cm along it (S_z = diag(0, 1))")
def ahic_second_contact_slide(robot=None, q0=None, controller=None, *, duration: float = 2.0,
                              with_task: bool = True) -> Scenario:
    """A second contact with motion: the additional task's selection S_z (§5.5, Patel & Shadpey §4.3.2).

    Arm (ours): a planar 4R (:func:`slide_arm`). The main task takes two of its joints' freedom (tip x held,
    −100 N in y) and the second contact two more (a force and a position row), so a 3R arm has too few
    (its second task would lose a row to the main task) and the main task is kept as in the other seed000
    scenarios; nothing is left for the posture objective at the lowest level. Start (ours): tip at
    (1.5, 0) m on the wall y = 0, the point Z at joint 3 (frame ``link3``) at (1.25, 0.35) m, elbow up,
    1 cm from a second wall x = x_Z + 0.01 (normal −x, K_s = 10⁵ N/m).

    The task's constraint frame: a₀ = −x (the second wall's normal, force-controlled: push 50 N),
    a₁ = +y (along the wall, position-controlled), S_z = diag(0, 1); M_z = 5 kg, B_z = 1000 N·s/m
    (ζ = 0.71 against the wall, approach ≤ 0.05 m/s), K_z = 5·10⁴ N/m (critically damped). Z holds its
    height until 0.5 s, then slides +5 cm along the wall with a fifth-order law over 1 s.

    Criteria: second-contact force error ≤ 2 N after 0.5 s (once Z has reached the wall: the whole slide);
    slide error |y_Z − y_d(t)| ≤ 2 mm over the run; tip force error ≤ 3 N and x error ≤ 2 mm after 0.5 s;
    Z starts off the wall. Without the selection (``with_task=False``: the one-row task of
    ``ahic_second_contact``, force along the normal only) Z pushes but does not slide (slide error > 2 mm).
    """
    robot = slide_arm() if robot is None else resolve_robot(robot, "planar_3r")
    if not robot.planar or robot.nv < 4:
        raise InvalidParameter("robot", robot.name, "a planar arm of at least 4 joints (the main task takes two, "
                                                    "the sliding contact two more)")
    frame = "link3" if "link3" in robot.frame_names else robot.frame_names[-3]
    if q0 is None:
        if robot.nv != 4:
            raise InvalidParameter("q0", None, f"a start posture for {robot.name!r} (the default is the 4R arm's)")
        lengths = [float(np.linalg.norm(robot.model.jointPlacements[j].translation)) for j in (2, 3, 4)]
        l4 = float(np.linalg.norm(robot.model.frames[robot.tip_id].placement.translation))
        z_p, tip = np.array([1.25, 0.35]), np.array([1.5, 0.0])
        a1, a2 = _two_link_ik(z_p, np.zeros(2), lengths[0], lengths[1])
        a3, a4 = _two_link_ik(tip, z_p, lengths[2], l4)
        q0 = np.array([a1, a2, a3 - a1 - a2, a4])
    q0 = robot.check_configuration(q0, "q0")
    z0 = robot.state(q0).point(frame).position
    second = Plane(point=(z0[0] + 0.01, z0[1], 0.0), normal=(-1.0, 0.0, 0.0), stiffness=K_WALL, name="second",
                   points=(1,))
    R = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # world ← (normal, along, −z)
    slide = Polyline([z0, z0 + np.array([0.0, SLIDE, 0.0])], [1.0], start=0.5)
    points = [ContactPoint(), ContactPoint(frame, name="Z")]

    def make(with_selection: bool) -> AHIC:
        if with_selection:
            push = ContactForceTask(robot, second, frame=frame, force=F_SLIDE_PUSH, selection=(0.0, 1.0),
                                    frame_rotation=R, trajectory=slide, mass=5.0, damping=1000.0,
                                    stiffness=5e4, sensor_index=1)
        else:
            push = ContactForceTask(robot, second, frame=frame, force=F_SLIDE_PUSH, mass=5.0, damping=1000.0,
                                    sensor_index=1)
        return _ahic(robot, [[push], [PostureTask(q0, gain=10.0, damping=5.0)]])

    def slide_error(log: Log) -> np.ndarray:
        ws = robot.create_workspace()
        y = np.array([robot.state(q, workspace=ws).point(frame).position[1] for q in log.q])
        return np.abs(y - np.array([slide(t)[0][1] for t in log.t]))

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        st = steady(log, 0.5)
        fz = -(log.force_true[:, 1] @ second.normal)
        crit = [Criterion("z_force_error_max", steady_max(np.abs(fz[st] - F_SLIDE_PUSH)), 2.0, unit="N",
                          description="second contact, after 0.5 s (during the slide)"),
                Criterion("slide_error_max", 1e3 * steady_max(slide_error(log)), 2.0, unit="mm",
                          description="|y_Z - y_d(t)| along the second wall, over the run"),
                Criterion("slide_reached", 1e3 * float(robot.state(log.q[-1]).point(frame).position[1] - z0[1]),
                          1e3 * SLIDE - 2.0, op=">=", unit="mm", description="Z's travel along the wall at the end"),
                Criterion("z_start_gap", 1e3 * float(second.distance(z0)), 0.0, op=">", unit="mm",
                          description="Z starts off the second surface")]
        crit += _main_criteria(log, 2.0, 3.0, after=0.5)
        if "without" in others:
            crit.append(Criterion("slide_error_max_without", 1e3 * steady_max(slide_error(others["without"])), 2.0,
                                  op=">", unit="mm", description="the one-row task (no selection): Z does not slide"))
        return crit

    wall = _wall(robot, q0, points=(0,))
    return _build("ahic_second_contact_slide", robot, q0, controller, make, duration=duration,
                  contacts=[wall, second], contact_points=points,
                  description="AHIC with a second contact that pushes and slides", evaluate=evaluate,
                  params={"force": F_SLIDE_PUSH, "slide": SLIDE}, with_task=with_task)


def null_space_speed(robot: RobotModel, log: Log, rows: tuple[int, ...] = (0, 1)) -> np.ndarray:
    r"""(T,) ‖(I − J⁺_H J) q̇‖ [rad/s]: the self-motion part of the joint velocity (docs/theory.md §1)."""
    ws = robot.create_workspace()
    out = np.empty(len(log))
    for i, (q, v) in enumerate(zip(log.q, log.v, strict=True)):
        st = robot.state(q, workspace=ws)
        J = st.tip_jacobian[list(rows)]
        HiJt = np.linalg.solve(st.H, J.T)
        out[i] = np.linalg.norm(v - HiJt @ np.linalg.solve(J @ HiJt, J @ v))
    return out


@register("ahic_self_motion", family="seed000 (AHIC)",
          description="self-motion after a moving obstacle passes: stabilised vs plain AHIC (Figs. 4.15-4.16)")
def ahic_self_motion(robot=None, q0=None, controller=None, *, duration: float = 4.0,
                     stabilised: bool = True) -> Scenario:
    """Self-motion stabilisation (Figs. 4.15–4.16).

    Start (ours): tip at (1.5, 0) m, last link at −60°, main task as the others. A
    circle of radius 0.1 m moves at 0.6 m/s along y = 0.92 m from x = −0.3 m, pushing
    the elbow down as it passes (MOCA, influence 0.1 m), then clears. No posture
    task: nothing but the controller damps the self-motion. K_D = 30 s⁻¹ · H(q)
    (dynamically consistent damping), Λ = 20 s⁻¹ (ours).

    Criteria: after the obstacle clears (its task last active at t_c), the
    null-space joint speed ‖(I − J⁺_H J) q̇‖ stays below 1e-3 rad/s from t_c + 0.5 s
    with stabilisation; with plain computed-torque AHIC it is ≥ 10× larger over
    the same window.
    """
    from ..controllers import AHICSelfMotion

    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    ob = Sphere(center=(-0.3, 0.92, 0.0), radius=0.1, velocity=(0.6, 0.0, 0.0), name="passing")

    def avoid() -> list[Task]:
        return [ObstacleTask(robot, ob, influence=0.1, stiffness=400.0, damping=40.0)]

    def make_stabilised() -> AHIC:
        return AHICSelfMotion(robot, main_task(robot), [avoid()], K_D=("H", 30.0), reference_gain=20.0)

    def make_plain() -> AHIC:
        return _ahic(robot, [avoid()])

    ctrl = choose_controller(controller, {"ahic_self_motion": make_stabilised, "ahic": make_plain},
                             "ahic_self_motion" if stabilised else "ahic")

    def window(log: Log) -> tuple[float, np.ndarray]:
        active = log.errors[f"active:{avoid()[0].name}"] > 0.5
        t_c = float(log.t[np.flatnonzero(active)[-1]]) if active.any() else 0.0
        return t_c, log.t >= t_c + 0.5

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        t_c, w = window(log)
        speed = null_space_speed(robot, log)
        crit = [Criterion("null_speed_after", steady_max(speed[w]), 1e-3, unit="rad/s",
                          description=f"max self-motion speed from t_c + 0.5 s (t_c = {t_c:.2f} s)"),
                Criterion("clearance_min", 1e3 * float(_clearance(robot, log, ob).min()), 0.0, op=">=", unit="mm",
                          description="closest approach while avoiding")]
        if "plain" in others:
            plain = others["plain"]
            w2 = plain.t >= t_c + 0.5
            ratio = steady_max(null_space_speed(robot, plain)[w2]) / max(steady_max(speed[w]), 1e-300)
            crit.append(Criterion("plain_over_stabilised", ratio, 10.0, op=">=",
                                  description="plain AHIC's self-motion speed over the stabilised one, same window"))
        crit += _main_criteria(log, 2.0, 3.0, after=t_c + 0.5)
        return crit

    comparisons = {}
    if stabilised and not isinstance(controller, str | AHIC):
        comparisons["plain"] = lambda: ahic_self_motion(robot=robot, q0=q0, duration=duration, stabilised=False)
    return Scenario(name="ahic_self_motion", robot=robot, controller=ctrl, q0=q0, duration=duration,
                    contacts=[_wall(robot, q0)], obstacles=[ob], dt=1e-3, control_rate=500.0,
                    description="AHIC with self-motion stabilisation after a passing obstacle",
                    params={"stabilised": stabilised}, evaluate=evaluate, plot=_plot_self_motion,
                    comparisons=comparisons)


def _plot_self_motion(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_self_motion, run_title

    plot_self_motion(result.log, path, null_space_speed(result.robot, result.log),
                     {k: null_space_speed(result.robot, v) for k, v in result.comparison_logs.items()},
                     comparisons=result.comparison_logs, label=result.name,
                     title=run_title(result.name, result.robot.name, result.passed))


@register("ahic_adaptive", family="seed000 (AHIC)",
          description="adaptive AHIC with every link mass and inertia 30 % off (Patel & Shadpey §4.3.4)")
def ahic_adaptive(robot=None, q0=None, controller=None, *, duration: float = 8.0, adaptive: bool = True,
                  model_error: float = 1.3, noise: float = 0.0, gamma: float = 10.0, sigma: float = 0.0) -> Scenario:
    """Adaptive AHIC (§4.3.4): the controller's model has every link mass and inertia × 1.3.

    Start (ours): tip at (1.5, 0) m, last link at −60°; the main task tracks
    x_d = 1.5 + 0.05 sin(πt) m along the wall while pushing −100 N. Both runs use
    K_D = 30 s⁻¹ · H(q), Λ = 20 s⁻¹; the adaptive one Γ = 10 · diag(a₀² + 10⁻²).
    ``noise`` adds force-sensor noise (σ [N]).

    Criteria: over the last second, x-tracking and force errors (RMS) ≤ 1/5 of the
    non-adaptive controller's with the same wrong model; estimates bounded and
    physically consistent (every pseudo-inertia positive definite, masses > 0).
    """
    from ..controllers import AdaptiveAHIC, AHICSelfMotion
    from ..sim import ForceSensor
    from ..trajectories import Trajectory

    robot = resolve_robot(robot, "planar_3r")
    q0 = start_posture(robot, -60.0) if q0 is None else robot.check_configuration(q0, "q0")
    wrong = robot.with_scaled_inertia(model_error, name=f"{robot.name}_x{model_error:g}")
    x0 = robot.state(q0).tip_position

    class Sway(Trajectory):
        def __call__(self, t: float):
            w = np.pi
            p = x0 + np.array([0.05 * np.sin(w * t), 0.0, 0.0])
            return p, np.array([0.05 * w * np.cos(w * t), 0.0, 0.0]), np.array([-0.05 * w * w * np.sin(w * t), 0, 0])

    def main() -> HybridTask:
        task = main_task(wrong)
        task.trajectory = Sway()
        task.reset()
        return task

    def make_adaptive() -> AHIC:
        return AdaptiveAHIC(wrong, main(), K_D=("H", 30.0), reference_gain=20.0, gamma=gamma, sigma=sigma)

    def make_fixed() -> AHIC:
        return AHICSelfMotion(wrong, main(), K_D=("H", 30.0), reference_gain=20.0)

    ctrl = choose_controller(controller, {"adaptive": make_adaptive, "ahic_self_motion": make_fixed},
                             "adaptive" if adaptive else "ahic_self_motion")
    sensor = ForceSensor(noise_std=noise, seed=7) if noise else None

    def last_second(log: Log) -> tuple[float, float]:
        w = log.t >= log.t[-1] - 1.0
        ex = log.errors["main"][w, 0]
        ef = -log.force_true[w, 0, 1] - F_PUSH
        return float(np.sqrt(np.mean(ex**2))), float(np.sqrt(np.mean(ef**2)))

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        ex, ef = last_second(log)
        crit = [Criterion("x_error_rms_last", 1e3 * ex, float("inf"), unit="mm", description="reported"),
                Criterion("force_error_rms_last", ef, float("inf"), unit="N", description="reported")]
        if "a_hat" in log.extras:
            a_hat = log.extras["a_hat"]
            from ..controllers import project_consistent

            nb = robot.dynamic_parameters().size
            consistent = max(float(np.abs(project_consistent(a[:nb], eps=0.0) - a[:nb]).max()) for a in a_hat)
            crit += [
                Criterion("estimate_norm_max", float(np.linalg.norm(a_hat, axis=1).max()), float("inf"),
                          description="max ‖â‖ (reported)"),
                Criterion("mass_min", float(log.extras["masses"].min()), 0.0, op=">", unit="kg",
                          description="smallest estimated link mass"),
                Criterion("inconsistency", consistent, 1e-9, description="largest correction by the projection"),
            ]
        if "fixed" in others and not noise:  # with a noisy sensor only boundedness is asked
            fx, ff = last_second(others["fixed"])
            crit += [Criterion("x_error_ratio", ex / max(fx, 1e-300), 0.2,
                               description=f"adaptive / non-adaptive x RMS (non-adaptive {1e3 * fx:.3f} mm)"),
                     Criterion("force_error_ratio", ef / max(ff, 1e-300), 0.2,
                               description=f"adaptive / non-adaptive force RMS (non-adaptive {ff:.3f} N)")]
        return crit

    comparisons = {}
    if adaptive and not isinstance(controller, str | AHIC):
        comparisons["fixed"] = lambda: ahic_adaptive(robot=robot, q0=q0, duration=duration, adaptive=False,
                                                     model_error=model_error, noise=noise)
    return Scenario(name="ahic_adaptive", robot=robot, controller=ctrl, q0=q0, duration=duration,
                    contacts=[_wall(robot, q0)], dt=1e-3, control_rate=500.0, sensor=sensor,
                    description="adaptive AHIC with a 30 % wrong model",
                    params={"model_error": model_error, "noise": noise, "gamma": gamma, "sigma": sigma},
                    evaluate=evaluate, plot=_plot_adaptive, comparisons=comparisons)


def _plot_adaptive(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_adaptive, run_title

    plot_adaptive(result.log, path, robot=result.robot, fixed=result.comparison_logs.get("fixed"),
                  title=run_title(result.name, result.robot.name, result.passed))
