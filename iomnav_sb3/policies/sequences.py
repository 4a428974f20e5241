"""Training batches of RecurrentPPO regrouped by sequence length, so the LSTM computes few padding rows.

RecurrentPPO pads every sequence of a minibatch to the longest one (a flat ``(n_seq * max_length)`` batch,
sequence-major); with short episodes most rows are padding. :class:`LengthBuckets` sorts the sequences by
length and splits them into groups, one LSTM call each, padded only to the group's longest sequence.

A group's (length, sequences) shape is rounded up to a coarse grid (:func:`grid_size`): oneDNN builds an LSTM
kernel per shape (~0.75 ms forward + backward, about as much as the call itself) and caches it, so a few
dozen shapes that recur cost far less than hundreds that mostly do not.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch as th
from torch import nn

# One more LSTM call costs about as much as this many more padded rows (forward + backward of the oneDNN
# LSTM on one CPU thread, 128 inputs, 64 units, kernel cached: ~0.77 ms a call, ~4.1 us a row).
CALL_COST_IN_ROWS = 190


@dataclass(frozen=True)
class _Bucket:
    sequences: th.Tensor  # indices of its sequences in the batch, longest first, then n_seq (zero states) (n,)
    cells: th.Tensor  # per (step, sequence) cell, time-major: index of the real row, or the zero row (length * n,)
    length: int  # its longest sequence, rounded up by grid_size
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
        device, real = real.device, real.reshape(n_seq, -1).cpu().numpy()  # small: cheaper in numpy
        if (real[:, 1:] > real[:, :-1]).any() or episode_starts.reshape(n_seq, -1)[:, 1:].cpu().numpy().any():
            return None
        lengths = real.sum(axis=1)
        max_length, padding_cell = real.shape[1], int(lengths.sum())  # the zero row after the real rows
        order = np.argsort(-lengths, kind="stable")
        order = order[lengths[order] > 0]
        rows, buckets, offset = [], [], 0
        for sequences in np.split(order, _bucket_starts(lengths[order])):
            length, width = grid_size(int(lengths[sequences[0]])), grid_size(len(sequences))
            members, member_lengths = np.full(width, n_seq), np.zeros(width, lengths.dtype)  # then padding sequences
            members[: len(sequences)], member_lengths[: len(sequences)] = sequences, lengths[sequences]
            steps = np.arange(length)[:, None]
            filled = steps < member_lengths  # (length, width)
            count = int(filled.sum())
            rows.append((sequences[None, :] * max_length + steps)[filled[:, : len(sequences)]])
            cells = np.full(filled.shape, padding_cell)
            cells[filled] = offset + np.arange(count)
            buckets.append(
                _Bucket(
                    *(th.from_numpy(array).to(device) for array in (members, cells.ravel())),
                    length,
                    th.from_numpy(np.flatnonzero(filled)).to(device),
                )
            )
            offset += count
        return cls(th.from_numpy(np.concatenate(rows)).to(device), real.size, tuple(buckets))

    def run_lstm(
        self,
        features: th.Tensor,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
        lstm: nn.LSTM,
    ) -> th.Tensor:
        """LSTM outputs for ``features`` (real rows in bucket order), in the same order.

        ``lstm_states`` are the initial states of all sequences (n_layers, n_seq, hidden); those of the
        sequences whose first step starts an episode are zeroed, as in the stock pass, and a zero state is
        appended for the padding sequences of the buckets.
        """
        n_seq = lstm_states[0].shape[1]
        keep = th.cat((1.0 - episode_starts.reshape(n_seq, -1)[:, 0], episode_starts.new_zeros(1))).view(1, -1, 1)
        hidden, cell = (keep * nn.functional.pad(state, (0, 0, 0, 1)) for state in lstm_states)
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


@functools.cache
def grid_size(size: int) -> int:
    """``size`` rounded up to a coarse grid: exact up to 8, then in steps of a quarter of the power of two
    below it (10, 12, 14, 16, 20, 24, ...), so at most 25% more and 4 sizes per octave."""
    if size <= 8:
        return size
    step = (1 << (size.bit_length() - 1)) // 4
    return -(-size // step) * step


@dataclass(frozen=True)
class SequenceBatch:
    """The real rows of a padded batch of sequences (RecurrentPPO's minibatches, imitation batches),
    in the bucket order of ``buckets`` (built by :meth:`of_cells`): what :meth:`IOMLstmPolicy.evaluate_actions
    <iomnav_sb3.policies.recurrent.IOMLstmPolicy.evaluate_actions>` takes for its fast pass.

    :param observations: each key's real rows, in bucket order.
    :param buckets: the grouping, and where the rows go back in the padded batch.
    """

    observations: dict[str, th.Tensor]
    buckets: LengthBuckets

    @classmethod
    def of_cells(
        cls,
        sources: dict[str, th.Tensor],
        cells: th.Tensor,
        real: th.Tensor,
        n_seq: int,
        episode_starts: th.Tensor | None = None,
    ) -> SequenceBatch:
        """The batch of ``n_seq`` sequences whose padded cells (``n_seq * max_length``, sequence-major) are
        the rows ``cells`` of each key's ``sources``; ``real`` marks the real cells, a prefix of each
        sequence, and ``episode_starts`` (None: none) may mark only a sequence's first cell. Each key is
        gathered once, its real rows straight into bucket order."""
        starts = real.new_zeros(real.shape) if episode_starts is None else episode_starts
        buckets = LengthBuckets.of(real.bool(), starts, n_seq)
        if buckets is None:
            raise ValueError("The real cells must be a prefix of each sequence, starting an episode only at its first.")
        index = cells.index_select(0, buckets.rows)
        return cls({key: source.index_select(0, index) for key, source in sources.items()}, buckets)


def _bucket_starts(lengths: np.ndarray) -> list[int]:
    """Where groups start in ``lengths`` (sorted longest first) for the fewest LSTM cells (shapes rounded
    by :func:`grid_size`) plus ``CALL_COST_IN_ROWS`` per group: a dynamic programme over the distinct
    lengths (sequences of one length always share a group), in plain Python (a few dozen lengths: cheaper
    than numpy calls)."""
    values, first = np.unique(-lengths, return_index=True)  # distinct lengths (negated), longest first
    distinct, first = (-values).tolist(), first.tolist()
    ends = [*first[1:], len(lengths)]  # one past the last sequence of each distinct length
    best, start = [0] + [0] * len(distinct), [0] * (len(distinct) + 1)
    for j in range(1, len(distinct) + 1):  # the last group covers distinct lengths [i, j)
        best[j], start[j] = min(
            (best[i] + CALL_COST_IN_ROWS + grid_size(distinct[i]) * grid_size(ends[j - 1] - first[i]), i)
            for i in range(j)
        )
    starts, j = [], len(distinct)
    while j > 0:
        j = start[j]
        starts.append(first[j])
    return starts[::-1][1:]  # np.split points: without the first group's 0
