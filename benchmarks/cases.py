r"""Benchmark bodies: each ``make_*`` builds one case and returns a zero-argument step.

The bodies are plain functions so that ``benchmarks/test_bench.py`` can time them
with pytest-benchmark and ``tests/test_benchmarks_smoke.py`` can run each once,
without the fixture, so they cannot rot.

Every controller step is fed a new state from a deterministic cycle
(:class:`StateCycle`): the controllers warm-start (QP solutions, transported
null-space bases, integrated targets), so timing the same (q, q̇) over and over
would flatter them. The cycle is a small periodic wiggle around a start posture
(±0.002 rad with the matching q̇, at most 0.04 rad/s, ±5 % force, period 512 calls)
with the time advancing by one control period (2 ms) per call. Larger or inconsistent
wiggles drive the AHIC family's integrated targets away from the replayed states until
the torque limits saturate (see ``benchmarks/README.md`` and ``qp_stress.py``).

Run the timed loops inside :func:`hybrid_impedance.single_threaded_blas` (the
benchmarks' ``conftest.py`` does): a multi-threaded OpenBLAS makes these
small-matrix operations 10–50× slower.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
import pinocchio as pin

import hybrid_impedance as hi
from hybrid_impedance import tasks as T

__all__ = [
    "BOUND_KINDS",
    "BOUND_STATES_PER_KIND",
    "COLLISION_BOXES",
    "CONTROL_PERIOD",
    "JOINT_COUNTS",
    "LEVELS_ARM_JOINTS",
    "LEVEL_COUNTS",
    "ROBOTS",
    "STEP_CASES",
    "Setup",
    "StateCycle",
    "bound_states",
    "collision_boxes",
    "collision_usage",
    "make_adaptive_step",
    "make_ahic_collision_step",
    "make_ahic_levels_step",
    "make_ahic_self_motion_step",
    "make_ahic_step",
    "make_bounded_step",
    "make_exhic_step",
    "make_floor",
    "make_sim_step",
    "make_state",
    "make_unbounded_reset_step",
    "make_wipe_run",
    "planar_setup",
    "qp_usage",
    "setup",
    "wipe_scenario_name",
]

#: Robots of the per-step benchmarks.
ROBOTS = ("planar_3r", "panda")
#: Joint counts of the planar nR arms in the scaling benchmarks.
JOINT_COUNTS = (3, 7, 15, 30)
#: Level counts of the AHIC level-scaling benchmark.
LEVEL_COUNTS = (1, 2, 4, 8)
#: Joints of the planar arm of the level-scaling benchmark (2 task rows + up to 6
#: one-row levels leave 7 free joints, so every level does work).
LEVELS_ARM_JOINTS = 15
#: Time advanced per controller call [s] (500 Hz control).
CONTROL_PERIOD = 2e-3
#: Length of the state cycle [calls]; the wiggle is periodic over it, so it wraps smoothly.
CYCLE = 512

PANDA_Q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
PLANAR_3R_Q0 = np.array([0.3, -1.2, -0.9])

Step = Callable[[], object]


@dataclass(frozen=True)
class Setup:
    """A robot, a start posture q0 (nq,) [rad] and a measured tip force (3,) (robot on
    environment, world) [N]; :class:`StateCycle` wiggles around them."""

    robot: hi.RobotModel
    q0: np.ndarray
    force: np.ndarray

    @property
    def name(self) -> str:
        return self.robot.name


@cache
def _load(name: str) -> hi.RobotModel:
    # a RobotModel is constant (every user creates its own pinocchio.Data): load each once
    return hi.load_robot(name)


def setup(robot: str) -> Setup:
    """The per-step benchmark setup of ``"planar_3r"`` or ``"panda"``."""
    if robot == "panda":
        return Setup(_load("panda"), PANDA_Q0.copy(), np.array([0.0, 0.0, -10.0]))
    if robot == "planar_3r":
        return Setup(_load("planar_3r"), PLANAR_3R_Q0.copy(), np.array([0.0, -20.0, 0.0]))
    raise ValueError(f"robot must be one of {ROBOTS}, got {robot!r}")


def planar_posture(n: int) -> np.ndarray:
    """(n,) posture of the scaling arms: 0.2 rad everywhere, a −0.6 rad bend at the middle
    joint (away from the stretched singularity and from the joint limits)."""
    q = np.full(n, 0.2)
    q[n // 2] = -0.6
    return q


def planar_setup(n: int) -> Setup:
    """A planar nR arm of 0.1 m, 1 kg links (``hi.planar_arm``) at :func:`planar_posture`."""
    R = hi.planar_arm(lengths=[0.1] * n, masses=[1.0] * n, name=f"planar_{n}r")
    return Setup(R, planar_posture(n), np.array([0.0, -20.0, 0.0]))


class StateCycle:
    r"""Deterministic, smoothly periodic and kinematically consistent states around (q₀, F₀).

    Call ``k`` at :math:`t_k = k\,\Delta t` (Δt = ``CONTROL_PERIOD``): per joint i,
    :math:`q_i = q_{0,i} + a\sin\phi_i`, :math:`\dot q_i = a\,\omega_i\cos\phi_i` with
    :math:`\phi_i = \omega_i t_k + i`, :math:`\omega_i = 2\pi f_i / (n\,\Delta t)`,
    :math:`f_i \in \{1, 2, 3\}`, a = 0.002 rad, n = ``CYCLE`` = 512 (so |q̇| ≤ 0.04 rad/s
    and q̇ is the derivative of q); the measured force is :math:`F_0(1 + 0.05\sin\phi_0)`.
    Periodic over n calls, so the table wraps smoothly; t keeps growing. Precomputed, so
    that the timed call only indexes it.
    """

    def __init__(self, s: Setup, n: int = CYCLE, amplitude: float = 2e-3):
        nv = s.robot.nv
        t = (np.arange(n) * CONTROL_PERIOD)[:, None]
        omega = 2 * np.pi * (1 + np.arange(nv) % 3) / (n * CONTROL_PERIOD)
        phase = omega * t + np.arange(nv)
        self.q = s.q0 + amplitude * np.sin(phase)
        self.v = amplitude * omega * np.cos(phase)
        self.F = s.force * (1.0 + 0.05 * np.sin(phase[:, :1]))
        self.n = n
        self.k = 0

    def next(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(t, q, q̇, F) of the next call."""
        k = self.k
        self.k = k + 1
        i = k % self.n
        return k * CONTROL_PERIOD, self.q[i], self.v[i], self.F[i]


