"""A real browser opens the Meshcat views: Debian's Chromium (software WebGL) driven by Playwright.

The recording (``file://``) and the live server (``http://127.0.0.1``) are
checked from JavaScript: the Panda's meshes, the table and the force arrow are
in the scene tree, seeking the animation moves the hand, and hiding the robot
changes the rendered pixels. Every request the page makes is recorded and any
that is not local is refused — and fails the test. Screenshots go to ``out/browser/``.

These tests are never skipped: without Chromium or Playwright they fail,
and ``make test`` installs both.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.viz import meshcat as hv

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-sandbox",
    "--headless=new",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
OUT = Path(__file__).resolve().parents[1] / "out" / "browser"
LOAD_TIMEOUT = 60_000  # ms
ROOT = ["meshcat", "hybrid_impedance"]


def node(*names: str) -> list[str]:
    """A path of our scene in the viewer's tree."""
    return [*ROOT, *names]


HAND = node("robot", "visuals", "panda_hand_0")
Q0_PANDA = np.array([0.0, 0.3, 0.0, -2.2, 0.0, 2.5, 0.785])

# JavaScript helpers, evaluated in the page (``viewer`` is meshcat's global Viewer)
JS_MESHES = """(path) => {
    let c = 0;
    viewer.scene_tree.find(path).object.traverse(o => { if (o.isMesh) c++; });
    return c; }"""
JS_WORLD = """(path) => {
    const o = viewer.scene_tree.find(path).object;
    o.updateWorldMatrix(true, false);
    return o.getWorldPosition(new MeshCat.THREE.Vector3()).toArray(); }"""
# meshcat's Animator: pause() stops its clock, seek(t) sets every action's time and applies it
JS_SEEK = "(t) => { viewer.animator.pause(); viewer.animator.seek(t); viewer.set_dirty(); }"
JS_VISIBLE = """([path, flag]) => {
    viewer.scene_tree.find(path).set_property('visible', flag);
    viewer.set_dirty(); }"""
JS_FRAMES = (
    "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))"
)


def _require_browser():
    if shutil.which(CHROMIUM) is None:
        pytest.fail(
            f"{CHROMIUM} is missing: `make test` installs Debian's chromium "
            "(apt-get install chromium)",
            pytrace=False,
        )
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail(
            "the python package playwright is missing: `make test` installs it "
            "(pip install -e '.[test]')",
            pytrace=False,
        )
    return sync_playwright


@pytest.fixture(scope="module")
def browser():
    sync_playwright = _require_browser()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _is_local(url: str) -> bool:
    parts = urlsplit(url)
    if parts.scheme in ("file", "data", "blob", "about"):
        return True
    return parts.scheme in ("http", "https", "ws", "wss") and parts.hostname in (
        "127.0.0.1",
        "localhost",
        "::1",
    )


@pytest.fixture
def page(browser):
    """A page that refuses every non-local request; ``page.requests`` lists all it made."""
    context = browser.new_context(viewport={"width": 800, "height": 600})
    pg = context.new_page()
    pg.requests, pg.refused = [], []

    def route(r):
        if _is_local(r.request.url):
            r.continue_()
        else:
            pg.refused.append(r.request.url)
            r.abort()

    pg.route("**/*", route)
    pg.on("request", lambda req: pg.requests.append(req.url))
    pg.on("websocket", lambda ws: pg.requests.append(ws.url))
    try:
        yield pg
    finally:
        context.close()
    assert pg.refused == [], f"the page asked for non-local addresses: {pg.refused}"
    assert [u for u in pg.requests if not _is_local(u)] == []


@pytest.fixture(scope="module")
def run(panda) -> hi.Log:
    """A short Panda run that sweeps the hand ~30 cm and hits a table (as in test_viz_meshcat)."""
    tip = panda.tip_pose(Q0_PANDA).translation
    table = hi.Plane(
        point=tip - [0.0, 0.0, 0.02], normal=(0, 0, 1), stiffness=5e4, damping=50.0, name="table"
    )
    sim = hi.Simulator(panda, [table], dt=5e-4, control_rate=500.0)
    target = Q0_PANDA + np.array([0.5, 0.25, 0.0, 0.25, 0.0, 0.0, 0.0])
    ctrl = hi.JointPD(panda, target, kp=[60, 60, 60, 60, 10, 10, 5], kd=[8, 8, 8, 8, 1, 1, 0.5])
    return sim.run(ctrl, Q0_PANDA, duration=0.5)


