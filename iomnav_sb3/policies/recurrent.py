"""IOMLstmPolicy: the IOM/NTMA extractor, an LSTM actor, and CPU-fast training, rollout and predict passes."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.recurrent.policies import RecurrentMultiInputActorCriticPolicy
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, MlpExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from iomnav_sb3.policies.actions import categorical_actions, categorical_log_prob_entropy, draw_categorical
from iomnav_sb3.policies.arrays import Array, LstmStates, NumpyOps, TorchOps
from iomnav_sb3.policies.extractor import IOMNavExtractor
from iomnav_sb3.policies.inference import FastPredictMixin
from iomnav_sb3.policies.layers import dense, sequential, supports_arrays
from iomnav_sb3.policies.sequences import BucketedObservations, LengthBuckets


class IOMLstmPolicy(FastPredictMixin, RecurrentMultiInputActorCriticPolicy):
    """RecurrentPPO policy with CPU-friendly defaults, so it needs no ``policy_kwargs``.

    Defaults: :class:`IOMNavExtractor` (128 features) shared by actor and critic; one LSTM (64 units)
    for the actor, as in the paper's LSTM policy; a feed-forward critic on s_t (which already carries
    the IOM and target memories), so the value loss also trains the extractor; a linear action head
    and a 64-unit value layer; fused Adam. Pass ``enable_critic_lstm=True`` for a second LSTM in the critic.

    Fast on CPU: a training batch runs its real rows only, the LSTM one call per group of sequences of
    similar length (see :meth:`evaluate_actions`; RecurrentPPO pads its batches, often to more than
    half padding rows); rollout steps and ``predict`` run in numpy on CPU (:mod:`~iomnav_sb3.policies.arrays`:
    about half the time of the same torch operations at these batch sizes; set ``numpy_inference = False``
    for torch) and draw actions without distribution objects.
    """

    accepts_bucketed_observations = True  # evaluate_actions takes BucketedObservations (see FastSequenceBuffer)
    numpy_inference = True  # rollout steps and predict in numpy where the modules allow (see _numpy_capable)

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

    def forward(
        self, obs: dict[str, th.Tensor], lstm_states: RNNStates, episode_starts: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, RNNStates]:
        """As the parent (rollout collection), with :func:`categorical_actions` for a Discrete action space;
        RecurrentPPO's rollout steps (without autograd, eval mode) run in numpy where :meth:`_numpy_step` allows."""
        if not isinstance(self.action_dist, CategoricalDistribution):
            return super().forward(obs, lstm_states, episode_starts, deterministic)
        if not th.is_grad_enabled() and not th.is_inference_mode_enabled():  # RecurrentPPO's rollouts
            if self._numpy_step(obs, episode_starts, lstm_states.pi[0].shape[1]):
                return self._forward_in_numpy(obs, lstm_states, episode_starts, deterministic)
            with th.inference_mode():
                return self.forward(obs, lstm_states, episode_starts, deterministic)
        pi_features, vf_features = self._features(obs)
        latent_pi, states_pi = self._process_sequence(pi_features, lstm_states.pi, episode_starts, self.lstm_actor)
        latent_vf, states_vf = self._critic_latent(
            vf_features, latent_pi, states_pi,
            lambda lstm: self._process_sequence(vf_features, lstm_states.vf, episode_starts, lstm),
        )
        actions, log_prob = categorical_actions(self._action_logits(latent_pi), deterministic)
        return actions, self._values(latent_vf), log_prob, RNNStates(states_pi, states_vf)

    def evaluate_actions(  # type: ignore[override]
        self, obs: dict[str, th.Tensor], actions: th.Tensor, lstm_states: RNNStates, episode_starts: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """As the parent, computed on the real rows only when episodes start only at a sequence's first
        step (every RecurrentPPO training batch): the extractor and heads see no padding rows, and the LSTM
        runs the sequences grouped by length (:class:`LengthBuckets`). Padding rows (all-zero observations;
        a real one has a one-hot ``goal``) get zero values, log-probabilities and entropies; RecurrentPPO
        masks them out of its losses. Other batches (or observations without ``goal``) take the parent's pass.
        :class:`BucketedObservations` (from :class:`~iomnav_sb3.policies.buffer.FastSequenceBuffer`) hold
        the real rows already, with their buckets.
        """
        if isinstance(obs, BucketedObservations):
            buckets, real_obs = obs.buckets, obs
        else:
            buckets = None if "goal" not in obs else LengthBuckets.of(
                obs["goal"].any(dim=-1), episode_starts, lstm_states.pi[0].shape[1]
            )
            if buckets is None:
                return super().evaluate_actions(obs, actions, lstm_states, episode_starts)
            real_obs = {key: value.index_select(0, buckets.rows) for key, value in obs.items()}
        rows = buckets.rows
        pi_features, vf_features = self._features(real_obs)
        latent_pi = buckets.run_lstm(pi_features, lstm_states.pi, episode_starts, self.lstm_actor)
        latent_vf, _ = self._critic_latent(
            vf_features, latent_pi, None,
            lambda lstm: (buckets.run_lstm(vf_features, lstm_states.vf, episode_starts, lstm), None),
        )
        actions = actions.index_select(0, rows)
        if isinstance(self.action_dist, CategoricalDistribution):
            log_prob, entropy = categorical_log_prob_entropy(self._action_logits(latent_pi), actions)
        else:
            distribution = self._get_action_dist_from_latent(self.mlp_extractor.forward_actor(latent_pi))
            log_prob, entropy = distribution.log_prob(actions), distribution.entropy()
        values = self._values(latent_vf)
        return buckets.scatter(values), buckets.scatter(log_prob), None if entropy is None else buckets.scatter(entropy)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """As the parent (the same actions and states), with less work per call for a Discrete action space
        (in numpy where :attr:`numpy_inference` allows)."""
        if not isinstance(self.action_dist, CategoricalDistribution) or not isinstance(observation, dict):
            return super().predict(observation, state, episode_start, deterministic)
        self.set_training_mode(False)
        in_numpy = self.numpy_inference and self._numpy_capable and self.device.type == "cpu"
        with th.inference_mode():
            if in_numpy:
                obs, vectorized = self.obs_to_arrays(observation)
                obs = {key: array.astype(np.float32, copy=False) for key, array in obs.items()}  # Box preprocessing
            else:
                obs, vectorized = self.obs_to_tensor(observation)
            n_envs, lstm = len(next(iter(obs.values()))), self.lstm_actor
            states = (np.zeros((lstm.num_layers, n_envs, lstm.hidden_size), np.float32),) * 2 if state is None else (
                tuple(np.asarray(s, dtype=np.float32) for s in state[:2])
            )
            starts = np.zeros(n_envs, np.float32) if episode_start is None else np.asarray(episode_start, np.float32)
            if not in_numpy:
                states, starts = tuple(th.from_numpy(s).to(self.device) for s in states), th.from_numpy(starts).to(self.device)
            latent, states = self._lstm_step(self._features(obs)[0], states, starts, lstm)
            actions = draw_categorical(self._action_logits(latent), deterministic)
            actions = (actions if in_numpy else actions.cpu().numpy()).reshape((-1, *self.action_space.shape))
            next_state = states if in_numpy else (states[0].cpu().numpy(), states[1].cpu().numpy())
        return (actions if vectorized else actions.squeeze(axis=0)), next_state

    def predict_values(
        self, obs: dict[str, th.Tensor], lstm_states: tuple[th.Tensor, th.Tensor], episode_starts: th.Tensor
    ) -> th.Tensor:
        """As the parent (RecurrentPPO's values of a rollout's last and truncated steps), in numpy where
        :meth:`_numpy_step` allows."""
        if th.is_grad_enabled() or not self._numpy_step(obs, episode_starts, lstm_states[0].shape[1]):
            return super().predict_values(obs, lstm_states, episode_starts)
        arrays = {key: value.numpy() for key, value in obs.items()}
        starts, states = episode_starts.numpy(), _as_arrays(lstm_states)
        vf_features = self._features(arrays)[1]
        latent_pi = self._lstm_step(vf_features, states, starts, self.lstm_actor)[0] if self.shared_lstm else None
        latent_vf, _ = self._critic_latent(
            vf_features, latent_pi, None, lambda lstm: self._lstm_step(vf_features, states, starts, lstm)
        )
        return th.from_numpy(self._values(latent_vf))

    def _numpy_step(self, obs: dict[str, th.Tensor], episode_starts: th.Tensor, n_seq: int) -> bool:
        """Whether this rollout step runs in numpy: one step per sequence, float32 CPU observations, eval mode."""
        return (
            self.numpy_inference and not self.training and self._numpy_capable
            and episode_starts.shape[0] == n_seq
            and all(value.dtype == th.float32 and value.device.type == "cpu" for value in obs.values())
        )

    @functools.cached_property
    def _numpy_capable(self) -> bool:
        """Whether the modules take numpy arrays: Box observations, extractors that do, LSTMs without
        projections, SB3's MlpExtractor of Linear/ReLU/Tanh layers and SB3's critic layouts."""
        extractors = (self.features_extractor,) if self.share_features_extractor else (
            self.pi_features_extractor, self.vf_features_extractor
        )
        return (
            self._box_observations
            and all(getattr(extractor, "numpy_inference", False) for extractor in extractors)
            and all(lstm is None or lstm.proj_size == 0 for lstm in (self.lstm_actor, self.lstm_critic))
            and type(self.mlp_extractor) is MlpExtractor
            and supports_arrays(self.mlp_extractor.policy_net) and supports_arrays(self.mlp_extractor.value_net)
            and (self.lstm_critic is not None or self.shared_lstm or type(self.critic) is nn.Linear)
        )

    def _forward_in_numpy(
        self, obs: dict[str, th.Tensor], lstm_states: RNNStates, episode_starts: th.Tensor, deterministic: bool
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, RNNStates]:
        """:meth:`forward` for one step, computed on numpy views of the tensors; returns tensors."""
        arrays, starts = {key: value.numpy() for key, value in obs.items()}, episode_starts.numpy()
        pi_features, vf_features = self._features(arrays)
        latent_pi, states_pi = self._lstm_step(pi_features, _as_arrays(lstm_states.pi), starts, self.lstm_actor)
        latent_vf, states_vf = self._critic_latent(
            vf_features, latent_pi, states_pi,
            lambda lstm: self._lstm_step(vf_features, _as_arrays(lstm_states.vf), starts, lstm),
        )
        actions, log_prob = categorical_actions(self._action_logits(latent_pi), deterministic)
        states = RNNStates(*(tuple(th.from_numpy(state) for state in pair) for pair in (states_pi, states_vf)))
        return th.from_numpy(actions), th.from_numpy(self._values(latent_vf)), th.from_numpy(log_prob), states

    @staticmethod
    def _lstm_step(features: Array, lstm_states: LstmStates, episode_starts: Array, lstm: nn.LSTM) -> tuple[Array, LstmStates]:
        """One step of ``lstm`` for each sequence (features: (n_seq, input_size)), the states zeroed where an
        episode starts: on numpy arrays with :meth:`NumpyOps.lstm_step`, on tensors by :meth:`_process_sequence`."""
        if not isinstance(features, np.ndarray):
            return IOMLstmPolicy._process_sequence(features, lstm_states, episode_starts, lstm)
        keep = (1.0 - episode_starts).reshape(1, -1, 1)
        return NumpyOps.lstm_step(features, (keep * lstm_states[0], keep * lstm_states[1]), lstm)

    def _features(self, obs: dict[str, Array]) -> tuple[Array, Array]:
        """(actor features, critic features), as ``extract_features`` gives them; float32 tensors of Box
        spaces skip SB3's preprocessing, which would return them unchanged, and so do numpy arrays (float32,
        of Box spaces: see :attr:`_numpy_capable`)."""
        tensors = not isinstance(next(iter(obs.values())), np.ndarray)
        if tensors and (not self._box_observations or not all(value.dtype == th.float32 for value in obs.values())):
            features = self.extract_features(obs)
            return (features, features) if self.share_features_extractor else features
        if self.share_features_extractor:
            features = self.features_extractor(obs)
            return features, features
        return self.pi_features_extractor(obs), self.vf_features_extractor(obs)

    @functools.cached_property
    def _box_observations(self) -> bool:
        """Whether every observation space is a Box (their float32 tensors need no preprocessing)."""
        return all(isinstance(space, spaces.Box) for space in self.observation_space.spaces.values())

    def _critic_latent(
        self,
        vf_features: th.Tensor,
        latent_pi: th.Tensor,
        states_pi: tuple[th.Tensor, th.Tensor] | None,
        run_critic_lstm: Callable[[nn.LSTM], tuple[th.Tensor, tuple[th.Tensor, th.Tensor] | None]],
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor] | None]:
        """The critic's latent and LSTM states, by the parent's three critic layouts: its own LSTM (run by
        ``run_critic_lstm``), the actor's LSTM without gradient, or a Linear layer on the features."""
        if self.lstm_critic is not None:
            return run_critic_lstm(self.lstm_critic)
        if self.shared_lstm:
            return _detached(latent_pi), None if states_pi is None else (_detached(states_pi[0]), _detached(states_pi[1]))
        return (dense(self.critic, vf_features) if type(self.critic) is nn.Linear else self.critic(vf_features)), states_pi

    def _action_logits(self, latent_pi: th.Tensor) -> th.Tensor:
        """``action_net(mlp_extractor.forward_actor(latent_pi))``, without module calls for SB3's MlpExtractor."""
        if type(self.mlp_extractor) is not MlpExtractor:
            return self.action_net(self.mlp_extractor.forward_actor(latent_pi))
        return dense(self.action_net, sequential(self.mlp_extractor.policy_net, latent_pi))

    def _values(self, latent_vf: th.Tensor) -> th.Tensor:
        """``value_net(mlp_extractor.forward_critic(latent_vf))``, without module calls for SB3's MlpExtractor."""
        if type(self.mlp_extractor) is not MlpExtractor:
            return self.value_net(self.mlp_extractor.forward_critic(latent_vf))
        return dense(self.value_net, sequential(self.mlp_extractor.value_net, latent_vf))

    @staticmethod
    def _process_sequence(
        features: th.Tensor,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The stock pass (rollouts, ``predict``, ``predict_values`` and the parent's evaluation), computed
        faster when episodes only start at a sequence's first step: the initial states of the sequences
        that start an episode are zeroed, then the padded (n_seq x length) batch runs in one LSTM call, or
        through ``lstm_cell`` when the length is 1. A start later in a sequence falls back to the stock pass.
        """
        n_seq = lstm_states[0].shape[1]
        starts = episode_starts.reshape((n_seq, -1))
        if starts.shape[1] > 1 and starts[:, 1:].any():  # one step: no later start to look for
            return RecurrentMultiInputActorCriticPolicy._process_sequence(features, lstm_states, episode_starts, lstm)
        keep = (1.0 - starts[:, 0]).view(1, n_seq, 1)
        lstm_states = (keep * lstm_states[0], keep * lstm_states[1])
        if starts.shape[1] == 1 and lstm.proj_size == 0 and lstm.dropout == 0:
            return TorchOps.lstm_step(features, lstm_states, lstm)
        output, lstm_states = lstm(features.reshape((n_seq, -1, lstm.input_size)).swapaxes(0, 1), lstm_states)
        return th.flatten(output.transpose(0, 1), start_dim=0, end_dim=1), lstm_states

    def set_training_mode(self, mode: bool) -> None:
        """As the parent, but skipped when already in ``mode`` (walking the modules costs ~0.2 ms a step)."""
        if mode != self.training:
            super().set_training_mode(mode)



def _as_arrays(states: tuple[th.Tensor, th.Tensor]) -> tuple[np.ndarray, np.ndarray]:
    return states[0].numpy(), states[1].numpy()


def _detached(value: Array) -> Array:
    return value.detach() if isinstance(value, th.Tensor) else value
