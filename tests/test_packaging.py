"""Installed like a package (issue 19, point 3): the wheel carries the library's URDFs, and an install
of it, without the repository on the path, runs a scenario from the command line.

The wheel is built from a copy of the repository's sources with the venv's own setuptools (no build
isolation, so no network), installed with ``pip install --target`` into a temporary folder, and run
from another temporary folder with ``PYTHONPATH`` at that folder and ``HYBRID_IMPEDANCE_ROBOTS`` unset.
numba compiles its kernels again for the new install path (into a temporary ``NUMBA_CACHE_DIR``):
about 15-25 s on a 2-core machine, hence ``slow``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import hybrid_impedance as hi
from hybrid_impedance import _version

REPO = Path(__file__).resolve().parents[1]
#: Not copied into the build folder: the venv, caches, outputs, earlier builds.
_SKIP = {".git", ".venv", "out", "build", "dist", "__pycache__", ".pytest_cache", ".hypothesis",
         ".benchmarks", ".ruff_cache", ".mypy_cache"}


#: Prints where the library, every module of it the command line loads, and its URDF folder come from.
_PROBE = """
import json, sys
import hybrid_impedance as h, hybrid_impedance.cli, hybrid_impedance.scenarios as s
s.names()  # loads every scenario module
files = sorted({m.__file__ for n, m in sys.modules.items()
                if n.split(".")[0] == "hybrid_impedance" and getattr(m, "__file__", None)})
print(json.dumps({"file": h.__file__, "files": files, "robots": str(h.model.robots_dir())}))
"""


def _ignore(folder: str, names: list[str]) -> set[str]:
    return {n for n in names if n in _SKIP or n.endswith(".egg-info") or n.endswith(".npz")}


def _strict_loads(text: str):
    """``json.loads`` that refuses the ``NaN``/``Infinity`` tokens strict JSON does not have."""

    def refuse(token: str):
        raise ValueError(f"non-standard JSON constant {token}")

    return json.loads(text, parse_constant=refuse)


def test_version_is_written_once_and_printed():
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    try:
        import tomllib
    except ImportError:  # Python 3.10
        pytest.skip("tomllib needs Python 3.11")
    meta = tomllib.loads(pyproject)
    assert "version" not in meta["project"] and "version" in meta["project"]["dynamic"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "hybrid_impedance._version.__version__"}
    assert hi.__version__ == _version.__version__ and re.fullmatch(r"\d+\.\d+\.\d+\S*", hi.__version__)
    res = subprocess.run([sys.executable, "-m", "hybrid_impedance", "--version"], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"hybrid_impedance {_version.__version__}"


def test_robots_dir_is_inside_the_package_and_the_variable_overrides_it(tmp_path, monkeypatch):
    monkeypatch.delenv("HYBRID_IMPEDANCE_ROBOTS", raising=False)
    package = Path(hi.__file__).resolve().parent
    assert hi.model.robots_dir() == package / "robots"
    assert (hi.model.robots_dir() / "planar_3r.urdf").is_file()
    monkeypatch.setenv("HYBRID_IMPEDANCE_ROBOTS", str(tmp_path))
    assert hi.model.robots_dir() == tmp_path
    with pytest.raises(hi.ModelError, match="does not exist"):  # the override is really read
        hi.load_robot("planar_3r")


@pytest.mark.slow
def test_the_wheel_installs_and_runs_a_scenario_outside_the_repository(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=_ignore)
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    env = {k: v for k, v in os.environ.items() if k != "HYBRID_IMPEDANCE_ROBOTS"}
    env["PIP_NO_INDEX"] = "1"  # nothing is fetched: the build uses the venv's setuptools
    res = subprocess.run([*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(dist)],
                         capture_output=True, text=True, env=env, timeout=300, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    (wheel,) = dist.glob("hybrid_impedance-*.whl")
    assert wheel.name.startswith(f"hybrid_impedance-{_version.__version__}-")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        metadata = zf.read(f"hybrid_impedance-{_version.__version__}.dist-info/METADATA").decode()
    urdfs = sorted(p.name for p in (REPO / "src" / "hybrid_impedance" / "robots").glob("*.urdf"))
    assert urdfs and all(f"hybrid_impedance/robots/{u}" in names for u in urdfs), names
    assert "hybrid_impedance/py.typed" in names
    assert not [n for n in names if n.startswith("tests/") or "/tests/" in n or n.startswith("benchmarks/")]
    assert re.search(rf"^Version: {re.escape(_version.__version__)}$", metadata, re.M)

    site = tmp_path / "site"
    res = subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)],
                         capture_output=True, text=True, env=env, timeout=300, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    work = tmp_path / "work"
    work.mkdir()
    env = {**env, "PYTHONPATH": str(site), "NUMBA_CACHE_DIR": str(tmp_path / "numba"), "MPLBACKEND": "Agg"}

    def python(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=work, env=env,
                              timeout=600, check=False)

    # every library module the command line loads comes from the install, and so do the URDFs
    probe = python("-c", _PROBE)
    assert probe.returncode == 0, probe.stderr[-3000:]
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    root = site.resolve()
    assert Path(found["file"]).resolve() == root / "hybrid_impedance" / "__init__.py"
    assert len(found["files"]) > 20 and all(Path(f).resolve().is_relative_to(root) for f in found["files"])
    assert Path(found["robots"]).resolve() == root / "hybrid_impedance" / "robots"

    version = python("-m", "hybrid_impedance", "--version")
    assert version.returncode == 0 and version.stdout.strip() == f"hybrid_impedance {_version.__version__}"

    out = work / "static_push.json"
    run = python("-m", "hybrid_impedance", "run", "static_push", "--robot", "planar_3r", "--json", str(out),
                 "--no-progress")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    data = _strict_loads(out.read_text(encoding="utf-8"))
    assert data["passed"] is True and data["scenario"] == "static_push" and data["robot"] == "planar_3r"
    assert data["criteria"] and all(c["passed"] for c in data["criteria"].values())
