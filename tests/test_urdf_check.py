"""URDF checks (issue 19, point 4): ``check_urdf`` with yourdfpy, the errors ``load_robot`` raises for a
user's URDF with missing meshes or a broken tree, and ``python -m hybrid_impedance info``."""

from __future__ import annotations

import subprocess
import sys

import pytest

import hybrid_impedance as hi
from hybrid_impedance.errors import ModelError
from hybrid_impedance.model.loaders import robots_dir
from hybrid_impedance.model.urdf import check_urdf, resolve_mesh

_STL = """solid t
facet normal 0 0 1
 outer loop
  vertex 0 0 0
  vertex 0.1 0 0
  vertex 0 0.1 0
 endloop
endfacet
endsolid t
"""


def _with_mesh(tmp_path, filename: str):
    """planar_3r with link 1's visual a mesh ``filename``."""
    text = (robots_dir() / "planar_3r.urdf").read_text()
    old = '<geometry><cylinder radius="0.02" length="1.0"/></geometry>'
    assert old in text
    path = tmp_path / "arm_with_mesh.urdf"
    path.write_text(text.replace(old, f'<geometry><mesh filename="{filename}"/></geometry>', 1))
    return path


def test_check_reports_the_pandas_tree_joints_masses_and_meshes():
    R = hi.load_robot("panda")
    check = check_urdf(R.source, R.package_dirs)
    assert check.roots == ("panda_link0",) and not check.problems
    names = [j.name for j in check.joints]
    assert set(R.joint_names) <= set(names)
    j1 = next(j for j in check.joints if j.name == "panda_joint1")
    assert (j1.type, j1.lower, j1.upper, j1.velocity, j1.effort) == ("revolute", -2.8973, 2.8973, 2.175, 87.0)
    assert check.masses["panda_link1"] > 1.0
    assert len(check.meshes) > 10 and not check.missing  # every visual and collision mesh is found
    assert all(m.path is not None and m.path.is_file() for m in check.meshes)


def test_missing_mesh_is_an_error_naming_the_file_and_the_folders(tmp_path):
    path = _with_mesh(tmp_path, "package://my_arm/meshes/link1.stl")
    with pytest.raises(ModelError, match=r"link1\.stl.*Searched.*package_dirs") as err:
        hi.load_robot(path, tip="tip")
    assert str(tmp_path) in str(err.value)
    # the package folder given: the mesh resolves and the arm loads, with its geometry
    pkg = tmp_path / "pkgs"
    (pkg / "my_arm" / "meshes").mkdir(parents=True)
    (pkg / "my_arm" / "meshes" / "link1.stl").write_text(_STL)
    assert resolve_mesh("package://my_arm/meshes/link1.stl", tmp_path, [pkg]) == pkg / "my_arm/meshes/link1.stl"
    R = hi.load_robot(path, tip="tip", package_dirs=[pkg])
    assert R.visual_model is not None and R.visual_model.ngeoms == 3
    # a relative path is taken from the URDF's folder
    (tmp_path / "link1.stl").write_text(_STL)
    assert hi.load_robot(_with_mesh(tmp_path, "link1.stl"), tip="tip").nv == 3


@pytest.mark.parametrize(("edit", "message"), [
    (('<child link="link2"/>', '<child link="link_two"/>'), r"child link 'link_two', which the URDF does not define"),
    (('<child link="link3"/>', '<child link="link2"/>'), r"link 'link2' is the child of two joints"),
])
def test_broken_tree_is_an_error_naming_the_joint(tmp_path, edit, message):
    text = (robots_dir() / "planar_3r.urdf").read_text()
    assert edit[0] in text
    path = tmp_path / "broken.urdf"
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ModelError, match=message):
        hi.load_robot(path)


def test_two_roots_are_reported(tmp_path):
    text = (robots_dir() / "planar_3r.urdf").read_text()
    path = tmp_path / "two_roots.urdf"
    path.write_text(text.replace('<link name="tip"/>', '<link name="tip"/><link name="stray"/>'))
    check = check_urdf(path)
    assert set(check.roots) == {"base_link", "stray"}
    with pytest.raises(ModelError, match=r"2 root links"):
        check.raise_for_problems()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hybrid_impedance", *args], capture_output=True, text=True,
                          timeout=300)


def test_info_prints_the_chain_and_the_meshes():
    out = _cli("info", "panda")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    for needle in ("panda_joint1", "revolute", "-2.897", "2.175", "87", "panda_hand_tcp", "panda_link1",
                   "missing: 0"):
        assert needle in text, (needle, text)
    kin = _cli("info", "kinova")
    assert kin.returncode == 0, kin.stderr
    assert "continuous" in kin.stdout and "nq 9, nv 6" in kin.stdout


def test_info_on_a_broken_urdf_says_what_is_wrong(tmp_path):
    path = _with_mesh(tmp_path, "package://my_arm/meshes/link1.stl")
    out = _cli("info", str(path))
    assert out.returncode != 0
    assert "link1.stl" in out.stdout + out.stderr and "missing: 1" in out.stdout
