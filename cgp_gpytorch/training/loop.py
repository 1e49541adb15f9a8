"""The training loops behind :func:`cgp_gpytorch.fit`: the EM-like loop of the paper's
Algorithm 1 and plain maximum likelihood, both with Adam (learning-rate decay) or L-BFGS,
jitter retries, last-good-state recovery, a tqdm progress bar and optional, resumable
checkpoints."""

from __future__ import annotations

import math
import os
import secrets
import time
from typing import Any

import torch
from tqdm.auto import tqdm

from .. import settings
from .._validation import as_matrix, check_positive_float, check_positive_int, check_seed
from ..errors import FittingError, NumericalError, SolverError
from ..presets import MIN_SCHEDULE_VALIDATION_ROWS, schedule_for
from ..serialization import check_savable, save
from . import resume as _resume
from .history import History

__all__ = ["fit"]

#: The optimisers of ``fit(optimizer=...)``: of the M-step (EM) or of the MLE steps.
OPTIMIZERS = ("adam", "lbfgs")

#: ``fit(base_schedule=..., validation=...)`` ends on a trained flow only where its mean held-out
#: log-likelihood per point beats the trained base's by more than this many standard errors of
#: the paired per-point difference.
SELECTION_STANDARD_ERRORS = 2.0

_RECOVERABLE = (NumericalError, torch.linalg.LinAlgError)

try:  # GPyTorch raises NotPSDError from linear_operator
    from linear_operator.utils.errors import NotPSDError

    _RECOVERABLE = (*_RECOVERABLE, NotPSDError)
except ImportError:  # pragma: no cover
    pass


