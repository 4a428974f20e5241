"""Single-process speed of ObjectNav-IOM-v0 on the embedded backend (memories and observation
included) and the one-off scene precompute time. Goal: >= 20,000 steps/s on one core.

    python benchmarks/env_speed.py --steps 100000
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import iomnav_sb3  # noqa: E402,F401  (registers the environments)
from iomnav_sb3.envs.scenes import split_scenes  # noqa: E402
from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene  # noqa: E402


def precompute_seconds(scenes: list[str]) -> dict[str, float]:
    """Seconds to compile each scene from scratch (the in-process cache is cleared first)."""
    load_scene.cache_clear()
    seconds = {}
    for name in scenes:
        start = time.perf_counter()
        load_scene(name, SimulatorConfig())
        seconds[name] = time.perf_counter() - start
    return seconds


def steps_per_second(env: gym.Env, steps: int, seed: int) -> float:
    """Random-action steps per second, resets included; scenes are compiled before timing."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(env.action_space.n, size=steps)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scenes = split_scenes("train")
    compile_times = precompute_seconds(scenes)
    values = np.array(list(compile_times.values()))
    print(
        f"scene precompute: {len(values)} iTHOR train scenes, mean {values.mean():.3f} s, max {values.max():.3f} s, total {values.sum():.1f} s"
    )
    apartments = precompute_seconds(split_scenes("train", "robothor")[:5])
    print(f"scene precompute: 5 RoboTHOR apartments, mean {np.mean(list(apartments.values())):.3f} s")
    for env_id in ("ObjectNav-IOM-v0", "ObjectNav-IOM-RoboTHOR-v0"):
        env = gym.make(env_id, scenes=scenes if env_id == "ObjectNav-IOM-v0" else list(apartments))
        env.unwrapped.load_scenes()  # compile outside the timed loop
        wrapped = steps_per_second(env, args.steps, args.seed)
        raw = steps_per_second(env.unwrapped, args.steps, args.seed)
        print(
            f"{env_id}: {wrapped:,.0f} steps/s through gym.make, {raw:,.0f} steps/s unwrapped "
            f"({wrapped / 20_000:.2f}x / {raw / 20_000:.2f}x the 20,000 steps/s goal)"
        )


if __name__ == "__main__":
    main()
