"""IOMNavExtractor: s_t = ReLU(cat(its parts' outputs) W_a) for the IOM observation Dict, and the
registries of the parts it can use.

A part is an :class:`~iomnav_sb3.policies.parts.ExtractorPart`: built from the observation space, it
reads its own observation keys. A new obstacle memory, target aggregation or turn memory is one module
and one line in :data:`OBSTACLE_MEMORIES`, :data:`TARGET_AGGREGATIONS` or :data:`TURN_MEMORIES` (``"none"``
leaves that part out).
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from iomnav_sb3.checks import CONVERSION, OlderRunFormatError, check_choice
from iomnav_sb3.policies.grid_map import GridMapEncoder
from iomnav_sb3.policies.image import ImageEncoder
from iomnav_sb3.policies.iom import EgocentricIOMEncoder, IOMEncoder
from iomnav_sb3.policies.layers import finite
from iomnav_sb3.policies.mean_memory import MeanMemory
from iomnav_sb3.policies.ntma import NTMA
from iomnav_sb3.policies.objects import ObjectAttention
from iomnav_sb3.policies.parts import ExtractorPart, HeadingFeatures
from iomnav_sb3.policies.tamsa import TAMSA
from iomnav_sb3.policies.turn_memory import TURN_MEMORY_KEY, TurnMemoryEncoder

# M_t: what the agent has learnt by trial and error about where it can move.
OBSTACLE_MEMORIES: dict[str, type[ExtractorPart] | None] = {
    "iom": EgocentricIOMEncoder,  # ours: rows in the agent's frame, order-free pooling, the current cell's codes
    "iom_paper": IOMEncoder,  # the paper's eqs. 4-5: world-frame codes pooled by row slot
    "grid_map": GridMapEncoder,  # Table 3: the IOM's data rasterised into a grid, then a CNN
    "none": None,
}
# F_t: the target memory, aggregated.
TARGET_AGGREGATIONS: dict[str, type[ExtractorPart] | None] = {
    "ntma": NTMA,  # the paper's formula 9
    "mean": MeanMemory,  # the baseline
    "tamsa": TAMSA,  # Table 4
    "none": None,
}
# What the agent did at its current cell (ours, not the paper's): the env's ``turn_memory`` observation.
TURN_MEMORIES: dict[str, type[ExtractorPart] | None] = {
    "cell": TurnMemoryEncoder,  # headings faced here, turns here, steps since a move, visits; embedded
    "none": None,
}


def build_part(table: dict[str, type[ExtractorPart] | None], name: str, observation_space: spaces.Dict, option: str):
    """The part registered as ``name`` in ``table`` for ``observation_space``, or None for ``"none"``.

    :param option: the extractor option that chose it (named in the error for an unknown name).
    """
    check_choice(option, name, tuple(table))
    part = table[name]
    if part is None:
        return None
    missing = [key for key in part.keys if key not in observation_space.spaces]
    if missing:
        raise OlderRunFormatError(
            f"{option}={name!r} reads observation key(s) {missing}, which this observation space lacks. A model saved "
            f"by an older version of iomnav: {CONVERSION}; otherwise use an env of this version."
        )
    return part.from_space(observation_space)


class IOMNavExtractor(BaseFeaturesExtractor):
    """Features for the IOM observation Dict (keys image, objects, iom, iom_mask, target_memory, target_mask,
    pose, goal, heading and iom_current where the obstacle memory is ``"iom"``, and turn_memory where the turn
    memory is on).

    s_t = ReLU(cat(image embedding, weighted object embedding, M_t, F_t, heading, turn memory) W_a); a part
    that is ``"none"`` (or ``heading_features=False``) is left out of the concatenation.

    :param observation_space: the env's Dict observation space; sizes are read from it.
    :param features_dim: size of s_t.
    :param obstacle_memory: a name in :data:`OBSTACLE_MEMORIES`.
    :param target_aggregation: a name in :data:`TARGET_AGGREGATIONS`.
    :param heading_features: append sin and cos of the agent's yaw (every ablation row alike).
    :param turn_memory: a name in :data:`TURN_MEMORIES`; None: ``"cell"`` where the observation space has the
        ``turn_memory`` key (every env of this package), else ``"none"`` (models saved before the key existed
        load as they were).
    :param image_dim: size of the image embedding.
    :param object_dim: size of the weighted object embedding.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        features_dim: int = 128,
        obstacle_memory: str = "iom",
        target_aggregation: str = "ntma",
        heading_features: bool = True,
        turn_memory: str | None = None,
        image_dim: int = 64,
        object_dim: int = 64,
    ) -> None:
        obstacle = build_part(OBSTACLE_MEMORIES, obstacle_memory, observation_space, "obstacle_memory")
        target = build_part(TARGET_AGGREGATIONS, target_aggregation, observation_space, "target_aggregation")
        if turn_memory is None:
            turn_memory = "cell" if TURN_MEMORY_KEY in observation_space.spaces else "none"
        elif turn_memory != "none" and TURN_MEMORY_KEY not in observation_space.spaces:
            raise ValueError(
                f"turn_memory={turn_memory!r} needs a {TURN_MEMORY_KEY!r} observation key, which this observation "
                "space lacks; use an env of this version or turn_memory='none'."
            )
        turns = build_part(TURN_MEMORIES, turn_memory, observation_space, "turn_memory")
        super().__init__(observation_space, features_dim)
        self.image = ImageEncoder.from_space(observation_space, out_dim=image_dim)
        self.objects = ObjectAttention.from_space(observation_space, out_dim=object_dim)
        self.obstacle_memory, self.target_memory = obstacle, target
        self.heading = HeadingFeatures() if heading_features else None
        self.turn_memory = turns
        self.parts = [
            part for part in (self.image, self.objects, obstacle, target, self.heading, turns) if part is not None
        ]  # the order of W_a's input columns; the modules are registered by the attributes above
        self.fuse = nn.Linear(sum(part.out_dim for part in self.parts), features_dim)  # W_a

    @property
    def attention(self) -> th.Tensor | None:
        """The target aggregation's last weight map over the memory rows (B, tau), or None where it has none."""
        return getattr(self.target_memory, "last_attention", None)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        features = th.relu(self.fuse(th.cat([part.read(observations) for part in self.parts], -1)))
        if not finite(features):  # the search for the cause only on the error path
            raise ValueError(_non_finite_message(observations))
        return features


def _non_finite_message(observations: dict[str, th.Tensor]) -> str:
    keys = [key for key, value in observations.items() if not th.isfinite(value).all()]
    if keys:
        return f"Observation key(s) {keys} hold NaN or infinite values; check the env or the data it reads."
    return "The features are NaN or infinite for finite observations: the policy's parameters have diverged."
