r"""Meshcat views of runs: a live server, the replay of a log, self-contained HTML recordings.

Meshcat is an optional dependency, imported only inside the functions of this
module (``pip install meshcat``); without it they raise
:class:`~hybrid_impedance.errors.MissingOptionalDependency`.

Every Meshcat server this module starts is a child process bound to
127.0.0.1 (web and ZeroMQ ports alike), and every code path closes it, also
when an error happens: use :class:`LiveViewer` and :func:`local_visualizer`
as context managers. The server also exits by itself when this process dies
(it watches its standard input).

Scene layout — the paths under the Meshcat root (``vis["hybrid_impedance/robot"]``,
``/meshcat/hybrid_impedance/robot`` in the viewer's scene tree)::

    hybrid_impedance/robot              visual meshes of the arm (pinocchio's MeshcatVisualizer)
    hybrid_impedance/ghost              see-through copy of the arm at q(0) (null-space motion)
    hybrid_impedance/contacts/<name|i>  Plane: 0.6 m square, 4 mm thick box under the tip's start;
                                        Sphere: a sphere (a flat disc for planar arms); Cylinder: a 0.6 m
                                        piece centred under the tip's start (an ImplicitSurface: not drawn)
    hybrid_impedance/obstacles/<j>      obstacle spheres (``hi.Sphere``, j its index), moving as in the run
    hybrid_impedance/obstacles/<name>   an ``hi.Obstacle`` (its name, path-safe), at its pose, moving as in the
                                        run; its geometry in the child ``shape`` (a capsule: also ``cap_top``,
                                        ``cap_bottom``): Box, Sphere, Ellipsoid, Cylinder, Cone, Capsule (a
                                        cylinder and two spheres), Halfspace (a 2 m square, 1 cm thick,
                                        translucent box under its plane), Convex (a triangle mesh)
    hybrid_impedance/closest            the closest collision pair of the run (a thin magenta cylinder, the
                                        child ``segment``, from its witness point p1 to p2), shown only while
                                        its signed distance is below the margin (:func:`closest_margin`)
    hybrid_impedance/path/tip           the tip trajectory (a line)
    hybrid_impedance/path/desired       a desired tip path, when the log has one
    hybrid_impedance/force/measured     force-sensor reading at the tip (red arrow)
    hybrid_impedance/force/desired      desired force at the tip (green arrow)

Force arrows show the force the robot exerts on the environment (the
library's sign convention): along the force, with their head ending at the tip
(an arrow pushing into the surface), drawn over the other objects,
:data:`FORCE_SCALE` = 1 cm per newton by default; an arrow shorter than
0.1 mm is hidden.

The closest-pair line comes from a log's ``extras["closest_p1"]``, ``["closest_p2"]`` (T, 3) and
``["clearance"]`` (T,), which :class:`~hybrid_impedance.Simulator` logs when given ``collisions=`` (a
log without them is drawn without the line), or, in a :class:`LiveViewer` given ``collisions=``, from
:meth:`CollisionModel.closest <hybrid_impedance.CollisionModel.closest>` at each drawn (q, t). It is drawn
over the other objects (a witness point may lie inside a mesh), 2 mm thick, at the instants whose distance
is below the margin, and hidden at the others.
"""

from __future__ import annotations

import atexit
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .._atomic import atomic_write
from .._validation import positive
from ..errors import (
    DimensionError,
    FrameNotFound,
    HybridImpedanceError,
    InvalidParameter,
    MissingOptionalDependency,
    ModelError,
    NonFiniteError,
    RobotNotFound,
)
from ..model.collision import CollisionModel, Obstacle
from ..model.robot import RobotModel
from ..sim.obstacles import describe_obstacle, pose_matrix, pose_series_key
from ..tasks import Limits

__all__ = [
    "CLOSEST_MARGIN",
    "FORCE_SCALE",
    "SCENE_ROOT",
    "LiveViewer",
    "MeshcatScene",
    "build_animation",
    "build_scene",
    "closest_margin",
    "export_html",
    "local_visualizer",
    "replay",
    "robot_from_log",
]

#: Length of a force arrow per newton [m/N] (1 cm per N).
FORCE_SCALE = 0.01
#: Margin of the closest-pair line [m] when neither the log nor the caller gives one (:func:`closest_margin`).
CLOSEST_MARGIN = 0.1
#: Root of every path this module writes, under Meshcat's ``/meshcat``.
SCENE_ROOT = "hybrid_impedance"

#: Live updates are throttled to at most this rate [Hz] of wall time.
MAX_UPDATE_RATE = 30.0
#: How long a server may take to start, and to answer one request [s].
SERVER_START_TIMEOUT = 60.0
SERVER_REPLY_TIMEOUT = 120.0

_PLANE_SIZE = 0.6  # m, side of the square drawn for a plane
_PLANE_THICKNESS = 0.004  # m
_SHAFT_RADIUS = 0.004  # m
_HEAD_RADIUS = 0.012  # m
_HEAD_LENGTH = 0.025  # m (at most half the arrow)
_MIN_ARROW = 1e-4  # m: shorter arrows are hidden
_LINE_RADIUS = 0.002  # m, the closest-pair line
_DISC_THICKNESS = 0.01  # m, circles of planar arms
_HALFSPACE_SIZE = 2.0  # m, side of the square drawn for a half-space
_HALFSPACE_THICKNESS = 0.01  # m
_OBSTACLE_OPACITY = 0.5
_HALFSPACE_OPACITY = 0.25
_GHOST_COLOR = (0.55, 0.75, 1.0, 0.3)
_LOOP = 1_000_000  # repetitions of an exported recording: it loops
_PATH_POINTS = 2000  # at most this many points in a path line
_DESIRED_PATH_KEYS = ("tip_position_desired", "position_desired", "desired_position", "x_desired")

_COLORS = {
    "plane": 0x9C8C7C,
    "sphere": 0x4A90D9,
    "obstacle": 0xD94A4A,
    "path": 0xFFC400,
    "desired": 0x00C8FF,
    "measured": 0xE63946,
    "force_desired": 0x2A9D8F,
    "closest": 0xFF00CC,
}


# -- optional dependency ------------------------------------------------------


def _import_meshcat() -> Any:
    """Import meshcat (and its submodules used here), or raise MissingOptionalDependency."""
    try:
        with warnings.catch_warnings():
            # meshcat 0.3.2 imports pyzmq's deprecated zmq.eventloop.ioloop
            warnings.simplefilter("ignore", DeprecationWarning)
            import meshcat
            import meshcat.animation
            import meshcat.geometry
            import meshcat.visualizer
    except ImportError as err:
        raise MissingOptionalDependency("meshcat", "pip install meshcat") from err
    return meshcat


def _import_pin_visualizer() -> Any:
    _import_meshcat()
    try:
        from pinocchio.visualize import MeshcatVisualizer
    except ImportError as err:  # pragma: no cover - pinocchio always ships it
        raise MissingOptionalDependency("meshcat", "pip install meshcat") from err
    return MeshcatVisualizer


# -- the server: a child process bound to 127.0.0.1 -----------------------------

# Run as ``python -u -c``: meshcat's own server, with tornado's web port bound
# to 127.0.0.1 (meshcat binds it to every interface), and an exit when the
# parent's end of stdin closes (the parent died without closing us).
_SERVER_CODE = r"""
import os, sys, threading
import tornado.web
_listen = tornado.web.Application.listen
def _listen_local(self, port, address=None, **kwargs):
    return _listen(self, port, "127.0.0.1", **kwargs)
tornado.web.Application.listen = _listen_local
def _watch_parent():
    try:
        sys.stdin.buffer.read()
    finally:
        os._exit(0)
threading.Thread(target=_watch_parent, daemon=True).start()
from meshcat.servers import zmqserver
sys.argv = ["meshcat-server"]
zmqserver.main()
"""