def fit(model, *, rounds: int | None = None, m_steps: int | None = None, steps: int | None = None,
        lr: float | None = None, lr_decay: float | None = None, decay_every: int | None = None,
        e_step_max_iters: int | None = None, e_step_tol: float | None = None,
        batch_size: int | None = None, full_batch_rounds: int = 0, progress: bool = True,
        checkpoint: str | None = None, checkpoint_every: float = 600.0, resume: bool = False,
        overwrite: bool = False, trusted: bool = False, keep_best: bool = True, callback=None,
        seed: int = 0, schedule: str = "default",
        tol: float | None = None, patience: int | None = None, max_time: float | None = None,
        validation=None, base_schedule: str | bool | None = None,
        refit: bool | None = None, optimizer: str | None = None) -> History:
    """Train ``model`` in place with the named ``schedule``, overridden by the options given.

    EM models (``SparseOMGP``, ``CGPFlow``) run up to ``rounds`` rounds of: E-step to
    convergence, then ``m_steps`` Adam steps on the bound at learning rate ``lr · lr_decay**round``
    (or at most ``m_steps`` L-BFGS iterations, see ``optimizer``).
    MLE models (``ExactGPPolicy``, ``NGGP``) run up to ``steps`` Adam steps, multiplying the
    learning rate by ``lr_decay`` every ``decay_every`` steps (a decay period; with L-BFGS, a
    run of at most ``decay_every`` iterations). The
    Dirichlet-process OMGP runs its schedule as Pyro SVI steps (:mod:`cgp_gpytorch.dp.training`;
    no stopping rules or validation). A step's loss is ``-model.objective() / N``, which is
    ``-model.mll(model(x), y)`` (the model's :mod:`cgp_gpytorch.mlls` object: ``OMGPBound``,
    ``CGPFlowBound``, ``ExactGPMarginalLogLikelihood`` or ``NGGPMarginalLogLikelihood``; with
    ``batch_size``, on a mini-batch's rows with ``batch=``), the loss of the loop a GPyTorch user
    writes by hand.

    :param schedule: ``"default"`` (the model class's entry of
        :data:`cgp_gpytorch.presets.USER_SCHEDULES`: a maximum budget that stops on
        convergence) or ``"paper"`` (the model's ``fit_defaults``, the paper's fixed schedule,
        without convergence stopping); see :mod:`cgp_gpytorch.presets`.
    :param tol: relative tolerance of convergence stopping: the run stops (``History.stop_reason
        == "converged"``) when the monitored value (the full-data objective at the end of each
        round or decay period; with ``validation``, the held-out log-likelihood) has not risen
        above its best by more than ``tol · max(|best|, 1)`` for ``patience`` consecutive
        periods. ``None``: the schedule's (the paper's has none); 0 runs the whole budget
        (``"budget"``).
    :param patience: periods without improvement before stopping (>= 1; ``None``: the
        schedule's).
    :param max_time: seconds of training after which the run stops at the next step boundary
        (``"time_limit"``), ending on the best state seen (the stopped period's state is scored
        and is a candidate). Counted from this call's start (a resumed run's earlier time is not).
    :param validation: held-out early stopping: a fraction in (0, 1) of the training rows, or
        ``(x_val, y_val)`` in user units. After every round (EM) or decay period (MLE) ``fit``
        scores the mean held-out log-likelihood per point, ``model.predict(x_val).log_prob(y_val)
        .mean()``, records it in ``History.validation_log_likelihood`` and ends on the state with
        the best score (whatever ``keep_best``); convergence stopping then monitors the score.
        For an EM model the state after the first E-step, before any M-step, is a candidate too
        (``History.best_round == -1``): a CGP-Flow's flow is the identity there, so the run never
        ends on a state worse on the held-out rows than that OMGP. A fraction holds out
        ``round(fraction · N)`` rows drawn by ``seed`` and **re-builds the model in place on the
        other rows** with its constructor arguments (its standardisation, inducing inputs and
        q(Z) are functions of its training data, so the model must be the one built on those
        rows): any earlier training of the model is discarded, ``History.validation_rows`` lists
        the held-out row indices of the data the model held, and afterwards (without ``refit``)
        ``model.train_x``/``train_y`` hold the training rows. ``None``: the schedule's (the
        default schedule of ``CGPFlow`` holds out 0.1, see :data:`~cgp_gpytorch.presets.USER_SCHEDULES`);
        ``False``: none.
    :param refit: with ``validation`` as a fraction: end on all the rows. The model is
        re-built on all of them. An MLE model (``NGGP``, ``ExactGPPolicy``) keeps the selected
        state's hyperparameters, flow and standardisation, and its GP then conditions on all the
        rows (an ``NGGP`` on their latents under the kept flow). For an EM model, if the selected
        state is the trained base of
        ``base_schedule`` (``History.best_round == -1``) that base is fitted again on all the rows
        the same way (so the model is then the ``SparseOMGP`` that ``cg.fit`` gives on them, the
        flow the identity), else the selected state's hyperparameters, inducing inputs, flow and
        standardisation are kept and q(Z), q(f̄) are set for all the rows (q(Z) from the selected
        q(f̄), then E-steps to convergence). Not done with ``checkpoint`` (the model then ends on
        the training rows, as the file does). ``None``: the schedule's (``CGPFlow``'s default
        schedule: ``True``; else ``False``).

    :param optimizer: ``"adam"`` or ``"lbfgs"``, the optimiser of the M-step (EM) or of the MLE
        steps; ``None`` (default): the schedule's (``"lbfgs"`` in the user schedules of
        ``SparseOMGP`` and ``ExactGPPolicy``, ``"adam"`` in every other schedule and in
        ``"paper"``), except that a fit given ``batch_size``, ``lr`` or ``lr_decay`` (Adam's
        options) takes Adam, and so does a model whose M-step sets its parameters' learning
        rates apart (a state gate, ``mixing="state"``, at ``gate_lr_ratio``: its slow rate is
        what keeps the gate from locking in each round's q(Z)). ``"lbfgs"`` is
        :class:`torch.optim.LBFGS` with the strong-Wolfe line search on the full-batch objective
        (deterministic for a model without a flow, as L-BFGS needs; BoTorch's
        ``fit_gpytorch_mll`` optimises GP hyperparameters the same way):
        each EM round, or each MLE decay period, is one L-BFGS run of at most ``m_steps``
        (``decay_every``) iterations from a fresh curvature memory (the E-step changes the
        bound between rounds), on all trainable hyperparameters as one group (a gate's
        ``gate_lr_ratio`` does not apply), ending earlier where L-BFGS's own tolerances say it
        has converged. ``History.objective`` then holds the objective at every function
        evaluation (the line searches' trial points included), ``History.learning_rates`` NaN.
        A run is checkpointed at period boundaries only, and ``max_time`` is checked after every
        function evaluation (a run stopped there ends on the best point it evaluated); a
        numerical failure restarts the period's L-BFGS from its best point with more jitter.
    :param batch_size: mini-batch size for the M-step / MLE steps (models with
        ``supports_minibatch``); ``None`` uses all N points (the paper).
    :param full_batch_rounds: with ``batch_size``, the last ``full_batch_rounds`` EM rounds take
        their M-steps on all N points: the mini-batch rounds do the bulk of the training at a
        fraction of the cost, the full-batch rounds then refine it on the exact bound (on the
        grasping task's quick preset mini-batches alone cost the flows most of their precision).
    :param progress: show a tqdm progress bar.
    :param checkpoint: a path; the model is saved there after every round (every decay period
        of an MLE model) and, within one, every ``checkpoint_every`` seconds, together with the
        run's state (schedule position, optimiser moments, random states, best state, history),
        and once more at the end. :func:`cgp_gpytorch.load` reads the model from it: the model
        as it was at the last checkpoint, and after the run the model ``fit`` returned (with
        ``keep_best`` and the final E-step).
        Before training starts the folder is checked to be writable and the model's constructor
        arguments to be savable (a ``ValueError`` otherwise); an existing file at
        ``checkpoint`` is refused unless ``resume=True`` (continue it) or ``overwrite=True``
        (replace it).
    :param checkpoint_every: seconds between checkpoints within a round (at step boundaries; 0:
        after every step; Adam only: an L-BFGS period is checkpointed at its end).
    :param resume: continue the run stored in ``checkpoint`` (after a crash, a kill or the end of a
        job's time): the model's and the run's state are loaded from it and training goes on where
        it stopped, repeating the uninterrupted run step for step; the returned history is the
        whole run's.  Without a file at ``checkpoint`` the run starts from the beginning, so one
        command both starts and continues a long run; for a run that had finished it trains
        nothing and returns the stored record, the model holding exactly the state that run
        returned.  Steps after the last checkpoint are redone.
        It also restores the run's random state (stochastic trace estimates draw from it).
    :param overwrite: with ``checkpoint``, replace a file already there (without it, and without
        ``resume``, an existing file is refused so that no stored run is lost).
    :param trusted: with ``resume``, read a checkpoint that holds objects outside the allow-list
        of safe types (see :func:`cgp_gpytorch.load`; this runs code from the file).
    :param keep_best: end on the state with the best objective seen at the end of a round (the
        full-data objective of the state the round ended in, evaluated once more without
        gradients, so mini-batch noise does not pick the round).
    :param callback: called as ``callback(model, history)`` after every round.
    :param base_schedule: for a ``CGPFlow``: before its EM rounds, the flow is set to the
        identity (:meth:`~cgp_gpytorch.CGPFlow.reset_flow`) and the OMGP base is fitted alone as
        ``cg.fit(model.base_model(), schedule=base_schedule)`` fits the ``SparseOMGP`` of the
        same M and initial values (:meth:`~cgp_gpytorch.CGPFlow.base_model`; its schedule, stopping
        rule and optimiser), on the training rows; the joint rounds start from that base. With
        ``validation``, the state after their first E-step (that trained OMGP, the flow the
        identity) is a candidate, and the run ends on a trained flow only where it beats that
        OMGP base on the held-out rows significantly (its mean log-likelihood per point by more
        than two standard errors of the paired per-point
        difference). ``None``: the schedule's (``"default"`` in ``CGPFlow``'s
        default schedule, none in the paper's); ``False``: none. A resumed run (``resume`` with
        a file at ``checkpoint``) does not repeat it.
    :param seed: seeds every random draw of the run: the mini-batch draws, the rows
        ``validation=fraction`` holds out and torch's random generator, which the run uses in a
        fork of the caller's (Hutchinson's trace probes, a model's Monte Carlo draws). The same
        seed gives the same run in any process, and the caller's global random state is left as
        it was.
    :return: a :class:`~cgp_gpytorch.training.History`.
    :raises FittingError: (or a subclass) if training cannot continue; the model then holds its
        last good state.
    :raises CheckpointError: with ``resume``, if ``checkpoint`` is damaged or holds no run of
        this model class, training data and schedule.
    :raises ValueError: (before any training) for a bad option (``optimizer="lbfgs"`` with
        ``batch_size``, ``lr`` or ``lr_decay``, or for a model with a flow), an existing
        ``checkpoint`` file without ``resume``/``overwrite``, a checkpoint folder that cannot be
        written, or constructor arguments that cannot be saved.
    :raises TypeError: for a model that is not a policy model, a non-integer ``seed`` or a
        ``callback`` that is not callable.
    """
    procedure = getattr(model, "training_procedure", None)
    if procedure not in ("em", "mle", "svi"):
        raise TypeError(f"`model` must be a cgp_gpytorch policy model, got {type(model).__name__}.")
    opts: dict[str, Any] = schedule_for(model, schedule)
    given = {"rounds": rounds, "m_steps": m_steps, "steps": steps, "lr": lr, "lr_decay": lr_decay,
             "decay_every": decay_every, "e_step_max_iters": e_step_max_iters,
             "e_step_tol": e_step_tol, "tol": tol, "patience": patience}
    unknown = [k for k, v in given.items() if v is not None and k not in opts]
    if unknown:
        raise ValueError(f"{type(model).__name__} is trained by {procedure}; it has no {unknown} option(s).")
    if procedure == "em":
        opts.setdefault("base_schedule", None)
        given["base_schedule"] = base_schedule
    elif base_schedule is not None:
        raise ValueError(f"`base_schedule` needs an EM model; {type(model).__name__} is trained by {procedure}.")
    if procedure in ("em", "mle"):
        opts.setdefault("refit", False)
        given["refit"] = refit
    elif refit is not None:
        raise ValueError(f"`refit` needs an EM or MLE model; {type(model).__name__} is trained by {procedure}.")
    opts.update({k: v for k, v in given.items() if v is not None})
    opts["optimizer"] = _choose_optimizer(model, optimizer, opts.get("optimizer", "adam"),
                                          batch_size=batch_size,
                                          rate_given=lr is not None or lr_decay is not None)
    _check_stopping_options(opts, max_time)
    schedule_validation = opts.pop("validation", None)
    if validation is None and schedule_validation is not None:
        if round(schedule_validation * model.num_data) >= MIN_SCHEDULE_VALIDATION_ROWS:
            validation = schedule_validation
    elif validation is False:
        validation = None
    if procedure == "em":
        _check_base_options(model, opts)
    if procedure in ("em", "mle") and not isinstance(opts["refit"], bool):
        raise TypeError(f"`refit` must be True, False or None, got {type(opts['refit']).__name__}.")
    for key in ("rounds", "m_steps", "steps", "decay_every", "e_step_max_iters"):
        if key in opts:
            opts[key] = check_positive_int(key, opts[key], minimum=0 if key != "decay_every" else 1)
    if batch_size is not None:
        batch_size = check_positive_int("batch_size", batch_size)
        if not getattr(model, "supports_minibatch", False):
            raise ValueError(f"{type(model).__name__} cannot be trained on mini-batches (`batch_size`).")
        batch_size = min(batch_size, model.num_data)
    opts["batch_size"] = batch_size
    full_batch_rounds = check_positive_int("full_batch_rounds", full_batch_rounds, minimum=0)
    if full_batch_rounds and procedure != "em":
        raise ValueError(f"`full_batch_rounds` needs an EM model; {type(model).__name__} is trained by {procedure}.")
    if full_batch_rounds > opts.get("rounds", 0):  # MLE models have no rounds: 0 only
        raise ValueError(f"`full_batch_rounds` must be at most rounds={opts['rounds']}, got {full_batch_rounds}.")
    opts["full_batch_rounds"] = full_batch_rounds
    opts["seed"] = check_seed(seed)
    opts["lr"] = check_positive_float("lr", opts["lr"])
    opts["lr_decay"] = check_positive_float("lr_decay", opts["lr_decay"])
    opts["keep_best"] = bool(keep_best)
    checkpoint_every = check_positive_float("checkpoint_every", checkpoint_every, allow_zero=True)
    if callback is not None and not callable(callback):
        raise TypeError(f"`callback` must be None or callable as callback(model, history), got "
                        f"{type(callback).__name__}.")
    if resume and not checkpoint:
        raise ValueError("`resume=True` needs the `checkpoint` path of the run to continue.")
    if overwrite and not checkpoint:
        raise ValueError("`overwrite=True` needs a `checkpoint` path.")
    if resume and overwrite:
        raise ValueError("`resume=True` continues the run stored at `checkpoint` and "
                         "`overwrite=True` replaces it: pass one of them.")
    if checkpoint:
        _check_checkpoint_path(checkpoint, resume=resume, overwrite=overwrite)
        check_savable(model)
    if procedure == "svi":  # the Dirichlet-process OMGP: Pyro's SVI, run (and seeded) by the model
        if opts.pop("tol", None) or max_time is not None or validation is not None:
            raise ValueError(f"{type(model).__name__} is trained by Pyro's SVI, which `tol`, "
                             "`max_time` and `validation` do not support.")
        opts.pop("patience", None)
        opts.pop("optimizer")
        return model.fit_svi(opts, progress=progress, callback=callback, checkpoint=checkpoint,
                             checkpoint_every=checkpoint_every, resume=resume, trusted=trusted)
    held_out = _validation_data(model, validation, seed)
    extra_seconds = 0.0  # the base fit's
    if opts.get("base_schedule") and not (resume and os.path.exists(checkpoint)):
        start = time.perf_counter()
        _fit_base(model, opts["base_schedule"], progress, opts["seed"])
        extra_seconds += time.perf_counter() - start
    if batch_size is not None:  # the model may have been re-built on fewer rows
        opts["batch_size"] = min(batch_size, model.num_data)
    # only the generators the run draws from are forked and seeded (torch.manual_seed would
    # also reseed every CUDA device, outside the fork)
    devices = [model.device] if model.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.random.default_generator.manual_seed(opts["seed"])
        if devices:
            with torch.cuda.device(model.device):
                torch.cuda.manual_seed(opts["seed"])
        trainer = _Trainer(model, opts, progress, checkpoint, checkpoint_every, callback)
        trainer.set_stopping(max_time, held_out)
        trainer.start = (*trainer.start[:4], extra_seconds)  # the base fit's, in the run's
        if resume:
            trainer.load(checkpoint, trusted=trusted)
        history = trainer.run()
    if opts.get("refit") and held_out is not None and held_out[2] is not None and not checkpoint:
        start = time.perf_counter()
        _refit(model, held_out[3], history, opts, progress)
        history.total_seconds += time.perf_counter() - start
    return history


