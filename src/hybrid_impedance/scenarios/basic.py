"""Foundation scenario: a static push under gravity compensation plus a force feed-forward.

Runs on any arm: the wall is placed just under the tip at the start posture
(normal −gravity, 1 mm pre-load), so ``--robot NAME`` works for every arm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..controllers import GravityCompensation
from ..sim import Log, Plane
from .core import (
    Criterion,
    Scenario,
    ScenarioResult,
    as_q0,
    choose_controller,
    register,
    resolve_robot,
    steady,
    steady_max,
)

__all__ = ["static_push"]

_Q0 = {"planar_3r": np.deg2rad([60.0, -90.0, -30.0]), "panda": np.array([0.0, 0.3, 0.0, -2.2, 0.0, 2.5, 0.785])}


@register("static_push", family="foundation",
          description="tip pressed on a wall by tau = g + J^T F_cmd - D qdot; settles to F_cmd")
def static_push(robot=None, q0=None, controller=None, *, force: float = 20.0, stiffness: float = 2e5,
                duration: float = 3.0, damping: float = 5.0) -> Scenario:
    """Static push (ours): wall stiffness 2·10⁵ N/m, 1 mm pre-load, F_cmd = 20 N into the wall.

    Criteria (steady after 2 s): |F_n − F_cmd| ≤ 1 % of F_cmd; the wall never pulls (F·n ≤ 0).
    """
    robot = resolve_robot(robot, "planar_3r")
    q0 = as_q0(robot, q0, _Q0.get(robot.name, robot.neutral()))
    up = -robot.model.gravity.linear / np.linalg.norm(robot.model.gravity.linear)
    tip = robot.state(q0).tip_position
    wall = Plane(point=tip + 0.001 * up, normal=up, stiffness=stiffness, name="wall")
    ctrl = choose_controller(
        controller, {"gravity": lambda: GravityCompensation(robot, force=-force * up, damping=damping)}, "gravity"
    )
    params = {"force": force, "stiffness": stiffness, "damping": damping, "normal": up}

    def evaluate(log: Log, sc: Scenario, _others) -> list[Criterion]:
        fn = -(log.force_true[:, 0] @ up)  # normal force the robot applies [N], >= 0
        st = steady(log, 2.0)
        err = np.abs(fn[st] - force)
        return [
            Criterion("force_error_max", steady_max(err), 0.01 * force, unit="N",
                      description="steady |F_n - F_cmd| after 2 s"),
            Criterion("wall_pull_max", float((log.force_true[:, 0] @ up).max()), 0.0, unit="N",
                      description="F·n over the run (>0 would mean the wall pulls)"),
        ]

    return Scenario(
        name="static_push", robot=robot, controller=ctrl, q0=q0, duration=duration, contacts=[wall],
        dt=1e-3, control_rate=500.0, description="gravity compensation + force feed-forward against a wall",
        params=params, evaluate=evaluate, plot=_plot,
    )


def _plot(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_overview, run_title

    plot_overview(result.log, path, title=run_title(result.name, result.robot.name, result.passed))
