"""The object-swiping study's summaries: per-configuration means over trainings, the paper's
Table 2, every CGP-Flow compared with NGGP at the same depth and tolerance, and what the grid
costs (spent, still to run, and CPU seconds against NFE). Everything here reads rows of
:func:`cgp_gpytorch_tasks.object_swiping.study.run_cell` (``cells.jsonl``) and trains nothing."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..evaluation import mean_and_spread, welch_test

if TYPE_CHECKING:
    from .study import Cell

__all__ = [
    "PAPER_TABLE2",
    "summarise",
    "find_config",
    "table2",
    "paper_seconds",
    "compare_with_nggp",
    "format_comparisons",
    "remaining_estimate",
    "time_spent",
    "training_cost_model",
    "format_summary",
    "format_table2",
]

#: The paper's Table 2: training seconds (its GPU) per tolerance of NGGP and CGP-Flow M = 2..5.
#: The paper gives no depth for it, so both depths are compared with the same row.
PAPER_TABLE2 = {
    1e-2: {"NGGP": 236, "M=2": 148, "M=3": 99, "M=4": 80, "M=5": 10},
    1e-3: {"NGGP": 341, "M=2": 195, "M=3": 162, "M=4": 177, "M=5": 167},
    1e-4: {"NGGP": 496, "M=2": 376, "M=3": 218, "M=4": 207, "M=5": 178},
    1e-5: {"NGGP": 672, "M=2": 403, "M=3": 278, "M=4": 300, "M=5": 254},
    1e-6: {"NGGP": 1230, "M=2": 540, "M=3": 423, "M=4": 412, "M=5": 355},
}


def _config_sort_key(key: tuple) -> tuple:
    model, m, depth, tol = key
    return (depth, -tol, model != "NGGP", m or 0)


def summarise(rows: list[dict]) -> list[dict]:
    """One entry per configuration ``(model, M, depth, tol)``: score mean/std/sem/min/max over the
    successful trainings, mean training NFE (forward, backward, per step) and training seconds
    (mean and median), the number of trainings that failed and the number of actions the
    successful ones failed to produce in their evaluations (``failed_actions``)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["model"], r["num_modes"], r["depth"], r["tol"]), []).append(r)
    out = []
    for key in sorted(groups, key=_config_sort_key):
        rs = groups[key]
        ok = [r for r in rs if r["error"] is None]
        entry = {"model": key[0], "num_modes": key[1], "depth": key[2], "tol": key[3],
                 "trainings": len(rs), "failed": len(rs) - len(ok),
                 # rows written before the count existed had none (a failure ended their evaluation)
                 "failed_actions": int(sum(r.get("failed_actions", 0) for r in ok))}
        if ok:
            sp = mean_and_spread([r["score"] for r in ok])
            entry.update(score_mean=sp.mean, score_std=sp.std, score_sem=sp.sem,
                         score_min=sp.min, score_max=sp.max)
            for name in ("nfe_forward", "nfe_backward", "nfe_forward_per_step",
                         "nfe_backward_per_step", "train_seconds", "train_cpu_seconds"):
                entry[name] = float(np.mean([r[name] for r in ok]))
            entry["train_seconds_median"] = float(np.median([r["train_seconds"] for r in ok]))
        else:
            for name in ("score_mean", "score_std", "score_sem", "score_min", "score_max",
                         "nfe_forward", "nfe_backward", "nfe_forward_per_step",
                         "nfe_backward_per_step", "train_seconds", "train_cpu_seconds",
                         "train_seconds_median"):
                entry[name] = float("nan")
        out.append(entry)
    return out


def find_config(summary: list[dict], model: str, m, depth: int, tol: float) -> dict | None:
    for s in summary:
        if s["model"] == model and s["num_modes"] == m and s["depth"] == depth and s["tol"] == tol:
            return s
    return None


def table2(summary: list[dict], column: str = "train_cpu_seconds") -> list[dict]:
    """The paper's Table 2: mean training seconds, one row per (depth, tolerance), columns
    ``NGGP`` and ``M=2``... (as far as the grid has them).

    :param column: ``"train_cpu_seconds"`` (default: the CPU time of the one-thread training
        process, which is its wall time on an idle core and does not count the waiting when
        workers share cores) or ``"train_seconds"`` (wall time).
    """
    modes = sorted({s["num_modes"] for s in summary if s["model"] == "CGP-Flow"})
    any_nggp = any(s["model"] == "NGGP" for s in summary)
    rows = []
    for depth in sorted({s["depth"] for s in summary}):
        for tol in sorted({s["tol"] for s in summary}, reverse=True):
            row = {"depth": depth, "tol": tol}
            ng = find_config(summary, "NGGP", None, depth, tol)
            if any_nggp:  # the same columns in every row, whatever a partial grid holds
                row["NGGP"] = ng.get(column, float("nan")) if ng else float("nan")
            for m in modes:
                s = find_config(summary, "CGP-Flow", m, depth, tol)
                row[f"M={m}"] = s.get(column, float("nan")) if s else float("nan")
            rows.append(row)
    return rows


