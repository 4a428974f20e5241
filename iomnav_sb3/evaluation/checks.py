"""Checks of a trained model beside the paper's protocol: sampled actions, the IOM codes zeroed, and the
turn memory zeroed.

The protocol's deterministic policy can sit in a fixed point (pushing into the same obstacle, or
spinning); sampled actions show how much of its failure that is. Zeroing the IOM's heading codes at
test, everything else unchanged, shows whether the model uses what its IOM says; zeroing its
``turn_memory`` observation, whether it uses that to stop turning in place (spinning comes back).
"""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from iomnav_sb3.evaluation.agents import ModelAgent
from iomnav_sb3.evaluation.evaluator import evaluate

CHECKS = ("sampled", "iom_zeroed", "turn_memory_zeroed")


def uses_obstacle_memory(model: BaseAlgorithm) -> bool:
    """Whether the model's features extractor reads the IOM (an IOM or grid-map encoder)."""
    return getattr(model.policy.features_extractor, "obstacle_memory", None) is not None


def uses_turn_memory(model: BaseAlgorithm) -> bool:
    """Whether the model's features extractor reads the ``turn_memory`` observation."""
    return getattr(model.policy.features_extractor, "turn_memory", None) is not None


def run_checks(
    model: BaseAlgorithm, split: str, per_room_type: int, env_kwargs: dict[str, Any] | None = None, seed: int = 0
) -> dict[str, dict[str, float]]:
    """One protocol run (the episode list of ``seed``) per check: ``sampled`` (actions drawn, torch seeded
    by ``seed``), for a model that reads the IOM, ``iom_zeroed`` (deterministic, codes zeroed), and for one
    that reads the turn memory, ``turn_memory_zeroed`` (deterministic, that observation zeroed). Returns
    each check's overall figures."""
    agents = {"sampled": lambda: ModelAgent(model, "sampled", deterministic=False)}
    if uses_obstacle_memory(model):
        agents["iom_zeroed"] = lambda: ModelAgent(model, "iom_zeroed", zero_iom_codes=True)
    if uses_turn_memory(model):
        agents["turn_memory_zeroed"] = lambda: ModelAgent(model, "turn_memory_zeroed", zero_turn_memory=True)
    results = {}
    for name, factory in agents.items():
        th.manual_seed(seed)
        results[name] = evaluate(factory, split, per_room_type, repeats=1, seed=seed, env_kwargs=env_kwargs)["mean"]
    return results
