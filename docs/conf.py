"""Sphinx configuration of the hybrid_impedance documentation (``make docs``; tests/test_docs.py).

The pages: ``index.md`` (the README's introduction), ``usage.md`` (the README's usage, included),
``theory.md`` (the theory document, MyST with ``$`` maths), ``api/`` (generated from every public
``__all__`` by ``_ext/public_api.py``) and ``gallery.rst`` (every registered scenario with the figure
``gallery.py`` drew, by ``_ext/scenario_gallery.py``). The build needs no network: MathJax is loaded
by the reader's browser.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent / "_ext"))

import hybrid_impedance

project = "hybrid_impedance"
author = "hybrid_impedance authors"
copyright = "the hybrid_impedance authors, BSD-3-Clause"
release = version = hybrid_impedance.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_parser",
    "public_api",
    "scenario_gallery",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_static", "_ext", "Thumbs.db", ".DS_Store"]
root_doc = "index"

# MyST: $...$ and $$...$$ maths, \begin{...} environments, GitHub's ```math fences, heading anchors
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_fence_as_directive = ["math"]
myst_heading_anchors = 3

# Google-style docstrings (Args:, Returns:, Raises:, Attributes:)
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # Attributes: as fields, not as object descriptions that clash with dataclass fields
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"exclude-members": "__init__, __new__"}
python_use_unqualified_type_names = True
nitpicky = False

html_theme = "furo"
html_title = f"hybrid_impedance {release}"
html_static_path: list[str] = []  # the gallery's figures are copied as images, not as static files
