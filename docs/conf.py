"""
Sphinx configuration of the API reference: ``sphinx-build -W -b html docs docs/_build/html``
(``pip install -e ".[docs]"``). The pages of docs/ are Markdown (myst-parser); the reference is
autodoc from the docstrings, which are reStructuredText with ``:param name:`` fields, as SB3's.
"""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # document this checkout, installed or not

import sb3_anq  # noqa: E402

project = "sb3-anq"
author = "sb3-anq developers"
copyright = "2026, sb3-anq developers"
release = sb3_anq.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

# The pages link to files outside docs/ (hyperparams/anq.yml, results/..., CHANGELOG.md): those stay
# links to the files, not documents of the site.
myst_heading_anchors = 3
suppress_warnings: list[str] = []

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
# Heavy or optional imports that the reference does not need to run.
autodoc_mock_imports: list[str] = []

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-anq {release}"
