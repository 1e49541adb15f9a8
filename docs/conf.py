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
nb_output_stderr = "remove"  # the saved warnings and progress bars of the kernel, not content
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

# Every cross-reference must resolve (nitpicky), but names outside this project stay plain text:
# the build reads no other project's inventory (it needs no network), and the private modules and
# classes that some signatures and base classes show have no page.
nitpicky = True
_EXTERNAL = ("torch", "gpytorch", "pyro", "numpy", "np", "scipy", "arviz", "az", "mujoco",
             "gymnasium", "minari", "ray", "matplotlib", "tqdm", "collections", "typing",
             "pathlib", "os", "time", "dataclasses", "abc", "enum", "json", "nn")
nitpick_ignore_regex = [
    ("py:.*", rf"({'|'.join(_EXTERNAL)})(\..+)?"),
    ("py:.*", r"(.+\.)?_[A-Za-z]\w*(\..+)?"),  # a private module, class or member
    ("py:class", r"Tensor|Module|MultivariateNormal|Distribution|Path|Callable|Sequence|Iterator"),
]


def _imported(path: str):
    """The object a dotted ``path`` names (a module, then attributes), or None."""
    import importlib

    parts = path.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        try:
            for attribute in parts[split:]:
                obj = getattr(obj, attribute)
        except AttributeError:
            return None
        return obj
    return None


def _documented_names(env) -> dict:
    """``id(object) -> documented name`` over every Python object the site documents."""
    cache = getattr(env, "_cgp_documented", None)
    if cache is None:
        cache = {}
        for name in env.get_domain("py").objects:
            obj = _imported(name)
            if obj is not None:
                cache.setdefault(id(obj), name)
        env._cgp_documented = cache
    return cache


def _resolve_alias(app, env, node, contnode):
    """Resolve a reference to an object by another of its names.

    The docstrings name an object where it is defined (``cgp_gpytorch.training.History``) or
    where it is exported (``cgp_gpytorch.History``), and the site documents it once; an object
    or a module without an entry of its own links to its nearest documented parent."""
    from sphinx.util.nodes import make_refnode

    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    target = node["reftarget"].lstrip("~.")
    candidates = [target]
    if node.get("py:module"):
        if node.get("py:class"):
            candidates.append(f"{node['py:module']}.{node['py:class']}.{target}")
        candidates.append(f"{node['py:module']}.{target}")
    documented = [] if node["reftype"] == "mod" else [
        name for name in (_documented_names(env).get(id(obj)) for obj in map(_imported, candidates)
                          if obj is not None) if name is not None]
    if not documented and node["reftype"] != "mod":
        # a short name (``Standardizer``, ``Likelihood.method``): the one documented object
        # whose name ends with it, if exactly one does
        documented = [name for name in domain.objects if name.endswith("." + target)]
        documented = documented if len(documented) == 1 else []
    if documented:
        entry = domain.objects[documented[0]]
        return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode,
                            documented[0])
    # an object or module of this package without an entry of its own: its nearest documented
    # parent (a constant of a module, a submodule of a package)
    for candidate in candidates:
        if not candidate.startswith("cgp_gpytorch") or _imported(candidate) is None:
            continue
        parts = candidate.split(".")
        for end in range(len(parts) - (node["reftype"] != "mod"), 0, -1):
            parent = ".".join(parts[:end])
            entry = domain.objects.get(parent) or domain.modules.get(parent)
            if entry is not None:
                return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id,
                                    contnode, candidate)
    return None


def setup(app):
    app.connect("missing-reference", _resolve_alias)
