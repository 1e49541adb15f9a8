"""Time the object-swiping simulator: ``python -m cgp_gpytorch_tasks.object_swiping.benchmark``.

Reports medians over repeats of the CPU and wall time (a) per swipe step of :func:`simulate_swipe`
from the initial layout, for expert and uniformly random actions, with and without MuJoCo's island
sleeping, (b) per episode of the Gymnasium environment driven by the expert, with the mean
score, and (c) the score of uniformly random actions over ``--random-episodes`` episodes (batched
in one rollout per step), with its standard error, for the layout as built and rotated against the
action square (TASKS.md quotes ≈ 2.05/5 from a prototype; we measure ≈ 1.87 ± 0.06 whatever the
rotation, so the layout's orientation is not the difference).
"""

from __future__ import annotations

import argparse

import numpy as np

from ..evaluation.timing import median_wall_and_cpu as _median_time
from .env import ObjectSwipingEnv
from .expert import Expert
from .simulate import ACTION_RANGE_CM, INITIAL_POSITIONS_CM, simulate_swipe, simulate_swipes


def random_action_score(episodes: int, seed: int = 0, rotation_deg: float = 0.0) -> tuple[float, float]:
    """Mean score and its standard error of ``episodes`` five-step episodes with actions uniform
    on the action square, the square rotated by ``rotation_deg`` against the objects' layout."""
    rng = np.random.default_rng(seed)
    positions = np.tile(np.asarray(INITIAL_POSITIONS_CM, float).reshape(1, -1, 2), (episodes, 1, 1))
    remaining = np.ones(positions.shape[:2], bool)
    c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
    rotation = np.array([[c, -s], [s, c]])
    score = np.zeros(episodes)
    for _ in range(5):
        actions = rng.uniform(*ACTION_RANGE_CM, (episodes, 2)) @ rotation.T
        result = simulate_swipes(positions, actions, remaining)
        score += result.fallen.sum(-1)
        positions, remaining = result.positions.copy(), result.remaining.copy()
    return float(score.mean()), float(score.std(ddof=1) / np.sqrt(episodes))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="swipe steps per repeat")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--random-episodes", type=int, default=300,
                    help="episodes of uniformly random actions for the random score (0: skip)")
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

    if args.random_episodes > 0:
        for rotation in (0.0, 18.0, 36.0, 54.0):  # the layout repeats every 72°, the square every 90°
            mean, se = random_action_score(args.random_episodes, seed=0, rotation_deg=rotation)
            print(f"random actions, square rotated {rotation:4.0f}°: score {mean:.3f} ± {se:.3f}/5 "
                  f"({args.random_episodes} episodes)")


if __name__ == "__main__":
    main()
