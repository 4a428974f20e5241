"""How hard the embedded task is: a uniformly random policy's success rate and the distribution of
optimal lengths L* on a split (AI2-THOR: random SR under 10%, many episodes with L* >= 5).

    python benchmarks/task_difficulty.py --split test --episodes 1000
"""

from __future__ import annotations

import argparse

import numpy as np

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.metrics import LONG_EPISODE, summarize


def random_rollouts(env: ObjectNavEnv, episodes: int, seed: int) -> list[dict]:
    """Episode metrics of a uniformly random policy over ``episodes`` seeded episodes."""
    rng = np.random.default_rng(seed)
    results = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        while True:
            _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            if terminated or truncated:
                results.append(info["episode_metrics"])
                break
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--split", default="test")
    parser.add_argument("--dataset", default="ithor")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = ObjectNavEnv(dataset=args.dataset, split=args.split)
    episodes = random_rollouts(env, args.episodes, args.seed)
    summary = summarize(episodes)
    lengths = np.array([e["optimal_length"] for e in episodes])
    print(f"{args.dataset} {args.split}: {len(episodes)} episodes of a uniformly random policy")
    print(f"random policy SR: {100 * summary['sr']:.2f}%  SPL: {100 * summary['spl']:.2f}%")
    print(f"episodes with L* >= {LONG_EPISODE}: {100 * np.mean(lengths >= LONG_EPISODE):.1f}%")
    print(f"L*: mean {lengths.mean():.2f}, median {np.median(lengths):.0f}, max {lengths.max()}")
    edges = [2, 3, 5, 8, 12, 20, 30, 50, 1000]
    counts = np.histogram(lengths, bins=edges)[0]
    for low, high, count in zip(edges, edges[1:], counts):
        print(f"  L* in [{low:>2}, {high:>4}): {count:5d} {'#' * int(60 * count / len(lengths))}")
    for room in sorted({e["room_type"] for e in episodes}):
        subset = summarize(e for e in episodes if e["room_type"] == room)
        print(
            f"  {room:12s} random SR {100 * subset['sr']:.1f}%  L*>=5 share {100 * subset['episodes_long'] / subset['episodes']:.0f}%"
        )


if __name__ == "__main__":
    main()
