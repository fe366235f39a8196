"""Scenarios of Oh, Chung & Youm (ExHIC): compliant motion on a line, free motion → contact.

Arm: planar 3R, lengths 0.5 / 0.4 / 0.3 m, masses 2 / 1.5 / 1 kg, base (0, 0.5) m,
gravity −y; 500 Hz control, 1 kHz physics; gains of the source (docs/theory.md §4.5).
Where the source is not legible (initial posture, time laws' start, K_P,
hysteresis thresholds) the values are ours and stated in each docstring.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..controllers import ContactSwitch, ExHIC, ExHICGains
from ..errors import InvalidParameter
from ..model import RobotModel, planar_arm, solve_ik
from ..sim import Log, Plane, Sphere
from ..trajectories import Polyline
from .core import (
    Criterion,
    Scenario,
    ScenarioResult,
    as_q0,
    choose_controller,
    register,
    steady,
    steady_max,
    steady_rms,
)

__all__ = ["exhic_line", "exhic_transition", "seed001_arm"]


def seed001_arm() -> RobotModel:
    """The planar 3R arm of Oh, Chung & Youm's simulations."""
    return planar_arm(lengths=(0.5, 0.4, 0.3), masses=(2.0, 1.5, 1.0), base=(0.0, 0.5), name="seed001_3r")


def _robot(robot) -> RobotModel:
    if robot is None:
        return seed001_arm()
    if isinstance(robot, str):
        from ..model import load_robot

        robot = load_robot(robot)
    if not robot.planar:
        raise InvalidParameter("robot", robot.name, "a planar arm (the ExHIC line/transition scenarios are planar)")
    return robot


def _gains(fields: dict[str, Any]) -> ExHICGains:
    """:class:`ExHICGains` from a scenario's ``gains`` dict, or :class:`InvalidParameter` naming the fields it has."""
    from dataclasses import fields as dc_fields

    known = [f.name for f in dc_fields(ExHICGains)]
    unknown = sorted(set(fields) - set(known))
    if unknown:
        raise InvalidParameter("gains", unknown, f"ExHICGains fields, one of {known}")
    return ExHICGains(**fields)


@register("exhic_line", family="seed001 (ExHIC)",
          description="compliant motion along a stiff line y = 0 with 20 N (Oh et al. Fig. 3)")