def paper_seconds(model: str, num_modes: int | None, tol: float) -> float:
    """The paper's Table 2 entry for ``model`` (``"NGGP"`` or ``"CGP-Flow"`` with ``num_modes``)
    at ``tol``; NaN where the table has none."""
    column = "NGGP" if model == "NGGP" else f"M={num_modes}"
    for paper_tol, row in PAPER_TABLE2.items():
        if math.isclose(tol, paper_tol, rel_tol=1e-9):
            return float(row.get(column, float("nan")))
    return float("nan")


def compare_with_nggp(summary: list[dict]) -> list[dict]:
    """Every CGP-Flow configuration of ``summary`` against NGGP at the same depth and tolerance
    (configurations without an NGGP beside them are left out), in ``summary``'s order.

    Each entry holds both sides' numbers of successful trainings (``trainings``,
    ``trainings_nggp``); the mean scores (``score``, ``score_nggp``), their difference
    ``score_difference`` = CGP-Flow − NGGP and ``score_p``, the two-sided p of Welch's t-test of
    the two means over the trainings (NaN with fewer than two trainings a side); the training
    NFE, forward + backward (``nfe``, ``nfe_nggp``) and ``nfe_ratio`` = CGP-Flow / NGGP; the mean
    training CPU seconds (``cpu_seconds``), the paper's Table 2 seconds for that model and
    tolerance (``paper_seconds``, NaN where the table has none) and ``paper_ratio`` = Table 2 /
    ours (how many times ours the paper's are)."""
    out = []
    for s in summary:
        if s["model"] != "CGP-Flow":
            continue
        ng = find_config(summary, "NGGP", None, s["depth"], s["tol"])
        if ng is None:
            continue
        nfe = s["nfe_forward"] + s["nfe_backward"]
        nfe_ng = ng["nfe_forward"] + ng["nfe_backward"]
        paper = paper_seconds("CGP-Flow", s["num_modes"], s["tol"])
        n, n_ng = s["trainings"] - s["failed"], ng["trainings"] - ng["failed"]
        _, p = welch_test(s["score_mean"], s["score_std"], n, ng["score_mean"], ng["score_std"], n_ng)
        out.append({"num_modes": s["num_modes"], "depth": s["depth"], "tol": s["tol"],
                    "trainings": n, "trainings_nggp": n_ng,
                    "score": s["score_mean"], "score_sem": s["score_sem"],
                    "score_nggp": ng["score_mean"],
                    "score_difference": s["score_mean"] - ng["score_mean"], "score_p": p,
                    "nfe": nfe, "nfe_nggp": nfe_ng, "nfe_ratio": _ratio(nfe, nfe_ng),
                    "cpu_seconds": s["train_cpu_seconds"], "paper_seconds": paper,
                    "paper_ratio": _ratio(paper, s["train_cpu_seconds"])})
    return out


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b != 0 else float("nan")


def format_comparisons(comparisons: list[dict], alpha: float = 0.05) -> str:
    """One line per :func:`compare_with_nggp` entry, then counts over them: in how many the
    CGP-Flow scores higher than NGGP (and, of those with a Welch p below ``alpha``, how many
    each way) and needs fewer NFE."""
    lines = []
    for c in comparisons:
        sem = "" if not math.isfinite(c["score_sem"]) else f" ± {c['score_sem']:.2f}"
        p = "" if not math.isfinite(c["score_p"]) else f", Welch p = {c['score_p']:.2g}"
        lines.append(
            f"M={c['num_modes']} depth {c['depth']} tol {c['tol']:g} vs NGGP: score "
            f"{c['score']:.2f}{sem} (n={c['trainings']}) vs {c['score_nggp']:.2f} "
            f"(n={c['trainings_nggp']}) ({c['score_difference']:+.2f}{p}); "
            f"NFE {c['nfe']:.0f} vs {c['nfe_nggp']:.0f} ({_fmt(c['nfe_ratio'], '.2f')}x NGGP's); "
            f"CPU s {_fmt(c['cpu_seconds'], '.0f')}, Table 2 {_fmt(c['paper_seconds'], '.0f')} "
            f"({_fmt(c['paper_ratio'], '.2f')}x ours)")
    if comparisons:
        n = len(comparisons)
        higher = sum(c["score_difference"] > 0 for c in comparisons)
        fewer = sum(c["nfe_ratio"] < 1 for c in comparisons)  # NaN compares False
        significant = [c for c in comparisons if c["score_p"] < alpha]
        above = sum(c["score_difference"] > 0 for c in significant)
        tested = (f" (Welch p < {alpha:g}: {above} higher, {len(significant) - above} lower)"
                  if any(math.isfinite(c["score_p"]) for c in comparisons) else "")
        lines.append(f"CGP-Flow vs NGGP: higher score in {higher} of {n}{tested}, fewer NFE in "
                     f"{fewer} of {n}")
    return "\n".join(lines)