_window_class: Any = None


def _local_window_class() -> Any:
    """A ``meshcat.visualizer.ViewerWindow`` over our own server process, with a real ``close``."""
    global _window_class
    if _window_class is not None:
        return _window_class
    meshcat = _import_meshcat()
    import zmq

    class _LocalWindow(meshcat.visualizer.ViewerWindow):  # type: ignore[misc, name-defined]
        """Owns the server process; ``close()`` stops it (meshcat 0.3.2's window has no close)."""

        def __init__(self, timeout: float = SERVER_START_TIMEOUT) -> None:
            self.server_proc: subprocess.Popen[bytes] | None = None
            self.zmq_socket: Any = None
            self._stderr: Any = None
            self._closed = False
            try:
                self._start_server(timeout)
                self.connect_zmq()
            except BaseException:
                self.close()
                raise
            atexit.register(self.close)

        def _start_server(self, timeout: float) -> None:
            env = dict(os.environ)
            mc_root = str(Path(meshcat.__file__).resolve().parents[1])
            env["PYTHONPATH"] = os.pathsep.join([*filter(None, [env.get("PYTHONPATH")]), mc_root])
            self._stderr = tempfile.TemporaryFile()
            proc = subprocess.Popen(
                [sys.executable, "-u", "-c", _SERVER_CODE],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
                env=env,
                start_new_session=True,
            )
            self.server_proc = proc
            lines: queue.Queue[str | None] = queue.Queue()
            # drains stdout for the server's whole life, so that it never blocks on a full pipe
            threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
            found: dict[str, str] = {}
            deadline = time.monotonic() + timeout
            while len(found) < 2:
                left = deadline - time.monotonic()
                try:
                    line = lines.get(timeout=max(0.0, left))
                except queue.Empty:
                    line = None
                    err = f"it did not print its URLs within {timeout:g} s"
                else:
                    err = "it exited before printing its URLs"
                if line is None:
                    detail = self._server_stderr()
                    raise HybridImpedanceError(
                        f"the meshcat server could not start: {err}"
                        + (f"; its stderr:\n{detail}" if detail else "")
                    )
                m = re.match(r"^(zmq_url|web_url)=(.*)$", line.strip())
                if m:
                    found[m.group(1)] = m.group(2)
            self.zmq_url, self.web_url = found["zmq_url"], found["web_url"]

        def _server_stderr(self) -> str:
            try:
                self._stderr.seek(0)
                return self._stderr.read().decode(errors="replace")[-2000:].strip()
            except (OSError, ValueError):
                return ""

        def connect_zmq(self) -> None:
            if self.zmq_socket is not None:
                self.zmq_socket.close(linger=0)
            sock: Any = zmq.Context.instance().socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, int(SERVER_REPLY_TIMEOUT * 1000))
            sock.setsockopt(zmq.SNDTIMEO, int(SERVER_REPLY_TIMEOUT * 1000))
            sock.connect(self.zmq_url)
            self.zmq_socket = sock

        def _request(self, fn: Callable[[], Any]) -> Any:
            if self._closed:
                raise HybridImpedanceError("the meshcat viewer is closed")
            try:
                return fn()
            except zmq.Again as err:
                alive = self.server_proc is not None and self.server_proc.poll() is None
                raise HybridImpedanceError(
                    f"the meshcat server did not answer within {SERVER_REPLY_TIMEOUT:g} s"
                    + ("" if alive else " (it has exited)")
                ) from err

        def send(self, command: Any) -> None:
            self._request(lambda: meshcat.visualizer.ViewerWindow.send(self, command))

        def get_scene(self) -> str:
            return self._request(lambda: meshcat.visualizer.ViewerWindow.get_scene(self))

        def wait(self) -> str:
            return self._request(lambda: meshcat.visualizer.ViewerWindow.wait(self))

        def close(self) -> None:
            if self._closed:
                return
            self._closed = True
            atexit.unregister(self.close)
            if self.zmq_socket is not None:
                self.zmq_socket.close(linger=0)
            proc = self.server_proc
            if proc is not None:
                for pipe in (proc.stdin,):
                    try:
                        if pipe is not None:
                            pipe.close()
                    except OSError:
                        pass
                if proc.poll() is None:
                    proc.terminate()
                    try:
                        proc.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
            # proc.stdout is closed by its reader thread, at the end of the stream
            if self._stderr is not None:
                self._stderr.close()

    _window_class = _LocalWindow
    return _window_class


def _pump(stream: Any, lines: queue.Queue[str | None]) -> None:
    """Put the lines of ``stream`` in ``lines`` until it ends (then ``None``), and close it."""
    try:
        for raw in iter(stream.readline, b""):
            lines.put(raw.decode(errors="replace"))
    except (OSError, ValueError):
        pass
    finally:
        lines.put(None)
        stream.close()


def _open_visualizer() -> Any:
    """A new ``meshcat.Visualizer`` on a fresh local server; the caller must ``close()`` it."""
    meshcat = _import_meshcat()
    window = _local_window_class()()
    return meshcat.Visualizer(window=window)


@contextmanager
def local_visualizer() -> Iterator[Any]:
    """A ``meshcat.Visualizer`` on a new server bound to 127.0.0.1, closed on exit.

    Yields:
        The visualizer; ``vis.url()`` is the address of its web page and
        ``vis.window.server_proc`` the server's ``subprocess.Popen``.

    Raises:
        MissingOptionalDependency: meshcat is not installed.
        HybridImpedanceError: the server did not start.
    """
    vis = _open_visualizer()
    try:
        yield vis
    finally:
        vis.close()


# -- geometry helpers -----------------------------------------------------------


def _homogeneous(R: np.ndarray | None, p: Sequence[float] | np.ndarray) -> np.ndarray:
    """(4, 4) transform of rotation ``R`` (3, 3) (None: identity) and translation ``p`` (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = np.asarray(p, dtype=float)
    return T


def _rotation_from(axis: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector ``axis`` onto ``direction`` (normalised here)."""
    d = direction / np.linalg.norm(direction)
    return pin.Quaternion.FromTwoVectors(axis, d).toRotationMatrix()


_EY = np.array([0.0, 1.0, 0.0])  # three.js cylinders and cones lie along y
_EZ = np.array([0.0, 0.0, 1.0])
_R_DISC = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # y -> z


def _surface_dict(surface: object) -> dict[str, Any]:
    """A surface as the plain dict a log stores (``hi.Plane``/``hi.Sphere`` or such a dict)."""
    if isinstance(surface, Mapping):
        return dict(surface)
    out: dict[str, Any] = {"type": type(surface).__name__, "name": getattr(surface, "name", "")}
    for attr in ("point", "normal", "center", "radius", "velocity", "axis"):
        if hasattr(surface, attr):
            val = getattr(surface, attr)
            out[attr] = np.asarray(val, dtype=float).tolist() if np.ndim(val) else float(val)
    return out


def _vec3(value: object, default: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    if value is None:
        return np.asarray(default, dtype=float)
    arr = np.asarray(value, dtype=float).ravel()
    if arr.size == 2:
        arr = np.array([arr[0], arr[1], 0.0])
    return arr[:3]


def _is_shaped(d: Mapping[str, Any]) -> bool:
    """Whether an obstacle description is an ``hi.Obstacle``'s (:func:`~hybrid_impedance.sim.obstacles.
    describe_obstacle`), not a sphere surface's."""
    return d.get("type") == "Obstacle"


def _obstacle_node_names(descriptions: Sequence[Mapping[str, Any]]) -> list[str]:
    """Unique path-safe node names of obstacles: a sphere's index j, an ``hi.Obstacle``'s name (with ``_j``
    appended where it is taken)."""
    names = [None if _is_shaped(d) else str(j) for j, d in enumerate(descriptions)]
    for j, d in enumerate(descriptions):
        if names[j] is None:
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(d.get("name") or "")).strip("_") or f"obstacle_{j}"
            names[j] = f"{name}_{j}" if name in names else name
    return [str(n) for n in names]


