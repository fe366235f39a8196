"""Meshcat views without a browser: HTML recordings, the live server's life cycle, replay, errors.

Every Meshcat server started here is a child process; the tests check that it
is bound to 127.0.0.1 and gone after ``close()``, also when an error happens.
"""

from __future__ import annotations

import base64
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.viz import meshcat as hv

Q0_PANDA = np.array([0.0, 0.3, 0.0, -2.2, 0.0, 2.5, 0.785])
DURATION = 0.5  # s of simulated time: the tip sweeps ~30 cm and hits the table


def panda_run(robot: hi.RobotModel) -> hi.Log:
    """A short Panda run that moves, touches a table and has a moving obstacle."""
    tip = robot.tip_pose(Q0_PANDA).translation
    table = hi.Plane(
        point=tip - [0.0, 0.0, 0.02], normal=(0, 0, 1), stiffness=5e4, damping=50.0, name="table"
    )
    ball = hi.Sphere(center=tip + np.array([0.2, 0.2, 0.1]), radius=0.05, velocity=(0.0, -0.2, 0.0))
    sim = hi.Simulator(robot, [table], dt=5e-4, control_rate=500.0, obstacles=[ball])
    target = Q0_PANDA + np.array([0.5, 0.25, 0.0, 0.25, 0.0, 0.0, 0.0])
    ctrl = hi.JointPD(robot, target, kp=[60, 60, 60, 60, 10, 10, 5], kd=[8, 8, 8, 8, 1, 1, 0.5])
    return sim.run(ctrl, Q0_PANDA, duration=DURATION)


@pytest.fixture(scope="module")
def run(panda) -> hi.Log:
    return panda_run(panda)


@pytest.fixture(scope="module")
def html(run, panda, tmp_path_factory) -> Path:
    path = hv.export_html(run, tmp_path_factory.mktemp("html") / "panda.html", robot=panda)
    print(
        f"\nPanda recording: {path.stat().st_size / 1e6:.1f} MB ({len(run)} samples, {DURATION} s)"
    )
    return path


@pytest.fixture
def servers(monkeypatch):
    """Every meshcat window opened during the test (to check its server process ends)."""
    opened = []
    real = hv._open_visualizer

    def spy():
        vis = real()
        opened.append(vis.window)
        return vis

    monkeypatch.setattr(hv, "_open_visualizer", spy)
    yield opened
    for window in opened:
        window.close()


def commands(html_path: Path) -> list[dict]:
    """The meshcat commands embedded in a recording (msgpack in base64 data URLs)."""
    import umsgpack

    text = html_path.read_text(encoding="utf-8")
    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"\)', text)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on ``port`` (Linux /proc)."""
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            addr, p = fields[1].split(":")
            if int(p, 16) == port and fields[3] == "0A":  # LISTEN
                found.add(
                    addr
                    if width == 32
                    else ".".join(str(int(addr[i : i + 2], 16)) for i in (6, 4, 2, 0))
                )
    return found


# -- recordings ----------------------------------------------------------------


def test_export_html_is_self_contained(html):
    size = html.stat().st_size
    assert size > 1e6, f"{size} bytes: the Panda's meshes are missing"
    text = html.read_text(encoding="utf-8")
    assert "MeshCat.Viewer" in text
    srcs = re.findall(r"<script\b[^>]*\bsrc\s*=\s*[\"']?([^\"' >]+)", text, flags=re.I)
    hrefs = re.findall(r"<link\b[^>]*\bhref\s*=\s*[\"']?([^\"' >]+)", text, flags=re.I)
    remote = [u for u in srcs + hrefs if re.match(r"^(https?:)?//", u, flags=re.I)]
    assert remote == []
    assert not list(html.parent.glob(".*.tmp")), "temporary file left behind"


def test_export_html_has_the_scene_paths(html, panda):
    paths = {c.get("path", "") for c in commands(html)}
    root = "/meshcat/hybrid_impedance"
    robot_nodes = {p for p in paths if p.startswith(f"{root}/robot/visuals/")}
    assert len(robot_nodes) == len(panda.visual_model.geometryObjects) == 11
    assert any(p.startswith(f"{root}/ghost/") for p in paths)
    for node in (
        "contacts/table",
        "obstacles/0",
        "force/measured/shaft",
        "force/measured/head",
        "force/desired/shaft",
        "path/tip",
    ):
        assert f"{root}/{node}" in paths, node
    assert "/Cameras/default/rotated/<object>" in paths


