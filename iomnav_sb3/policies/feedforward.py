"""IOMMultiInputPolicy: the IOM/NTMA extractor in SB3's feed-forward actor-critic (PPO, A2C)."""

from __future__ import annotations

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule

from iomnav_sb3.policies.extractor import IOMNavExtractor
from iomnav_sb3.policies.inference import FastPredictMixin


class IOMMultiInputPolicy(FastPredictMixin, MultiInputActorCriticPolicy):
    """``MultiInputPolicy`` with :class:`IOMNavExtractor` and 64-unit actor and critic layers by default."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = IOMNavExtractor,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=dict(pi=[64], vf=[64]) if net_arch is None else net_arch,
            features_extractor_class=features_extractor_class,
            **kwargs,
        )
