"""IOMLstmPolicy: the IOM/NTMA extractor, an LSTM actor, and a single-call LSTM pass for training batches."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.common.recurrent.policies import RecurrentMultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from iomnav_sb3.policies.extractor import IOMNavExtractor
from iomnav_sb3.policies.inference import FastPredictMixin


class IOMLstmPolicy(FastPredictMixin, RecurrentMultiInputActorCriticPolicy):
    """RecurrentPPO policy with CPU-friendly defaults, so it needs no ``policy_kwargs``.

    Defaults: :class:`IOMNavExtractor` (128 features) shared by actor and critic; one LSTM (64 units)
    for the actor, as in the paper's LSTM policy; a feed-forward critic on s_t (which already carries
    the IOM and target memories), so the value loss also trains the extractor; a linear action head
    and a 64-unit value layer; fused Adam. Pass ``enable_critic_lstm=True`` for a second LSTM in the critic.

    Training is fast on CPU: the LSTM runs a padded batch in one call (see :meth:`_process_sequence`),
    and the zero padding RecurrentPPO adds to its training batches (often more than half the rows)
    skips the features extractor (see :meth:`extract_features`).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = IOMNavExtractor,
        lstm_hidden_size: int = 64,
        enable_critic_lstm: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW):
            optimizer_kwargs = dict(fused=True)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=dict(pi=[], vf=[64]) if net_arch is None else net_arch,
            features_extractor_class=features_extractor_class,
            lstm_hidden_size=lstm_hidden_size,
            enable_critic_lstm=enable_critic_lstm,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            **kwargs,
        )

    def extract_features(  # type: ignore[override]
        self, obs: dict[str, th.Tensor], features_extractor: BaseFeaturesExtractor | None = None
    ) -> th.Tensor | tuple[th.Tensor, th.Tensor]:
        """As the parent, but in training mode the padding rows of a batch (RecurrentPPO pads sequences
        with all-zero observations; a real one has a one-hot ``goal``) skip the extractor and get zero
        features. Padding only follows the real steps of a sequence and is masked out of the losses.
        """
        real = obs["goal"].any(dim=-1)
        if not self.training or bool(real.all()):
            return super().extract_features(obs, features_extractor)
        features = super().extract_features({key: value[real] for key, value in obs.items()}, features_extractor)

        def pad(rows: th.Tensor) -> th.Tensor:
            return rows.new_zeros((real.shape[0], *rows.shape[1:])).index_put((real,), rows)

        return tuple(map(pad, features)) if isinstance(features, tuple) else pad(features)

    @staticmethod
    def _process_sequence(
        features: th.Tensor,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The stock pass, computed faster when episodes only start at a sequence's first step (always so
        in RecurrentPPO training batches and in rollouts): the initial states of the sequences that start
        an episode are zeroed, then the padded (n_seq x length) batch runs in one LSTM call, or through
        ``lstm_cell`` when the length is 1. A start later in a sequence falls back to the stock pass.
        """
        n_seq = lstm_states[0].shape[1]
        starts = episode_starts.reshape((n_seq, -1))
        if starts.shape[1] > 1 and starts[:, 1:].any():  # one step: no later start to look for
            return RecurrentMultiInputActorCriticPolicy._process_sequence(features, lstm_states, episode_starts, lstm)
        keep = (1.0 - starts[:, 0]).view(1, n_seq, 1)
        lstm_states = (keep * lstm_states[0], keep * lstm_states[1])
        if starts.shape[1] == 1 and lstm.proj_size == 0 and lstm.dropout == 0:
            return _lstm_step(features, lstm_states, lstm)
        output, lstm_states = lstm(features.reshape((n_seq, -1, lstm.input_size)).swapaxes(0, 1), lstm_states)
        return th.flatten(output.transpose(0, 1), start_dim=0, end_dim=1), lstm_states

    def set_training_mode(self, mode: bool) -> None:
        """As the parent, but skipped when already in ``mode`` (walking the modules costs ~0.2 ms a step)."""
        if mode != self.training:
            super().set_training_mode(mode)


def _lstm_step(
    features: th.Tensor, lstm_states: tuple[th.Tensor, th.Tensor], lstm: nn.LSTM
) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
    """One time step of ``lstm`` (features: (n_seq, input_size)) with ``th.lstm_cell``, layer by layer:
    the same result as calling ``lstm``, several times cheaper on CPU.
    """
    hidden, cell = [], []
    for layer, weights in enumerate(lstm.all_weights):
        h, c = th.lstm_cell(features, (lstm_states[0][layer], lstm_states[1][layer]), *weights)
        hidden.append(h)
        cell.append(c)
        features = h
    return features, (th.stack(hidden), th.stack(cell))
