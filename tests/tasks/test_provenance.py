"""The provenance stored with every study's results."""

import re
import subprocess

import torch

import cgp_gpytorch as cg
from tasks.evaluation import provenance


def test_provenance_names_the_library_the_checkout_and_the_environment():
    p = provenance()
    assert p["cgp_gpytorch"] == cg.__version__ and p["torch"] == torch.__version__
    assert p["torch_threads"] == torch.get_num_threads() and p["machine"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # not a git checkout: nothing to name
        assert p["git_commit"] is None and p["git_dirty"] is None
    else:
        assert re.fullmatch(r"[0-9a-f]{12}", p["git_commit"]) and p["git_commit"] == head
        assert isinstance(p["git_dirty"], bool)