def _check_base_options(model, opts: dict) -> None:
    """Validate ``base_schedule`` in ``opts`` (``False`` becomes ``None``)."""
    from ..presets import SCHEDULES

    name = opts.get("base_schedule")
    if name is False:
        name = None
    if name is not None:
        if not isinstance(name, str) or name not in SCHEDULES:
            raise ValueError(f"`base_schedule` must be one of {SCHEDULES}, False or None, got {name!r}.")
        if not hasattr(model, "base_model"):
            raise ValueError(f"`base_schedule` fits the OMGP base of a CGPFlow; "
                             f"{type(model).__name__} has no flow.")
    opts["base_schedule"] = name


def _fit_base(model, schedule: str, progress: bool, seed: int) -> None:
    """``fit(base_schedule=...)``: the flow set to the identity, the base fitted as
    ``model.base_model()`` would be by ``fit(schedule=schedule)``, and its state taken back."""
    model.reset_flow()
    omgp = model.base_model()
    fit(omgp, schedule=schedule, progress=progress, seed=seed)
    model.set_base(omgp)


@torch.no_grad()
def _refit(model, data, history: History, opts: dict, progress: bool) -> None:
    """``fit(refit=True)``: re-build ``model`` on all the rows ``data`` and end on them (see
    ``fit``)."""
    x, y = data
    state = model.snapshot()
    type(model).__init__(model, x, y, **model._constructor_kwargs())
    if history.best_round == -1 and opts.get("base_schedule"):
        with torch.enable_grad():
            _fit_base(model, opts["base_schedule"], progress, opts["seed"])
        model.eval()
        return
    own = model.state_dict()
    # every state but the per-row ones (the data, q(Z)): those are of the training rows
    model.load_state_dict({k: v for k, v in state.items() if k in own and v.shape == own[k].shape},
                          strict=False)
    model._after_state_change()
    if model.training_procedure == "mle":  # the GP conditions on all the rows (NGGP: their latents)
        if hasattr(model, "_end_of_training"):
            model._end_of_training()
        model.eval()
        return
    targets = model.train_targets
    if hasattr(model, "head"):
        targets = model.head.inverse(targets, model.train_x)[0]
    base = model.base
    base.strategy.update_responsibilities(model.train_inputs, targets, base.likelihood.noise)
    model.e_step(max_iters=opts["e_step_max_iters"], tol=opts["e_step_tol"])
    if hasattr(model, "_end_of_training"):
        model._end_of_training()
    model.eval()


