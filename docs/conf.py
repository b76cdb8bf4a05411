"""Sphinx configuration of the rollservo documentation (MyST pages, numpydoc API reference).

Build: ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (CI does the same).
"""

from importlib.metadata import version as _version

project = "rollservo"
author = "the rollservo developers"
release = _version("rollservo")
version = release

extensions = [
    "myst_parser",
    "numpydoc",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "**/*.json"]

myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 4  # README-style #anchors of headings, as GitHub renders them

autosummary_generate = True
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "none"  # numpydoc's Parameters section states types and units
autodoc_member_order = "bysource"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False


html_theme = "furo"
html_title = f"rollservo {release}"
html_static_path: list[str] = []
