"""Objectives: the sparse OMGP bound and the exact GP log marginal likelihood."""

from .exact import exact_log_marginal, rbf_log_marginal
from .sparse_omgp import SparseOMGPBound

__all__ = ["SparseOMGPBound", "exact_log_marginal", "rbf_log_marginal"]
