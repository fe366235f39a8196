"""Collision geometry and distances (issue 20, points 1–3): coal through Pinocchio; the distance, its rate and
its drift checked by finite differences, with a moving, rotating obstacle."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
import oracles
from hybrid_impedance.errors import InvalidParameter, ModelError
from hybrid_impedance.model.collision import SHAPES, CollisionModel, Obstacle

try:
    import coal
except ImportError:  # pragma: no cover
    import hppfcl as coal


def _sweep(t: float):
    """A box crossing the workspace while turning about z: (pose, twist, twist rate) at t."""
    w = np.array([0.0, 0.0, 0.5])
    p = np.array([0.45 + 0.1 * t, -0.1 + 0.3 * t + 0.2 * t * t, 0.45])
    M = pin.SE3(pin.utils.rotate("z", 0.5 * t), p)
    return M, np.concatenate([[0.1, 0.3 + 0.4 * t, 0.0], w]), np.concatenate([[0.0, 0.4, 0.0], np.zeros(3)])


@pytest.fixture(scope="module")
def panda_model():
    R = hi.load_robot("panda")
    return R, CollisionModel(R, [Obstacle("box", coal.Box(0.2, 0.2, 0.2), _sweep),
                                 Obstacle("ball", coal.Sphere(0.08), pin.SE3(np.eye(3), np.array([0.3, 0.3, 0.6])))])


def test_pairs_are_links_against_obstacles_and_filtered_self_pairs(panda_model):
    R, cm = panda_model
    links = cm.links
    assert all(isinstance(g.geometry, SHAPES) for g in cm.geometry.geometryObjects)  # meshes → convex hulls
    assert not any(n.startswith("panda_link0") for n in links)  # fixed to the base: never moves
    obstacle = [p for p, k in zip(cm.pairs, cm.kinds, strict=True) if k == "obstacle"]
    assert len(obstacle) == 2 * len(links)
    model = R.model
    joint = {g.name: g.parentJoint for g in cm.geometry.geometryObjects}
    for a, b in (p for p, k in zip(cm.pairs, cm.kinds, strict=True) if k == "self"):
        ja, jb = joint[a], joint[b]
        assert ja != jb and model.parents[ja] != jb and model.parents[jb] != ja  # never adjacent
    no_srdf = CollisionModel(R, srdf=False)
    assert 0 < cm.kinds.count("self") < no_srdf.kinds.count("self")  # the SRDF disables some more
    assert CollisionModel(R, self_collision=False).pairs == ()


def test_distance_rate_is_the_derivative_of_the_distance(panda_model):
    """ḋ = J q̇ + nᵀ v₂ against central differences along q(t) = q ⊕ q̇ t with the box moving, every pair."""
    R, cm = panda_model
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(4):
        q, v, t = R.random_configuration(rng), rng.normal(0.0, 0.6, R.nv), float(rng.uniform(0.0, 0.5))
        D = cm.distances(q, v, t)
        plus = cm.distances(R.integrate(q, h * v), v, t + h).d
        minus = cm.distances(R.integrate(q, -h * v), v, t - h).d
        fd = (plus - minus) / (2 * h)
        np.testing.assert_allclose(D.d_dot, fd, atol=2e-5 * (1.0 + np.abs(fd).max()))
        # J alone (a fixed obstacle's pairs): ḋ = J q̇
        fixed = [i for i, (_, b) in enumerate(cm.pairs) if b == "ball"]
        np.testing.assert_allclose(D.J[fixed] @ v, D.d_dot[fixed], atol=1e-12)


def test_distance_terms_match_the_per_body_oracle(panda_model):
    """J, ḋ and h of ``model.kernels.distance_terms`` (world-frame Jacobian and its derivative) against the written-out
    per-body version with LOCAL_WORLD_ALIGNED Jacobians and classical accelerations (tests/oracles.py), a moving and
    turning box, a ball and the self pairs; and a capsule arm (round shapes: the ṅ term)."""
    R, cm = panda_model
    rng = np.random.default_rng(11)
    for model in (cm, CollisionModel.capsules(R, 0.05, [Obstacle("ball", coal.Sphere(0.1),
                                                                 pin.SE3(np.eye(3), np.array([0.4, 0.0, 0.5])))])):
        for _ in range(3):
            q, v, t = R.random_configuration(rng), rng.normal(0.0, 1.0, R.nv), float(rng.uniform(0.0, 0.5))
            D = model.distances(q, v, t)
            d, J, d_dot, drift = oracles.collision_distance_terms(model, q, v, t)
            np.testing.assert_array_equal(D.index, np.arange(len(model)))
            np.testing.assert_allclose(D.d, d, rtol=0, atol=1e-12)
            np.testing.assert_allclose(D.J, J, rtol=0, atol=1e-10)
            np.testing.assert_allclose(D.d_dot, d_dot, rtol=0, atol=1e-10)
            np.testing.assert_allclose(D.drift, drift, rtol=0, atol=1e-9 * (1 + np.abs(drift).max()))


@pytest.mark.parametrize("step", [0.02, 0.3])
def test_near_pairs_are_those_of_all_pairs_within_the_threshold_whatever_came_before(panda_model, step):
    """``near`` (the broad phase's bound, coal on the pairs it keeps) gives exactly the pairs of ``distances`` with
    d < threshold and their values, along a random walk of small and large joint steps with the box moving, and a
    fresh model given the last state alone gives the same (the bound is conservative: no near pair is missed)."""
    R, cm = panda_model
    obstacles = list(cm.obstacles)
    walker = CollisionModel(R, obstacles)
    rng = np.random.default_rng(5)
    q = R.random_configuration(rng)
    computed, total = 0, 0
    for i in range(40):
        q = R.integrate(q, rng.normal(0.0, step, R.nv))
        q = np.clip(q, R.model.lowerPositionLimit, R.model.upperPositionLimit)
        v, t = rng.normal(0.0, 0.5, R.nv), 0.01 * i
        thr = 0.15
        N = walker.near(q, v, t, thr)
        D = cm.distances(q, v, t)
        want = np.flatnonzero(D.d < thr)
        np.testing.assert_array_equal(N.index, want)
        assert N.pairs == tuple(cm.pairs[k] for k in want)
        np.testing.assert_allclose(N.d, D.d[want], rtol=0, atol=1e-12)  # (coal's GJK warm start: rounding)
        np.testing.assert_allclose(N.p1, D.p1[want], rtol=0, atol=1e-12)
        np.testing.assert_allclose(N.n, D.n[want], rtol=0, atol=1e-8)
        np.testing.assert_allclose(N.J, D.J[want], rtol=0, atol=1e-8)
        np.testing.assert_allclose(N.drift, D.drift[want], rtol=0, atol=1e-7 * (1 + np.abs(D.drift).max()))
        computed += int(walker._default.active.sum())
        total += len(cm)
    fresh = CollisionModel(R, obstacles).near(q, v, t, thr)
    np.testing.assert_array_equal(fresh.index, N.index)
    np.testing.assert_allclose(fresh.J, N.J, rtol=0, atol=1e-8)
    if step == 0.02:
        assert computed < 0.6 * total  # small steps: the broad phase skips most pairs


def test_near_bounds_bound_the_rows_of_near(panda_model):
    """``near_bounds`` gives the pairs and distances of ``near`` and bounds of their rows: |J| ≤ weights, |ḋ| ≤ rate,
    |h| ≤ drift (fast random states, a moving and turning box, flat-faced hulls and round capsules)."""
    R, cm = panda_model
    capsules = CollisionModel.capsules(R, 0.04, list(cm.obstacles))
    rng = np.random.default_rng(21)
    for model in (cm, capsules):
        for _ in range(25):
            q, v, t = R.random_configuration(rng), rng.normal(0.0, 2.0, R.nv), float(rng.uniform(0.0, 0.5))
            B = model.near_bounds(q, v, t, 0.3)
            N = model.near(q, v, t, 0.3)
            np.testing.assert_array_equal(B.index, N.index)
            np.testing.assert_array_equal(B.d, N.d)
            assert np.all(np.abs(N.J) <= B.weights + 1e-12)
            assert np.all(np.abs(N.d_dot) <= B.rate + 1e-12)
            assert np.all(np.abs(N.drift) <= B.drift + 1e-9), np.max(np.abs(N.drift) - B.drift)


def test_certified_rows_bound_the_exact_rows():
    """``qp.kernels.certified_clearance_rows``' l_max bounds ``clearance_rows``' l for every rate within ±rate and
    drift within ±drift (the horizon and the viable rule), and is infinite within 1 mm."""
    from hybrid_impedance.qp import kernels as K

    rng = np.random.default_rng(3)
    d = rng.uniform(0.0, 0.3, 400)
    d[:5] = 1e-4
    rate, drift = rng.uniform(0.0, 3.0, 400), rng.uniform(0.0, 50.0, 400)
    for brake in (np.inf, 5.0):
        l_max = K.certified_clearance_rows(d, rate, drift, 0.02, brake, 0.05, np.empty(400))
        assert np.all(np.isinf(l_max[:5]))
        for _ in range(20):
            d_dot = rate * rng.uniform(-1.0, 1.0, 400)
            h = drift * rng.uniform(-1.0, 1.0, 400)
            l = K.clearance_rows(d, d_dot, h, 0.02, brake, 0.05, np.empty(400))
            assert np.all(l <= l_max)


def test_reach_weights_bound_the_distance_rate(panda_model):
    """The broad phase's weight of each pair and joint bounds |∂d/∂q_i| (random configurations, every pair, the
    fixed ball's pairs), and a joint that moves both of a self pair's bodies has weight 0."""
    R, _ = panda_model
    cm = CollisionModel(R, [Obstacle("ball", coal.Sphere(0.08), pin.SE3(np.eye(3), np.array([0.3, 0.3, 0.6])))])
    w = cm._consts[:, : R.nv]
    rng = np.random.default_rng(8)
    for _ in range(10):
        D = cm.distances(R.random_configuration(rng))
        assert np.all(np.abs(D.J) <= w + 1e-12)
    for k, kind in enumerate(cm.kinds):
        if kind == "self":
            assert w[k, 0] == 0.0  # joint 1 turns both links together


def _radius(shape):
    return float(shape.radius) if isinstance(shape, coal.Sphere | coal.Capsule) else None


def _frozen_points(R, cm, D, k, q, t):
    """Pair k's centre points (the witness points moved in by a sphere's or capsule's radius) held fixed in their
    bodies: a function (q, t) -> (c1, c2), and whether both shapes are round."""
    a, b = cm._pairs[k]
    geo = cm.geometry.geometryObjects
    data = R.model.createData()
    pin.forwardKinematics(R.model, data, q)
    n = D.n[k]
    locals_, radii = [], []
    for gid, p, sign in ((a, D.p1[k], -1.0), (b, D.p2[k], 1.0)):
        rho = _radius(geo[gid].geometry)
        radii.append(rho)
        c = p + sign * (rho or 0.0) * n
        if gid in cm._obstacle_ids:
            o = cm.obstacles[cm._obstacle_ids.index(gid)]
            locals_.append(("obstacle", o, o.at(t)[0].actInv(c)))
        else:
            j = geo[gid].parentJoint
            locals_.append(("joint", j, data.oMi[j].actInv(c)))

    def points(qs, ts):
        pin.forwardKinematics(R.model, data, qs)
        return [who.at(ts)[0].act(r) if kind == "obstacle" else data.oMi[who].act(r) for kind, who, r in locals_]

    return points, radii[0] is not None and radii[1] is not None


def _check_drift(R, cm, q, v, t):
    """h against nested central differences of nᵀ(ċ₂ − ċ₁) along q ⊕ q̇ s, t + s (positions only), with n the
    normal of the centre points for two round shapes and held for a flat one: an oracle sharing no formula."""
    D = cm.distances(q, v, t)
    e, s = 1e-6, 1e-4
    checked = 0
    for k in range(len(cm)):
        if abs(D.d[k]) < 1e-3:
            continue
        points, curved = _frozen_points(R, cm, D, k, q, t)
        n0 = D.n[k]

        def phi(u, points=points, curved=curved, n0=n0):
            c1m, c2m = points(R.integrate(q, (u - e) * v), t + u - e)
            c1p, c2p = points(R.integrate(q, (u + e) * v), t + u + e)
            rel = ((c2p - c1p) - (c2m - c1m)) / (2 * e)
            gap = 0.5 * ((c2m - c1m) + (c2p - c1p))
            n = gap / np.linalg.norm(gap) if curved else n0
            return n @ rel

        fd = (phi(s) - phi(-s)) / (2 * s)
        assert D.drift[k] == pytest.approx(fd, rel=1e-4, abs=1e-6), (cm.pairs[k], D.drift[k], fd)
        checked += 1
    return checked


def test_drift_is_the_second_derivative_of_the_centre_point_model(panda_model):
    """Flat-faced shapes (the Panda's hulls, a turning and accelerating box) and round ones (a planar arm's
    capsules against a moving sphere: the normal turns)."""
    R, cm = panda_model
    rng = np.random.default_rng(9)
    assert _check_drift(R, cm, R.random_configuration(rng), rng.normal(0.0, 0.8, R.nv), 0.2) > 20
    planar = hi.load_robot("planar_3r")

    def ball(t):
        return pin.SE3(np.eye(3), np.array([1.0 - 0.2 * t, 0.9, 0.0])), np.array([-0.2, 0, 0, 0, 0, 0.3])

    round_cm = CollisionModel.capsules(planar, 0.05, [Obstacle("ball", coal.Sphere(0.08), ball)])
    assert round_cm.kinds.count("obstacle") == 3 and round_cm.kinds.count("self") == 1  # links 1 and 3
    assert _check_drift(planar, round_cm, np.array([0.4, 0.6, -0.5]), np.array([0.8, -0.6, 1.1]), 0.3) == 4


def test_penetration_is_a_negative_distance():
    R = hi.load_robot("panda")
    pose = R.frame_pose(R.neutral(), "panda_link4")  # a ball centred in the elbow
    cm = CollisionModel(R, [Obstacle("ball", coal.Sphere(0.05), pin.SE3(np.eye(3), pose.translation))],
                        self_collision=False)
    D = cm.distances(R.neutral())
    i = D.pairs.index(("panda_link4_0", "ball"))
    assert D.d[i] < -0.02 and D.d[D.closest()] <= D.d[i]  # inside link 4 (link 3's hull reaches it too)
    np.testing.assert_allclose(D.p2[i] - D.p1[i], D.d[i] * D.n[i], atol=1e-9)
    far = D.pairs.index(("panda_link7_0", "ball"))
    assert D.d[far] > 0.05


def test_capsules_along_the_chain_and_clear_errors():
    R = hi.load_robot("planar_3r")
    with pytest.raises(ModelError, match=r"no collision geometry.*capsules"):
        CollisionModel(R)
    cm = CollisionModel.capsules(R, 0.05, [Obstacle("post", coal.Cylinder(0.1, 1.0),
                                                     pin.SE3(np.eye(3), np.array([1.2, 1.0, 0.0])))])
    assert len(cm.links) == 3 and all(isinstance(g.geometry, coal.Capsule) for g in cm.geometry.geometryObjects[:3])
    D = cm.distances(np.zeros(3))
    # at q = 0 the arm lies along x from 0 to 2.2 m: the post's axis at (1.2, 1.0) is 1 m away from link 2's axis
    i = D.closest("obstacle")
    assert D.d[i] == pytest.approx(1.0 - 0.1 - 0.05, abs=1e-9)
    with pytest.raises(InvalidParameter, match="convex coal shape"):
        Obstacle("plane", coal.Plane(np.array([0.0, 0, 1]), 0.0))
    with pytest.raises(InvalidParameter, match="unique names"):
        CollisionModel.capsules(R, 0.05, [Obstacle("a", coal.Sphere(0.1)), Obstacle("a", coal.Sphere(0.1))])
    with pytest.raises(InvalidParameter, match=r"\(SE3, twist"):
        CollisionModel.capsules(R, 0.05, [Obstacle("m", coal.Sphere(0.1), lambda t: 1.0)])


def _reach_through(limits=None, tasks=()):
    """AHIC drives the Panda's tip 35 cm straight through a box in 1.5 s; the smallest arm–box distance."""
    from hybrid_impedance import tasks as T
    from hybrid_impedance.trajectories import Polyline

    R = hi.load_robot("panda")
    q0 = np.array([0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785])
    tip0 = R.tip_pose(q0).translation
    box = Obstacle("box", coal.Box(0.1, 0.4, 0.4), pin.SE3(np.eye(3), tip0 + np.array([0.2, 0.0, 0.0])))
    cm = CollisionModel(R, [box], self_collision=False)
    main = T.HybridTask(R, kind="pose", trajectory=Polyline([tip0, tip0 + np.array([0.35, 0.0, 0.0])], [1.5]),
                        mass=2.0, damping=60.0, stiffness=400.0)
    extra = [[t(cm)] for t in tasks]
    ctrl = hi.AHIC(R, main, [*extra, [T.PostureTask(q0)]],
                   limits=hi.Limits(collisions=cm, safety_distance=0.03) if limits else hi.Limits())
    log = hi.Simulator(R).run(ctrl, q0, duration=2.0, progress=False)
    return min(float(cm.distances(q).d.min()) for q in log.q[::4]), log


@pytest.mark.slow
def test_the_safety_rows_keep_every_pair_above_the_safety_distance():
    """The hard inequality of docs/theory.md §9.2 on every level: the tip is driven into a box; with the rows
    the arm stops at d_s = 3 cm (to 1 mm), without them it goes 9 cm deep."""
    free, _ = _reach_through(limits=False)
    safe, log = _reach_through(limits=True)
    assert free < -0.05
    assert safe >= 0.03 - 1e-3
    assert np.all(np.abs(log.tau) <= hi.load_robot("panda").tau_max + 1e-9)


@pytest.mark.slow
def test_collision_task_on_a_level_keeps_the_elbow_off_a_ball_in_the_null_space():
    """SOCA with coal: the tip held, a posture below swings the elbow into a ball (4 cm deep without avoidance);
    a CollisionTask on the level between keeps it off, in the null space of the tip task."""
    from hybrid_impedance import tasks as T

    R = hi.load_robot("panda")
    q0 = np.array([0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785])
    goal = q0 + np.array([-0.8, 0.0, 1.2, 0.0, 0.0, 0.0, 0.0])
    elbow = R.frame_pose(q0, "panda_link4").translation
    cm = CollisionModel(R, [Obstacle("ball", coal.Sphere(0.03), pin.SE3(np.eye(3), elbow + np.array([0, -0.165, 0])))],
                        self_collision=False)
    d0 = float(cm.distances(q0).d.min())

    def run(levels):
        main = T.HybridTask(R, kind="pose", mass=2.0, damping=60.0, stiffness=400.0)
        ctrl = hi.AHIC(R, main, [*levels, [T.PostureTask(goal, gain=20.0, damping=8.0)]])
        log = hi.Simulator(R).run(ctrl, q0, duration=3.0, progress=False)
        return min(float(cm.distances(q).d.min()) for q in log.q[::4]), log

    free, _ = run([])
    avoid, log = run([[T.CollisionTask(cm, influence=0.04, stiffness=400.0, damping=40.0, name="avoid")]])
    assert 0.0 < d0 < 0.04 and free < -0.03
    assert avoid >= d0 - 1e-3  # the task was active from the start (d0 < influence) and held the distance
    assert log.errors["active:avoid"].max() == 1.0 and log.errors["task:avoid"].shape == (len(log), 1)
    assert np.linalg.norm(log.tip_position[-1] - log.tip_position[0]) < 1e-5  # the tip task above, untouched
    with pytest.raises(InvalidParameter, match="kinds"):
        T.CollisionTask(CollisionModel(R, self_collision=False), kinds=("self",))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ahic_soca", "ahic_moca"])
def test_soca_and_moca_through_coal_give_the_segment_tasks_figures(name):
    """The planar SOCA and MOCA with coal's distances (CollisionTask, the links as segments, the closest pair)
    give the ObstacleTask runs' criteria and tip path within 1 mm, and pass."""
    ref = hi.scenarios.run(name, progress=False)
    coal_run = hi.scenarios.run(name, via="coal", progress=False)
    assert ref.passed and coal_run.passed
    for c in ref.criteria:
        if c.unit == "mm":
            assert coal_run.metrics[c.name] == pytest.approx(c.value, abs=1.0), c.name
    assert 1e3 * np.abs(ref.log.tip_position - coal_run.log.tip_position).max() < 1.0
    with pytest.raises(InvalidParameter, match="via"):
        hi.scenarios.build(name, via="meshes")


@pytest.mark.slow
def test_panda_box_obstacle_keeps_the_safety_distance_and_the_wipe():
    """Issue 20's scenario: the wipe goes on while a 20 cm turning box passes the elbow; every link stays ≥ d_s − 1
    mm from it; without avoidance (the comparison run) the arm enters the box."""
    res = hi.scenarios.run("panda_box_obstacle", progress=False)
    m = res.metrics
    assert res.passed, {c.name: c.value for c in res.criteria if not c.passed}
    assert m["box_distance_min"] >= 19.0 and m["box_distance_min_without"] < 0.0
    assert m["force_rms_error"] <= 0.5 and m["path_error_max"] <= 2.0 and m["orientation_error_max"] <= 1.0
    with pytest.raises(InvalidParameter, match="'ahic'"):
        hi.scenarios.build("panda_box_obstacle", controller="ahic_self_motion")
