"""The simulator's hot path gives the same numbers as the straightforward code it replaced."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
from hybrid_impedance.model import skew
from hybrid_impedance.sim import ContactResult
from hybrid_impedance.sim.log import LogRecorder


def reference_contact_forces(sim, q, v, t):
    """``Simulator.contact_forces`` as first written: one point, one surface at a time."""
    model, data = sim.robot.model, sim.data
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    k = len(sim.contact_points)
    F = np.zeros((k, 3))
    tau_ext = np.zeros(sim.robot.nv)
    for i in range(k):
        fid, off = sim._point_frames[i], sim._point_offsets[i]
        pose = data.oMf[fid]
        x = pose.translation + pose.rotation @ off
        Jp = None
        for s in sim.contacts:
            if s.points is not None and i not in s.points:
                continue
            if s.geometry(x, t)[0] >= 0.0:
                continue
            if Jp is None:
                J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
                Jp = J[:3] if not off.any() else J[:3] - skew(data.oMf[fid].rotation @ off) @ J[3:]
            F[i] += s.contact(x, Jp @ v, t).force
        if Jp is not None and F[i].any():
            tau_ext -= Jp.T @ F[i]
    return F, tau_ext


class Sticky(hi.Plane):
    """A surface with its own ``contact`` (the simulator must call it)."""

    def contact(self, x, xdot, t):
        res = super().contact(x, xdot, t)
        return ContactResult(res.penetration, res.normal, res.normal_force, 1.5 * res.force)


class Bowl(hi.Sphere):
    """A surface with its own ``geometry`` and the standard force law."""

    def geometry(self, x, t):
        d, n, u = super().geometry(x, t)
        return d - 0.001, n, u


def surfaces_around(robot, q0, rng):
    st = robot.state(q0)
    tip = st.tip_position
    up = np.array([0.0, 1.0, 0.0]) if robot.planar else np.array([0.0, 0.0, 1.0])
    side = np.array([1.0, 0.0, 0.0])
    return [
        hi.Plane(point=tip + 0.004 * up, normal=up, stiffness=5e4, damping=30.0, friction=0.4, name="table"),
        hi.Sphere(center=tip + 0.05 * side, radius=0.052, stiffness=2e4, damping=10.0, velocity=0.1 * up,
                  friction=0.2, points=(0, 1)),
        Sticky(point=tip - 0.003 * side, normal=side, stiffness=1e4, points=(1,)),
        Bowl(center=tip - 0.08 * up, radius=0.07, stiffness=1e4, damping=5.0, points=(0,)),
        hi.Plane(point=tip + 0.002 * up, normal=up + 0.3 * side, stiffness=3e4, points=(1,)),
    ]


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_contact_forces_match_reference(name, rng):
    robot = hi.load_robot(name)
    q0 = np.deg2rad([60, -90, -30.0]) if robot.planar else np.array([0, 0.3, 0, -2.2, 0, 2.5, 0.785])
    link = robot.model.frames[robot.model.frames[robot.tip_id].parentFrame].name
    points = [hi.ContactPoint(), hi.ContactPoint(offset=(0.01, -0.02, 0.0)), hi.ContactPoint(link, (0.0, 0.01, 0.0))]
    sim = hi.Simulator(robot, surfaces_around(robot, q0, rng), contact_points=points)
    touched = 0
    for _ in range(300):
        q = q0 + rng.normal(0, 0.01, robot.nq)
        v = rng.normal(0, 0.5, robot.nv)
        t = rng.uniform(0, 0.05)
        F, tau = sim.contact_forces(q, v, t)
        F_ref, tau_ref = reference_contact_forces(sim, q, v, t)
        _assert_rounding_equal(F, F_ref)  # the oracle's J_p is J_v − skew(r) @ J_ω: its own rounding
        _assert_rounding_equal(tau, tau_ref)
        touched += bool(F.any())
    assert touched > 100  # the sample touches (most of the time)
    # surfaces changed after the first call are picked up
    sim.contacts.pop(0)
    F, tau = sim.contact_forces(q0, np.zeros(robot.nv), 0.0)
    F_ref, tau_ref = reference_contact_forces(sim, q0, np.zeros(robot.nv), 0.0)
    _assert_rounding_equal(F, F_ref)
    _assert_rounding_equal(tau, tau_ref)


def _assert_rounding_equal(a, ref):
    np.testing.assert_allclose(a, ref, rtol=1e-12, atol=1e-12 * (1.0 + np.abs(ref).max()))


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_planes_only_contact_matches_reference(name, rng):
    """Planes only: the compiled path (:func:`_plane_point`) against the reference, to rounding."""
    robot = hi.load_robot(name)
    q0 = np.deg2rad([60, -90, -30.0]) if robot.planar else np.array([0, 0.3, 0, -2.2, 0, 2.5, 0.785])
    link = robot.model.frames[robot.model.frames[robot.tip_id].parentFrame].name
    tip = robot.state(q0).tip_position
    up = np.array([0.0, 1.0, 0.0]) if robot.planar else np.array([0.0, 0.0, 1.0])
    side = np.array([1.0, 0.0, 0.0])
    planes = [hi.Plane(point=tip + 0.004 * up, normal=up, stiffness=5e4, damping=30.0, friction=0.4),
              hi.Plane(point=tip + 0.002 * up, normal=up + 0.3 * side, stiffness=3e4, points=(1, 2)),
              hi.Plane(point=tip - 0.003 * side, normal=side, stiffness=1e4, damping=5.0, points=(1,))]
    several = [hi.ContactPoint(), hi.ContactPoint(offset=(0.01, -0.02, 0.0)), hi.ContactPoint(link, (0, 0.01, 0))]
    for points in ([hi.ContactPoint()], several):
        sim = hi.Simulator(robot, planes if len(points) > 1 else planes[:1], contact_points=points)
        pushed = 0
        for _ in range(200):
            q = q0 + rng.normal(0, 0.01, robot.nq)
            v = rng.normal(0, 0.5, robot.nv)
            F, tau = sim.contact_forces(q, v, 0.0)
            assert sim._planes is not None  # the planes-only path ran
            F_ref, tau_ref = reference_contact_forces(sim, q, v, 0.0)
            np.testing.assert_allclose(F, F_ref, rtol=1e-12, atol=1e-12 * (1 + np.abs(F_ref).max()))
            np.testing.assert_allclose(tau, tau_ref, rtol=1e-12, atol=1e-12 * (1 + np.abs(tau_ref).max()))
            pushed += bool(tau.any())
        assert 50 < pushed < 200  # in and out of contact


def test_no_surfaces_gives_zero_force(planar):
    sim = hi.Simulator(planar)
    F, tau = sim.contact_forces(np.zeros(3), np.ones(3), 0.0)
    assert F.shape == (1, 3) and not F.any() and tau.shape == (3,) and not tau.any()


class ReferenceRecorder(LogRecorder):
    """``LogRecorder.append`` as first written (a dict of named series, converted value by value)."""

    def append(self, **values):
        if self.n == self.capacity:
            self._grow()
        i = self.n
        errors = values.pop("errors", None) or {}
        extras = values.pop("extras", None) or {}
        for name in hi.sim.log._ARRAYS:
            self._core[name][i] = values[name]
        for store, new in ((self._errors, errors), (self._extras, extras)):
            for key, val in new.items():
                arr = np.asarray(val, dtype=float)
                series = store.get(key)
                if series is None:
                    series = store[key] = np.full((self.capacity, *arr.shape), np.nan)
                if series.shape[1:] != arr.shape:
                    raise ValueError(f"series {key!r} changed shape from {series.shape[1:]} to {arr.shape}")
                series[i] = arr
        self.n += 1


def random_rows(rng, n, k=2):
    for j in range(n):
        row = dict(t=j * 0.01, q=rng.normal(size=3), v=rng.normal(size=3), tau=rng.normal(size=3),
                   tip_position=rng.normal(size=3), tip_rotation=rng.normal(size=(3, 3)),
                   force=rng.normal(size=(k, 3)), force_true=rng.normal(size=(k, 3)),
                   force_desired=rng.normal(size=(k, 3)), step_time=float(rng.uniform()))
        errors = {"main": rng.normal(size=6), "scalar": float(rng.normal()), "listed": [1.0, 2.0],
                  "int": int(rng.integers(5)), "gen": np.float64(rng.normal()), "flag": bool(j % 2)}
        extras = {"qp_ok": 1.0, "qdd": rng.normal(size=3), "level": np.int64(j), "int_array": np.arange(3)}
        if j >= 3:  # appears late: earlier rows NaN
            errors["late"] = rng.normal(size=(2, 2))
        if j % 3 == 0:  # missing now and then: NaN there
            del errors["scalar"], extras["qdd"]
        yield row, errors, extras


def assert_same_logs(a, b):
    for name in hi.sim.log._ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for group in ("errors", "extras"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert list(ga) == list(gb)
        for key in ga:
            assert ga[key].dtype == gb[key].dtype == float
            np.testing.assert_array_equal(ga[key], gb[key])


@pytest.mark.parametrize("capacity", [1, 4, 64])
def test_recorder_matches_reference(rng, capacity):
    ref, new, pos = (cls(3, 3, 2, {"x": 1}, capacity=capacity) for cls in (ReferenceRecorder, LogRecorder, LogRecorder))
    for row, errors, extras in random_rows(rng, 20):
        ref.append(**dict(row), errors=dict(errors), extras=dict(extras))
        new.append(**dict(row), errors=dict(errors), extras=dict(extras))
        pos.record(*row.values(), errors, extras)
    for partial in (False, True):
        assert_same_logs(ref.build("x" if partial else "complete"), new.build("x" if partial else "complete"))
        assert_same_logs(ref.build(), pos.build())


def test_recorder_copies_and_checks_shapes():
    rec = LogRecorder(2, 2, 1, {})
    q = np.array([1.0, 2.0])
    rec.record(0.0, q, q, q, np.zeros(3), np.eye(3), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0.0,
               {"e": np.ones(2)}, {"solver": object(), "ok": 1.0}, numeric_extras=True)
    q[:] = 7.0  # the caller reuses its buffer: the row keeps what was recorded
    log = rec.build()
    np.testing.assert_array_equal(log.q, [[1.0, 2.0]])
    assert list(log.extras) == ["ok"]
    args = (0.0, q, q, q, np.zeros(3), np.eye(3), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0.0)
    for bad in (np.ones(3), 1.0, np.ones((2, 1))):
        with pytest.raises(ValueError, match="'e' changed shape"):
            rec.record(*args, {"e": bad})
    with pytest.raises(ValueError, match="'ok' changed shape"):
        rec.record(*args, None, {"ok": np.ones(2)}, numeric_extras=True)


class Mutating(hi.GravityCompensation):
    """Mutates what it is given: the simulator hands it copies."""

    def compute(self, t, q, v, f_meas=None):
        tau = super().compute(t, q, v, f_meas)
        q += 1.0
        v += 1.0
        if f_meas is not None:
            np.asarray(f_meas)[...] = 99.0
        return tau


def test_run_matches_reference_loop(planar):
    """A whole run (contacts, damping, obstacles, moving surface) equals the straightforward loop."""
    q0 = np.deg2rad([60, -90, -30.0])
    tip = planar.state(q0).tip_position
    wall = hi.Plane(point=tip + [0, 0.002, 0], normal=(0, 1, 0), stiffness=5e4, damping=40.0, friction=0.3)
    ball = hi.Sphere(center=tip + [0.03, 0.0, 0], radius=0.031, stiffness=1e4, velocity=(-0.01, 0, 0))
    obstacle = hi.Sphere(center=(0.5, 0.5, 0), radius=0.1, velocity=(0.1, 0, 0))
    sim = hi.Simulator(planar, [wall, ball], joint_damping=0.5, obstacles=[obstacle])
    ctrl = Mutating(planar, force=(0, -5, 0), damping=2.0)
    log = sim.run(ctrl, q0, duration=0.3, progress=False)
    # the reference: contact_forces as first written, plain Euler loop
    q, v = q0.copy(), np.zeros(3)
    F, tau_ext = reference_contact_forces(sim, q, v, 0.0)
    ctrl.reset()
    qs, Fs, taus = [], [], []
    for step in range(len(log)):
        t = step * 2e-3
        qs.append(q.copy())
        Fs.append(F.copy())
        tau = ctrl.compute(t, q.copy(), v.copy(), F.copy())
        taus.append(tau)
        for _ in range(2):
            a = pin.aba(planar.model, sim.data, q, v, tau + tau_ext - sim.joint_damping * v)
            v = v + 1e-3 * a
            q = pin.integrate(planar.model, q, 1e-3 * v)
            t += 1e-3
            F, tau_ext = reference_contact_forces(sim, q, v, t)
    np.testing.assert_array_equal(log.q, qs)
    np.testing.assert_array_equal(log.force_true, Fs)
    np.testing.assert_array_equal(log.tau, taus)
    assert np.abs(log.force_true).max() > 1.0  # it touched
    np.testing.assert_array_equal(log.force, np.full_like(log.force, 99.0))  # what the controller left there
    np.testing.assert_allclose(log.extras["obstacle0_center"][-1], obstacle.center_at(log.t[-1]))


def planned_rows(rng, n, k=2):
    """Rows whose keys, types and shapes stay put for a while, then change (the recorder's plan)."""
    solver = object()
    for j, (row, _, _) in enumerate(random_rows(rng, n, k)):
        errors = {"main": rng.normal(size=6), "active": np.asarray(float(j % 2)), "fortran": np.asfortranarray(
            rng.normal(size=(2, 3))), "strided": rng.normal(size=8)[::2]}
        extras = {"qp_ok": 1.0, "solution": solver, "qdd": rng.normal(size=3), "time": float(rng.uniform()),
                  "level": np.int64(j), "count": j, "flag": j % 2 == 0}
        if 20 <= j < 30:  # a key appears for a while (a contact switch), then goes
            extras["contact"] = rng.normal(size=3)
        if j == 35:  # a key missing for one row
            del errors["main"]
        if j == 40:  # the same keys, another order
            extras = dict(reversed(extras.items()))
        if 45 <= j < 50:  # a type changes (float -> NumPy scalar -> int), and a skipped object turns numeric
            extras["time"] = np.float64(j) if j % 2 else j
            extras["solution"] = 2.5
        if j == 55:  # one key swapped for another: same count, other keys
            extras["other"] = extras.pop("qdd")
        if j in (60, 61, 64):  # rows without errors or extras: NaN there, the plan skips them
            errors, extras = ({}, extras) if j < 64 else (errors, {})
        yield row, errors, extras


@pytest.mark.parametrize("capacity", [1, 7, 128])
def test_recorder_plan_matches_reference(rng, capacity):
    """Rows through the recorder's plan equal the value-by-value reference, through key, order and type
    changes and growth; objects in ``extras`` are skipped with ``numeric_extras`` as before."""
    ref, new = ReferenceRecorder(3, 3, 2, {}, capacity=capacity), LogRecorder(3, 3, 2, {}, capacity=capacity)
    for row, errors, extras in planned_rows(rng, 70):
        numeric = {key: val for key, val in extras.items() if isinstance(val, hi.sim.log._NUMERIC)}
        ref.append(**dict(row), errors={key: np.copy(val) for key, val in errors.items()}, extras=numeric)
        new.record(*row.values(), errors, extras, numeric_extras=True)
    a, b = ref.build(), new.build()
    assert_same_logs(a, b)
    assert np.isnan(b.extras["contact"][:20]).all() and np.isnan(b.extras["contact"][30:]).all()
    assert np.isnan(b.errors["main"][35]).all() and not np.isnan(b.errors["main"][36]).any()
    assert np.isnan(b.extras["solution"][:45]).all() and (b.extras["solution"][45:50] == 2.5).all()
    assert np.isnan(b.errors["main"][60:62]).all() and np.isnan(b.extras["qp_ok"][64]) and b.extras["qp_ok"][65] == 1
    new.put(new._extras, {"qp_ok": 7.0}, 66)  # put after held rows: the later write stays
    assert new.build().extras["qp_ok"][66] == 7.0


def test_recorder_plan_checks_shapes():
    """A shape change after the plan is made raises as without a plan."""
    rec = LogRecorder(2, 2, 1, {})
    q = np.zeros(2)
    args = (0.0, q, q, q, np.zeros(3), np.eye(3), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0.0)
    for _ in range(3):
        rec.record(*args, {"e": np.ones(2), "s": 1.0}, {"x": np.ones(3)}, numeric_extras=True)
    for errors, extras in (({"e": np.ones(3), "s": 1.0}, None), ({"e": np.ones(2), "s": np.ones(1)}, None),
                           ({"e": np.ones(2), "s": 1.0}, {"x": np.ones((3, 1))})):
        with pytest.raises(ValueError, match="changed shape"):
            rec.record(*args, errors, extras, numeric_extras=True)
    assert len(rec.build()) == 3


class Diagnosed:
    """Wraps a controller; its ``last`` gets a key for a while, loses one, changes a type, and has
    events; ``seen`` keeps copies of what the simulator was given."""

    def __init__(self, inner):
        self.inner, self.seen, self.last = inner, [], None

    def reset(self):
        self.inner.reset()
        self.seen.clear()
        self.last = None

    def compute(self, t, q, v, f_meas):
        tau = self.inner.compute(t, q, v, f_meas)
        last, j = self.inner.last, len(self.seen)
        errors, extras = dict(last.errors), dict(last.extras)
        if 10 <= j < 20:
            extras["contact_switch"] = float(j)
            errors["extra_error"] = np.full(2, float(j))
        if j == 25:
            del errors[next(iter(errors))]
        if j == 30:
            extras["qp_feasible"] = np.float64(extras.get("qp_feasible", 1.0))
        events = (f"switch {j}",) if j in (10, 20) else ()
        self.last = hi.ControlStep(t=last.t, tau=last.tau, errors=errors, force_desired=last.force_desired,
                                   extras=extras, events=last.events + events)
        self.seen.append((copy_series(errors), copy_series(extras), self.last.events))
        return tau


def copy_series(values):
    return {key: (np.copy(val) if isinstance(val, np.ndarray) else val) for key, val in values.items()}


@pytest.mark.parametrize("controller", ["ahic", "exhic"])
def test_run_logs_diagnostics_as_reference(controller):
    """A run's errors/extras/events (AHIC family: StackSolution objects among the extras) equal the
    value-by-value reference, with keys appearing, vanishing and changing type mid-run."""
    sc = hi.scenarios.build("panda_wipe", controller=controller)
    ctrl = Diagnosed(sc.controller)
    log = sc.simulator().run(ctrl, sc.q0, sc.v0, duration=0.08, progress=False)
    assert len(ctrl.seen) == len(log) == 40
    ref = ReferenceRecorder(sc.robot.nq, sc.robot.nv, 1, {}, capacity=8)
    events = []
    for j, (errors, extras, ev) in enumerate(ctrl.seen):
        row = {name: getattr(log, name)[j] for name in hi.sim.log._ARRAYS}
        numeric = {key: val for key, val in extras.items() if isinstance(val, hi.sim.log._NUMERIC)}
        ref.append(**row, errors=errors, extras=numeric)
        events.extend(ev)
    assert_same_logs(ref.build(), log)
    assert log.meta["events"] == events and "switch 10" in events
    assert "extra_error" in log.errors and "contact_switch" in log.extras
    if controller == "ahic":
        assert any(isinstance(val, hi.qp.StackSolution) for val in ctrl.inner.last.extras.values())


def test_callback_may_keep_the_state(planar):
    """The state handed to a callback is not changed afterwards (the loop updates v in place only
    without a callback), and a run with a callback logs the same numbers as one without."""
    q0 = np.deg2rad([60, -90, -30.0])
    tip = planar.state(q0).tip_position
    sim = hi.Simulator(planar, [hi.Plane(point=tip + [0, 0.002, 0], normal=(0, 1, 0), stiffness=5e4, damping=40.0)])
    ctrl = hi.GravityCompensation(planar, force=(0, -5, 0), damping=2.0)
    kept = []
    log = sim.run(ctrl, q0, duration=0.1, progress=False, callback=lambda t, q, v: kept.append((q, v)))
    np.testing.assert_array_equal(np.array([q for q, _ in kept]), log.q)
    np.testing.assert_array_equal(np.array([v for _, v in kept]), log.v)
    plain = sim.run(ctrl, q0, duration=0.1, progress=False)
    for name in hi.sim.log._ARRAYS[:-1]:
        np.testing.assert_array_equal(getattr(plain, name), getattr(log, name))
    assert np.abs(log.v).max() > 0.0


@pytest.mark.parametrize("callback", [False, True])
def test_flat_joint_update_equals_pinocchio_integrate(callback):
    """Revolute joints: q⁺ = q + Δt·v⁺ in the compiled Euler step gives the states of
    ``pinocchio.integrate`` bit for bit (also with a callback, which gets fresh arrays)."""
    sc = hi.scenarios.build("panda_wipe", duration=0.2)
    logs, seen = [], []
    for flat in (True, False):
        sim = sc.simulator()
        assert sim._flat_q
        sim._flat_q = flat
        kept = []
        cb = (lambda t, q, v, kept=kept: kept.append(q)) if callback else None
        logs.append(sim.run(sc.controller, sc.q0, sc.v0, duration=0.2, progress=False, callback=cb))
        seen.append(kept)
    np.testing.assert_array_equal(logs[0].q, logs[1].q)
    np.testing.assert_array_equal(logs[0].v, logs[1].v)
    np.testing.assert_array_equal(logs[0].force_true, logs[1].force_true)
    if callback:  # every q the callback kept is its own array, as the log's row
        np.testing.assert_array_equal(np.array(seen[0]), logs[0].q)
        assert len({id(q) for q in seen[0]}) == len(seen[0])


@pytest.mark.parametrize("controller", ["ahic", "ahic_self_motion", "adaptive", "exhic"])
def test_a_reset_controller_repeats_its_run_exactly(controller):
    """``reset()`` (which ``Simulator.run`` calls) forgets the warm starts too: the same controller
    run twice gives the same log bit for bit."""
    sc = hi.scenarios.build("panda_wipe", duration=0.1, controller=controller)
    a = sc.simulator().run(sc.controller, sc.q0, sc.v0, duration=0.1, progress=False)
    b = sc.simulator().run(sc.controller, sc.q0, sc.v0, duration=0.1, progress=False)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.q, b.q)


