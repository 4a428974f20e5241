"""The LSTM's sequence passes and the padded buffer: the stock results from fewer calls."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from helpers import minibatches, recurrent_model
from sb3_contrib.common.recurrent.buffers import RecurrentDictRolloutBuffer
from sb3_contrib.common.recurrent.policies import (
    RecurrentActorCriticPolicy,
    RecurrentMultiInputActorCriticPolicy,
)
from torch import nn

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import (
    FastSequenceBuffer,
    IOMLstmPolicy,
    PaddedDictRolloutBuffer,
    sequences,
)
from iomnav_sb3.policies.sequences import LengthBuckets, SequenceBatch


def stock_and_ours(lstm: nn.LSTM, features: th.Tensor, states: tuple, starts: th.Tensor) -> list[list[th.Tensor]]:
    """Outputs, final states and gradients (features, initial states, weights) of both passes."""
    results = []
    for process in (RecurrentActorCriticPolicy._process_sequence, IOMLstmPolicy._process_sequence):
        inputs = [features.clone().requires_grad_(), *(s.clone().requires_grad_() for s in states)]
        lstm.zero_grad()
        output, (hidden, cell) = process(inputs[0], (inputs[1], inputs[2]), starts, lstm)
        (output.sin().sum() + hidden.cos().sum() + (cell * cell).sum()).backward()
        results.append([output, hidden, cell, *(x.grad for x in inputs), *(p.grad.clone() for p in lstm.parameters())])
    return results


@pytest.mark.parametrize("num_layers", [1, 2])
@pytest.mark.parametrize(
    ("length", "starts"),
    [
        (6, {(0, 0), (2, 0), (3, 0)}),  # starts at the first step only: one LSTM call
        (6, set()),
        (6, {(0, 0), (1, 3), (3, 5)}),  # a start mid-sequence: stock per-step fallback
        (1, {(1, 0), (2, 0)}),  # rollout collection: lstm_cell
    ],
)
def test_fast_sequence_pass_matches_stock(num_layers, length, starts):
    th.manual_seed(0)
    n_seq, lstm = 4, nn.LSTM(5, 7, num_layers=num_layers)
    episode_starts = th.zeros(n_seq, length)
    for seq, step in starts:
        episode_starts[seq, step] = 1.0
    states = (th.randn(num_layers, n_seq, 7), th.randn(num_layers, n_seq, 7))
    stock, ours = stock_and_ours(lstm, th.randn(n_seq * length, 5), states, episode_starts.flatten())
    for expected, actual in zip(stock, ours, strict=True):
        th.testing.assert_close(actual, expected, rtol=1e-6, atol=1e-6)


def test_first_step_starts_run_one_lstm_call():
    lstm, calls = nn.LSTM(5, 7), []
    lstm.register_forward_hook(lambda *_: calls.append(1))
    starts = th.zeros(3, 8)
    starts[:, 0] = 1.0
    IOMLstmPolicy._process_sequence(th.randn(24, 5), (th.zeros(1, 3, 7), th.zeros(1, 3, 7)), starts.flatten(), lstm)
    assert len(calls) == 1


@pytest.mark.parametrize("policy_kwargs", [{}, dict(enable_critic_lstm=True, n_lstm_layers=2)])
def test_training_batches_match_the_stock_policy(policy_kwargs, monkeypatch):
    """evaluate_actions on RecurrentPPO's padded batches (real rows only, LSTM by length buckets), given
    padded or bucketed observations: the values, log-probs, entropies and gradients of the stock pass
    (extractor on every row, per-step LSTM) on the padded batch."""
    monkeypatch.setattr(sequences, "CALL_COST_IN_ROWS", 1)  # many buckets, to exercise their bookkeeping
    model = recurrent_model(2, n_steps=64, batch_size=48, **policy_kwargs)
    model.learn(128, callback=FastSequenceBuffer())
    assert model.rollout_buffer.sequence_batches
    policy = model.policy
    policy.features_extractor.target_memory.dropout.p = 0.0
    policy.set_training_mode(True)
    padded_rows = buckets = 0
    for data, bucketed in zip(*(minibatches(model.rollout_buffer, 48, bucketed) for bucketed in (False, True))):
        assert isinstance(bucketed.observations, SequenceBatch)
        mask, actions = data.mask > 0, data.actions.long().flatten()
        padded_rows += int((~mask).sum())
        buckets += len(bucketed.observations.buckets.buckets)
        results = []
        for evaluate, observations in (
            (IOMLstmPolicy.evaluate_actions, bucketed.observations),
            (IOMLstmPolicy.evaluate_actions, data.observations),
            (RecurrentMultiInputActorCriticPolicy.evaluate_actions, data.observations),
        ):
            policy.zero_grad()
            values, log_prob, entropy = evaluate(policy, observations, actions, data.lstm_states, data.episode_starts)
            (values.flatten()[mask].sum() + log_prob[mask].sum() + entropy[mask].sum()).backward()
            results.append(
                [values.flatten()[mask], log_prob[mask], entropy[mask], *(p.grad.clone() for p in policy.parameters())]
            )
        for actual_bucketed, actual, expected in zip(*results, strict=True):
            th.testing.assert_close(actual_bucketed, expected, rtol=1e-5, atol=1e-6)
            th.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-6)
    assert padded_rows > 0 and buckets > len(list(model.rollout_buffer.get(48)))  # some batch ran several buckets


def test_bucketed_observations_are_the_real_rows_in_bucket_order():
    model = recurrent_model(2, n_steps=40, batch_size=32)
    model.learn(80, callback=FastSequenceBuffer())
    for padded, bucketed in zip(*(minibatches(model.rollout_buffer, 32, bucketed) for bucketed in (False, True))):
        rows = bucketed.observations.buckets.rows
        assert sorted(rows.tolist()) == padded.mask.nonzero().flatten().tolist()
        for key, value in padded.observations.items():
            assert th.equal(bucketed.observations.observations[key], value[rows])


@pytest.mark.parametrize(
    ("lengths", "starts_mid_sequence"),
    [([5, 1, 3, 1, 1, 2], False), ([40, 2, 2, 1, 1, 1, 1, 1, 1], False), ([3, 3], True)],
)
def test_length_buckets_run_the_padded_lstm_on_real_rows_only(lengths, starts_mid_sequence):
    th.manual_seed(0)
    n_seq, longest, lstm = len(lengths), max(lengths), nn.LSTM(5, 7)
    real = th.arange(longest) < th.tensor(lengths)[:, None]  # (n_seq, longest)
    episode_starts = th.zeros(n_seq, longest)
    episode_starts[::2, 0] = 1.0
    if starts_mid_sequence:
        episode_starts[0, 1] = 1.0
    buckets = LengthBuckets.of(real.flatten(), episode_starts.flatten(), n_seq)
    if starts_mid_sequence:
        assert buckets is None
        return
    assert sorted(buckets.rows.tolist()) == real.flatten().nonzero().flatten().tolist()
    features = th.randn(n_seq * longest, 5)
    states = (th.randn(1, n_seq, 7), th.randn(1, n_seq, 7))
    expected, _ = RecurrentActorCriticPolicy._process_sequence(features, states, episode_starts.flatten(), lstm)
    output = buckets.run_lstm(features[buckets.rows], states, episode_starts.flatten(), lstm)
    th.testing.assert_close(output, expected[buckets.rows], rtol=1e-6, atol=1e-6)
    scattered = buckets.scatter(output)
    th.testing.assert_close(scattered[real.flatten()], expected[real.flatten()], rtol=1e-6, atol=1e-6)
    assert (scattered[~real.flatten()] == 0).all()
    assert len(buckets.buckets) == (1 if longest < 10 else 2)  # the 40-step sequence runs alone
    for bucket in buckets.buckets:  # shapes on the grid
        assert bucket.length == sequences.grid_size(bucket.length)
        assert len(bucket.sequences) == sequences.grid_size(len(bucket.sequences))


def test_grid_size_rounds_up_by_at_most_a_quarter():
    sizes = [sequences.grid_size(n) for n in range(1, 257)]
    assert sizes[:8] == list(range(1, 9))
    assert all(n <= size <= 1.25 * n for n, size in enumerate(sizes, start=1))
    assert len(set(sizes)) == 8 + 4 * 5  # exact to 8, then 4 sizes per octave up to 256


def test_length_buckets_refuse_gaps():
    real = th.tensor([[True, False, True], [True, True, False]])
    assert LengthBuckets.of(real.flatten(), th.zeros(6), 2) is None


def test_padded_buffer_gives_the_stock_minibatches():
    model = recurrent_model(3, n_steps=40, batch_size=32)
    model.learn(120, callback=FastSequenceBuffer())
    buffer = model.rollout_buffer
    assert type(buffer) is PaddedDictRolloutBuffer
    buffer.sequence_batches = False  # the padded observations of the stock buffer
    batches = []
    for buffer_class in (RecurrentDictRolloutBuffer, PaddedDictRolloutBuffer):
        buffer.__class__ = buffer_class
        np.random.seed(0)
        batches.append(list(buffer.get(32)))
    assert len(batches[0]) == 4
    for stock, ours in zip(*batches, strict=True):
        assert stock.observations.keys() == ours.observations.keys()
        for key in stock.observations:
            assert th.equal(stock.observations[key], ours.observations[key])
        for field in ("actions", "old_values", "old_log_prob", "advantages", "returns", "episode_starts", "mask"):
            assert th.equal(getattr(stock, field), getattr(ours, field)), field
        for stock_states, our_states in zip(stock.lstm_states, ours.lstm_states, strict=True):
            assert all(th.equal(a, b) for a, b in zip(stock_states, our_states, strict=True))
