"""IOMNavExtractor: s_t = ReLU(cat(image, weighted objects, M_t, F_t) W_a) for the IOM observation Dict."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from iomnav_sb3.checks import check_choice
from iomnav_sb3.policies.grid_map import GridMapEncoder
from iomnav_sb3.policies.image import ImageEncoder
from iomnav_sb3.policies.iom import EgocentricIOMEncoder, IOMEncoder
from iomnav_sb3.policies.mean_memory import MeanMemory
from iomnav_sb3.policies.ntma import NTMA
from iomnav_sb3.policies.objects import ObjectAttention
from iomnav_sb3.policies.tamsa import TAMSA

OBSTACLE_MEMORIES = ("iom", "grid_map", "none")
TARGET_AGGREGATIONS = ("ntma", "mean", "tamsa", "none")
IOM_ENCODINGS = ("egocentric", "paper")


class IOMNavExtractor(BaseFeaturesExtractor):
    """Features for the IOM observation Dict (keys image, objects, iom, iom_mask, target_memory, target_mask,
    pose, goal).

    s_t = ReLU(cat(image embedding, weighted object embedding, M_t, F_t, heading) W_a); a part set to
    ``"none"`` is left out of the concatenation. Filled rows come from ``iom_mask`` and ``target_mask``.

    :param observation_space: the env's Dict observation space; sizes are read from it.
    :param features_dim: size of s_t.
    :param obstacle_memory: ``"iom"`` (paper), ``"grid_map"`` (40x40 grid + CNN) or ``"none"``.
    :param target_aggregation: ``"ntma"`` (paper), ``"mean"`` (baseline), ``"tamsa"`` or ``"none"``.
    :param iom_encoding: with ``obstacle_memory="iom"``: ``"egocentric"`` (ours: rows in the agent's frame,
        order-free pooling, the current cell's codes) or ``"paper"`` (eqs. 4-5); see :mod:`~iomnav_sb3.policies.iom`.
    :param heading_features: append sin and cos of the agent's yaw to the fused input (every variant alike:
        without it, nothing but the IOM tells the network which way it faces).
    :param image_dim: size of the image embedding.
    :param object_dim: size of the weighted object embedding.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        features_dim: int = 128,
        obstacle_memory: str = "iom",
        target_aggregation: str = "ntma",
        iom_encoding: str = "egocentric",
        heading_features: bool = True,
        image_dim: int = 64,
        object_dim: int = 64,
    ) -> None:
        check_choice("obstacle_memory", obstacle_memory, OBSTACLE_MEMORIES)
        check_choice("target_aggregation", target_aggregation, TARGET_AGGREGATIONS)
        check_choice("iom_encoding", iom_encoding, IOM_ENCODINGS)
        super().__init__(observation_space, features_dim)
        num_categories = observation_space["goal"].shape[0]
        self.image = ImageEncoder(observation_space["image"].shape, image_dim)
        self.objects = ObjectAttention(num_categories, observation_space["objects"].shape[1], object_dim)
        self.obstacle_memory = {
            "iom": lambda: (
                EgocentricIOMEncoder() if iom_encoding == "egocentric" else IOMEncoder(*observation_space["iom"].shape)
            ),
            "grid_map": GridMapEncoder,
            "none": lambda: None,
        }[obstacle_memory]()
        self.target_memory = {
            "ntma": lambda: NTMA(num_categories, observation_space["pose"].shape[0]),
            "mean": MeanMemory,
            "tamsa": TAMSA,
            "none": lambda: None,
        }[target_aggregation]()
        parts = (self.image, self.objects, self.obstacle_memory, self.target_memory)
        self.heading_features = heading_features
        fused_dim = sum(part.out_dim for part in parts if part is not None) + 2 * heading_features
        self.fuse = nn.Linear(fused_dim, features_dim)  # W_a

    @property
    def attention(self) -> th.Tensor | None:
        """NTMA's last weight map over the target-memory rows (B, tau), or None for other aggregations."""
        return self.target_memory.last_attention if isinstance(self.target_memory, NTMA) else None

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        goal, pose = observations["goal"], observations["pose"]
        parts = [self.image(observations["image"]), self.objects(observations["objects"], goal)]
        if self.obstacle_memory is not None:
            parts.append(self.obstacle_memory(observations["iom"], observations["iom_mask"], pose))
        if self.target_memory is not None:
            parts.append(self.target_memory(observations["target_memory"], observations["target_mask"], pose, goal))
        if self.heading_features:
            parts.extend((th.sin(pose[:, 2:3]), th.cos(pose[:, 2:3])))
        features = th.relu(self.fuse(th.cat(parts, -1)))
        if not th.isfinite(features.sum()):  # one reduction on the way; the search only on the error path
            raise ValueError(_non_finite_message(observations))
        return features


def _non_finite_message(observations: dict[str, th.Tensor]) -> str:
    keys = [key for key, value in observations.items() if not th.isfinite(value).all()]
    if keys:
        return f"Observation key(s) {keys} hold NaN or infinite values; check the env or the data it reads."
    return "The features are NaN or infinite for finite observations: the policy's parameters have diverged."