def small_layout():
    """A layout with each kind of item: arrays (one 0-d, sharing a constant entry), floats, an object."""
    errors = [("e", 0, (2,), "array"), ("flag", 5, (), "array")]
    extras = [("x", 2, (3,), "array"), ("obj", 0, (), "object"), ("c", 5, (), "float"), ("safe_mode", 6, (), "float")]
    template = np.zeros(7)
    template[5] = 1.0
    return hi.DiagnosticsLayout(errors, extras, template, lambda values, tag: (f"object {tag} {values[0]:g}",))


def test_packed_step_unpacks_on_first_read():
    """A packed ControlStep's dicts are the layout's items of its vector, made at the first read (repr
    does not unpack it); after a read or an assignment the step is an ordinary one."""
    layout = small_layout()
    values = layout.new_values()
    values[:5] = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert layout.template[0] == 0.0  # a copy
    step = hi.ControlStep.packed(0.5, np.ones(2), layout, values, lazy=(7,))
    assert "object 7 1" in repr(step) and step._packed is not None
    errors = step.errors
    assert step._packed is None and list(errors) == ["e", "flag"]
    np.testing.assert_array_equal(errors["e"], [1.0, 2.0])
    assert errors["flag"].shape == () and errors["flag"] == 1.0
    extras = step.extras
    assert list(extras) == ["x", "obj", "c", "safe_mode"]
    np.testing.assert_array_equal(extras["x"], [3.0, 4.0, 5.0])
    assert extras["obj"] == "object 7 1" and type(extras["c"]) is float and extras["safe_mode"] == 0.0
    other = hi.ControlStep.packed(0.5, np.ones(2), layout, layout.new_values(), lazy=(1,))
    other.extras = {"mine": 1.0}
    assert other._packed is None and other.extras == {"mine": 1.0} and list(other.errors) == ["e", "flag"]


