"""An action-aware correction of a trained CGP-Flow's gate, fitted after training.

    python -m experiments.grasping.action_gate RUN_FOLDER [--iterations 0 10 30 100 300] [--l2 0 1e-3 1e-2]

The state gate Π(x) decides a mode's weight from the state alone, but what makes a mode wrong
at a state is *where the flow carries it*: a mode whose grasps land at the leg the obstacle
removes (docs/results/grasping.md, "Diagnostics of the gate"). This tests whether the
gate can learn that from the demonstrations. Each mode's **landing point** is its base mean
pushed through the flow,

.. math::
    \\tilde{\\mathbf y}_m(\\mathbf x) = \\phi(\\boldsymbol\\mu_m(\\mathbf x); h(\\mathbf x))
    \\quad [n, M, D] \\text{ (standardised actions)},

and a shared MLP c (permutation-equivariant over modes; last layer zero, so it starts as the
trained gate) corrects the logits:

.. math::
    \\ell_m(\\mathbf x) = \\log \\Pi_m(\\mathbf x) + c([\\tilde h(\\mathbf x), \\tilde{\\mathbf y}_m(\\mathbf x)]).

c is fitted like the gate's final fit: a cross-entropy fit to the responsibilities q(Z), by
L-BFGS, with an L2 penalty λ‖θ‖², optionally to responsibilities averaged over each state's
nearest demonstrations (``--neighbours``). The iterations and λ are chosen on the held-out fifth
of :func:`~experiments.grasping.gate_diagnostics.held_out_split` (scored against its own
responsibilities), then c is refitted on all rows. For
every CGP-Flow checkpoint of a run it prints the held-out cross-entropies, the weight that the
trained and the corrected gates put on modes landing at invalid legs, and simulated success
on common random numbers with the trained weights, the corrected ones and the oracle gate of
:mod:`~experiments.grasping.mode_diagnostics` (the same draws as that script's); ``--every-fit``
simulates every candidate fit too (what choosing by simulated success could find).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from torch import Tensor, nn

from cgp_gpytorch_tasks.grasping.expert import num_modes
from cgp_gpytorch_tasks.grasping.reproduce import draw_test_states

from .gate_diagnostics import held_out_split, run_checkpoints
from .mode_diagnostics import (
    add_sampling_arguments,
    check_sampling_arguments,
    component_actions,
    gated_success,
    invalid_modes,
    load_policy,
    switch_off,
)

__all__ = ["GateFeatures", "gate_features", "ActionCorrection", "cross_entropy", "fit_correction",
           "corrected_weights", "smoothed_responsibilities", "choose_correction", "main"]

GateFeatures = tuple[Tensor, Tensor, Tensor]  # log Π [n, M], h̃(x) [n, H], ỹ_m(x) [n, M, D]


@torch.no_grad()
def gate_features(model, x) -> GateFeatures:
    """The trained log-weights ``[n, M]``, the flow's standardised condition ``[n, H]`` and
    the landing points ``[n, M, D]`` of a flow model with a mixture base at states ``x``
    ``[n, Dx]`` in the model's input units (float64)."""
    dist = model.predict(torch.as_tensor(x, dtype=torch.float64))
    if not hasattr(dist, "push") or not hasattr(dist.base, "component_means"):
        raise TypeError(f"`model` must predict a mixture pushed through a flow (a CGP-Flow), got "
                        f"{type(dist).__name__}")
    landing = dist.push(dist.base.component_means.movedim(-2, -3)).movedim(-3, -2)  # [n, M, D]
    return (dist.base.weights.clamp_min(1e-300).log().double(), dist.context.double(),
            landing.double())


class ActionCorrection(nn.Module):
    """The correction c: ``[h̃, ỹ_m] -> 1`` per mode, two SiLU layers of ``width``; returns the
    corrected logits ``[n, M]``."""

    def __init__(self, num_context: int, num_outputs: int, width: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(num_context + num_outputs, width), nn.SiLU(),
                                 nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 1)).double()
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, log_weights: Tensor, context: Tensor, landing: Tensor) -> Tensor:
        m = landing.shape[-2]
        z = torch.cat([context[:, None, :].expand(-1, m, -1), landing], -1)
        return log_weights + self.net(z).squeeze(-1)


