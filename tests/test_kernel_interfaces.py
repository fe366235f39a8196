"""The compiled kernels' interfaces (docs/theory.md §11, issue "One compiled core"): no kernel takes more
than 12 parameters (a step takes its state, a bundle per task or stack, a workspace), results are
named (no ``out[-k]``), and the controllers read other packages' objects through public views only
(``tests/test_layering.py`` checks the imports; this checks the attribute reads).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import hybrid_impedance

PACKAGE = Path(hybrid_impedance.__file__).resolve().parent
MAX_PARAMETERS = 12


def _kernels(source: str) -> list[tuple[str, int]]:
    """(name, parameter count) of every ``@njit`` function of a module's source."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef) and any("njit" in ast.unparse(d) for d in node.decorator_list):
            args = node.args
            out.append((node.name, len(args.posonlyargs) + len(args.args) + len(args.kwonlyargs)))
    return out


def _negative_indexed_results(source: str) -> list[str]:
    """``out[-k]`` reads of a result vector (a subscript of a name called ``out`` by a negative constant)."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id == "out"
                and isinstance(node.slice, ast.UnaryOp) and isinstance(node.slice.op, ast.USub)):
            hits.append(ast.unparse(node))
    return hits


def _sources() -> list[tuple[str, str]]:
    return [(str(p.relative_to(PACKAGE)), p.read_text()) for p in sorted(PACKAGE.rglob("*.py"))]


def test_no_kernel_takes_more_than_twelve_parameters():
    kernels = [(f"{path}:{name}", n) for path, src in _sources() for name, n in _kernels(src)]
    assert len(kernels) > 50  # the scan sees the compiled core
    wide = [(name, n) for name, n in kernels if n > MAX_PARAMETERS]
    assert not wide, wide


def test_no_result_is_read_by_a_negative_index():
    hits = [(path, hit) for path, src in _sources() for hit in _negative_indexed_results(src)]
    assert not hits, hits


def test_the_scans_bite():
    params = ", ".join(f"a{i}" for i in range(13))
    wide = f"from numba import njit\n\n@njit(cache=True)\ndef k({params}):\n    return 0\n"
    assert _kernels(wide) == [("k", 13)]
    assert _negative_indexed_results("def f(out):\n    return out[-4]\n") == ["out[-4]"]


#: Names under which the controller modules hold other packages' objects (what a read ``<name>._x`` means).
_FOREIGN = {"main", "task", "stack", "solver", "vs", "acs", "traj", "basis", "V_basis", "N_basis"}


def _private_reads(source: str) -> list[str]:
    """Reads of an underscore attribute of another package's object: ``main._pack``, ``self.stack._x``,
    ``self.main._y``, ``stack.solver._z`` (the names of :data:`_FOREIGN`)."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
            continue
        base = node.value
        name = base.id if isinstance(base, ast.Name) else base.attr if isinstance(base, ast.Attribute) else None
        if name in _FOREIGN:
            hits.append(ast.unparse(node))
    return hits


@pytest.mark.parametrize("module", ["ahic.py", "exhic.py", "self_motion.py", "adaptive.py", "base.py"])
def test_the_compiled_controllers_read_tasks_and_solvers_through_public_views(module):
    assert _private_reads((PACKAGE / "controllers" / module).read_text()) == []


def test_the_private_read_scan_bites():
    assert _private_reads("def f(self, main):\n    return main._pack, self.stack._limit_inputs, self._own\n") == [
        "main._pack", "self.stack._limit_inputs"]