def _controller_step(ctrl, s: Setup, prime: int = 3) -> Step:
    """A step calling ``ctrl.compute`` on the state cycle (primed: first-call set-up excluded)."""
    cyc = StateCycle(s)
    compute = ctrl.compute

    def step():
        t, q, v, F = cyc.next()
        return compute(t, q, v, F)

    for _ in range(prime):
        step()
    step.controller = ctrl  # type: ignore[attr-defined]
    return step


# -- the floor and the state -----------------------------------------------------


def make_floor(robot: str | Setup) -> Step:
    """The Pinocchio calls one control step needs, nothing else (the floor of the ratios):
    ``computeAllTerms``, ``computeJointJacobiansTimeVariation`` + ``updateFramePlacements``,
    the tip's ``getFrameJacobian`` and ``getFrameJacobianTimeVariation`` (LOCAL_WORLD_ALIGNED)
    and ``computeCoriolisMatrix``."""
    s = setup(robot) if isinstance(robot, str) else robot
    model, data, tip = s.robot.model, s.robot.create_data(), s.robot.tip_id
    lwa = pin.LOCAL_WORLD_ALIGNED
    cyc = StateCycle(s)

    def step():
        _, q, v, _ = cyc.next()
        pin.computeAllTerms(model, data, q, v)
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, tip, lwa)
        dJ = pin.getFrameJacobianTimeVariation(model, data, tip, lwa)
        C = pin.computeCoriolisMatrix(model, data, q, v)
        return J, dJ, C

    step()
    return step


