"""The library must not contain a line that only works for the two reference robots (SCENARIOS.md).

Every file under ``src/hybrid_impedance/`` is searched (case-insensitive) for ``panda`` and
``planar_3r``. Allowed, and nothing else:

* ``model/loaders.py`` — the robot registry (names, tip frames, locked fingers);
* files under ``robots/`` — the registry's own robot descriptions (the URDFs the wheel ships);
* files under ``scenarios/`` — scenario defaults (start postures, default robots) and the
  scenario names SCENARIOS.md fixes (``panda_wipe``, ...);
* in ``cli.py``, the ``DEMO_SCENARIO = "..."`` assignment (a scenario name);
* docstrings of Python files (module, class and function docstrings): prose that names a robot
  as an example cannot special-case behaviour. Comments, string literals and identifiers
  elsewhere are code and are checked.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import hybrid_impedance

PACKAGE = Path(hybrid_impedance.__file__).resolve().parent
WORDS = re.compile(r"panda|planar_3r", re.IGNORECASE)
ALLOWED_FILES = {"model/loaders.py"}
ALLOWED_DIRS = ("scenarios/", "robots/")
ALLOWED_LINES = {"cli.py": re.compile(r"^DEMO_SCENARIO\s*(:\s*\w+\s*)?=\s*[\"'][\w-]+[\"']\s*$")}


def docstring_lines(source: str) -> set[int]:
    """Line numbers (1-based) covered by module, class and function docstrings."""
    lines: set[int] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = getattr(node, "body", [])
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                lines.update(range(body[0].lineno, body[0].end_lineno + 1))
    return lines


def offending_lines(rel: str, text: str) -> list[str]:
    """``"rel:line: text"`` for every line of a file that names a reference robot outside the allow-list."""
    if rel in ALLOWED_FILES or rel.startswith(ALLOWED_DIRS):
        return []
    skip = docstring_lines(text) if rel.endswith(".py") else set()
    allowed = ALLOWED_LINES.get(rel)
    out = []
    for i, line in enumerate(text.splitlines(), start=1):
        if i in skip or not WORDS.search(line):
            continue
        if allowed is not None and allowed.match(line.strip()):
            continue
        out.append(f"{rel}:{i}: {line.strip()}")
    return out


def package_files() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                  and p.suffix not in (".pyc", ".pyo", ".so"))


def test_no_line_special_cases_a_reference_robot():
    found = []
    for path in package_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:  # a binary file cannot hold a special case we could read
            continue
        found += offending_lines(path.relative_to(PACKAGE).as_posix(), text)
    assert not found, "robot-specific lines outside the registry and scenario defaults:\n" + "\n".join(found)


@pytest.mark.parametrize(("rel", "text", "bad"), [
    ("controllers/x.py", 'def f(robot):\n    if robot.name == "panda":\n        return 1\n', 1),
    ("controllers/x.py", "x = 1  # tuned for the Panda\n", 1),
    ("tasks/x.py", 'def f():\n    """Works on any arm, e.g. the Panda or planar_3r."""\n    return 0\n', 0),
    ("model/loaders.py", '_REGISTRY = {"panda": 1}\n', 0),
    ("scenarios/spatial.py", 'DEFAULT_Q0 = {"panda": (0.0,)}\n', 0),
    ("cli.py", 'DEMO_SCENARIO = "panda_wipe"\n', 0),
    ("cli.py", 'if name == "panda_wipe":\n    pass\n', 1),
    ("py.typed", "panda\n", 1),
    ("robots/planar_3r.urdf", '<robot name="planar_3r">\n', 0),
])
def test_the_check_bites(rel, text, bad):
    assert len(offending_lines(rel, text)) == bad
