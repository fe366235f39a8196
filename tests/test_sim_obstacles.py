"""Obstacles of any coal shape in the simulator and in Meshcat (issue 20 point 2, display and clearance): their
logged poses and descriptions, the clearance series of a CollisionModel, save/load, the recordings, replays
and live views that draw them. A Panda run of 0.2 s with a moving, turning box and a fixed capsule."""

from __future__ import annotations

import base64
import itertools
import json
import re

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
from hybrid_impedance.model.collision import SHAPES
from hybrid_impedance.sim.obstacles import describe_obstacle, describe_shape, pose_matrix, pose_vector
from hybrid_impedance.viz import meshcat as hv

try:
    import coal
except ImportError:  # pragma: no cover
    import hppfcl as coal

Q0 = np.array([0.0, 0.3, 0.0, -2.2, 0.0, 2.5, 0.785])
DURATION = 0.2  # s
ROOT = "/meshcat/hybrid_impedance/obstacles"
W_BOX = np.array([0.8, -0.6, 1.5])  # rad/s: the box turns about a tilted axis
U_BOX = np.array([0.1, 0.6, 0.0])  # m/s


def box_pose(t: float):
    """The box sweeps towards the arm while turning: (pose, twist) at t (world frame)."""
    R0 = pin.utils.rotate("y", 0.3)
    M = pin.SE3(pin.exp3(W_BOX * t) @ R0, np.array([0.4, -0.35, 0.45]) + U_BOX * t)
    return M, np.concatenate([U_BOX, W_BOX])


def obstacles() -> list[hi.Obstacle]:
    box = hi.Obstacle("box", coal.Box(0.1, 0.16, 0.22), box_pose)
    capsule = hi.Obstacle("capsule", coal.Capsule(0.05, 0.3),
                          pin.SE3(pin.utils.rotate("x", 0.7), np.array([0.35, 0.3, 0.5])))
    return [box, capsule]


def controller(robot):
    return hi.JointPD(robot, Q0 + np.array([0.3, 0.2, 0.0, 0.2, 0.0, 0.0, 0.0]), kp=60.0, kd=8.0)


@pytest.fixture(scope="module")
def setup(panda):
    obs = obstacles()
    cm = hi.CollisionModel(panda, obs)
    sim = hi.Simulator(panda, obstacles=obs, collisions=cm)
    return obs, cm, sim.run(controller(panda), Q0, duration=DURATION, progress=False)


def commands(html: str) -> list[dict]:
    """The meshcat commands in a recording or a server's scene (msgpack in base64 data URLs)."""
    import umsgpack

    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"\)', html)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


def objects(cmds: list[dict]) -> dict[str, str]:
    """path → geometry type of every set_object of an obstacle."""
    out = {}
    for c in cmds:
        if c["type"] == "set_object" and c["path"].startswith(ROOT):
            obj = c["object"]
            geometry = {g["uuid"]: g for g in obj["geometries"]}[obj["object"]["geometry"]]
            out[c["path"]] = geometry["type"]
    return out


def transforms(cmds: list[dict]) -> dict[str, np.ndarray]:
    """path → the last (4, 4) set_transform (meshcat sends them column-major)."""
    return {c["path"]: np.asarray(c["matrix"], dtype=float).reshape(4, 4).T for c in cmds
            if c["type"] == "set_transform"}


# -- the log ------------------------------------------------------------------------


def test_poses_are_logged_at_every_step(setup):
    obs, _, log = setup
    for o in obs:
        x = log.extras[f"obstacle_pose:{o.name}"]
        assert x.shape == (len(log), 7)
        for i in range(len(log)):
            np.testing.assert_allclose(pose_matrix(x[i]), o.at(float(log.t[i]))[0].homogeneous, atol=1e-12)
    box, capsule = (log.extras[f"obstacle_pose:{n}"] for n in ("box", "capsule"))
    np.testing.assert_allclose(box[-1, :3] - box[0, :3], U_BOX * log.t[-1], atol=1e-12)  # it moved
    turned = pose_matrix(box[-1])[:3, :3] @ pose_matrix(box[0])[:3, :3].T
    np.testing.assert_allclose(pin.log3(turned), W_BOX * log.t[-1], atol=1e-9)  # and turned
    assert np.ptp(capsule, axis=0).max() == 0.0  # fixed