def test_export_html_animates_every_moving_node(html, run, panda):
    (anim,) = [c for c in commands(html) if c["type"] == "set_animation"]
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    assert anim["options"]["play"] is True
    hand = clips["/meshcat/hybrid_impedance/robot/visuals/panda_hand_0"]
    assert hand["fps"] == 30
    position = next(tr for tr in hand["tracks"] if tr["name"] == ".position")
    keys = position["keys"]
    assert (
        len(keys) == int(np.floor(run.t[-1] * 30)) + 2
    )  # 30 per simulated second, and the last sample
    assert keys[-1]["time"] == pytest.approx(run.t[-1] * 30)
    moved = np.linalg.norm(np.subtract(keys[-1]["value"], keys[0]["value"]))
    assert moved > 0.1  # m: the hand sweeps sideways
    # the keyframe placements are pinocchio's geometry placements at those samples
    data, geom = panda.model.createData(), panda.visual_model
    gdata = geom.createData()
    import pinocchio as pin

    pin.forwardKinematics(panda.model, data, run.q[-1])
    pin.updateGeometryPlacements(panda.model, data, geom, gdata)
    np.testing.assert_allclose(
        keys[-1]["value"], gdata.oMg[geom.getGeometryId("panda_hand_0")].translation, atol=1e-9
    )
    # obstacles move as logged; the measured force arrow follows the tip and shows the contact
    ob = next(
        tr
        for tr in clips["/meshcat/hybrid_impedance/obstacles/0"]["tracks"]
        if tr["name"] == ".position"
    )
    np.testing.assert_allclose(
        np.subtract(ob["keys"][-1]["value"], ob["keys"][0]["value"]),
        [0.0, -0.2 * run.t[-1], 0.0],
        atol=1e-9,
    )
    arrow = clips["/meshcat/hybrid_impedance/force/measured"]
    visible = next(tr for tr in arrow["tracks"] if tr["name"] == ".visible")
    assert any(k["value"] for k in visible["keys"]), "the table contact never shows an arrow"
    shaft = next(
        tr
        for tr in clips["/meshcat/hybrid_impedance/force/measured/shaft"]["tracks"]
        if tr["name"] == ".scale"
    )
    longest = max(k["value"][1] for k in shaft["keys"])
    fmax = np.linalg.norm(run.force[:, 0], axis=1).max()
    assert 0.5 * fmax * hv.FORCE_SCALE < longest + 0.025 <= fmax * hv.FORCE_SCALE + 1e-9


def test_build_animation_downsamples(run, panda, servers):
    with hv.local_visualizer() as vis:
        scene = hv.build_scene(vis, run, robot=panda, ghost=False)
        anim = hv.build_animation(scene, run, fps=10)
    clip = anim.clips[vis.path.append("hybrid_impedance/robot/visuals/panda_link7_0")]
    assert clip.fps == 10
    assert len(clip.tracks["position"].frames) == int(np.floor(run.t[-1] * 10)) + 2
    assert all(w.server_proc.poll() is not None for w in servers)


def test_export_html_planar(planar, tmp_path, servers):
    q0 = np.deg2rad([60.0, -90.0, -30.0])
    ring = hi.Sphere(center=(1.2, 0.0), radius=0.2, stiffness=1e4, name="ring")
    sim = hi.Simulator(planar, [ring], dt=1e-3, control_rate=250.0)
    log = sim.run(hi.GravityCompensation(planar, damping=2.0), q0, duration=0.2)
    path = hv.export_html(log, tmp_path / "planar.html")  # robot rebuilt from log.meta
    assert path.is_file() and 1e5 < path.stat().st_size < 5e6
    paths = {c.get("path", "") for c in commands(path)}
    assert "/meshcat/hybrid_impedance/contacts/ring" in paths
    assert all(w.server_proc.poll() is not None for w in servers)


