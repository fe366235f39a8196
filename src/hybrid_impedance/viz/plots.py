"""Matplotlib figures of runs (Agg backend; nothing is shown on screen).

Every function draws only what it is given (a :class:`~hybrid_impedance.sim.Log`,
the robot, surfaces, series arrays); the caller (a scenario's ``plot``
callback, the CLI, a notebook) picks and computes them, so this module
imports nothing from a higher layer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..model import RobotModel
    from ..sim import Log, Surface

__all__ = [
    "figure",
    "plot_adaptive",
    "plot_ahic",
    "plot_exhic",
    "plot_overview",
    "plot_self_motion",
    "plot_spatial",
    "run_title",
    "save",
]


def figure(rows: int, cols: int, *, size: tuple[float, float] | None = None):
    """A new figure and axes grid on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=size or (4.2 * cols, 2.8 * rows), squeeze=False)
    return fig, axes


def save(fig, path: str | Path) -> Path:
    """Save and close a figure; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_title(name: str, robot_name: str, passed: bool) -> str:
    """The figure title of a run: ``"<name> on <robot_name>: passed"`` (or ``FAILED``)."""
    return f"{name} on {robot_name}: {'passed' if passed else 'FAILED'}"


def _finish(fig, path: str | Path, title: str) -> Path:
    if title:
        fig.suptitle(title)
    return save(fig, path)


def plot_overview(log: Log, path: str | Path, *, title: str = "") -> Path:
    """Generic four-panel figure of a run's log: contact force, tip position, joints, torques.

    Args:
        log: the run's log. path: the PNG to write.
        title: figure title, e.g. :func:`run_title` of the run (none when empty).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    fig, ax = figure(2, 2)
    t = log.t
    for i in range(log.force_true.shape[1]):
        fn = np.linalg.norm(log.force_true[:, i], axis=1)
        ax[0, 0].plot(t, fn, label=f"|F| point {i} (true)")
        fd = log.force_desired[:, i]
        if np.isfinite(fd).any():
            ax[0, 0].plot(t, np.linalg.norm(fd, axis=1), "--", label=f"|F_d| point {i}")
    ax[0, 0].set(xlabel="t [s]", ylabel="force [N]", title="contact force")
    ax[0, 0].legend(fontsize=7)
    for j, lab in enumerate("xyz"):
        ax[0, 1].plot(t, log.tip_position[:, j] - log.tip_position[0, j], label=f"{lab} - {lab}(0)")
    ax[0, 1].set(xlabel="t [s]", ylabel="[m]", title="tip displacement")
    ax[0, 1].legend(fontsize=7)
    ax[1, 0].plot(t, log.q)
    ax[1, 0].set(xlabel="t [s]", ylabel="q [rad]", title="joint positions")
    ax[1, 1].plot(t, log.tau)
    ax[1, 1].set(xlabel="t [s]", ylabel="tau [Nm]", title="joint torques")
    return _finish(fig, path, title)


def _arm_points(robot, q: np.ndarray) -> np.ndarray:
    """(n+2, 2) joint and tip positions of a planar arm at q (for snapshots)."""
    import pinocchio as pin

    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    pts = [data.oMi[j].translation[:2] for j in range(1, robot.model.njoints)]
    pts.append(data.oMf[robot.tip_id].translation[:2])
    return np.array(pts)


