"""Reproduce the paper's object-swiping study (section 5.2: Figs. 8-10, Table 2).

``reproduce("quick" | "paper" | "tiny", out=DIR)``; the CLI: ``cgp-flows reproduce object-swiping``.

**The grid.**  CGP-Flow with M in ``modes`` and NGGP, each with dopri5 at ``rtol = atol`` in
``tolerances`` and a cCNF of ``depth`` hidden layers x 8 units, Swish (SiLU), for every depth in
``depths``; ``trainings`` independent trainings per configuration ("cell").  Every training is one
job of :func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs` (local processes by default, one torch thread
each, or an existing Ray cluster); a job's result depends only on its own seed, so the runners
give the same numbers.

**Data.**  The task's :func:`~cgp_gpytorch_tasks.object_swiping.make_dataset`: 50 expert episodes = 250
(state, action) pairs (seed ``data_seed``), shared by every training; or the pairs of a Minari
dataset (``demonstrations=``).

**Condition h.**  The paper's task-designed extractor — which objects remain on the table — as
:class:`~cgp_gpytorch_tasks.object_swiping.condition.RemainingObjectsCondition`.  The default encoding is
``"mask"`` (five 0/1 flags): it carries exactly the information of the paper's integer 1..31 (the
two are in bijection), but an 8-unit network reads each object's presence directly instead of
having to decode five bits out of one scalar (``"index"``), and it needs 5 inputs where
``"one_hot"`` needs 31, most of them rare in 250 pairs.  ``encoding=`` selects the others.

**Seeds.**  Training ``r`` of every cell uses seed ``seed + r`` (model initialisation and
training); its evaluation draws actions with ``torch.manual_seed(EVAL_SEED_OFFSET + seed + r)``:
a paired design — configurations are compared on common random numbers.

**Score.**  Each trained policy is executed for ``episodes`` episodes of the Gymnasium
environment (five steps from the fixed initial layout), actions *sampled* from the policy (clipped
to the action box by the environment); a training's score is the mean number of objects swiped
(0-5).  An action the policy fails to sample (a flow's sampling solve that meets non-finite
dynamics at the drawn latent: a trajectory that blows up) is a step that swipes nothing, counted
in ``failed_actions``.  A cell reports the mean and spread (std, sem) of the scores over its
trainings, the training NFE (forward and backward, totals over the training and per optimiser
step) and the training time of model construction + ``cg.fit`` in its worker process, both as
wall time (``train_seconds``) and as the process's CPU time (``train_cpu_seconds``: the wall time
it would take on an idle core, since each training uses one thread; it does not count the waiting
when workers share cores, so Table 2 reports it).

**Schedules.**  Section 5.2 does not state the object-swiping training schedule, so the paper
preset uses the one of section 5.1.3 (ball-shooting): CGP-Flow 10 EM rounds x 500 Adam M-steps at
lr 2e-3 decayed by 10 % per round; NGGP 5000 Adam steps at lr 2e-3 decayed by 10 % every 500
steps (equal numbers of gradient steps).  Initial hyperparameters are the paper's (section 5.2.3):
θ = 1.0 for every kernel, σ = 0.1 for the CGP-Flows; the number of inducing points (not stated)
is the library default, min(N, 50) = 50.  The number of evaluation episodes is not stated either:
100 per training (paper preset).

**Long runs.**  Every training checkpoints its run under ``out/checkpoints/`` and its result row
is appended to ``out/cells.jsonl`` when it finishes; ``reproduce(..., resume=True)`` keeps the
finished rows, continues interrupted trainings from their checkpoints and may grow the grid
(e.g. ``trainings=1`` first, ``trainings=10`` later). The paper grid's record is kept in the
repository, ``docs/results/runs/object_swiping_paper/cells.jsonl`` (the ``out`` of its command in
``docs/results/object_swiping.md``): a fresh clone resumes it, re-running only the trainings
that were in flight.

**Presets.**

* ``paper`` — M = 2..5 and NGGP, tolerances 1e-2..1e-6, depths 3 and 5, 10 trainings: 50
  configurations, 500 trainings of 5000 gradient steps, which may run in parts (``resume``).
  What the grid costs on a CPU is measured in ``docs/results/object_swiping.md``.
* ``quick`` — M in {2, 3}, tolerances {1e-2, 1e-4}, depth 3, one training per configuration,
  4 EM rounds x 75 M-steps at lr 1e-2 (NGGP: 300 steps at lr 1e-2, x 0.9 every 75), 50
  evaluation episodes: 6 trainings, minutes on a CPU.
* ``tiny`` — for the tests: seconds, not a result.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

import cgp_gpytorch as cg

from ..evaluation import (
    ModelSpec,
    check_gate_lr_ratio,
    provenance,
    train_policy,
    training_provenance,
)
from ..evaluation.parallel import CONTEXTS, ray_handle, run_jobs
from ..evaluation.sampling import sample_actions_or_nan, samples_at_state
from .condition import ENCODINGS, RemainingObjectsCondition
from .dataset import dataset_settings, make_dataset, save_dataset
from .env import STEPS_PER_EPISODE, ObjectSwipingEnv
from .simulate import INITIAL_POSITIONS_CM
from .summary import (
    PAPER_TABLE2,
    compare_with_nggp,
    find_config,
    format_comparisons,
    format_summary,
    format_table2,
    paper_seconds,
    remaining_estimate,
    summarise,
    table2,
    time_spent,
    training_cost_model,
)

__all__ = [
    "StudyPreset",
    "PRESETS",
    "Cell",
    "reproduce",
    "cell_spec",
    "build_cells",
    "run_cell",
    "read_cells",
    "checkpoint_name",
    "evaluate_policy",
    "four_objects_state",
    "summarise",
    "table2",
    "format_summary",
    "format_table2",
    "plot_study",
    "compare_with_nggp",
    "format_comparisons",
    "remaining_estimate",
    "time_spent",
    "training_cost_model",
    "paper_seconds",
    "PAPER_TABLE2",
    "run_from_args",
]

EVAL_SEED_OFFSET = 10_000
#: Seconds between a training's checkpoints within one EM round (and after every round).
CHECKPOINT_EVERY = 600.0
#: The settings that say which trainings a study has, not what one of them does: a study can
#: grow along them (``resume=True`` with more modes, tolerances, depths or trainings).
GRID_SETTINGS = ("modes", "tolerances", "depths", "trainings", "include_nggp")

#: Training settings added after grids had started, with the value those grids ran with: a
#: ``cells.jsonl`` header leaves them out at that value, so the earlier grids still resume.
SETTINGS_ADDED = {"mixing": "constant", "gate_lr_ratio": 0.1}


@dataclass(frozen=True)
class StudyPreset:
    """The settings of one study (see the module docstring)."""

    modes: tuple[int, ...]
    tolerances: tuple[float, ...]
    depths: tuple[int, ...]
    trainings: int
    episodes: int
    cgp_fit: dict
    nggp_fit: dict
    width: int = 8
    activation: str = "silu"
    demonstrations: int = 50
    lengthscale: float = 1.0
    noise_std: float = 0.1
    num_inducing: int | None = None
    include_nggp: bool = True
    fig_samples: int = 100
    mixing: str = "constant"  # the CGP-Flows' mixing weights Π: the paper's "constant", or "state"
    gate_lr_ratio: float = 0.1  # with mixing "state": the gate's learning rate / the base's
    note: str = ""


PRESETS: dict[str, StudyPreset] = {
    "paper": StudyPreset(
        modes=(2, 3, 4, 5), tolerances=(1e-2, 1e-3, 1e-4, 1e-5, 1e-6), depths=(3, 5),
        trainings=10, episodes=100,
        cgp_fit={k: cg.presets.PAPER_EM_SCHEDULE[k] for k in ("rounds", "m_steps", "lr", "lr_decay")},
        nggp_fit=dict(cg.presets.PAPER_NGGP_SCHEDULE),
        note="paper section 5.2; schedule of section 5.1.3 (5.2 states none)",
    ),
    "quick": StudyPreset(
        modes=(2, 3), tolerances=(1e-2, 1e-4), depths=(3,), trainings=1, episodes=50,
        cgp_fit={"rounds": 4, "m_steps": 75, "lr": 1e-2, "lr_decay": 0.9},
        nggp_fit={"steps": 300, "lr": 1e-2, "lr_decay": 0.9, "decay_every": 75},
        note="minutes on a 2-core CPU; short schedules, not the paper's numbers",
    ),
    "tiny": StudyPreset(
        modes=(2,), tolerances=(1e-2,), depths=(3,), trainings=1, episodes=2,
        cgp_fit={"rounds": 1, "m_steps": 2, "lr": 1e-2},
        nggp_fit={"steps": 2, "lr": 1e-2, "decay_every": 2},
        demonstrations=4, num_inducing=10, fig_samples=10,
        note="for the tests: seconds, not a result",
    ),
}


def four_objects_state() -> np.ndarray:
    """The state of Fig. 10: the initial layout with object 0 swiped off (``[10]`` cm)."""
    s = np.array(INITIAL_POSITIONS_CM, dtype=np.float64).reshape(-1)
    s[0:2] = 0.0
    return s


# ---------------------------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    """One training of the grid: everything a worker needs (picklable)."""

    model: str  # "CGP-Flow" or "NGGP"
    num_modes: int | None  # M; None for NGGP
    tol: float
    depth: int
    training: int
    seed: int
    spec: ModelSpec
    encoding: str
    states: np.ndarray = field(repr=False)
    actions: np.ndarray = field(repr=False)
    episodes: int = 50
    fig_state: np.ndarray | None = field(default=None, repr=False)
    fig_samples: int = 0
    checkpoint: str | None = None  # cg.fit's checkpoint file of this training
    resume: bool = False  # continue the run stored there

    @property
    def key(self) -> tuple:
        """The configuration this training belongs to: ``(model, M, depth, tol)``."""
        return (self.model, self.num_modes, self.depth, self.tol)

    @property
    def label(self) -> str:
        m = "NGGP" if self.model == "NGGP" else f"CGP-Flow M={self.num_modes}"
        return f"{m}, depth {self.depth}, tol {self.tol:g}, training {self.training}"


def cell_spec(model: str, num_modes: int | None, tol: float, depth: int,
              preset: StudyPreset) -> ModelSpec:
    """The :class:`~cgp_gpytorch_tasks.evaluation.ModelSpec` of one configuration of the grid: ``model``
    ``"CGP-Flow"`` (with ``num_modes``) or ``"NGGP"``, the flow's ``depth`` layers of
    ``preset.width`` units, dopri5 at ``rtol = atol = tol``, ``preset``'s schedule (the
    condition extractor is added per training, see :func:`run_cell`)."""
    flow = {"hidden_dims": (preset.width,) * depth, "activation": preset.activation,
            "rtol": tol, "atol": tol, "lengthscale": preset.lengthscale}
    if model == "NGGP":
        return ModelSpec("NGGP", "NGGP", flow, dict(preset.nggp_fit))
    kwargs = {**flow, "num_modes": num_modes, "noise_std": preset.noise_std}
    if preset.mixing != "constant":
        kwargs.update(mixing=preset.mixing, gate_lr_ratio=preset.gate_lr_ratio)
    if preset.num_inducing is not None:
        kwargs["num_inducing"] = preset.num_inducing
    return ModelSpec(f"CGP-Flow (M={num_modes})", "CGP-Flow", kwargs, dict(preset.cgp_fit))


def build_cells(preset: StudyPreset, states, actions, *, encoding: str = "mask", seed: int = 0) -> list[Cell]:
    """All trainings of ``preset`` (tightest tolerance and deepest flow first: the long jobs
    start early, which balances the workers)."""
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    fig_state = four_objects_state() if preset.fig_samples else None
    configs = [("CGP-Flow", m) for m in preset.modes]
    if preset.include_nggp:
        configs.append(("NGGP", None))
    cells = []
    for tol in sorted(preset.tolerances):
        for depth in sorted(preset.depths, reverse=True):
            for model, m in configs:
                spec = cell_spec(model, m, tol, depth, preset)
                for r in range(preset.trainings):
                    cells.append(Cell(model, m, float(tol), int(depth), r, seed + r, spec, encoding,
                                      states, actions, preset.episodes, fig_state, preset.fig_samples))
    return cells


def evaluate_policy(model, episodes: int, seed: int, *, details: bool = False):
    """Scores ``[episodes]`` (objects swiped, 0-5) of ``episodes`` episodes of the environment
    with actions sampled from ``model``.

    The episodes run in lock-step, so each step samples the actions of all episodes in one
    ``model.predict(states).sample()``; the samples come from ``torch.manual_seed(seed)`` (the
    caller's global RNG state is restored afterwards).  An action the policy fails to produce
    (its sampling solve fails at the drawn latent, or the sample is not finite: see
    :func:`~cgp_gpytorch_tasks.evaluation.sampling.sample_actions_or_nan`) is a step that swipes nothing: that
    episode's table stays as it was, the others go on.

    :param details: return a dict instead: ``scores [episodes]``, ``step_rewards
        [episodes, STEPS_PER_EPISODE]`` (objects swiped at each step) and ``failed [episodes]``
        (the number of actions of each episode the policy failed to sample).
    """
    envs = [ObjectSwipingEnv() for _ in range(episodes)]
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    rewards = np.zeros((episodes, STEPS_PER_EPISODE))
    failed = np.zeros(episodes, dtype=np.int64)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for step in range(STEPS_PER_EPISODE):
            x = torch.as_tensor(obs, dtype=model.dtype, device=model.device)
            act, no_action = sample_actions_or_nan(model, x)
            failed += no_action
            for i, env in enumerate(envs):
                if not no_action[i]:
                    obs[i], rewards[i, step], _, _, _ = env.step(act[i])
    scores = rewards.sum(axis=1)
    return {"scores": scores, "step_rewards": rewards, "failed": failed} if details else scores


def _figure_actions(model, state: np.ndarray, samples: int, seed: int) -> list[list[float]]:
    """``samples`` actions sampled at ``state`` (Fig. 10), less any the policy failed to sample."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return samples_at_state(model, state, samples).tolist()


def run_cell(cell: Cell) -> dict:
    """Train one policy of the grid, execute it and measure it (the job of the parallel runner).

    :returns: a JSON-ready dict: the configuration, ``score`` (mean over episodes),
        ``episode_scores``, ``nfe_forward``/``nfe_backward`` (training totals), per-step means,
        ``train_seconds``, ``steps``, ``step_rewards`` (objects swiped at each of the five
        steps, mean over episodes), ``failed_actions`` (actions of the evaluation the policy
        failed to sample: steps that swiped nothing), ``error`` (None, or why training failed:
        then the score and NFE are NaN) and ``fig_actions`` (sampled actions at the Fig. 10
        state).
    """
    from cgp_gpytorch.serialization import read

    spec = replace(cell.spec, model_kwargs={**cell.spec.model_kwargs,
                                            "condition": RemainingObjectsCondition(cell.encoding)})
    row = {"model": cell.model, "num_modes": cell.num_modes, "depth": cell.depth, "tol": cell.tol,
           "training": cell.training, "seed": cell.seed, "encoding": cell.encoding,
           "error": None, "provenance": provenance()}
    nan = float("nan")
    # CPU seconds of the earlier, interrupted part of a resumed training (its model
    # construction, a fraction of a second, is not counted)
    cpu_before = 0.0
    if cell.checkpoint:  # on a Ray worker's node too (resuming there needs a shared `out`)
        os.makedirs(os.path.dirname(cell.checkpoint) or ".", exist_ok=True)
    if cell.resume and cell.checkpoint and os.path.exists(cell.checkpoint):
        cpu_before = read(cell.checkpoint)["training"].get("total_cpu_seconds", nan)
    # the commits every part of a resumed training ran under (`provenance`: the last one's)
    row["provenance_parts"] = training_provenance(cell.checkpoint, cell.resume)
    cpu_start = time.process_time()
    try:
        model, history, seconds = train_policy(
            spec, cell.states, cell.actions, seed=cell.seed, progress=False,
            checkpoint=cell.checkpoint, checkpoint_every=CHECKPOINT_EVERY,
            resume=cell.resume and cell.checkpoint is not None)
    except cg.FittingError as err:
        row.update(score=nan, score_std=nan, episode_scores=[], nfe_forward=nan, nfe_backward=nan,
                   nfe_forward_per_step=nan, nfe_backward_per_step=nan, steps=0,
                   train_seconds=nan, train_cpu_seconds=nan, fit_seconds=nan, eval_seconds=nan,
                   error=f"{type(err).__name__}: {err}", fig_actions=None)
        return row
    steps = max(1, len(history.objective))
    nfe_f = float(np.sum(history.extras.get("nfe_forward", [0])))
    nfe_b = float(np.sum(history.extras.get("nfe_backward", [0])))
    row.update(nfe_forward=nfe_f, nfe_backward=nfe_b, nfe_forward_per_step=nfe_f / steps,
               nfe_backward_per_step=nfe_b / steps, steps=len(history.objective),
               train_seconds=float(seconds),
               train_cpu_seconds=cpu_before + time.process_time() - cpu_start,
               fit_seconds=float(history.total_seconds),
               final_objective=(float(history.round_objective[-1]) if history.round_objective
                                else nan),
               stopped_early=history.stopped_early)
    start = time.perf_counter()
    try:
        evaluation = evaluate_policy(model, cell.episodes, EVAL_SEED_OFFSET + cell.seed,
                                     details=True)
        scores = evaluation["scores"]
        fig_actions = None
        if cell.fig_samples and cell.fig_state is not None:
            fig_actions = _figure_actions(model, cell.fig_state, cell.fig_samples,
                                          2 * EVAL_SEED_OFFSET + cell.seed)
    except cg.CGPError as err:  # an error outside the sampling solves (those are failed actions)
        row.update(score=nan, score_std=nan, episode_scores=[], eval_seconds=nan,
                   error=f"evaluation: {type(err).__name__}: {err}", fig_actions=None)
        return row
    eval_seconds = time.perf_counter() - start
    row.update(score=float(scores.mean()), score_std=float(scores.std()),
               episode_scores=scores.tolist(),
               step_rewards=evaluation["step_rewards"].mean(axis=0).tolist(),
               failed_actions=int(evaluation["failed"].sum()),
               eval_seconds=eval_seconds, fig_actions=fig_actions)
    return row


# -------------------------------------------------------------------------------------- figures
def plot_study(summary: list[dict], rows: list[dict], out: str) -> dict[str, str]:
    """Figs. 8 and 9 (score and training NFE against M, one line per tolerance, one panel per
    depth, NGGP as dashed reference lines) and Fig. 10 (sampled actions at the four-objects
    state).  Returns the paths written."""
    # figures without pyplot: no backend is switched, so a notebook's inline plots keep working
    import matplotlib
    from matplotlib import ticker
    from matplotlib.figure import Figure

    from .plots import plot_actions

    depths = sorted({s["depth"] for s in summary}, reverse=True)  # the paper: (a) five, (b) three
    tols = sorted({s["tol"] for s in summary}, reverse=True)
    modes = sorted({s["num_modes"] for s in summary if s["model"] == "CGP-Flow"})
    colours = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, max(1, len(tols))))
    paths = {}
    for name, ylabel, value, err, log in (
        ("fig8_score", "score (objects swiped, 0-5)", lambda s: s["score_mean"],
         lambda s: s["score_std"], False),
        ("fig9_nfe", "training NFE, millions (forward + backward)",
         lambda s: s["nfe_forward"] + s["nfe_backward"], lambda s: float("nan"), True),
    ):
        # one y-axis for both depths, so that the panels compare at a glance
        fig = Figure(figsize=(4.6 * len(depths), 3.8), layout="constrained")
        axes = fig.subplots(1, len(depths), squeeze=False, sharey=True)
        for ax, depth in zip(axes[0], depths, strict=True):
            for colour, tol in zip(colours, tols, strict=False):
                ss = [find_config(summary, "CGP-Flow", m, depth, tol) for m in modes]
                xs = [m for m, s in zip(modes, ss, strict=True) if s is not None]
                ys = [value(s) for s in ss if s is not None]
                es = [err(s) for s in ss if s is not None]
                es = None if not np.all(np.isfinite(es)) else es
                ax.errorbar(xs, ys, yerr=es, marker="o", color=colour, capsize=3,
                            label=f"CGP-Flow, tol {tol:g}")
                ng = find_config(summary, "NGGP", None, depth, tol)
                if ng is not None and math.isfinite(value(ng)):
                    ax.axhline(value(ng), color=colour, ls="--", lw=1.2, label=f"NGGP, tol {tol:g}")
            ax.set_xticks(modes)
            ax.set_xlabel("M (GP mixtures of the base)")
            if ax is axes[0, 0]:
                ax.set_ylabel(ylabel)
            if log:  # labels at 1, 2 and 5 × 10^k, in millions (one decade or less holds no 10^k)
                ax.set_yscale("log")
                ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
                ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v / 1e6:g}"))
                ax.yaxis.set_minor_formatter(ticker.NullFormatter())
            else:
                ax.set_ylim(0, 5.2)
            ax.set_title(f"{depth}-layer network ({depth} x 8, SiLU)", fontsize=10)
            ax.grid(alpha=0.3)
        axes[0, -1].legend(fontsize=7, loc="best")
        path = os.path.join(out, f"{name}.png")
        fig.savefig(path, dpi=120)
        paths[name] = path

    # Fig. 10: CGP-Flow (M = 4 where the grid has it, else its largest M) against NGGP, deepest
    # flow, tolerance nearest 1e-5 (the paper's), first training.
    ok = [r for r in rows if r.get("fig_actions")]
    if ok:
        depth = max(r["depth"] for r in ok)
        tol = min({r["tol"] for r in ok}, key=lambda t: abs(math.log10(t) + 5))
        cgp_modes = sorted({r["num_modes"] for r in ok if r["model"] == "CGP-Flow"})
        m = 4 if 4 in cgp_modes else (cgp_modes[-1] if cgp_modes else None)
        picks = []
        for model, mm in (("CGP-Flow", m), ("NGGP", None)):
            cand = [r for r in ok if r["model"] == model and r["num_modes"] == mm
                    and r["depth"] == depth and r["tol"] == tol]
            if cand:
                picks.append(min(cand, key=lambda r: r["training"]))
        fig = Figure(figsize=(5.8 * len(picks), 4.4), layout="constrained")
        axes = fig.subplots(1, len(picks), squeeze=False)
        for ax, r in zip(axes[0], picks, strict=True):
            name = "NGGP" if r["model"] == "NGGP" else f"CGP-Flow (M={r['num_modes']})"
            acts = np.asarray(r["fig_actions"])
            plot_actions(four_objects_state(), acts, ax=ax,
                         title=f"{name}: {len(acts)} sampled actions, four objects left\n"
                               f"depth {r['depth']}, tol {r['tol']:g}, score {r['score']:.2f}")
        path = os.path.join(out, "fig10_actions.png")
        fig.savefig(path, dpi=120)
        paths["fig10_actions"] = path
    return paths