def test_meta_describes_each_obstacle(setup):
    _, cm, log = setup
    box, capsule = log.meta["obstacles"]
    assert box["type"] == capsule["type"] == "Obstacle"
    assert (box["name"], box["shape"], box["moving"], box["series"]) == ("box", "Box", True, "obstacle_pose:box")
    np.testing.assert_allclose(box["sides"], [0.1, 0.16, 0.22], atol=1e-15)  # coal's halfSide × 2
    assert (capsule["shape"], capsule["moving"]) == ("Capsule", False)
    assert capsule["radius"] == 0.05 and capsule["length"] == pytest.approx(0.3, abs=1e-15)  # halfLength × 2
    np.testing.assert_allclose(pose_matrix(box["pose"]), box_pose(0.0)[0].homogeneous, atol=1e-15)
    assert log.meta["collisions"]["pairs"] == len(cm) and log.meta["collisions"]["obstacles"] == ["box", "capsule"]
    assert log.meta["collisions"]["self_pairs"] == cm.kinds.count("self") > 0


def _mesh(points: np.ndarray):
    m = coal.BVHModelOBBRSS()
    m.beginModel(0, 0)
    m.addVertices(points)
    m.endModel()
    return m


def test_describe_shape_gives_every_dimension():
    normal = np.array([0.0, 0.6, 0.8])
    got = {d["shape"]: d for d in map(describe_shape, [
        coal.Sphere(0.1), coal.Box(0.1, 0.2, 0.3), coal.Capsule(0.05, 0.4), coal.Cylinder(0.06, 0.5),
        coal.Cone(0.07, 0.6), coal.Ellipsoid(0.1, 0.2, 0.3), coal.Halfspace(normal, 0.25)])}
    assert got["Sphere"]["radius"] == 0.1
    np.testing.assert_allclose(got["Box"]["sides"], [0.1, 0.2, 0.3])
    for kind, r, length in (("Capsule", 0.05, 0.4), ("Cylinder", 0.06, 0.5), ("Cone", 0.07, 0.6)):
        assert got[kind]["radius"] == r and got[kind]["length"] == pytest.approx(length, abs=1e-15)
    np.testing.assert_allclose(got["Ellipsoid"]["radii"], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(got["Halfspace"]["normal"], normal)
    assert got["Halfspace"]["offset"] == 0.25
    # a mesh becomes its convex hull: its points and triangles, a closed surface of the hull's volume
    pts = np.random.default_rng(3).normal(0.0, 0.1, (40, 3))
    ob = hi.Obstacle("rock", _mesh(pts))
    d = describe_obstacle(ob)
    assert d["shape"] == "Convex" and isinstance(ob.shape, SHAPES)
    P, F = np.asarray(d["points"]), np.asarray(d["faces"])
    np.testing.assert_array_equal(P, ob.shape.points())
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    assert len(P) == len(hull.vertices)
    a, b, c = P[F[:, 0]] - P.mean(0), P[F[:, 1]] - P.mean(0), P[F[:, 2]] - P.mean(0)
    assert abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0 == pytest.approx(hull.volume, rel=1e-9)
    json.dumps(d)  # plain numbers: the log's metadata is JSON
    with pytest.raises(hi.InvalidParameter, match="shape"):
        describe_shape(_mesh(pts))  # a raw mesh is not convex


def test_clearances_equal_the_collision_model_distances(setup):
    _, cm, log = setup
    obstacle = np.array(cm.kinds) == "obstacle"
    for i in (0, 1, len(log) // 2, len(log) - 1):
        d = cm.distances(log.q[i], log.v[i], float(log.t[i])).d
        assert log.extras["clearance"][i] == pytest.approx(d.min(), abs=1e-12)
        assert log.extras["clearance_obstacle"][i] == pytest.approx(d[obstacle].min(), abs=1e-12)
        assert log.extras["clearance_self"][i] == pytest.approx(d[~obstacle].min(), abs=1e-12)
    c = log.extras["clearance"]
    np.testing.assert_array_equal(c, np.minimum(log.extras["clearance_obstacle"], log.extras["clearance_self"]))
    assert np.ptp(log.extras["clearance_obstacle"]) > 0.01  # the box comes closer: the series is not a constant


def test_clearance_of_a_missing_kind_is_nan(panda):
    box = obstacles()[0]
    cm = hi.CollisionModel(panda, [box], self_collision=False)
    log = hi.Simulator(panda, collisions=cm).run(controller(panda), Q0, duration=0.02, progress=False)
    assert np.isnan(log.extras["clearance_self"]).all()
    np.testing.assert_array_equal(log.extras["clearance"], log.extras["clearance_obstacle"])
    assert np.isfinite(log.extras["clearance"]).all()
    assert not any(k.startswith("obstacle_pose:") for k in log.extras)  # the model's obstacles are not drawn
    self_only = hi.CollisionModel(panda)
    log = hi.Simulator(panda, collisions=self_only).run(controller(panda), Q0, duration=0.02, progress=False)
    assert np.isnan(log.extras["clearance_obstacle"]).all() and np.isfinite(log.extras["clearance_self"]).all()


def test_obstacles_are_not_physical_and_spheres_log_as_before(panda, setup):
    """The state is bit for bit that of a run without obstacles; a sphere among them keeps its centre series."""
    _, _, log = setup
    ball = hi.Sphere(center=(0.3, -0.3, 0.4), radius=0.05, velocity=(0.0, 0.2, 0.0))
    plain = hi.Simulator(panda).run(controller(panda), Q0, duration=DURATION, progress=False)
    mixed = hi.Simulator(panda, obstacles=[ball, *obstacles()]).run(controller(panda), Q0, duration=DURATION,
                                                                    progress=False)
    for name in ("q", "v", "tau", "force_true"):
        np.testing.assert_array_equal(getattr(log, name), getattr(plain, name))
        np.testing.assert_array_equal(getattr(mixed, name), getattr(plain, name))
    np.testing.assert_allclose(mixed.extras["obstacle0_center"], [ball.center_at(t) for t in mixed.t], atol=0)
    assert [d["type"] for d in mixed.meta["obstacles"]] == ["Sphere", "Obstacle", "Obstacle"]
    np.testing.assert_array_equal(mixed.extras["obstacle_pose:box"], log.extras["obstacle_pose:box"])
    assert not any(k.startswith(("obstacle", "clearance")) for k in plain.extras)


def test_save_load_round_trip(setup, tmp_path):
    _, _, log = setup
    back = hi.Log.load(log.save(tmp_path / "run.npz"))
    for key in ("obstacle_pose:box", "obstacle_pose:capsule", "clearance", "clearance_obstacle", "clearance_self",
                "closest_pair", "closest_p1", "closest_p2"):
        np.testing.assert_array_equal(back.extras[key], log.extras[key])
    assert back.meta["obstacles"] == json.loads(json.dumps(log.meta["obstacles"]))
    assert back.meta["collisions"] == log.meta["collisions"]


def test_bad_obstacles_and_collision_models(panda):
    obs = obstacles()
    with pytest.raises(hi.InvalidParameter, match="unique names"):
        hi.Simulator(panda, obstacles=[obs[0], hi.Obstacle("box", coal.Sphere(0.1))])
    with pytest.raises(hi.InvalidParameter, match=r"obstacles\[1\]"):
        hi.Simulator(panda, obstacles=[obs[0], coal.Sphere(0.1)])
    with pytest.raises(hi.InvalidParameter, match="pose"):  # a bad pose function fails at once
        hi.Simulator(panda, obstacles=[hi.Obstacle("bad", coal.Sphere(0.1), lambda t: np.zeros(3))])
    with pytest.raises(hi.InvalidParameter, match="collisions"):
        hi.Simulator(panda, collisions=obs)
    other = hi.load_robot("panda")  # the same arm, another RobotModel: its own q layout is not checked here
    with pytest.raises(hi.InvalidParameter, match="this simulator's robot"):
        hi.Simulator(panda, collisions=hi.CollisionModel(other, obs))


# -- Meshcat --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(setup, panda, tmp_path_factory) -> list[dict]:
    path = hv.export_html(setup[2], tmp_path_factory.mktemp("html") / "obstacles.html", robot=panda)
    return commands(path.read_text(encoding="utf-8"))


def test_recording_draws_and_moves_the_obstacles(setup, recording):
    _, _, log = setup
    geometry = objects(recording)
    assert geometry[f"{ROOT}/box/shape"] == "BoxGeometry"
    assert geometry[f"{ROOT}/capsule/shape"] == "CylinderGeometry"
    assert geometry[f"{ROOT}/capsule/cap_top"] == geometry[f"{ROOT}/capsule/cap_bottom"] == "SphereGeometry"
    placed = transforms(recording)
    # the capsule's cylinder along its z (three.js cylinders lie along y), its caps at ±length/2
    np.testing.assert_allclose(placed[f"{ROOT}/capsule/shape"][:3, 1], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(placed[f"{ROOT}/capsule/cap_top"][:3, 3], [0.0, 0.0, 0.15], atol=1e-15)
    np.testing.assert_allclose(placed[f"{ROOT}/capsule"], pose_matrix(log.extras["obstacle_pose:capsule"][0]),
                               atol=1e-15)
    (anim,) = [c for c in recording if c["type"] == "set_animation"]
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    assert f"{ROOT}/capsule" not in clips  # fixed: no track
    tracks = {tr["name"]: tr["keys"] for tr in clips[f"{ROOT}/box"]["tracks"]}
    rows = hv._frame_indices(log.t, 30.0)
    assert len(tracks[".position"]) == len(rows)
    x = log.extras["obstacle_pose:box"][rows]
    np.testing.assert_allclose([k["value"] for k in tracks[".position"]], x[:, :3], atol=1e-12)
    q = np.array([k["value"] for k in tracks[".quaternion"]])  # three.js quaternions are (x, y, z, w) too
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, x[:, 3:])), 1.0, atol=1e-9)
    assert np.linalg.norm(x[-1, :3] - x[0, :3]) > 0.1


