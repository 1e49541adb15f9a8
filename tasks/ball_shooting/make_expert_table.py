"""Sweep the simulator for the expert's successful launch-angle intervals and write the table.

Run ``python -m cgp_gpytorch_tasks.ball_shooting.make_expert_table`` (about 2 CPU-minutes with the defaults:
61 start positions x 701 angles, then bisection of every interval edge).  Writes
``tasks/ball_shooting/expert_table.json`` (or ``--out``), which :class:`cgp_gpytorch_tasks.ball_shooting.expert.Expert`
loads.

For every start x0 on the grid, all angles of the angle grid are shot; consecutive successful
angles with the same path label are merged into one interval ``[lo_grid, hi_grid]`` (first and last
successful grid angle).  Each edge is then refined by bisection between the last failing and the
first succeeding grid angle (``refine_iters`` halvings, success *with the same label* counting as
inside) and stored as ``lo``/``hi``.  ``grid`` stores the raw sweep, one string per x0 with one
character per angle: ``.`` failure, ``R``/``L``/``D`` success on that path, ``o`` success on another.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from .simulate import (
    ANGLE_RANGE_DEG,
    HORIZON_S,
    SHOT_SPEED,
    STOP_SPEED,
    X_RANGE_CM,
    simulate_shots,
)

DEFAULT_TABLE_PATH = pathlib.Path(__file__).with_name("expert_table.json")
_CHAR = {"R": "R", "L": "L", "D": "D", "other": "o"}


def merge_intervals(angles: np.ndarray, success: np.ndarray, paths: np.ndarray) -> list[dict]:
    """Merge consecutive successful grid angles with the same path label into intervals.

    :param angles: ``[K]`` increasing angle grid (degrees).
    :param success: ``[K]`` bool.
    :param paths: ``[K]`` path labels.
    :returns: list of ``{"path", "lo_grid", "hi_grid", "n_grid", "i_lo", "i_hi"}`` in angle order.
    """
    out: list[dict] = []
    k = 0
    n = len(angles)
    while k < n:
        if not success[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and success[j + 1] and paths[j + 1] == paths[k]:
            j += 1
        out.append(
            {
                "path": str(paths[k]),
                "lo_grid": float(angles[k]),
                "hi_grid": float(angles[j]),
                "n_grid": int(j - k + 1),
                "i_lo": int(k),
                "i_hi": int(j),
            }
        )
        k = j + 1
    return out


def _refine_edges(x0s, inside, outside, paths, iters, sim_kwargs) -> np.ndarray:
    """Bisect between ``inside`` (success on ``paths``) and ``outside`` angles, all edges at once."""
    inside = np.array(inside, dtype=float)
    outside = np.array(outside, dtype=float)
    paths = np.asarray(paths)
    for _ in range(iters):
        mid = 0.5 * (inside + outside)
        res = simulate_shots(x0s, mid, **sim_kwargs)
        ok = res.success & (res.path == paths)
        inside = np.where(ok, mid, inside)
        outside = np.where(ok, outside, mid)
    return inside


def compute_table(
    n_x: int = 61,
    n_angles: int = 701,
    x_range: tuple[float, float] = X_RANGE_CM,
    angle_range: tuple[float, float] = ANGLE_RANGE_DEG,
    refine_iters: int = 10,
    nthread: int = 1,
    verbose: bool = True,
) -> dict:
    """Run the sweep and return the table as a JSON-ready dict (see the module docstring)."""
    if n_x < 2:
        raise ValueError(f"n_x must be >= 2, got {n_x}")
    if n_angles < 2:
        raise ValueError(f"n_angles must be >= 2, got {n_angles}")
    if refine_iters < 0:
        raise ValueError(f"refine_iters must be >= 0, got {refine_iters}")
    xs = np.linspace(*x_range, n_x)
    angles = np.linspace(*angle_range, n_angles)
    sim_kwargs = {"nthread": nthread}
    t0 = time.process_time()
    w0 = time.perf_counter()
    res = simulate_shots(np.repeat(xs, n_angles), np.tile(angles, n_x), **sim_kwargs)
    succ = res.success.reshape(n_x, n_angles)
    path = res.path.reshape(n_x, n_angles)
    sweep_cpu = time.process_time() - t0
    if verbose:
        print(f"sweep: {n_x * n_angles} shots, {sweep_cpu:.1f} s CPU, "
              f"{time.perf_counter() - w0:.1f} s wall")

    per_x = [merge_intervals(angles, succ[i], path[i]) for i in range(n_x)]
    step = angles[1] - angles[0]
    # edges to refine: (row, interval index, "lo"/"hi")
    ex, ins, outs, ps, keys = [], [], [], [], []
    for i, ivs in enumerate(per_x):
        for j, iv in enumerate(ivs):
            iv["lo"], iv["hi"] = iv["lo_grid"], iv["hi_grid"]
            if iv["i_lo"] > 0:
                ex.append(xs[i]), ins.append(iv["lo_grid"]), outs.append(iv["lo_grid"] - step)
                ps.append(iv["path"]), keys.append((i, j, "lo"))
            if iv["i_hi"] < n_angles - 1:
                ex.append(xs[i]), ins.append(iv["hi_grid"]), outs.append(iv["hi_grid"] + step)
                ps.append(iv["path"]), keys.append((i, j, "hi"))
    if keys and refine_iters:
        refined = _refine_edges(np.array(ex), ins, outs, ps, refine_iters, sim_kwargs)
        for (i, j, which), val in zip(keys, refined, strict=True):
            per_x[i][j][which] = float(val)
    for ivs in per_x:
        for iv in ivs:
            del iv["i_lo"], iv["i_hi"]
            iv["lo"], iv["hi"] = round(iv["lo"], 5), round(iv["hi"], 5)
            iv["lo_grid"], iv["hi_grid"] = round(iv["lo_grid"], 5), round(iv["hi_grid"], 5)
    total_cpu = time.process_time() - t0
    if verbose:
        print(f"refinement: {len(keys)} edges x {refine_iters} bisections; total {total_cpu:.1f} s CPU")

    grid = [
        "".join(_CHAR[p] if s else "." for s, p in zip(succ[i], path[i], strict=True))
        for i in range(n_x)
    ]
    return {
        "description": "Successful launch-angle intervals (degrees) of the ball-shooting task per "
        "start x (cm); see tasks/ball_shooting/make_expert_table.py",
        "settings": {
            "n_x": n_x,
            "n_angles": n_angles,
            "x_range_cm": list(map(float, x_range)),
            "angle_range_deg": list(map(float, angle_range)),
            "refine_iters": refine_iters,
            "speed_m_s": SHOT_SPEED,
            "horizon_s": HORIZON_S,
            "stop_speed_m_s": STOP_SPEED,
            "model": "ball_shooting.xml",
            "sweep_cpu_s": round(sweep_cpu, 1),
            "total_cpu_s": round(total_cpu, 1),
        },
        "x0": [round(float(x), 6) for x in xs],
        "intervals": per_x,
        "grid": grid,
    }


def write_table(table: dict, path: str | pathlib.Path = DEFAULT_TABLE_PATH) -> pathlib.Path:
    path = pathlib.Path(path)
    with open(path, "w") as f:
        json.dump(table, f, indent=1)
        f.write("\n")
    return path


def format_table(table: dict, xs=(0.0, 5.0, 10.0, 15.0)) -> str:
    """Human-readable rows ``x0: path lo-hi, ...`` for the given start positions."""
    lines = []
    for x in xs:
        i = int(np.argmin(np.abs(np.asarray(table["x0"]) - x)))
        parts = [f"{iv['path']} {iv['lo']:.1f}-{iv['hi']:.1f} ({iv['hi'] - iv['lo']:.1f})"
                 for iv in table["intervals"][i]]
        lines.append(f"x0 = {table['x0'][i]:6.2f}: " + ", ".join(parts))
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-x", type=int, default=61, help="start positions on [-15, 15] cm")
    ap.add_argument("--n-angles", type=int, default=701, help="angles on [0, 180] degrees")
    ap.add_argument("--refine-iters", type=int, default=10, help="bisection steps per edge")
    ap.add_argument("--nthread", type=int, default=1, help="mujoco.rollout threads")
    ap.add_argument("--out", default=str(DEFAULT_TABLE_PATH), help="output JSON path")
    args = ap.parse_args(argv)
    table = compute_table(args.n_x, args.n_angles, refine_iters=args.refine_iters,
                          nthread=args.nthread)
    path = write_table(table, args.out)
    print(format_table(table, xs=(0.0, 2.5, 4.0, 4.5, 5.0, 7.5, 8.0, 10.0, 15.0, -5.0)))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
