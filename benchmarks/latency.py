"""Per-decision latency of a model's ``predict`` at batch 1 (shared by train_speed.py and speed.py; it
imports nothing of iomnav_sb3, so it times any version of it)."""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np


def inference_latency_ms(model: Any, env: gym.Env, episodes: int = 5, warmup: int = 1100) -> tuple[float, float]:
    """Median and best over ``episodes`` of the mean wall time of one ``predict`` call (batch 1,
    deterministic, recurrent state carried) on an episode's observations, recorded beforehand so that
    only ``predict`` is timed; episode ``i`` is reset with seed ``i``. First ``warmup`` calls on one
    observation: a long-running agent's steady state (IOMLstmPolicy's step is traced after 50 calls,
    policies/traced.py; 1,100 for the older trees, whose traces switched to TorchScript's optimiser after
    1,000 calls). The model is shown the keys of its own observation space, as the evaluator shows it (a
    model saved before the env gained a key reads without it)."""
    keys = list(getattr(model.observation_space, "spaces", ()))

    def shown(obs: Any) -> Any:
        return {key: obs[key] for key in keys} if keys else obs

    obs = shown(env.reset(seed=0)[0])
    for _ in range(warmup):
        model.predict(obs, episode_start=np.ones(1, bool), deterministic=True)
    means = []
    for episode in range(episodes):
        obs = shown(env.reset(seed=episode)[0])
        observations, state, done = [], None, False
        while not done:
            observations.append(obs)
            action, state = model.predict(
                obs, state=state, episode_start=np.array([len(observations) == 1]), deterministic=True
            )
            obs, _, terminated, truncated, _ = env.step(int(action))
            obs, done = shown(obs), terminated or truncated
        state, begin = None, time.perf_counter()
        for step, obs in enumerate(observations):
            _, state = model.predict(obs, state=state, episode_start=np.array([step == 0]), deterministic=True)
        means.append((time.perf_counter() - begin) / len(observations) * 1e3)
    return float(np.median(means)), min(means)
