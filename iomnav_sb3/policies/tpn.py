"""The tentative policy network (TPN) of ORG (Du et al., ECCV 2020): Table 3's comparison for the IOM.

ORG's answer to an agent stuck in a deadlock: the agent keeps an episode memory of (state embedding, action
distribution) pairs, one per step; a small network reads that memory with the current state's embedding
and predicts an action distribution. It is supervised with the optimal action at the steps where the agent
is back in a state it has already been in this episode (:func:`revisited`), and at test time, at such
steps, the policy takes one gradient step towards the TPN's most likely action before it acts
(:class:`~iomnav_sb3.evaluation.adaptation.TentativeAdaptation`).

A state, for the revisit test, is what the agent's own ``pose`` observation says (:func:`pose_states`):
its grid cell, heading and camera horizon.
"""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from torch import nn
from torch.nn import functional as F

from iomnav_sb3.constants import GRID_SIZE, HORIZON_STEP, NUM_HEADINGS
from iomnav_sb3.policies.recurrent import IOMLstmPolicy
from iomnav_sb3.policies.sequences import SequenceBatch

POSE_KEY = "pose"
INNER_LR = 0.01  # the test-time step's default inner learning rate (docs/method.md: how it was chosen)


def pose_states(pose: th.Tensor) -> th.Tensor:
    """The discrete state of ``pose`` observations (..., 4: x, z in metres, yaw, pitch in radians): grid
    cell x, z, heading index and horizon index, as integers (..., 4)."""
    cells = th.round(pose[..., :2] / GRID_SIZE)
    heading = th.round(pose[..., 2:3] * (NUM_HEADINGS / (2 * math.pi))).remainder(NUM_HEADINGS)
    horizon = th.round(pose[..., 3:4] / math.radians(HORIZON_STEP))
    return th.cat((cells, heading, horizon), -1).long()


def earlier_steps(length: int, device: th.device | None = None) -> th.Tensor:
    """(length, length) bool: entry [t, j] is True where step j comes before step t."""
    return th.ones(length, length, dtype=th.bool, device=device).tril(-1)


def revisited(states: th.Tensor, real: th.Tensor) -> th.Tensor:
    """(n, T) bool: step t of sequence i is real and its state (``states`` (n, T, k), from :func:`pose_states`)
    is that of a real earlier step of the same sequence.

    :param states: each step's discrete state.
    :param real: (n, T) bool, the real steps (padding is never a revisit, nor visited).
    """
    same = (states[:, :, None, :] == states[:, None, :, :]).all(-1)  # [i, t, j]
    return (same & earlier_steps(states.shape[1], states.device) & real[:, None, :]).any(-1) & real


