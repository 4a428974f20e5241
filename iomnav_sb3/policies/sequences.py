"""Training batches of RecurrentPPO regrouped by sequence length, so the LSTM computes few padding rows.

RecurrentPPO pads every sequence of a minibatch to the longest one (a flat ``(n_seq * max_length)`` batch,
sequence-major); with short episodes most rows are padding. :class:`LengthBuckets` sorts the sequences by
length and splits them into groups, one LSTM call each, padded only to the group's longest sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th
from torch import nn

# One more LSTM call costs about as much as this many more padded rows (forward + backward of the oneDNN
# LSTM on one CPU thread, 128 inputs, 64 units: ~0.8 ms a call, ~3.5 us a row).
CALL_COST_IN_ROWS = 230


@dataclass(frozen=True)
class _Bucket:
    sequences: th.Tensor  # indices of its sequences in the batch, longest first (n,)
    cells: th.Tensor  # per (step, sequence) cell, time-major: index of the real row, or the zero row (length * n,)
    length: int  # its longest sequence
    filled: th.Tensor  # the cells holding a real row, in the order of the real rows (rows,)


@dataclass(frozen=True)
class LengthBuckets:
    """A padded batch whose real steps are a prefix of each sequence, regrouped by length.

    The real rows are put in *bucket order* (bucket by bucket, time-major inside a bucket); ``rows``
    holds their positions in the padded batch, so ``batch[rows]`` is the batch in bucket order.
    """

    rows: th.Tensor
    padded_size: int
    buckets: tuple[_Bucket, ...]

    @classmethod
    def of(cls, real: th.Tensor, episode_starts: th.Tensor, n_seq: int) -> LengthBuckets | None:
        """Buckets for a padded batch with real-row mask ``real`` (n_seq * max_length,), or None where
        a sequence has a gap or an episode start after its first step (the stock pass handles those)."""
        real = real.reshape(n_seq, -1)
        if bool((real[:, 1:] > real[:, :-1]).any()) or bool(episode_starts.reshape(n_seq, -1)[:, 1:].any()):
            return None
        lengths, device = real.sum(dim=1).cpu().numpy(), real.device
        max_length, padding_cell = real.shape[1], int(lengths.sum())  # the zero row after the real rows
        order = np.argsort(-lengths, kind="stable")
        order = order[lengths[order] > 0]
        rows, buckets, offset = [], [], 0
        for sequences in np.split(order, _bucket_starts(lengths[order])):
            longest = int(lengths[sequences[0]])
            steps = np.arange(longest)[:, None]
            filled = steps < lengths[sequences][None, :]  # (longest, n) time-major
            count = int(filled.sum())
            rows.append((sequences[None, :] * max_length + steps)[filled])
            cells = np.full(filled.shape, padding_cell, dtype=np.int64)
            cells[filled] = offset + np.arange(count)
            buckets.append(_Bucket(*(th.from_numpy(array).to(device) for array in (sequences, cells.ravel())),
                                   longest, th.from_numpy(np.flatnonzero(filled.ravel())).to(device)))
            offset += count
        return cls(th.from_numpy(np.concatenate(rows)).to(device), real.numel(), tuple(buckets))

    def run_lstm(
        self, features: th.Tensor, lstm_states: tuple[th.Tensor, th.Tensor], episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> th.Tensor:
        """LSTM outputs for ``features`` (real rows in bucket order), in the same order.

        ``lstm_states`` are the initial states of all sequences (n_layers, n_seq, hidden); those of the
        sequences whose first step starts an episode are zeroed, as in the stock pass.
        """
        n_seq = lstm_states[0].shape[1]
        keep = (1.0 - episode_starts.reshape(n_seq, -1)[:, 0]).view(1, n_seq, 1)
        hidden, cell = keep * lstm_states[0], keep * lstm_states[1]
        padded = th.cat((features, features.new_zeros((1, features.shape[1]))))
        outputs = []
        for bucket in self.buckets:
            inputs = padded.index_select(0, bucket.cells).view(bucket.length, len(bucket.sequences), -1)
            initial = (hidden.index_select(1, bucket.sequences), cell.index_select(1, bucket.sequences))
            output, _ = lstm(inputs, initial)
            outputs.append(output.reshape(-1, output.shape[-1]).index_select(0, bucket.filled))
        return th.cat(outputs)

    def scatter(self, values: th.Tensor) -> th.Tensor:
        """Per-row ``values`` (in bucket order) placed at their rows of the padded batch; padding gets zeros."""
        return values.new_zeros((self.padded_size, *values.shape[1:])).index_put((self.rows,), values)


def _bucket_starts(lengths: np.ndarray) -> list[int]:
    """Where groups start in ``lengths`` (sorted longest first) for the fewest padded rows plus
    ``CALL_COST_IN_ROWS`` per group: a dynamic programme over the distinct lengths (sequences of one
    length always share a group), in plain Python (a few dozen lengths: cheaper than numpy calls)."""
    values, first = np.unique(-lengths, return_index=True)  # distinct lengths (negated), longest first
    distinct, first = (-values).tolist(), first.tolist()
    ends = [*first[1:], len(lengths)]  # one past the last sequence of each distinct length
    best, start = [0] + [0] * len(distinct), [0] * (len(distinct) + 1)
    for j in range(1, len(distinct) + 1):  # the last group covers distinct lengths [i, j)
        best[j], start[j] = min(
            (best[i] + CALL_COST_IN_ROWS + distinct[i] * (ends[j - 1] - first[i]), i) for i in range(j)
        )
    starts, j = [], len(distinct)
    while j > 0:
        j = start[j]
        starts.append(first[j])
    return starts[::-1][1:]  # np.split points: without the first group's 0
