"""Model selection on your own demonstrations: a search over model and fit options, each trial
scored on whole episodes kept out of training (``cgp-flows tune``).

::

    from cgp_gpytorch_tasks.tuning import tune
    report = tune("me/pendulum-v0", space="space.yaml", trials=16, ray="local", out="tune/")
    report["best"]["config"]        # the chosen options; tune/policy.pt is its policy

**The search.** The demonstrations are split by episode (:meth:`cgp_gpytorch.data.Demonstrations.
split`, ``validation`` of the episodes held out, drawn with the search ``seed``). Trial ``i``
draws its configuration from ``numpy.random.default_rng([seed, i])`` (:func:`sample_configs`), so
the same search seed gives the same trials whichever runner executes them, and trial ``i`` is
the same in a search of 8 or of 16 trials. A trial builds ``model(train.states, train.actions,
seed=s, **model_options)`` with its own seed ``s = trial_seed(seed, i)``, trains it with
``cg.fit(model, seed=s, **fit_options)`` on ``threads`` torch threads, and after every round
(fit's ``callback(model, history)``) reports the held-out mean log-likelihood

.. math::

    \\ell_{\\text{val}} = \\frac{1}{N_{\\text{val}}} \\sum_{n} \\log p(a_n \\mid s_n)

of the validation episodes' pairs (``model.predict(states).log_prob(actions)``). The trial's
score is :math:`\\ell_{\\text{val}}` of the trained model; with ``env`` the policy is also rolled
out ``episodes`` times (:func:`cgp_gpytorch_tasks.cloning.rollouts`) and ``metric="return"`` ranks the trials
by mean return instead.

**Early stopping.** With Ray, Tune's :class:`~ray.tune.schedulers.ASHAScheduler` on the per-round
:math:`\\ell_{\\text{val}}` (``grace`` rounds before a first decision, reduction factor 2).
Sequentially, the median stopping rule: from round ``grace`` on, a trial stops when its
:math:`\\ell_{\\text{val}}` is below the median of the earlier trials' at the same round (once at
least ``min_trials`` earlier trials reached it). A stopped trial has status ``"stopped"`` and no
policy.

**Resuming.** Every trial trains with ``cg.fit(checkpoint=OUT/trials/<i>/checkpoint.pt,
resume=True)`` and writes ``OUT/trials/<i>/result.json`` when it ends, so running the same search
again with the same ``out`` keeps the finished trials and continues the others from their last
round; with Ray the experiment is also reopened with ``Tuner.restore`` (``OUT/ray``). A different
search (space, seed, data, trials) in a used ``out`` is refused.

**Outputs** under ``out``: ``policy.pt`` (the best trial's :class:`cgp_gpytorch.Policy`),
``trials.csv`` and ``trials.json`` (one row per trial: index, seed, options, status, rounds,
score, return, seconds), ``trials.png`` (every trial's per-round :math:`\\ell_{\\text{val}}` and
final scores) and ``search.json`` (the settings).

**Ray.** ``ray`` is ``None`` (sequential, in this process), ``"local"`` (a new cluster on this
machine), ``"auto"`` or ``"ray://host:10001"`` (an existing cluster); every trial declares
``threads`` CPUs. :mod:`ray` is imported only when ``ray`` is given; if it is not installed the
same trials run sequentially and a message says how to get it
(``pip install "cgp-gpytorch[ray]"``).

The space
---------

A YAML (or JSON) mapping with up to two sections, ``model`` (constructor keyword arguments, e.g.
``num_modes``, ``hidden_dims``, ``rtol``, ``mixing``) and ``fit`` (:func:`cgp_gpytorch.fit`'s,
e.g. ``lr``, ``rounds``, ``m_steps``). Each entry is one of:

* a scalar or a mapping of other keys: fixed, every trial gets it;
* a list: a uniform choice among its items (``num_modes: [1, 2, 3, auto]``,
  ``hidden_dims: [[32, 32], [64, 64, 64]]``);
* ``{loguniform: [low, high]}``: log-uniform on [low, high] (both > 0);
* ``{uniform: [low, high]}``: uniform on [low, high];
* ``{randint: [low, high]}``: an integer in [low, high], both included.

::

    model:
      num_modes: [1, 2, 3, auto]
      hidden_dims: [[16, 16], [32, 32], [32, 32, 32]]
      rtol: {loguniform: [1.0e-4, 1.0e-2]}
      mixing: [constant, state]
    fit:
      lr: {loguniform: [1.0e-3, 3.0e-2]}
      rounds: 4

Numbers written like ``1e-3`` (which YAML reads as a string) are read as numbers.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from collections.abc import Mapping

import numpy as np
import torch

import cgp_gpytorch as cg

__all__ = ["tune", "load_space", "sample_configs", "trial_seed", "run_trial", "RAY_HINT",
           "METRICS"]

RAY_HINT = 'Ray is not installed; install it with: pip install "cgp-gpytorch[ray]"'
METRICS = ("log_prob", "return")
_SECTIONS = ("model", "fit")
_DISTRIBUTIONS = ("loguniform", "uniform", "randint")
_RESULT = "result.json"
_ROUNDS = "rounds.jsonl"


class _Stop(Exception):
    """Raised from fit's callback when the median stopping rule ends a trial."""


