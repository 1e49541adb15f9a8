"""Build the tasks' notebooks from ``(kind, source)`` cell lists (shared by the ``make_notebook``
scripts, so every notebook gets the same kernel metadata and validation)."""

from __future__ import annotations

import argparse
import hashlib

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

__all__ = ["build_notebook", "notebook_main"]


def build_notebook(cells: list[tuple[str, str]]) -> nbformat.NotebookNode:
    """A notebook from ``[("md" | "code", source), ...]`` with the python3 kernel."""
    nb = new_notebook()
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells]
    for cell, cell_id in zip(nb.cells, _stable_ids(cells), strict=True):
        cell.id = cell_id
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def _stable_ids(cells: list[tuple[str, str]]) -> list[str]:
    """Cell ids hashed from each cell's kind and source, so that regenerating a notebook changes
    only the ids of the cells that changed (nbformat's are random); a repeated cell gets a suffix."""
    ids, seen = [], set()
    for kind, src in cells:
        base = hashlib.sha1(f"{kind}\0{src}".encode()).hexdigest()[:8]
        cell_id, n = base, 1
        while cell_id in seen:
            cell_id, n = f"{base}-{n}", n + 1
        seen.add(cell_id)
        ids.append(cell_id)
    return ids


def notebook_main(cells: list[tuple[str, str]], default_path, description: str, argv=None) -> None:
    """Command line of a ``make_notebook`` script: validate and write to ``--out``."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=str(default_path))
    args = ap.parse_args(argv)
    nb = build_notebook(cells)
    nbformat.validate(nb)
    nbformat.write(nb, args.out)
    print(f"wrote {args.out}")
