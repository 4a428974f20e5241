"""Imitation pre-training on the simulator's optimal actions (the paper pre-trains on action labels).

Expert episodes follow the shortest-path action, except that with probability ``exploration`` a
random motion action is taken instead, so the recurrent policy also sees states off the optimal
path, and that facing an obstacle the expert bumps into it (a blocked MoveAhead) with probability
``bump``, so the data holds collisions, the IOM codes they write, and what to do after them. Every
step is labelled with the optimal action from where the agent is (never the bump itself).
The policy (features extractor, LSTM, actor) is then trained with cross-entropy over whole
sequences, and the weights stay in the model handed to RecurrentPPO.

Optionally, DAgger rounds follow (``dagger_rounds``): the trained policy plays episodes of its own
(most likely actions, as the evaluation protocol plays), every state it reaches is labelled with
the optimal action, and the policy is trained again on all episodes so far. Its own states include
the loops a deterministic policy falls into (pushing into an obstacle, turning left and right in
place), which the expert's episodes never hold.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch as th
from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3.common.policies import ActorCriticPolicy

from iomnav_sb3.constants import DONE, MOVE_AHEAD, NUM_MOTION_ACTIONS
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.evaluation.agents import Agent, ModelAgent, observations_for
from iomnav_sb3.evaluation.playing import play_episodes
from iomnav_sb3.policies import IOMLstmPolicy, SequenceBatch, TPNLstmPolicy
from iomnav_sb3.policies.traced import forget


@dataclass(frozen=True)
class ImitationConfig:
    """Settings of imitation pre-training (defaults: those used for the committed results).

    :param episodes: expert episodes to collect.
    :param exploration: share of steps that take a random motion action instead of the expert's.
    :param bump: probability of a blocked MoveAhead where the agent faces an obstacle (0: an expert that
        never collides).
    :param epochs: passes over the collected episodes.
    :param batch_episodes: episodes per gradient step (padded to the longest).
    :param learning_rate: Adam learning rate.
    :param seed: seed of the episodes and the exploration.
    :param dagger_rounds: rounds of learner episodes labelled by the expert after the first training (0: none).
    :param dagger_episodes: learner episodes collected per round.
    :param dagger_epochs: passes over all episodes so far after each round.
    :param done_weight: weight of the Done labels in the loss, in (0, 1]. Below 1 the learner waits where
        it cannot tell whether the target is visible yet (a Done too early fails the episode, one too late
        costs a step); 1: plain cross-entropy.
    """

    episodes: int = 3000
    exploration: float = 0.25
    bump: float = 0.5
    epochs: int = 25
    batch_episodes: int = 32
    learning_rate: float = 1e-3
    seed: int = 0
    dagger_rounds: int = 0
    dagger_episodes: int = 1000
    dagger_epochs: int = 5
    done_weight: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.exploration < 1.0:
            raise ValueError(f"exploration must be in [0, 1), got {self.exploration}.")
        if not 0.0 <= self.bump < 1.0:
            raise ValueError(f"bump must be in [0, 1), got {self.bump}.")
        if not 0.0 < self.done_weight <= 1.0:
            raise ValueError(f"done_weight must be in (0, 1], got {self.done_weight}.")
        if self.dagger_rounds < 0:
            raise ValueError(f"dagger_rounds must be at least 0, got {self.dagger_rounds}.")
        for name in ("episodes", "epochs", "batch_episodes", "dagger_episodes", "dagger_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}.")


# The headline recipe (results/dagger): what `iomnav train` and `iomnav ablate` run without imitation flags.
RECIPE = ImitationConfig(episodes=8000, epochs=30, dagger_rounds=3, dagger_episodes=1500, dagger_epochs=8)
RECIPE_TIMESTEPS = 300_000  # RecurrentPPO steps after it

Episode = tuple[dict[str, np.ndarray], np.ndarray]  # stacked observations (T, ...) and expert labels (T,)
Batch = tuple[dict[str, th.Tensor], th.Tensor, th.Tensor, th.Tensor]  # what _batch makes


def episode_seed(config: ImitationConfig, index: int) -> int:
    """The reset seed of a run's ``index``-th imitation episode (expert episodes first, then DAgger's)."""
    return config.seed * 1_000_003 + index


class ExploringExpert:
    """The expert of the imitation episodes, as an :class:`~iomnav_sb3.evaluation.agents.Agent`: the optimal
    action, except a blocked MoveAhead with probability ``bump`` where the agent faces an obstacle, else a
    random motion action with probability ``exploration``.

    :param config: its ``bump`` and ``exploration``.
    :param rng: the draws, in env order at every step (so the episodes depend on the batch: play one env).
    """

    name = "exploring_expert"

    def __init__(self, config: ImitationConfig, rng: np.random.Generator) -> None:
        self.config, self.rng = config, rng

    def act(
        self, observations: dict[str, np.ndarray], episode_starts: np.ndarray, envs: list[ObjectNavEnv]
    ) -> np.ndarray:
        return np.array([self._action(env) for env in envs])

    def _action(self, env: ObjectNavEnv) -> int:
        blocked_ahead = env.scene.transition(env.state, MOVE_AHEAD) == env.state
        if blocked_ahead and self.rng.random() < self.config.bump:
            return MOVE_AHEAD
        if self.rng.random() < self.config.exploration:
            return int(self.rng.integers(NUM_MOTION_ACTIONS))
        return env.optimal_action()


def labelled_episodes(
    agent: Agent, envs: list[ObjectNavEnv], seeds: list[int], progress: Callable[[int], None] | None = None
) -> list[Episode]:
    """Episodes played by ``agent`` (``envs`` acting as one batch), reset with ``seeds`` in list order, every
    step labelled with the optimal action from where the agent is."""
    episodes: list[Episode | None] = [None] * len(seeds)
    for played in play_episodes(
        agent, envs, [{"seed": seed} for seed in seeds], record=True, label=ObjectNavEnv.optimal_action
    ):
        episodes[played.index] = (played.observations, played.labels)
        if progress is not None:
            progress(1)
    return episodes  # type: ignore[return-value]


def collect_expert_episodes(
    env: ObjectNavEnv, config: ImitationConfig, progress: Callable[[int], None] | None = None
) -> list[Episode]:
    """Roll out the exploring expert for ``config.episodes`` episodes."""
    expert = ExploringExpert(config, np.random.default_rng(config.seed))
    return labelled_episodes(expert, [env], [episode_seed(config, index) for index in range(config.episodes)], progress)


def collect_learner_episodes(
    policy: ActorCriticPolicy, envs: list[ObjectNavEnv], episodes: int, seed: int
) -> list[Episode]:
    """Roll out ``policy``'s most likely actions for ``episodes`` episodes (``envs`` acting as one batch),
    every step labelled with the optimal action; episode ``i`` is reset with seed ``seed + i`` and is
    the ``i``-th of the list returned. The policy's recorded steps start afresh (``traced.forget``): a round
    computes the same bits whether its run was resumed or not."""
    forget(policy)
    return labelled_episodes(ModelAgent(policy, "learner"), envs, [seed + i for i in range(episodes)])


def dagger_round_episodes(
    policy: ActorCriticPolicy, envs: list[ObjectNavEnv], config: ImitationConfig, round_index: int
) -> list[Episode]:
    """The learner episodes of DAgger round ``round_index`` (from 0), seeded after the expert's and the
    earlier rounds' (no episode repeats)."""
    first_seed = episode_seed(config, config.episodes + round_index * config.dagger_episodes)
    return collect_learner_episodes(policy, envs, config.dagger_episodes, first_seed)