# ------------------------------------------------------------------------------ the space
def _number(text, where: str):
    if isinstance(text, bool) or not isinstance(text, (int, float, str)):
        raise ValueError(f"`space`: {where} must be a number, got {text!r}.")
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"`space`: {where} must be a number, got {text!r}.") from None


def _check_entry(section: str, key: str, value):
    where = f"{section}.{key}"
    if isinstance(value, list):
        if not value:
            raise ValueError(f"`space`: {where} is an empty choice list.")
        return {"choice": value}
    if isinstance(value, Mapping) and len(value) == 1 and next(iter(value)) in _DISTRIBUTIONS:
        kind, bounds = next(iter(value.items()))
        if not isinstance(bounds, (list, tuple)) or len(bounds) != 2:
            raise ValueError(f"`space`: {where}: {kind} needs [low, high], got {bounds!r}.")
        low, high = (_number(b, f"{where}'s {kind} bound") for b in bounds)
        if not low <= high:
            raise ValueError(f"`space`: {where}: {kind} needs low <= high, got {bounds!r}.")
        if kind == "loguniform" and low <= 0:
            raise ValueError(f"`space`: {where}: loguniform needs low > 0, got {bounds!r}.")
        if kind == "randint" and (low != int(low) or high != int(high)):
            raise ValueError(f"`space`: {where}: randint needs integer bounds, got {bounds!r}.")
        return {kind: [low, high]}
    return {"fixed": value}


def load_space(space) -> dict:
    """The search space from a YAML/JSON file path or a mapping (format: the module docstring),
    normalised to ``{"model": {key: {kind: ...}}, "fit": {...}}`` with kind one of ``choice``,
    ``fixed``, ``loguniform``, ``uniform``, ``randint``.

    :raises ValueError: an unknown section, an empty choice list or bad range bounds.
    :raises TypeError: ``space`` is neither a path nor a mapping.
    """
    if isinstance(space, (str, os.PathLike)):
        path = os.fspath(space)
        if not os.path.isfile(path):
            raise ValueError(f"`space`: no file {path!r}.")
        with open(path) as f:
            text = f.read()
        if path.endswith(".json"):
            space = json.loads(text)
        else:
            import yaml

            space = yaml.safe_load(text) or {}
    if not isinstance(space, Mapping):
        raise TypeError(f"`space` must be a YAML/JSON file or a mapping, got {type(space).__name__}.")
    unknown = [k for k in space if k not in _SECTIONS]
    if unknown:
        raise ValueError(f"`space` has unknown sections {unknown}; use {list(_SECTIONS)}.")
    out = {}
    for section in _SECTIONS:
        entries = space.get(section) or {}
        if not isinstance(entries, Mapping):
            raise ValueError(f"`space`: {section} must be a mapping of options, got {entries!r}.")
        out[section] = {str(k): _check_entry(section, str(k), v) for k, v in entries.items()}
    return out