def make_state(robot: str | Setup) -> Step:
    """``hi.RobotState`` construction plus its H, C, g and H_cho (one shared workspace, as a controller)."""
    s = setup(robot) if isinstance(robot, str) else robot
    ws = hi.Workspace(s.robot)
    cyc = StateCycle(s)
    R = s.robot

    def step():
        _, q, v, _ = cyc.next()
        st = hi.RobotState(R, q, v, workspace=ws)
        return st.H, st.C, st.g, st.H_cho

    step()
    return step


# -- controllers -------------------------------------------------------------------


def _main_task(s: Setup) -> T.HybridTask:
    if s.robot.planar:
        return T.HybridTask(s.robot, kind="xy", selection=(1, 0), force=(0, -100), mass=5,
                            damping=(224, 1414), stiffness=(2500, 0))
    return T.HybridTask(s.robot, kind="pose", selection=(1, 1, 0, 1, 1, 1), force=(0, 0, -10, 0, 0, 0),
                        mass=[2, 2, 2, 0.2, 0.2, 0.2], damping=[60, 60, 200, 6, 6, 6],
                        stiffness=[400, 400, 0, 40, 40, 40])


def make_exhic(s: Setup) -> hi.ExHIC:
    """ExHIC in force mode from the start on the issue's planes (planar: y = 0, default gains,
    20 N; Panda: z = 0.3 m, 10 N, the issue's M_P, K_P, B_P and a posture null objective)."""
    if s.robot.planar:
        return hi.ExHIC(s.robot, task="xy", surface=hi.Plane(point=np.zeros(3), normal=np.array([0.0, 1, 0])), force=20,
                        contact=hi.ContactSwitch(mode="force"))
    g = hi.ExHICGains(M_P=[2, 2, 2, 0.2, 0.2, 0.2], K_P=[400, 400, 400, 40, 40, 40], B_P=60)
    return hi.ExHIC(s.robot, task="pose", gains=g, null_objective="posture",
                    surface=hi.Plane(point=np.array([0, 0, 0.3]), normal=np.array([0.0, 0, 1])), force=10,
                    contact=hi.ContactSwitch(mode="force"))


def make_exhic_step(robot: str | Setup) -> Step:
    """One ``ExHIC.compute`` (pose task in contact, posture null objective on the Panda)."""
    s = setup(robot) if isinstance(robot, str) else robot
    return _controller_step(make_exhic(s), s)


def make_ahic_step(robot: str | Setup) -> Step:
    """One ``AHIC.compute``: two levels (hybrid task, posture) + joint and torque limits."""
    s = setup(robot) if isinstance(robot, str) else robot
    return _controller_step(hi.AHIC(s.robot, _main_task(s), [[T.PostureTask(s.q0)]]), s)


#: Box obstacles of the collision benchmark (issue 20, point 6).
COLLISION_BOXES = (1, 4, 16)
#: The first four boxes' centres [m]: beside the elbow (within the watch band: its rows are in the QP), in front
#: and to the right of the hand, behind the base, to the left (the Panda at ``PANDA_Q0``).
_BOX_CENTRES = ((0.0, 0.35, 0.65), (0.55, -0.3, 0.3), (-0.4, 0.0, 0.4), (0.3, 0.5, 0.2))


def collision_boxes(count: int) -> list[hi.Obstacle]:
    """``count`` fixed 20 cm boxes around the Panda's bench posture: the four of ``_BOX_CENTRES``, then on a ring
    of radius 0.75 m about the base at heights 0.2 and 0.6 m."""
    import coal

    centres = list(_BOX_CENTRES[:count])
    for i in range(count - len(centres)):
        a = 2 * np.pi * i / max(1, count - len(_BOX_CENTRES))
        centres.append((0.75 * np.cos(a), 0.75 * np.sin(a), 0.2 if i % 2 else 0.6))
    return [hi.Obstacle(f"box{i}", coal.Box(0.2, 0.2, 0.2), pin.SE3(np.eye(3), np.array(c, dtype=float)))
            for i, c in enumerate(centres)]


