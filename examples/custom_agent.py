"""Our IOM + NTMA features extractor inside any SB3 agent for discrete actions.

    python examples/custom_agent.py --algo dqn --timesteps 20000

``IOMNavExtractor`` is an SB3 ``BaseFeaturesExtractor`` for the env's Dict observation: give it to a
stock ``MultiInputPolicy`` (``MultiInputLstmPolicy`` for RecurrentPPO) through ``policy_kwargs``.
This skips the imitation pre-training of ``iomnav train``, so expect a low SR for a long time.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import torch as th
from sb3_contrib import QRDQN, RecurrentPPO
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm

import iomnav_sb3  # noqa: F401  (registers ObjectNav-IOM-v0)
from iomnav_sb3.policies import IOMNavExtractor

EXTRACTOR = dict(
    features_extractor_class=IOMNavExtractor,
    features_extractor_kwargs=dict(obstacle_memory="iom", target_aggregation="ntma"),
)
# algo: (class, policy, settings); replay buffers kept small: each observation is ~650 floats.
AGENTS: dict[str, tuple[type[BaseAlgorithm], str, dict[str, Any]]] = {
    "ppo": (PPO, "MultiInputPolicy", dict(n_steps=128, batch_size=64)),
    "a2c": (A2C, "MultiInputPolicy", dict(n_steps=16)),
    "dqn": (DQN, "MultiInputPolicy", dict(buffer_size=20_000, learning_starts=500, train_freq=4)),
    "qrdqn": (QRDQN, "MultiInputPolicy", dict(buffer_size=20_000, learning_starts=500, train_freq=4)),
    "recurrent_ppo": (RecurrentPPO, "MultiInputLstmPolicy", dict(n_steps=128, batch_size=64)),
}


def make_agent(algo: str, env: gym.Env | str = "ObjectNav-IOM-v0", seed: int = 0, **overrides: Any) -> BaseAlgorithm:
    """An SB3 agent whose policy reads observations through ``IOMNavExtractor``.

    :param algo: one of ``AGENTS``.
    :param env: an env or a registered id.
    :param seed: the agent's seed.
    :param overrides: algorithm settings replacing ``AGENTS[algo]``'s.
    """
    cls, policy, settings = AGENTS[algo]
    return cls(policy, env, policy_kwargs=EXTRACTOR, seed=seed, device="cpu", **{**settings, **overrides})


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", default="dqn", choices=sorted(AGENTS), help="the SB3 agent (default: dqn)")
    parser.add_argument("--timesteps", type=int, default=20_000, help="training steps (default: 20000)")
    parser.add_argument(
        "--out", default="runs/custom_agent.zip", help="where to save the model (default: runs/custom_agent.zip)"
    )
    args = parser.parse_args(argv)
    th.set_num_threads(1)  # one thread trains fastest on small CPUs
    overrides = {"learning_starts": min(500, args.timesteps // 2)} if "learning_starts" in AGENTS[args.algo][2] else {}
    model = make_agent(args.algo, **overrides)
    model.learn(args.timesteps)
    model.save(args.out)
    env = gym.make("ObjectNav-IOM-v0", split="val")
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    print(f"Saved {args.out}; first action on a val episode: {int(action)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
