"""What produced a result: library, commit and environment, stored with every study's output so
that figures from different sessions (or machines) can be told apart."""

from __future__ import annotations

import functools
import os
import platform
import subprocess

import torch

__all__ = ["provenance"]


@functools.lru_cache(maxsize=1)
def _git_state() -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the checkout this package runs from, ``(None, None)`` outside git."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit, dirty


def provenance() -> dict:
    """``{"cgp_gpytorch", "git_commit", "git_dirty", "torch", "python", "machine", "torch_threads"}``:
    the library version, the commit of the checkout (``None`` for an installed copy; ``git_dirty``
    says whether tracked files differ from it) and the interpreter, torch and CPU architecture."""
    import cgp_gpytorch

    commit, dirty = _git_state()
    return {"cgp_gpytorch": cgp_gpytorch.__version__, "git_commit": commit, "git_dirty": dirty,
            "torch": torch.__version__, "python": platform.python_version(),
            "machine": platform.machine(), "torch_threads": torch.get_num_threads()}
