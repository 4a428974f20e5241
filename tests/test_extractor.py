"""IOMNavExtractor and its registries of parts."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import make_env, zeros_like
from sb3_contrib import RecurrentPPO
from torch import nn

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import (
    OBSTACLE_MEMORIES,
    TARGET_AGGREGATIONS,
    ExtractorPart,
    FastSequenceBuffer,
    IOMLstmPolicy,
    IOMNavExtractor,
)

VARIANTS = [(o, t) for o in OBSTACLE_MEMORIES for t in TARGET_AGGREGATIONS]


@pytest.mark.parametrize(("obstacle_memory", "target_aggregation"), VARIANTS)
def test_every_variant_gives_finite_features(env, batch, obstacle_memory, target_aggregation):
    th.manual_seed(0)
    extractor = IOMNavExtractor(
        env.observation_space, features_dim=48, obstacle_memory=obstacle_memory, target_aggregation=target_aggregation
    )
    for observations in (batch, zeros_like(batch)):
        features = extractor(observations)
        assert features.shape == (32, 48)
        assert th.isfinite(features).all()
        features.sum().backward()
        assert all(th.isfinite(p.grad).all() for p in extractor.parameters() if p.grad is not None)


def test_variants_differ_in_modules(env):
    sizes = {
        variant: sum(p.numel() for p in IOMNavExtractor(env.observation_space, 64, *variant).parameters())
        for variant in VARIANTS
    }
    assert len(set(sizes.values())) == len(VARIANTS)


@pytest.mark.parametrize("kwargs", [dict(obstacle_memory="map"), dict(target_aggregation="attention")])
def test_unknown_variant_raises(env, kwargs):
    with pytest.raises(ValueError, match="Unknown"):
        IOMNavExtractor(env.observation_space, **kwargs)


def test_image_of_any_shape_is_flattened(env):
    space = gym.spaces.Dict({**env.observation_space.spaces, "image": gym.spaces.Box(0, 1, (8, 3, 3), np.float32)})
    observations = {key: th.as_tensor(np.stack([value.sample()] * 2)) for key, value in space.items()}
    assert IOMNavExtractor(space, 16)(observations).shape == (2, 16)


@pytest.mark.parametrize("key", ["image", "target_memory", "pose"])
def test_non_finite_observations_are_named(env, batch, key):
    extractor = IOMNavExtractor(env.observation_space)
    spoiled = {**batch, key: batch[key].clone()}
    spoiled[key].view(-1)[-1] = float("nan")
    with pytest.raises(ValueError, match=f"Observation key\\(s\\) \\['{key}'\\] hold NaN"):
        extractor(spoiled)
    with th.no_grad():
        extractor.fuse.weight.fill_(float("inf"))
    with pytest.raises(ValueError, match="parameters have diverged"):
        extractor(batch)


@pytest.mark.parametrize("table", [OBSTACLE_MEMORIES, TARGET_AGGREGATIONS], ids=["obstacle", "target"])
def test_every_registered_part_reads_only_its_own_keys(env, batch, table):
    for name, part_class in table.items():
        if part_class is None:
            continue
        part = part_class.from_space(env.observation_space).eval()
        output = part.read({key: batch[key] for key in part.keys})
        assert output.shape == (32, part.out_dim), name


@pytest.mark.parametrize("heading_features", [True, False])
def test_only_the_heading_part_reads_the_yaw(env, batch, heading_features):
    turned = dict(batch, pose=batch["pose"] + th.tensor([0.0, 0.0, math.pi / 2, 0.0]))
    extractor = IOMNavExtractor(env.observation_space, 16, "none", "none", heading_features=heading_features)
    assert th.equal(extractor(batch), extractor(turned)) != heading_features


class FilledRowShare(ExtractorPart):
    """A throw-away obstacle memory: the share of filled IOM rows, scaled."""

    keys = ("iom_mask",)

    def __init__(self) -> None:
        super().__init__()
        self.out_dim = 1
        self.scale = nn.Linear(1, 1)

    def forward(self, mask: th.Tensor) -> th.Tensor:
        return self.scale(mask.mean(-1, keepdim=True))


def test_a_part_registered_by_one_line_trains_saves_and_loads(tmp_path, monkeypatch):
    monkeypatch.setitem(OBSTACLE_MEMORIES, "filled_rows", FilledRowShare)
    kwargs = dict(features_extractor_kwargs=dict(obstacle_memory="filled_rows"))
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, policy_kwargs=kwargs)
    before = model.policy.features_extractor.obstacle_memory.scale.weight.clone()
    model.learn(64, callback=FastSequenceBuffer())
    assert not th.equal(model.policy.features_extractor.obstacle_memory.scale.weight, before)
    model.save(tmp_path / "model.zip")
    loaded = RecurrentPPO.load(tmp_path / "model.zip", device="cpu").policy.features_extractor
    assert type(loaded.obstacle_memory) is FilledRowShare
    th.testing.assert_close(
        loaded.obstacle_memory.scale.weight, model.policy.features_extractor.obstacle_memory.scale.weight
    )
