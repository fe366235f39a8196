"""Robot loaders: the registry (``planar_3r``, ``panda``, example-robot-data arms),
URDF files, and programmatic planar nR arms."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .._validation import as_vector, positive
from ..errors import DimensionError, FrameNotFound, InvalidParameter, ModelError, RobotNotFound
from .robot import RobotModel, _frame_index
from .urdf import check_urdf

__all__ = ["STANDARD_GRAVITY", "load_robot", "planar_arm", "registered_robots", "robots_dir"]

STANDARD_GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class _Entry:
    """Defaults of a registered robot."""

    source: str  # "file:<name in robots_dir()>" or "erd:<example-robot-data name>"
    tip: str | None = None
    locked: tuple[str, ...] = ()
    gravity: tuple[float, float, float] = (0.0, 0.0, -STANDARD_GRAVITY)
    chain_only: bool = False  # lock every joint that does not move the tip (one arm of several)
    #: velocity [rad/s] and torque [N·m] limits of the joints whose URDF gives none (inf): ``None`` refuses such
    #: a robot
    missing_v_max: float | None = None
    missing_tau_max: float | None = None


_REGISTRY: dict[str, _Entry] = {
    "planar_3r": _Entry("file:planar_3r.urdf", tip="tip", gravity=(0.0, -STANDARD_GRAVITY, 0.0)),
    "panda": _Entry(
        "erd:panda", tip="panda_hand_tcp", locked=("panda_finger_joint1", "panda_finger_joint2")
    ),
    "ur3": _Entry("erd:ur3", tip="tool0"),
    "ur5": _Entry("erd:ur5", tip="tool0"),
    "ur10": _Entry("erd:ur10", tip="tool0"),
    "xarm7": _Entry("erd:xarm7", tip="link_eef"),
    "kinova": _Entry("erd:kinova", tip="j2s6s200_end_effector"),
    "talos_arm": _Entry("erd:talos_arm", tip="gripper_left_base_link", locked=("gripper_left_joint",)),
    "z1": _Entry("erd:z1", tip="gripperStator", locked=("jointGripper",)),
    # its URDF gives no velocity or effort limit for the continuous joints 1, 4 and 6: its other joints'
    # 0.5 rad/s and 9 N·m
    "bravo7_no_ee": _Entry("erd:bravo7_no_ee", tip="contact_point", missing_v_max=0.5, missing_tau_max=9.0),
    # so100 and so101 ship with a free-flyer root: an arm is bolted down (the root locked at the origin)
    "so100": _Entry("erd:so100", tip="gripper", locked=("root_joint", "gripper")),
    "so101": _Entry("erd:so101", tip="gripper_frame_link", locked=("root_joint", "gripper")),
    # baxter has two arms and a head: one arm, the chain from the base to its gripper
    "baxter": _Entry("erd:baxter", tip="left_gripper", chain_only=True),
    "baxter_right": _Entry("erd:baxter", tip="right_gripper", chain_only=True),
}


def robots_dir() -> Path:
    """Folder holding the library's own URDFs: ``hybrid_impedance/robots/`` inside the installed
    package (the wheel ships them, so any install finds them).

    A non-empty ``HYBRID_IMPEDANCE_ROBOTS`` environment variable overrides it (a folder with URDFs of
    the same names, e.g. edited copies).
    """
    env = os.environ.get("HYBRID_IMPEDANCE_ROBOTS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "robots"


def _erd_names() -> list[str]:
    try:
        from example_robot_data.robots_loader import ROBOTS
    except ImportError:  # pragma: no cover - dependency is mandatory
        return []
    return sorted(ROBOTS)


def registered_robots() -> list[str]:
    """Names ``load_robot`` accepts: the library's own and every example-robot-data robot
    (floating-base ones are refused when loaded)."""
    own = list(_REGISTRY)
    return own + sorted(set(_erd_names()) - set(own))


def load_robot(
    name_or_path: str | os.PathLike[str],
    *,
    tip: str | None = None,
    locked_joints: Sequence[str] | None = None,
    package_dirs: Sequence[str | os.PathLike[str]] = (),
    gravity: Sequence[float] | None = None,
    q_min: object = None,
    q_max: object = None,
    v_max: object = None,
    tau_max: object = None,
    chain_only: bool | None = None,
    srdf: str | os.PathLike[str] | None = None,
) -> RobotModel:
    """Load an arm by registry name or URDF path.

    Args:
        name_or_path: ``"planar_3r"``, ``"panda"``, any fixed-base robot of
            example-robot-data (``"ur5"``, ``"xarm7"``, ...), or a path to a URDF.
        tip: tip frame name (default: the registry's, else the last frame of the model).
        locked_joints: joints fixed at their neutral value (clipped into their
            limits) and removed from the model, e.g. gripper fingers, or a free-flyer
            ``"root_joint"`` (the arm bolted down at the origin). Default: the registry's
            (the Panda's fingers, so100's and so101's root and gripper, ...), else none.
        package_dirs: folders to resolve ``package://`` URIs of meshes.
        gravity: (3,) gravity vector in the world [m/s²]; default (0, 0, −9.81),
            or (0, −9.81, 0) for ``planar_3r`` (a URDF cannot state gravity).
        q_min, q_max, v_max, tau_max: override the URDF's limits.
        srdf: the robot's SRDF (its disabled collision pairs; default: example-robot-data's for its robots).
        chain_only: keep only the joints that move the tip (the chain from the base to it) and lock
            every other one: one arm of a robot with several (``load_robot("baxter", tip="right_gripper",
            chain_only=True)``). Default: the registry's (``"baxter"``: its left arm), else ``False``.

    Raises:
        RobotNotFound: neither a registered name nor an existing file (lists the names).
        ModelError: the URDF does not parse (message names the file and the
            parser's line), its links do not form one tree or a mesh file it names does not
            exist (the message names them and the package folders searched: :func:`check_urdf`),
            the robot has a floating base that is not locked, or a joint
            type a :class:`RobotModel` does not take (the message names it).
        FrameNotFound: ``tip`` or a locked joint does not exist.
    """
    key = os.fspath(name_or_path)
    entry = _REGISTRY.get(key)
    pkg = [os.fspath(p) for p in package_dirs]
    if entry is None and key in _erd_names():
        entry = _Entry(f"erd:{key}")
    if entry is not None:
        kind, _, ident = entry.source.partition(":")
        if kind == "file":
            path = robots_dir() / ident
            model, visual, collision = _parse_urdf(path, pkg or [str(path.parent)])
            source: Path | None = path
        else:
            model, visual, collision, source, erd_pkg, erd_srdf = _load_erd(ident)
            pkg = pkg or erd_pkg
            srdf = srdf if srdf is not None else erd_srdf
        name = key
        tip = tip or entry.tip
        locked = tuple(entry.locked if locked_joints is None else locked_joints)
        grav = entry.gravity if gravity is None else gravity
        chain = entry.chain_only if chain_only is None else bool(chain_only)
        missing_v, missing_tau = entry.missing_v_max, entry.missing_tau_max
    else:
        path = Path(key).expanduser()
        if not path.is_file():
            raise RobotNotFound(key, registered_robots())
        model, visual, collision = _parse_urdf(path, pkg or [str(path.parent)])
        source, name = path, model.name or path.stem
        locked = tuple(locked_joints or ())
        grav = (0.0, 0.0, -STANDARD_GRAVITY) if gravity is None else gravity
        chain = bool(chain_only)
        missing_v = missing_tau = None
    if chain:
        locked = tuple(dict.fromkeys(locked + _off_chain(model, tip, name)))
    _refuse_floating_base(model, name, locked)
    if locked:
        model, visual, collision = _lock_joints(model, visual, collision, locked)
    model.gravity = pin.Motion(np.concatenate([as_vector("gravity", grav, 3), np.zeros(3)]))
    tip = tip or model.frames[len(model.frames) - 1].name
    if v_max is None:
        v_max = _joint_limits(model.velocityLimit, "velocity", "v_max", "rad/s or m/s", model, name, missing_v)
    if tau_max is None:
        tau_max = _joint_limits(model.effortLimit, "effort", "tau_max", "N·m or N", model, name, missing_tau)
    return RobotModel(
        model,
        tip=tip,
        name=name,
        visual_model=visual,
        collision_model=collision,
        source=source,
        package_dirs=pkg,
        q_min=q_min,
        q_max=q_max,
        v_max=v_max,
        tau_max=tau_max,
        srdf=srdf,
    )


def _parse_urdf(path: Path, package_dirs: list[str]):
    if not path.is_file():
        raise ModelError(f"URDF file {str(path)!r} does not exist")
    text = path.read_text(errors="replace")
    _check_xml(path, text)
    check_urdf(path, package_dirs).raise_for_problems()  # a broken tree, a mesh file that is not there
    try:
        model = pin.buildModelFromXML(text)
    except (RuntimeError, ValueError) as err:
        raise ModelError(f"URDF {str(path)!r} could not be built by Pinocchio: {err}") from err
    try:
        visual = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.VISUAL, package_dirs=package_dirs)
        collision = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.COLLISION, package_dirs=package_dirs)
    except (RuntimeError, ValueError) as err:  # every mesh file exists (checked above): one did not load
        raise ModelError(f"URDF {str(path)!r}: Pinocchio could not load its geometry ({err}); package folders "
                         f"searched: {package_dirs}") from err
    return model, visual, collision


def _check_xml(path: Path, text: str) -> None:
    """Parse with the standard library first: it reports the line of a syntax error."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        line = err.position[0] if hasattr(err, "position") else "?"
        raise ModelError(f"URDF {str(path)!r} is not well-formed XML (line {line}): {err}") from err
    if root.tag != "robot":
        raise ModelError(f"URDF {str(path)!r}: root element is <{root.tag}>, expected <robot>")
    for joint in root.iter("joint"):
        if joint.find("parent") is None or joint.find("child") is None:
            raise ModelError(
                f"URDF {str(path)!r}: joint {joint.get('name')!r} lacks a <parent> or <child> element"
            )


def _load_erd(name: str):
    try:
        import example_robot_data as erd
    except ImportError as err:  # pragma: no cover - dependency is mandatory
        from ..errors import MissingOptionalDependency

        raise MissingOptionalDependency(
            "example-robot-data-loaders", "pip install example-robot-data example-robot-data-loaders"
        ) from err
    wrapper = erd.load(name)
    loader_cls = erd.robots_loader.ROBOTS[name]
    source = srdf = None
    pkg: list[str] = []
    try:
        loader = loader_cls()
        source = Path(loader.df_path) if getattr(loader, "df_path", None) else None
        srdf = Path(loader.srdf_path) if getattr(loader, "srdf_path", None) else None
        model_path = getattr(loader, "model_path", None)
        if model_path:
            pkg = [str(Path(model_path).parent)]
    except Exception:
        source = None
    return wrapper.model, wrapper.visual_model, wrapper.collision_model, source, pkg, srdf


def _refuse_floating_base(model: pin.Model, name: str, locked: Sequence[str] = ()) -> None:
    root = model.joints[1].shortname() if model.njoints > 1 else ""
    if re.search(r"FreeFlyer|Planar|Spherical", root) and model.names[1] not in locked:
        raise ModelError(
            f"robot {name!r} has a {root} root joint ({model.names[1]!r}): hybrid_impedance controls fixed-base "
            f"arms; bolt it down with locked_joints=[{model.names[1]!r}, ...] or load a fixed-base variant"
        )


def _joint_limits(limits: np.ndarray, what: str, arg: str, unit: str, model: pin.Model, name: str,
                  missing: float | None) -> np.ndarray:
    """The URDF's ``what`` limits (nv,), ``missing`` where it gives none; without ``missing`` a joint
    without one is refused (the message names the joints and the argument that gives the limits)."""
    v = np.array(limits, dtype=float)
    bad = ~np.isfinite(v) | (v <= 0)
    if bad.any():
        if missing is None:
            names = [model.names[j] for j in range(1, model.njoints)
                     if bad[model.joints[j].idx_v: model.joints[j].idx_v + model.joints[j].nv].any()]
            raise ModelError(f"robot {name!r}: the URDF gives no (finite, positive) {what} limit for the joints "
                             f"{names}; pass {arg}=(nv,) [{unit}] to load_robot")
        v[bad] = missing
    return v


def _off_chain(model: pin.Model, tip: str | None, name: str) -> tuple[str, ...]:
    """The joints (names) that do not move the frame ``tip``: every joint but the tip's ancestors."""
    if tip is None:
        raise InvalidParameter("chain_only", True, f"a tip frame named with it (robot {name!r})")
    if not model.existFrame(tip):
        raise FrameNotFound(tip, [f.name for f in model.frames])
    chain, j = set(), int(model.frames[_frame_index(model, tip)].parentJoint)
    while j > 0:
        chain.add(j)
        j = int(model.parents[j])
    return tuple(model.names[i] for i in range(1, model.njoints) if i not in chain)


def _lock_joints(model, visual, collision, locked: Sequence[str]):
    ids = []
    for jn in locked:
        if not model.existJointName(jn):
            raise FrameNotFound(jn, [model.names[i] for i in range(1, model.njoints)])
        ids.append(model.getJointId(jn))
    q_ref = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
    # Pinocchio 3–4's buildReducedModel fails on a model where a link's frame has a joint's name (so100's
    # "gripper"): such frames are renamed for the reduction and their names given back afterwards
    model = pin.Model(model)
    joint_names = set(model.names)
    for i, frame in enumerate(model.frames):
        if frame.name in joint_names and frame.type != pin.FrameType.JOINT:
            frame.name += _HIDDEN
            model.frames[i] = frame
    if visual is not None and collision is not None:
        model_r, (visual_r, collision_r) = pin.buildReducedModel(model, [visual, collision], ids, q_ref)
    else:
        model_r, visual_r, collision_r = pin.buildReducedModel(model, ids, q_ref), visual, collision
    for i, frame in enumerate(model_r.frames):
        if frame.name.endswith(_HIDDEN):
            frame.name = frame.name[: -len(_HIDDEN)]
            model_r.frames[i] = frame
    return model_r, visual_r, collision_r


#: Suffix of a frame name hidden from ``buildReducedModel`` by :func:`_lock_joints`.
_HIDDEN = "\x00locked"


def planar_arm(
    lengths: Sequence[float] = (1.0, 0.7, 0.5),
    masses: Sequence[float] = (5.0, 3.5, 2.5),
    base: Sequence[float] = (0.0, 0.0),
    *,
    q_limit: float = np.deg2rad(170.0),
    tau_max: float = 400.0,
    v_max: float = 5.0,
    gravity: float = STANDARD_GRAVITY,
    name: str | None = None,
) -> RobotModel:
    r"""Build a planar nR arm: revolute joints about z, moving in the vertical x–y plane.

    Links are uniform slender rods: link i has length ``lengths[i]`` [m] and
    mass ``masses[i]`` [kg], centre of mass at its middle, inertia about the
    centre of mass :math:`I_{zz} = m l^2 / 12`. Gravity is −y. The tip frame
    ``"tip"`` sits at the end of the last link. With the defaults this is the
    same arm as the registered ``planar_3r`` (``hybrid_impedance/robots/planar_3r.urdf``):
    same H, g and tip position.

    Args:
        lengths: (n,) link lengths [m], > 0.
        masses: (n,) link masses [kg], > 0.
        base: (2,) position of the first joint in the world [m].
        q_limit: symmetric joint limit [rad]; tau_max [Nm]; v_max [rad/s].
        gravity: magnitude of gravity along −y [m/s²] (0 turns it off).

    Raises:
        DimensionError: lengths and masses differ in size; InvalidParameter: a non-positive value.
    """
    L = np.asarray(lengths, dtype=float)
    M = np.asarray(masses, dtype=float)
    if L.ndim != 1 or L.size == 0:
        raise DimensionError("lengths", "(n,) with n >= 1", L.shape)
    if M.shape != L.shape:
        raise DimensionError("masses", L.shape, M.shape)
    for i in range(L.size):
        positive(f"lengths[{i}]", L[i])
        positive(f"masses[{i}]", M[i])
    b = as_vector("base", base, 2)
    positive("q_limit", q_limit)
    positive("gravity", gravity, allow_zero=True)
    n = L.size
    model = pin.Model()
    model.name = name or f"planar_{n}r"
    parent, placement = 0, pin.SE3(np.eye(3), np.array([b[0], b[1], 0.0]))
    visual = pin.GeometryModel()
    parent_frame = 0
    for i in range(n):
        jid = model.addJoint(
            parent,
            pin.JointModelRZ(),
            placement,
            f"joint{i + 1}",
            np.array([tau_max]),
            np.array([v_max]),
            np.array([-q_limit]),
            np.array([q_limit]),
        )
        com = np.array([L[i] / 2, 0.0, 0.0])
        Izz = M[i] * L[i] ** 2 / 12.0
        inertia = pin.Inertia(M[i], com, np.diag([1e-6, Izz, Izz]))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        jframe = model.addJointFrame(jid, parent_frame)
        body = model.addBodyFrame(f"link{i + 1}", jid, pin.SE3.Identity(), jframe)
        parent_frame = body
        _add_rod_visual(visual, f"link{i + 1}", jid, body, L[i])
        parent, placement = jid, pin.SE3(np.eye(3), np.array([L[i], 0.0, 0.0]))
    model.addFrame(
        pin.Frame("tip", parent, model.getFrameId(f"link{n}"), placement, pin.FrameType.OP_FRAME)
    )
    model.gravity = pin.Motion(np.array([0.0, -gravity, 0.0, 0.0, 0.0, 0.0]))
    return RobotModel(model, tip="tip", name=model.name, visual_model=visual, collision_model=None)


def _add_rod_visual(visual: pin.GeometryModel, name: str, joint: int, frame: int, length: float) -> None:
    try:
        import coal as fcl
    except ImportError:  # pragma: no cover - older pinocchio ships hppfcl
        import hppfcl as fcl  # type: ignore[no-redef]
    R = pin.utils.rotate("y", np.pi / 2)
    geom = pin.GeometryObject(
        f"{name}_visual", joint, frame, pin.SE3(R, np.array([length / 2, 0, 0])), fcl.Cylinder(0.02, length)
    )
    geom.meshColor = np.array([0.2, 0.4, 0.8, 1.0])
    visual.addGeometryObject(geom)
