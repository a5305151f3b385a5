"""Sphinx configuration of the documentation site (``make docs``).

Three kinds of page are generated at build time into ``docs/_generated/``
(ignored by git): the API reference (one page per public module, from each
module's ``__all__``), the command-line reference (from the parser of
``torchrl_maxconddiv.cli``) and the tutorial notebooks (``.ipynb`` written by
jupytext from ``tutorials/NN_*.py``, then executed by myst-nb). See
``docs/site.md`` for why Sphinx, myst-nb and jupytext.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS))

import _generate  # noqa: E402  (docs/_generate.py, beside this file)

project = "torchrl-maxconddiv"
author = "torchrl-maxconddiv contributors"
copyright = "the torchrl-maxconddiv contributors"  # noqa: A001  (Sphinx's name)

root_doc = "contents"
extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
exclude_patterns = ["_build", "**.ipynb_checkpoints", "README.md"]

# Markdown: MyST, with the fenced-code and math the existing pages use.
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3

# Notebooks: executed at every build, so the outputs on the site are those of
# the code in tutorials/ (in small mode: `make docs` sets TUTORIAL_SMALL=1).
nb_execution_mode = "force"
nb_execution_timeout = 600
# A failing cell is a warning with its traceback in the log (-W makes the build
# fail; --keep-going reports every failing notebook first).
nb_execution_raise_on_error = False
nb_execution_show_tb = True
nb_merge_streams = True

# The docstrings are Google style ("Args:", "Keyword Args:", "Examples:").
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # "Attributes:" as fields: no duplicate descriptions
# "Keyword Args:" as one field list: entries naming several arguments
# ("out_key, reward_key: ...") would otherwise be read as "type name" fields
napoleon_use_keyword = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}
# Methods without a docstring of their own (e.g. MazeEnv.step) would show
# gymnasium's or TorchRL's, written for their own docs' markup.
autodoc_inherit_docstrings = False

html_theme = "furo"
html_title = "torchrl-maxconddiv"

_generate.generate_all(DOCS)