def dagger(
    policy: ActorCriticPolicy,
    envs: list[ObjectNavEnv],
    episodes: list[Episode],
    config: ImitationConfig,
    progress: Callable[[dict[str, Any]], None] | None = None,
    first_round: int = 0,
) -> list[float]:
    """Rounds ``first_round`` .. ``config.dagger_rounds - 1``: collect learner episodes labelled by the
    expert, add them to ``episodes`` (extended in place: for a later first round, it holds the earlier
    rounds' episodes), train ``config.dagger_epochs`` passes over all of them. Returns each round's
    last epoch loss."""
    losses = []
    for round_index in range(first_round, config.dagger_rounds):
        episodes.extend(dagger_round_episodes(policy, envs, config, round_index))
        round_config = replace(config, epochs=config.dagger_epochs, seed=config.seed + round_index + 1)
        losses.append(pretrain(policy, episodes, round_config)[-1])
        if progress is not None:
            progress({"round": round_index + 1, "loss": losses[-1], "episodes": len(episodes)})
    return losses


def _batch(episodes: list[Episode], policy: ActorCriticPolicy) -> Batch:
    """``episodes`` as each key of ``policy``'s observation space with its steps concatenated (a zero row
    after them; keys the env gained since the policy was made are left out, as ``observations_for`` leaves
    them out when it plays) and, for their padded batch (sequence-major: episode 0 steps 0..T-1, episode
    1 ...), each cell's row (padding: the zero row), its label and a 0/1 mask of the real cells, on the
    policy's device."""
    device = policy.device
    lengths = np.array([len(labels) for _, labels in episodes])
    steps = np.arange(lengths.max())
    real = steps < lengths[:, None]
    first = np.cumsum(lengths) - lengths
    cells = np.where(real, first[:, None] + steps, lengths.sum()).ravel()
    keys = observations_for(policy.observation_space, episodes[0][0])
    sources = {
        key: th.from_numpy(np.concatenate([obs[key] for obs, _ in episodes] + [np.zeros_like(rows[:1])])).to(device)
        for key, rows in keys.items()
    }
    labels = np.concatenate([labels for _, labels in episodes] + [np.zeros(1, np.int64)])[cells]
    return (
        sources,
        th.from_numpy(cells).to(device),
        th.from_numpy(labels).to(device),
        th.from_numpy(real.ravel().astype(np.float32)).to(device),
    )


