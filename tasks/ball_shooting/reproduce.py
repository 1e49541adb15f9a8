"""Reproduce the paper's ball-shooting study (section 5.1, Table 1, Fig. 7).

``cgp-flows reproduce ball-shooting --preset quick|paper --seeds K --out DIR``

For each seed: draw the 100 expert demonstrations, train every model of the preset, execute each
learned policy ``executions`` times from random start positions with actions *sampled* from the
policy, and record the success rate (Wilson 95 % interval), the training time and the time to
sample one action. χ² tests compare CGP-Flow with each baseline on the pooled counts.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict

import numpy as np
import torch

import cgp_gpytorch as cg

from ..demonstrations import read_pairs
from ..evaluation import (
    ModelSpec,
    action_latency,
    chi2_test,
    mean_and_spread,
    provenance,
    train_policy,
    wilson_interval,
    with_model_options,
)
from .dataset import expert_branches, make_dataset, save_dataset
from .simulate import X_RANGE_CM, simulate_shots

__all__ = ["PRESETS", "reproduce", "evaluate_policy"]

_PAPER_FLOW = cg.presets.PAPER_FLOW
_QUICK_FLOW = {"hidden_dims": (64, 64, 64), "activation": "silu", "rtol": 1e-4, "atol": 1e-4}

#: The paper's settings (section 5.1.3) and a quick preset for the README's main job.
PRESETS: dict[str, dict] = {
    "paper": {
        "demonstrations": 100,
        "executions": 200,
        "models": [
            ModelSpec("GP", "GP", {}, {"steps": 500}),
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, **cg.presets.PAPER_OMGP}, {}),
            ModelSpec("NGGP", "NGGP", {"lengthscale": 0.5, **_PAPER_FLOW}, {}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow", {"num_modes": 2, **cg.presets.PAPER_CGP_FLOW}, {}),
        ],
    },
    "defaults": {  # every model at the library's defaults: constructor and cg.fit's schedule
        "demonstrations": 100,
        "executions": 200,
        "models": [
            ModelSpec("GP", "GP", {}, {"schedule": "default"}),
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3}, {"schedule": "default"}),
            ModelSpec("NGGP", "NGGP", {}, {"schedule": "default"}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow", {"num_modes": 2}, {"schedule": "default"}),
        ],
    },
    "quick": {
        "demonstrations": 100,
        "executions": 200,
        "models": [
            ModelSpec("GP", "GP", {}, {"steps": 200}),
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, "lengthscale": 0.5, "noise_std": 0.05},
                      {"rounds": 5, "m_steps": 200, "lr": 0.01}),
            ModelSpec("NGGP", "NGGP", {"lengthscale": 0.5, **_QUICK_FLOW},
                      {"steps": 400, "lr": 5e-3, "decay_every": 100}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow",
                      {"num_modes": 2, "lengthscale": 0.5, "noise_std": 0.1, **_QUICK_FLOW},
                      {"rounds": 5, "m_steps": 80, "lr": 5e-3}),
        ],
    },
    "tiny": {  # for the tests: seconds, not a result
        "demonstrations": 40,
        "executions": 20,
        "models": [
            ModelSpec("GP", "GP", {}, {"steps": 20}),
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, "num_inducing": 10}, {"rounds": 1, "m_steps": 10}),
            ModelSpec("NGGP", "NGGP", {"hidden_dims": (8, 8), "rtol": 1e-3, "atol": 1e-3}, {"steps": 5}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow",
                      {"num_modes": 2, "num_inducing": 10, "hidden_dims": (8, 8), "rtol": 1e-3, "atol": 1e-3},
                      {"rounds": 1, "m_steps": 5}),
        ],
    },
}


def _job(job: dict) -> dict:
    """Train one model on one seed's demonstrations and execute it (a module-level function, so
    :func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs` can send it to a Ray task)."""
    spec, seed = job["spec"], job["seed"]
    if job.get("dataset") is not None:
        states, actions = read_pairs(job["dataset"])
    else:
        states, actions = make_dataset(job["demonstrations"], seed=seed)
    model, history, seconds = train_policy(spec, states, actions, seed=seed, progress=job["progress"])
    evaluation = evaluate_policy(model, job["executions"], seed)
    latency = action_latency(model, [[0.0]])
    run = {"model": spec.name, "seed": seed, "train_seconds": seconds,
           "action_ms": 1e3 * latency, **{k: evaluation[k] for k in
           ("successes", "executions", "rate", "wilson_low", "wilson_high")}}
    if "nfe_forward" in history.extras:
        run["mean_nfe_forward_per_step"] = float(np.sum(history.extras["nfe_forward"]) / max(1, len(history.objective)))
    return {"run": run, "evaluation": evaluation}


def evaluate_policy(model, executions: int, seed: int) -> dict:
    """Execute the policy ``executions`` times from uniform random start positions, with actions
    sampled from it. Returns counts, rate, Wilson interval and the shots."""
    rng = np.random.default_rng(10_000 + seed)
    x0 = rng.uniform(*X_RANGE_CM, size=executions)
    torch.manual_seed(20_000 + seed)
    with torch.no_grad():
        angles = model.predict(torch.as_tensor(x0, dtype=model.dtype).unsqueeze(-1)).sample()[:, 0]
    angles = angles.double().clamp(0.0, 180.0).numpy()
    result = simulate_shots(x0, angles)
    successes = int(np.sum(result.success))
    low, high = wilson_interval(successes, executions)
    return {"successes": successes, "executions": executions, "rate": successes / executions,
            "wilson_low": low, "wilson_high": high, "x0": x0, "angle": angles,
            "paths": list(result.path)}


def reproduce(preset: str = "quick", *, seeds: int = 1, out: str = "results/ball_shooting",
              models: list[str] | None = None, rnode: float | None = None,
              mixing: str | None = None, gate_lr_ratio: float | None = None,
              gate_fit_iterations: int | None = None, ray=None, demonstrations=None,
              progress: bool = True, figures: bool = True) -> dict:
    """Run the study; write ``results.json``, ``results.csv`` and figures under ``out``.

    ``rnode`` (λ), ``mixing`` (``"constant"``/``"state"``) and, with state mixing,
    ``gate_lr_ratio`` and ``gate_fit_iterations`` override the presets' flow and OMGP options
    (see :func:`cgp_gpytorch_tasks.evaluation.with_model_options`).

    ``ray``: ``None`` trains the (model, seed) jobs one after the other in this process; a Ray
    cluster address (``"local"``, ``"auto"``, ``"ray://host:10001"``) or an initialised ``ray``
    module runs each as a Ray task of one CPU and one torch thread
    (:func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs`). A job's numbers depend only on its model and
    seed, so both give the same successes.

    ``demonstrations``: train every seed on this local Minari dataset (an id or its folder, e.g.
    written by ``cgp-flows demonstrations ball-shooting``; states in cm, actions in degrees)
    instead of drawing the preset's demonstrations per seed; the seeds then differ in training
    and execution only."""
    if preset not in PRESETS:
        raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}.")
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"`seeds` must be a positive integer, got {seeds!r}.")
    config = PRESETS[preset]
    specs = config["models"]
    if models:
        unknown = [m for m in models if m not in {s.kind for s in specs}]
        if unknown:
            raise ValueError(f"`models` has unknown entries {unknown}; choose from {[s.kind for s in specs]}.")
        specs = [s for s in specs if s.kind in models]
    specs = with_model_options(specs, rnode=rnode, mixing=mixing, gate_lr_ratio=gate_lr_ratio,
                               gate_fit_iterations=gate_fit_iterations)
    os.makedirs(out, exist_ok=True)
    if demonstrations is not None:
        first = read_pairs(demonstrations)  # a missing or unreadable set fails here
        if first[0].shape[1] != 1 or first[1].shape[1] != 1:
            raise ValueError(f"`demonstrations` must hold the start position as the state and "
                             f"the angle as the action, got shapes {list(first[0].shape)} and "
                             f"{list(first[1].shape)}.")
        demonstrations = os.fspath(demonstrations)
    else:
        for seed in range(seeds):
            pairs = make_dataset(config["demonstrations"], seed=seed)
            save_dataset(os.path.join(out, f"demonstrations_seed{seed}.npz"), *pairs, seed=seed)
            first = pairs if seed == 0 else first
    jobs = [{"spec": spec, "seed": seed, "demonstrations": config["demonstrations"],
             "dataset": demonstrations,
             "executions": config["executions"], "progress": progress and ray is None}
            for seed in range(seeds) for spec in specs]

    def report_run(index, result):
        run = result["run"]
        if progress:
            print(f"  seed {run['seed']} {run['model']:16s} success {run['rate']:6.1%}  "
                  f"train {run['train_seconds']:7.1f} s  action {run['action_ms']:6.2f} ms", flush=True)

    from ..evaluation.parallel import run_jobs

    results = run_jobs(_job, jobs, workers=0, ray=ray, progress=progress and ray is not None,
                       desc="ball-shooting", on_result=report_run)
    rows, runs = [], {s.name: [] for s in specs}
    for job, result in zip(jobs, results, strict=True):
        runs[job["spec"].name].append(result["run"])
        rows.append(result["run"])
        if figures and job["seed"] == 0:
            _figures(out, job["spec"].name, *first, result["evaluation"])
    summary = _summarise(specs, runs)
    report = {"preset": preset, "seeds": seeds, "dataset": demonstrations, "rnode": rnode,
              "mixing": mixing,
              "gate_lr_ratio": gate_lr_ratio, "gate_fit_iterations": gate_fit_iterations,
              "runner": "serial" if ray is None else "ray", "runs": rows, "summary": summary,
              "specs": [asdict(s) for s in specs], "provenance": provenance()}
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(report, f, indent=2, default=str)
    with open(os.path.join(out, "results.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()) + ["mean_nfe_forward_per_step"],
                                extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    print(format_table(summary))
    return report


def _summarise(specs, runs) -> dict:
    summary = {}
    for spec in specs:
        r = runs[spec.name]
        succ = sum(x["successes"] for x in r)
        n = sum(x["executions"] for x in r)
        rates = mean_and_spread([x["rate"] for x in r]) if len(r) > 1 else None
        low, high = wilson_interval(succ, n)
        summary[spec.name] = {
            "successes": succ, "executions": n, "rate": succ / n, "wilson_low": low, "wilson_high": high,
            "rate_mean": rates.mean if rates else succ / n, "rate_std": rates.std if rates else 0.0,
            "train_seconds": float(np.median([x["train_seconds"] for x in r])),
            "action_ms": float(np.median([x["action_ms"] for x in r])),
        }
    flow = next((s.name for s in specs if s.kind == "CGP-Flow"), None)
    if flow is not None:
        for spec in specs:
            if spec.name == flow:
                continue
            a, b = summary[flow], summary[spec.name]
            chi2, p = chi2_test(a["successes"], a["executions"], b["successes"], b["executions"])
            summary[spec.name]["chi2_vs_cgp_flow"] = chi2
            summary[spec.name]["p_vs_cgp_flow"] = p
    return summary


def format_table(summary: dict) -> str:
    lines = [f"{'model':18s} {'success':>8s} {'95% Wilson':>16s} {'train s':>9s} {'ms/action':>10s} {'χ² vs CGP-Flow':>16s} {'p':>9s}"]
    for name, s in summary.items():
        chi = f"{s['chi2_vs_cgp_flow']:.2f}" if "chi2_vs_cgp_flow" in s else "-"
        p = f"{s['p_vs_cgp_flow']:.2g}" if "p_vs_cgp_flow" in s else "-"
        interval = f"[{s['wilson_low']:.1%}, {s['wilson_high']:.1%}]"
        lines.append(f"{name:18s} {s['rate']:8.1%} {interval:>16s} "
                     f"{s['train_seconds']:9.1f} {s['action_ms']:10.2f} {chi:>16s} {p:>9s}")
    return "\n".join(lines)


def _figures(out: str, name: str, states, actions, evaluation) -> None:
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    from .plots import plot_paths, plot_policy

    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    plot_policy(axes[0], branches=expert_branches(), train_states=states, train_actions=actions,
                sample_states=evaluation["x0"], sample_actions=evaluation["angle"],
                title=f"{name}: {evaluation['rate']:.0%} success")
    k = min(60, len(evaluation["x0"]))
    plot_paths(evaluation["x0"][:k], evaluation["angle"][:k], ax=axes[1], title="ball paths of sampled actions")
    fig.savefig(os.path.join(out, f"policy_{slug}.png"), dpi=110)