def _draw(rng: np.random.Generator, entry: dict):
    kind, arg = next(iter(entry.items()))
    if kind == "fixed":
        return arg
    if kind == "choice":
        return arg[int(rng.integers(len(arg)))]
    low, high = arg
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(low), math.log(high))))
    if kind == "uniform":
        return float(rng.uniform(low, high))
    return int(rng.integers(int(low), int(high) + 1))  # randint


def trial_seed(seed: int, index: int) -> int:
    """Trial ``index``'s seed (model, training, policy): a 31-bit integer drawn by
    ``numpy.random.SeedSequence([seed, index])``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0]) & 0x7FFFFFFF


def sample_configs(space, trials: int, seed: int = 0) -> list[dict]:
    """The ``trials`` configurations of a search: trial i's ``{"model": {...}, "fit": {...}}``
    drawn from ``numpy.random.default_rng([seed, i])`` over the space's keys in sorted order.

    :raises ValueError: ``trials`` is not an integer >= 1.
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"`trials` must be an integer >= 1, got {trials!r}.")
    space = load_space(space) if not _is_loaded(space) else space
    configs = []
    for i in range(trials):
        rng = np.random.default_rng([int(seed), i])
        configs.append({section: {key: _draw(rng, space[section][key])
                                  for key in sorted(space[section])} for section in _SECTIONS})
    return configs


def _is_loaded(space) -> bool:
    return (isinstance(space, Mapping) and set(space) == set(_SECTIONS)
            and all(isinstance(e, Mapping) and len(e) == 1 and next(iter(e)) in
                    ("fixed", "choice", *_DISTRIBUTIONS)
                    for s in _SECTIONS for e in space[s].values()))


def _model_options(options: dict) -> dict:
    """YAML lists -> tuples where the model wants a sequence (``hidden_dims``)."""
    out = dict(options)
    if isinstance(out.get("hidden_dims"), list):
        out["hidden_dims"] = tuple(int(h) for h in out["hidden_dims"])
    return out


# ------------------------------------------------------------------------------ one trial
def _mean_log_prob(model, states, actions) -> float:
    with torch.no_grad():
        return float(model.predict(states).log_prob(actions).mean())


def _read_rounds(path: str) -> list[float]:
    """The per-round scores of ``rounds.jsonl`` (a round written twice, by a resumed run, once)."""
    if not os.path.exists(path):
        return []
    scores: dict[int, float] = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                rec = json.loads(line)
                scores[int(rec["round"])] = float(rec["val_log_prob"])
    return [scores[r] for r in sorted(scores)]


