"""Faster minibatches for RecurrentPPO: sequences padded by one gather per array, not one tensor per sequence.

RecurrentPPO builds its rollout buffer itself and takes no buffer class, so :class:`FastSequenceBuffer`
(a callback, usable as ``callback: iomnav_sb3.policies.FastSequenceBuffer`` in an rl_zoo3 config)
replaces the model's :class:`RecurrentDictRolloutBuffer` by a :class:`PaddedDictRolloutBuffer` of the
same size when training starts. For :class:`~iomnav_sb3.policies.recurrent.IOMLstmPolicy` the buffer
yields its observations as a :class:`~iomnav_sb3.policies.sequences.SequenceBatch` (the real rows
only, grouped for the LSTM), the one type that policy's fast training pass takes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from sb3_contrib.common.recurrent.buffers import RecurrentDictRolloutBuffer
from sb3_contrib.common.recurrent.type_aliases import RecurrentDictRolloutBufferSamples, RNNStates
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from iomnav_sb3.policies.recurrent import IOMLstmPolicy
from iomnav_sb3.policies.sequences import SequenceBatch


class PaddedDictRolloutBuffer(RecurrentDictRolloutBuffer):
    """The same minibatches as the parent (sequences cut at episode starts and env changes, zero padded
    to the longest), each array gathered by one ``index_select`` from a tensor copy of the rollout made
    once (with a zero row after it, which padding cells point at).

    With ``sequence_batches``, the observations come as a :class:`SequenceBatch`: the real rows only, in
    the order of their :class:`LengthBuckets` (the other fields stay padded, as RecurrentPPO's losses
    expect).

    :param sequence_batches: yield observations as :class:`SequenceBatch` (for a policy that takes them).
    Other parameters: as :class:`RecurrentDictRolloutBuffer`.
    """

    _FIELDS = ("actions", "values", "log_probs", "advantages", "returns", "episode_starts")

    def __init__(self, *args: Any, sequence_batches: bool = False, **kwargs: Any) -> None:
        self.sequence_batches = sequence_batches
        super().__init__(*args, **kwargs)

    @classmethod
    def like(cls, buffer: RecurrentDictRolloutBuffer, sequence_batches: bool) -> PaddedDictRolloutBuffer:
        """A buffer of ``buffer``'s sizes, spaces, device and GAE settings."""
        return cls(
            buffer.buffer_size,
            buffer.observation_space,
            buffer.action_space,
            buffer.hidden_state_shape,
            buffer.device,
            gae_lambda=buffer.gae_lambda,
            gamma=buffer.gamma,
            n_envs=buffer.n_envs,
            sequence_batches=sequence_batches,
        )

    def reset(self) -> None:
        super().reset()
        self._sources: dict[str, th.Tensor] | None = None

    def _padded_sources(self) -> dict[str, th.Tensor]:
        """Observation keys and per-step fields as (steps + 1, ...) float32 tensors, the last row zero."""
        if self._sources is None:
            arrays = {
                **{f"obs/{key}": obs for key, obs in self.observations.items()},
                **{name: getattr(self, name) for name in self._FIELDS},
            }
            self._sources = {
                name: th.from_numpy(
                    np.concatenate((array, np.zeros_like(array[:1]))).astype(np.float32, copy=False)
                ).to(self.device)
                for name, array in arrays.items()
            }
        return self._sources

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env_change: np.ndarray, env: VecNormalize | None = None
    ) -> RecurrentDictRolloutBufferSamples:
        starts = np.logical_or(self.episode_starts[batch_inds], env_change[batch_inds]).flatten()
        starts[0] = True
        self.seq_start_indices = np.flatnonzero(starts)
        lengths = np.diff(np.append(self.seq_start_indices, len(batch_inds)))
        steps = np.arange(lengths.max())
        valid = steps < lengths[:, None]  # (n_seq, max_length)
        padding_row = self.buffer_size * self.n_envs
        cells = np.where(valid, batch_inds[np.where(valid, self.seq_start_indices[:, None] + steps, 0)], padding_row)
        index = th.from_numpy(cells.ravel()).to(self.device)
        sources = self._padded_sources()
        padded = {name: sources[name].index_select(0, index) for name in self._FIELDS}

        def states(array: np.ndarray) -> th.Tensor:  # (n_layers, n_seq, dim)
            return self.to_torch(array[batch_inds[self.seq_start_indices]].swapaxes(0, 1)).contiguous()

        return RecurrentDictRolloutBufferSamples(
            observations=self._observations(sources, index, valid, padded["episode_starts"]),
            actions=padded["actions"],
            old_values=padded["values"].flatten(),
            old_log_prob=padded["log_probs"].flatten(),
            advantages=padded["advantages"].flatten(),
            returns=padded["returns"].flatten(),
            lstm_states=RNNStates(
                (states(self.hidden_states_pi), states(self.cell_states_pi)),
                (states(self.hidden_states_vf), states(self.cell_states_vf)),
            ),
            episode_starts=padded["episode_starts"].flatten(),
            mask=self.to_torch(valid.flatten().astype(np.float32)),
        )

    def _observations(
        self, sources: dict[str, th.Tensor], index: th.Tensor, valid: np.ndarray, episode_starts: th.Tensor
    ) -> dict[str, th.Tensor] | SequenceBatch:
        """The observations (from ``sources``) at the padded cells ``index`` (n_seq * max_length,), or, with
        ``sequence_batches``, those of the real cells (``valid``: (n_seq, max_length)) in bucket order."""
        observations = {key: sources[f"obs/{key}"] for key in self.observations}
        if not self.sequence_batches:
            return {key: source.index_select(0, index) for key, source in observations.items()}
        # Sequences are cut at episode starts, so each is one episode from its first row: buckets exist.
        real = th.from_numpy(valid.ravel()).to(self.device)
        return SequenceBatch.of_cells(observations, index, real, len(valid), episode_starts)


class FastSequenceBuffer(BaseCallback):
    """Give a RecurrentPPO model with a Dict observation space a :class:`PaddedDictRolloutBuffer` when
    training starts (yielding :class:`SequenceBatch` observations to an ``IOMLstmPolicy``)."""

    def _on_training_start(self) -> None:
        buffer = self.model.rollout_buffer
        if type(buffer) is RecurrentDictRolloutBuffer:  # not a buffer of the user's own class
            self.model.rollout_buffer = PaddedDictRolloutBuffer.like(
                buffer, sequence_batches=isinstance(self.model.policy, IOMLstmPolicy)
            )

    def _on_step(self) -> bool:
        return True