@torch.no_grad()
def corrected_weights(correction: ActionCorrection, features: GateFeatures) -> np.ndarray:
    """The corrected mixing weights ``[n, M]``: softmax of the corrected logits."""
    return torch.softmax(correction(*features), -1).numpy()


def cross_entropy(correction: ActionCorrection, features: GateFeatures, responsibilities: Tensor,
                  rows: Tensor) -> Tensor:
    """:math:`-\\frac1{|R|}\\sum_{n\\in R}\\sum_m r_{nm}\\log\\mathrm{softmax}(\\ell(\\mathbf x_n))_m`."""
    logits = correction(*(f[rows] for f in features))
    return -(responsibilities[rows] * torch.log_softmax(logits, -1)).sum(-1).mean()


def fit_correction(features: GateFeatures, responsibilities: Tensor, rows: Tensor,
                   iterations: int, l2: float = 0.0, *, width: int = 32,
                   seed: int = 0) -> ActionCorrection:
    """A correction fitted to ``responsibilities`` ``[N, M]`` on ``rows`` by ``iterations``
    L-BFGS iterations (0: the trained gate unchanged) of the cross-entropy + ``l2`` ‖θ‖²."""
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"`iterations` must be an int >= 0, got {iterations!r}")
    if not (isinstance(l2, (int, float)) and 0.0 <= l2 < float("inf")):
        raise ValueError(f"`l2` must be a finite float >= 0, got {l2!r}")
    with torch.random.fork_rng(devices=[]):  # seeded hidden layers, the caller's stream untouched
        torch.manual_seed(seed)
        correction = ActionCorrection(features[1].shape[-1], features[2].shape[-1], width)
    if not iterations:
        return correction
    params = list(correction.parameters())
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=20,
                                  line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        optimizer.zero_grad()
        loss = cross_entropy(correction, features, responsibilities, rows)
        if l2:
            loss = loss + l2 * sum(p.square().sum() for p in params)
        loss.backward()
        return loss

    optimizer.step(closure)
    return correction


def smoothed_responsibilities(context: Tensor, responsibilities: Tensor, rows: Tensor,
                              neighbours: int) -> Tensor:
    """Every row's responsibilities ``[N, M]`` averaged over its ``neighbours`` nearest rows
    among ``rows`` in the flow's condition (0: as they are). Averaging removes the
    demonstrator's random choice among valid legs, which no gate can predict, and keeps which
    modes are used near a state at all."""
    if isinstance(neighbours, bool) or not isinstance(neighbours, int) or not 0 <= neighbours <= len(rows):
        raise ValueError(f"`neighbours` must be an int in 0..{len(rows)} (the fitted rows), "
                         f"got {neighbours!r}")
    if not neighbours:
        return responsibilities
    nearest = torch.cdist(context, context[rows]).topk(neighbours, largest=False).indices
    return responsibilities[rows][nearest].mean(1)