def _check_checkpoint_path(path, *, resume: bool, overwrite: bool) -> None:
    """Refuse a checkpoint path that could not be written, or that holds a run that writing it
    would lose, before any training is done."""
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"`checkpoint` must be a file path, got {path!r}.")
    if os.path.isdir(path):
        raise ValueError(f"`checkpoint` {os.fspath(path)!r} is a folder; give a file path in it.")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"`checkpoint`: the folder {folder!r} does not exist.")
    if os.path.exists(path) and not (resume or overwrite):
        raise ValueError(
            f"`checkpoint` {os.fspath(path)!r} already exists: pass `resume=True` to continue "
            "the run stored there or `overwrite=True` to replace it.")
    probe = os.path.join(folder, f".{os.path.basename(path)}.{secrets.token_hex(4)}.probe")
    try:
        with open(probe, "xb"):
            pass
        os.remove(probe)
    except OSError as err:
        raise ValueError(f"`checkpoint`: the folder {folder!r} cannot be written "
                         f"({err.strerror or err}).") from None


def _check_stopping_options(opts: dict, max_time) -> None:
    """Validate the stopping options in ``opts`` (``tol``, ``patience``) and ``max_time``."""
    if opts.get("tol") is not None:
        opts["tol"] = check_positive_float("tol", opts["tol"], allow_zero=True)
    if opts.get("patience") is not None:
        opts["patience"] = check_positive_int("patience", opts["patience"])
    elif opts.get("tol"):
        opts["patience"] = 1
    if max_time is not None:
        check_positive_float("max_time", max_time)