def plot_exhic(log: Log, path: str | Path, *, robot: RobotModel, contacts: Sequence[Surface] = (),
               comparisons: Mapping[str, Log] | None = None, label: str = "", title: str = "") -> Path:
    """Six panels like Oh et al.'s Figs. 3–4: motion error, Cartesian velocity, null motion,
    reaction force, manipulability, arm snapshots (a planar arm).

    Args:
        log: the run's log (``errors["tangential"]``, ``["x_N_dot"]``, ``["null_velocity"]`` and
            ``extras["manipulability"]`` are drawn where present). path: the PNG to write.
        robot: the planar arm of the run (for the snapshots).
        contacts: the run's surfaces, drawn in the snapshots (a circle for a sphere, a line for a plane).
        comparisons: label → log of comparison runs, drawn dashed in the manipulability panel.
        label: legend label of this run in the manipulability panel (the scenario's name).
        title: figure title, e.g. :func:`run_title` of the run (none when empty).
    """
    comparisons = comparisons or {}
    t = log.t
    fig, ax = figure(2, 3, size=(13, 6.5))
    tang = np.asarray(log.errors.get("tangential", np.zeros_like(t)), dtype=float)
    ax[0, 0].plot(t, 1e3 * tang)
    ax[0, 0].set(xlabel="t [s]", ylabel="[mm]", title="tangential (motion) error")
    vel = np.gradient(log.tip_position[:, :2], t, axis=0) if len(t) > 1 else np.zeros((len(t), 2))
    ax[0, 1].plot(t, vel[:, 0], label="ẋ")
    ax[0, 1].plot(t, vel[:, 1], label="ẏ")
    ax[0, 1].set(xlabel="t [s]", ylabel="[m/s]", title="Cartesian velocity")
    ax[0, 1].legend(fontsize=7)
    xn = np.asarray(log.errors.get("x_N_dot", np.zeros((len(t), 1))), dtype=float).reshape(len(t), -1)
    en = np.asarray(log.errors.get("null_velocity", np.zeros((len(t), 1))), dtype=float).reshape(len(t), -1)
    ax[0, 2].plot(t, xn, label="ẋ_N")
    ax[0, 2].plot(t, en, "--", label="ė_N")
    ax[0, 2].set(xlabel="t [s]", title="null motion")
    ax[0, 2].legend(fontsize=7)
    fn = np.linalg.norm(log.force_true[:, 0], axis=1)
    ax[1, 0].plot(t, fn, label="|F| true")
    fd = np.linalg.norm(log.force_desired[:, 0], axis=1)
    ax[1, 0].plot(t, fd, "--", label="desired")
    ax[1, 0].set(xlabel="t [s]", ylabel="[N]", title="reaction force")
    ax[1, 0].legend(fontsize=7)
    if "manipulability" in log.extras:
        ax[1, 1].plot(t, log.extras["manipulability"], label=label)
        for other_label, other in comparisons.items():
            if "manipulability" in other.extras:
                ax[1, 1].plot(other.t, other.extras["manipulability"], "--", label=other_label)
        ax[1, 1].legend(fontsize=7)
    ax[1, 1].set(xlabel="t [s]", title="manipulability")
    a = ax[1, 2]
    for i in np.linspace(0, len(t) - 1, 8).astype(int):
        pts = _arm_points(robot, log.q[i])
        a.plot(pts[:, 0], pts[:, 1], "-o", color="0.3", alpha=0.3 + 0.7 * i / max(len(t) - 1, 1), ms=2)
    a.plot(log.tip_position[:, 0], log.tip_position[:, 1], "r", lw=1)
    for s in contacts:
        if hasattr(s, "radius"):
            th = np.linspace(0, 2 * np.pi, 200)
            a.plot(s.center[0] + s.radius * np.cos(th), s.center[1] + s.radius * np.sin(th), "k")
        else:
            a.axline(s.point[:2], s.point[:2] + np.array([-s.normal[1], s.normal[0]]), color="k")
    a.set(aspect="equal", title="arm snapshots", xlabel="x [m]", ylabel="y [m]")
    return _finish(fig, path, title)