@pytest.mark.parametrize("items", [
    ([("e", 0, (2,), "array")], []),  # no safe_mode
    ([("e", 6, (2,), "array")], [("safe_mode", 0, (), "float")]),  # past the end
    ([("e", 0, (2,), "float")], [("safe_mode", 0, (), "float")]),  # a float of shape (2,)
])
def test_layout_refuses_bad_items(items):
    with pytest.raises(ValueError, match=r"safe_mode|bad layout item"):
        hi.DiagnosticsLayout(*items, np.zeros(7))


@pytest.mark.parametrize("capacity", [1, 4, 64])
def test_recorder_logs_packed_rows_as_their_dicts(rng, capacity):
    """Packed rows (two layouts) mixed with dict rows, through growth and a partial build, give the
    log of the same rows given as dicts; a packed series of another shape raises."""
    a = small_layout()
    b = hi.DiagnosticsLayout([("e", 0, (2,), "array")], [("late", 2, (2, 2), "array"), ("safe_mode", 6, (), "float")],
                             np.zeros(7))
    ref, new = ReferenceRecorder(3, 3, 2, {}, capacity=8), LogRecorder(3, 3, 2, {}, capacity=capacity)
    for j, (row, _, _) in enumerate(random_rows(rng, 30)):
        layout = a if j % 3 else b
        values = rng.normal(size=7)
        step = hi.ControlStep.packed(row["t"], row["tau"], layout, values, lazy=(j,))
        if j % 5 == 4:  # a dict row now and then, with a key of its own
            errors, extras = {"e": rng.normal(size=2), "own": float(j)}, {"x": rng.normal(size=3)}
            new.record(*row.values(), errors, extras, numeric_extras=True)
        else:
            new.record(*row.values(), packed=step._packed)
            errors, extras = step.errors, {k: v for k, v in step.extras.items() if k != "obj"}
        ref.append(**row, errors=copy_series(errors), extras=copy_series(extras))
        if j == 17:
            assert_same_logs(ref.build("partial"), new.build("partial"))
    assert_same_logs(ref.build(), new.build())
    bad = hi.DiagnosticsLayout([("e", 0, (3,), "array")], [("safe_mode", 6, (), "float")], np.zeros(7))
    with pytest.raises(ValueError, match="changed shape"):
        new.record(*row.values(), packed=(bad, np.zeros(7)))


