"""The interface of an extractor part: one input of the fused features s_t, built from the observation
space and reading its own observation keys.

:class:`~iomnav_sb3.policies.extractor.IOMNavExtractor` concatenates its parts' outputs; the obstacle
memories and target aggregations it can use are the registries in :mod:`iomnav_sb3.policies.extractor`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from torch import nn

IOM_KEYS = ("iom", "iom_mask", "pose")  # what an obstacle memory reads
TARGET_MEMORY_KEYS = ("target_memory", "target_mask", "pose", "goal")  # what a target aggregation reads


class ExtractorPart(nn.Module):
    """A module whose ``forward`` takes the observation entries named by :attr:`keys`, in that order, and
    returns (B, :attr:`out_dim`).

    Subclasses set ``keys``, set ``self.out_dim`` in ``__init__``, and override :meth:`from_space` where
    their sizes come from the observation space.
    """

    keys: ClassVar[tuple[str, ...]] = ()
    out_dim: int

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> ExtractorPart:
        """The part for ``observation_space``.

        :param observation_space: the env's Dict observation space.
        :param kwargs: the part's own options (sizes of its layers).
        """
        return cls(**kwargs)

    def read(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        """The part's output for a batch of observations (it takes only its own keys)."""
        return self(*(observations[key] for key in self.keys))


class HeadingFeatures(ExtractorPart):
    """sin and cos of the agent's yaw: without them nothing but the IOM tells the network which way it faces."""

    keys = ("pose",)

    def __init__(self) -> None:
        super().__init__()
        self.out_dim = 2

    def forward(self, pose: th.Tensor) -> th.Tensor:
        yaw = pose[..., 2:3]
        return th.cat((th.sin(yaw), th.cos(yaw)), -1)
