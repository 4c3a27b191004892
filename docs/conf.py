"""Sphinx configuration of the ocp-toolbox documentation.

Build (warnings are errors; about 2-3 minutes on two cores, the tutorials and the paper's
reproduction run during the build)::

    pip install -e ".[docs]"
    python -m sphinx -W -b html docs docs/_build/html

Generated, never committed: ``docs/auto_tutorials`` (sphinx-gallery, from
``examples/tutorials``), ``docs/generated`` (the reproduction run and the paper's claim
table) and ``docs/_build``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(DOCS / "_ext"))
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")

project = "ocp-toolbox"
author = "the ocp-toolbox authors"
copyright = "2026, the ocp-toolbox authors"  # noqa: A001 - Sphinx's name
release = version = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "ocp_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "generated", "Thumbs.db", ".DS_Store", "auto_tutorials/*.ipynb"]
templates_path: list[str] = []

# MyST: Markdown pages (design.md is read as it is on GitHub).
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# API reference from the numpydoc docstrings.
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # numpydoc's parameter lists already give the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()

# Tutorials: executed at every build, their figures shown.
sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples" / "tutorials"),
    "gallery_dirs": "auto_tutorials",
    "filename_pattern": r"plot_",
    "within_subsection_order": "FileNameSortKey",
    "download_all_examples": False,
    "abort_on_example_error": True,
    "remove_config_comments": True,
    "show_memory": False,
    "show_signature": False,
    "reset_modules": ("matplotlib",),
    "matplotlib_animations": False,
    "image_scrapers": ("ocp_docs_scraper.figure_scraper", "matplotlib"),  # ocp_toolbox.harness.plotting's figures too
    "min_reported_time": 1,
}

html_theme = "pydata_sphinx_theme"
html_title = "ocp-toolbox"
html_theme_options = {
    "navigation_depth": 2,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
}
html_static_path: list[str] = []
html_show_sourcelink = False
