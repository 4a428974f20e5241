"""The turn memory's encoder (ours, not the paper's): what the agent did at its current cell.

Neither the IOM nor the target memory changes while the agent turns in place, so a policy that reads
only them (and its LSTM) cannot tell its first turn at a cell from its twentieth: the deterministic
protocol's policy then spins until the step limit. The env's ``turn_memory`` observation (see
:class:`~iomnav_sb3.envs.memories.TurnMemory`) says which headings were already faced at the current
cell, how many turns were made there, how many steps have passed since the last successful move and
how often the cell was visited; this module embeds it.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from iomnav_sb3.policies.parts import ExtractorPart

TURN_MEMORY_KEY = "turn_memory"


class TurnMemoryEncoder(ExtractorPart):
    """Linear + ReLU over the ``turn_memory`` observation.

    :param input_dim: size of the ``turn_memory`` observation.
    :param out_dim: size of the embedding.
    """

    keys = (TURN_MEMORY_KEY,)

    def __init__(self, input_dim: int, out_dim: int = 16) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.layer = nn.Linear(input_dim, out_dim)

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> TurnMemoryEncoder:
        return cls(observation_space[TURN_MEMORY_KEY].shape[0], **kwargs)

    def forward(self, turn_memory: th.Tensor) -> th.Tensor:
        return th.relu(self.layer(turn_memory))
