"""What :func:`cgp_gpytorch.fit` returns: the record of a training run."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["History"]


@dataclass
class History:
    """Per-step and per-round records of a training run.

    :ivar objective: the training objective at every optimiser step (the M-step bound for EM
        models, the log marginal likelihood for MLE models), standardised units.
    :ivar e_step_bounds: for EM models, the bound after each E-step sweep, one list per round.
    :ivar round_seconds: wall time of each round (EM) or of each decay period (MLE).
    :ivar round_objective: the objective at the end of each round.
    :ivar learning_rates: the learning rate of each round.
    :ivar extras: model-specific per-round records (e.g. the flows' NFE).
    :ivar total_seconds: wall time of the whole run.
    :ivar total_cpu_seconds: CPU time the training process spent on the run
        (:func:`time.process_time`, all its threads): with one torch thread, the wall time the
        run would take on an idle core. Both totals include the earlier parts of a resumed run
        (NaN for the CPU time when those were written before it was recorded).
    :ivar best_round: the round (EM) or decay period (MLE) whose state ``keep_best`` kept, if any.
    :ivar stopped_early: why training ended before the schedule, if it did.
    :ivar stop_reason: why training ended: ``"budget"`` (the whole schedule ran),
        ``"converged"`` (the monitored value stopped improving, see ``fit``'s ``tol``),
        ``"time_limit"`` (``max_time``), ``"interrupted"`` or ``"error"``.
    :ivar validation_log_likelihood: with ``fit(validation=...)``, the mean held-out
        log-likelihood per point at the end of each round (EM) or decay period (MLE).
    :ivar base_validation_log_likelihood: with ``validation``, for an EM model, the score of the
        state after the first E-step, before any M-step (``best_round == -1`` when it was kept).
    :ivar validation_rows: with ``validation=fraction``, the held-out rows (indices into the data
        the model held before ``fit`` re-built it on the others).
    :ivar optimizer: the run's optimiser, ``"adam"`` or ``"lbfgs"`` (see ``fit``'s ``optimizer``;
        ``None`` for a Pyro SVI run). With ``"lbfgs"``, ``objective`` holds one value per
        function evaluation and ``learning_rates`` NaN.

    ``repr`` is a one-line summary; the fields hold the records (``to_dict()`` all of them).
    """

    objective: list[float] = field(default_factory=list)
    e_step_bounds: list[list[float]] = field(default_factory=list)
    round_seconds: list[float] = field(default_factory=list)
    round_objective: list[float] = field(default_factory=list)
    learning_rates: list[float] = field(default_factory=list)
    extras: dict[str, list] = field(default_factory=dict)
    total_seconds: float = 0.0
    total_cpu_seconds: float = 0.0
    best_round: int | None = None
    stopped_early: str | None = None
    stop_reason: str | None = None
    validation_log_likelihood: list[float] = field(default_factory=list)
    base_validation_log_likelihood: float | None = None
    validation_rows: list[int] | None = None
    optimizer: str | None = None

    def record_extra(self, name: str, value) -> None:
        self.extras.setdefault(name, []).append(value)

    def to_dict(self) -> dict:
        return asdict(self)

    def __repr__(self) -> str:
        parts = [f"steps={len(self.objective)}", f"rounds={len(self.round_seconds)}"]
        if self.optimizer is not None:
            parts.append(f"optimizer={self.optimizer!r}")
        if self.objective:
            parts.append(f"final_objective={self.objective[-1]:.6g}")
        if self.best_round is not None:
            parts.append(f"best_round={self.best_round}")
        parts.append(f"total_seconds={self.total_seconds:.1f}")
        parts.append(f"total_cpu_seconds={self.total_cpu_seconds:.1f}")
        if self.extras:
            parts.append(f"extras={sorted(self.extras)}")
        if self.stop_reason is not None:
            parts.append(f"stop_reason={self.stop_reason!r}")
        if self.validation_log_likelihood:
            parts.append(f"validation_log_likelihood={self.validation_log_likelihood[-1]:.4g}")
        if self.stopped_early is not None:
            parts.append(f"stopped_early={self.stopped_early!r}")
        return f"History({', '.join(parts)})"
