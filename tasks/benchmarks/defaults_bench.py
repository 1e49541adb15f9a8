"""Benchmark of the library's defaults against the paper's schedule: fit seconds and held-out NLL.

    python -m cgp_gpytorch_tasks.benchmarks.defaults_bench [--sets 2:1:1:200 3:2:2:300 ...] [--seeds 2]
        [--candidates omgp-default omgp-paper flow-default ...] [--max-time S]
    python -m cgp_gpytorch_tasks.benchmarks.defaults_bench --optimizers [--sets ...] [--seeds 3]

A set ``M:D:Dx:N`` is :func:`cgp_gpytorch.datasets.switching_modes` with M modes that appear and
disappear with the state, D-dimensional actions, Dx-dimensional states and N training points;
every fit is scored on 500 fresh points of the same policy (another seed): the held-out negative
log-likelihood per point, ``-model.predict(x).log_prob(y).mean()`` in the data's units. The
``omgp-large`` set is the SparseOMGP shape N = 2000, M = 3, P = 50, D = 4 (Dx = 1).

Candidates (``NAME``: constructor, ``cg.fit`` options), each a CGP-Flow or SparseOMGP with the
set's M:

* ``omgp-default`` / ``omgp-paper``: ``SparseOMGP``, ``fit()`` / ``fit(schedule="paper")``;
* ``flow-default``: ``CGPFlow`` at its constructor defaults, ``fit()`` (its OMGP base fitted
  first as ``SparseOMGP``'s default fit does, a tenth of the rows held out to choose between
  that base and the joint rounds, then all rows);
* ``flow-default-noval``: the same with ``fit(validation=False)`` (no rows held out: the last
  or best-objective joint round);
* ``flow-WxL@TOL``: a ``CGPFlow`` with L hidden layers of W units at rtol = atol = TOL, ``fit()``
  (``flow-WxL@TOL-val``: with ``fit(validation=0.1)``);
* ``flow-paper``: ``CGPFlow.paper`` (3 × 256, 1e-5) with ``fit(schedule="paper")``, stopped
  at ``--max-time`` seconds (its held-out NLL is then that of the truncated run).
* ``nggp-default``: ``NGGP`` at its constructor defaults, ``fit()``; parts joined by ``-``
  add ``fit`` options: ``val`` ``validation=0.1``, ``noval`` ``validation=False``, ``refit`` /
  ``norefit`` ``refit=True`` / ``False``, ``stepsK`` ``steps=K`` (``nggp-val-refit-steps1000``).

Prints, per set and candidate, the medians over seeds of the fit's wall and CPU seconds
(construction included; the CPU seconds are what one core would take, whatever else runs on the
machine) and of the held-out NLL, the NLL difference to ``omgp-default`` (the CGP-Flow's OMGP
base of the same M) and the CPU-seconds ratio to the first candidate; one torch thread.

``--optimizers`` runs the optimiser comparison of the models without a flow instead (the
candidates of :data:`OPTIMIZER_CANDIDATES`, on the sets and ``omgp-large``):

* ``omgp-adam`` / ``omgp-lbfgs``: ``SparseOMGP``, ``fit(optimizer="adam")`` /
  ``fit(optimizer="lbfgs")`` (the user schedule otherwise); ``omgp-paper`` as above;
* ``omgp-gated-adam`` / ``omgp-gated-lbfgs``: the same with ``mixing="state"``;
* ``gp-adam`` / ``gp-lbfgs`` / ``gp-paper``: ``ExactGPPolicy`` with ``fit(optimizer=...)`` /
  ``fit(schedule="paper")``.

It prints, per set and candidate, the medians over seeds of the wall and CPU seconds (of
construction and fit; the CPU seconds are what one core would take, whatever else runs on the
machine), the final training objective per point, the held-out NLL and its difference to the
paper schedule's, and the stops. The first fit of a process pays the one-time import of
``torch._dynamo`` (a torch optimiser's first construction); it is done before the timings.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import cgp_gpytorch as cg

DEFAULT_SETS = ("2:1:1:200", "3:1:1:300", "4:1:1:500", "2:2:2:200", "3:2:1:300")


def _flow_options(name: str) -> dict:
    width, depth, tol = name[len("flow-"):].replace("@", "x").split("x")
    return {"hidden_dims": (int(width),) * int(depth), "rtol": float(tol), "atol": float(tol)}


def build(name: str, x, y, num_modes: int, seed: int, max_time: float):
    """``(model, fit options)`` of candidate ``name``."""
    if name == "omgp-default":
        return cg.SparseOMGP(x, y, num_modes, seed=seed), {}
    if name == "omgp-paper":
        return cg.SparseOMGP(x, y, num_modes, seed=seed), {"schedule": "paper"}
    if name == "flow-default":
        return cg.CGPFlow(x, y, num_modes, seed=seed), {}
    if name == "flow-default-noval":
        return cg.CGPFlow(x, y, num_modes, seed=seed), {"validation": False}
    if name == "flow-paper":
        return cg.CGPFlow.paper(x, y, num_modes, seed=seed), {"schedule": "paper", "max_time": max_time}
    if name.startswith("nggp-"):
        options = {}
        for part in name.split("-")[1:]:
            if part == "val":
                options["validation"] = 0.1
            elif part in ("refit", "norefit"):
                options["refit"] = part == "refit"
            elif part == "noval":
                options["validation"] = False
            elif part.startswith("steps"):
                options["steps"] = int(part[len("steps"):])
            elif part != "default":
                raise ValueError(f"unknown candidate {name!r}")
        return cg.NGGP(x, y, seed=seed), options
    if name.startswith("flow-") and name.endswith("-val"):
        return (cg.CGPFlow(x, y, num_modes, seed=seed, **_flow_options(name[:-4])),
                {"validation": 0.1})
    if name.startswith("flow-"):
        return cg.CGPFlow(x, y, num_modes, seed=seed, **_flow_options(name)), {}
    raise ValueError(f"unknown candidate {name!r}")


#: The optimiser comparison's candidates (``--optimizers``) and its default sets.
OPTIMIZER_CANDIDATES = ("omgp-paper", "omgp-adam", "omgp-lbfgs", "omgp-gated-adam",
                        "omgp-gated-lbfgs", "gp-paper", "gp-adam", "gp-lbfgs")
OPTIMIZER_SETS = (*DEFAULT_SETS, "4:2:2:1000", "omgp-large")


def optimizer_candidate(name: str, x, y, num_modes: int, seed: int):
    """``(model, fit options)`` of an optimiser-comparison candidate ``name``."""
    if name == "omgp-paper":
        return cg.SparseOMGP(x, y, num_modes, seed=seed), {"schedule": "paper"}
    if name == "gp-paper":
        return cg.ExactGPPolicy(x, y, seed=seed), {"schedule": "paper"}
    family, _, optimizer = name.rpartition("-")
    if family == "gp":
        return cg.ExactGPPolicy(x, y, seed=seed), {"optimizer": optimizer}
    mixing = "state" if family == "omgp-gated" else "constant"
    return cg.SparseOMGP(x, y, num_modes, mixing=mixing, seed=seed), {"optimizer": optimizer}


def compare_optimizers(sets, seeds: int, candidates=OPTIMIZER_CANDIDATES) -> None:
    """The ``--optimizers`` table (see the module docstring)."""
    unknown = sorted(set(candidates) - set(OPTIMIZER_CANDIDATES))
    if unknown:
        raise ValueError(f"unknown optimiser candidates {unknown}; choose from {OPTIMIZER_CANDIDATES}")
    torch.optim.LBFGS([torch.nn.Parameter(torch.zeros(1))])  # the one-time torch._dynamo import
    for spec in sets:
        rows = {c: [] for c in candidates}
        for seed in range(seeds):
            num_modes, (x, y), (xt, yt) = data(spec, seed)
            for name in candidates:
                wall, cpu = time.perf_counter(), time.process_time()
                model, options = optimizer_candidate(name, x, y, num_modes, seed)
                history = cg.fit(model, progress=False, seed=seed, **options)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                with torch.no_grad():
                    nll = -float(model.predict(xt).log_prob(yt).mean())
                    objective = float(model.objective()) / model.num_data
                stop = f"{history.stop_reason}@{len(history.round_seconds)}/{len(history.objective)}"
                rows[name].append((wall, cpu, objective, nll, stop))
                print(f"  {spec} seed {seed} {name:17s} {wall:7.2f} s wall {cpu:7.2f} s CPU  "
                      f"objective/N {objective:9.4f}  NLL {nll:8.4f}  {stop}", flush=True)
        print(f"set {spec}, medians over {seeds} seeds (stops: reason@periods/evaluations):")
        for name, runs in rows.items():
            wall, cpu, objective, nll = (statistics.median(r[i] for r in runs) for i in range(4))
            paper = "gp-paper" if name.startswith("gp-") else "omgp-paper"
            versus = (f" ({nll - statistics.median(r[3] for r in rows[paper]):+.4f} vs {paper})"
                      if paper in rows else "")
            print(f"  {name:17s} {wall:7.2f} s wall {cpu:7.2f} s CPU  objective/N {objective:9.4f}  "
                  f"held-out NLL {nll:8.4f}{versus}  stops {[r[4] for r in runs]}", flush=True)


def data(spec: str, seed: int):
    if spec == "omgp-large":
        from cgp_gpytorch_tasks.benchmarks.omgp_bench import make_data

        x, y = make_data(2000, 4, seed)
        xt, yt = make_data(500, 4, seed + 1000)
        return 3, (x, y), (xt, yt)
    m, d, dx, n = (int(v) for v in spec.split(":"))
    x, y, _ = cg.datasets.switching_modes(n, m, d, dx, seed=seed, policy_seed=seed)
    xt, yt, _ = cg.datasets.switching_modes(500, m, d, dx, seed=seed + 1000, policy_seed=seed)
    return m, (x, y), (xt, yt)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(DEFAULT_SETS))
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--candidates", nargs="+",
                        default=["omgp-default", "omgp-paper", "flow-default", "flow-default-noval"])
    parser.add_argument("--max-time", type=float, default=600.0,
                        help="seconds after which flow-paper stops")
    parser.add_argument("--optimizers", nargs="*", metavar="CANDIDATE",
                        help="compare Adam and L-BFGS on the models without a flow instead "
                             f"(these candidates; none named: all of {OPTIMIZER_CANDIDATES})")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.optimizers is not None:
        sets = OPTIMIZER_SETS if args.sets == list(DEFAULT_SETS) else args.sets
        return compare_optimizers(sets, args.seeds, args.optimizers or OPTIMIZER_CANDIDATES)
    for spec in args.sets:
        rows = {c: ([], [], [], []) for c in args.candidates}
        for seed in range(args.seeds):
            num_modes, (x, y), (xt, yt) = data(spec, seed)
            for name in args.candidates:
                wall, cpu = time.perf_counter(), time.process_time()
                model, options = build(name, x, y, num_modes, seed, args.max_time)
                history = cg.fit(model, progress=False, seed=seed, **options)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                with torch.no_grad():
                    nll = -float(model.predict(xt).log_prob(yt).mean())
                rows[name][0].append(wall)
                rows[name][1].append(cpu)
                rows[name][2].append(nll)
                rows[name][3].append(f"{history.stop_reason}@{len(history.round_seconds)}")
                print(f"  {spec} seed {seed} {name:18s} {wall:8.1f} s wall {cpu:8.1f} s CPU  "
                      f"NLL {nll:8.4f}  {history.stop_reason} after {len(history.round_seconds)} "
                      f"periods, best {history.best_round} (-1: the base)", flush=True)
        first = args.candidates[0]
        base = statistics.median(rows["omgp-default"][2]) if "omgp-default" in rows else None
        print(f"set {spec} (M:D:Dx:N), medians over {args.seeds} seeds:")
        for name, (walls, cpus, nlls, stops) in rows.items():
            w, c, v = statistics.median(walls), statistics.median(cpus), statistics.median(nlls)
            vs_base = "" if base is None else f"  NLL - omgp-default {v - base:+.4f}"
            print(f"  {name:18s} fit {w:8.1f} s wall {c:8.1f} s CPU "
                  f"({c / statistics.median(rows[first][1]):5.2f}x {first})  held-out NLL "
                  f"{v:8.4f}{vs_base}  stops {stops}", flush=True)


if __name__ == "__main__":
    main()
