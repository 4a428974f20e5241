"""Where a model's collisions come from: ``python scripts/collision_sources.py RUN [--split val]
[--episodes 100]``.

Plays ``--episodes`` episodes per room type of the split's first episode list (seed 0) with the model's
most likely actions and prints the collisions per room type, how many episodes had 0, 1, ... of them,
and each episode with ``--loop`` or more (room type, scene, target, ending, count, and its actions: one
letter each, lower case where the action collided: M MoveAhead, L/R RotateLeft/Right, D/U LookDown/Up,
S Done). A mean over episodes can be made by a few push loops rather than by many single bumps.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np
import torch as th

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.evaluation.episodes import evaluation_episodes
from iomnav_sb3.training.trainer import load_run_model

LETTERS = "MLRDUS"  # by action index


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run folder")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--episodes", type=int, default=100, help="episodes per room type")
    parser.add_argument("--loop", type=int, default=5, help="list the episodes with at least this many collisions")
    args = parser.parse_args()
    th.set_num_threads(1)
    model, env_kwargs, _ = load_run_model(args.run)
    keys = list(model.observation_space.spaces)
    episodes = evaluation_episodes(args.split, per_room_type=args.episodes, seed=0, env_kwargs=env_kwargs)
    env = ObjectNavEnv(**{**env_kwargs, "split": args.split})
    by_room: collections.Counter[str] = collections.Counter()
    by_count: collections.Counter[int] = collections.Counter()
    loops = []
    for spec in episodes:
        obs, _ = env.reset(options=spec.reset_options())
        state, done, actions, collisions, info = None, False, [], 0, {}
        while not done:
            action, state = model.predict(
                {key: obs[key] for key in keys}, state, episode_start=np.array([not actions]), deterministic=True
            )
            obs, _, terminated, truncated, info = env.step(int(action))
            done, collisions = terminated or truncated, collisions + info["collided"]
            actions.append(LETTERS[int(action)].lower() if info["collided"] else LETTERS[int(action)])
        by_room[spec.room_type] += collisions
        by_count[collisions] += 1
        if collisions >= args.loop:
            ending = info["episode_metrics"]["ending"]
            loops.append(f"{spec.room_type} {spec.scene} {spec.target} {ending} {collisions} {''.join(actions)}")
    total = sum(by_room.values())
    print(f"{total} collisions in {len(episodes)} episodes ({total / len(episodes):.3f} per episode)")
    print("by room type:", dict(by_room))
    print("episodes by their collisions:", dict(sorted(by_count.items())))
    print(f"episodes with {args.loop} or more:", *loops, sep="\n")


if __name__ == "__main__":
    main()
