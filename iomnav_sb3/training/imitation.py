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
from iomnav_sb3.policies import IOMLstmPolicy, SequenceBatch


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

    def __post_init__(self) -> None:
        if not 0.0 <= self.exploration < 1.0:
            raise ValueError(f"exploration must be in [0, 1), got {self.exploration}.")
        if not 0.0 <= self.bump < 1.0:
            raise ValueError(f"bump must be in [0, 1), got {self.bump}.")
        if self.dagger_rounds < 0:
            raise ValueError(f"dagger_rounds must be at least 0, got {self.dagger_rounds}.")
        for name in ("episodes", "epochs", "batch_episodes", "dagger_episodes", "dagger_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}.")


# The headline recipe (results/dagger): what `iomnav train` and `iomnav ablate` run without imitation flags.
RECIPE = ImitationConfig(episodes=8000, epochs=30, dagger_rounds=3, dagger_episodes=1500, dagger_epochs=8)
RECIPE_TIMESTEPS = 300_000  # RecurrentPPO steps after it

Episode = tuple[dict[str, np.ndarray], np.ndarray]  # stacked observations (T, ...) and expert labels (T,)


def episode_seed(config: ImitationConfig, index: int) -> int:
    """The reset seed of a run's ``index``-th imitation episode (expert episodes first, then DAgger's)."""
    return config.seed * 1_000_003 + index


def collect_expert_episodes(
    env: ObjectNavEnv, config: ImitationConfig, progress: Callable[[int], None] | None = None
) -> list[Episode]:
    """Roll out the exploring expert for ``config.episodes`` episodes."""
    rng = np.random.default_rng(config.seed)
    episodes = []
    for index in range(config.episodes):
        observation, _ = env.reset(seed=episode_seed(config, index))
        observations, labels = [], []
        while True:
            label = env.optimal_action()
            observations.append(observation)
            labels.append(label)
            blocked_ahead = env.scene.transition(env.state, MOVE_AHEAD) == env.state
            if blocked_ahead and rng.random() < config.bump:
                action = MOVE_AHEAD
            elif rng.random() < config.exploration:
                action = int(rng.integers(NUM_MOTION_ACTIONS))
            else:
                action = label
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        episodes.append(({key: np.stack([o[key] for o in observations]) for key in observations[0]}, np.array(labels)))
        if progress is not None:
            progress(1)
    return episodes