def _choose_optimizer(model, optimizer, scheduled: str, *, batch_size, rate_given: bool) -> str:
    """The run's optimiser (see ``fit``'s ``optimizer``): the one asked for, checked, or else
    the schedule's ``scheduled`` where L-BFGS applies (full batch, no Adam learning rate given,
    a model without a flow whose M-step is one parameter group), Adam otherwise."""
    if optimizer is None:
        if scheduled == "lbfgs" and (batch_size is not None or rate_given or not _lbfgs_applies(model)
                                     or len(model.parameter_groups(1.0)) > 1):
            return "adam"
        return scheduled
    if not isinstance(optimizer, str) or optimizer not in OPTIMIZERS:
        raise ValueError(f"`optimizer` must be one of {OPTIMIZERS}, got {optimizer!r}.")
    if optimizer == "lbfgs":
        if not _lbfgs_applies(model):
            raise ValueError(f"`optimizer='lbfgs'` needs a deterministic objective (a model without "
                             f"a flow, trained by EM or MLE); {type(model).__name__} takes 'adam'.")
        if batch_size is not None:
            raise ValueError("`optimizer='lbfgs'` optimises the full-batch objective; with "
                             "`batch_size` use optimizer='adam'.")
        if rate_given:
            raise ValueError("`lr` and `lr_decay` are Adam's learning rate; `optimizer='lbfgs'` has "
                             "none (its steps come from its line search): drop them or use "
                             "optimizer='adam'.")
    return optimizer


def _lbfgs_applies(model) -> bool:
    """Whether ``model``'s objective is deterministic on the full batch: trained by EM or MLE,
    with no flow (whose ODE solves and trace estimates L-BFGS's line search cannot rely on)."""
    return model.training_procedure in ("em", "mle") and not hasattr(model, "head")


def _validation_data(model, validation, seed: int):
    """The held-out set ``(x_val, y_val, rows, all_rows)`` of ``fit(validation=...)``, or ``None``.

    A fraction re-builds ``model`` in place on the rows it does not hold out (see ``fit``);
    ``rows`` are then the held-out indices into the data the model held and ``all_rows`` that
    data ``(x, y)``, else both ``None``."""
    if validation is None:
        return None
    if isinstance(validation, (tuple, list)):
        if len(validation) != 2:
            raise ValueError(f"`validation` must be a fraction or a pair (x_val, y_val), got {len(validation)} items.")
        x_val = model._check_x(validation[0], name="validation x")
        y_val = as_matrix("validation y", validation[1], dtype=model.dtype, device=model.device,
                          columns=model.num_outputs)
        if x_val.shape[0] != y_val.shape[0]:
            raise ValueError(f"`validation`: x has {x_val.shape[0]} rows but y has {y_val.shape[0]}.")
        return x_val, y_val, None, None
    if isinstance(validation, bool) or not isinstance(validation, (int, float)):
        raise TypeError(f"`validation` must be a fraction or (x_val, y_val), got {type(validation).__name__}.")
    fraction = float(validation)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"`validation` as a fraction must be in (0, 1), got {validation!r}.")
    total = model.num_data
    num_val = round(fraction * total)
    if num_val < 1 or total - num_val < 2:
        raise ValueError(f"`validation={validation!r}` of {total} rows leaves {num_val} held-out and "
                         f"{total - num_val} training rows; need at least 1 and 2.")
    order = torch.randperm(total, generator=torch.Generator().manual_seed(seed))
    rows, keep = order[:num_val].sort().values, order[num_val:].sort().values
    x, y = model.train_x.detach().clone(), model.train_y.detach().clone()
    kwargs = model._constructor_kwargs()
    type(model).__init__(model, x[keep.to(x.device)], y[keep.to(y.device)], **kwargs)
    return x[rows.to(x.device)], y[rows.to(y.device)], rows.tolist(), (x, y)


