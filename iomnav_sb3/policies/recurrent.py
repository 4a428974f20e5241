"""IOMLstmPolicy: the IOM/NTMA extractor, an LSTM actor, and CPU-fast training, rollout and predict passes."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.recurrent.policies import RecurrentMultiInputActorCriticPolicy
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from iomnav_sb3.policies.actions import (
    KNOWN_BLOCKED_KEYS,
    categorical_actions,
    categorical_log_prob_entropy,
    draw_categorical,
    mask_known_blocked,
)
from iomnav_sb3.policies.extractor import IOMNavExtractor
from iomnav_sb3.policies.inference import FastPredictMixin
from iomnav_sb3.policies.layers import ONE, finite, lstm_step
from iomnav_sb3.policies.sequences import SequenceBatch
from iomnav_sb3.policies.traced import current_recording, traced_call


class IOMLstmPolicy(FastPredictMixin, RecurrentMultiInputActorCriticPolicy):
    """RecurrentPPO policy with CPU-friendly defaults, so it needs no ``policy_kwargs``.

    Defaults: :class:`IOMNavExtractor` (128 features) shared by actor and critic; one LSTM (64 units)
    for the actor, as in the paper's LSTM policy; a feed-forward critic on s_t (which already carries
    the IOM and target memories), so the value loss also trains the extractor; a linear action head
    and a 64-unit value layer; fused Adam. Pass ``enable_critic_lstm=True`` for a second LSTM in the critic.

    Three passes differ from the parent's, with the same results (tested against it):

    * training (:meth:`evaluate_actions`) on a :class:`SequenceBatch` (from
      :class:`~iomnav_sb3.policies.buffer.FastSequenceBuffer`, or :meth:`SequenceBatch.of_cells`) runs the
      real rows only, the LSTM one call per group of sequences of similar length (RecurrentPPO pads its
      batches, often to more than half padding rows); a padded dict takes the parent's pass;
    * one-step sequences (rollout steps, ``predict``) run the LSTM by ``lstm_cell`` (:meth:`_process_sequence`);
    * with a Discrete action space, actions and log-probabilities come from the logits without
      distribution objects (:mod:`~iomnav_sb3.policies.actions`).

    With ``known_blocked_mask`` (ours, off by default), MoveAhead gets no probability where the agent's own
    IOM marks the heading it faces impassable at its cell (:func:`~iomnav_sb3.policies.actions.mask_known_blocked`),
    in every pass alike (rollouts, training, ``predict``), as an invalid-action mask: the policy learns the
    masked distribution, and a known collision is never repeated.

    :param known_blocked_mask: mask MoveAhead where the IOM knows it is blocked (a Discrete action space and
        the observation keys ``iom``, ``iom_current`` and ``heading``; training batches as :class:`SequenceBatch`).
    Other parameters: as :class:`RecurrentMultiInputActorCriticPolicy`, with the defaults above.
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
        known_blocked_mask: bool = False,
        **kwargs: Any,
    ) -> None:
        missing = [key for key in KNOWN_BLOCKED_KEYS if key not in getattr(observation_space, "spaces", {})]
        if known_blocked_mask and (missing or not isinstance(action_space, spaces.Discrete)):
            raise ValueError(
                f"known_blocked_mask=True needs a Discrete action space and the observation keys {KNOWN_BLOCKED_KEYS} "
                f"(missing: {missing}, actions: {action_space}); use the env of this package or known_blocked_mask=False."
            )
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
        self.known_blocked_mask = known_blocked_mask

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(super()._get_constructor_parameters(), known_blocked_mask=self.known_blocked_mask)

    def _logits(self, latent_pi: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        """The action head's logits for the actor's latents of ``obs``, masked by ``known_blocked_mask``."""
        logits = self.action_net(latent_pi)
        return mask_known_blocked(logits, obs) if self.known_blocked_mask else logits

    @property
    def _discrete(self) -> bool:
        """Whether actions are categorical (the distribution-free passes apply)."""
        return isinstance(self.action_dist, CategoricalDistribution)

    def forward(
        self, obs: dict[str, th.Tensor], lstm_states: RNNStates, episode_starts: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, RNNStates]:
        """As the parent (RecurrentPPO's rollout steps), without distribution objects for Discrete actions.
        Eager, not recorded as ``predict``'s step is: with the recorded step (float rounding of another
        runtime, ~1e-5), the headline recipe trained worse models on 6 of 7 val seeds (SR 89.7 against 91.8
        on average, wrong Dones 7.8 against 5.5%; issue #23's note), for no reason found; eagerly, training
        computes the bits of the committed runs."""
        if not self._discrete:
            return super().forward(obs, lstm_states, episode_starts, deterministic)
        logits, values, states_pi, states_vf = self._rollout_step(obs, lstm_states, episode_starts)
        actions, log_prob = categorical_actions(logits, deterministic)
        return actions, values, log_prob, RNNStates(states_pi, states_vf)

    def _rollout_step(
        self, obs: dict[str, th.Tensor], lstm_states: RNNStates, episode_starts: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, tuple[th.Tensor, th.Tensor], tuple[th.Tensor, th.Tensor]]:
        """Action logits, values and the actor's and critic's LSTM states of a rollout step."""
        pi_states, vf_states = lstm_states
        pi_features, vf_features = self._features(obs)
        latent_pi, states_pi = self._process_sequence(pi_features, pi_states, episode_starts, self.lstm_actor)
        if self.lstm_critic is not None:
            latent_vf, states_vf = self._process_sequence(vf_features, vf_states, episode_starts, self.lstm_critic)
        elif self.shared_lstm:  # the actor's LSTM, without gradient into it
            latent_vf, states_vf = latent_pi.detach(), (states_pi[0].detach(), states_pi[1].detach())
        else:
            latent_vf, states_vf = self.critic(vf_features), states_pi
        logits = self._logits(self.mlp_extractor.forward_actor(latent_pi), obs)
        return logits, self.value_net(self.mlp_extractor.forward_critic(latent_vf)), states_pi, states_vf

    def evaluate_actions(  # type: ignore[override]
        self,
        obs: dict[str, th.Tensor] | SequenceBatch,
        actions: th.Tensor,
        lstm_states: RNNStates,
        episode_starts: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """As the parent. A :class:`SequenceBatch` is computed on its real rows only, the LSTM by length
        buckets; the padding rows get zero values, log-probabilities and entropies (RecurrentPPO masks them
        out of its losses). A padded dict of observations takes the parent's pass."""
        if not isinstance(obs, SequenceBatch):
            if self.known_blocked_mask:
                raise ValueError(
                    "known_blocked_mask=True trains on SequenceBatch observations only: give RecurrentPPO the "
                    "iomnav_sb3.policies.FastSequenceBuffer callback."
                )
            return super().evaluate_actions(obs, actions, lstm_states, episode_starts)
        buckets = obs.buckets
        pi_features, vf_features = self._features(obs.observations)
        latent_pi = buckets.run_lstm(pi_features, lstm_states.pi, episode_starts, self.lstm_actor)
        if self.lstm_critic is not None:
            latent_vf = buckets.run_lstm(vf_features, lstm_states.vf, episode_starts, self.lstm_critic)
        elif self.shared_lstm:  # the actor's LSTM, without gradient into it
            latent_vf = latent_pi.detach()
        else:
            latent_vf = self.critic(vf_features)
        latent_pi = self.mlp_extractor.forward_actor(latent_pi)
        actions = actions.index_select(0, buckets.rows)
        if self._discrete:
            log_prob, entropy = categorical_log_prob_entropy(self._logits(latent_pi, obs.observations), actions)
        else:
            distribution = self._get_action_dist_from_latent(latent_pi)
            log_prob, entropy = distribution.log_prob(actions), distribution.entropy()
        values = self.value_net(self.mlp_extractor.forward_critic(latent_vf))
        return buckets.scatter(values), buckets.scatter(log_prob), buckets.scatter(entropy)

    def _predict_arrays(
        self, observation: Any, state: tuple[np.ndarray, ...] | None, episode_start: Any, deterministic: bool
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """``predict`` as the parent's, with less work per call for Discrete actions: the observations, states
        and episode starts stay arrays for the recorded decision step (:meth:`_recorded_prediction`), and
        become tensors without copies for the eager one, whose results become arrays without device moves on
        CPU."""
        if not self._discrete:
            return super()._predict_arrays(observation, state, episode_start, deterministic)
        self.set_training_mode(False)
        arrays = self.obs_to_arrays(observation)
        obs, vectorized = self.obs_to_tensor(observation) if arrays is None else arrays
        n_envs = next(iter(obs.values())).shape[0] if isinstance(obs, dict) else obs.shape[0]
        lstm = self.lstm_actor
        if state is None:
            states = tuple(np.zeros((lstm.num_layers, n_envs, lstm.hidden_size), np.float32) for _ in "hc")
        else:
            states = tuple(np.asarray(each, dtype=np.float32) for each in state[:2])
        starts = np.zeros(n_envs, np.float32) if episode_start is None else np.asarray(episode_start, np.float32)
        recorded = None if arrays is None else self._recorded_prediction(obs, states, starts, deterministic)
        if recorded is None:
            obs = obs if arrays is None else self.arrays_to_tensors(obs)
            device = self.device
            actions, next_states = self._predict(
                obs,
                tuple(th.from_numpy(each).to(device) for each in states),
                th.from_numpy(starts).to(device),
                deterministic,
            )
            states = (next_states[0].cpu().numpy(), next_states[1].cpu().numpy())
        else:
            actions, states = recorded
        actions = actions.cpu().numpy().reshape((-1, *self.action_space.shape))
        return (actions if vectorized else actions.squeeze(axis=0)), states

    def _recorded_prediction(
        self, obs: dict[str, np.ndarray], states: tuple[np.ndarray, ...], starts: np.ndarray, deterministic: bool
    ) -> tuple[th.Tensor, tuple[np.ndarray, np.ndarray]] | None:
        """``_predict``'s actions and next states, by the recorded ``_decision_step`` run on arrays (no tensors
        in or out), where its session is current, the policy is on CPU and the states and starts fit the
        observations; None otherwise, and where the logits are not finite (``_predict`` takes the call, and
        its eager step's checks name the problem)."""
        if self.device.type != "cpu":
            return None
        lstm, n_envs = self.lstm_actor, next(iter(obs.values())).shape[0]
        if starts.shape != (n_envs,) or any(
            each.shape != (lstm.num_layers, n_envs, lstm.hidden_size) for each in states
        ):
            return None
        recorded = current_recording(self, "_decision_step")
        if recorded is None:
            return None
        logits, next_states = recorded.run_arrays(obs, states, starts)
        logits = th.from_numpy(logits)
        return (draw_categorical(logits, deterministic), next_states) if finite(logits) else None

    def _predict(
        self,
        observation: dict[str, th.Tensor],
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[th.Tensor, tuple[th.Tensor, ...]]:
        """As the parent (``predict``'s step), without distribution objects for Discrete actions."""
        if not self._discrete:
            return super()._predict(observation, lstm_states, episode_starts, deterministic)
        logits, lstm_states = self._traced_decision_step(observation, lstm_states, episode_starts)
        return draw_categorical(logits, deterministic), lstm_states

    def _decision_step(
        self, observation: dict[str, th.Tensor], lstm_states: tuple[th.Tensor, th.Tensor], episode_starts: th.Tensor
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """Action logits and the actor's LSTM states of a ``predict`` step."""
        latent_pi, lstm_states = self._actor_latent_step(observation, lstm_states, episode_starts)
        return self._logits(latent_pi, observation), lstm_states

    def _actor_latent_step(
        self, observation: dict[str, th.Tensor], lstm_states: tuple[th.Tensor, th.Tensor], episode_starts: th.Tensor
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The actor's latent (the input of its action head) and LSTM states of a ``predict`` step."""
        features = self._features(observation)[0]
        latent_pi, lstm_states = self._process_sequence(features, lstm_states, episode_starts, self.lstm_actor)
        return self.mlp_extractor.forward_actor(latent_pi), lstm_states

    def _traced_decision_step(
        self, obs: dict[str, th.Tensor], lstm_states: tuple[th.Tensor, th.Tensor], episode_starts: th.Tensor
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """:meth:`_decision_step`, by its recorded graph (:mod:`~iomnav_sb3.policies.traced`) for a forward-only
        step of one row per sequence in evaluation mode on CPU; eagerly otherwise, or where the graph's logits
        are not finite (so the eager step's checks name the problem)."""
        hidden = lstm_states[0]
        if (
            self.training
            or th.is_grad_enabled()
            or not isinstance(obs, dict)
            or hidden.shape[1] != episode_starts.shape[0]
            or hidden.device.type != "cpu"  # the graphs run on onnxruntime's CPU executor
        ):
            return self._decision_step(obs, lstm_states, episode_starts)
        outputs = traced_call(self, "_decision_step", obs, lstm_states, episode_starts)
        if not finite(outputs[0]):
            return self._decision_step(obs, lstm_states, episode_starts)
        return outputs

    def _features(self, obs: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        """(actor features, critic features), as ``extract_features`` gives them. A Dict of float32 non-image
        Boxes goes to the extractor as it is: SB3's preprocessing would only cast each key to float (an
        operation per key, each step)."""
        if self._box_spaces() is None or any(value.dtype != th.float32 for value in obs.values()):
            features = self.extract_features(obs)
            return (features, features) if self.share_features_extractor else features
        if self.share_features_extractor:
            features = self.features_extractor(obs)
            return features, features
        return self.pi_features_extractor(obs), self.vf_features_extractor(obs)

    @staticmethod
    def _process_sequence(
        features: th.Tensor,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The parent's pass (used by every pass of the parent's too), faster when episodes only start at a
        sequence's first step: those sequences' initial states are zeroed, then the padded (n_seq x length)
        batch runs in one LSTM call, or by ``lstm_cell`` when the length is 1. An episode start later in a
        sequence falls back to the parent's step-by-step pass."""
        n_seq = lstm_states[0].shape[1]
        starts = episode_starts.reshape((n_seq, -1))
        if starts.shape[1] > 1 and starts[:, 1:].any():
            return RecurrentMultiInputActorCriticPolicy._process_sequence(features, lstm_states, episode_starts, lstm)
        keep = (ONE - starts[..., :1]).view(1, n_seq, 1)
        lstm_states = (keep * lstm_states[0], keep * lstm_states[1])
        if starts.shape[1] == 1 and lstm.proj_size == 0 and lstm.dropout == 0:
            return lstm_step(features, lstm_states, lstm)
        output, lstm_states = lstm(features.reshape((n_seq, -1, lstm.input_size)).swapaxes(0, 1), lstm_states)
        return th.flatten(output.transpose(0, 1), start_dim=0, end_dim=1), lstm_states

    def set_training_mode(self, mode: bool) -> None:
        """As the parent, but skipped when already in ``mode`` (walking the modules costs ~0.2 ms a step)."""
        if mode != self.training:
            super().set_training_mode(mode)
