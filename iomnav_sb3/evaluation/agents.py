"""Agents the evaluator runs: trained SB3 models and the reference policies ``random`` and ``oracle``.

An agent acts on a batch of environments at once: ``act(observations, episode_starts, envs)``
returns one action per environment; ``episode_starts[i]`` is True on the first step of an episode.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy

from iomnav_sb3.constants import IOM_CODES, REFERENCE_AGENTS
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.evaluation.adaptation import TentativeAdaptation
from iomnav_sb3.policies.tpn import TPNLstmPolicy
from iomnav_sb3.policies.turn_memory import TURN_MEMORY_KEY


class Agent(Protocol):
    name: str

    def act(
        self, observations: dict[str, np.ndarray], episode_starts: np.ndarray, envs: list[ObjectNavEnv]
    ) -> np.ndarray: ...


class RandomAgent:
    """Uniformly random actions (Done included), seeded."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def act(
        self, observations: dict[str, np.ndarray], episode_starts: np.ndarray, envs: list[ObjectNavEnv]
    ) -> np.ndarray:
        return self.rng.integers(envs[0].action_space.n, size=len(envs))


class OracleAgent:
    """The simulator's shortest-path action (Done where the target is visible)."""

    name = "oracle"

    def act(
        self, observations: dict[str, np.ndarray], episode_starts: np.ndarray, envs: list[ObjectNavEnv]
    ) -> np.ndarray:
        return np.array([env.optimal_action() for env in envs])


def observations_for(observation_space: spaces.Space, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``observations`` with only the keys of ``observation_space`` (a model's): a model saved before the env
    gained a key (``turn_memory``) is shown what it was trained on. ``ValueError`` naming a key it needs
    that the env does not give.

    :param observation_space: the model's observation space (a ``Dict``; another space takes them all).
    :param observations: the env's (batched) observation.
    """
    if not isinstance(observation_space, spaces.Dict):
        return observations
    missing = [key for key in observation_space.spaces if key not in observations]
    if missing:
        raise ValueError(
            f"The model reads observation key(s) {missing} that the env does not give; evaluate it with the env "
            "settings it was trained with."
        )
    return {key: observations[key] for key in observation_space.spaces}


class ModelAgent:
    """A trained SB3 model or policy (recurrent or not), deterministic by default. A policy with a tentative
    policy network (:class:`~iomnav_sb3.policies.tpn.TPNLstmPolicy`) acts through its test-time step
    (:class:`~iomnav_sb3.evaluation.adaptation.TentativeAdaptation`).

    :param model: the model, or its policy (anything with SB3's ``predict``).
    :param name: the name its reports carry.
    :param deterministic: most likely actions (the paper's protocol) or sampled ones.
    :param zero_iom_codes: show the model IOM rows with their heading codes zeroed (positions kept): with
        its other inputs unchanged, what the model's results owe to what its IOM says.
    :param zero_turn_memory: show the model a zero ``turn_memory`` observation: what its results owe to it.
    :param tpn_inner_lr: for a policy with a TPN, the test-time step's inner learning rate (None: the policy's).
    """

    def __init__(
        self,
        model: BaseAlgorithm | BasePolicy,
        name: str = "model",
        deterministic: bool = True,
        zero_iom_codes: bool = False,
        zero_turn_memory: bool = False,
        tpn_inner_lr: float | None = None,
    ) -> None:
        self.model, self.name, self.deterministic, self.zero_iom_codes = model, name, deterministic, zero_iom_codes
        self.zero_turn_memory = zero_turn_memory
        self.state: tuple[np.ndarray, ...] | None = None
        policy = getattr(model, "policy", model)
        self.adaptation = TentativeAdaptation(policy, tpn_inner_lr) if isinstance(policy, TPNLstmPolicy) else None

    def act(
        self, observations: dict[str, np.ndarray], episode_starts: np.ndarray, envs: list[ObjectNavEnv]
    ) -> np.ndarray:
        observations = observations_for(self.model.observation_space, observations)
        if self.zero_iom_codes:
            observations = {**observations, "iom": observations["iom"].copy()}
            observations["iom"][..., IOM_CODES] = 0.0
        if self.zero_turn_memory and TURN_MEMORY_KEY in observations:
            observations = {**observations, TURN_MEMORY_KEY: np.zeros_like(observations[TURN_MEMORY_KEY])}
        if self.adaptation is not None:  # envs whose episode has ended only pad the batch: no step for them
            active = np.array([not env.episode_ended for env in envs])
            actions, self.state = self.adaptation.predict(
                observations, self.state, episode_starts, self.deterministic, active
            )
        else:
            actions, self.state = self.model.predict(
                observations, state=self.state, episode_start=episode_starts, deterministic=self.deterministic
            )
        return np.asarray(actions).reshape(len(envs))


def reference_agent(name: str, seed: int = 0) -> Agent:
    """``random`` or ``oracle``."""
    if name == "random":
        return RandomAgent(seed)
    if name == "oracle":
        return OracleAgent()
    raise ValueError(f"Unknown reference agent {name!r}; choose from {REFERENCE_AGENTS}.")
