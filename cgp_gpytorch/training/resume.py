"""Resumable training: the run's state that ``fit(..., checkpoint=path)`` stores beside the model,
and the checks ``fit(..., checkpoint=path, resume=True)`` makes before it continues from it.

A checkpoint is an ordinary model file (:func:`cgp_gpytorch.load` reads the model as it was when
the file was written) with one more entry, ``"training"``: where the schedule stood (the next
period and step), the optimiser's moments, the mini-batch generator's and the run's torch random states,
the jitter the run had raised to, the flows' NFE counters of the unfinished round, the best state
kept so far and the history.  Continuing from it
repeats the uninterrupted run's arithmetic step for step, so a resumed run ends on the same model
(to the last bit on the same machine and library versions).
"""

from __future__ import annotations

import inspect
import math
import os
from dataclasses import fields

import torch

from ..errors import CheckpointError
from .history import History

__all__ = ["SCHEDULE_KEYS", "training_state", "resumable_state", "is_finished", "history_from",
           "jitter_modules", "jitters", "set_jitters", "counters", "set_counters"]

#: The ``fit`` options a resumed run must share with the run that wrote the checkpoint.
SCHEDULE_KEYS = ("rounds", "m_steps", "steps", "lr", "lr_decay", "decay_every", "e_step_max_iters",
                 "e_step_tol", "batch_size", "full_batch_rounds", "seed", "keep_best", "tol",
                 "patience", "base_schedule", "refit", "optimizer")

#: What a checkpoint written before a schedule key existed ran with (the behaviour of its absence).
_ABSENT_SCHEDULE_KEYS = {"optimizer": "adam"}


def _cpu_points(points):
    return None if points is None else points.detach().cpu()


def _cpu(state: dict) -> dict:
    return {k: v.detach().cpu().clone() for k, v in state.items()}


def training_state(*, opts: dict, period: int, step: int, period_seconds: float,
                   total_seconds: float, total_cpu_seconds: float, history: History, best,
                   optimizer, generator, model, base=None, best_points=None) -> dict:
    """The ``"training"`` entry of a checkpoint written before step ``step`` of period
    ``period`` (``step == 0``: the period, and an EM model's E-step, have not started).

    :param optimizer: the period's Adam (``None`` at a period boundary, where a new one starts;
        an L-BFGS period is one run, only checkpointed at its boundaries).
    :param best: ``(objective, snapshot)`` of the best round so far, or ``None``.
    :param base: with ``fit(base_schedule=..., validation=...)``: ``((score, snapshot), points)``
        of the trained base, ``points`` its held-out log-likelihoods ``[n_val]``; else ``None``.
    :param best_points: the held-out log-likelihoods ``[n_val]`` of the best round, or ``None``.
    """
    state = {
        "schedule": {k: opts.get(k) for k in SCHEDULE_KEYS},
        "period": period,
        "step": step,
        "period_seconds": period_seconds,
        "total_seconds": total_seconds,
        "total_cpu_seconds": total_cpu_seconds,
        "history": history.to_dict(),
        "best": None if best is None else (best[0], _cpu(best[1])),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "generator": generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "jitters": jitters(model),
        "counters": counters(model),
        "base": None if base is None else (base[0][0], _cpu(base[0][1]), _cpu_points(base[1])),
        "best_points": _cpu_points(best_points),
    }
    device = getattr(model, "device", torch.device("cpu"))
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def resumable_state(path, model, opts: dict, *, trusted: bool = False) -> dict | None:
    """The training state stored at ``path`` for ``model`` and ``opts``, with the model's state
    loaded from the file; ``None`` when there is no file yet (the run starts from the beginning).

    :param trusted: read a file holding objects outside the allow-list of safe types (see
        :func:`cgp_gpytorch.serialization.read`).
    :raises CheckpointError: if the file is damaged, holds no unfinished run, or one of another
        model class, other training data or another schedule (the run could not continue it
        faithfully).
    """
    from ..serialization import read

    if not os.path.exists(path):
        return None
    payload = read(path, trusted=trusted)
    where = f"`checkpoint` {os.fspath(path)!r}"
    state = payload.get("training")
    if state is None:
        raise CheckpointError(f"{where} is a model file without a training state; nothing to resume.")
    if payload["class"] != type(model).__name__:
        raise CheckpointError(f"{where} was written for a {payload['class']}, not a {type(model).__name__}.")
    if (payload["train_x"].shape != model.train_x.shape or payload["train_y"].shape != model.train_y.shape
            or not torch.equal(payload["train_x"].to(model.train_x), model.train_x)
            or not torch.equal(payload["train_y"].to(model.train_y), model.train_y)):
        raise CheckpointError(f"{where} was written for other training data.")
    kwargs = _differing(payload["kwargs"], model._constructor_kwargs(), _defaults(type(model)))
    if kwargs:
        raise CheckpointError(f"{where} was written for a {payload['class']} built with other "
                              f"arguments ({', '.join(kwargs)}).")
    stored = {**_ABSENT_SCHEDULE_KEYS, **state["schedule"]}
    differ = {k: (stored.get(k), opts.get(k)) for k in SCHEDULE_KEYS if stored.get(k) != opts.get(k)}
    if differ:
        listed = ", ".join(f"{k}={old!r} there, {new!r} here" for k, (old, new) in differ.items())
        raise CheckpointError(f"{where} was written by another schedule ({listed}).")
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as err:
        raise CheckpointError(f"{where} does not fit this model: {err}") from None
    model._after_state_change()
    return state


