"""The import layering of the library (docs/theory.md §11, issue "One compiled core").

Layers, bottom to top (a module may import its own layer and those below, never above)::

    base (errors, _validation, _atomic, _blas, _version, _revision, linalg, bundle, geometry, status, trajectories)
      → model → subspaces → qp → tasks → controllers → sim, viz → scenarios → study → cli

and no module imports another package's underscore module or underscore name (``qp._backend``
from ``controllers``, ``tasks.base._context``...): what crosses a package boundary is public. The
root package's own underscore modules (``_validation``, ``_atomic``, ``_blas``, ``_version``, ``_revision``) are
the library's shared helpers and may be imported from anywhere. Every import counts, including
those inside functions and under ``TYPE_CHECKING``. The package's ``__init__`` and ``__main__``
re-export and run everything and are not checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import hybrid_impedance

PACKAGE = Path(hybrid_impedance.__file__).resolve().parent
ROOT = "hybrid_impedance"

#: Rank of each top-level module or subpackage of the library (higher imports lower).
LAYERS: dict[str, int] = {
    "errors": 0, "_validation": 0, "_atomic": 0, "_blas": 0, "_version": 0, "_revision": 0,
    "linalg": 0, "bundle": 0, "geometry": 0, "status": 0, "trajectories": 0,
    "model": 1,
    "subspaces": 2,
    "qp": 3,
    "tasks": 4,
    "controllers": 5,
    "sim": 6, "viz": 6,
    "scenarios": 7,
    "study": 8,
    "cli": 9,
}
UNCHECKED = {"__init__", "__main__"}


def _module_name(rel: Path) -> list[str]:
    parts = list(rel.with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imported_modules(rel: Path, source: str) -> list[tuple[int, list[str], str | None]]:
    """(line, absolute module path below the root, imported name or None) of every library import."""
    package = [ROOT, *rel.parent.parts]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = [*base, *(node.module.split(".") if node.module else [])]
            else:
                mod = (node.module or "").split(".")
            if mod[0] != ROOT:
                continue
            for alias in node.names:
                out.append((node.lineno, mod[1:], alias.name))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                mod = alias.name.split(".")
                if mod[0] == ROOT:
                    out.append((node.lineno, mod[1:], None))
    return out


def violations(rel: Path, source: str) -> list[str]:
    """``"rel:line: why"`` for every import of ``source`` (the file ``rel`` below the package) that
    breaks the layering."""
    me = _module_name(rel)
    if not me or (len(me) == 1 and me[0] in UNCHECKED):
        return []
    if me[0] not in LAYERS:
        return [f"{rel}: module {me[0]!r} has no layer in LAYERS (add it)"]
    rank = LAYERS[me[0]]
    out = []
    for line, mod, name in imported_modules(rel, source):
        if not mod:  # ``from hybrid_impedance import x``: x is the module
            if name is None:
                continue
            mod, name = [name], None
        top = mod[0]
        if top not in LAYERS:
            out.append(f"{rel}:{line}: imports {'.'.join(mod)!r}, which has no layer")
            continue
        if LAYERS[top] > rank:
            out.append(f"{rel}:{line}: {me[0]} (layer {rank}) imports {'.'.join(mod)} (layer {LAYERS[top]})")
        if top == me[0]:
            continue  # the same package: its private modules are its own
        private = [p for p in mod[1:] if p.startswith("_") and p != "__init__"]
        if private:
            out.append(f"{rel}:{line}: imports the private module {'.'.join(mod)} of another package")
        elif name is not None and name.startswith("_") and not name.startswith("__"):
            target = ".".join(mod)
            out.append(f"{rel}:{line}: imports the private name {name} of {target}")
    return out


def package_files() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_keeps_the_layering() -> None:
    found = [v for path in package_files()
             for v in violations(path.relative_to(PACKAGE), path.read_text(encoding="utf-8"))]
    assert not found, "layering broken:\n" + "\n".join(found)


def test_every_top_level_module_has_a_layer() -> None:
    tops = {_module_name(p.relative_to(PACKAGE))[0] for p in package_files()
            if _module_name(p.relative_to(PACKAGE))}
    assert tops - UNCHECKED <= set(LAYERS), sorted(tops - UNCHECKED - set(LAYERS))
    assert set(LAYERS) <= tops, sorted(set(LAYERS) - tops)  # no stale entries


@pytest.mark.parametrize(("rel", "source", "expected"), [
    # upward: a task reads the simulator's surfaces (the layering before geometry.py)
    ("tasks/additional.py", "from ..sim.contacts import Plane\n", "tasks (layer 4) imports sim.contacts (layer 6)"),
    # upward, under TYPE_CHECKING and absolute: the plots read the scenarios' result type
    ("viz/plots.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
     "    from hybrid_impedance.scenarios.core import ScenarioResult\n", "viz (layer 6) imports scenarios.core"),
    # upward inside a function
    ("model/state.py", "def f():\n    from ..subspaces import kernels\n", "model (layer 1) imports subspaces"),
    # another package's private module, downward
    ("controllers/ahic.py", "from ..qp import _backend\n", "private name _backend of qp"),
    ("controllers/exhic.py", "from ..subspaces._linalg import eye\n", "private module subspaces._linalg"),
    # another package's private name
    ("controllers/ahic.py", "from ..tasks.base import _context\n", "private name _context of tasks.base"),
    # a module nobody placed
    ("newthing/core.py", "import numpy\n", "no layer"),
])
def test_the_check_bites(rel: str, source: str, expected: str) -> None:
    found = violations(Path(rel), source)
    assert any(expected in v for v in found), found


@pytest.mark.parametrize(("rel", "source"), [
    ("controllers/ahic.py", "from . import _ahic_kernel\nfrom ._ahic_kernel import ahic_step\n"),  # own package
    ("controllers/ahic.py", "from .._validation import positive\nfrom ..qp import kernels\n"),  # shared, public
    ("sim/simulator.py", "from ..controllers.base import ControllerBase\nfrom ..viz import plots\n"),  # lower, same
    ("cli.py", "from . import scenarios\nfrom .viz.meshcat import replay\n"),
])
def test_allowed_imports_pass(rel: str, source: str) -> None:
    assert violations(Path(rel), source) == []