def choose_correction(features: GateFeatures, responsibilities: Tensor, iterations, l2s, *,
                      neighbours: int = 0, width: int = 32, seed: int = 0):
    """Fit on four fifths for every (iterations, λ), score the held-out fifth against its own
    responsibilities, refit the best on all rows. With ``neighbours`` the fits' targets are
    :func:`smoothed_responsibilities` of the fitted rows. :returns: the refitted correction,
    the chosen (iterations, λ) and ``{(iterations, λ): held-out cross-entropy}`` (λ is only
    varied for iterations > 0)."""
    held, fitted = held_out_split(responsibilities.shape[0], seed)
    every = torch.arange(responsibilities.shape[0])
    target = smoothed_responsibilities(features[1], responsibilities, fitted, neighbours)
    scores = {}
    for k in iterations:
        for lam in ((0.0,) if k == 0 else l2s):
            c = fit_correction(features, target, fitted, k, lam, width=width, seed=seed)
            with torch.no_grad():
                scores[(k, lam)] = float(cross_entropy(c, features, responsibilities, held))
    best = min(scores, key=scores.get)
    target = smoothed_responsibilities(features[1], responsibilities, every, neighbours)
    return fit_correction(features, target, every, *best, width=width, seed=seed), best, scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.grasping.action_gate",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("run", help="the --out folder of a grasping run with CGP-Flow checkpoints")
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 10, 30, 100, 300],
                        help="L-BFGS iterations to choose from on the held-out fifth")
    parser.add_argument("--l2", type=float, nargs="+", default=[0.0, 1e-3, 1e-2],
                        help="L2 weights to choose from (with iterations > 0)")
    parser.add_argument("--width", type=int, default=32, help="the correction's hidden width")
    parser.add_argument("--neighbours", type=int, default=0,
                        help="fit to responsibilities averaged over this many nearest "
                             "demonstrations (default 0: as they are)")
    parser.add_argument("--every-fit", action="store_true",
                        help="also simulate every candidate fit (refitted on all rows), not only "
                             "the chosen one")
    add_sampling_arguments(parser)
    args = parser.parse_args(argv)
    if min(args.iterations) < 0 or min(args.l2) < 0 or args.width < 1 or args.neighbours < 0:
        parser.error("need --iterations >= 0, --l2 >= 0, --width >= 1 and --neighbours >= 0")
    check_sampling_arguments(parser, args)
    torch.set_num_threads(1)
    for seed, path in run_checkpoints(parser, args.run, "CGP-Flow"):
        model, policy, _ = load_policy(path, args.run, seed)
        train = gate_features(model, model.train_x)
        r = model.responsibilities.double()
        correction, best, scores = choose_correction(
            train, r, args.iterations, args.l2,
            neighbours=args.neighbours, width=args.width, seed=seed)
        print(os.path.basename(path))
        for (k, lam), ce in scores.items():
            print(f"  {k:4d} iterations, l2 {lam:g}: held-out cross-entropy {ce:.4f}")
        print(f"  chosen: {best[0]} iterations, l2 {best[1]:g}")
        states = draw_test_states(args.executions, seed)
        torch.manual_seed(40_000 + seed)  # mode_diagnostics' draws
        actions, weights = component_actions(policy, states, args.samples)
        _, invalid = invalid_modes(states, actions)
        scaling = getattr(policy, "scaling", None)  # None: a run with --scaling standardize
        test = gate_features(model, states if scaling is None else scaling.states(states))
        corrected = corrected_weights(correction, test)
        modes = num_modes(states)
        for k in np.unique(modes):
            sel = modes == k
            print(f"  {k} mode(s), {sel.sum():3d} test states: weight on modes at invalid legs, "
                  f"trained {np.mean((weights * invalid).sum(-1)[sel]):.3f}, action gate "
                  f"{np.mean((corrected * invalid).sum(-1)[sel]):.3f}")
        rates = {name: gated_success(states, actions, w, 50_000 + seed, args.repeats)
                 for name, w in (("trained weights", weights), ("action gate", corrected),
                                 ("oracle gate", switch_off(weights, invalid)))}
        print(f"  simulated success ({args.repeats} x {args.executions}): "
              + ", ".join(f"{name} {rate:.2%}" for name, rate in rates.items()))
        if args.every_fit:  # what choosing by simulated success could have found
            one = modes == 1
            every = torch.arange(model.num_data)
            target = smoothed_responsibilities(train[1], r, every, args.neighbours)
            for k, lam in scores:
                if (k, lam) == best:  # simulated above
                    w, rate = corrected, rates["action gate"]
                elif k == 0:  # the zero correction: the trained weights, simulated above
                    w, rate = weights, rates["trained weights"]
                else:
                    w = corrected_weights(fit_correction(train, target, every, k, lam,
                                                         width=args.width, seed=seed), test)
                    rate = gated_success(states, actions, w, 50_000 + seed, args.repeats)
                print(f"  fit with {k:4d} iterations, l2 {lam:g}: weight on modes at invalid legs "
                      f"{np.mean((w * invalid).sum(-1)[one]):.3f} at one-leg test states, "
                      f"success {rate:.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