def test_compute_completes_a_packed_step_in_place():
    """ControllerBase.compute writes safe_mode into the packed vector of this step and keeps it
    packed; a kept (earlier) packed step is not changed: its entries go into a new record."""

    class Packed(hi.GravityCompensation):
        layout = small_layout()

        def _compute(self, t, q, v, forces):
            if t >= 0.5:  # keeps the last record
                return np.zeros(3)
            tau = super()._compute(t, q, v, forces)
            self._last = hi.ControlStep.packed(t, tau, self.layout, self.layout.new_values(), lazy=(0,))
            return tau

    robot = hi.load_robot("planar_3r")
    ctrl = Packed(robot)
    q = np.deg2rad([30.0, 20.0, 10.0])
    ctrl.compute(0.0, q, np.zeros(3))
    first = ctrl.last
    assert first._packed is not None and first._packed[1][6] == 0.0 and first.t == 0.0
    first._packed[1][6] = 5.0  # so that the copy shows where it came from
    ctrl.compute(1.0, q, np.zeros(3))
    assert ctrl.last is not first and ctrl.last.t == 1.0 and first.t == 0.0
    assert ctrl.last.extras["safe_mode"] == 0.0 and first.extras["safe_mode"] == 5.0
    np.testing.assert_array_equal(ctrl.last.errors["e"], first.errors["e"])


