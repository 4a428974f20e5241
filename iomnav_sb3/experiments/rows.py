"""The rows of the tables and the PPO settings they share: the one place both are defined.

``iomnav ablate`` builds its jobs from :data:`ROWS`; the rl_zoo3 files in ``zoo_configs/`` (the main
configs and one file per row under ``ablations/``) are generated from this module by
``python -m iomnav_sb3.experiments.zoo_files`` (a test checks that the committed files are the
generated ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

ENV_IDS = ("ObjectNav-IOM-v0", "ObjectNav-IOM-RoboTHOR-v0")  # every row is run the same way on both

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
RECURRENT = dict(policy="iomnav_sb3.policies.IOMLstmPolicy", callback="iomnav_sb3.policies.FastSequenceBuffer")
FEEDFORWARD = dict(policy="iomnav_sb3.policies.IOMMultiInputPolicy")


@dataclass(frozen=True)
class Row:
    """One row: what it changes in the extractor and in the env, and the paper's row it is compared with.

    :param description: one line for the row's config file.
    :param extractor: ``IOMNavExtractor`` kwargs (the extractor's defaults for the rest).
    :param env: env kwargs.
    :param paper: the key of the paper's figures for this row (None: the paper has no such row).
    :param policy: the recurrent policy's class path.
    :param policy_kwargs: the policy's own kwargs besides the extractor's (its defaults for the rest).
    """

    description: str
    extractor: dict[str, Any] = field(default_factory=dict)
    env: dict[str, Any] = field(default_factory=dict)
    paper: str | None = None
    policy: str = RECURRENT["policy"]
    policy_kwargs: dict[str, Any] = field(default_factory=dict)

    def hyperparams(self) -> dict[str, Any]:
        """The row's rl_zoo3 entry for RecurrentPPO (``--algo ppo_lstm``)."""
        return dict(
            RECURRENT,
            policy=self.policy,
            policy_kwargs=dict(self.policy_kwargs, features_extractor_kwargs=dict(self.extractor)),
            env_kwargs=dict(self.env),
            **PPO_SETTINGS,
        )


def _row(
    obstacle_memory: str,
    target_aggregation: str,
    reward: str,
    paper: str | None,
    description: str,
    turn_memory: str = "none",
) -> Row:
    extractor = dict(obstacle_memory=obstacle_memory, target_aggregation=target_aggregation, turn_memory=turn_memory)
    return Row(description, extractor, dict(reward=reward), paper)


# Table 2 (the baseline, each module added, all together), the rows with the paper's IOM encoding, and
# Tables 3 and 4 (one module of the baseline swapped: the grid map for the IOM, TAMSA for NTMA; the tentative
# policy network of ORG added to the baseline, as the paper's Table 3 compares it with the IOM). The turn
# memory and the reward's repeat and wrong-Done costs (ours, not the paper's) are on in the full row only:
# full_no_done_cost is the full row before the wrong-Done cost, full_no_repeat_cost the one before both costs,
# full_no_turn_memory the one before the turn memory and the costs (what results/table2 and results/dagger
# call full).
ROWS: dict[str, Row] = {
    "baseline": _row("none", "mean", "sparse", "baseline", "no obstacle memory, mean target memory, sparse reward"),
    "iom": _row("iom", "mean", "sparse", "iom", "+ IOM (our encoding)"),
    "ntma": _row("none", "ntma", "sparse", "ntma", "+ NTMA"),
    "rm": _row("none", "mean", "iom", "rm", "+ the IOM reward (RM)"),
    "iom_ntma": _row("iom", "ntma", "sparse", "iom_ntma", "+ IOM + NTMA"),
    "iom_rm": _row("iom", "mean", "iom", "iom_rm", "+ IOM + RM"),
    "ntma_rm": _row("none", "ntma", "iom", "ntma_rm", "+ NTMA + RM"),
    "full": _row(
        "iom",
        "ntma",
        "iom_repeat_done",
        "full",
        "IOM + NTMA + RM with the repeat and wrong-Done costs + the turn memory (all ours): the full model",
        "cell",
    ),
    "full_no_done_cost": _row(
        "iom",
        "ntma",
        "iom_repeat",
        "full",
        "IOM + NTMA + RM with the repeat cost + the turn memory: the full model without the wrong-Done cost",
        "cell",
    ),
    "full_no_repeat_cost": _row(
        "iom", "ntma", "iom", "full", "IOM + NTMA + RM + the turn memory: the full model with the paper's RM", "cell"
    ),
    "full_no_turn_memory": _row(
        "iom", "ntma", "iom", "full", "IOM + NTMA + RM: the full model without the turn memory and the repeat cost"
    ),
    "iom_paper": _row("iom_paper", "mean", "sparse", "iom", "+ IOM with the paper's encoding"),
    "full_paper": _row("iom_paper", "ntma", "iom", "full", "the full model with the paper's IOM encoding"),
    "grid_map": _row("grid_map", "mean", "sparse", "grid_map", "the baseline with a grid map for the IOM"),
    "tamsa": _row("none", "tamsa", "sparse", "tamsa", "the baseline with TAMSA for the mean"),
}
ROWS["full_masked"] = replace(
    ROWS["full"],
    description=(
        "the full row with the known-blocked mask and twice the wrong-Done cost (both ours): "
        "the rooms' headline and main config"
    ),
    env=dict(reward="iom_repeat_done2"),
    policy_kwargs=dict(known_blocked_mask=True),
)
ROWS["tpn"] = replace(
    ROWS["baseline"],
    description="the baseline with the tentative policy network of ORG (TPN)",
    paper="tpn",
    policy="iomnav_sb3.policies.TPNLstmPolicy",
)


# Each env's headline row, which its entry in the main configs trains (with the extractor's defaults, which are
# these rows' parts). In both envs the known-blocked mask with twice the wrong-Done cost won on val (results/design
# "rooms_done2_masked_seed*", "apartments_done2_masked_val"; docs/method.md "The known-blocked mask").
MAIN_ROWS: dict[str, str] = {"ObjectNav-IOM-v0": "full_masked", "ObjectNav-IOM-RoboTHOR-v0": "full_masked"}


def main_entry(env_id: str, recurrent: bool = True) -> dict[str, Any]:
    """The main configs' rl_zoo3 entry of ``env_id``, its headline row's env and policy kwargs: RecurrentPPO's
    (``ppo_lstm.yml``) or feed-forward PPO's (``ppo.yml``: the same reward; the mask is the recurrent policy's)."""
    row = ROWS[MAIN_ROWS[env_id]]
    entry = dict(RECURRENT if recurrent else FEEDFORWARD, env_kwargs=dict(row.env))
    if recurrent and row.policy_kwargs:
        entry["policy_kwargs"] = dict(row.policy_kwargs)
    return dict(entry, **PPO_SETTINGS)


# rl_zoo3's Python config form: ``--conf-file zoo_configs/iomnav_configs.py`` reads ``hyperparams``.
hyperparams: dict[str, dict[str, Any]] = {env_id: main_entry(env_id) for env_id in ENV_IDS}