class TentativePolicyNetwork(nn.Module):
    """Action logits from the current state embedding and an episode memory of (state embedding, action
    distribution) pairs: the current embedding attends over the memory's embeddings (one head, scaled dot
    product, only over the rows ``valid`` allows), the attended pairs are read as one value, and an MLP
    maps [current embedding, value] to logits. A query with no valid row reads zeros.

    :param state_dim: size of a state embedding.
    :param n_actions: number of actions.
    :param hidden_dim: size of the attention and of the MLP's hidden layer.
    """

    def __init__(self, state_dim: int, n_actions: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.query = nn.Linear(state_dim, hidden_dim)
        self.key = nn.Linear(state_dim, hidden_dim)
        self.value = nn.Linear(state_dim + n_actions, hidden_dim)
        self.head = nn.Sequential(
            nn.Linear(state_dim + hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, n_actions)
        )

    def forward(
        self, states: th.Tensor, memory_states: th.Tensor, memory_actions: th.Tensor, valid: th.Tensor
    ) -> th.Tensor:
        """Logits (B, Q, n_actions) for query embeddings ``states`` (B, Q, d) over a memory of embeddings
        (B, M, d) and action distributions (B, M, n_actions); ``valid`` (B, Q, M) says which rows each query reads."""
        scores = self.query(states) @ self.key(memory_states).transpose(1, 2) / math.sqrt(self.query.out_features)
        weights = th.softmax(scores.masked_fill(~valid, -1e9), -1) * valid.any(-1, keepdim=True)
        read = weights @ self.value(th.cat((memory_states, memory_actions), -1))
        return self.head(th.cat((states, read), -1))


class TPNLstmPolicy(IOMLstmPolicy):
    """:class:`IOMLstmPolicy` with a tentative policy network beside its actor (the ``tpn`` row).

    The TPN reads the actor's latent (the LSTM output after the actor's MLP) as the state embedding and
    the actor's action distribution of each earlier step. It is trained in imitation only
    (:meth:`tpn_imitation_loss`, added by :func:`~iomnav_sb3.training.imitation.pretrain`), and it is not in
    the optimizer the parent builds, so RecurrentPPO leaves it as imitation made it. The test-time step is
    done by the agents that play episodes (:class:`~iomnav_sb3.evaluation.adaptation.TentativeAdaptation`);
    ``forward`` and ``predict`` are the parent's.

    :param tpn_hidden_dim: size of the TPN's attention and hidden layer.
    :param tpn_inner_lr: the test-time step's inner learning rate (0: no step; the policy acts as trained).
    :param tpn_loss_coef: weight of the TPN's cross-entropy in the imitation loss.
    :param args: as :class:`IOMLstmPolicy` (a Discrete action space).
    :param kwargs: as :class:`IOMLstmPolicy`.
    """

    def __init__(
        self,
        *args: Any,
        tpn_hidden_dim: int = 64,
        tpn_inner_lr: float = INNER_LR,
        tpn_loss_coef: float = 1.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(self.action_space, spaces.Discrete):
            raise ValueError(f"TPNLstmPolicy needs a Discrete action space, got {self.action_space}.")
        if not (tpn_inner_lr >= 0 and math.isfinite(tpn_inner_lr)):
            raise ValueError(f"tpn_inner_lr must be a finite number >= 0, got {tpn_inner_lr}.")
        if not (tpn_loss_coef >= 0 and math.isfinite(tpn_loss_coef)):
            raise ValueError(f"tpn_loss_coef must be a finite number >= 0, got {tpn_loss_coef}.")
        self.tpn_hidden_dim, self.tpn_inner_lr, self.tpn_loss_coef = tpn_hidden_dim, tpn_inner_lr, tpn_loss_coef
        # built after the parent's optimizer, which therefore does not hold it: PPO leaves it unchanged
        self.tpn = TentativePolicyNetwork(self.mlp_extractor.latent_dim_pi, int(self.action_space.n), tpn_hidden_dim)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            super()._get_constructor_parameters(),
            tpn_hidden_dim=self.tpn_hidden_dim,
            tpn_inner_lr=self.tpn_inner_lr,
            tpn_loss_coef=self.tpn_loss_coef,
        )

    def sequence_latents(self, obs: SequenceBatch, lstm_states: RNNStates, episode_starts: th.Tensor) -> th.Tensor:
        """The actor's latents of a :class:`SequenceBatch`, placed in its padded batch (padding: zeros)."""
        features = self._features(obs.observations)[0]
        latent = obs.buckets.run_lstm(features, lstm_states.pi, episode_starts, self.lstm_actor)
        return obs.buckets.scatter(self.mlp_extractor.forward_actor(latent))

    def tpn_imitation_loss(
        self,
        obs: SequenceBatch,
        lstm_states: RNNStates,
        episode_starts: th.Tensor,
        labels: th.Tensor,
        real: th.Tensor,
    ) -> th.Tensor:
        """The TPN's cross-entropy against the expert's ``labels`` at the revisit steps of a padded batch of
        whole episodes (its mean over them; 0 where there are none). The policy's latents and distributions
        that the TPN reads are computed without gradient: this loss trains the TPN alone.

        :param obs: the batch's real rows (``n_seq`` episodes of the padded length).
        :param lstm_states: the initial states of the episodes.
        :param episode_starts: the padded batch's episode starts (each episode's first cell).
        :param labels: the padded batch's labels (n_seq * length,).
        :param real: the padded batch's 0/1 mask of real cells.
        """
        n_seq = lstm_states.pi[0].shape[1]
        with th.no_grad():
            latents = self.sequence_latents(obs, lstm_states, episode_starts)
            actions = th.softmax(self.action_net(latents), -1).view(n_seq, -1, self.action_space.n)
            poses = obs.buckets.scatter(obs.observations[POSE_KEY]).view(n_seq, actions.shape[1], -1)
        latents = latents.view(n_seq, actions.shape[1], -1)
        real = real.view(n_seq, -1).bool()
        revisit = revisited(pose_states(poses), real)
        valid = earlier_steps(real.shape[1], real.device) & real[:, None, :]
        logits = self.tpn(latents, latents, actions, valid)[revisit]
        return F.cross_entropy(logits, labels.view(n_seq, -1)[revisit], reduction="sum") / max(len(logits), 1)