def test_every_shape_is_drawn(planar, tmp_path):
    """A scene of every shape (a planar arm: few meshes): each obstacle's geometry, along its axis."""
    pts = np.random.default_rng(5).normal(0.0, 0.05, (30, 3))
    n = np.array([0.0, 0.6, 0.8])
    at = pin.SE3(np.eye(3), np.array([1.0, 0.0, 0.0]))
    obs = [hi.Obstacle(name, shape, at) for name, shape in (
        ("sphere", coal.Sphere(0.1)), ("box", coal.Box(0.1, 0.2, 0.3)), ("capsule", coal.Capsule(0.05, 0.4)),
        ("cylinder", coal.Cylinder(0.06, 0.5)), ("cone", coal.Cone(0.07, 0.6)),
        ("ellipsoid", coal.Ellipsoid(0.1, 0.2, 0.3)), ("floor", coal.Halfspace(n, 0.25)), ("rock", _mesh(pts)))]
    hull_only = {**describe_obstacle(obs[-1]), "name": "hull"}
    del hull_only["faces"]  # no faces: drawn from the convex hull of its points
    with hv.local_visualizer() as vis:
        proc = vis.window.server_proc
        hv.MeshcatScene(vis, planar, obstacles=[*obs, hull_only], ghost=False)
        cmds = commands(vis.static_html())
    assert proc.poll() is not None
    geometry, placed = objects(cmds), transforms(cmds)
    expected = {"sphere": "SphereGeometry", "box": "BoxGeometry", "capsule": "CylinderGeometry",
                "cylinder": "CylinderGeometry", "cone": "CylinderGeometry", "ellipsoid": "SphereGeometry",
                "floor": "BoxGeometry", "rock": "BufferGeometry", "hull": "BufferGeometry"}
    for name, kind in expected.items():
        assert geometry[f"{ROOT}/{name}/shape"] == kind, name
        np.testing.assert_allclose(placed[f"{ROOT}/{name}"], at.homogeneous, atol=1e-15)
    for name in ("cylinder", "cone"):
        np.testing.assert_allclose(placed[f"{ROOT}/{name}/shape"][:3, 1], [0.0, 0.0, 1.0], atol=1e-15)
    floor = placed[f"{ROOT}/floor/shape"]  # the thin box's top face on n·x = d, its bulk on the solid side
    np.testing.assert_allclose(floor[:3, 2], n, atol=1e-12)
    assert n @ floor[:3, 3] + 0.005 == pytest.approx(0.25, abs=1e-12)
    ell = next(c for c in cmds if c["type"] == "set_object" and c["path"] == f"{ROOT}/ellipsoid/shape")
    np.testing.assert_allclose(np.diag(np.reshape(ell["object"]["object"]["matrix"], (4, 4)))[:3], [0.1, 0.2, 0.3])
    faces = len(describe_obstacle(obs[-1])["faces"])
    for name in ("rock", "hull"):  # three vertices a face, every face turned outwards
        mesh = next(c for c in cmds if c["type"] == "set_object" and c["path"] == f"{ROOT}/{name}/shape")
        (geo,) = mesh["object"]["geometries"]
        packed = geo["data"]["attributes"]["position"]["array"]  # a msgpack extension: float32 bytes
        pos = np.frombuffer(packed.data, dtype=np.float32).reshape(-1, 3)
        assert len(pos) == 3 * faces
        a, b, c = pos[0::3], pos[1::3], pos[2::3]
        assert (np.einsum("ij,ij->i", np.cross(b - a, c - a), a - pts.mean(0)) > 0).all()


