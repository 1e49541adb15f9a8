"""Build the tasks' notebooks from ``(kind, source)`` cell lists (shared by the ``make_notebook``
scripts, so every notebook gets the same kernel metadata and validation)."""

from __future__ import annotations

import argparse

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

__all__ = ["build_notebook", "notebook_main"]


def build_notebook(cells: list[tuple[str, str]]) -> nbformat.NotebookNode:
    """A notebook from ``[("md" | "code", source), ...]`` with the python3 kernel."""
    nb = new_notebook()
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def notebook_main(cells: list[tuple[str, str]], default_path, description: str, argv=None) -> None:
    """Command line of a ``make_notebook`` script: validate and write to ``--out``."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=str(default_path))
    args = ap.parse_args(argv)
    nb = build_notebook(cells)
    nbformat.validate(nb)
    nbformat.write(nb, args.out)
    print(f"wrote {args.out}")