class Public:
    """A plain object delegating to a library controller through its public ``compute``."""

    def __init__(self, inner):
        self.inner = inner

    def reset(self):
        self.inner.reset()

    @property
    def last(self):
        return self.inner.last

    def compute(self, t, q, v, f_meas):
        return self.inner.compute(t, q, v, f_meas)


class Unpacking(Public):
    """:class:`Public`, reading ``last.errors`` after each step (a packed step becomes an ordinary one,
    logged from its dicts)."""

    packed_steps = 0

    def compute(self, t, q, v, f_meas):
        tau = self.inner.compute(t, q, v, f_meas)
        if self.inner.last._packed is not None:  # the compiled step's record (the reference path's is not)
            self.packed_steps += 1
            self.inner.last.errors  # noqa: B018 - unpacks it
        return tau


def _assert_same_log(packed, plain, min_series):
    """Two logs equal series by series, in the same order, timings aside (≥ min_series errors and extras)."""
    timings = {"step_time", "solve_time"} | {k for k in plain.extras if k.endswith("_time")}
    for name in hi.sim.log._ARRAYS:
        if name != "step_time":
            np.testing.assert_array_equal(getattr(packed, name), getattr(plain, name))
    for group in ("errors", "extras"):
        a, b = getattr(packed, group), getattr(plain, group)
        assert list(a) == list(b) and len(a) >= min_series
        for key in a:
            if key not in timings:
                np.testing.assert_array_equal(a[key], b[key])


