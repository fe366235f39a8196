"""Sphinx extension: the API reference generated from the ``__all__`` of every public module.

``.. public-api:: hybrid_impedance.controllers`` (in ``docs/api/<module>.rst``) writes the module's
docstring, a summary table of every name in its ``__all__`` and the full description of each object
whose *home* is this module. An object exported by several public modules (``Limits`` by
``hybrid_impedance``, ``controllers`` and ``tasks``) is described once, in its home: the public module
that is a prefix of the module defining it (``tasks`` for ``tasks.stack.Limits``), the deepest one
first; the other modules' tables link there. A new name in an ``__all__`` therefore appears without
editing the docs; a new public module without its page is a build warning.

References to an object under its defining path (``hybrid_impedance.tasks.stack.Limits`` in a
signature or a base class) are redirected to its home.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

PACKAGE = "hybrid_impedance"
#: Public modules below the first level (not re-exported by their package's ``__all__``).
EXTRA_MODULES = ("hybrid_impedance.viz.plots", "hybrid_impedance.viz.meshcat")
#: The folder of the per-module pages, relative to the Sphinx source folder.
API_DIR = "api"

GROUPS = (("module", "Modules"), ("class", "Classes"), ("function", "Functions"), ("exception", "Exceptions"),
          ("data", "Constants"))


def public_modules(package: str = PACKAGE, extra: Iterable[str] = EXTRA_MODULES) -> list[str]:
    """The package, its first-level modules not starting with ``_`` that define ``__all__``, and ``extra``."""
    pkg = importlib.import_module(package)
    found = [package]
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        name = f"{package}.{info.name}"
        if hasattr(importlib.import_module(name), "__all__"):
            found.append(name)
    found += [m for m in extra if m not in found]
    return found


def kind_of(obj: Any) -> str:
    """``module``, ``exception``, ``class``, ``function`` or ``data``."""
    if inspect.ismodule(obj):
        return "module"
    if inspect.isclass(obj):
        return "exception" if issubclass(obj, BaseException) else "class"
    if inspect.isroutine(obj) or callable(obj):  # also numba's dispatchers and intrinsics
        return "function"
    return "data"


def _identity(name: str, obj: Any) -> tuple:
    # two constants with one value (OK = 0, ERR_X = 0) are different names: data is keyed by name too
    return ("data", name, id(obj)) if kind_of(obj) == "data" else ("obj", id(obj))


def data_home(name: str, obj: Any, package: str = PACKAGE) -> str | None:
    """The module of ``package`` whose source assigns ``name`` (to ``obj``) at top level."""
    pattern = re.compile(rf"^{re.escape(name)}\s*(:[^=\n]*)?=", re.M)
    for modname, mod in sorted(sys.modules.items()):
        if not (modname == package or modname.startswith(package + ".")) or mod is None:
            continue
        if getattr(mod, name, pattern) is not obj:
            continue
        try:
            source = inspect.getsource(mod)
        except (OSError, TypeError):
            continue
        if pattern.search(source):
            return modname
    return None


def defining_module(name: str, obj: Any) -> str | None:
    if kind_of(obj) == "data":
        return data_home(name, obj)
    if kind_of(obj) == "module":
        return obj.__name__
    return getattr(obj, "__module__", None)


def exported(module: ModuleType) -> list[tuple[str, Any]]:
    """(name, object) of every name in ``module.__all__``, in that order."""
    return [(name, getattr(module, name)) for name in module.__all__]


def homes(modules: Sequence[str]) -> dict[tuple[str, str], str]:
    """``(module, name) -> home module`` for every name of every module's ``__all__``.

    The home of an object is, among the public modules exporting it, the deepest one that is a prefix
    of its defining module (ties: the first in ``modules``), else the deepest exporting one, the
    package itself last.
    """
    exporters: dict[tuple, list[str]] = {}
    objects: dict[tuple, tuple[str, Any]] = {}
    for modname in modules:
        for name, obj in exported(importlib.import_module(modname)):
            key = _identity(name, obj)
            exporters.setdefault(key, []).append(modname)
            objects.setdefault(key, (name, obj))
    out: dict[tuple[str, str], str] = {}
    for key, mods in exporters.items():
        name, obj = objects[key]
        defining = defining_module(name, obj) or ""

        def rank(m: str, defining: str = defining) -> tuple:
            prefix = defining == m or defining.startswith(m + ".")
            return (not prefix, m.count(".") == 0, -m.count("."), modules.index(m))

        home = min(mods, key=rank)
        for m in mods:
            out[(m, name)] = home
    return out


def _summary(name: str, obj: Any) -> str:
    if kind_of(obj) == "data":
        home = data_home(name, obj)
        doc = _attr_doc(home, name) if home else ""
    else:
        doc = inspect.getdoc(obj) or ""
    para = doc.strip().split("\n\n")[0]
    text = " ".join(line.strip() for line in para.splitlines())
    return text[:-1] if text.endswith("::") else text


def _attr_doc(modname: str, name: str) -> str:
    from sphinx.pycode import ModuleAnalyzer

    try:
        docs = ModuleAnalyzer.for_module(modname).find_attr_docs()
    except Exception:  # no source: no doc comment
        return ""
    return "\n".join(docs.get(("", name), []))


def _value(obj: Any) -> str | None:
    from sphinx.util.inspect import object_description

    text = object_description(obj)
    return text if len(text) <= 80 and "\n" not in text else None


def _indent(text: str, by: str = "   ") -> list[str]:
    return [by + line if line.strip() else "" for line in text.splitlines()]


def module_rst(modname: str, home: dict[tuple[str, str], str], modules: Sequence[str]) -> list[str]:
    """The reStructuredText of one module's page (below its title)."""
    module = importlib.import_module(modname)
    lines = [f".. automodule:: {modname}", ""]
    items = exported(module)
    lines += [".. list-table::", "   :widths: 30 70", "   :class: api-summary", ""]
    for name, obj in items:
        kind = kind_of(obj)
        if kind == "module":
            ref = f":py:mod:`{name} <{obj.__name__}>`" if obj.__name__ in modules else f"``{name}``"
        else:
            ref = f":py:obj:`{name} <{home[(modname, name)]}.{name}>`"
        summary = _summary(name, obj) or " "
        lines += [f"   * - {ref}", f"     - {summary}"]
    lines.append("")
    for kind, title in GROUPS:
        here = [(n, o) for n, o in items if kind_of(o) == kind and (kind == "module" or home[(modname, n)] == modname)]
        if not here or kind == "module":
            continue
        lines += [f".. rubric:: {title}", ""]
        for name, obj in here:
            full = f"{modname}.{name}"
            if kind == "class":
                lines += [f".. autoclass:: {full}", "   :members:", "   :show-inheritance:", ""]
            elif kind == "exception":
                lines += [f".. autoexception:: {full}", "   :members:", "   :show-inheritance:", ""]
            elif kind == "function":
                lines += [f".. autofunction:: {full}", ""]
            else:
                lines += [f".. py:data:: {name}", f"   :module: {modname}"]
                value = _value(obj)
                if value is not None:
                    lines.append(f"   :value: {value}")
                lines.append("")
                owner = data_home(name, obj)
                doc = _attr_doc(owner, name) if owner else ""
                lines += [*_indent(doc), ""] if doc else []
    return lines


