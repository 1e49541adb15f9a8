"""The documentation site builds from ``docs/`` with Sphinx, warnings as errors.

The build reads the API reference from the docstrings, renders the notebooks of ``notebooks/``
from their saved outputs (``nb_execution_mode = "off"``: nothing is executed) and includes the
results pages; the test asserts that the build succeeds and that the key pages exist.
"""

import pathlib

import pytest
from sphinx.cmd.build import build_main

ROOT = pathlib.Path(__file__).resolve().parents[1]
# myst-parser calls a Sphinx attribute that Sphinx 11 removes; nothing of ours to change
pytestmark = pytest.mark.filterwarnings("ignore:.*is deprecated. Check CHANGES for Sphinx API")
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    html = out / "html"
    status = build_main(["-W", "--keep-going", "-q", "-b", "html", "-d", str(out / "doctrees"),
                         str(ROOT / "docs"), str(html)])
    assert status == 0, "sphinx-build reported warnings or errors (printed above)"
    return html


def test_the_site_builds_with_its_key_pages(site):
    for page in ["index", "getting_started", "guide", "cli", "api/index", "api/models", "api/training",
                 "api/flows", "api/dp", "api/policy", "reliability", "tuning",
                 "results/ball_shooting", "results/grasping", "results/object_swiping", "tutorials/index"]:
        assert (site / f"{page}.html").is_file(), page


def test_every_notebook_is_a_tutorial_page(site):
    assert NOTEBOOKS
    for path in NOTEBOOKS:
        assert (site / "tutorials" / "notebooks" / f"{path.stem}.html").is_file(), path.name


def test_the_api_pages_hold_the_docstrings(site):
    import inspect

    import cgp_gpytorch as cg

    models = (site / "api" / "models.html").read_text()
    for name in ["CGPFlow", "NGGP", "SparseOMGP", "ExactGPPolicy", "PolicyModel"]:
        assert f'id="cgp_gpytorch.{name}"' in models, name
    # the contract's methods are listed on every model class
    assert 'id="cgp_gpytorch.CGPFlow.predict"' in models
    assert 'id="cgp_gpytorch.CGPFlow.as_policy"' in models
    training = (site / "api" / "training.html").read_text()
    assert 'id="cgp_gpytorch.fit"' in training
    missing = [name for name in inspect.signature(cg.fit).parameters
               if f'<span class="pre">{name}</span>' not in training]
    assert not missing, f"cg.fit's signature on the page lacks {missing}"