def test_export_html_failure_closes_the_server(run, panda, tmp_path, servers, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(hv, "build_animation", broken)
    with pytest.raises(RuntimeError, match="boom"):
        hv.export_html(run, tmp_path / "x.html", robot=panda)
    assert len(servers) == 1
    assert servers[0].server_proc.poll() is not None
    assert list(tmp_path.iterdir()) == []


# -- live server --------------------------------------------------------------------


def test_live_viewer_serves_on_localhost_and_stops(panda, run):
    urls = []
    tip = panda.tip_pose(Q0_PANDA).translation
    table = hi.Plane(point=tip, normal=(0, 0, 1), stiffness=5e4)
    with hv.LiveViewer(panda, contacts=[table], announce=urls.append) as live:
        proc = live.server_process
        assert urls == [live.url]
        m = re.match(r"^http://127\.0\.0\.1:(\d+)/static/$", live.url)
        assert m, live.url
        assert proc.poll() is None
        if Path("/proc/net/tcp").exists():
            assert listening_addresses(int(m.group(1))) == {"127.0.0.1"}
            zmq_port = int(live.vis.window.zmq_url.rsplit(":", 1)[1])
            assert live.vis.window.zmq_url.startswith("tcp://127.0.0.1:")
            assert listening_addresses(zmq_port) == {"127.0.0.1"}
        direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # no proxy
        with direct.open(live.url, timeout=10) as resp:
            assert b"MeshCat.Viewer" in resp.read()
        live.show(Q0_PANDA, force=(0.0, 0.0, -20.0), t=0.0)
        q = Q0_PANDA.copy()
        assert live.tip_force(q, np.zeros(7), 0.0) == pytest.approx(np.zeros(3))
        q_in = Q0_PANDA + np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # tip dips below the plane
        assert live.tip_force(q_in, np.zeros(7), 0.0)[2] < 0.0  # the robot pushes down
    assert proc.poll() is not None
    assert live.closed
    live.close()  # idempotent


def test_live_viewer_callback_throttles(panda, monkeypatch):
    with hv.LiveViewer(panda, announce=None, max_rate=30.0) as live:
        drawn = []
        monkeypatch.setattr(live.scene, "show", lambda q, **kw: drawn.append(kw.get("t")))
        cb = live.callback(500.0)
        t0 = time.perf_counter()
        for i in range(100):  # 0.2 s of a 500 Hz run, called as fast as possible
            cb(i / 500.0, Q0_PANDA, np.zeros(7))
        elapsed = time.perf_counter() - t0
        assert 1 <= len(drawn) <= 1 + elapsed * 30.0 + 1
        assert drawn[0] == 0.0
        assert all(round(t * 500) % 17 == 0 for t in drawn)  # ceil(500 / 30) = 17 steps apart
        with pytest.raises(hi.InvalidParameter):
            live.callback(500.0, every=0)


def test_live_viewer_closes_on_error(panda):
    with pytest.raises(ZeroDivisionError):
        with hv.LiveViewer(panda, announce=None) as live:
            proc = live.server_process
            1 / 0  # noqa: B018
    assert proc.poll() is not None


def test_live_viewer_bad_posture(panda):
    with hv.LiveViewer(panda, announce=None) as live, pytest.raises(hi.DimensionError, match="q"):
        live.show(np.zeros(3))


def test_replay_keeps_the_log_timing(run, panda, servers):
    urls = []
    t0 = time.perf_counter()
    hv.replay(run, robot=panda, speed=2.0, announce=urls.append)
    elapsed = time.perf_counter() - t0
    assert len(urls) == 1 and urls[0].startswith("http://127.0.0.1:")
    assert elapsed >= run.t[-1] / 2.0
    assert all(w.server_proc.poll() is not None for w in servers)


# -- errors ---------------------------------------------------------------------------


def test_missing_meshcat_raises(monkeypatch, run, panda, tmp_path):
    monkeypatch.setitem(sys.modules, "meshcat", None)  # `import meshcat` now raises ImportError
    monkeypatch.setattr(hv, "_window_class", None)
    with pytest.raises(hi.MissingOptionalDependency, match="pip install meshcat") as info:
        hv.export_html(run, tmp_path / "x.html", robot=panda)
    assert isinstance(info.value, ImportError) and info.value.package == "meshcat"
    with pytest.raises(hi.MissingOptionalDependency, match="meshcat"):
        hv.LiveViewer(panda)
    assert not (tmp_path / "x.html").exists()


def test_library_imports_without_meshcat():
    code = (
        "import sys; sys.modules['meshcat'] = None\n"
        "import hybrid_impedance, hybrid_impedance.viz, hybrid_impedance.viz.meshcat as m\n"
        "try:\n    m.local_visualizer().__enter__()\n"
        "except hybrid_impedance.MissingOptionalDependency as e:\n"
        "    print('missing:', e.package)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "missing: meshcat" in out.stdout


def test_robot_from_log(run):
    assert hv.robot_from_log(run).nq == 7
    run2 = hi.Log(**{**run.__dict__, "meta": {"robot": "no_such_robot"}})
    with pytest.raises(hi.ModelError, match="pass robot="):
        hv.robot_from_log(run2)


def test_bad_arguments(run, panda, planar, tmp_path):
    with pytest.raises(hi.InvalidParameter, match="fps"):
        hv.export_html(run, tmp_path / "x.html", robot=panda, fps=0)
    with pytest.raises(hi.InvalidParameter, match="speed"):
        hv.replay(run, robot=panda, speed=0.0, announce=None)
    with pytest.raises(hi.DimensionError, match=r"log\.q"):
        hv.export_html(run, tmp_path / "x.html", robot=planar)
    assert list(tmp_path.iterdir()) == []


def test_export_html_draws_a_cylinder(panda, tmp_path, servers):
    """A Cylinder contact (panda_cylinder_wipe's) is drawn, along its axis, under the tip's start."""
    sc = hi.scenarios.build("panda_cylinder_wipe", duration=0.1)
    res = hi.scenarios.run(sc, progress=False, comparisons=False)
    path = hv.export_html(res.log, tmp_path / "cylinder.html")
    cmds = [c for c in commands(path) if c.get("path", "").endswith("hybrid_impedance/contacts/cylinder")]
    objs = [c for c in cmds if c.get("type") == "set_object"]
    assert objs and objs[0]["object"]["geometries"][0]["type"] == "CylinderGeometry"
    poses = [c for c in cmds if c.get("type") == "set_transform"]
    T = np.array(poses[-1]["matrix"]).reshape(4, 4).T
    cyl = sc.contacts[0]
    np.testing.assert_allclose(T[:3, 1], cyl.axis, atol=1e-12)  # three.js cylinders lie along y
    assert np.linalg.norm(np.cross(T[:3, 3] - cyl.point, cyl.axis)) < 1e-9  # centred on the axis
    assert all(w.server_proc.poll() is not None for w in servers)