def test_live_view_moves_the_obstacles(panda):
    """A run with a live view: the moving box is drawn where Obstacle.at(t) puts it (the server's scene)."""
    obs = obstacles()
    sim = hi.Simulator(panda, obstacles=obs)
    with hv.LiveViewer(panda, obstacles=obs, q0=Q0, announce=None, max_rate=1e6) as live:
        proc = live.server_process
        log = sim.run(controller(panda), Q0, duration=0.05, progress=False, callback=live.callback(sim.control_rate))
        placed = transforms(commands(live.vis.static_html()))
    assert proc.poll() is not None
    np.testing.assert_allclose(placed[f"{ROOT}/box"], obs[0].at(float(log.t[-1]))[0].homogeneous, atol=1e-12)
    np.testing.assert_allclose(placed[f"{ROOT}/capsule"], obs[1].pose.homogeneous, atol=1e-12)


def test_replay_draws_the_logged_poses(setup, panda, monkeypatch):
    """A saved log replays without the objects: the poses come from its series."""
    _, _, log = setup
    shown = []
    real = hv.MeshcatScene.show

    def spy(self, q, **kw):
        shown.append(kw.get("obstacle_poses"))
        return real(self, q, **kw)

    monkeypatch.setattr(hv.MeshcatScene, "show", spy)
    hv.replay(log, robot=panda, speed=20.0, announce=None)
    box, capsule = (log.extras[f"obstacle_pose:{n}"] for n in ("box", "capsule"))
    np.testing.assert_array_equal(shown[-1][0], box[-1])
    np.testing.assert_array_equal(shown[-1][1], capsule[-1])