def run_trial(context: dict, index: int, report=None) -> dict:
    """Train and score trial ``index`` of the search described by ``context`` (built by
    :func:`tune`), writing ``context["out"]/trials/<index>/``.

    :param report: called as ``report(round, val_log_prob)`` after every round (Ray Tune's
        ``tune.report``, or the median stopping rule); raising :class:`_Stop` ends the trial.
    :returns: the trial's row (see the module docstring); a finished trial's stored row when it
        has one.
    """
    folder = os.path.join(context["out"], "trials", str(index))
    os.makedirs(folder, exist_ok=True)
    result_path = os.path.join(folder, _RESULT)
    if os.path.exists(result_path):
        with open(result_path) as f:
            return json.load(f)
    config = context["configs"][index]
    seed = trial_seed(context["seed"], index)
    before = torch.get_num_threads()
    torch.set_num_threads(context["threads"])
    torch.manual_seed(seed)
    rounds_path = os.path.join(folder, _ROUNDS)
    train, val = context["train"], context["validation"]
    row = {"trial": index, "seed": seed, "model": context["model"],
           "model_options": config["model"], "fit_options": config["fit"]}
    start = time.perf_counter()
    try:
        from .cloning import MODELS

        net = MODELS[context["model"]](train.states, train.actions, seed=seed,
                                       **_model_options(config["model"]))

        def callback(model, history):
            score = _mean_log_prob(model, val.states, val.actions)
            r = len(history.round_objective) or len(_read_rounds(rounds_path)) + 1
            with open(rounds_path, "a") as f:
                f.write(json.dumps({"round": r, "val_log_prob": score}) + "\n")
            if report is not None:
                report(r, score)

        try:
            cg.fit(net, checkpoint=os.path.join(folder, "checkpoint.pt"), resume=True,
                   progress=False, callback=callback, seed=seed, **config["fit"])
            status = "finished"
        except _Stop:
            status = "stopped"
        except (ValueError, TypeError) as err:  # an option the model refuses
            status, row["error"] = "error", f"{type(err).__name__}: {err}"
        except cg.FittingError as err:  # training could not continue (solver trouble)
            status, row["error"] = "error", f"{type(err).__name__}: {err}"
        row["status"] = status
        row["val_log_prob_per_round"] = _read_rounds(rounds_path)
        row["rounds"] = len(row["val_log_prob_per_round"])
        if status == "finished":
            row["val_log_prob"] = _mean_log_prob(net, val.states, val.actions)
            policy = net.as_policy(selection="sample", observation=train.observation,
                                   action_space=context.get("action_space"), seed=seed,
                                   info={"source": train.source, "model": context["model"]})
            row["policy_file"] = os.path.join(folder, "policy.pt")
            policy.save(row["policy_file"])
            if context.get("env") is not None:
                row["mean_return"] = _rollout_return(policy, context)
    finally:
        torch.set_num_threads(before)
    row["seconds"] = time.perf_counter() - start
    with open(result_path, "w") as f:
        json.dump(row, f, indent=2, default=str)
    return row


def _rollout_return(policy, context) -> float:
    from .cloning import make_environment, rollouts

    env = context["env"]
    env_id = None if env is True else env
    result = rollouts(policy, lambda: make_environment(policy, env_id), context["episodes"],
                      seed=context["seed"])
    return float(np.mean(result["returns"]))


# ------------------------------------------------------------------------------ the runners
class _MedianStopping:
    """The median stopping rule of the sequential runner (see the module docstring)."""

    def __init__(self, grace: int, min_trials: int):
        self.grace, self.min_trials = grace, min_trials
        self.curves: list[list[float]] = []

    def __call__(self, round_: int, score: float) -> None:
        if round_ < self.grace:
            return
        earlier = [c[round_ - 1] for c in self.curves if len(c) >= round_]
        if len(earlier) >= self.min_trials and score < float(np.median(earlier)):
            raise _Stop


def _run_sequential(context: dict) -> list[dict]:
    rule = _MedianStopping(context["grace"], context["min_trials"])
    rows = []
    for index in range(len(context["configs"])):
        row = run_trial(context, index, report=rule)
        rule.curves.append(list(row.get("val_log_prob_per_round", [])))
        rows.append(row)
        if context["progress"]:
            _print_row(row)
    return rows


def _ray_trainable(config, context):
    """Ray Tune's function trainable: trial ``config["trial"]``, reporting every round."""
    from ray import tune as ray_tune

    def report(round_, score):
        ray_tune.report({"round": round_, "val_log_prob": score})

    row = run_trial(context, int(config["trial"]), report=report)
    if "val_log_prob" in row:  # the trained model's score, one round after the last
        ray_tune.report({"round": row["rounds"] + 1, "val_log_prob": row["val_log_prob"]})


