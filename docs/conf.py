"""Sphinx configuration of psirl's documentation site (``pip install -e ".[docs]"``, then
``sphinx-build -W --keep-going -b html docs docs/_build/html``).

MyST Markdown pages, tutorials that are MyST (jupytext) Markdown notebooks executed at every build
(myst-nb), and an API reference generated from the numpydoc docstrings (autodoc, autosummary, napoleon).
"""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("PSIRL_CACHE_DIR", "")  # no compilation cache written by the build

project = "psirl"
author = "the psirl developers"
copyright = "2026, the psirl developers"

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb"}
exclude_patterns = ["_build", "report.png", "**/.ipynb_checkpoints", "results/**"]
root_doc = "index"

myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

# notebooks: executed at every build, a failing cell fails the build
nb_execution_mode = "force"
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_show_tb = True

autosummary_generate = True
autodoc_default_options = {"members": True, "ignore-module-all": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_mock_imports = ["ray"]
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False
napoleon_use_ivar = True  # NamedTuple fields are documented once, by autodoc

html_theme = "sphinx_book_theme"
html_title = "psirl"
html_theme_options = {"show_toc_level": 2}
suppress_warnings = ["myst.header", "config.cache"]