@pytest.mark.parametrize("controller", ["ahic", "ahic_self_motion", "adaptive"])
def test_packed_diagnostics_log_as_their_dicts(controller):
    """The AHIC family's compiled steps hand the simulator packed records; their log equals that of
    the same steps unpacked (timings aside), in the same series order."""
    sc = hi.scenarios.build("panda_wipe", controller=controller)
    sim = sc.simulator()
    packed = sim.run(sc.controller, sc.q0, sc.v0, duration=0.1, progress=False)
    unpacking = Unpacking(sc.controller)
    plain = sim.run(unpacking, sc.q0, sc.v0, duration=0.1, progress=False)
    assert unpacking.packed_steps >= 49  # all of the 50 but, for the self-motion family, the first
    _assert_same_log(packed, plain, 4)
    assert packed.extras["level1_qp"].shape == (50,) and not np.isnan(packed.extras["level0_residual"]).any()


def _exhic_approach():
    """The planar arm's ExHIC moving its tip 1 cm down onto a plane 2 mm under it: free motion, then contact."""
    robot = hi.load_robot("planar_3r")
    q0 = np.deg2rad([60, -90, -30.0])
    tip = robot.state(q0).tip_position
    plane = hi.Plane(point=tip - [0, 0.002, 0], normal=(0, 1, 0), stiffness=2e4)
    path = hi.trajectories.Polyline([tip, tip - [0, 0.01, 0]], [0.2])
    ctrl = hi.ExHIC(robot, trajectory=path, task="xy", surface=plane, force=5.0,
                    contact=hi.ContactSwitch(mode="auto", on=1.0, off=0.2, dwell=0.05))
    return hi.Simulator(robot, [plane]), ctrl, q0, None, 0.4