def page_name(modname: str) -> str:
    """The docname of a module's page: ``api/hybrid_impedance.controllers``."""
    return f"{API_DIR}/{modname}"


def page_rst(modname: str) -> str:
    """The source of a module's page (``docs/api/<module>.rst``)."""
    return f"{modname}\n{'=' * len(modname)}\n\n.. public-api:: {modname}\n"


def home_target(target: str, context: str | None, home: dict[tuple[str, str], str]) -> str | None:
    """Where a reference that found no target points: the object's home, or ``None`` (leave it).

    ``hybrid_impedance.tasks.stack.Limits`` (a signature, a base class) and ``Limits`` written in a
    module that re-exports it (``context``) or exported by one home only become ``hybrid_impedance.tasks.Limits``;
    an attribute (``Simulator.run``) follows its class.
    """
    parts = target.split(".")
    if target.startswith(PACKAGE + "."):
        for i in range(len(parts) - 1, 0, -1):
            modpath = ".".join(parts[:i])
            if modpath in sys.modules:
                break
        else:
            return None
        name, rest = parts[i], parts[i + 1:]
        if (modpath, name) in home:
            found = home[(modpath, name)]
        else:
            obj = getattr(sys.modules[modpath], name, _MISSING)
            if obj is _MISSING or kind_of(obj) == "module":
                return None
            key = _identity(name, obj)
            found = next((h for (m, n), h in home.items()
                          if n == name and _identity(n, getattr(sys.modules[m], n)) == key), None)
    else:
        name, rest = parts[0], parts[1:]
        found = home.get((context or "", name))
        if found is None:
            candidates = {h for (_, n), h in home.items() if n == name}
            found = candidates.pop() if len(candidates) == 1 else None
    if found is None:
        return None
    new = ".".join([found, name, *rest])
    return new if new != target else None


_MISSING = object()


# ---------------------------------------------------------------- Sphinx glue


_CACHE: dict[str, tuple[list[str], dict[tuple[str, str], str]]] = {}


def _state(env=None) -> tuple[list[str], dict[tuple[str, str], str]]:
    # computed once per build (builder-inited clears it), never pickled with the environment
    if "state" not in _CACHE:
        modules = public_modules()
        _CACHE["state"] = (modules, homes(modules))
    return _CACHE["state"]


def setup(app):
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util import logging
    from sphinx.util.docutils import SphinxDirective

    logger = logging.getLogger(__name__)

    class PublicAPI(SphinxDirective):
        required_arguments = 1
        has_content = False

        def run(self):
            modname = self.arguments[0]
            modules, home = _state(self.env)
            if modname not in modules:
                logger.warning(f"public-api: {modname!r} is not a public module ({modules})",
                               location=(self.env.docname, self.lineno))
                return []
            self.env.note_dependency(importlib.import_module(modname).__file__)  # its __all__
            rst = module_rst(modname, home, modules)
            box = nodes.container()
            self.state.nested_parse(StringList(rst, source=f"<public-api {modname}>"), self.content_offset, box)
            return box.children

    def check_pages(app):
        _CACHE.clear()
        modules, _ = _state()
        src = Path(app.srcdir)
        for modname in modules:
            page = src / f"{page_name(modname)}.rst"
            if not page.exists():
                logger.warning(f"the public module {modname} has no API page: create {page} containing\n"
                               f"{page_rst(modname)}")
        for page in sorted((src / API_DIR).glob(f"{PACKAGE}*.rst")):
            if page.stem not in modules:
                logger.warning(f"{page} documents {page.stem}, which is not a public module ({modules})")

    def redirect(app, env, node, contnode):
        if node.get("refdomain") != "py":
            return None
        _, home = _state()
        target = home_target(node.get("reftarget", ""), node.get("py:module"), home)
        if target is None:
            return None
        return env.get_domain("py").resolve_xref(env, node["refdoc"], app.builder, node.get("reftype", "obj"),
                                                 target, node, contnode)

    app.add_directive("public-api", PublicAPI)
    app.connect("builder-inited", lambda app: check_pages(app))
    app.connect("missing-reference", redirect)
    return {"parallel_read_safe": False, "parallel_write_safe": True}