class _Trainer:
    # the stopping rules (``set_stopping``): a time limit in seconds and the held-out set
    max_time: float | None = None
    held_out = None

    def __init__(self, model, opts, progress, checkpoint, checkpoint_every, callback):
        self.model, self.opts = model, opts
        self.progress, self.checkpoint, self.checkpoint_every = progress, checkpoint, checkpoint_every
        self.keep_best, self.callback = opts["keep_best"], callback
        self.history = History(optimizer=opts["optimizer"])
        self.best: tuple[float, dict] | None = None
        self.generator = torch.Generator().manual_seed(opts["seed"])
        self.full_batch = False  # whether the current period's steps use all points
        # where a resumed run starts: the period, its step, the period's optimiser state and the
        # seconds the stored run had spent (in that period and in all)
        self.start = (0, 0, None, 0.0, 0.0)
        self.run_start = 0.0
        self.cpu_before, self.cpu_start = 0.0, 0.0  # CPU seconds of the stored run; clock at start
        # convergence stopping: the best monitored value, periods since it improved, and why the
        # run stops before its budget (None: it has not)
        self.monitor_best: float | None = None
        self.stale, self.stop_reason = 0, None
        # held-out log-likelihoods per point: the last scored state's, the best round's, and
        # the trained base's candidate ((score, snapshot), points) with base_schedule
        self.last_points = self.best_points = None
        self.base = None

    def set_stopping(self, max_time: float | None, held_out) -> None:
        """Stop after ``max_time`` seconds; score and select by the held-out
        ``(x, y, rows, all_rows)``."""
        self.max_time, self.held_out = max_time, held_out
        if held_out is not None and held_out[2] is not None:
            self.history.validation_rows = list(held_out[2])

    def _observe(self, value: float, index: int) -> None:
        """Convergence stopping: count the periods whose ``value`` did not beat the best by the
        relative tolerance; after ``patience`` of them, stop with ``"converged"``. ``index``:
        the period (-1: the state after the first E-step)."""
        tol = self.opts.get("tol")
        if not math.isfinite(value):
            return
        if self.monitor_best is None or value > self.monitor_best + (tol or 0.0) * max(abs(self.monitor_best), 1.0):
            self.monitor_best, self.stale = value, 0
        else:
            self.stale += 1
        if value > self.monitor_best:
            self.monitor_best = value
        if tol and self.stale >= self.opts["patience"]:
            self.stop_reason = "converged"

    def _replay_stopping(self) -> None:
        """Rebuild the convergence counters from a resumed run's history."""
        self.monitor_best, self.stale, self.stop_reason = None, 0, None
        if self.held_out is not None:
            values = list(enumerate(self.history.validation_log_likelihood))
            if self.history.base_validation_log_likelihood is not None:
                values.insert(0, (-1, self.history.base_validation_log_likelihood))
        else:
            values = list(enumerate(self.history.round_objective))
        for index, value in values:
            self._observe(value, index)
        self.stop_reason = None  # a finished run is detected by its period, not replayed

    def _out_of_time(self) -> bool:
        if self.max_time is not None and time.perf_counter() - self.run_start >= self.max_time:
            self.stop_reason = "time_limit"
            return True
        return False

    def _period_score(self) -> float:
        """The held-out score of the state a period ended in, as the model predicts from it: an
        EM model's q(f̄), q(Z) are those of the round's E-step, so they are first brought to the
        M-step's hyperparameters (and a flow's latents) by an E-step, the one the next round (or
        the end of training) starts with; an NGGP first recomputes its training latents."""
        model = self.model
        if model.training_procedure == "em":
            with torch.no_grad():
                self._guard(lambda: model.e_step(max_iters=self.opts["e_step_max_iters"],
                                                 tol=self.opts["e_step_tol"]))
        elif hasattr(model, "_cache_latents"):
            with torch.no_grad():
                model._cache_latents()
        return self._validation_score()

    def _validation_score(self) -> float:
        """Mean held-out log-likelihood per point of the current state (NaN if it cannot be
        computed: the state is then no candidate)."""
        x_val, y_val = self.held_out[:2]
        model = self.model
        self.last_points = None
        try:
            with torch.no_grad():
                points = model.predict(x_val).log_prob(y_val)
            value = float(points.mean())
            if math.isfinite(value):
                self.last_points = points
        except (SolverError, *_RECOVERABLE):
            value = float("nan")
        self.model._after_state_change()
        return value

    def load(self, path, *, trusted: bool = False) -> None:
        """Continue the run stored at ``path`` (see ``fit(resume=True)``), if there is one."""
        state = _resume.resumable_state(path, self.model, self.opts, trusted=trusted)
        if state is None:
            return
        self.history = _resume.history_from(state["history"])
        self.history.stopped_early = None
        self.history.optimizer = self.opts["optimizer"]  # (the schedule check held it equal)
        best = state["best"]
        self.best = None if best is None else (best[0], best[1])
        # the trained base and the best round's held-out points (absent from files written
        # before they were stored): the selection against the base continues as it would have
        device = self.model.device
        base, best_points = state.get("base"), state.get("best_points")
        if base is not None:
            self.base = ((base[0], base[1]), None if base[2] is None else base[2].to(device))
        self.best_points = None if best_points is None else best_points.to(device)
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and self.model.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.model.device)
        _resume.set_jitters(self.model, state["jitters"])
        # absent from files written before they were stored: the round's NFE then restarts at 0
        # and the run's CPU time is unknown
        if "counters" in state:
            _resume.set_counters(self.model, state["counters"])
        self.cpu_before = state.get("total_cpu_seconds", float("nan"))
        self.start = (state["period"], state["step"], state["optimizer"], state["period_seconds"],
                      state["total_seconds"])

    def _save(self, period: int, step: int, optimizer, period_seconds: float
              ) -> tuple[float, float]:
        """Write the checkpoint: the model as it is, and the run before ``step`` of ``period``.
        Returns the run's ``(total_seconds, total_cpu_seconds)`` as stored."""
        totals = (self.start[4] + time.perf_counter() - self.run_start, self._cpu_seconds())
        state = _resume.training_state(
            opts=self.opts, period=period, step=step, period_seconds=period_seconds,
            total_seconds=totals[0], total_cpu_seconds=totals[1], history=self.history,
            best=self.best, optimizer=optimizer, generator=self.generator, model=self.model,
            base=self.base, best_points=self.best_points)
        save(self.model, self.checkpoint, training=state)
        return totals

    def _cpu_seconds(self) -> float:
        return self.cpu_before + time.process_time() - self.cpu_start

    # ------------------------------------------------------------------ schedule
    def run(self) -> History:
        model, opts = self.model, self.opts
        if model.training_procedure == "em":
            periods = [(r, opts["m_steps"]) for r in range(opts["rounds"])]
        else:
            total, every = opts["steps"], opts["decay_every"]
            periods = [(r, min(every, total - r * every)) for r in range(math.ceil(total / every))]
        start_period, start_step = self.start[:2]
        self._replay_stopping()
        # a stored run that had finished: nothing to train, and its record (times included) and
        # file stay as they are; re-reading it is not part of the training
        finished = start_period >= len(periods)
        self.run_start, self.cpu_start = time.perf_counter(), time.process_time()
        model.train()
        totals = (self.start[4], self.cpu_before) if finished else None
        bar = tqdm(total=sum(n for _, n in periods), disable=not self.progress,
                   desc=f"fit {type(model).__name__}", leave=False,
                   initial=sum(n for _, n in periods[:start_period]) + start_step)
        try:
            first_full = len(periods) - opts["full_batch_rounds"]
            for index, num_steps in periods[start_period:]:
                self.full_batch = index >= first_full
                if index == start_period and start_step:
                    self._period(index, num_steps, bar, *self.start[1:4])
                else:
                    self._period(index, num_steps, bar)
                if self.stop_reason is not None:
                    self.history.stopped_early = self.stop_reason
                    break
            if not finished:
                self.history.stop_reason = self.stop_reason or "budget"
        except KeyboardInterrupt:
            # keep what was trained: restore the best state before the interrupt propagates
            self.history.stopped_early = "interrupted"
            self.history.stop_reason = "interrupted"
            self._finish()
            raise
        except Exception as err:
            # a typed error from a step has already put the last good state back in the model
            self.history.stopped_early = f"{type(err).__name__}: {err}"
            self.history.stop_reason = "error"
            model.eval()
            raise
        else:
            if finished:
                # the file holds the model the run returned (after keep_best, the final E-step
                # and the gate's fit): repeating those would not re-read it but change it (a
                # Hutchinson E-step draws new probes), so the loaded state is the result
                model.eval()
            else:
                self._finish()
                if self.checkpoint:  # the model fit returns, and its times
                    totals = self._save(len(periods), 0, None, 0.0)
        finally:
            bar.close()
            if totals is None:
                totals = (self.start[4] + time.perf_counter() - self.run_start, self._cpu_seconds())
            self.history.total_seconds, self.history.total_cpu_seconds = totals
        return self.history

    def _period(self, index: int, num_steps: int, bar, first_step: int = 0,
                optimizer_state: dict | None = None, seconds_before: float = 0.0) -> None:
        """Period ``index`` (an EM round or an MLE decay period) from ``first_step`` on: a resumed
        period skips its E-step and continues its optimiser from ``optimizer_state``."""
        model, opts, history = self.model, self.opts, self.history
        t0 = time.perf_counter() - seconds_before
        lr = opts["lr"] * opts["lr_decay"] ** index if opts["optimizer"] == "adam" else math.nan
        if not first_step:
            history.learning_rates.append(lr)
            if model.training_procedure == "em":
                with torch.no_grad():
                    history.e_step_bounds.append(self._guard(lambda: model.e_step(
                        max_iters=opts["e_step_max_iters"], tol=opts["e_step_tol"])))
                if index == 0 and self.held_out is not None:
                    self._base_candidate()
        if opts["optimizer"] == "lbfgs":
            value = self._lbfgs_steps(index, num_steps, bar)
        else:
            value = self._adam_steps(index, num_steps, bar, lr, first_step, optimizer_state, t0)
        if self.keep_best or self.opts.get("tol"):
            value = self._state_value(value)
        score = None if self.held_out is None else self._period_score()
        if hasattr(model, "round_extras"):  # after keep_best's evaluation: its NFE are this round's
            for name, val in model.round_extras().items():
                history.record_extra(name, val)
        history.round_seconds.append(time.perf_counter() - t0)
        history.round_objective.append(value)
        if score is not None:  # held-out selection, whatever keep_best
            history.validation_log_likelihood.append(score)
            if math.isfinite(score) and (self.best is None or score > self.best[0]):
                self.best = (score, model.snapshot())
                self.best_points = self.last_points
                history.best_round = index
        elif self.keep_best and math.isfinite(value) and (self.best is None or value > self.best[0]):
            self.best = (value, model.snapshot())
            history.best_round = index
        if self.stop_reason is None:
            self._observe(value if score is None else score, index)
        if self.checkpoint:
            self._save(index + 1, 0, None, 0.0)
        if self.callback is not None:
            self.callback(model, history)

    def _adam_steps(self, index: int, num_steps: int, bar, lr: float, first_step: int,
                    optimizer_state: dict | None, t0: float) -> float:
        """Adam steps ``first_step`` to ``num_steps`` of period ``index`` at ``lr`` (continuing
        ``optimizer_state``, a resumed period's), checkpointed within the period; returns the
        last step's objective."""
        model = self.model
        optimizer = _adam(model.parameter_groups(lr))
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        last_good = model.snapshot()
        last_save = time.perf_counter()
        value = float("nan")
        for step in range(first_step, num_steps):
            value = self._step(optimizer, last_good, index, step)
            if step % 10 == 9:
                last_good = model.snapshot()
            bar.update(1)
            bar.set_postfix(objective=f"{value:.4g}", refresh=False)
            if (self.checkpoint and step + 1 < num_steps
                    and time.perf_counter() - last_save >= self.checkpoint_every):
                self._save(index, step + 1, optimizer, time.perf_counter() - t0)
                last_save = time.perf_counter()
            if self._out_of_time():
                break
        return value

    def _lbfgs_steps(self, index: int, num_steps: int, bar) -> float:
        """Period ``index`` as one L-BFGS run (strong-Wolfe line search, at most ``num_steps``
        iterations) on the full-batch objective, from a fresh curvature memory; returns the
        best objective it evaluated. A numerical failure restarts it from its best point with
        more jitter; ``max_time`` ends it there."""
        model = self.model
        params = [p for group in model.parameter_groups(1.0) for p in group["params"]]
        if not params or not num_steps:
            return float("nan")
        best = [-math.inf, [p.detach().clone() for p in params]]
        tries = settings.max_jitter_tries.value()
        for attempt in range(tries + 1):
            best[0] = -math.inf  # (a retry's jitter changes the bound: its own values compare)
            optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=num_steps,
                                          line_search_fn="strong_wolfe")
            closure = self._lbfgs_closure(optimizer, params, best, index)
            try:
                optimizer.step(closure)
            except _OutOfTime:
                pass
            except _RECOVERABLE as err:
                _set_parameters(model, params, best[1])
                if attempt == tries or not _raise_jitter(model):
                    raise NumericalError(f"{err} (training stopped; the model holds its last good state)") from err
                continue
            except SolverError:
                _set_parameters(model, params, best[1])
                raise
            # the point L-BFGS accepted last is its best; written back in case a line search
            # ended elsewhere (and after a time limit, which stops it at a trial point)
            _set_parameters(model, params, best[1])
            bar.update(min(optimizer.state[params[0]].get("n_iter", 0), num_steps))
            bar.set_postfix(objective=f"{best[0]:.4g}", refresh=False)
            return best[0]
        raise FittingError("unreachable")  # pragma: no cover

    def _lbfgs_closure(self, optimizer, params: list, best: list, index: int):
        """L-BFGS's closure for round ``index``: the loss ``-objective / N`` and its gradients,
        guarded as Adam's steps are; records every value in the history and the best point
        (value and parameters) in ``best``."""
        model = self.model

        def closure():
            optimizer.zero_grad(set_to_none=True)
            objective = model.objective()
            if not torch.isfinite(objective):
                raise NumericalError(
                    f"the objective became {float(objective)} in L-BFGS's line search at round "
                    f"{index}. Use dtype=torch.float64, raise the initial noise, or use "
                    "optimizer='adam'.")
            (-objective / model.num_data).backward()
            if not _gradients_finite(optimizer):
                raise NumericalError(f"a gradient became NaN/Inf in L-BFGS at round {index}. "
                                     "Use dtype=torch.float64 or optimizer='adam'.")
            value = float(objective.detach())
            self.history.objective.append(value)
            if value > best[0]:
                best[0], best[1] = value, [p.detach().clone() for p in params]
            if self._out_of_time():
                raise _OutOfTime
            return -objective.detach() / model.num_data

        return closure

    def _base_candidate(self) -> None:
        """With ``validation``: the state after the first E-step (with ``base_schedule`` a
        CGP-Flow's trained OMGP base, its flow the identity) is scored and kept as the first
        candidate."""
        score = self._validation_score()
        self.history.base_validation_log_likelihood = score
        if math.isfinite(score) and (self.best is None or score > self.best[0]):
            self.best = (score, self.model.snapshot())
            self.history.best_round = -1
            if self.opts.get("base_schedule"):
                self.base = (self.best, self.last_points)
        self._observe(score, -1)

    def _keep_base_unless_significant(self) -> None:
        """With ``base_schedule`` and ``validation``: end on the trained base unless the selected
        round's held-out log-likelihoods beat the base's significantly (paired, one-sided: the
        mean difference per point above :data:`SELECTION_STANDARD_ERRORS` standard errors)."""
        if self.base is None or self.history.best_round < 0:
            return
        base_points, best_points = self.base[1], self.best_points
        if base_points is None or best_points is None or base_points.numel() < 2:
            return
        diff = best_points - base_points
        margin = SELECTION_STANDARD_ERRORS * float(diff.std()) / math.sqrt(diff.numel())
        if not float(diff.mean()) > margin:
            self.best = self.base[0]
            self.history.best_round = -1

    def _step(self, optimizer, last_good, index, step) -> float:
        model = self.model
        tries = settings.max_jitter_tries.value()
        for attempt in range(tries + 1):
            optimizer.zero_grad(set_to_none=True)
            try:
                objective = self._objective()
                if not torch.isfinite(objective):
                    raise NumericalError(
                        f"the objective became {float(objective)} at round {index}, step {step}. "
                        "Lower the learning rate (lr=...), use dtype=torch.float64, or raise the initial noise."
                    )
                (-objective / model.num_data).backward()
                if not _gradients_finite(optimizer):
                    raise NumericalError(
                        f"a gradient became NaN/Inf at round {index}, step {step}. "
                        "Lower the learning rate (lr=...) or use dtype=torch.float64."
                    )
            except _RECOVERABLE as err:
                model.restore(last_good)
                if attempt == tries or not _raise_jitter(model):
                    raise NumericalError(f"{err} (training stopped; the model holds its last good state)") from err
                continue
            except SolverError:
                model.restore(last_good)
                raise
            optimizer.step()
            value = float(objective.detach())
            self.history.objective.append(value)
            return value
        raise FittingError("unreachable")  # pragma: no cover

    def _state_value(self, fallback: float) -> float:
        """The full-data objective of the current state (for ``keep_best``): the last step's value
        was computed before that step's update and, with mini-batches, on one batch only, so
        rounds compared by it would be compared by noise."""
        try:
            with torch.no_grad():
                value = float(self.model.objective())
        except (SolverError, *_RECOVERABLE):
            return fallback
        return value if math.isfinite(value) else fallback

    def _objective(self) -> torch.Tensor:
        size = self.opts["batch_size"]
        if size is None or size >= self.model.num_data or self.full_batch:
            return self.model.objective()
        batch = torch.randperm(self.model.num_data, generator=self.generator)[:size]
        return self.model.objective(batch=batch.to(self.model.device))

    def _guard(self, fn):
        """Run an E-step; on a numerical failure retry with more jitter."""
        for attempt in range(settings.max_jitter_tries.value() + 1):
            try:
                return fn()
            except _RECOVERABLE as err:
                if attempt == settings.max_jitter_tries.value() or not _raise_jitter(self.model):
                    raise NumericalError(f"{err} (during the E-step)") from err
        return None  # pragma: no cover

    def _finish(self) -> None:
        model = self.model
        self._keep_base_unless_significant()
        if self.best is not None:
            model.restore(self.best[1])
        if model.training_procedure == "em":
            with torch.no_grad():
                model.e_step(max_iters=self.opts["e_step_max_iters"], tol=self.opts["e_step_tol"])
        if hasattr(model, "_end_of_training"):
            model._end_of_training()
        model.eval()