def _exhic_wipe():
    sc = hi.scenarios.build("panda_wipe", controller="exhic")
    return sc.simulator(), sc.controller, sc.q0, sc.v0, 0.1


@pytest.mark.parametrize("case", [_exhic_approach, _exhic_wipe])
def test_exhic_packed_diagnostics_log_as_their_dicts(case):
    """ExHIC's steps hand the simulator packed records (one layout per contact mode); the log equals
    that of the same steps unpacked (timings aside), in the same series order, across the mode switch."""
    sim, ctrl, q0, v0, duration = case()
    packed = sim.run(ctrl, q0, v0, duration=duration, progress=False)
    unpacking = Unpacking(ctrl)
    plain = sim.run(unpacking, q0, v0, duration=duration, progress=False)
    assert unpacking.packed_steps == len(plain.t)
    _assert_same_log(packed, plain, 5)
    if case is _exhic_approach:  # both layouts were logged: free motion, then contact
        assert set(np.unique(packed.extras["mode"])) == {0.0, 1.0}
        assert packed.meta["events"]


def _wipe_case():
    sc = hi.scenarios.build("panda_wipe", duration=0.3)
    return sc.simulator, sc.controller, sc.q0, sc.v0, 0.3


def _drop_case():
    """The planar arm pushed down onto a plane 3 mm under its tip: free, then in contact."""
    robot = hi.load_robot("planar_3r")
    q0 = np.deg2rad([60, -90, -30.0])
    tip = robot.state(q0).tip_position
    plane = hi.Plane(point=tip - [0, 0.003, 0], normal=(0, 1, 0), stiffness=2e4, damping=30.0, friction=0.3)
    ctrl = hi.GravityCompensation(robot, force=(1.0, -8.0, 0), damping=2.0)
    return (lambda: hi.Simulator(robot, [plane])), ctrl, q0, None, 0.4