def _import_ray():
    import ray
    from ray import tune as ray_tune

    return ray, ray_tune


def _run_ray(context: dict, address: str) -> list[dict]:
    ray, ray_tune = _import_ray()
    from ray.tune.schedulers import ASHAScheduler

    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, include_dashboard=False,
                 log_to_driver=False)
    max_t = max(1, max(_rounds_of(c, context["model"]) for c in context["configs"]))
    scheduler = ASHAScheduler(time_attr="round", metric="val_log_prob", mode="max",
                              max_t=max_t + 1, grace_period=context["grace"],
                              reduction_factor=2)
    trainable = ray_tune.with_resources(
        ray_tune.with_parameters(_ray_trainable, context=context), {"cpu": context["threads"]})
    storage = os.path.abspath(os.path.join(context["out"], "ray"))
    path = os.path.join(storage, "search")
    if ray_tune.Tuner.can_restore(path):
        tuner = ray_tune.Tuner.restore(path, trainable=trainable, resume_errored=True)
    else:
        tuner = ray_tune.Tuner(
            trainable, param_space={"trial": ray_tune.grid_search(list(range(len(context["configs"]))))},
            tune_config=ray_tune.TuneConfig(scheduler=scheduler, reuse_actors=True),
            run_config=ray_tune.RunConfig(name="search", storage_path=storage,
                                          verbose=1 if context["progress"] else 0))
    tuner.fit()
    rows = []
    for index in range(len(context["configs"])):
        row = _stored_row(context, index)
        rows.append(row)
        if context["progress"]:
            _print_row(row)
    return rows


