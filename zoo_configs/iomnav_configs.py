"""rl_zoo3 hyperparameters for the IOM navigation envs, as Python objects.

Use as an rl_zoo3 config (it reads ``hyperparams``), or import ``recurrent`` / ``ABLATIONS`` to build
your own. The YAML files beside this one hold the same values (``tests/test_policies_zoo.py`` checks)::

    python -m rl_zoo3.train --algo ppo_lstm --env ObjectNav-IOM-v0 --gym-packages iomnav_sb3 \\
        --conf-file zoo_configs/iomnav_configs.py --num-threads 1
"""

from __future__ import annotations

from typing import Any

ENV_IDS = ("ObjectNav-IOM-v0", "ObjectNav-IOM-RoboTHOR-v0")

# PPO settings for CPU: 8 envs x 128 steps per rollout, 4 epochs of 256-step minibatches.
PPO_SETTINGS: dict[str, Any] = dict(
    monitor_kwargs=dict(info_keywords=("is_success",)),
    n_timesteps=5_000_000,
    n_envs=8,
    n_steps=128,
    batch_size=256,
    n_epochs=4,
    learning_rate=1e-4,  # the paper's; gentle enough to fine-tune an imitation-trained policy
    gamma=0.99,
    gae_lambda=0.95,
    clip_range=0.2,
    ent_coef=0.01,
    vf_coef=0.5,
    max_grad_norm=0.5,
)

# Table 2 rows and the module comparisons: extractor variant and reward for each.
ABLATIONS: dict[str, dict[str, str]] = {  # iom_encoding: the extractor's default ("egocentric") unless given
    "baseline": dict(obstacle_memory="none", target_aggregation="mean", reward="sparse"),
    "iom": dict(obstacle_memory="iom", target_aggregation="mean", reward="sparse"),
    "ntma": dict(obstacle_memory="none", target_aggregation="ntma", reward="sparse"),
    "rm": dict(obstacle_memory="none", target_aggregation="mean", reward="iom"),
    "iom_ntma": dict(obstacle_memory="iom", target_aggregation="ntma", reward="sparse"),
    "iom_rm": dict(obstacle_memory="iom", target_aggregation="mean", reward="iom"),
    "ntma_rm": dict(obstacle_memory="none", target_aggregation="ntma", reward="iom"),
    "full": dict(obstacle_memory="iom", target_aggregation="ntma", reward="iom"),
    # The rows with an IOM, with the paper's encoding of it (world-frame codes, pooled by row slot).
    "iom_paper": dict(obstacle_memory="iom", target_aggregation="mean", reward="sparse", iom_encoding="paper"),
    "full_paper": dict(obstacle_memory="iom", target_aggregation="ntma", reward="iom", iom_encoding="paper"),
    # Tables 3 and 4 swap one module of the baseline: the grid map for the IOM, TAMSA for NTMA.
    "grid_map": dict(obstacle_memory="grid_map", target_aggregation="mean", reward="sparse"),
    "tamsa": dict(obstacle_memory="none", target_aggregation="tamsa", reward="sparse"),
}


def recurrent(
    obstacle_memory: str = "iom", target_aggregation: str = "ntma", reward: str = "iom", iom_encoding: str | None = None
) -> dict[str, Any]:
    """RecurrentPPO (``--algo ppo_lstm``) hyperparameters for one extractor variant and reward."""
    extractor = dict(obstacle_memory=obstacle_memory, target_aggregation=target_aggregation)
    if iom_encoding is not None:
        extractor["iom_encoding"] = iom_encoding
    return dict(
        PPO_SETTINGS,
        policy="iomnav_sb3.policies.IOMLstmPolicy",
        callback="iomnav_sb3.policies.FastSequenceBuffer",
        policy_kwargs=dict(features_extractor_kwargs=extractor),
        env_kwargs=dict(reward=reward),
    )


hyperparams: dict[str, dict[str, Any]] = {env_id: recurrent() for env_id in ENV_IDS}