@pytest.mark.parametrize("case", [_wipe_case, _drop_case])
@pytest.mark.parametrize("sensor", ["ideal", "noisy"])
def test_tip_plane_stepper_equals_the_general_loop(case, sensor):
    """The one-call-per-period physics (flat joints, planes on the tip, no damping) gives the general
    loop's log bit for bit: in contact with friction (the wipe), and from free motion into contact;
    with an ideal or a noisy, filtered sensor."""
    make, ctrl, q0, v0, T = case()
    logs = []
    for fast in (True, False):
        sim = make()
        if sensor == "noisy":
            sim.sensor = hi.ForceSensor(noise_std=0.5, cutoff_hz=200.0, seed=3)
        assert sim._tip_plane_stepper(sim.dt, sim.substeps_per_control) is not None
        if not fast:
            sim._tip_plane_stepper = lambda dt, nsub: None
        logs.append(sim.run(ctrl, q0, v0, duration=T, progress=False))
    a, b = logs
    for name in ("q", "v", "tau", "force", "force_true", "tip_position"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    touching = (a.force_true[:, 0] != 0).any(axis=1)
    assert touching.any() and (case is _wipe_case or not touching.all())


def test_tip_plane_stepper_applies_only_to_its_case(planar):
    """Joint damping, a sphere or a second contact point takes the general loop."""
    plane = hi.Plane(point=(0, -0.1, 0), normal=(0, 1, 0), stiffness=1e4, damping=10.0)
    assert hi.Simulator(planar, [plane])._tip_plane_stepper(1e-3, 2) is not None
    assert hi.Simulator(planar, [plane], joint_damping=0.1)._tip_plane_stepper(1e-3, 2) is None
    assert hi.Simulator(planar, [plane, hi.Sphere(center=(0, 1, 0), radius=0.1)])._tip_plane_stepper(1e-3, 2) is None
    two = [hi.ContactPoint(), hi.ContactPoint(frame=planar.model.frames[planar.tip_id].name, offset=(0.01, 0, 0))]
    assert hi.Simulator(planar, [plane], contact_points=two)._tip_plane_stepper(1e-3, 2) is None


@pytest.mark.parametrize("controller", ["ahic", "exhic"])
def test_library_controller_step_skips_only_the_input_checks(controller):
    """The loop calls a library controller's ``_compute_checked`` (its state is finite float64 already):
    the run equals the one through ``compute`` bit for bit; a subclass with its own ``compute`` gets
    its ``compute``."""
    sc = hi.scenarios.build("panda_wipe", duration=0.1, controller=controller)
    sim = sc.simulator()
    direct = sim.run(sc.controller, sc.q0, sc.v0, duration=0.1, progress=False)
    public = sim.run(Public(sc.controller), sc.q0, sc.v0, duration=0.1, progress=False)
    for name in ("q", "v", "tau", "force_true"):
        np.testing.assert_array_equal(getattr(direct, name), getattr(public, name))

    calls = []

    class Own(type(sc.controller)):
        def compute(self, t, q, v, f_meas=None):
            calls.append(t)
            return super().compute(t, q, v, f_meas)

    own = Own.__new__(Own)
    own.__dict__.update(sc.controller.__dict__)
    sim.run(own, sc.q0, sc.v0, duration=0.02, progress=False)
    assert len(calls) == 10
    patched = sc.controller  # an instance attribute counts too
    patched.compute = lambda t, q, v, f_meas=None: calls.append(t) or np.zeros(sc.robot.nv)
    sim.run(patched, sc.q0, sc.v0, duration=0.02, progress=False)
    assert len(calls) == 20
