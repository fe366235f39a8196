"""URDF checks (yourdfpy): the tree, the joints and the mesh files a URDF names, before Pinocchio builds it.

:func:`check_urdf` reads a URDF with `yourdfpy <https://github.com/clemense/yourdfpy>`_ (no mesh is
loaded) and reports its kinematic tree, each joint's type and limits, each link's mass, and every mesh
file it names, resolved the way Pinocchio resolves them (``package://NAME/REST`` under each package
folder, as ``DIR/NAME/REST`` or ``DIR/REST``; a relative path from the URDF's folder; ``file://`` as
given). :func:`~hybrid_impedance.load_robot` calls it on a user's URDF and raises a
:class:`~hybrid_impedance.errors.ModelError` that names what is wrong; ``python -m hybrid_impedance info``
prints it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ModelError

__all__ = ["JointInfo", "MeshInfo", "UrdfCheck", "check_urdf", "resolve_mesh"]


@dataclass(frozen=True)
class JointInfo:
    """One joint of a URDF: name, URDF type, parent and child links, limits (``None`` where it gives none)."""

    name: str
    type: str
    parent: str
    child: str
    lower: float | None = None
    upper: float | None = None
    velocity: float | None = None
    effort: float | None = None


@dataclass(frozen=True)
class MeshInfo:
    """A mesh file a link's visual or collision geometry names, and where it was found (``None``: missing)."""

    link: str
    use: str  # "visual" or "collision"
    filename: str
    path: Path | None


@dataclass(frozen=True)
class UrdfCheck:
    """What :func:`check_urdf` found in a URDF.

    Attributes:
        path: the URDF file; name: its robot name; roots: the links no joint has as child (one in a tree).
        joints: every joint in file order; masses: each link's mass [kg] (0 without an inertial).
        meshes: every mesh file named; searched: the folders ``package://`` URIs were looked up in.
        problems: what makes the URDF unusable (a broken tree, a joint naming a link that does not exist);
            a missing mesh is in ``missing``, not here.
    """

    path: Path
    name: str
    roots: tuple[str, ...]
    joints: tuple[JointInfo, ...]
    masses: dict[str, float]
    meshes: tuple[MeshInfo, ...]
    searched: tuple[str, ...]
    problems: tuple[str, ...] = field(default=())

    @property
    def missing(self) -> tuple[MeshInfo, ...]:
        """The meshes whose file was not found."""
        return tuple(m for m in self.meshes if m.path is None)

    def raise_for_problems(self, meshes: bool = True) -> None:
        """Raise :class:`~hybrid_impedance.errors.ModelError` for a broken tree or (``meshes``) missing mesh files,
        naming them, and the folders searched."""
        if self.problems:
            raise ModelError(f"URDF {str(self.path)!r} is not a usable kinematic tree: " + "; ".join(self.problems))
        missing = self.missing if meshes else ()
        if missing:
            files = sorted({m.filename for m in missing})
            shown = ", ".join(files[:8]) + (f" and {len(files) - 8} more" if len(files) > 8 else "")
            raise ModelError(
                f"URDF {str(self.path)!r} names {len(files)} mesh file(s) that do not exist: {shown}. Searched: the "
                f"URDF's folder {str(self.path.parent)!r} and the package folders {list(self.searched)} "
                "(give the folder holding the packages with load_robot(..., package_dirs=[...]))")


def _limit(lim, attr: str) -> float | None:
    value = getattr(lim, attr, None) if lim is not None else None
    return None if value is None else float(value)


def resolve_mesh(filename: str, urdf_dir: Path, package_dirs: Sequence[str | os.PathLike[str]]) -> Path | None:
    """The file a URDF's mesh ``filename`` means, or ``None`` when it does not exist (see the module docstring)."""
    if filename.startswith("package://"):
        rest = filename[len("package://"):]
        pkg, _, tail = rest.partition("/")
        for d in package_dirs:
            for cand in (Path(d) / pkg / tail, Path(d) / tail):
                if cand.is_file():
                    return cand
        return None
    if filename.startswith("file://"):
        cand = Path(filename[len("file://"):])
    else:
        cand = Path(filename)
        if not cand.is_absolute():
            cand = urdf_dir / cand
    return cand if cand.is_file() else None


def check_urdf(path: str | os.PathLike[str], package_dirs: Sequence[str | os.PathLike[str]] = ()) -> UrdfCheck:
    """Read the URDF ``path`` with yourdfpy and report its tree, joints, masses and meshes (:class:`UrdfCheck`).

    ``package_dirs``: folders holding the packages of ``package://`` URIs (the URDF's folder and its parents
    are searched too, as Pinocchio does for a URDF inside its package).

    Raises:
        ModelError: the file does not exist or is not a URDF yourdfpy can read (the message says why).
    """
    import yourdfpy

    p = Path(path).expanduser()
    if not p.is_file():
        raise ModelError(f"URDF file {str(p)!r} does not exist")
    try:
        urdf = yourdfpy.URDF.load(str(p), load_meshes=False, build_scene_graph=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as err:  # yourdfpy raises bare lxml and value errors
        raise ModelError(f"URDF {str(p)!r} could not be read: {err}") from err
    links = set(urdf.link_map)
    problems = []
    joints = []
    children: dict[str, str] = {}
    for j in urdf.robot.joints:
        joints.append(JointInfo(j.name, j.type, j.parent, j.child, _limit(j.limit, "lower"), _limit(j.limit, "upper"),
                                _limit(j.limit, "velocity"), _limit(j.limit, "effort")))
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in links:
                problems.append(f"joint {j.name!r} has {role} link {link!r}, which the URDF does not define")
        if j.child in children:
            problems.append(f"link {j.child!r} is the child of two joints ({children[j.child]!r} and {j.name!r})")
        children[j.child] = j.name
    roots = tuple(name for name in urdf.link_map if name not in children)
    if len(roots) != 1:
        problems.append(f"{len(roots)} root links {list(roots)} (a tree has one: every other link is some joint's "
                        "child)")
    searched = [str(Path(d)) for d in package_dirs] + [str(q) for q in p.parents]
    meshes = []
    masses = {}
    for link in urdf.robot.links:
        masses[link.name] = float(link.inertial.mass) if link.inertial is not None and link.inertial.mass else 0.0
        for use, items in (("visual", link.visuals), ("collision", link.collisions)):
            for item in items:
                mesh = item.geometry.mesh if item.geometry is not None else None
                if mesh is not None and mesh.filename:
                    found = resolve_mesh(mesh.filename, p.parent, searched)
                    meshes.append(MeshInfo(link.name, use, mesh.filename, found))
    return UrdfCheck(path=p, name=urdf.robot.name or p.stem, roots=roots, joints=tuple(joints), masses=masses,
                     meshes=tuple(meshes), searched=tuple(str(Path(d)) for d in package_dirs), problems=tuple(problems))