def is_finished(state: dict, training_procedure: str) -> bool:
    """Whether a checkpoint's ``"training"`` entry is of a run with no steps left (resuming it
    trains nothing).

    :param training_procedure: the model class's, ``"em"`` or ``"mle"``.
    """
    schedule = state["schedule"]
    if training_procedure == "em":
        periods = schedule["rounds"]
    else:
        periods = math.ceil(schedule["steps"] / schedule["decay_every"])
    return state["period"] >= periods


def _same(a, b) -> bool:
    """Constructor arguments compared by value (tensors elementwise, containers item by item,
    other objects by their ``repr``)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape
                and torch.equal(a.detach().cpu(), b.detach().cpu()))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b, strict=True))
    if isinstance(a, (type(None), bool, int, float, str, torch.dtype)):
        return a == b and isinstance(a, bool) == isinstance(b, bool)
    return repr(a) == repr(b)


def _defaults(cls) -> dict:
    """The default values of the keyword constructor arguments of ``cls`` and of the classes it
    passes ``**kwargs`` on to (its bases; a subclass's default wins)."""
    out: dict = {}
    for klass in reversed(cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is not None:
            out.update({name: p.default for name, p in inspect.signature(init).parameters.items()
                        if p.default is not inspect.Parameter.empty})
    return out


def _differing(stored: dict, current: dict, defaults: dict) -> list[str]:
    """The names of the constructor arguments that differ between ``stored`` and ``current``.

    An argument ``stored`` lacks counts as its default (``defaults``): a checkpoint written before
    the argument existed was built with the behaviour its default gives."""
    missing = object()
    return sorted(k for k in stored.keys() | current.keys()
                  if k not in current or not _same(stored.get(k, defaults.get(k, missing)), current[k]))


def history_from(record: dict) -> History:
    """Rebuild a :class:`History` from its ``to_dict()``."""
    names = {f.name for f in fields(History)}
    return History(**{k: v for k, v in record.items() if k in names})


def jitter_modules(model) -> list:
    """The OMGP strategies of ``model`` (the modules whose Cholesky jitter a run may raise)."""
    return [m for m in model.modules() if hasattr(m, "base_strategy") and hasattr(m, "jitter")]


def jitters(model) -> list[float]:
    """The Cholesky jitter of every OMGP strategy of ``model``, in module order."""
    return [m.jitter for m in jitter_modules(model)]


def set_jitters(model, values: list[float]) -> None:
    """Put back the jitters :func:`jitters` read (a run may have raised them on a failure)."""
    for module, value in zip(jitter_modules(model), values, strict=True):
        module.jitter = value
        module.base_strategy.jitter_val = value


def _counting_modules(model) -> list:
    """The modules of ``model`` that count function evaluations (the flows' ODE functions)."""
    from ..flows.odefunc import CNFODEFunc

    return [m for m in model.modules() if isinstance(m, CNFODEFunc)]


def counters(model) -> list[tuple[int, int]]:
    """``(nfe_forward, nfe_backward)`` of every counting module of ``model``, in module order:
    the counts of the round in progress, which its per-round record (``History.extras``) sums."""
    return [(int(m.nfe_forward), int(m.nfe_backward)) for m in _counting_modules(model)]


def set_counters(model, values: list) -> None:
    """Put back the counts :func:`counters` read, so that a resumed round records all of its NFE."""
    for module, (forward, backward) in zip(_counting_modules(model), values, strict=True):
        module.nfe_forward, module.nfe_backward = forward, backward