def _wait_for_scene(pg, meshes: int) -> None:
    pg.wait_for_function(
        "() => window.viewer !== undefined && window.viewer.scene_tree !== undefined",
        timeout=LOAD_TIMEOUT,
    )
    pg.wait_for_function(
        f"() => ({JS_MESHES})({node('robot')!r}) >= {meshes}", timeout=LOAD_TIMEOUT
    )


def _shot(pg, name: str) -> np.ndarray:
    from PIL import Image

    pg.evaluate(JS_FRAMES)
    OUT.mkdir(parents=True, exist_ok=True)
    png = pg.screenshot(path=str(OUT / f"{name}.png"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _assert_robot_drawn(pg, label: str) -> None:
    """Rendering with the robot visible and hidden gives different pictures."""
    shown = _shot(pg, f"{label}_visible")
    pg.evaluate(JS_VISIBLE, [node("robot"), False])
    hidden = _shot(pg, f"{label}_robot_hidden")
    pg.evaluate(JS_VISIBLE, [node("robot"), True])
    changed = int(np.any(shown != hidden, axis=2).sum())
    assert changed > 2000, f"hiding the robot changed only {changed} pixels"


def _assert_scene(pg) -> None:
    assert pg.evaluate(JS_MESHES, node("robot")) >= 11
    assert pg.evaluate(JS_MESHES, node("ghost")) >= 9
    table = pg.evaluate(
        "(p) => { const o = viewer.scene_tree.find(p).object; "
        "return [o.isMesh === true, o.geometry.type]; }",
        node("contacts", "table", "<object>"),
    )
    assert table == [True, "BoxGeometry"]
    for part in ("shaft", "head"):
        assert pg.evaluate(
            "(p) => viewer.scene_tree.find(p).object.isMesh === true",
            node("force", "measured", part, "<object>"),
        )


def test_recording_in_browser(page, run, panda, tmp_path):
    html = hv.export_html(run, tmp_path / "panda.html", robot=panda)
    page.goto(html.as_uri())
    _wait_for_scene(page, 11)
    _assert_scene(page)
    duration = page.evaluate("() => viewer.animator.duration")
    assert duration == pytest.approx(run.t[-1], abs=1e-3)

    page.evaluate(JS_SEEK, 0.0)
    first = np.array(page.evaluate(JS_WORLD, HAND))
    _shot(page, "recording_first")
    page.evaluate(JS_SEEK, duration)
    last = np.array(page.evaluate(JS_WORLD, HAND))
    _shot(page, "recording_last")
    # the scene is z-up in meshcat's frame; three.js world is y-up (x, z, -y)
    np.testing.assert_allclose(
        first, [*run.tip_position[0][[0, 2]], -run.tip_position[0][1]], atol=0.15
    )
    assert np.linalg.norm(last - first) > 0.1, (first, last)

    # while the tip touches the table the measured-force arrow is shown, 1 cm per N
    arrow = node("force", "measured")
    t_contact = page.evaluate(
        """(p) => {
        const o = viewer.scene_tree.find(p).object;
        const track = viewer.animator.actions.find(a => a.getRoot() === o)._clip.tracks
            .find(tr => tr.name === ".visible");
        const k = track.values.findIndex(v => v);
        return k < 0 ? null : track.times[k]; }""",
        arrow,
    )
    assert t_contact is not None and 0.2 < t_contact < duration
    page.evaluate(JS_SEEK, t_contact)
    assert page.evaluate("(p) => viewer.scene_tree.find(p).object.visible", arrow) is True
    shaft = page.evaluate("(p) => viewer.scene_tree.find(p).object.scale.y", [*arrow, "shaft"])
    i = int(np.argmin(np.abs(run.t - t_contact)))  # keyframe times are float32 in three.js
    length = np.linalg.norm(run.force[i, 0]) * hv.FORCE_SCALE
    assert shaft == pytest.approx(length - min(0.025, length / 2), rel=1e-3)
    _shot(page, "recording_contact")
    _assert_robot_drawn(page, "recording")


JS_MATRIX = """(path) => {
    const o = viewer.scene_tree.find(path).object;
    o.updateWorldMatrix(true, false);
    return o.matrixWorld.toArray(); }"""
# meshcat's z-up scene in three.js' y-up world: (x, y, z) -> (x, z, -y)
Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


def test_obstacles_in_recording(page, panda, tmp_path):
    """A moving, turning box and a fixed capsule (hi.Obstacle) in a recording: their shapes are in the scene
    tree, seeking the animation puts the box where the log has it, and hiding them changes the picture."""
    from hybrid_impedance.sim.obstacles import pose_matrix
    from test_sim_obstacles import DURATION, controller, obstacles

    log = hi.Simulator(panda, obstacles=obstacles()).run(controller(panda), Q0_PANDA, duration=DURATION,
                                                          progress=False)
    html = hv.export_html(log, tmp_path / "obstacles.html", robot=panda)
    page.goto(html.as_uri())
    _wait_for_scene(page, 11)
    parts = [("box", "shape"), ("capsule", "shape"), ("capsule", "cap_top"), ("capsule", "cap_bottom")]
    kinds = page.evaluate(
        "(paths) => paths.map(p => { const o = viewer.scene_tree.find(p).object; "
        "return [o.isMesh === true, o.geometry.type]; })",
        [node("obstacles", name, part, "<object>") for name, part in parts],
    )
    assert kinds == [[True, "BoxGeometry"], [True, "CylinderGeometry"], [True, "SphereGeometry"],
                     [True, "SphereGeometry"]]
    duration = page.evaluate("() => viewer.animator.duration")
    assert duration == pytest.approx(log.t[-1], abs=1e-3)
    box, capsule = (log.extras[f"obstacle_pose:{n}"] for n in ("box", "capsule"))
    seen = []
    for t, row in ((0.0, box[0]), (duration, box[-1])):
        page.evaluate(JS_SEEK, t)
        M = np.array(page.evaluate(JS_MATRIX, node("obstacles", "box"))).reshape(4, 4).T  # column-major
        np.testing.assert_allclose(M, Y_UP @ pose_matrix(row), atol=1e-5)  # keyframes are float32
        seen.append(M)
        fixed = np.array(page.evaluate(JS_MATRIX, node("obstacles", "capsule"))).reshape(4, 4).T
        np.testing.assert_allclose(fixed, Y_UP @ pose_matrix(capsule[0]), atol=1e-6)
    assert np.linalg.norm(seen[1][:3, 3] - seen[0][:3, 3]) > 0.1, seen
    shown = _shot(page, "recording_obstacles")
    page.evaluate(JS_VISIBLE, [node("obstacles"), False])
    hidden = _shot(page, "recording_obstacles_hidden")
    changed = int(np.any(shown != hidden, axis=2).sum())
    assert changed > 500, f"hiding the obstacles changed only {changed} pixels"


def test_closest_pair_line_in_recording(page, panda, tmp_path):
    """The closest collision pair of a run with collisions=: seeking the recording shows the line from p1 to p2
    at a frame within the margin, hides it at one beyond, and the shown line changes the picture."""
    from test_sim_obstacles import controller, obstacles, there_and_back

    obs = obstacles()
    log = there_and_back(hi.Simulator(panda, obstacles=obs, collisions=hi.CollisionModel(panda, obs)).run(
        controller(panda), Q0_PANDA, duration=0.2, progress=False))
    c = log.extras["clearance"]
    margin = float(np.median(c))
    html = hv.export_html(log, tmp_path / "closest.html", robot=panda, margin=margin)
    page.goto(html.as_uri())
    _wait_for_scene(page, 11)
    line = node("closest")
    assert page.evaluate(
        "(p) => viewer.scene_tree.find(p).object.geometry.type", [*line, "segment", "<object>"]
    ) == "CylinderGeometry"
    rows = hv._frame_indices(log.t, 30.0)
    within = rows[c[rows] < margin]
    beyond = rows[c[rows] >= margin]
    i_in = int(within[len(within) // 2])
    pictures = {}
    for i, flag in ((int(beyond[0]), False), (i_in, True), (int(beyond[-1]), False)):
        page.evaluate(JS_SEEK, float(log.t[i]))
        assert page.evaluate("(p) => viewer.scene_tree.find(p).object.visible", line) is flag, (i, flag)
        pictures[flag] = _shot(page, f"closest_{'shown' if flag else 'hidden'}")
    page.evaluate(JS_SEEK, float(log.t[i_in]))
    p1, p2 = log.extras["closest_p1"][i_in], log.extras["closest_p2"][i_in]
    M = np.array(page.evaluate(JS_MATRIX, line)).reshape(4, 4).T  # column-major
    np.testing.assert_allclose(M[:3, 3], (Y_UP[:3, :3] @ p1), atol=1e-5)  # keyframes are float32
    # the segment's far end (y = 1 of its unit cylinder, scaled to |p2 − p1|) is at p2
    end = page.evaluate(
        """(p) => { const o = viewer.scene_tree.find(p).object;
        o.updateWorldMatrix(true, false);
        return new MeshCat.THREE.Vector3(0, 0.5, 0).applyMatrix4(o.matrixWorld).toArray(); }""",
        [*line, "segment", "<object>"],
    )
    np.testing.assert_allclose(end, Y_UP[:3, :3] @ p2, atol=1e-5)
    page.evaluate(JS_VISIBLE, [line, False])
    hidden = _shot(page, "closest_forced_hidden")
    changed = int(np.any(pictures[True] != hidden, axis=2).sum())
    assert changed > 20, f"hiding the line changed only {changed} pixels"


def test_live_server_in_browser(page, panda):
    tip = panda.tip_pose(Q0_PANDA).translation
    table = hi.Plane(point=tip, normal=(0, 0, 1), stiffness=5e4, name="table")
    with hv.LiveViewer(panda, contacts=[table], q0=Q0_PANDA, announce=None) as live:
        proc = live.server_process
        live.show(Q0_PANDA, force=(0.0, 0.0, -20.0), t=0.0)
        page.goto(live.url)
        _wait_for_scene(page, 11)
        _assert_scene(page)
        assert page.evaluate(
            "(p) => viewer.scene_tree.find(p).object.visible", node("force", "measured")
        )
        before = np.array(page.evaluate(JS_WORLD, HAND))
        q1 = Q0_PANDA + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        live.show(q1, force=(0.0, 0.0, -10.0))
        page.wait_for_function(
            f"(p) => {{ const x = ({JS_WORLD})(p); "
            f"return Math.hypot(x[0] - {before[0]}, x[2] - {before[2]}) > 0.1; }}",
            arg=HAND,
            timeout=10_000,
        )
        _assert_robot_drawn(page, "live")
    assert proc.poll() is not None, "the live server is still running"


def test_study_report_in_browser(page, tmp_path):
    """A study's report renders offline: every embedded figure decodes, the table holds every row."""
    from hybrid_impedance.study.report import write_report
    from test_study_report import BOLD, synthetic_study

    _, rows = synthetic_study(tmp_path)
    html = write_report(tmp_path)
    page.goto(html.as_uri(), wait_until="load")
    images = page.evaluate(
        "() => Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.dataset.kind])"
    )
    assert [k for _, _, k in images] == ["heatmap", "heatmap", "pass", "distribution", "distribution"]
    assert all(done and width > 0 for done, width, _ in images), images
    assert page.evaluate("() => document.querySelectorAll('#rows tbody tr').length") == len(rows)
    failed = page.evaluate(
        "() => Array.from(document.querySelectorAll('#rows tbody tr.failed td.error'))"
        ".map(td => td.textContent)"
    )
    assert len(failed) == sum(r.failed for r in rows) and BOLD in failed  # escaped: shown as text
    assert page.evaluate("() => document.querySelectorAll('#rows b').length") == 0
    assert page.refused == [] and [u for u in page.requests if not _is_local(u)] == []
    top = _shot(page, "study_report")
    assert np.ptp(top) > 100  # not a blank page
    page.evaluate("() => document.images[0].scrollIntoView()")
    _shot(page, "study_report_maps")
