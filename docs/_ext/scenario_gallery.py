"""Sphinx extension: ``.. scenario-gallery::`` lists every registered scenario with its figure.

For each scenario of :func:`hybrid_impedance.scenarios.describe` (registration order): its name,
family and description from the registry, and the figure and pass criteria that ``docs/gallery.py``
saved in ``_static/gallery/<name>.png`` and ``<name>.json``. A registered scenario without them, or
a figure of a scenario that is no longer registered, is a build warning (an error under ``-W``).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

GALLERY_DIR = "_static/gallery"


def escape(text: str) -> str:
    """``text`` as literal reStructuredText (every markup character backslash-escaped)."""
    return re.sub(r"([\\`*_|\[\]<>:])", r"\\\1", text)


def _number(x: float | None) -> str:
    return "not measured" if x is None or not math.isfinite(x) else f"{x:.4g}"


def criteria_rst(criteria: dict) -> list[str]:
    """A table of the recorded criteria: name, measured value, bound, verdict, description."""
    lines = [".. list-table::", "   :header-rows: 1", "   :widths: 22 16 16 8 38", "",
             "   * - criterion", "     - measured", "     - pass if", "     -", "     - what"]
    for name, c in criteria.items():
        unit = f" {c['unit']}" if c.get("unit") else ""
        unbounded = c["limit"] is None or not math.isfinite(c["limit"])  # null in the record: only reported
        bound = "(reported)" if unbounded else f"{c['op']} {_number(c['limit'])}{unit}"
        measured = _number(c["value"]) + (unit if c["value"] is not None else "")
        lines += [f"   * - ``{name}``", f"     - {escape(measured)}", f"     - {escape(bound)}",
                  f"     - {'pass' if c['passed'] else 'FAIL'}", f"     - {escape(c.get('description') or '') or ' '}"]
    return [*lines, ""]


def gallery_rst(rows: list[tuple[str, str, str]], folder: Path, warn) -> list[str]:
    """The gallery's reStructuredText for the ``(name, family, description)`` rows; ``warn(msg)`` for gaps."""
    lines: list[str] = []
    for name, family, description in rows:
        png, record = folder / f"{name}.png", folder / f"{name}.json"
        title = escape(name)
        lines += [title, "-" * len(title), "", f"**{escape(family)}**: {escape(description)}", ""]
        if record.exists():
            rec = json.loads(record.read_text(encoding="utf-8"))
            verdict = "passed" if rec["passed"] else "FAILED"
            lines += [f"``python -m hybrid_impedance run {name}``: on ``{rec['robot']}``, "
                      f"{_number(rec['duration'])} s simulated, {verdict}:", ""]
            lines += criteria_rst(rec["criteria"])
        else:
            warn(f"scenario {name!r} has no recorded criteria ({record}); run `make gallery` "
                 f"(or python docs/gallery.py {name})")
        if png.exists():
            lines += [f".. image:: /{GALLERY_DIR}/{name}.png", f"   :alt: the figure of the scenario {name}", ""]
        else:
            warn(f"scenario {name!r} has no figure ({png}); run `make gallery` (or python docs/gallery.py {name})")
    registered = {name for name, _, _ in rows}
    for stale in sorted(folder.glob("*.png")) + sorted(folder.glob("*.json")):
        if stale.stem not in registered:
            warn(f"{stale} belongs to no registered scenario: delete it or rerun `make gallery`")
    return lines


def setup(app):
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util import logging
    from sphinx.util.docutils import SphinxDirective
    from sphinx.util.nodes import nested_parse_with_titles

    logger = logging.getLogger(__name__)

    class ScenarioGallery(SphinxDirective):
        has_content = False

        def run(self):
            from hybrid_impedance import scenarios

            folder = Path(self.env.srcdir) / GALLERY_DIR
            registry = Path(scenarios.__file__).parent
            for f in sorted(folder.glob("*")) + sorted(registry.glob("*.py")):  # figures, records, registrations
                self.env.note_dependency(str(f))
            rows = scenarios.describe()
            where = (self.env.docname, self.lineno)
            rst = gallery_rst(rows, folder, lambda msg: logger.warning(msg, location=where))
            box = nodes.section()
            box.document = self.state.document
            nested_parse_with_titles(self.state, StringList(rst, source="<scenario-gallery>"), box)
            return box.children

    app.add_directive("scenario-gallery", ScenarioGallery)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