def remaining_estimate(todo: list[Cell], finished: list[dict]) -> dict:
    """The trainings ``todo`` still needs: ``{"trainings": n, "cpu_seconds": s}``, each counted
    at the mean CPU seconds of its configuration's ``finished`` trainings (rows of
    :func:`run_cell`), or of all of them where its configuration has none yet (NaN when nothing
    has finished)."""
    ok = [r for r in finished if math.isfinite(r.get("train_cpu_seconds", float("nan")))]
    overall = float(np.mean([r["train_cpu_seconds"] for r in ok])) if ok else float("nan")
    by_key: dict[tuple, list[float]] = {}
    for r in ok:
        by_key.setdefault((r["model"], r["num_modes"], r["depth"], r["tol"]), []).append(
            r["train_cpu_seconds"])
    total = sum(float(np.mean(by_key[c.key])) if c.key in by_key else overall for c in todo)
    return {"trainings": len(todo), "cpu_seconds": float(total)}


def time_spent(rows: list[dict]) -> dict:
    """What finished trainings (rows of :func:`run_cell`) cost, summed: ``train_cpu_seconds``
    (each training process's CPU time) and ``eval_seconds`` (each evaluation's wall time); a
    failed training's NaN counts for nothing."""
    def total(name):
        return float(sum(v for r in rows if math.isfinite(v := r.get(name, float("nan")))))
    return {"trainings": len(rows), "train_cpu_seconds": total("train_cpu_seconds"),
            "eval_seconds": total("eval_seconds")}


def training_cost_model(rows: list[dict]) -> list[dict]:
    r"""Each (model, depth)'s training CPU seconds against its training NFE, by least squares
    over the finished trainings (rows of :func:`run_cell`, every M and tolerance together):

    .. math:: t_{\mathrm{CPU}} \approx t_0 + b\,\frac{\mathrm{NFE}_{\mathrm{fwd}} + \mathrm{NFE}_{\mathrm{bwd}}}{10^6}

    ``fixed_seconds`` t₀ is what a training costs besides its solves (the OMGP bound, the
    optimiser, the rest of the graph, over the schedule's steps): no tolerance trains faster, so
    a Table 2 target under t₀ cannot be met by fewer NFE. ``seconds_per_million_nfe`` b is the
    solves' cost. Entries need three trainings with different NFE; ``r2`` is the fit's R²."""
    groups: dict[tuple, list[tuple[float, float]]] = {}
    for r in rows:
        nfe = r.get("nfe_forward", float("nan")) + r.get("nfe_backward", float("nan"))
        cpu = r.get("train_cpu_seconds", float("nan"))
        if r.get("error") is None and math.isfinite(nfe) and math.isfinite(cpu):
            groups.setdefault((r["model"], r["depth"]), []).append((nfe / 1e6, cpu))
    out = []
    for (model, depth), pts in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        nfe, cpu = np.array(pts).T
        if len(pts) < 3 or np.ptp(nfe) == 0:
            continue
        slope, fixed = np.polyfit(nfe, cpu, 1)
        resid = cpu - (fixed + slope * nfe)
        spread = float(((cpu - cpu.mean()) ** 2).sum())
        out.append({"model": model, "depth": depth, "trainings": len(pts),
                    "fixed_seconds": float(fixed), "seconds_per_million_nfe": float(slope),
                    "r2": 1.0 - float((resid ** 2).sum()) / spread if spread > 0 else 1.0})
    return out


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_summary(summary: list[dict]) -> str:
    """A plain-text table of :func:`summarise` (``failed``: trainings that failed; ``no act``:
    actions the others failed to sample in their evaluations)."""
    head = (f"{'model':10s} {'M':>2s} {'depth':>5s} {'tol':>6s} {'n':>3s} {'score':>6s} {'± std':>6s}"
            f" {'NFE fwd':>9s} {'NFE bwd':>9s} {'fwd/step':>8s} {'train s':>8s} {'CPU s':>8s}"
            f" {'failed':>6s} {'no act':>6s}")
    lines = [head]
    for s in summary:
        lines.append(
            f"{s['model']:10s} {('-' if s['num_modes'] is None else str(s['num_modes'])):>2s} "
            f"{s['depth']:5d} {s['tol']:6.0e} {s['trainings'] - s['failed']:3d} "
            f"{_fmt(s['score_mean'], '6.2f')} {_fmt(s['score_std'], '6.2f')} "
            f"{_fmt(s['nfe_forward'], '9.0f')} {_fmt(s['nfe_backward'], '9.0f')} "
            f"{_fmt(s['nfe_forward_per_step'], '8.1f')} {_fmt(s['train_seconds'], '8.1f')} "
            f"{_fmt(s.get('train_cpu_seconds'), '8.1f')} "
            f"{s['failed']:6d} {s.get('failed_actions', 0):6d}")
    return "\n".join(lines)


def format_table2(rows: list[dict]) -> str:
    """Table 2 as text (training seconds)."""
    if not rows:
        return ""
    cols = [c for c in rows[0] if c not in ("depth", "tol")]
    lines = ["Training CPU s     " + " ".join(f"{c:>8s}" for c in cols)]
    for r in rows:
        lines.append(f"depth {r['depth']} tol {r['tol']:5.0e} "
                     + " ".join(f"{_fmt(r.get(c), '8.1f'):>8s}" for c in cols))
    return "\n".join(lines)