def collect_learner_episodes(
    policy: ActorCriticPolicy, envs: list[ObjectNavEnv], episodes: int, seed: int
) -> list[Episode]:
    """Roll out ``policy``'s most likely actions for ``episodes`` episodes (``envs`` acting as one batch),
    every step labelled with the optimal action; episode ``i`` is reset with seed ``seed + i`` and is
    the ``i``-th of the list returned."""
    envs = envs[:episodes]
    collected: dict[int, Episode] = {}
    assigned: list[int | None] = list(range(len(envs)))  # the episode each env plays; None: idle
    observations = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    steps: list[list[dict[str, np.ndarray]]] = [[] for _ in envs]
    labels: list[list[int]] = [[] for _ in envs]
    starts = np.ones(len(envs), dtype=bool)
    started, state = len(envs), None
    while any(index is not None for index in assigned):
        batch = {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
        actions, state = policy.predict(batch, state=state, episode_start=starts.copy(), deterministic=True)
        starts[:] = False
        for slot, env in enumerate(envs):
            if assigned[slot] is None:
                continue  # idle slot: its observation only pads the batch
            steps[slot].append(observations[slot])
            labels[slot].append(env.optimal_action())
            observations[slot], _, terminated, truncated, _ = env.step(int(actions[slot]))
            if not (terminated or truncated):
                continue
            stacked = {key: np.stack([o[key] for o in steps[slot]]) for key in steps[slot][0]}
            collected[assigned[slot]] = (stacked, np.array(labels[slot]))
            steps[slot], labels[slot] = [], []
            assigned[slot] = started if started < episodes else None
            if assigned[slot] is not None:
                observations[slot], _ = env.reset(seed=seed + started)
                starts[slot], started = True, started + 1
    return [collected[i] for i in range(episodes)]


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


def _padded_batch(episodes: list[Episode], device: th.device) -> tuple[dict[str, th.Tensor], th.Tensor, th.Tensor]:
    """Sequence-major flattening (episode 0 steps 0..T-1, episode 1 ...), zero padding, a mask."""
    length = max(len(labels) for _, labels in episodes)
    observations = {}
    for key in episodes[0][0]:
        shape = episodes[0][0][key].shape[1:]
        stacked = np.zeros((len(episodes), length, *shape), dtype=np.float32)
        for i, (obs, _) in enumerate(episodes):
            stacked[i, : len(obs[key])] = obs[key]
        observations[key] = th.as_tensor(stacked.reshape(len(episodes) * length, *shape), device=device)
    labels = np.zeros((len(episodes), length), dtype=np.int64)
    mask = np.zeros((len(episodes), length), dtype=np.float32)
    for i, (_, episode_labels) in enumerate(episodes):
        labels[i, : len(episode_labels)] = episode_labels
        mask[i, : len(episode_labels)] = 1.0
    return observations, th.as_tensor(labels.reshape(-1), device=device), th.as_tensor(mask.reshape(-1), device=device)


def _log_likelihood(
    policy: ActorCriticPolicy, observations: dict[str, th.Tensor], labels: th.Tensor, mask: th.Tensor, n_seq: int
) -> th.Tensor:
    """Log-probabilities of ``labels`` for a padded batch of ``n_seq`` whole episodes (real rows: ``mask``)."""
    if isinstance(policy, RecurrentActorCriticPolicy):

        def zeros(lstm: th.nn.LSTM) -> tuple[th.Tensor, th.Tensor]:
            hidden = th.zeros(lstm.num_layers, n_seq, lstm.hidden_size, device=policy.device)
            return hidden, hidden.clone()

        states = RNNStates(
            zeros(policy.lstm_actor), zeros(policy.lstm_critic if policy.lstm_critic is not None else policy.lstm_actor)
        )
        starts = th.zeros(labels.shape[0], device=policy.device).view(n_seq, -1)
        starts[:, 0] = 1.0
        if isinstance(policy, IOMLstmPolicy):  # its fast pass: the real rows only
            observations = SequenceBatch.of_padded(observations, mask, n_seq)
        _, log_prob, _ = policy.evaluate_actions(observations, labels, states, starts.view(-1))
        return log_prob
    _, log_prob, _ = policy.evaluate_actions(observations, labels)
    return log_prob


def pretrain(
    policy: ActorCriticPolicy,
    episodes: list[Episode],
    config: ImitationConfig,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[float]:
    """Cross-entropy training of ``policy`` on expert labels; returns the mean loss of each epoch."""
    rng = np.random.default_rng(config.seed)
    optimizer = th.optim.Adam(policy.parameters(), lr=config.learning_rate)
    policy.set_training_mode(True)
    losses = []
    for epoch in range(config.epochs):
        order = rng.permutation(len(episodes))
        epoch_losses = []
        for start in range(0, len(order), config.batch_episodes):
            batch = [episodes[i] for i in order[start : start + config.batch_episodes]]
            observations, labels, mask = _padded_batch(batch, policy.device)
            log_prob = _log_likelihood(policy, observations, labels, mask, len(batch))
            loss = -(log_prob * mask).sum() / mask.sum()
            optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            optimizer.step()
            epoch_losses.append(loss.item())
        losses.append(float(np.mean(epoch_losses)))
        if progress is not None:
            progress({"epoch": epoch + 1, "loss": losses[-1]})
    policy.set_training_mode(False)
    return losses


def expert_accuracy(policy: ActorCriticPolicy, episodes: list[Episode]) -> float:
    """Share of steps where the policy's most likely action is the expert's (Done included)."""
    observations, labels, mask = _padded_batch(episodes, policy.device)
    policy.set_training_mode(False)
    with th.no_grad():
        correct = []
        for action in range(DONE + 1):
            correct.append(_log_likelihood(policy, observations, th.full_like(labels, action), mask, len(episodes)))
        predicted = th.stack(correct).argmax(dim=0)
    return float(((predicted == labels).float() * mask).sum() / mask.sum())
