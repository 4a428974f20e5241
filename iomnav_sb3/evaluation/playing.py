"""The batched episode loop shared by the evaluation, imitation's expert episodes and DAgger's learner
episodes: envs act together as one batch, each taking the next episode of a list when its own ends."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.evaluation.agents import Agent


@dataclass(frozen=True)
class PlayedEpisode:
    """One finished episode.

    :param index: its position in the list of episodes played.
    :param info: the info dict of its last step (``episode_metrics`` among it).
    :param observations: with ``record``: each key's observations before every step, stacked (T, ...).
    :param labels: with ``label``: the label of each of those steps (T,).
    """

    index: int
    info: dict[str, Any]
    observations: dict[str, np.ndarray] | None = None
    labels: np.ndarray | None = None


def play_episodes(
    agent: Agent,
    envs: list[ObjectNavEnv],
    resets: list[dict[str, Any]],
    record: bool = False,
    label: Callable[[ObjectNavEnv], int] | None = None,
) -> Iterator[PlayedEpisode]:
    """Play one episode per entry of ``resets`` (the keyword arguments of its ``env.reset``) with
    ``agent``, the first ``len(resets)`` of ``envs`` acting as one batch; yields each episode as it
    ends (not in list order: sort by ``index``).

    An env whose list has run out idles: its last observation only pads the agent's batch.

    :param agent: acts on the batch (``episode_starts`` True on each episode's first step).
    :param envs: the envs; an episode's result does not depend on which one plays it.
    :param resets: one ``reset`` keyword dict per episode (``seed``, ``options``).
    :param record: keep the observations of every step.
    :param label: a label computed from each env before its step (e.g. ``ObjectNavEnv.optimal_action``).
    """
    envs = envs[: len(resets)]
    queue = iter(enumerate(resets))
    assigned: list[int | None] = [None] * len(envs)  # the episode each env plays; None: idle
    observations: list[dict[str, np.ndarray]] = [{} for _ in envs]
    steps: list[list[dict[str, np.ndarray]]] = [[] for _ in envs]
    labels: list[list[int]] = [[] for _ in envs]
    starts = np.zeros(len(envs), dtype=bool)

    def start_next(slot: int) -> None:
        item = next(queue, None)
        assigned[slot] = None if item is None else item[0]
        if item is not None:
            observations[slot], _ = envs[slot].reset(**item[1])
            starts[slot] = True

    for slot in range(len(envs)):
        start_next(slot)
    while any(index is not None for index in assigned):
        # np.array of same-shape arrays stacks them as np.stack does (measured here: a third of its time for 16)
        batch = {key: np.array([obs[key] for obs in observations]) for key in observations[0]}
        actions = agent.act(batch, starts.copy(), envs)
        starts[:] = False
        for slot, env in enumerate(envs):
            if assigned[slot] is None:
                continue
            if record:
                steps[slot].append(observations[slot])
            if label is not None:
                labels[slot].append(label(env))
            observations[slot], _, terminated, truncated, info = env.step(int(actions[slot]))
            if terminated or truncated:
                yield PlayedEpisode(
                    assigned[slot],
                    info,
                    {key: np.stack([obs[key] for obs in steps[slot]]) for key in steps[slot][0]} if record else None,
                    np.array(labels[slot]) if label is not None else None,
                )
                steps[slot], labels[slot] = [], []
                start_next(slot)