def make_ahic_collision_step(boxes: int, self_collision: bool = True) -> Step:
    """One ``AHIC.compute`` of :func:`make_ahic_step` on the Panda with collision rows (docs/theory.md §9.2): the
    arm's convex hulls (``hi.CollisionModel``) against ``boxes`` boxes (:func:`collision_boxes`) and, with
    ``self_collision``, against itself; default ``Limits`` (d_s = 2 cm, rows for the pairs within 22 cm)."""
    s = setup("panda")
    cm = hi.CollisionModel(s.robot, collision_boxes(boxes), self_collision=self_collision)
    ctrl = hi.AHIC(s.robot, _main_task(s), [[T.PostureTask(s.q0)]], limits=hi.Limits(collisions=cm))
    return _controller_step(ctrl, s)


def collision_usage(step: Step, calls: int = CYCLE) -> dict[str, float]:
    """Over ``calls`` more steps: the mean number of collision rows (pairs within the watch band), the share of
    steps that needed them exact (``exact_share``: the bounds did not certify them), and ``distance_share``, the
    share of the step's wall time in coal's ``pinocchio.computeDistances`` (timed around each call the collision
    model makes)."""
    from hybrid_impedance.model import collision

    real = collision.pin
    spent = [0.0]

    class _Timed:
        def __getattr__(self, name):
            return getattr(real, name)

        @staticmethod
        def computeDistances(*args):
            t0 = time.perf_counter()
            out = real.computeDistances(*args)
            spent[0] += time.perf_counter() - t0
            return out

    stack = step.controller.stack  # type: ignore[attr-defined]
    rows = exact = 0
    collision.pin = _Timed()
    try:
        t0 = time.perf_counter()
        for _ in range(calls):
            before = stack.last_distances
            step()
            rows += len(stack.last_bounds.d)
            exact += stack.last_distances is not before
        total = time.perf_counter() - t0
    finally:
        collision.pin = real
    return {"collision_rows": rows / calls, "exact_share": exact / calls, "distance_share": spent[0] / total}


def make_ahic_self_motion_step(robot: str | Setup) -> Step:
    """One ``AHICSelfMotion.compute`` (same stack as :func:`make_ahic_step`)."""
    s = setup(robot) if isinstance(robot, str) else robot
    return _controller_step(hi.AHICSelfMotion(s.robot, _main_task(s), [[T.PostureTask(s.q0)]]), s)


def make_adaptive_step(robot: str | Setup) -> Step:
    """One ``AdaptiveAHIC.compute`` (same stack as :func:`make_ahic_step`)."""
    s = setup(robot) if isinstance(robot, str) else robot
    return _controller_step(hi.AdaptiveAHIC(s.robot, _main_task(s), [[T.PostureTask(s.q0)]]), s)


def make_ahic_levels_step(levels: int, n: int = LEVELS_ARM_JOINTS) -> Step:
    """One ``AHIC.compute`` with ``levels`` priority levels on a planar nR arm (limits on).

    Level 1 is the hybrid xy task; for ``levels ≥ 2`` the last is a posture task and
    the ones between are single-joint :class:`JointLimitTask` levels on joints
    1, 2, … whose (task-only) lower limit sits 0.05 rad under the posture, so that
    every one of them is active and takes one degree of freedom.
    """
    if not 1 <= levels <= n - 1:
        raise ValueError(f"levels must be in 1..{n - 1} for a {n}-joint arm")
    s = planar_setup(n)
    R = s.robot
    extra: list[list[T.Task]] = []
    if levels >= 2:
        for j in range(1, levels - 1):
            extra.append([T.JointLimitTask(R, j, lower=float(s.q0[j]) - 0.05, margin=0.1)])
        extra.append([T.PostureTask(s.q0)])
    main = T.HybridTask(R, kind="xy", selection=(1, 0), force=(0, -20), mass=5, damping=(224, 1414),
                        stiffness=(2500, 0))
    return _controller_step(hi.AHIC(R, main, extra), s)