# ---------------------------------------------------------------------------------- the study
def _check_int_tuple(name: str, values, minimum: int) -> tuple[int, ...]:
    if isinstance(values, (int, np.integer)) and not isinstance(values, bool):
        values = (values,)
    try:
        vals = tuple(values)
    except TypeError:
        raise ValueError(f"`{name}` must be a sequence of integers >= {minimum}, got {values!r}.") from None
    if not vals or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum
                       for v in vals):
        raise ValueError(f"`{name}` must be a non-empty sequence of integers >= {minimum}, got {values!r}.")
    return tuple(sorted({int(v) for v in vals}))


def _check_tolerances(values) -> tuple[float, ...]:
    if isinstance(values, (int, float)) and not isinstance(values, bool):
        values = (values,)
    try:
        vals = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"`tolerances` must be a sequence of numbers in (0, 1), got {values!r}.") from None
    if not vals or any(not (0.0 < v < 1.0) for v in vals):
        raise ValueError(f"`tolerances` must be a non-empty sequence of numbers in (0, 1), got {values!r}.")
    return tuple(sorted(set(vals), reverse=True))


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
    return int(value)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating, np.integer)):
        return _jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def _numpy_item(obj):
    """``json.dumps``'s fallback for numpy values."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


_ID_KEYS = ("model", "num_modes", "depth", "tol", "training", "seed")


def _field(cell, key: str):
    """A field of a :class:`Cell` or of its result row (a dict)."""
    return cell[key] if isinstance(cell, dict) else getattr(cell, key)


def _cell_id(cell) -> str:
    """A training's identity in ``cells.jsonl``: its configuration, training index and seed
    (of a :class:`Cell` or of its result row)."""
    return "|".join(str(_field(cell, k)) for k in _ID_KEYS)


def checkpoint_name(cell) -> str:
    """``CGP-Flow_M3_depth3_tol0.01_training0_seed0.pt``: the checkpoint file name of a training
    (a :class:`Cell` or its result row), under ``<out>/checkpoints``."""
    f = {k: _field(cell, k) for k in _ID_KEYS}
    m = "NGGP" if f["model"] == "NGGP" else f"{f['model']}_M{f['num_modes']}"
    return f"{m}_depth{f['depth']}_tol{f['tol']:g}_training{f['training']}_seed{f['seed']}.pt"


def read_cells(path: str) -> tuple[dict, list[dict]]:
    """``(header, rows)`` of a grid's ``cells.jsonl``: the settings the grid was started with and
    one row per finished training (:func:`run_cell`'s). A last line cut off mid-write (by a
    running call, or one that was killed) is left out; a broken line before it raises."""
    with open(path) as f:
        text = [line for line in f if line.strip()]
    lines = []
    for i, line in enumerate(text):
        try:
            lines.append(json.loads(line))
        except json.JSONDecodeError:
            if i < len(text) - 1:
                raise
    header = lines[0].get("header", {}) if lines else {}
    return header, lines[1:]


def _finished_rows(path: str, header: dict) -> dict[str, dict]:
    """The rows ``cells.jsonl`` at ``path`` holds, by :func:`_cell_id` (none without a file).

    :raises ValueError: the file was written with other settings (naming them).
    """
    if not os.path.exists(path):
        return {}
    stored, rows = read_cells(path)
    if stored != header:
        differ = sorted(k for k in header.keys() | stored.keys() if stored.get(k) != header.get(k))
        raise ValueError(f"`resume`: {path} was written with other settings ({', '.join(differ)}); "
                         "use another `out` or drop `resume`.")
    return {_cell_id(row): row for row in rows}


def _write_csv(path: str, rows: list[dict], fields: list[str]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})


def reproduce(preset: str = "quick", *, out: str = "results/object_swiping",
              trainings: int | None = None, workers: int | None = None, ray=None,
              context: str = "spawn", encoding: str = "mask", modes=None, tolerances=None,
              depths=None, episodes: int | None = None, nggp: bool | None = None,
              mixing: str | None = None, gate_lr_ratio: float | None = None,
              data_seed: int = 0, seed: int = 0, progress: bool = True,
              figures: bool = True, resume: bool = False, train: bool = True,
              demonstrations=None) -> dict:
    """Run the object-swiping study and write its results under ``out``.

    :param preset: ``"quick"``, ``"paper"`` or ``"tiny"`` (see :data:`PRESETS`).
    :param out: output folder: ``results.json`` (settings, every training, the summary, Table 2,
        ``comparisons`` (every CGP-Flow against NGGP, :func:`~.summary.compare_with_nggp`),
        ``remaining_before``: the trainings the grid still needed when the
        call started and their estimated CPU seconds, :func:`~.summary.remaining_estimate`; ``spent``: what
        the finished trainings cost, :func:`~.summary.time_spent`; ``cost_model``: their CPU seconds
        against their NFE, :func:`~.summary.training_cost_model`), ``cells.csv`` (one row per training),
        ``summary.csv`` (one row per configuration), ``table2.csv``, ``demonstrations.npz`` and
        ``fig8_score.png``,
        ``fig9_nfe.png``, ``fig10_actions.png``.
    :param trainings: independent trainings per configuration (default: the preset's).
    :param workers: local worker processes (default one per core; 0 = serial in this process).
    :param ray: ``None`` (local processes), a Ray cluster address (``"auto"``) or an initialised
        ``ray`` module (see :func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs`).
    :param context: start method of the local processes, ``"spawn"`` or ``"forkserver"``.
    :param encoding: encoding of the condition h (``"mask"``, ``"one_hot"``, ``"index"``).
    :param modes, tolerances, depths, episodes, nggp: override the preset's grid (M values,
        dopri5 rtol = atol values, flow depths, evaluation episodes per training, whether to
        train NGGP).
    :param mixing: the CGP-Flows' mixing weights Π (default: the preset's, the paper's
        ``"constant"``); ``"state"`` makes them a function of the state (``cg.CGPFlow(mixing=)``):
        with a constant Π every base mode keeps its weight at states where fewer objects remain
        than modes, and a mode without data there samples from its GP prior.
    :param gate_lr_ratio: with ``mixing="state"``, the gate's learning rate relative to the
        OMGP base's (default: the preset's, the library's 0.1; ``cg.CGPFlow(gate_lr_ratio=)``).
    :param data_seed: seed of the expert demonstrations.
    :param demonstrations: train on this Minari dataset (a local id or folder, e.g. written by
        ``cgp-flows demonstrations object-swiping``) instead of drawing the preset's
        demonstrations (``data_seed`` is then unused).
    :param seed: seed of training 0 (training r uses ``seed + r``).
    :param progress: progress bar and printed tables.
    :param figures: write the figures.
    :param resume: keep the trainings an earlier, interrupted call with the same settings
        finished (``cells.jsonl`` under ``out``: every training's row is appended as it
        finishes), continue the unfinished ones from their checkpoints
        (``out/checkpoints/``: every training writes one after each EM round or MLE decay
        period and every :data:`CHECKPOINT_EVERY` seconds within one) and start the others.
        A training whose evaluation failed as a whole (its row's ``error`` starts with
        ``"evaluation:"``) is evaluated again from its finished checkpoint.
        The grid may grow between calls (more ``modes``, ``tolerances``, ``depths``,
        ``trainings``, or NGGP added: :data:`GRID_SETTINGS`); a ``cells.jsonl`` written with
        other training settings (schedule, episodes, encoding, seeds, ...) is refused.
    :param train: ``False`` trains nothing: the outputs summarise the grid's trainings that
        ``cells.jsonl`` under ``out`` already holds (e.g. while another call is still running
        the grid; ``cells.jsonl`` is only read).
    :returns: the report written to ``results.json`` (as a dict).
    :raises ValueError: a bad argument, named in the message.
    """
    if preset not in PRESETS:
        raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}.")
    if not isinstance(out, (str, os.PathLike)) or not str(out):
        raise ValueError(f"`out` must be a folder path, got {out!r}.")
    if encoding not in ENCODINGS:
        raise ValueError(f"`encoding` must be one of {sorted(ENCODINGS)}, got {encoding!r}.")
    if context not in CONTEXTS:
        raise ValueError(f"`context` must be one of {CONTEXTS}, got {context!r}.")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"`workers` must be None or an integer >= 0 (0 = serial), got {workers!r}.")
    for name, value in (("data_seed", data_seed), ("seed", seed)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"`{name}` must be an integer >= 0, got {value!r}.")
    if not isinstance(train, bool):
        raise ValueError(f"`train` must be a bool, got {train!r}.")
    if ray is not None:
        ray = ray_handle(ray)
    cfg = PRESETS[preset]
    overrides = {}
    if trainings is not None:
        overrides["trainings"] = _positive_int("trainings", trainings)
    if episodes is not None:
        overrides["episodes"] = _positive_int("episodes", episodes)
    if modes is not None:
        overrides["modes"] = _check_int_tuple("modes", modes, 1)
    if tolerances is not None:
        overrides["tolerances"] = _check_tolerances(tolerances)
    if depths is not None:
        overrides["depths"] = _check_int_tuple("depths", depths, 1)
    if mixing is not None:
        if mixing not in ("constant", "state"):
            raise ValueError(f"`mixing` must be None, 'constant' or 'state', got {mixing!r}.")
        overrides["mixing"] = mixing
    if gate_lr_ratio is not None:
        overrides["gate_lr_ratio"] = check_gate_lr_ratio(gate_lr_ratio,
                                                         overrides.get("mixing", cfg.mixing))
    if nggp is not None:
        if not isinstance(nggp, bool):
            raise ValueError(f"`nggp` must be a bool, got {nggp!r}.")
        overrides["include_nggp"] = nggp
    cfg = replace(cfg, **overrides)
    out = str(out)
    os.makedirs(out, exist_ok=True)

    start = time.perf_counter()
    if demonstrations is None:
        states, actions, info = make_dataset(cfg.demonstrations, seed=int(data_seed),
                                             return_info=True)
    else:
        demos = cg.data.from_minari(demonstrations)
        states, actions = demos.states.numpy(), demos.actions.numpy()
        scores = [float(ep.rewards.sum()) for ep in
                  cg.data.load_minari(demonstrations).iterate_episodes()]
        info = {"episode": demos.episode.numpy(), "step": None, "rewards": None,
                "scores": np.array(scores)}
    if train:  # a report leaves the run's files as they are (cells.jsonl is only read)
        own = demonstrations is not None
        save_dataset(os.path.join(out, "demonstrations.npz"), states, actions,
                     seed=None if own else int(data_seed),
                     settings={**dataset_settings(demos.num_episodes), "source": demos.source}
                     if own else dataset_settings(cfg.demonstrations),
                     episode=info["episode"], step=info["step"], rewards=info["rewards"])
    checkpoints = os.path.join(out, "checkpoints")  # made by run_cell, where the training runs
    cells = [replace(c, checkpoint=os.path.join(checkpoints, checkpoint_name(c)), resume=bool(resume))
             for c in build_cells(cfg, states, actions, encoding=encoding, seed=int(seed))]
    log = os.path.join(out, "cells.jsonl")
    # what every training shares; the grid itself may grow between resumed calls
    training_settings = {k: v for k, v in asdict(cfg).items() if k not in GRID_SETTINGS
                         and not (k in SETTINGS_ADDED and v == SETTINGS_ADDED[k])}
    header = _jsonable({"preset": preset, "settings": training_settings, "encoding": encoding,
                        "data_seed": int(data_seed), "seed": int(seed)})
    if demonstrations is not None:
        header["demonstrations"] = os.path.abspath(os.fspath(demonstrations)) \
            if os.path.isdir(os.fspath(demonstrations)) else os.fspath(demonstrations)
    finished = _finished_rows(log, header) if resume or not train else {}
    if train:  # an evaluation that failed as a whole runs again (the training is re-read)
        finished = {k: r for k, r in finished.items()
                    if not str(r.get("error") or "").startswith("evaluation:")}
    remaining = remaining_estimate([c for c in cells if _cell_id(c) not in finished],
                                   list(finished.values()))
    if not train:
        cells = [c for c in cells if _cell_id(c) in finished]
        if not cells:
            raise ValueError(f"`train=False`: {log} holds no finished training of this grid.")
    else:  # a fresh log, or the finished rows again (without a row cut off by a kill)
        with open(log, "w") as f:
            f.write(json.dumps({"header": header}) + "\n")
            for row in finished.values():
                f.write(json.dumps(row, default=_numpy_item) + "\n")
    todo = [c for c in cells if _cell_id(c) not in finished]

    def record(index: int, row: dict) -> None:
        with open(log, "a") as f:  # NaN stays NaN (a failed training's score), unlike _jsonable
            f.write(json.dumps(row, default=_numpy_item) + "\n")

    new = iter(run_jobs(run_cell, todo, workers=workers, ray=ray, context=context, threads=1,
                        progress=progress and bool(todo), desc="object-swiping trainings",
                        on_result=record))
    rows = [finished[_cell_id(c)] if _cell_id(c) in finished else next(new) for c in cells]
    wall = time.perf_counter() - start
    summary = summarise(rows)
    t2 = table2(summary)
    comparisons = compare_with_nggp(summary)
    paths = plot_study(summary, rows, out) if figures else {}

    cell_fields = ["model", "num_modes", "depth", "tol", "training", "seed", "encoding", "score",
                   "score_std", "nfe_forward", "nfe_backward", "nfe_forward_per_step",
                   "nfe_backward_per_step", "steps", "train_seconds", "train_cpu_seconds", "fit_seconds",
                   "eval_seconds", "failed_actions", "final_objective", "error"]
    _write_csv(os.path.join(out, "cells.csv"), rows, cell_fields)
    if summary:
        _write_csv(os.path.join(out, "summary.csv"), summary, list(summary[0]))
    if t2:
        _write_csv(os.path.join(out, "table2.csv"), t2, list(t2[0]))
    runner = ("none (a report of finished trainings)" if not train else
              "ray" if ray is not None else
              "serial" if workers == 0 or len(cells) <= 1 else f"{context} processes")
    report = {
        "preset": preset, "settings": asdict(cfg), "encoding": encoding, "data_seed": data_seed,
        "seed": seed, "demonstrations": int(len(states)),
        "expert_score": float(np.mean(info["scores"])), "runner": runner,
        "workers": workers, "wall_seconds": wall, "cells": rows, "summary": summary,
        "table2": t2, "comparisons": comparisons, "figures": paths, "provenance": provenance(),
        "remaining_before": remaining, "spent": time_spent(rows),
        "cost_model": training_cost_model(rows),
    }
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(_jsonable(report), f, indent=1)
    print(format_summary(summary))
    print()
    print(format_table2(t2))
    if comparisons:
        print(format_comparisons(comparisons))
    for c in report["cost_model"]:
        print(f"training CPU s of {c['model']}, depth {c['depth']} ≈ {c['fixed_seconds']:.0f} + "
              f"{c['seconds_per_million_nfe']:.0f} per million NFE ({c['trainings']} trainings, "
              f"R² {c['r2']:.2f})")
    if not train:
        spent = report["spent"]
        print(f"the {spent['trainings']} finished trainings took "
              f"{spent['train_cpu_seconds'] / 3600:.1f} core-hours of training CPU time and "
              f"{spent['eval_seconds'] / 3600:.1f} h of evaluation (wall)")
    if not train and remaining["trainings"]:
        print(f"{len(cells)} of the grid's {len(cells) + remaining['trainings']} trainings "
              f"finished; the other {remaining['trainings']} need ≈ "
              f"{remaining['cpu_seconds'] / 3600:.1f} core-hours (each at the mean CPU s of its "
              f"configuration's finished trainings, or of all of them)")
    print(f"{len(cells)} trainings in {wall:.0f} s ({runner}); results in {out}")
    return report


def run_from_args(args) -> int:
    """Entry point for ``cgp-flows reproduce object-swiping``: calls :func:`reproduce` with the
    attributes of an ``argparse.Namespace`` (any of ``preset``, ``out``, ``trainings``,
    ``workers``, ``ray``, ``context``, ``encoding``, ``modes``, ``tolerances``, ``depths``,
    ``episodes``, ``no_nggp``, ``mixing``, ``gate_lr_ratio``, ``data_seed``, ``seed``,
    ``quiet``, ``no_figures``, ``resume``, ``report``, ``demonstrations``; missing ones
    take the defaults)."""
    get = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    reproduce(get("preset", "quick"), out=get("out") or "results/object_swiping",
              trainings=get("trainings"), workers=get("workers"), ray=get("ray"),
              context=get("context") or "spawn", encoding=get("encoding") or "mask",
              modes=get("modes"), tolerances=get("tolerances"), depths=get("depths"),
              episodes=get("episodes"), nggp=False if get("no_nggp", False) else None,
              mixing=get("mixing"), gate_lr_ratio=get("gate_lr_ratio"),
              data_seed=get("data_seed") or 0, seed=get("seed") or 0,
              progress=not get("quiet", False), figures=not get("no_figures", False),
              resume=get("resume", False), train=not get("report", False),
              demonstrations=get("demonstrations"))
    return 0
