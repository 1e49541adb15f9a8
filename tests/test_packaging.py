"""The installed import names: the package list of ``pyproject.toml`` against the folders."""

import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")


def _config():
    with open(ROOT / "pyproject.toml", "rb") as handle:
        return tomllib.load(handle)


def _folder_packages(folder, name):
    base = ROOT / folder
    found = set()
    for init in base.rglob("__init__.py"):
        parts = init.parent.relative_to(base).parts
        if "__pycache__" in parts:
            continue
        found.add(".".join((name, *parts)))
    return found


def test_every_package_folder_is_installed_under_its_distinct_name():
    setuptools = _config()["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"cgp_gpytorch_tasks": "tasks"}
    expected = _folder_packages("cgp_gpytorch", "cgp_gpytorch") | _folder_packages(
        "tasks", "cgp_gpytorch_tasks")
    assert set(setuptools["packages"]) == expected


def test_no_generic_top_level_name_is_installed():
    setuptools = _config()["tool"]["setuptools"]
    top = {name.split(".")[0] for name in setuptools["packages"]}
    assert top == {"cgp_gpytorch", "cgp_gpytorch_tasks"}


def test_the_command_line_entry_point_resolves():
    import importlib

    target = _config()["project"]["scripts"]["cgp-flows"]
    module, function = target.split(":")
    assert callable(getattr(importlib.import_module(module), function))