def _rounds_of(config: dict, model: str) -> int:
    from .cloning import MODELS

    fit = config["fit"]
    if "rounds" in fit:
        return int(fit["rounds"])
    net_class = MODELS[model]
    defaults = getattr(net_class, "fit_defaults", None) or {}
    return int(defaults.get("rounds", defaults.get("steps", 1) // max(1, defaults.get("decay_every", 1))))


def _stored_row(context: dict, index: int) -> dict:
    """A trial's row from its folder: ``result.json``, or (a trial Tune's scheduler ended while
    it trained) its per-round scores with status ``"stopped"``."""
    folder = os.path.join(context["out"], "trials", str(index))
    if os.path.exists(os.path.join(folder, _RESULT)):
        with open(os.path.join(folder, _RESULT)) as f:
            return json.load(f)
    config = context["configs"][index]
    curve = _read_rounds(os.path.join(folder, _ROUNDS))
    row = {"trial": index, "seed": trial_seed(context["seed"], index), "model": context["model"],
           "model_options": config["model"], "fit_options": config["fit"], "status": "stopped",
           "val_log_prob_per_round": curve, "rounds": len(curve)}
    with open(os.path.join(folder, _RESULT), "w") as f:
        json.dump(row, f, indent=2, default=str)
    return row


def _print_row(row: dict) -> None:
    score = row.get("val_log_prob")
    text = "-" if score is None else f"{score:.3f}"
    print(f"  trial {row['trial']:3d} {row['status']:8s} rounds {row.get('rounds', 0):3d} "
          f"held-out log-lik {text:>8s}  {json.dumps(row['model_options'])} "
          f"{json.dumps(row['fit_options'])}", flush=True)


# ------------------------------------------------------------------------------ the search
def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {value!r}.")
    return value


def tune(dataset, *, space, trials: int = 16, model: str = "CGPFlow", out: str,
         ray: str | None = None, seed: int = 0, validation: float = 0.2,
         observation=None, action=None, metric: str = "log_prob", env=None,
         episodes: int = 10, grace: int = 1, min_trials: int = 3, threads: int = 1,
         progress: bool = True) -> dict:
    """Search ``space`` for the options of ``model`` that score best on held-out episodes.

    :param dataset: a local Minari dataset id or folder, or a
        :class:`cgp_gpytorch.data.Demonstrations`.
    :param space: a YAML/JSON file or a mapping (format: the module docstring).
    :param trials: the number of configurations drawn.
    :param model: a name of :data:`cgp_gpytorch_tasks.cloning.MODELS`.
    :param out: output folder (see the module docstring); an existing search there continues.
    :param ray: ``None`` (sequential in this process), ``"local"``, ``"auto"`` or a
        ``"ray://host:port"`` address. Without Ray installed the search runs sequentially.
    :param seed: the search seed: the split, the trial configurations and each trial's seed.
    :param validation: the fraction of the episodes held out for scoring.
    :param observation, action: the selections of :func:`cgp_gpytorch.data.from_minari`.
    :param metric: ``"log_prob"`` (held-out mean log-likelihood) or ``"return"`` (mean rollout
        return; needs ``env``) ranks the finished trials.
    :param env: ``None`` (no rollouts), ``True`` (the dataset's environment) or a Gymnasium id;
        every finished trial's policy is rolled out ``episodes`` times, episode k reset with
        seed ``seed + k``.
    :param grace: rounds before a trial may be stopped early.
    :param min_trials: the sequential median rule's number of earlier trials needed.
    :param threads: torch threads (and CPUs declared to Ray) per trial.
    :returns: the report written to ``out/search.json``: the settings, ``trials`` (the rows),
        ``best`` (the best row) and ``runner`` (``"ray"`` or ``"sequential"``).
    :raises ValueError: a bad argument, or ``out`` holding another search.
    """
    from .cloning import MODELS

    if model not in MODELS:
        raise ValueError(f"`model` must be one of {sorted(MODELS)}, got {model!r}.")
    if not isinstance(out, (str, os.PathLike)) or not str(out):
        raise ValueError(f"`out` must be a folder path, got {out!r}.")
    if metric not in METRICS:
        raise ValueError(f"`metric` must be one of {METRICS}, got {metric!r}.")
    if metric == "return" and env is None:
        raise ValueError('`metric="return"` needs `env` (True or a Gymnasium id).')
    if ray is not None and (not isinstance(ray, str) or not ray):
        raise ValueError(f"`ray` must be None or a cluster address ('local', 'auto', "
                         f"'ray://host:10001'), got {ray!r}.")
    trials = _check_int("trials", trials, 1)
    episodes = _check_int("episodes", episodes, 1)
    grace = _check_int("grace", grace, 1)
    min_trials = _check_int("min_trials", min_trials, 1)
    threads = _check_int("threads", threads, 1)
    space = load_space(space)
    configs = sample_configs(space, trials, seed)
    if isinstance(dataset, cg.data.Demonstrations):
        demos, action_space = dataset, None
    else:
        ds = cg.data.load_minari(dataset)
        demos = cg.data.from_minari(ds, observation=observation, action=action)
        action_space = (ds.action_space if demos.action.is_identity
                        and hasattr(ds.action_space, "low") else None)
    train, val = demos.split(validation, seed=seed)
    out = os.fspath(out)
    os.makedirs(out, exist_ok=True)
    settings = {"model": model, "space": space, "trials": trials, "seed": seed,
                "validation": validation, "metric": metric,
                "env": env, "episodes": episodes, "grace": grace, "min_trials": min_trials,
                "threads": threads, "source": _jsonable(demos.source), "pairs": len(demos),
                "validation_episodes": val.episodes}
    _check_same_search(out, settings)
    context = {"out": os.path.abspath(out), "configs": configs, "seed": seed, "model": model,
               "train": train, "validation": val, "threads": threads, "env": env,
               "episodes": episodes, "grace": grace, "min_trials": min_trials,
               "action_space": action_space, "progress": progress}
    runner = "sequential"
    start = time.perf_counter()
    if ray is not None:
        try:
            _import_ray()
        except ImportError:
            print(f"{RAY_HINT}; running the {trials} trials sequentially.", flush=True)
        else:
            runner = "ray"
    rows = _run_ray(context, ray) if runner == "ray" else _run_sequential(context)
    wall = time.perf_counter() - start
    key = "val_log_prob" if metric == "log_prob" else "mean_return"
    finished = [r for r in rows if r["status"] == "finished" and r.get(key) is not None
                and math.isfinite(r[key])]
    best = max(finished, key=lambda r: r[key]) if finished else None
    if best is not None:
        shutil.copyfile(best["policy_file"], os.path.join(out, "policy.pt"))
    report = {**settings, "runner": runner, "ray": ray, "wall_seconds": wall, "trials": rows,
              "best": best, "policy_file": os.path.join(out, "policy.pt") if best else None}
    _write_table(out, rows)
    report["figure"] = plot_trials(rows, os.path.join(out, "trials.png"), best=best)
    with open(os.path.join(out, "search.json"), "w") as f:
        json.dump(_jsonable(report), f, indent=2, default=str)
    return report


def _jsonable(value):
    from .cloning import _jsonable as cloning_jsonable

    return json.loads(json.dumps(cloning_jsonable(value), default=str))


def _check_same_search(out: str, settings: dict) -> None:
    path = os.path.join(out, "settings.json")
    mine = _jsonable(settings)
    if os.path.exists(path):
        with open(path) as f:
            theirs = json.load(f)
        if theirs != mine:
            changed = sorted(k for k in set(theirs) | set(mine) if theirs.get(k) != mine.get(k))
            raise ValueError(f"`out` {out!r} holds another search (different {changed}); "
                             "choose another folder or repeat its settings to continue it.")
    else:
        with open(path, "w") as f:
            json.dump(mine, f, indent=2)


_COLUMNS = ("trial", "status", "rounds", "val_log_prob", "mean_return", "seconds", "seed")


def _write_table(out: str, rows: list[dict]) -> None:
    keys = sorted({f"{s}.{k}" for r in rows for s in _SECTIONS
                   for k in r[f"{s}_options"]})
    with open(os.path.join(out, "trials.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*_COLUMNS, *keys])
        for r in rows:
            options = {f"{s}.{k}": v for s in _SECTIONS for k, v in r[f"{s}_options"].items()}
            writer.writerow([r.get(c, "") for c in _COLUMNS]
                            + [json.dumps(options[k]) if k in options else "" for k in keys])
    with open(os.path.join(out, "trials.json"), "w") as f:
        json.dump(_jsonable(rows), f, indent=2)


def plot_trials(rows: list[dict], path: str, best: dict | None = None) -> str:
    """Every trial's held-out mean log-likelihood per round (stopped trials dashed, the best
    bold) and the finished trials' final scores; written to ``path``."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax, bx = fig.subplots(1, 2)
    for r in rows:
        curve = r.get("val_log_prob_per_round") or []
        if not curve:
            continue
        is_best = best is not None and r["trial"] == best["trial"]
        ax.plot(range(1, len(curve) + 1), curve, "--" if r["status"] != "finished" else "-",
                lw=2.5 if is_best else 1.0, alpha=1.0 if is_best else 0.7,
                label=f"trial {r['trial']} (best)" if is_best else None)
    ax.set(xlabel="round", ylabel="held-out mean log-likelihood",
           title="per round (dashed: stopped early)")
    if best is not None:
        ax.legend(loc="lower right")
    done = [r for r in rows if r.get("val_log_prob") is not None]
    colors = ["tab:red" if best is not None and r["trial"] == best["trial"] else "tab:blue"
              for r in done]
    bx.bar([str(r["trial"]) for r in done], [r["val_log_prob"] for r in done], color=colors)
    bx.set(xlabel="trial", ylabel="held-out mean log-likelihood", title="finished trials")
    fig.savefig(path, dpi=110)
    return path
