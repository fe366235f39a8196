"""The documentation site builds with warnings as errors and holds every public name, the theory's
maths, the README's usage and every registered scenario (docs/, ``make docs``)."""

from __future__ import annotations

import html
import importlib
import importlib.util
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

from hybrid_impedance import scenarios

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _load(name: str) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(f"_docs_ext_{name}", DOCS / "_ext" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


public_api = _load("public_api")
scenario_gallery = _load("scenario_gallery")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    import myst_parser  # noqa: F401  (make test installs the docs extra: missing is a failure, not a skip)
    import sphinx  # noqa: F401

    out = tmp_path_factory.mktemp("docs") / "html"
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, f"the docs build failed or warned:\n{res.stderr[-6000:]}"
    assert "WARNING" not in res.stderr and "ERROR" not in res.stderr, res.stderr[-6000:]
    return out


def _text(page: Path | str, sep: str = " ") -> str:
    """The visible text of a page's article: its markup replaced by ``sep``."""
    body = page.read_text(encoding="utf-8") if isinstance(page, Path) else page
    body = body.split("<article", 1)[-1].split("</article>", 1)[0]
    return html.unescape(re.sub(r"<[^>]+>", sep, body))


# ------------------------------------------------------------------ the built site


def test_api_pages_hold_every_public_name(site):
    modules = public_api.public_modules()
    assert {"hybrid_impedance", "hybrid_impedance.controllers", "hybrid_impedance.model", "hybrid_impedance.qp",
            "hybrid_impedance.subspaces", "hybrid_impedance.tasks", "hybrid_impedance.sim", "hybrid_impedance.viz",
            "hybrid_impedance.scenarios", "hybrid_impedance.errors", "hybrid_impedance.geometry",
            "hybrid_impedance.linalg", "hybrid_impedance.status", "hybrid_impedance.trajectories"} <= set(modules)
    home = public_api.homes(modules)
    missing, undescribed = [], []
    for modname in modules:
        page = site / "api" / f"{modname}.html"
        assert page.exists(), f"no API page for {modname}"
        raw = page.read_text(encoding="utf-8")
        words = set(re.findall(r"[\w.]+", _text(page)))
        for name in importlib.import_module(modname).__all__:
            if name not in words:
                missing.append(f"{modname}.{name}")
            h = home[(modname, name)]
            if h == modname and public_api.kind_of(getattr(sys.modules[modname], name)) != "module" \
                    and f'id="{modname}.{name}"' not in raw:
                undescribed.append(f"{modname}.{name}")
            elif h != modname:  # the summary table links to the one description
                assert f'href="{h}.html#{h}.{name}"' in raw, f"{modname}.{name} does not link to its home {h}"
    assert not missing, f"public names absent from their API page: {missing}"
    assert not undescribed, f"public objects without a description in their home page: {undescribed}"


def test_theory_maths_is_rendered(site):
    raw = (site / "theory.html").read_text(encoding="utf-8")
    assert len(re.findall(r'<div class="math notranslate nohighlight">', raw)) > 50  # $$...$$ and ```math
    assert len(re.findall(r'<span class="math notranslate nohighlight">', raw)) > 300  # $...$
    assert "mathjax" in raw.lower()
    text = re.sub(r'<(span|div) class="math notranslate nohighlight">.*?</\1>', " ", raw, flags=re.S)
    assert "$" not in _text(text), "a $ of docs/theory.md was not parsed as maths"
    assert "highlight-math" not in raw  # a ```math fence left as a code block


def test_usage_page_is_the_readme_usage(site):
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    usage = readme.split("## Usage", 1)[1]
    text = " ".join(_text(site / "usage.html", sep="").split())
    blocks = re.findall(r"```python\n(.*?)```", usage, flags=re.S)
    assert blocks
    for line in "\n".join(blocks).splitlines():  # every line of the README's examples, in the page
        assert " ".join(line.split()) in text, line
    assert 'href="theory.html"' in (site / "index.html").read_text(encoding="utf-8")


def test_gallery_names_every_registered_scenario(site):
    raw = (site / "gallery.html").read_text(encoding="utf-8")
    text = _text(site / "gallery.html")
    for name, _, description in scenarios.describe():
        assert f'<section id="{name.replace("_", "-")}">' in raw, name
        assert " ".join(description.split()) in " ".join(text.split()), name
        assert f'src="_images/{name}.png"' in raw, f"no figure of {name}"


# ------------------------------------------------------------------ the generators (fast)


def test_every_public_module_has_a_page():
    for modname in public_api.public_modules():
        page = DOCS / f"{public_api.page_name(modname)}.rst"
        assert page.exists() and f".. public-api:: {modname}" in page.read_text(encoding="utf-8"), page


def test_a_new_public_name_is_documented(monkeypatch):
    from hybrid_impedance.tasks import Limits

    fake = types.ModuleType("hybrid_impedance_fake")

    def brand_new(x: float) -> float:
        """A function nobody documented by hand."""
        return x

    brand_new.__module__ = fake.__name__
    fake.brand_new, fake.Limits, fake.ANSWER = brand_new, Limits, 42
    fake.__all__ = ["ANSWER", "Limits", "brand_new"]
    monkeypatch.setitem(sys.modules, fake.__name__, fake)
    modules = [fake.__name__, "hybrid_impedance.tasks", "hybrid_impedance.controllers"]
    home = public_api.homes(modules)
    assert home[(fake.__name__, "brand_new")] == fake.__name__
    # Limits is defined in tasks.stack: described once, in tasks; the others link there
    assert home[(fake.__name__, "Limits")] == home[("hybrid_impedance.controllers", "Limits")] \
        == "hybrid_impedance.tasks"
    rst = "\n".join(public_api.module_rst(fake.__name__, home, modules))
    assert f".. autofunction:: {fake.__name__}.brand_new" in rst
    assert f":py:obj:`brand_new <{fake.__name__}.brand_new>`" in rst and "A function nobody documented" in rst
    assert ":py:obj:`Limits <hybrid_impedance.tasks.Limits>`" in rst and ".. autoclass::" not in rst
    assert f".. py:data:: ANSWER\n   :module: {fake.__name__}\n   :value: 42" in rst
    fake.__all__.remove("brand_new")
    assert "brand_new" not in "\n".join(public_api.module_rst(fake.__name__, public_api.homes(modules), modules))


def test_references_to_defining_modules_go_home():
    modules = public_api.public_modules()
    home = public_api.homes(modules)
    go = public_api.home_target
    assert go("hybrid_impedance.tasks.stack.Limits", None, home) == "hybrid_impedance.tasks.Limits"
    assert go("hybrid_impedance.sim.simulator.Simulator.run", None, home) == "hybrid_impedance.sim.Simulator.run"
    assert go("TaskStack", "hybrid_impedance.controllers", home) == "hybrid_impedance.tasks.TaskStack"
    assert go("hybrid_impedance.tasks.Limits", None, home) is None  # already home
    assert go("no_such_name", None, home) is None


def test_gallery_warns_about_a_scenario_nobody_drew(tmp_path):
    record = {"robot": "planar_3r", "duration": 1.0, "passed": True,
              "criteria": {"err": {"value": 0.1, "limit": 0.2, "op": "<=", "unit": "N", "passed": True,
                                   "description": "steady |F_n - F_d|"},
                           "seen": {"value": None, "limit": None, "op": "<=", "unit": "m", "passed": True}}}
    (tmp_path / "drawn.png").write_bytes(b"png")
    (tmp_path / "drawn.json").write_text(json.dumps(record))
    (tmp_path / "renamed.png").write_bytes(b"png")
    warnings: list[str] = []
    rst = "\n".join(scenario_gallery.gallery_rst([("drawn", "f", "a *drawn* one"), ("new_one", "f", "nobody drew it")],
                                                 tmp_path, warnings.append))
    assert ".. image:: /_static/gallery/drawn.png" in rst and r"new\_one" in rst and r"a \*drawn\* one" in rst
    assert r"steady \|F\_n - F\_d\|" in rst  # descriptions are literal text, not markup
    assert "- not measured\n     - (reported)\n" in rst  # null: no value, no bound
    assert len(warnings) == 3, warnings  # new_one: no record, no figure; renamed.png: no scenario
    assert sum("'new_one'" in w for w in warnings) == 2 and any("renamed.png" in w for w in warnings)


def test_gallery_figures_are_drawn_and_small():
    folder = DOCS / scenario_gallery.GALLERY_DIR
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token}")

    for name in scenarios.names():
        assert (folder / f"{name}.png").exists() and (folder / f"{name}.json").exists(), \
            f"scenario {name} is not in the gallery: run `make gallery`"
        record = json.loads((folder / f"{name}.json").read_text(encoding="utf-8"), parse_constant=refuse)
        assert record["scenario"] == name and record["criteria"]
    assert sum(f.stat().st_size for f in folder.iterdir()) < 3e6