def exhic_line(robot=None, q0=None, controller=None, *, kappa: float = 1.0, metric: str = "H",
               duration: float = 4.0, force: float = 20.0, stiffness: float = 2e5,
               gains: dict[str, Any] | None = None) -> Scenario:
    """Compliant motion on a flat stiff surface (Oh et al. §5.1, Fig. 3).

    Surface y = 0 (normal +y), K_s = 2·10⁵ N/m; the tip starts in contact with a
    5 N pre-load at (0.2, 0) m (posture ours: tip angle −80°); after 0.5 s (ours)
    it follows (0.2, 0) → (0.6, 0) m with a fifth-order law over 3 s while
    pushing 20 N; null motion: manipulability gradient, κ = 1.

    Criteria (steady after 0.5 s): |F_n − 20| ≤ 0.2 N, RMS ≤ 0.05 N; tangential
    error ≤ 0.1 mm; Λ_E off-diagonal blocks ≤ 1e-9 ‖Λ_E‖ at every step;
    manipulability at the end higher than with κ = 0.

    ``gains``: :class:`~hybrid_impedance.ExHICGains` fields that replace the defaults (e.g. ``{"K_F": 2.0}``).
    """
    robot = _robot(robot)
    preload = 5.0 / stiffness
    gain_args = {"kappa": kappa, **(gains or {})}
    wall = Plane(point=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), stiffness=stiffness, name="line")
    if q0 is None:
        q_guess = np.array([-0.2, -1.2, -1.0])
        theta = np.deg2rad(-80.0)
        q0 = solve_ik(robot, (0.2, -preload, 0.0), q_guess, rows=(0, 1),
                      rotation=np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                                         [0, 0, 1.0]]))
    q0 = as_q0(robot, q0, q0)
    path = Polyline([(0.2, 0.0), (0.6, 0.0)], [3.0], start=0.5)

    def make(kappa_: float = gain_args["kappa"], metric_: str = metric) -> ExHIC:
        return ExHIC(robot, trajectory=path, task="xy", surface=wall, force=force,
                     gains=_gains({**gain_args, "kappa": kappa_}), metric=metric_,
                     contact=ContactSwitch(mode="force"), diagnostics=True)

    ctrl = choose_controller(controller, {"exhic": make}, "exhic")
    params = {"kappa": kappa, "metric": metric, "force": force, "stiffness": stiffness, "preload": 5.0,
              **({"gains": dict(gains)} if gains else {})}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        st = steady(log, 0.5)
        fn = -log.force_true[:, 0, 1]
        ferr = np.abs(fn - force)[st]
        tang = np.abs(log.errors["tangential"])[st]
        coupling = log.extras.get("coupling", np.array([np.nan]))
        crit = [
            Criterion("force_error_max", steady_max(ferr), 0.2, unit="N", description="steady |F_n - 20|"),
            Criterion("force_error_rms", steady_rms(ferr), 0.05, unit="N", description="steady RMS"),
            Criterion("tangential_error_max", 1e3 * steady_max(tang), 0.1, unit="mm",
                      description="steady tangential path error"),
            Criterion("coupling_max", float(np.nanmax(coupling)) if coupling.size else np.nan, 1e-9,
                      description="max ‖off-diagonal Λ_E‖ / ‖Λ_E‖ over all steps"),
            # reported (no bound): what a study of the force loop's stability reads
            Criterion("force_swing_last", float(np.ptp(fn[log.t >= log.t[-1] - 0.5])) if fn.size else np.nan,
                      float("inf"), unit="N", description="peak-to-peak normal force over the last 0.5 s (reported)"),
            Criterion("contact_lost", float(np.mean(fn[st] <= 0.0)) if st.any() else np.nan, float("inf"),
                      description="share of the steady steps out of contact (reported)"),
        ]
        m_end = float(log.extras["manipulability"][-1])
        if "kappa0" in others:
            m0 = float(others["kappa0"].extras["manipulability"][-1])
            crit.append(Criterion("manipulability_gain", m_end - m0, 0.0, op=">",
                                  description=f"m(end) = {m_end:.4f} minus m(end) with κ = 0 = {m0:.4f}"))
        return crit

    comparisons = {}
    if kappa != 0.0:
        comparisons["kappa0"] = lambda: exhic_line(robot=robot, q0=q0, kappa=0.0, metric=metric,
                                                   duration=duration, force=force, stiffness=stiffness,
                                                   gains=gains)
    return Scenario(
        name="exhic_line", robot=robot, controller=ctrl, q0=q0, duration=duration, contacts=[wall],
        dt=1e-3, control_rate=500.0, description="ExHIC compliant motion on a line, 20 N",
        params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons,
    )


@register("exhic_transition", family="seed001 (ExHIC)",
          description="free motion -> impact on a stiff circle -> compliant motion (Oh et al. Fig. 4)")
