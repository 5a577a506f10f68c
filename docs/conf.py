"""Sphinx configuration of the sb3-dora documentation (MyST markdown pages, autodoc for the API).

Build with warnings as errors, as CI does::

    sphinx-build -W --keep-going -b html docs docs/_build/html
"""

from __future__ import annotations

import sys
from pathlib import Path

# Document the checkout's code, whatever copy of the two packages the environment has installed.
ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "nonstationary_envs" / "src")]

import sb3_dora  # noqa: E402

project = "sb3-dora"
author = "The sb3-dora developers"
copyright = "2026, The sb3-dora developers"
version = release = sb3_dora.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build"]

# Anchors for the section titles of every page, so that pages link to each other's sections.
myst_heading_anchors = 3

# The docstrings are reST with :param: fields, which autodoc reads as they are.
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"members": True, "show-inheritance": True}
# A member without a docstring of its own is left out, rather than shown with its base class's (torch's and SB3's
# docstrings are written for their own documentation builds).
autodoc_inherit_docstrings = False

html_theme = "alabaster"
html_title = f"sb3-dora {release}"
html_theme_options = {"description": "DORA and its baselines for offline meta-RL, on Stable-Baselines3"}