def qp_usage(step: Step, calls: int = CYCLE) -> dict[str, float]:
    """Run ``calls`` more steps (default: one whole state cycle) of an AHIC-family step and
    report how often ProxQP was needed (untimed; the benchmark records it in ``extra_info``).

    Returns ``{"qp_fraction": share of steps where some level left the closed form,
    "best_effort_fraction": share of steps flagged best effort}``; empty for ExHIC (no QP).
    """
    ctrl = getattr(step, "controller", None)
    if ctrl is None or not isinstance(ctrl, hi.AHIC):
        return {}
    qp = best = 0
    for _ in range(calls):
        step()
        last = ctrl.last
        if last is None or "solution" not in last.extras:  # a safe-mode step: no stack solved
            continue
        sol = last.extras["solution"]
        # AHICSelfMotion's velocity stack too (its solution is not in the extras, only whether it took ProxQP)
        qp += any(lev.used_qp for lev in sol.levels) or last.extras.get("velocity_qp", 0.0) > 0.0
        best += bool(sol.best_effort)
    return {"qp_fraction": qp / calls, "best_effort_fraction": best / calls}


#: Controller-step bodies by benchmark name.
STEP_CASES: dict[str, Callable[[str | Setup], Step]] = {
    "exhic_step": make_exhic_step,
    "ahic_step": make_ahic_step,
    "ahic_self_motion_step": make_ahic_self_motion_step,
    "adaptive_step": make_adaptive_step,
}


# -- steps with active bounds (issue 18, point 6) ------------------------------------------

#: The kinds of state of the active-bound benchmark, in the order they are cycled.
BOUND_KINDS = ("one bound", "several bounds", "torque saturation", "infeasible level")
#: States per kind in the active-bound benchmark.
BOUND_STATES_PER_KIND = 16


def bound_states(robot: str | Setup = "panda") -> list[tuple[str, float, np.ndarray, np.ndarray, np.ndarray]]:
    """A fixed, seeded set of (kind, t, q, q̇, F) around the benchmark posture where the AHIC family's bounds
    are active (:data:`BOUND_KINDS`): one joint 2 cm from a limit moving towards it at 1 rad/s (its viable
    bound active); three joints so; joint velocities of N(0, 1) rad/s (the torque rows active); a joint
    1e-4 rad from its limit at 2 rad/s (no torque stops it in time: the level is infeasible, best effort)."""
    s = setup(robot) if isinstance(robot, str) else robot
    R = s.robot
    rng = np.random.default_rng(18)
    out = []
    for kind in BOUND_KINDS:
        for _i in range(BOUND_STATES_PER_KIND):
            q = s.q0 + rng.uniform(-0.02, 0.02, R.nq)
            v = np.zeros(R.nv)
            joints = {"one bound": 1, "several bounds": 3}.get(kind, 0)
            for j in rng.choice(R.nv, size=joints, replace=False):
                up = bool(rng.random() < 0.5)
                q[j] = R.q_max[j] - 0.02 if up else R.q_min[j] + 0.02
                v[j] = 1.0 if up else -1.0
            if kind == "torque saturation":
                v = rng.normal(0.0, 1.0, R.nv)
            elif kind == "infeasible level":
                j = int(rng.integers(R.nv))
                q[j], v[j] = R.q_max[j] - 1e-4, 2.0
            q = np.clip(q, R.q_min, R.q_max)
            out.append((kind, CONTROL_PERIOD * len(out), q, v, np.array(s.force, dtype=float)))
    return out


def make_bounded_step(controller: str, robot: str | Setup = "panda") -> Step:
    """One ``compute`` of ``controller`` (``"ahic"``, ``"ahic_self_motion"``, ``"adaptive"``; the stack of
    :func:`make_ahic_step`) on the next state of :func:`bound_states`, each from a fresh start (``reset``:
    no warm start from an unrelated state)."""
    s = setup(robot) if isinstance(robot, str) else robot
    cls = {"ahic": hi.AHIC, "ahic_self_motion": hi.AHICSelfMotion, "adaptive": hi.AdaptiveAHIC}[controller]
    ctrl = cls(s.robot, _main_task(s), [[T.PostureTask(s.q0)]])
    states = bound_states(s)
    k = [0]

    def step():
        _, t, q, v, F = states[k[0] % len(states)]
        k[0] += 1
        ctrl.reset()
        return ctrl.compute(t, q, v, F)

    for _ in range(len(states)):  # primed: every kind once
        step()
    step.controller = ctrl  # type: ignore[attr-defined]
    step.states = states  # type: ignore[attr-defined]
    return step


