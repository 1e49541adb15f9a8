"""Shared evaluation helpers for the simulated tasks: statistics, timing, training from specs,
provenance, sampling actions where a draw may fail."""

from .provenance import provenance, training_provenance
from .sampling import TemperedPolicy, check_temperature, sample_actions_or_nan, samples_at_state
from .statistics import Spread, chi2_test, mean_and_spread, welch_test, wilson_interval
from .timing import action_latency, median_seconds
from .training import (
    MODEL_CLASSES,
    ModelSpec,
    check_gate_lr_ratio,
    train_policy,
    with_model_options,
)

__all__ = ["wilson_interval", "chi2_test", "welch_test", "mean_and_spread", "Spread", "action_latency",
           "median_seconds", "ModelSpec", "train_policy", "MODEL_CLASSES", "with_model_options",
           "provenance", "training_provenance", "sample_actions_or_nan", "samples_at_state",
           "TemperedPolicy", "check_temperature",
           "check_gate_lr_ratio"]