def test_pose_vector_and_matrix_are_inverse():
    M = box_pose(0.37)[0]
    np.testing.assert_allclose(pose_matrix(pose_vector(M)), M.homogeneous, atol=1e-15)
    with pytest.raises(hi.InvalidParameter):
        pose_matrix(np.zeros(7))


def test_paths_of_the_recording(recording):
    """Only the documented nodes (the obstacle's node, its parts) are written under obstacles/."""
    paths = {c.get("path", "") for c in recording if c.get("path", "").startswith(ROOT)}
    assert paths == {f"{ROOT}/box", f"{ROOT}/box/shape", f"{ROOT}/capsule", f"{ROOT}/capsule/shape",
                     f"{ROOT}/capsule/cap_top", f"{ROOT}/capsule/cap_bottom"}


# -- the closest pair (issue 20, point 5) ---------------------------------------------------

LINE = "/meshcat/hybrid_impedance/closest"
CLOSEST_KEYS = ("closest_pair", "closest_p1", "closest_p2")


def test_closest_pair_is_logged(setup):
    """The logged pair and witness points are CollisionModel.closest at the logged (q, t), its distance the
    clearance; the pairs are named in the metadata."""
    _, cm, log = setup
    T = len(log)
    assert log.extras["closest_pair"].shape == (T,)
    assert log.extras["closest_p1"].shape == log.extras["closest_p2"].shape == (T, 3)
    meta = log.meta["collisions"]
    assert meta["pair_names"] == [list(p) for p in cm.pairs] and meta["pair_kinds"] == list(cm.kinds)
    assert "margin" not in meta  # JointPD has no Limits
    for i in (0, 1, T // 2, T - 1):
        c = cm.closest(log.q[i], float(log.t[i]))
        assert log.extras["closest_pair"][i] == c.index
        # to rounding: coal starts GJK from the last call's result
        np.testing.assert_allclose(log.extras["closest_p1"][i], c.p1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(log.extras["closest_p2"][i], c.p2, rtol=0, atol=1e-12)
        assert log.extras["clearance"][i] == pytest.approx(c.d, abs=1e-12)
        assert meta["pair_names"][c.index] == list(c.pair)
        # a positive distance is the length of the witness segment
        assert np.linalg.norm(c.p2 - c.p1) == pytest.approx(c.d, abs=1e-9)
    assert len(np.unique(log.extras["closest_pair"])) > 1  # the closest pair changes during the run


class LimitedPD(hi.JointPD):
    """A JointPD whose ``stack.limits`` is a Limits with collisions (what the simulator reads for the margin)."""

    def __init__(self, robot, limits):
        super().__init__(robot, Q0, kp=60.0, kd=8.0)
        self.stack = type("Stack", (), {"limits": limits})()


def test_margin_of_the_line(setup, panda):
    """The margin: the caller's, else the log's (the controller's Limits: d_s + watch), else 0.1 m."""
    _, cm, log = setup
    limits = hi.Limits(collisions=cm, safety_distance=0.03, collision_watch=0.05)
    ctrl = LimitedPD(panda, limits)
    limited = hi.Simulator(panda, collisions=cm).run(ctrl, Q0, duration=0.004, progress=False)
    meta = limited.meta["collisions"]
    assert (meta["safety_distance"], meta["collision_watch"], meta["margin"]) == (0.03, 0.05, 0.08)
    assert hv.closest_margin(limited) == 0.08
    assert hv.closest_margin(controller=ctrl) == 0.08
    assert hv.closest_margin(limited, 0.2) == 0.2
    assert hv.closest_margin(log) == hv.CLOSEST_MARGIN == 0.1
    assert hv.closest_margin(controller=controller(panda)) == 0.1
    no_collisions = LimitedPD(panda, hi.Limits())  # Limits without collisions: no safety rows, no margin
    plain = hi.Simulator(panda, collisions=cm).run(no_collisions, Q0, duration=0.004, progress=False)
    assert "margin" not in plain.meta["collisions"]
    for bad in (0.0, -0.1, float("nan"), "far"):
        with pytest.raises(hi.InvalidParameter, match="margin"):
            hv.closest_margin(log, bad)


def test_closest_pair_of_a_model_without_pairs(panda):
    """A model without pairs: no pair (-1), NaN points and clearances."""
    cm = hi.CollisionModel(panda, self_collision=False)
    assert len(cm) == 0
    log = hi.Simulator(panda, collisions=cm).run(controller(panda), Q0, duration=0.004, progress=False)
    assert (log.extras["closest_pair"] == -1).all()
    assert np.isnan(log.extras["closest_p1"]).all() and np.isnan(log.extras["closest_p2"]).all()
    assert np.isnan(log.extras["clearance"]).all()


def there_and_back(log: hi.Log) -> hi.Log:
    """The rows of ``log`` forwards then backwards (the box comes and goes): every row a simulated state, the
    clearance falling then rising again."""
    rows = np.concatenate([np.arange(len(log)), np.arange(len(log) - 2, -1, -1)])
    period = float(log.t[1] - log.t[0])
    arrays = {name: getattr(log, name)[rows] for name in ("q", "v", "tau", "tip_position", "tip_rotation", "force",
                                                          "force_true", "force_desired", "step_time")}
    return hi.Log(t=np.arange(len(rows)) * period, **arrays, extras={k: v[rows] for k, v in log.extras.items()},
                  meta=dict(log.meta))


def line_tracks(cmds: list[dict]) -> dict[str, dict[str, list]]:
    """path → track name → [(frame, value)] of the closest-pair line's animation."""
    (anim,) = [c for c in cmds if c["type"] == "set_animation"]
    return {a["path"]: {tr["name"]: [(k["time"], k["value"]) for k in tr["keys"]] for tr in a["clip"]["tracks"]}
            for a in anim["animations"] if a["path"].startswith(LINE)}


def test_recording_shows_the_line_within_the_margin(setup, panda, tmp_path):
    """The line is visible exactly at the frames whose clearance is below the margin (off, on, off again),
    from p1 to p2."""
    _, _, log = setup
    back = there_and_back(log)
    c = back.extras["clearance"]
    margin = float(np.median(c))
    path = hv.export_html(back, tmp_path / "closest.html", robot=panda, margin=margin)
    cmds = commands(path.read_text(encoding="utf-8"))
    (line,) = [cm for cm in cmds if cm["type"] == "set_object" and cm["path"] == f"{LINE}/segment"]
    geometry = line["object"]["geometries"][0]
    assert geometry["type"] == "CylinderGeometry" and geometry["radiusTop"] == geometry["radiusBottom"] == 0.002
    assert line["object"]["materials"][0]["color"] == hv._COLORS["closest"]
    tracks = line_tracks(cmds)
    rows = hv._frame_indices(back.t, 30.0)
    visible = [v for _, v in tracks[LINE][".visible"]]
    expected = (c[rows] < margin).tolist()
    assert visible == expected
    assert expected[0] is False and True in expected and expected[-1] is False  # off, on, off again
    assert any(a and not b for a, b in itertools.pairwise(expected))  # it switches off
    # placed at the shown frames only: the node at p1, turned so that its y axis is along p2 − p1, the segment
    # |p2 − p1| long
    frames = [f for f, _ in tracks[LINE][".visible"]]
    shown = [k for k, flag in enumerate(expected) if flag]
    position, quaternion = (dict(tracks[LINE][name]) for name in (".position", ".quaternion"))
    scale = dict(tracks[f"{LINE}/segment"][".scale"])
    assert sorted(position) == sorted(quaternion) == sorted(scale) == [frames[k] for k in shown]
    for k in shown:
        i, f = rows[k], frames[k]
        p1, p2 = back.extras["closest_p1"][i], back.extras["closest_p2"][i]
        np.testing.assert_allclose(position[f], p1, atol=1e-12)
        x, y, z, w = quaternion[f]  # three.js order
        u = (p2 - p1) / np.linalg.norm(p2 - p1)
        np.testing.assert_allclose(pin.Quaternion(w, x, y, z).toRotationMatrix()[:, 1], u, atol=1e-9)
        assert scale[f][1] == pytest.approx(np.linalg.norm(p2 - p1), abs=1e-12)
    # the default margin: 0.1 m (JointPD has no Limits)
    with hv.local_visualizer() as vis:
        scene = hv.build_scene(vis, back, robot=panda, ghost=False)
        anim = hv.build_animation(scene, back)
    clip = anim.clips[vis.path.append("hybrid_impedance/closest")]
    assert clip.tracks["visible"].values == (c[rows] < 0.1).tolist()
    assert vis.window.server_proc.poll() is not None


def test_cli_view_takes_the_margin(setup, tmp_path):
    """``view LOG --html F --margin M`` draws the closest-pair line below M; a margin that is not > 0 is refused
    with the library's message (exit 2)."""
    from hybrid_impedance.cli import main

    _, _, log = setup
    back = there_and_back(log)
    back.save(tmp_path / "l.npz")
    c = back.extras["clearance"]
    rows = hv._frame_indices(back.t, 30.0)
    for margin in (float(np.median(c)), float(c.max()) + 1.0):
        assert main(["view", str(tmp_path / "l.npz"), "--html", str(tmp_path / "v.html"), "--margin",
                     str(margin)]) == 0
        visible = [v for _, v in line_tracks(commands((tmp_path / "v.html").read_text(encoding="utf-8")))[LINE][
            ".visible"]]
        assert visible == (c[rows] < margin).tolist()
    assert main(["view", str(tmp_path / "l.npz"), "--html", str(tmp_path / "v.html"), "--margin", "-1"]) == 2


def test_old_log_records_without_the_line(setup, panda, tmp_path):
    """A log without the closest-pair series (older, or without collisions=) still records, with no line."""
    _, _, log = setup
    old = hi.Log(**{**log.__dict__, "extras": {k: v for k, v in log.extras.items() if k not in CLOSEST_KEYS}})
    cmds = commands(hv.export_html(old, tmp_path / "old.html", robot=panda).read_text(encoding="utf-8"))
    paths = {c.get("path", "") for c in cmds}
    assert f"{ROOT}/box" in paths and not any(p.startswith(LINE) for p in paths)
    (anim,) = [c for c in cmds if c["type"] == "set_animation"]
    assert not any(a["path"].startswith(LINE) for a in anim["animations"])


def test_closest_pair_errors(setup, panda):
    import meshcat.animation

    _, cm, _ = setup
    with pytest.raises(hi.InvalidParameter, match="collisions"):
        hv.LiveViewer(panda, collisions=obstacles(), announce=None)  # refused before a server starts
    with pytest.raises(hi.InvalidParameter, match="collisions"):
        hv.LiveViewer(panda, collisions=hi.CollisionModel(hi.load_robot("panda"), obstacles()), announce=None)
    with pytest.raises(hi.InvalidParameter, match="margin"):
        hv.LiveViewer(panda, collisions=cm, margin=0.0, announce=None)
    with hv.local_visualizer() as vis:
        proc = vis.window.server_proc
        scene = hv.MeshcatScene(vis, panda, ghost=False)
        anim = meshcat.animation.Animation()
        pair = (np.zeros(3), np.ones(3))
        with pytest.raises(hi.InvalidParameter, match="closest_line=True"):
            scene.add_keyframe(anim, 0, Q0, closest=pair)
        with pytest.raises(hi.DimensionError, match="closest"):
            scene.show(Q0, closest=(np.zeros(2), np.ones(3)))
        with pytest.raises(hi.NonFiniteError, match="closest"):
            scene.show(Q0, closest=(np.full(3, np.nan), np.ones(3)))
        assert not scene.has_closest_line
        scene.show(Q0, closest=pair)  # live: made at the first pair
        assert scene.has_closest_line
    assert proc.poll() is not None


def _visible(cmds: list[dict], path: str) -> bool | None:
    """The last ``visible`` property set on ``path``."""
    flags = [c["value"] for c in cmds if c["type"] == "set_property" and c["path"] == path
             and c["property"] == "visible"]
    return flags[-1] if flags else None


def test_live_view_draws_the_closest_pair(panda):
    """A run with a live view given collisions=: the line from CollisionModel.closest at the last drawn (q, t),
    shown within the margin and hidden beyond it."""
    obs = obstacles()
    cm = hi.CollisionModel(panda, obs)
    sim = hi.Simulator(panda, obstacles=obs, collisions=cm)
    with hv.LiveViewer(panda, obstacles=obs, collisions=cm, margin=0.5, q0=Q0, announce=None, max_rate=1e6) as live:
        proc = live.server_process
        log = sim.run(controller(panda), Q0, duration=0.02, progress=False, callback=live.callback(sim.control_rate))
        cmds = commands(live.vis.static_html())
        assert _visible(cmds, LINE) is True
        c = cm.closest(log.q[-1], float(log.t[-1]))
        np.testing.assert_allclose(log.extras["closest_p1"][-1], c.p1, rtol=0, atol=1e-12)
        M = transforms(cmds)[LINE]
        np.testing.assert_allclose(M[:3, 3], c.p1, atol=1e-12)
        np.testing.assert_allclose(M[:3, 1], (c.p2 - c.p1) / np.linalg.norm(c.p2 - c.p1), atol=1e-9)
        live.margin = 0.05  # the arm is farther than 5 cm from everything at q0: hidden
        assert cm.closest(Q0, 0.0).d > 0.05
        live.show(Q0, t=0.0)
        assert _visible(commands(live.vis.static_html()), LINE) is False
    assert proc.poll() is not None


def test_replay_draws_the_logged_closest_pair(setup, panda, monkeypatch):
    """A replay shows the logged witness points where the clearance is below the margin, nothing elsewhere."""
    _, _, log = setup
    margin = float(np.median(log.extras["clearance"]))
    shown = []
    real = hv.MeshcatScene.show

    def spy(self, q, **kw):
        shown.append((kw.get("t"), kw.get("closest")))
        return real(self, q, **kw)

    monkeypatch.setattr(hv.MeshcatScene, "show", spy)
    hv.replay(log, robot=panda, speed=20.0, announce=None, margin=margin)
    states = set()
    for t, pair in shown:
        if t is None:  # the viewer's first posture, before the replay
            continue
        i = int(np.argmin(np.abs(log.t - t)))
        within = bool(log.extras["clearance"][i] < margin)
        states.add(within)
        if within:
            np.testing.assert_array_equal(pair[0], log.extras["closest_p1"][i])
            np.testing.assert_array_equal(pair[1], log.extras["closest_p2"][i])
        else:
            assert pair is None
    assert states == {True, False}