def plot_ahic(log: Log, path: str | Path, *, robot: RobotModel, contacts: Sequence[Surface] = (),
              obstacles: Sequence[Surface] = (), without: Log | None = None, title: str = "") -> Path:
    """Panels like Patel & Shadpey's Figs. 4.8–4.13: joints, main-task errors, forces,
    additional-task coordinates (with and without the task), torque norm, arm snapshots.

    Args:
        log: the run's log (``errors["main"]`` and every ``errors["task:<name>"]`` are drawn;
            ``extras["obstacle<j>_center"]`` moves obstacle j in the snapshots). path: the PNG to write.
        robot: the run's arm; the snapshots are drawn for a planar arm only.
        contacts: the run's surfaces (planes are drawn in the snapshots).
        obstacles: the run's obstacle spheres (drawn in the snapshots, at the start and the end).
        without: log of the comparison run without the additional task, drawn dashed (none when ``None``).
        title: figure title, e.g. :func:`run_title` of the run (none when empty).
    """
    t = log.t
    other = without
    fig, ax = figure(2, 3, size=(13, 6.5))
    ax[0, 0].plot(t, np.rad2deg(log.q))
    if other is not None:
        ax[0, 0].plot(other.t, np.rad2deg(other.q), "--", alpha=0.6)
    ax[0, 0].set(xlabel="t [s]", ylabel="[deg]", title="joints (dashed: without the task)")
    main = np.asarray(log.errors.get("main", np.zeros((len(t), 1))))
    ax[0, 1].plot(t, 1e3 * main[:, 0], label="x error")
    ax[0, 1].set(xlabel="t [s]", ylabel="[mm]", title="main task error")
    for i in range(log.force_true.shape[1]):
        ax[0, 2].plot(t, np.linalg.norm(log.force_true[:, i], axis=1), label=f"|F| point {i}")
        fd = log.force_desired[:, i]
        if np.isfinite(fd).any():
            ax[0, 2].plot(t, np.linalg.norm(fd, axis=1), "--", label=f"desired {i}")
    ax[0, 2].set(xlabel="t [s]", ylabel="[N]", title="contact forces")
    ax[0, 2].legend(fontsize=7)
    for key, val in log.errors.items():
        if key.startswith("task:"):
            z = np.asarray(val).reshape(len(t), -1)
            zo = np.asarray(other.errors[key]).reshape(len(other.t), -1) if (
                other is not None and key in other.errors) else np.zeros((0, 0))
            for j in range(z.shape[1]):  # every row of a task of several (a second contact's axes)
                label = key[5:] if z.shape[1] == 1 else f"{key[5:]}[{j}]"
                ax[1, 0].plot(t, z[:, j], label=label)
                if j < zo.shape[1]:
                    ax[1, 0].plot(other.t, zo[:, j], "--", label=f"{label} (without)")
    ax[1, 0].set(xlabel="t [s]", title="additional-task coordinates")
    ax[1, 0].legend(fontsize=7)
    ax[1, 1].plot(t, np.linalg.norm(log.tau, axis=1), label="with")
    if other is not None:
        ax[1, 1].plot(other.t, np.linalg.norm(other.tau, axis=1), "--", label="without")
    ax[1, 1].set(xlabel="t [s]", ylabel="[Nm]", title="torque norm")
    ax[1, 1].legend(fontsize=7)
    a = ax[1, 2]
    if robot.planar:
        for i in np.linspace(0, len(t) - 1, 6).astype(int):
            pts = _arm_points(robot, log.q[i])
            a.plot(pts[:, 0], pts[:, 1], "-o", color="0.3", alpha=0.3 + 0.7 * i / max(len(t) - 1, 1), ms=2)
        for j, ob in enumerate(obstacles):
            c = log.extras.get(f"obstacle{j}_center")
            th = np.linspace(0, 2 * np.pi, 100)
            for i in ([0, len(t) - 1] if c is not None else [0]):
                cc = c[i] if c is not None else ob.center
                a.plot(cc[0] + ob.radius * np.cos(th), cc[1] + ob.radius * np.sin(th), "r", alpha=0.6)
        for s in contacts:
            if hasattr(s, "normal"):
                a.axline(s.point[:2], s.point[:2] + np.array([-s.normal[1], s.normal[0]]), color="k")
        a.set(aspect="equal", title="arm snapshots", xlabel="x [m]", ylabel="y [m]")
    return _finish(fig, path, title)


