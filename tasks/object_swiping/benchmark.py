"""Time the object-swiping simulator: ``python -m tasks.object_swiping.benchmark``.

Reports medians over repeats of the CPU and wall time (a) per swipe step of :func:`simulate_swipe`
from the initial layout, for expert and uniformly random actions, with and without MuJoCo's island
sleeping, and (b) per episode of the Gymnasium environment driven by the expert, with the mean
score.
"""

from __future__ import annotations

import argparse

import numpy as np

from ..evaluation.timing import median_wall_and_cpu as _median_time
from .env import ObjectSwipingEnv
from .expert import Expert
from .simulate import ACTION_RANGE_CM, INITIAL_POSITIONS_CM, simulate_swipe


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="swipe steps per repeat")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    state = np.array(INITIAL_POSITIONS_CM).reshape(-1)
    expert_a = Expert(seed=0).sample(np.tile(state, (args.steps, 1)))
    random_a = rng.uniform(*ACTION_RANGE_CM, (args.steps, 2))
    simulate_swipe(state, expert_a[0])  # compile the model outside the timings
    for sleep in (True, False):
        for name, acts in (("expert actions", expert_a), ("random actions", random_a)):
            def steps(acts=acts, sleep=sleep):
                for a in acts:
                    simulate_swipe(state, a, sleep=sleep)

            w, c = _median_time(steps, args.repeats)
            print(f"swipe step, {name}, sleep={sleep}: {1e3 * w / args.steps:.1f} ms wall, "
                  f"{1e3 * c / args.steps:.1f} ms CPU per step")
    for sleep in (True, False):
        env = ObjectSwipingEnv(sleep=sleep)
        expert = Expert(seed=1)
        scores: list[float] = []

        def episodes(env=env, expert=expert, scores=scores):
            for _ in range(args.episodes):
                obs, _ = env.reset()
                done = False
                while not done:
                    obs, _, done, _, info = env.step(expert(obs))
                scores.append(info["score"])

        w, c = _median_time(episodes, args.repeats)
        print(f"episode (expert, env), sleep={sleep}: {1e3 * w / args.episodes:.0f} ms wall, "
              f"{1e3 * c / args.episodes:.0f} ms CPU per episode, mean score "
              f"{np.mean(scores):.2f}/5")


if __name__ == "__main__":
    main()
