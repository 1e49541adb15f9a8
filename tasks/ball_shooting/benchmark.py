"""Time the ball-shooting simulator: ``python -m cgp_gpytorch_tasks.ball_shooting.benchmark``.

Reports medians over repeats of (a) batches of expert shots and of uniformly random angles
(``mujoco.rollout``, one thread) per shot, and (b) single calls of :func:`simulate_shot`.
"""

from __future__ import annotations

import argparse

import numpy as np

from ..evaluation.timing import median_wall_and_cpu as _median_time
from .expert import Expert
from .simulate import X_RANGE_CM, simulate_shot, simulate_shots


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--single", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--nthread", type=int, default=1)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    xs = rng.uniform(*X_RANGE_CM, args.batch)
    expert_a = Expert().sample(xs, rng=rng)
    random_a = rng.uniform(0, 180, args.batch)
    for name, a in (("expert actions", expert_a), ("random angles", random_a)):
        res = simulate_shots(xs, a, nthread=args.nthread)
        w, c = _median_time(lambda a=a: simulate_shots(xs, a, nthread=args.nthread), args.repeats)
        print(f"batch of {args.batch}, {name}: {1e3 * w / args.batch:.2f} ms wall, "
              f"{1e3 * c / args.batch:.2f} ms CPU per shot (mean {res.steps.mean():.0f} steps, "
              f"success {res.success_rate:.3f})")
    k = args.single

    def singles(a):
        for i in range(k):
            simulate_shot(xs[i], a[i])

    for name, a in (("expert actions", expert_a), ("random angles", random_a)):
        w, c = _median_time(lambda a=a: singles(a), args.repeats)
        print(f"single shots, {name}: {1e3 * w / k:.2f} ms wall, {1e3 * c / k:.2f} ms CPU per shot")


if __name__ == "__main__":
    main()
