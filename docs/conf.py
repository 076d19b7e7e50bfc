"""Sphinx configuration of the sb3_epr docs (the layout of Stable-Baselines3's and sb3-contrib's)."""

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # autodoc documents this checkout

project = "sb3_epr"
author = "sb3_epr contributors"
copyright = "2026, sb3_epr contributors"
version = release = (ROOT / "sb3_epr" / "version.txt").read_text().strip()

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.viewcode"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build"]
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}
# SB3's own docstrings (inherited members, base classes) are not part of this site
nitpicky = False

html_theme = "sphinx_rtd_theme"
html_title = f"sb3_epr {release}"