def _outward(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` (M, 3) of a convex polyhedron with ``points`` (N, 3), each turned counter-clockwise seen from
    outside (three.js draws front faces only)."""
    centre = points.mean(axis=0)
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centre) < 0
    out = faces.copy()
    out[inward] = out[inward][:, [0, 2, 1]]
    return out


def _node_names(descriptions: Sequence[Mapping[str, Any]]) -> list[str]:
    """Unique path-safe names: the surface's name, else its index."""
    names: list[str] = []
    for i, d in enumerate(descriptions):
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(d.get("name") or "")).strip("_") or str(i)
        if name in names:
            name = f"{name}_{i}"
        names.append(name)
    return names


class _Target:
    """Writes either to the live scene or into one frame of an animation."""

    def __init__(self, node: Any, animated: bool) -> None:
        self.node, self.animated = node, animated

    def __getitem__(self, path: str) -> _Target:
        return _Target(self.node[path], self.animated)

    def put(self, T: np.ndarray, scale: Sequence[float] | np.ndarray | None = None) -> None:
        """Place a node: rigid transform ``T`` (4, 4) and optional scale (3,)."""
        if self.animated:
            self.node.set_transform(T)
            if scale is not None:
                self.node.set_property("scale", "vector3", [float(s) for s in scale])
        else:
            M = T.copy()
            if scale is not None:
                M[:3, :3] = M[:3, :3] @ np.diag(scale)
            self.node.set_transform(M)

    def visible(self, flag: bool) -> None:
        if self.animated:
            self.node.set_property("visible", "boolean", bool(flag))
        else:
            self.node.set_property("visible", bool(flag))


def _check_pair(closest: Sequence[object] | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``closest`` (two (3,) points [m], or None) as two float arrays.

    Raises:
        DimensionError: not two 3-vectors; NonFiniteError: a non-finite coordinate.
    """
    if closest is None:
        return None
    try:
        p1, p2 = (np.asarray(p, dtype=float) for p in closest)
    except (TypeError, ValueError) as err:
        raise DimensionError("closest", "two (3,) points (p1, p2)", type(closest).__name__) from err
    if p1.shape != (3,) or p2.shape != (3,):
        raise DimensionError("closest", "two (3,) points (p1, p2)", (p1.shape, p2.shape))
    if not (np.all(np.isfinite(p1)) and np.all(np.isfinite(p2))):
        raise NonFiniteError("closest", f"{p1}, {p2}")
    return p1, p2


# -- the scene ------------------------------------------------------------------


class MeshcatScene:
    r"""The objects of a run in one ``meshcat.Visualizer``, at the paths of this module's docstring.

    Args:
        vis: a ``meshcat.Visualizer`` (e.g. from :func:`local_visualizer`); not closed here.
        robot: the arm; its ``visual_model`` gives the meshes (none: the robot is not drawn).
        contacts: surfaces the robot touches: ``hi.Plane``/``hi.Sphere`` or the dicts of
            ``log.meta["contacts"]``.
        obstacles: obstacle spheres (same forms); their centre at time t is
            ``center + velocity * t`` unless a centre series is given to :meth:`show`; and
            ``hi.Obstacle`` objects (or the dicts of ``log.meta["obstacles"]``), placed at the pose given to
            :meth:`show`, else at ``Obstacle.at(t)``, else (a dict) at its pose at t = 0.
        q0: (nq,) start posture: the ghost is drawn there and planes are centred
            under the tip there. ``None``: the first posture shown.
        tip_path: (N, 3) tip positions [m] drawn as a line (world).
        desired_path: (N, 3) desired tip positions [m], a second line.
        ghost: draw the semi-transparent copy of the arm at ``q0``.
        force_scale: arrow length per newton [m/N].
        closest_line: make the closest-pair line now, hidden (an animation needs it: :meth:`add_keyframe` cannot
            make it); :meth:`show` makes it at the first pair it is given.

    Raises:
        MissingOptionalDependency: meshcat is not installed.
        DimensionError: ``q0`` or a path has the wrong shape.
    """

    def __init__(
        self,
        vis: Any,
        robot: RobotModel,
        *,
        contacts: Sequence[object] = (),
        obstacles: Sequence[object] = (),
        q0: object = None,
        tip_path: object = None,
        desired_path: object = None,
        ghost: bool = True,
        force_scale: float = FORCE_SCALE,
        closest_line: bool = False,
    ) -> None:
        meshcat = _import_meshcat()
        self._mg = meshcat.geometry
        self.vis = vis
        self.robot = robot
        self.force_scale = positive("force_scale", force_scale)
        self.contacts = [_surface_dict(c) for c in contacts]
        obstacles = list(obstacles)
        self.obstacles = [describe_obstacle(o) if isinstance(o, Obstacle) else _surface_dict(o) for o in obstacles]
        self._obstacle_objects = [o if isinstance(o, Obstacle) else None for o in obstacles]
        #: the node name of each obstacle, under ``hybrid_impedance/obstacles/``
        self.obstacle_names = _obstacle_node_names(self.obstacles)
        self.contact_names = _node_names(self.contacts)
        self.data = robot.create_data()
        self.visual_model = robot.visual_model
        self.visual_data = self.visual_model.createData() if self.visual_model is not None else None
        self.robot_nodes: list[str] = []
        self._anchored = False
        self._ghost = ghost
        self._ghost_viz: Any = None
        self._build_robot()
        self._build_contacts()
        self._build_obstacles()
        self._build_paths(tip_path, desired_path)
        self._build_arrows()
        #: whether the closest-pair line (``hybrid_impedance/closest``) exists
        self.has_closest_line = False
        if closest_line:
            self._build_closest()
        self.set_camera()
        if q0 is not None:
            self.anchor(robot.check_configuration(q0, "q0"))

    # -- building --------------------------------------------------------

    def _build_robot(self) -> None:
        if self.visual_model is None:
            return
        Viz = _import_pin_visualizer()
        viz = Viz(self.robot.model, None, self.visual_model)
        viz.initViewer(viewer=self.vis)
        viz.loadViewerModel(rootNodeName=f"{SCENE_ROOT}/robot")
        self.robot_nodes = [
            viz.getViewerNodeName(g, pin.GeometryType.VISUAL)
            for g in self.visual_model.geometryObjects
        ]
        if not self._ghost:
            return
        # coarse collision meshes keep the recording small; primitives/STL take the colour
        ghost_model = self.robot.collision_model
        if ghost_model is None:
            ghost_model = self.visual_model.copy()
            for g in ghost_model.geometryObjects:
                g.overrideMaterial = True
        gviz = Viz(self.robot.model, None, ghost_model)
        gviz.initViewer(viewer=self.vis)
        gviz.loadViewerModel(rootNodeName=f"{SCENE_ROOT}/ghost", visual_color=list(_GHOST_COLOR))
        self.vis[f"{SCENE_ROOT}/ghost"].set_property("visible", False)  # until anchored
        self._ghost_viz = gviz

    def _material(self, color: int, opacity: float = 1.0) -> Any:
        return self._mg.MeshPhongMaterial(color=color, opacity=opacity, transparent=opacity < 1.0)

    def _build_contacts(self) -> None:
        mg = self._mg
        for d, name in zip(self.contacts, self.contact_names, strict=True):
            node = self.vis[f"{SCENE_ROOT}/contacts/{name}"]
            if d.get("type") == "Plane":
                node.set_object(
                    mg.Box([_PLANE_SIZE, _PLANE_SIZE, _PLANE_THICKNESS]),
                    self._material(_COLORS["plane"], 0.9),
                )
            elif d.get("type") == "Sphere":
                node.set_object(
                    self._round(float(d["radius"])), self._material(_COLORS["sphere"], 0.5)
                )
            elif d.get("type") == "Cylinder":  # a 0.6 m piece of the (infinite) cylinder, centred under the tip
                node.set_object(mg.Cylinder(_PLANE_SIZE, float(d["radius"])), self._material(_COLORS["sphere"], 0.5))
        self._place_surfaces(_Target(self.vis, False), 0.0)

    def _round(self, radius: float) -> Any:
        mg = self._mg
        if self.robot.planar:
            return mg.Cylinder(_DISC_THICKNESS, radius)
        return mg.Sphere(radius)

    def _build_obstacles(self) -> None:
        for d, name in zip(self.obstacles, self.obstacle_names, strict=True):
            node = self.vis[f"{SCENE_ROOT}/obstacles/{name}"]
            if not _is_shaped(d):
                node.set_object(
                    self._round(float(d.get("radius", 0.05))), self._material(_COLORS["obstacle"], 0.5)
                )
                continue
            for part, geometry, T, opacity in self._shape_parts(d):
                node[part].set_object(geometry, self._material(_COLORS["obstacle"], opacity))
                node[part].set_transform(T)
        self._place_obstacles(_Target(self.vis, False), 0.0, None, None)

    def _shape_parts(self, d: Mapping[str, Any]) -> list[tuple[str, Any, np.ndarray, float]]:
        """(child name, meshcat geometry, fixed (4, 4) placement in the obstacle's frame, opacity) of the parts
        that draw an ``hi.Obstacle``'s shape (:func:`~hybrid_impedance.sim.obstacles.describe_shape`'s dict).

        Raises:
            InvalidParameter: a shape this module cannot draw.
        """
        mg = self._mg
        kind, eye, alpha = d.get("shape"), np.eye(4), _OBSTACLE_OPACITY
        if kind == "Sphere":
            return [("shape", mg.Sphere(float(d["radius"])), eye, alpha)]
        if kind == "Box":
            return [("shape", mg.Box([float(x) for x in d["sides"]]), eye, alpha)]
        if kind == "Ellipsoid":
            return [("shape", mg.Ellipsoid(np.asarray(d["radii"], dtype=float)), eye, alpha)]
        if kind in ("Cylinder", "Cone", "Capsule"):
            r, length = float(d["radius"]), float(d["length"])
            along_z = _homogeneous(_R_DISC, np.zeros(3))  # three.js cylinders lie along y, coal's along z
            if kind == "Cone":  # apex at +z, as coal's
                return [("shape", mg.Cylinder(length, radiusTop=0.0, radiusBottom=r), along_z, alpha)]
            parts = [("shape", mg.Cylinder(length, r), along_z, alpha)]
            if kind == "Capsule":
                parts += [(name, mg.Sphere(r), _homogeneous(None, (0.0, 0.0, z)), alpha)
                          for name, z in (("cap_top", 0.5 * length), ("cap_bottom", -0.5 * length))]
            return parts
        if kind == "Halfspace":  # the solid is n·x <= d: a thin box under the plane
            n = np.asarray(d["normal"], dtype=float)
            norm = float(np.linalg.norm(n))
            n, offset = n / norm, float(d["offset"]) / norm
            T = _homogeneous(_rotation_from(_EZ, n), (offset - 0.5 * _HALFSPACE_THICKNESS) * n)
            box = mg.Box([_HALFSPACE_SIZE, _HALFSPACE_SIZE, _HALFSPACE_THICKNESS])
            return [("shape", box, T, _HALFSPACE_OPACITY)]
        if kind == "Convex":
            points = np.asarray(d["points"], dtype=float).reshape(-1, 3)
            faces = d.get("faces")
            if faces is None:
                from scipy.spatial import ConvexHull

                faces = ConvexHull(points).simplices
            faces = _outward(points, np.asarray(faces, dtype=np.int64).reshape(-1, 3))
            # three vertices per face: flat shading (three.js averages the normals of shared vertices)
            vertices = points[faces].reshape(-1, 3)
            return [("shape", mg.TriangularMeshGeometry(vertices, np.arange(len(vertices)).reshape(-1, 3)), eye,
                     alpha)]
        raise InvalidParameter(f"obstacle {d.get('name')!r}: shape", kind, "Sphere, Box, Ellipsoid, Cylinder, "
                               "Cone, Capsule, Halfspace or Convex")

    def _build_paths(self, tip_path: object, desired_path: object) -> None:
        mg = self._mg
        for key, pts, color in (("tip", tip_path, "path"), ("desired", desired_path, "desired")):
            if pts is None:
                continue
            arr = np.asarray(pts, dtype=float)
            if arr.ndim != 2 or arr.shape[1] not in (2, 3):
                raise DimensionError(f"{key} path", "(N, 3)", arr.shape)
            if arr.shape[1] == 2:
                arr = np.column_stack([arr, np.zeros(len(arr))])
            arr = arr[np.all(np.isfinite(arr), axis=1)]
            if len(arr) < 2:
                continue
            if len(arr) > _PATH_POINTS:
                arr = arr[np.linspace(0, len(arr) - 1, _PATH_POINTS).round().astype(int)]
            self.vis[f"{SCENE_ROOT}/path/{key}"].set_object(
                mg.Line(
                    mg.PointsGeometry(arr.T.astype(np.float32)),
                    mg.LineBasicMaterial(color=_COLORS[color], linewidth=2),
                )
            )

    def _build_arrows(self) -> None:
        mg = self._mg
        for key, color in (("measured", "measured"), ("desired", "force_desired")):
            base = self.vis[f"{SCENE_ROOT}/force/{key}"]
            # no depth test: the arrow stays visible inside meshes and tables
            mat = self._mg.MeshPhongMaterial(
                color=_COLORS[color], opacity=0.95, transparent=True, depthTest=False
            )
            base["shaft"].set_object(mg.Cylinder(1.0, _SHAFT_RADIUS), mat)
            base["head"].set_object(mg.Cylinder(1.0, radiusTop=0.0, radiusBottom=_HEAD_RADIUS), mat)
            self._place_arrow(_Target(base, False), np.zeros(3), None)

    def _build_closest(self) -> None:
        """The closest-pair line, hidden: a cylinder of height 1 along y (placed and scaled by
        :meth:`_place_closest`), drawn over the other objects."""
        mat = self._mg.MeshPhongMaterial(color=_COLORS["closest"], opacity=0.95, transparent=True, depthTest=False)
        base = self.vis[f"{SCENE_ROOT}/closest"]
        base["segment"].set_object(self._mg.Cylinder(1.0, _LINE_RADIUS), mat)
        base.set_property("visible", False)
        self.has_closest_line = True

    def set_camera(self, position: Sequence[float] | None = None) -> None:
        """Put the camera at ``position`` (3,) [m], world frame (z up); it looks at the origin.

        Default: in front of and above a spatial arm, above the plane of a planar arm.
        Set through ``/Cameras/default/rotated/<object>`` (meshcat 0.3.2 has no ``set_cam_pos``).
        """
        if position is None:
            position = (0.25, -0.8, 4.2) if self.robot.planar else (1.15, -0.95, 0.75)
        x, y, z = (float(v) for v in _vec3(position))
        # the "rotated" node undoes the scene's z-up rotation: three.js y-up coordinates
        self.vis["/Cameras/default/rotated/<object>"].set_property("position", [x, z, -y])

    # -- placing ---------------------------------------------------------

    def anchor(self, q0: np.ndarray) -> None:
        """Fix the start posture: ghost at ``q0`` and planes centred under the tip there."""
        self._anchored = True
        self._anchor_tip = self.robot.tip_pose(q0).translation.copy()
        self._place_surfaces(_Target(self.vis, False), 0.0)
        if self._ghost_viz is not None:
            self._ghost_viz.display(q0)
            self.vis[f"{SCENE_ROOT}/ghost"].set_property("visible", True)

    def _place_surfaces(self, target: _Target, t: float, *, moving_only: bool = False) -> None:
        anchor = getattr(self, "_anchor_tip", None)
        for d, name in zip(self.contacts, self.contact_names, strict=True):
            node = target[f"{SCENE_ROOT}/contacts/{name}"]
            if d.get("type") == "Plane":
                if moving_only:
                    continue
                p, n = _vec3(d.get("point")), _vec3(d.get("normal"), (0, 0, 1))
                n = n / np.linalg.norm(n)
                ref = p if anchor is None else anchor
                foot = ref - float(n @ (ref - p)) * n  # projection of the tip's start on the plane
                node.put(_homogeneous(_rotation_from(_EZ, n), foot - 0.5 * _PLANE_THICKNESS * n))
            elif d.get("type") == "Cylinder":
                if moving_only:
                    continue
                p, a = _vec3(d.get("point")), _vec3(d.get("axis"), (1, 0, 0))
                a = a / np.linalg.norm(a)
                ref = p if anchor is None else anchor
                node.put(_homogeneous(_rotation_from(_EY, a), p + a * float(a @ (ref - p))))
            elif d.get("type") == "Sphere":
                v = _vec3(d.get("velocity"))
                if moving_only and not np.any(v):
                    continue
                c = _vec3(d.get("center")) + v * t
                node.put(_homogeneous(_R_DISC if self.robot.planar else None, c))

    def _place_obstacles(
        self,
        target: _Target,
        t: float,
        centers: Sequence[np.ndarray | None] | None,
        poses: Sequence[np.ndarray | None] | None = None,
    ) -> None:
        for j, (d, name) in enumerate(zip(self.obstacles, self.obstacle_names, strict=True)):
            if _is_shaped(d):
                if target.animated and not d.get("moving", True):
                    continue  # a fixed obstacle keeps the placement of the scene: no track
                x = poses[j] if poses is not None and j < len(poses) else None
                if x is not None and np.all(np.isfinite(x)):
                    T = pose_matrix(x)
                elif self._obstacle_objects[j] is not None:
                    T = self._obstacle_objects[j].at(t)[0].homogeneous
                else:
                    T = pose_matrix(d["pose"])
                target[f"{SCENE_ROOT}/obstacles/{name}"].put(T)
                continue
            c = centers[j] if centers is not None and j < len(centers) else None
            if c is None or not np.all(np.isfinite(c)):
                c = _vec3(d.get("center")) + _vec3(d.get("velocity")) * t
            target[f"{SCENE_ROOT}/obstacles/{name}"].put(
                _homogeneous(_R_DISC if self.robot.planar else None, _vec3(c))
            )

    def _place_arrow(self, target: _Target, tip: np.ndarray, force: np.ndarray | None) -> None:
        """An arrow along ``force`` whose head ends at ``tip`` (it points into the surface)."""
        f = np.full(3, np.nan) if force is None else _vec3(force)
        length = float(np.linalg.norm(f)) * self.force_scale if np.all(np.isfinite(f)) else 0.0
        if length < _MIN_ARROW:
            target.visible(False)
            target.put(_homogeneous(None, tip))
            return
        head = min(_HEAD_LENGTH, 0.5 * length)
        shaft = length - head
        target.visible(True)
        target.put(_homogeneous(_rotation_from(_EY, f), tip - length * f / np.linalg.norm(f)))
        target["shaft"].put(
            _homogeneous(None, (0.0, 0.5 * shaft, 0.0)), (1.0, max(shaft, 1e-6), 1.0)
        )
        target["head"].put(_homogeneous(None, (0.0, shaft + 0.5 * head, 0.0)), (1.0, head, 1.0))

    def _place_closest(self, target: _Target, pair: tuple[np.ndarray, np.ndarray] | None) -> None:
        """The line from ``pair[0]`` to ``pair[1]`` ((3,) each, world [m]), or hidden (``None``)."""
        if pair is None:
            target.visible(False)
            return
        p1, p2 = _vec3(pair[0]), _vec3(pair[1])
        u = p2 - p1
        length = float(np.linalg.norm(u))
        R = _rotation_from(_EY, u) if length > 1e-12 else None  # touching: a point, any direction
        target.visible(True)
        target.put(_homogeneous(R, p1))
        target["segment"].put(_homogeneous(None, (0.0, 0.5 * length, 0.0)), (1.0, max(length, 1e-6), 1.0))

    def _place(
        self,
        target: _Target,
        q: np.ndarray,
        force: object,
        force_desired: object,
        t: float,
        obstacle_centers: Sequence[np.ndarray | None] | None,
        obstacle_poses: Sequence[np.ndarray | None] | None = None,
        closest: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        model, data = self.robot.model, self.data
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        if self.visual_model is not None and self.visual_data is not None:
            pin.updateGeometryPlacements(model, data, self.visual_model, self.visual_data)
            for gid, (g, node) in enumerate(
                zip(self.visual_model.geometryObjects, self.robot_nodes, strict=True)
            ):
                M = self.visual_data.oMg[gid].homogeneous
                scale = (
                    None if np.allclose(g.meshScale, 1.0) else np.asarray(g.meshScale, dtype=float)
                )
                # animation tracks carry position and orientation; a mesh scale stays as first set
                target[node].put(M, None if target.animated else scale)
        tip = data.oMf[self.robot.tip_id].translation.copy()
        self._place_arrow(
            target[f"{SCENE_ROOT}/force/measured"],
            tip,
            None if force is None else np.asarray(force),
        )
        self._place_arrow(
            target[f"{SCENE_ROOT}/force/desired"],
            tip,
            None if force_desired is None else np.asarray(force_desired),
        )
        self._place_obstacles(target, t, obstacle_centers, obstacle_poses)
        self._place_surfaces(target, t, moving_only=True)
        if self.has_closest_line:
            self._place_closest(target[f"{SCENE_ROOT}/closest"], closest)

    def show(
        self,
        q: object,
        *,
        force: object = None,
        force_desired: object = None,
        t: float = 0.0,
        obstacle_centers: Sequence[np.ndarray | None] | None = None,
        obstacle_poses: Sequence[np.ndarray | None] | None = None,
        closest: tuple[object, object] | None = None,
        anchor: bool = True,
    ) -> None:
        """Draw the arm at ``q`` now (live).

        Args:
            q: (nq,) joint positions.
            force: (3,) force the tip exerts on the environment (world) [N], or None (no arrow).
            force_desired: (3,) desired force [N], or None / NaN (no arrow).
            t: time [s] of moving obstacles and spheres.
            obstacle_centers: per obstacle, its (3,) centre [m] (overrides centre + velocity·t); None for an
                ``hi.Obstacle``.
            obstacle_poses: per obstacle, the (7,) pose of an ``hi.Obstacle`` (position [m], quaternion x, y, z,
                w; world), overriding ``Obstacle.at(t)``; None for a sphere.
            closest: (p1, p2), the witness points (3,) of the closest pair (world [m]), drawn as the
                closest-pair line (made here the first time); None hides the line. The caller decides
                whether the pair is within the margin.
            anchor: the first posture shown becomes the start posture (see ``q0``) unless False.

        Raises:
            DimensionError, NonFiniteError: bad ``q``, or ``closest`` not two finite (3,) points.
        """
        qv = self.robot.check_configuration(q)
        pair = _check_pair(closest)
        if pair is not None and not self.has_closest_line:
            self._build_closest()
        if anchor and not self._anchored:
            self.anchor(qv)
        self._place(_Target(self.vis, False), qv, force, force_desired, t, obstacle_centers, obstacle_poses, pair)

    def add_keyframe(
        self,
        animation: Any,
        frame: float,
        q: object,
        *,
        force: object = None,
        force_desired: object = None,
        t: float = 0.0,
        obstacle_centers: Sequence[np.ndarray | None] | None = None,
        obstacle_poses: Sequence[np.ndarray | None] | None = None,
        closest: tuple[object, object] | None = None,
    ) -> None:
        """Record the state of :meth:`show` as keyframe ``frame`` (in frames of the animation).

        Raises:
            DimensionError, NonFiniteError: bad ``q`` or ``closest``; InvalidParameter: a ``closest`` pair for a
            scene made without its line (``closest_line=False``: a keyframe cannot add an object).
        """
        qv = self.robot.check_configuration(q)
        pair = _check_pair(closest)
        if pair is not None and not self.has_closest_line:
            raise InvalidParameter("closest", [p.tolist() for p in pair], "None for a scene made without the "
                                   "closest-pair line (MeshcatScene(..., closest_line=True) makes it)")
        target = _Target(animation.at_frame(self.vis, frame), True)
        self._place(target, qv, force, force_desired, t, obstacle_centers, obstacle_poses, pair)


# -- from logs ---------------------------------------------------------------------


def robot_from_log(log: Any) -> RobotModel:
    """Rebuild the arm of a log from ``meta["robot"]`` (a name), else ``meta["robot_source"]``.

    ``meta["robot_source"]`` is a URDF path; both are loaded with ``meta["tip"]`` as tip
    frame. A candidate is kept only if its size and its tip position at ``q(0)`` match the
    log (a programmatic arm may share a registered name).

    Raises:
        ModelError: no candidate matches; pass the robot explicitly.
    """
    from ..model.loaders import load_robot

    meta = getattr(log, "meta", {}) or {}
    tried = []
    for key in ("robot", "robot_source"):
        ref = meta.get(key)
        if not ref:
            continue
        try:
            robot = load_robot(ref, tip=meta.get("tip") or None)
        except (RobotNotFound, FrameNotFound):
            tried.append(f"{key}={ref!r} (not found)")
            continue
        if robot.nq == log.q.shape[1] and np.allclose(
            robot.tip_pose(log.q[0]).translation, log.tip_position[0], atol=1e-6
        ):
            return robot
        tried.append(f"{key}={ref!r} (a different arm)")
    raise ModelError(
        "cannot rebuild the robot of this log from its metadata: "
        + (", ".join(tried) or "no 'robot' nor 'robot_source'")
        + "; pass robot=..."
    )


def _check_log(log: Any, robot: RobotModel) -> None:
    if len(log.t) == 0:
        raise DimensionError("log.t", "(T,) with T >= 1", log.t.shape)
    if log.q.ndim != 2 or log.q.shape[1] != robot.nq:
        raise DimensionError("log.q", f"(T, {robot.nq}) for robot {robot.name!r}", log.q.shape)


def _series(log: Any, key: str, length: int) -> np.ndarray | None:
    for store in (getattr(log, "extras", {}) or {}, getattr(log, "errors", {}) or {}):
        arr = store.get(key)
        if arr is not None:
            arr = np.asarray(arr, dtype=float)
            if arr.ndim == 2 and arr.shape[0] == length and arr.shape[1] in (2, 3):
                return arr
    return None


def _desired_path(log: Any) -> np.ndarray | None:
    """A desired tip-position series of the log (extras or errors), if it has one."""
    for key in _DESIRED_PATH_KEYS:
        series = _series(log, key, len(log.t))
        if series is not None:
            return series
    return None


def _obstacle_series(log: Any) -> tuple[list[np.ndarray | None], list[np.ndarray | None]]:
    """(centres, poses): per obstacle of ``log.meta["obstacles"]``, a sphere's centre series (T, 3) or an
    ``hi.Obstacle``'s pose series (T, 7) (``extras["obstacle_pose:<name>"]``), None where the log has none."""
    T = len(log.t)
    centers: list[np.ndarray | None] = []
    poses: list[np.ndarray | None] = []
    for j, d in enumerate((log.meta or {}).get("obstacles", []) or []):
        if isinstance(d, Mapping) and _is_shaped(d):
            centers.append(None)
            key = d.get("series") or pose_series_key(str(d.get("name")))
            arr = (getattr(log, "extras", {}) or {}).get(key)
            arr = None if arr is None else np.asarray(arr, dtype=float)
            poses.append(arr if arr is not None and arr.shape == (T, 7) else None)
        else:
            centers.append(_series(log, f"obstacle{j}_center", T))
            poses.append(None)
    return centers, poses


def closest_margin(log: Any = None, margin: float | None = None, *, controller: Any = None) -> float:
    """The distance [m] below which the closest collision pair is drawn as a line.

    Rule: ``margin`` when given; else the log's ``meta["collisions"]["margin"]``, which
    :class:`~hybrid_impedance.Simulator` records when the controller's :class:`~hybrid_impedance.Limits`
    has ``collisions``; else, for a live run, the same of ``controller`` (``controller.stack.limits``):
    ``safety_distance + collision_watch``, the band where a pair gets safety rows; else
    :data:`CLOSEST_MARGIN` (0.1 m).

    Args:
        log: a :class:`~hybrid_impedance.Log` (or None). margin: the caller's margin [m], > 0, or None.
        controller: a controller (or None).

    Raises:
        InvalidParameter: ``margin`` not a finite number > 0.
    """
    if margin is not None:
        return positive("margin", margin)
    recorded = (getattr(log, "meta", None) or {}).get("collisions") or {}
    value = recorded.get("margin") if isinstance(recorded, Mapping) else None
    if isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value) and value > 0:
        return float(value)
    limits = getattr(getattr(controller, "stack", None), "limits", None)
    if isinstance(limits, Limits) and limits.collisions is not None:
        return limits.collision_margin
    return CLOSEST_MARGIN


def _closest_series(log: Any, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(shown (T,) bool, p1 (T, 3), p2 (T, 3)) of the closest-pair line of a log: the witness points
    ``extras["closest_p1"]``, ``["closest_p2"]`` and the rows whose ``extras["clearance"]`` is below ``margin``
    (with finite points); None for a log without these series."""
    extras, T = getattr(log, "extras", {}) or {}, len(log.t)
    p1, p2, d = (extras.get(k) for k in ("closest_p1", "closest_p2", "clearance"))
    if p1 is None or p2 is None or d is None:
        return None
    p1, p2, d = (np.asarray(a, dtype=float) for a in (p1, p2, d))
    if p1.shape != (T, 3) or p2.shape != (T, 3) or d.shape != (T,):
        return None
    with np.errstate(invalid="ignore"):
        shown = (d < margin) & np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    return shown, p1, p2


def _closest_row(series: tuple[np.ndarray, np.ndarray, np.ndarray] | None, i: int) -> tuple | None:
    """Row i of :func:`_closest_series`: (p1, p2) where the line is shown, else None."""
    if series is None or not series[0][i]:
        return None
    return series[1][i], series[2][i]


def _row(series: list[np.ndarray | None], i: int) -> list[np.ndarray | None]:
    return [None if s is None else s[i] for s in series]


def _tip_force(arr: np.ndarray | None, i: int) -> np.ndarray | None:
    """Row i, first contact point (the tip) of a (T, k, 3) force series."""
    if arr is None or arr.ndim != 3 or arr.shape[1] == 0:
        return None
    return arr[i, 0]


def build_scene(
    vis: Any,
    log: Any,
    *,
    robot: RobotModel | None = None,
    ghost: bool = True,
    force_scale: float = FORCE_SCALE,
    margin: float | None = None,
) -> MeshcatScene:
    """The :class:`MeshcatScene` of a log: its robot at ``q(0)``, contacts, obstacles, paths, and the
    closest-pair line when the log has its series (shown at ``q(0)`` if the pair is within the margin).

    Args:
        vis: the ``meshcat.Visualizer`` to draw into.
        log: a :class:`~hybrid_impedance.Log`.
        robot: the arm (default: :func:`robot_from_log`).
        ghost: draw the ghost at ``q(0)``. force_scale: [m/N].
        margin: the closest-pair line is shown where the closest pair's distance is below it [m]
            (default: :func:`closest_margin`'s rule).

    Raises:
        ModelError: the robot cannot be rebuilt; DimensionError: the log does not fit the robot;
        InvalidParameter: ``margin`` ≤ 0.
    """
    robot = robot or robot_from_log(log)
    _check_log(log, robot)
    closest = _closest_series(log, closest_margin(log, margin))
    meta = log.meta or {}
    scene = MeshcatScene(
        vis,
        robot,
        contacts=meta.get("contacts", []) or [],
        obstacles=meta.get("obstacles", []) or [],
        q0=log.q[0],
        tip_path=log.tip_position,
        desired_path=_desired_path(log),
        ghost=ghost,
        force_scale=force_scale,
        closest_line=closest is not None,
    )
    _show_row(scene, log, 0, _obstacle_series(log), closest)
    return scene


def _show_row(scene: MeshcatScene, log: Any, i: int, obstacles: tuple[list, list],
              closest: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
    centers, poses = obstacles
    scene.show(
        log.q[i],
        force=_tip_force(log.force, i),
        force_desired=_tip_force(log.force_desired, i),
        t=float(log.t[i]),
        obstacle_centers=_row(centers, i),
        obstacle_poses=_row(poses, i),
        closest=_closest_row(closest, i),
    )


def _frame_indices(t: np.ndarray, fps: float) -> np.ndarray:
    """Rows of the log at ``fps`` frames per second of simulated time, first and last included."""
    t0, t1 = float(t[0]), float(t[-1])
    n = int(np.floor((t1 - t0) * fps + 1e-9)) + 1
    idx = np.searchsorted(t, t0 + np.arange(n) / fps - 1e-9)
    return np.unique(np.clip(np.append(idx, len(t) - 1), 0, len(t) - 1))


def build_animation(scene: MeshcatScene, log: Any, *, fps: float = 30.0, margin: float | None = None) -> Any:
    """A ``meshcat.animation.Animation`` of a log: every moving node, ``fps`` frames per second.

    Keyframes hold the robot links' placements (``pinocchio.updateGeometryPlacements``
    per frame), both force arrows, the obstacle spheres' centres and the moving ``hi.Obstacle``
    poses (their logged series), and, when the scene has the closest-pair line (:func:`build_scene` of a log
    with its series), the line from ``extras["closest_p1"]`` to ``["closest_p2"]``, visible at the frames whose
    ``extras["clearance"]`` is below ``margin`` [m] (default: :func:`closest_margin`'s rule) and hidden at the
    others; keyframe times are the log's times, so the clip plays in simulated time.

    Raises:
        InvalidParameter: ``fps`` or ``margin`` ≤ 0; DimensionError: the log does not fit the scene's robot.
    """
    meshcat = _import_meshcat()
    fps = positive("fps", fps)
    _check_log(log, scene.robot)
    closest = _closest_series(log, closest_margin(log, margin)) if scene.has_closest_line else None
    anim = meshcat.animation.Animation(default_framerate=fps)
    centers, poses = _obstacle_series(log)
    t0 = float(log.t[0])
    for i in _frame_indices(np.asarray(log.t, dtype=float), fps):
        scene.add_keyframe(
            anim,
            (float(log.t[i]) - t0) * fps,
            log.q[i],
            force=_tip_force(log.force, i),
            force_desired=_tip_force(log.force_desired, i),
            t=float(log.t[i]),
            obstacle_centers=_row(centers, i),
            obstacle_poses=_row(poses, i),
            closest=_closest_row(closest, i),
        )
    return anim


def export_html(
    log: Any,
    path: str | os.PathLike[str],
    *,
    robot: RobotModel | None = None,
    fps: float = 30.0,
    force_scale: float = FORCE_SCALE,
    margin: float | None = None,
) -> Path:
    """Write a self-contained HTML recording of a log (meshcat's JavaScript and meshes embedded).

    The file opens with no network; the animation loops, and the viewer's
    "Animations" panel pauses or scrubs it (from JavaScript:
    ``viewer.animator.pause(); viewer.animator.seek(t)``, t in seconds of
    simulated time). A Panda run is about 15 MB (its visual meshes, whatever the
    duration). Written atomically: a temporary file, then a rename.

    Args:
        log: a :class:`~hybrid_impedance.Log`.
        path: the ``.html`` file to write (parent folders are created).
        robot: the arm (default: :func:`robot_from_log`).
        fps: frames per second of simulated time. force_scale: arrow length [m/N].
        margin: the closest collision pair is drawn as a line at the frames where its distance is below it [m]
            (default: :func:`closest_margin`'s rule; a log without the closest-pair series has no line).

    Returns:
        The path written.

    Raises:
        MissingOptionalDependency: meshcat is not installed.
        ModelError, DimensionError, InvalidParameter: bad robot, log, ``fps`` or ``margin``.
    """
    path = Path(path)
    fps = positive("fps", fps)
    margin = closest_margin(log, margin)
    robot = robot or robot_from_log(log)
    _check_log(log, robot)
    with local_visualizer() as vis:
        scene = build_scene(vis, log, robot=robot, force_scale=force_scale, margin=margin)
        vis.set_animation(build_animation(scene, log, fps=fps, margin=margin), play=True, repetitions=_LOOP)
        html = vis.static_html()
    with atomic_write(path, "w", encoding="utf-8") as fh:
        fh.write(html)
    return path


# -- live ---------------------------------------------------------------------------


class LiveViewer:
    """A live Meshcat view on 127.0.0.1: the arm, its surfaces and obstacles, force arrows.

    Args:
        robot: the arm.
        contacts, obstacles: as for :class:`MeshcatScene` (``hi.Plane``/``hi.Sphere`` or dicts).
        q0: (nq,) start posture (ghost, plane placement); default: the first posture shown.
        ghost: draw the ghost of the start posture. force_scale: [m/N].
        tip_path, desired_path: (N, 3) lines to draw [m] (e.g. a log's tip positions).
        max_rate: at most this many updates per second of wall time from :meth:`callback`.
        announce: called with the URL once the server is up (``None``: silent).
        collisions: a :class:`~hybrid_impedance.CollisionModel` of ``robot`` (the same ``RobotModel``): every
            drawn posture (:meth:`show`, :meth:`callback`) also draws its closest pair at (q, t)
            (:meth:`CollisionModel.closest <hybrid_impedance.CollisionModel.closest>`, one more distance
            computation per drawn frame) as a line from p1 to p2 while its distance is below ``margin``.
        margin: that distance [m] (default :data:`CLOSEST_MARGIN`; :func:`closest_margin` gives a log's).

    Use it as a context manager, or call :meth:`close`: the server is a child process.

    Raises:
        InvalidParameter: ``max_rate`` or ``margin`` ≤ 0, ``collisions`` not a ``CollisionModel`` of ``robot``.

    Example::

        from hybrid_impedance.viz.meshcat import LiveViewer

        with LiveViewer(robot, contacts=[wall]) as live:
            log = sim.run(ctrl, q0, duration=3.0, callback=live.callback(sim.control_rate))
    """

    def __init__(
        self,
        robot: RobotModel,
        *,
        contacts: Sequence[object] = (),
        obstacles: Sequence[object] = (),
        q0: object = None,
        ghost: bool = True,
        force_scale: float = FORCE_SCALE,
        tip_path: object = None,
        desired_path: object = None,
        max_rate: float = MAX_UPDATE_RATE,
        announce: Callable[[str], object] | None = print,
        collisions: CollisionModel | None = None,
        margin: float | None = None,
    ) -> None:
        self.max_rate = positive("max_rate", max_rate)
        self.margin = closest_margin(None, margin)
        if collisions is not None and not (isinstance(collisions, CollisionModel) and collisions.robot is robot):
            raise InvalidParameter("collisions", type(collisions).__name__,
                                   f"a hi.CollisionModel built on this robot {robot.name!r} (the same RobotModel)")
        self.collisions = collisions
        self.robot = robot
        self._surfaces = [c for c in contacts if hasattr(c, "contact")]
        self.vis = _open_visualizer()
        try:
            self.scene = MeshcatScene(
                self.vis,
                robot,
                contacts=contacts,
                obstacles=obstacles,
                q0=q0,
                tip_path=tip_path,
                desired_path=desired_path,
                ghost=ghost,
                force_scale=force_scale,
                closest_line=collisions is not None,
            )
            if q0 is None:  # the neutral posture until the first show(), which anchors the scene
                self.scene.show(robot.neutral(), anchor=False)
            else:
                self.scene.show(q0, closest=self.closest_pair(q0, 0.0))
        except BaseException:
            self.vis.close()
            raise
        self._data = robot.create_data()
        if announce is not None:
            announce(self.url)

    @property
    def url(self) -> str:
        """Address of the viewer's web page (``http://127.0.0.1:<port>/static/``)."""
        return str(self.vis.window.web_url)

    @property
    def server_process(self) -> subprocess.Popen[bytes]:
        """The Meshcat server's child process."""
        return self.vis.window.server_proc

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return bool(self.vis.window._closed)

    def closest_pair(self, q: object, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The witness points (p1, p2) ((3,) each, world [m]) of the closest pair of ``collisions`` at (q, t)
        when its distance is below ``margin``; None without ``collisions``, pairs, or beyond the margin."""
        if self.collisions is None:
            return None
        c = self.collisions.closest(self.robot.check_configuration(q), float(t))
        return None if c is None or not c.d < self.margin else (c.p1, c.p2)

    def show(
        self,
        q: object,
        force: object = None,
        t: float | None = None,
        *,
        force_desired: object = None,
    ) -> None:
        """Draw the arm at ``q`` (nq,) with an optional tip force (3,) [N] at time ``t`` [s] (and the closest pair
        of ``collisions`` there, within the margin)."""
        t = 0.0 if t is None else float(t)
        self.scene.show(
            q, force=force, force_desired=force_desired, t=t, closest=self.closest_pair(q, t)
        )

    def wait_for_browser(self) -> None:
        """Block until a browser has the page open."""
        self.vis.wait()

    def tip_force(self, q: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
        """(3,) force the tip exerts on the live view's surfaces at (q, v, t) [N] (world)."""
        model, data = self.robot.model, self._data
        pin.forwardKinematics(model, data, q, v)
        pin.updateFramePlacements(model, data)
        x = data.oMf[self.robot.tip_id].translation.copy()
        xdot = pin.getFrameVelocity(
            model, data, self.robot.tip_id, pin.LOCAL_WORLD_ALIGNED
        ).linear.copy()
        F = np.zeros(3)
        for s in self._surfaces:
            points = getattr(s, "points", None)
            if points is None or 0 in points:
                F += s.contact(x, xdot, t).force
        return F

    def callback(
        self, rate: float, every: int | None = None
    ) -> Callable[[float, np.ndarray, np.ndarray], None]:
        """A ``callback(t, q, v)`` for :meth:`Simulator.run` that updates the view.

        Args:
            rate: control rate of the run [Hz] (the callback is called once per control step).
            every: draw every ``every``-th call (default: ``rate / max_rate`` rounded up).
                Draws are also spaced by at least ``1 / max_rate`` s of wall time.

        The force arrow shows the contact force of the viewer's surfaces at the tip; with ``collisions``, the
        closest pair is drawn (:meth:`closest_pair`) at each drawn call only.
        """
        rate = positive("rate", rate)
        stride = int(np.ceil(rate / self.max_rate)) if every is None else int(every)
        if stride < 1:
            raise InvalidParameter("every", every, "an integer >= 1")
        period = 1.0 / self.max_rate
        state = {"n": 0, "last": -np.inf}

        def update(t: float, q: np.ndarray, v: np.ndarray) -> None:
            n = state["n"]
            state["n"] = n + 1
            now = time.perf_counter()
            if n % stride or now - state["last"] < period:
                return
            state["last"] = now
            force = self.tip_force(q, v, t) if self._surfaces else None
            self.scene.show(q, force=force, t=t, closest=self.closest_pair(q, t))

        return update

    def close(self) -> None:
        """Stop the server (idempotent)."""
        self.vis.close()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def replay(
    log: Any,
    *,
    robot: RobotModel | None = None,
    speed: float = 1.0,
    keep_open: bool = False,
    announce: Callable[[str], object] | None = print,
    fps: float = MAX_UPDATE_RATE,
    wait_for_browser: bool = False,
    margin: float | None = None,
) -> None:
    """Play a log live in Meshcat with its real timing (``log.t / speed``), then close the server.

    The closest collision pair of a log that has its series (``Simulator(collisions=...)``) is drawn as a line
    while its distance is below ``margin``, as in :func:`export_html`.

    Args:
        log: a :class:`~hybrid_impedance.Log`.
        robot: the arm (default: :func:`robot_from_log`).
        speed: replay speed factor (2: twice as fast), > 0.
        keep_open: after the last frame, keep serving until Ctrl-C.
        announce: called with the URL before playing (``None``: silent).
        fps: frames drawn per second of replay.
        wait_for_browser: block until a browser opens the page before playing.
        margin: [m] (default: :func:`closest_margin`'s rule).

    Raises:
        ModelError, DimensionError, InvalidParameter.
    """
    speed = positive("speed", speed)
    fps = positive("fps", fps)
    closest = _closest_series(log, closest_margin(log, margin))
    robot = robot or robot_from_log(log)
    _check_log(log, robot)
    meta = log.meta or {}
    with LiveViewer(
        robot,
        contacts=meta.get("contacts", []) or [],
        obstacles=meta.get("obstacles", []) or [],
        q0=log.q[0],
        tip_path=log.tip_position,
        desired_path=_desired_path(log),
        announce=announce,
    ) as live:
        scene = live.scene
        obstacles = _obstacle_series(log)
        t = np.asarray(log.t, dtype=float)
        if wait_for_browser:
            live.wait_for_browser()
        start = time.perf_counter()
        for i in _frame_indices(t, fps / speed):  # fps frames per second of wall time
            delay = start + (t[i] - t[0]) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            _show_row(scene, log, int(i), obstacles, closest)
        if keep_open:
            try:
                while True:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
