"""Named settings: the paper's schedules and flow architecture, and the library's user schedules.

The paper's values (arXiv 2502.01913, section 5.1.3) live here and nowhere else:

* :data:`PAPER_EM_SCHEDULE`: ``SparseOMGP`` and ``CGPFlow``, 10 EM rounds × 500 Adam steps,
  lr 2e-3 × 0.9 per round, E-step to convergence;
* :data:`PAPER_NGGP_SCHEDULE`: 5000 Adam steps, lr 2e-3 × 0.9 every 500 steps;
* :data:`PAPER_EXACT_GP_SCHEDULE`: 500 Adam steps at lr 0.05;
* :data:`PAPER_FLOW`: the cCNF of the flow models, 3 × 256 SiLU, dopri5 at rtol = atol = 1e-5.

Each model class's ``fit_defaults`` is its paper schedule; ``cg.fit(model, schedule="paper")``
runs it exactly (no convergence stopping, no time limit), with Adam. ``cg.fit(model)`` runs the
model's entry of :data:`USER_SCHEDULES` instead: a larger maximum budget of shorter rounds (or
decay periods) at a higher learning rate, which stops once the objective has stopped improving (a
relative tolerance ``tol`` with ``patience``, see :func:`cgp_gpytorch.fit`); the entries of the
models without a flow (``SparseOMGP``, ``ExactGPPolicy``) name ``optimizer="lbfgs"``. A model class
without an entry there (the Dirichlet-process OMGP) runs its ``fit_defaults`` under either name.

:data:`PAPER_FLOW` is what ``CGPFlow.paper(...)`` and ``NGGP.paper(...)`` build with; the
reproductions in ``tasks/`` take their paper presets from this module.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PAPER_EM_SCHEDULE", "PAPER_NGGP_SCHEDULE", "PAPER_EXACT_GP_SCHEDULE", "PAPER_FLOW",
           "PAPER_OMGP", "PAPER_CGP_FLOW", "USER_FLOW", "USER_SCHEDULES", "MIN_SCHEDULE_VALIDATION_ROWS",
           "SCHEDULES", "schedule_for",
           "paper_flow"]

#: The paper's EM schedule of the OMGP-based models.
PAPER_EM_SCHEDULE: dict[str, Any] = {"rounds": 10, "m_steps": 500, "lr": 2e-3, "lr_decay": 0.9,
                                     "e_step_max_iters": 100, "e_step_tol": 1e-6}
#: The paper's maximum-likelihood schedule of NGGP (ball shooting).
PAPER_NGGP_SCHEDULE: dict[str, Any] = {"steps": 5000, "lr": 2e-3, "lr_decay": 0.9,
                                       "decay_every": 500}
#: The exact GP's schedule (one constant-rate period).
PAPER_EXACT_GP_SCHEDULE: dict[str, Any] = {"steps": 500, "lr": 0.05, "lr_decay": 1.0,
                                           "decay_every": 500}

#: The paper's cCNF (ball shooting): the flow options of ``CGPFlow`` and ``NGGP``.
PAPER_FLOW: dict[str, Any] = {"hidden_dims": (256, 256, 256), "activation": "silu",
                              "method": "dopri5", "rtol": 1e-5, "atol": 1e-5}
#: The paper's OMGP base of the OMGP baseline and of the CGP-Flow (initial θ and σ, base rate).
PAPER_OMGP: dict[str, Any] = {"lengthscale": 0.5, "noise_std": 0.05}
PAPER_CGP_FLOW: dict[str, Any] = {"lengthscale": 0.5, "noise_std": 0.1, "base_lr_ratio": 0.1,
                                  **PAPER_FLOW}

#: The flow models' constructor defaults (``CGPFlow``, ``NGGP``): a 3 × 64 SiLU cCNF, dopri5 at
#: rtol = atol = 1e-4 (see ``tasks/benchmarks/defaults_bench.py``).
USER_FLOW: dict[str, Any] = {"hidden_dims": (64, 64, 64), "activation": "silu",
                             "method": "dopri5", "rtol": 1e-4, "atol": 1e-4}

#: ``cg.fit``'s default schedule per model class (looked up along the class's MRO).
#: ``tol``/``patience`` stop a run whose objective improved by less than ``tol`` (relative)
#: over ``patience`` consecutive rounds (EM) or decay periods (MLE). ``optimizer="lbfgs"``
#: (``SparseOMGP``, ``ExactGPPolicy``): each round (period) is one L-BFGS run of at most
#: ``m_steps`` (``decay_every``) iterations; ``lr``/``lr_decay`` are then the Adam options of a
#: fit that takes Adam (see :func:`cgp_gpytorch.fit`'s ``optimizer``).
#: ``CGPFlow``'s first fits
#: its OMGP base as ``SparseOMGP``'s default schedule does (``base_schedule``, the flow at the
#: identity), holds out a tenth of the rows (``validation``; where that is at least
#: :data:`MIN_SCHEDULE_VALIDATION_ROWS` rows) to choose between that base and the jointly
#: trained rounds, and ends on all the rows (``refit``); see :func:`cgp_gpytorch.fit`.
USER_SCHEDULES: dict[str, dict[str, Any]] = {
    "SparseOMGP": {"optimizer": "lbfgs", "rounds": 30, "m_steps": 100, "lr": 1e-2, "lr_decay": 0.95,
                   "e_step_max_iters": 100, "e_step_tol": 1e-6, "tol": 1e-3, "patience": 2},
    "CGPFlow": {"rounds": 30, "m_steps": 50, "lr": 5e-3, "lr_decay": 0.95,
                "e_step_max_iters": 100, "e_step_tol": 1e-6, "tol": 1e-3, "patience": 4,
                "base_schedule": "default", "validation": 0.1, "refit": True},
    "NGGP": {"steps": 2000, "lr": 5e-3, "lr_decay": 0.9, "decay_every": 100, "tol": 1e-3,
             "patience": 3},
    "ExactGPPolicy": {"optimizer": "lbfgs", "steps": 500, "lr": 0.05, "lr_decay": 1.0,
                      "decay_every": 25, "tol": 1e-4, "patience": 2},
}

#: The fewest held-out rows for which a schedule's ``validation`` fraction is used (fewer: the
#: run holds out none).
MIN_SCHEDULE_VALIDATION_ROWS = 5

#: The names ``cg.fit(schedule=...)`` accepts.
SCHEDULES = ("default", "paper")


def schedule_for(model, name: str = "default") -> dict[str, Any]:
    """The options of schedule ``name`` (``"default"`` or ``"paper"``) for ``model``: a new dict
    of ``fit``'s schedule options (``rounds``/``m_steps`` or ``steps``/``decay_every``, ``lr``,
    ``lr_decay``, the E-step's, and ``tol``/``patience``; ``tol`` is ``None`` in the paper's;
    ``optimizer`` where the schedule names one, else Adam's).

    :raises ValueError: for another ``name``.
    """
    if name not in SCHEDULES:
        raise ValueError(f"`schedule` must be one of {SCHEDULES}, got {name!r}.")
    if name == "default":
        for klass in type(model).__mro__:
            if klass.__name__ in USER_SCHEDULES:
                return dict(USER_SCHEDULES[klass.__name__])
    return {**model.fit_defaults, "tol": None, "patience": None}


def paper_flow(**overrides) -> dict[str, Any]:
    """:data:`PAPER_FLOW` with ``overrides`` (e.g. the grasping task's ``hidden_dims=(180, 180)``)."""
    return {**PAPER_FLOW, **overrides}