def plot_self_motion(log: Log, path: str | Path, speed: np.ndarray, others: Mapping[str, np.ndarray], *,
                     comparisons: Mapping[str, Log] | None = None, label: str = "", title: str = "") -> Path:
    """Like Patel & Shadpey's Figs. 4.15–4.16: self-motion speed (log scale), joints, forces.

    Args:
        log: the run's log. path: the PNG to write.
        speed: (T,) self-motion speed ‖(I − J⁺J) q̇‖ of the run [rad/s].
        others: label → (T_label,) self-motion speed of the comparison run ``comparisons[label]``.
        comparisons: label → log of the comparison runs (their joints are drawn dashed; every key of
            ``others`` must be one).
        label: legend label of this run's speed (the run's name).
        title: figure title, e.g. :func:`run_title` of the run (none when empty).
    """
    comparisons = comparisons or {}
    fig, ax = figure(1, 3, size=(13, 3.6))
    ax[0, 0].semilogy(log.t, np.maximum(speed, 1e-12), label=label)
    for other_label, sp in others.items():
        other = comparisons[other_label]
        ax[0, 0].semilogy(other.t, np.maximum(sp, 1e-12), "--", label=other_label)
    ax[0, 0].axhline(1e-3, color="k", lw=0.5)
    ax[0, 0].set(xlabel="t [s]", ylabel="[rad/s]", title="self-motion speed ‖(I − J⁺J) q̇‖")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].plot(log.t, np.rad2deg(log.q))
    for other in comparisons.values():
        ax[0, 1].plot(other.t, np.rad2deg(other.q), "--", alpha=0.6)
    ax[0, 1].set(xlabel="t [s]", ylabel="[deg]", title="joints (dashed: comparison)")
    ax[0, 2].plot(log.t, np.linalg.norm(log.force_true[:, 0], axis=1))
    ax[0, 2].set(xlabel="t [s]", ylabel="[N]", title="tip force")
    return _finish(fig, path, title)


def plot_adaptive(log: Log, path: str | Path, *, robot: RobotModel, fixed: Log | None = None,
                  title: str = "") -> Path:
    """Tracking and force errors, adaptive vs fixed-model, and the mass estimates.

    Args:
        log: the adaptive run's log (``errors["main"]``; ``extras["masses"]`` where present).
            path: the PNG to write.
        robot: the true robot; its link masses (``dynamic_parameters()[::10]``) are drawn dotted.
        fixed: log of the comparison run with the fixed wrong model, drawn dashed (none when ``None``).
        title: figure title, e.g. :func:`run_title` of the run (none when empty).
    """
    fig, ax = figure(1, 3, size=(13, 3.6))
    ax[0, 0].plot(log.t, 1e3 * log.errors["main"][:, 0], label="adaptive")
    if fixed is not None:
        ax[0, 0].plot(fixed.t, 1e3 * fixed.errors["main"][:, 0], "--", label="fixed wrong model")
    ax[0, 0].set(xlabel="t [s]", ylabel="[mm]", title="x tracking error")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].plot(log.t, -log.force_true[:, 0, 1] - 100.0, label="adaptive")
    if fixed is not None:
        ax[0, 1].plot(fixed.t, -fixed.force_true[:, 0, 1] - 100.0, "--", label="fixed wrong model")
    ax[0, 1].set(xlabel="t [s]", ylabel="[N]", title="normal force error")
    ax[0, 1].legend(fontsize=7)
    if "masses" in log.extras:
        ax[0, 2].plot(log.t, log.extras["masses"])
        true = robot.dynamic_parameters()[::10]
        for m in true:
            ax[0, 2].axhline(m, color="k", lw=0.5, ls=":")
    ax[0, 2].set(xlabel="t [s]", ylabel="[kg]", title="mass estimates (dotted: true)")
    return _finish(fig, path, title)


