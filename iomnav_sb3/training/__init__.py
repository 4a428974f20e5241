"""Training: zoo configs, imitation pre-training, the resumable RecurrentPPO/PPO trainer."""

from iomnav_sb3.training.imitation import ImitationConfig, collect_expert_episodes, pretrain
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, train
from iomnav_sb3.training.zoo_config import ZooConfig, load_zoo_config

__all__ = [
    "ImitationConfig",
    "TrainSettings",
    "ZooConfig",
    "collect_expert_episodes",
    "load_run_model",
    "load_zoo_config",
    "pretrain",
    "train",
]
