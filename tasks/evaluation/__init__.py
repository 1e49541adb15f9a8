"""Shared evaluation helpers for the simulated tasks (success-rate statistics)."""

from .statistics import Spread, chi2_test, mean_and_spread, wilson_interval

__all__ = ["wilson_interval", "chi2_test", "mean_and_spread", "Spread"]
