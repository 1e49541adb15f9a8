"""Sphinx configuration of the cgp_gpytorch site: the API reference from the docstrings, the
notebooks of ``notebooks/`` as tutorials (rendered from their saved outputs, never executed), and
the results pages.

Build it from the repository root, with the package installed (``pip install -e ".[docs]"``)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

import filecmp
import pathlib
import shutil

import cgp_gpytorch

DOCS = pathlib.Path(__file__).resolve().parent
ROOT = DOCS.parent

project = "cgp_gpytorch"
author = "cgp_gpytorch contributors"
copyright = "cgp_gpytorch contributors"  # noqa: A001 - Sphinx's name
release = version = cgp_gpytorch.__version__

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

# ``notebooks/`` is the one copy of the tutorials: the build copies them into a git-ignored
# folder of the source tree (only the files that changed, so an unchanged notebook is not read
# again), as Sphinx reads documents from inside its source folder only.
NOTEBOOKS = ROOT / "notebooks"
RENDERED = DOCS / "tutorials" / "notebooks"


def _copy_notebooks() -> None:
    RENDERED.mkdir(parents=True, exist_ok=True)
    sources = {path.name: path for path in NOTEBOOKS.glob("*.ipynb")}
    for stale in RENDERED.glob("*.ipynb"):
        if stale.name not in sources:
            stale.unlink()
    for name, path in sources.items():
        target = RENDERED / name
        if not target.exists() or not filecmp.cmp(path, target, shallow=False):
            shutil.copyfile(path, target)


_copy_notebooks()

nb_execution_mode = "off"  # the notebooks as saved; the tests execute them
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
root_doc = "index"
exclude_patterns = ["_build", "results/runs", "**/.ipynb_checkpoints"]

autosummary_generate = False  # the tables only; the pages document each object themselves
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}

html_theme = "furo"
html_title = f"cgp_gpytorch {release}"
html_static_path: list[str] = []