def plot_spatial(log: Log, path: str | Path, *, series: Mapping[str, np.ndarray], origin: np.ndarray,
                 axes: np.ndarray, clearance_without: tuple[np.ndarray, np.ndarray] | None = None,
                 clearance_title: str = "arm–sphere clearance", safety_distance: float | None = None,
                 title: str = "") -> Path:
    """Six panels of a spatial-arm run (``panda_wipe``, ``panda_obstacle``, ``panda_singular``):
    normal force vs desired, the path in the table plane (desired vs actual), orientation error,
    joint margins (distance to the limits), torque margins, and clearance / σ_min / path error.

    Args:
        log: the run's log. path: the PNG to write.
        series: the run's (T, ...) series, keyed as ``spatial_series`` of the spatial runs returns
            them: ``p_desired`` (T, 3) [m], ``orientation_error`` [rad], ``joint_margin`` (T, n) [rad],
            ``torque_margin`` (T, n) [Nm], and ``normal_force`` + ``normal_force_desired`` [N] (a table
            contact; with ``wall_force`` [N] a corner, its path drawn along u over time), ``clearance`` [m]
            (an obstacle) or ``sigma_min``, and ``path_error`` [m].
        origin: (3,) world point the tip path is measured from (the start tip position) [m].
        axes: (2, 3) unit axes (u, w) of the table plane, u pointing away from the base.
        clearance_without: ``(t, clearance)`` of the comparison run without avoidance [s], [m], drawn
            dashed in the clearance panel (none when ``None``).
        clearance_title: the clearance panel's title (what ``series["clearance"]`` measures).
        safety_distance: d_s [m], drawn dotted in the clearance panel (none when ``None``).
        title: figure title, e.g. :func:`run_title` of the run (none when empty).
    """
    t = log.t
    fig, ax = figure(2, 3, size=(14, 7))
    a = ax[0, 0]
    if "wall_force" in series:  # a corner: the table's and the wall's
        a.plot(t, series["normal_force"], label="table (true)")
        a.plot(t, series["wall_force"], label="wall (true)")
        a.plot(t, series["normal_force_desired"], "--", label="desired")
        a.set(ylabel="[N]", title="normal forces on the table and the wall")
    elif "normal_force" in series:
        a.plot(t, series["normal_force"], label="measured (true)")
        a.plot(t, series["normal_force_desired"], "--", label="desired")
        a.set(ylabel="[N]", title="normal force on the table")
    else:
        a.plot(t, 1e3 * series["path_error"], label="|p - p_d|")
        a.set(ylabel="[mm]", title="tip position error")
    a.set(xlabel="t [s]")
    a.legend(fontsize=7)
    a = ax[0, 1]
    u, w = axes
    rel_d = series["p_desired"] - origin
    rel = log.tip_position - origin
    if "normal_force" in series and "wall_force" not in series:
        a.plot(1e3 * (rel_d @ u), 1e3 * (rel_d @ w), "--", color="0.4", label="desired")
        a.plot(1e3 * (rel @ u), 1e3 * (rel @ w), lw=1, label="actual")
        a.set(aspect="equal", xlabel="u [mm]", ylabel="w [mm]", title="path in the table plane")
    else:
        a.plot(t, 1e3 * (rel_d @ u), "--", color="0.4", label="desired")
        a.plot(t, 1e3 * (rel @ u), lw=1, label="actual")
        a.set(xlabel="t [s]", ylabel="[mm]", title="tip distance along u (away from the base)")
    a.legend(fontsize=7)
    ax[0, 2].plot(t, np.rad2deg(series["orientation_error"]))
    ax[0, 2].set(xlabel="t [s]", ylabel="[deg]", title="orientation error |log(R0 R^T)|")
    jm = series["joint_margin"]
    for j in range(jm.shape[1]):
        if np.isfinite(jm[:, j]).all():
            ax[1, 0].plot(t, np.rad2deg(jm[:, j]), label=f"q{j + 1}")
    ax[1, 0].axhline(0.0, color="k", lw=0.5)
    ax[1, 0].set(xlabel="t [s]", ylabel="[deg]", title="joint margins (distance to the nearer limit)")
    ax[1, 0].legend(fontsize=6, ncol=2)
    tm = series["torque_margin"]
    for j in range(tm.shape[1]):
        ax[1, 1].plot(t, tm[:, j], label=f"τ{j + 1}")
    ax[1, 1].axhline(0.0, color="k", lw=0.5)
    ax[1, 1].set(xlabel="t [s]", ylabel="[Nm]", title="torque margins τ_max − |τ|")
    ax[1, 1].legend(fontsize=6, ncol=2)
    a = ax[1, 2]
    if "clearance" in series:
        a.plot(t, 1e3 * series["clearance"], label="with avoidance")
        if clearance_without is not None:
            t_without, clearance = clearance_without
            a.plot(t_without, 1e3 * np.asarray(clearance), "--", label="without")
        a.axhline(0.0, color="k", lw=0.5)
        if safety_distance is not None:
            a.axhline(1e3 * safety_distance, color="k", lw=0.8, ls=":", label="d_s")
        a.set(ylabel="[mm]", title=clearance_title)
        a.legend(fontsize=7)
    elif "sigma_min" in series:
        a.semilogy(t, np.maximum(series["sigma_min"], 1e-12))
        a.set(ylabel="[-]", title="σ_min of the tip Jacobian (angular rows × reach)")
    else:
        a.plot(t, 1e3 * series["path_error"])
        a.set(ylabel="[mm]", title="in-plane path error")
    a.set(xlabel="t [s]")
    return _finish(fig, path, title)