def exhic_transition(robot=None, q0=None, controller=None, *, metric: str = "H", duration: float = 5.0,
                     force: float = 20.0, stiffness: float = 2e5, compare: bool = True,
                     gains: dict[str, Any] | None = None) -> Scenario:
    """Free motion → contact → compliant motion on a circle (Oh et al. §5.2, Fig. 4).

    Circle centre (0.8, 0) m, radius 0.3 m, K_s = 2·10⁵ N/m. Desired path (ours):
    (0.35, 0.35) → (0.55, 0.25) m over 2 s (free), then → (0.75, 0.2) m over 2.5 s,
    crossing into the circle; on contact the controller switches the surface
    normal to force control (hysteresis: on at 1 N, off after 0.25 s below 0.2 N)
    and follows the path's projection on the circle while pushing 20 N.
    Arbitrary initial posture (ours): tip at (0.35, 0.35) m with the last link at +30°.

    Criteria: one contact event; no loss of contact from 0.5 s after impact;
    normal-force error ≤ 1 N and tangential error ≤ 2 mm from 1 s after impact;
    peak impact force reported; the null-space velocity error is disturbed by the
    impact less than with W = I (ratio < 1).

    ``gains``: :class:`~hybrid_impedance.ExHICGains` fields that replace the defaults (as for ``exhic_line``), in
    the comparison run too.
    """
    robot = _robot(robot)
    circle = Sphere(center=(0.8, 0.0, 0.0), radius=0.3, stiffness=stiffness, name="circle")
    if q0 is None:
        theta = np.deg2rad(30.0)
        q0 = solve_ik(robot, (0.35, 0.35, 0.0), np.zeros(robot.nq), rows=(0, 1),
                      rotation=np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                                         [0, 0, 1.0]]))
    q0 = as_q0(robot, q0, q0)
    path = Polyline([(0.35, 0.35), (0.55, 0.25), (0.75, 0.2)], [2.0, 2.5])

    def make(metric_: str = metric) -> ExHIC:
        return ExHIC(robot, trajectory=path, task="xy", surface=circle, force=force, metric=metric_,
                     gains=_gains(gains or {}),
                     contact=ContactSwitch(mode="auto", on=1.0, off=0.2, dwell=0.25), diagnostics=False)

    ctrl = choose_controller(controller, {"exhic": make}, "exhic")
    params = {"metric": metric, "force": force, "stiffness": stiffness, **({"gains": dict(gains)} if gains else {})}

    def evaluate(log: Log, sc: Scenario, others: dict[str, Log]) -> list[Criterion]:
        info = transition_metrics(log, circle, force)
        crit = [
            Criterion("contact_events", info["events"], 1, op="==", description="switches to force control"),
            Criterion("contact_losses", info["losses"], 0, description="samples without contact from impact + 0.5 s"),
            Criterion("force_error_max", info["force_error"], 1.0, unit="N", description="from impact + 1 s"),
            Criterion("tangential_error_max", 1e3 * info["tangential"], 2.0, unit="mm",
                      description="from impact + 1 s"),
            Criterion("impact_force_peak", info["peak"], float("inf"), unit="N", description="reported"),
        ]
        if "metric_I" in others:
            other = transition_metrics(others["metric_I"], circle, force)
            ratio = info["null_disturbance"] / max(other["null_disturbance"], 1e-300)
            crit.append(Criterion("null_disturbance_ratio", ratio, 1.0, op="<",
                                  description=f"impact on ė_N with W = H ({info['null_disturbance']:.3g}) "
                                              f"over W = I ({other['null_disturbance']:.3g})"))
        return crit

    comparisons = {}
    if compare and metric == "H":
        comparisons["metric_I"] = lambda: exhic_transition(robot=robot, q0=q0, metric="I", duration=duration,
                                                           force=force, stiffness=stiffness, compare=False,
                                                           gains=gains)
    return Scenario(
        name="exhic_transition", robot=robot, controller=ctrl, q0=q0, duration=duration, contacts=[circle],
        dt=1e-3, control_rate=500.0, description="ExHIC free motion -> contact on a circle -> compliant motion",
        params=params, evaluate=evaluate, plot=_plot, comparisons=comparisons,
    )


def transition_metrics(log: Log, circle: Sphere, force: float) -> dict[str, float]:
    """Impact time, events, losses, steady errors and the null-space disturbance of a transition run."""
    fn = np.linalg.norm(log.force_true[:, 0], axis=1)
    touching = fn > 0
    if not touching.any():
        nan = float("nan")
        return {"impact": nan, "events": 0.0, "losses": nan, "force_error": nan, "tangential": nan,
                "peak": nan, "null_disturbance": nan}
    i0 = int(np.argmax(touching))
    t_imp = float(log.t[i0])
    mode = log.extras["mode"]
    events = float(np.sum(np.diff(np.concatenate([[0.0], mode])) > 0.5))
    after = log.t >= t_imp + 0.5
    late = log.t >= t_imp + 1.0
    window = (log.t >= t_imp) & (log.t <= t_imp + 0.3)
    eN = log.errors["null_velocity"].reshape(len(log), -1)
    before = eN[max(i0 - 1, 0)]
    return {
        "impact": t_imp,
        "events": events,
        "losses": float(np.sum(~touching[after])),
        "force_error": steady_max(np.abs(fn[late] - force)),
        "tangential": steady_max(np.abs(log.errors["tangential"][late])),
        "peak": float(fn.max()),
        "null_disturbance": float(np.max(np.linalg.norm(eN[window] - before, axis=1))),
    }


def _plot(result: ScenarioResult, path: Path) -> None:
    from ..viz.plots import plot_exhic, run_title

    plot_exhic(result.log, path, robot=result.robot, contacts=result.scenario.contacts,
               comparisons=result.comparison_logs, label=result.scenario.name,
               title=run_title(result.name, result.robot.name, result.passed))