class _OutOfTime(Exception):
    """Raised from an L-BFGS closure when ``max_time`` has passed (ends the run there)."""


@torch.no_grad()
def _set_parameters(model, params: list, values: list) -> None:
    """Write ``values`` into ``params`` (an L-BFGS run's best point) and drop the model's caches."""
    for param, value in zip(params, values, strict=True):
        param.copy_(value)
    model._after_state_change()


def _gradients_finite(optimizer) -> bool:
    """Whether every gradient the step would apply is finite: one fused norm over all of them (a
    NaN or Inf anywhere makes it non-finite) instead of a check and a host sync per parameter
    tensor. It reads the optimiser's parameter list, not ``model.parameters()`` (no walk over the
    modules)."""
    grads = [p.grad for group in optimizer.param_groups for p in group["params"]
             if p.grad is not None]
    return not grads or bool(torch.isfinite(torch.nn.utils.get_total_norm(grads)))


def _adam(groups: list[dict]) -> torch.optim.Adam:
    """Adam, fused into one kernel per step where PyTorch has one (CPU and CUDA floating
    tensors), else PyTorch's per-tensor loop."""
    params = [p for g in groups for p in g["params"]]
    fused = bool(params) and all(p.is_floating_point() and p.device.type in ("cpu", "cuda")
                                 for p in params)
    return torch.optim.Adam(groups, fused=fused or None)


def _raise_jitter(model) -> bool:
    """Multiply every OMGP strategy's jitter by 10; False if the model has none to raise."""
    values = _resume.jitters(model)
    _resume.set_jitters(model, [10.0 * v for v in values])
    return bool(values)