def _log_likelihood(
    policy: ActorCriticPolicy,
    sources: dict[str, th.Tensor],
    cells: th.Tensor,
    labels: th.Tensor,
    mask: th.Tensor,
    n_seq: int,
) -> th.Tensor:
    """Log-probabilities of ``labels`` for the padded batch of ``n_seq`` whole episodes made by :func:`_batch`
    (real cells: ``mask``)."""
    if isinstance(policy, IOMLstmPolicy):  # its fast pass: the real rows only
        observations = SequenceBatch.of_cells(sources, cells, mask, n_seq)
    else:
        observations = {key: source.index_select(0, cells) for key, source in sources.items()}
    if isinstance(policy, RecurrentActorCriticPolicy):
        _, log_prob, _ = policy.evaluate_actions(observations, labels, *_initial_states(policy, n_seq, len(labels)))
        return log_prob
    _, log_prob, _ = policy.evaluate_actions(observations, labels)
    return log_prob


def _initial_states(policy: RecurrentActorCriticPolicy, n_seq: int, cells: int) -> tuple[RNNStates, th.Tensor]:
    """Zero LSTM states for ``n_seq`` whole episodes and the episode starts of their padded batch of ``cells``."""

    def zeros(lstm: th.nn.LSTM) -> tuple[th.Tensor, th.Tensor]:
        hidden = th.zeros(lstm.num_layers, n_seq, lstm.hidden_size, device=policy.device)
        return hidden, hidden.clone()

    states = RNNStates(
        zeros(policy.lstm_actor), zeros(policy.lstm_critic if policy.lstm_critic is not None else policy.lstm_actor)
    )
    starts = th.zeros(cells, device=policy.device).view(n_seq, -1)
    starts[:, 0] = 1.0
    return states, starts.view(-1)


def _tpn_loss(policy: TPNLstmPolicy, batch: Batch, n_seq: int) -> th.Tensor:
    """The TPN's weighted loss at the revisit steps of the padded batch of ``n_seq`` episodes made by :func:`_batch`."""
    sources, cells, labels, mask = batch
    observations = SequenceBatch.of_cells(sources, cells, mask, n_seq)
    states, starts = _initial_states(policy, n_seq, len(labels))
    return policy.tpn_loss_coef * policy.tpn_imitation_loss(observations, states, starts, labels, mask)


def _clipped_groups(policy: ActorCriticPolicy) -> list[list[th.nn.Parameter]]:
    """The parameters whose gradients are clipped together: all of them, but a TPN's apart (its loss then
    does not scale the policy's own steps)."""
    if not isinstance(policy, TPNLstmPolicy):
        return [list(policy.parameters())]
    tpn = {id(parameter) for parameter in policy.tpn.parameters()}
    return [[p for p in policy.parameters() if id(p) not in tpn], list(policy.tpn.parameters())]


def pretrain(
    policy: ActorCriticPolicy,
    episodes: list[Episode],
    config: ImitationConfig,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[float]:
    """Cross-entropy training of ``policy`` on expert labels; returns the mean loss of each epoch. A policy with
    a tentative policy network (:class:`~iomnav_sb3.policies.tpn.TPNLstmPolicy`) adds the TPN's loss at
    revisit steps."""
    rng = np.random.default_rng(config.seed)
    optimizer = th.optim.Adam(policy.parameters(), lr=config.learning_rate, fused=True)  # one kernel per step
    policy.set_training_mode(True)
    clipped_groups = _clipped_groups(policy)
    losses = []
    for epoch in range(config.epochs):
        order = rng.permutation(len(episodes))
        epoch_losses = []
        for start in range(0, len(order), config.batch_episodes):
            batch = [episodes[i] for i in order[start : start + config.batch_episodes]]
            sources, cells, labels, mask = _batch(batch, policy)
            log_prob = _log_likelihood(policy, sources, cells, labels, mask, len(batch))
            weights = th.where(labels == DONE, config.done_weight, 1.0) * mask
            loss = -(log_prob * weights).sum() / mask.sum()
            if isinstance(policy, TPNLstmPolicy):
                loss = loss + _tpn_loss(policy, (sources, cells, labels, mask), len(batch))
            optimizer.zero_grad()
            loss.backward()
            for group in clipped_groups:
                th.nn.utils.clip_grad_norm_(group, 0.5)
            optimizer.step()
            epoch_losses.append(loss.item())
        losses.append(float(np.mean(epoch_losses)))
        if progress is not None:
            progress({"epoch": epoch + 1, "loss": losses[-1]})
    policy.set_training_mode(False)
    return losses


def expert_accuracy(policy: ActorCriticPolicy, episodes: list[Episode]) -> float:
    """Share of steps where the policy's most likely action is the expert's (Done included)."""
    sources, cells, labels, mask = _batch(episodes, policy)
    policy.set_training_mode(False)
    with th.no_grad():
        correct = []
        for action in range(DONE + 1):
            correct.append(_log_likelihood(policy, sources, cells, th.full_like(labels, action), mask, len(episodes)))
        predicted = th.stack(correct).argmax(dim=0)
    return float(((predicted == labels).float() * mask).sum() / mask.sum())
