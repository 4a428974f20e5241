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


class IOMLstmPolicy(RecurrentMultiInputActorCriticPolicy):
    """RecurrentPPO policy with CPU-friendly defaults, so it needs no ``policy_kwargs``.

    Defaults: :class:`IOMNavExtractor` (128 features) shared by actor and critic; one LSTM (128 units)
    for the actor, as in the paper's LSTM policy; a feed-forward critic on s_t (which already carries
    the IOM and target memories), so the value loss also trains the extractor; a linear action head
    and a 64-unit value layer. Pass ``enable_critic_lstm=True`` for a second LSTM in the critic.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = IOMNavExtractor,
        lstm_hidden_size: int = 128,
        enable_critic_lstm: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=dict(pi=[], vf=[64]) if net_arch is None else net_arch,
            features_extractor_class=features_extractor_class,
            lstm_hidden_size=lstm_hidden_size,
            enable_critic_lstm=enable_critic_lstm,
            **kwargs,
        )

    @staticmethod
    def _process_sequence(
        features: th.Tensor,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """Run the LSTM over (n_seq x length) padded sequences in one call when episodes only start at a
        sequence's first step (always so in RecurrentPPO training batches and single-step rollouts): the
        initial states of the sequences that start an episode are zeroed first. Otherwise fall back to
        the stock step-by-step pass.
        """
        n_seq = lstm_states[0].shape[1]
        starts = episode_starts.reshape((n_seq, -1))
        if starts[:, 1:].any():
            return RecurrentMultiInputActorCriticPolicy._process_sequence(features, lstm_states, episode_starts, lstm)
        keep = (1.0 - starts[:, 0]).view(1, n_seq, 1)
        sequences = features.reshape((n_seq, -1, lstm.input_size)).swapaxes(0, 1)
        output, lstm_states = lstm(sequences, (keep * lstm_states[0], keep * lstm_states[1]))
        return th.flatten(output.transpose(0, 1), start_dim=0, end_dim=1), lstm_states