def make_unbounded_reset_step(controller: str, robot: str | Setup = "panda") -> Step:
    """:func:`make_bounded_step`'s counterpart on the plain benchmark cycle (no bound active), also from a
    fresh start each call: the "no-bound step" the active-bound medians are compared with."""
    s = setup(robot) if isinstance(robot, str) else robot
    cls = {"ahic": hi.AHIC, "ahic_self_motion": hi.AHICSelfMotion, "adaptive": hi.AdaptiveAHIC}[controller]
    ctrl = cls(s.robot, _main_task(s), [[T.PostureTask(s.q0)]])
    cyc = StateCycle(s)

    def step():
        t, q, v, F = cyc.next()
        ctrl.reset()
        return ctrl.compute(t, q, v, F)

    for _ in range(3):
        step()
    step.controller = ctrl  # type: ignore[attr-defined]
    return step


# -- simulator ------------------------------------------------------------------------


def make_sim_step(robot: str | Setup) -> Step:
    r"""One physics step exactly as ``Simulator.run`` does it: ABA with the held torque, the
    contact torque and joint damping, semi-implicit Euler, ``pin.integrate``, then
    ``Simulator.contact_forces`` at the new state (contact kinematics + force law), whose torque
    the next step uses (so one ``contact_forces`` call per step, as in the run).

    The tip presses a plane placed 5 mm above it at q₀ (the cycle moves the tip by ≤ 3 mm, so it
    stays in contact); each call starts from the next state of the cycle, with that state's
    contact torque precomputed.
    """
    s = setup(robot) if isinstance(robot, str) else robot
    R = s.robot
    x = R.state(s.q0).tip_position
    up = np.array([0.0, 1.0, 0.0]) if R.planar else np.array([0.0, 0.0, 1.0])
    table = hi.Plane(point=x + 5e-3 * up, normal=up, stiffness=5e4, damping=20.0)
    sim = hi.Simulator(R, [table], dt=1e-3, control_rate=500.0)
    model, data, dt = R.model, sim.data, sim.dt
    tau = R.state(s.q0).g.copy()
    cyc = StateCycle(s)
    tau_ext = np.array([sim.contact_forces(cyc.q[i], cyc.v[i], 0.0)[1] for i in range(cyc.n)])
    contact_forces, aba, integrate, damping = sim.contact_forces, pin.aba, pin.integrate, sim.joint_damping

    def step():
        i = cyc.k % cyc.n
        t, q, v, _ = cyc.next()
        tau_total = tau + tau_ext[i] - damping * v
        a = aba(model, data, q, v, tau_total)
        v = v + dt * a
        q = integrate(model, q, dt * v)
        return contact_forces(q, v, t + dt)

    step()
    return step


def wipe_scenario_name() -> str:
    """``"panda_wipe"`` if registered, else the planar fallback ``"exhic_line"``."""
    return "panda_wipe" if "panda_wipe" in hi.scenarios.names() else "exhic_line"


def make_wipe_run(duration: float | None = None) -> tuple[Step, dict]:
    """A whole closed-loop run of the wipe scenario (1 kHz physics, 500 Hz control) via
    ``Simulator.run`` (stability check, controller, physics, logging: everything but the
    criteria). Returns the step and a dict with the scenario name, simulated time, dt,
    control rate and controller, filled in before the first call."""
    name = wipe_scenario_name()
    sc = hi.scenarios.build(name, duration=duration) if duration is not None else hi.scenarios.build(name)
    sim = sc.simulator()
    info = {"scenario": name, "simulated_time": float(sc.duration), "dt": float(sc.dt),
            "control_rate": float(sc.control_rate), "controller": type(sc.controller).__name__,
            "robot": sc.robot.name}

    def step():
        log = sim.run(sc.controller, sc.q0, sc.v0, duration=sc.duration, progress=False)
        info["log"] = log
        return log

    step.scenario = sc  # type: ignore[attr-defined]
    return step, info
