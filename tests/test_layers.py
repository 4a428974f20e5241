"""The small torch helpers: softmax and the categorical action helpers."""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.distributions import CategoricalDistribution

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies.actions import categorical_actions, categorical_log_prob_entropy
from iomnav_sb3.policies.layers import log_softmax, softmax


def test_categorical_helpers_match_sb3_distribution():
    th.manual_seed(0)
    logits = th.randn(64, 7) * 3
    distribution = CategoricalDistribution(7).proba_distribution(logits)
    actions = distribution.sample()
    log_prob, entropy = categorical_log_prob_entropy(logits, actions)
    th.testing.assert_close(log_prob, distribution.log_prob(actions))
    th.testing.assert_close(entropy, distribution.entropy())
    for deterministic in (True, False):
        th.manual_seed(1)
        expected = distribution.get_actions(deterministic=deterministic)
        th.manual_seed(1)
        drawn, drawn_log_prob = categorical_actions(logits, deterministic)
        assert th.equal(drawn, expected)
        th.testing.assert_close(drawn_log_prob, distribution.log_prob(expected))
    assert (drawn != drawn[0]).any()  # the draws vary


@pytest.mark.parametrize("shape", [(6, 4, 3), (6, 4, 27), (9, 5), (2, 1)])
@pytest.mark.parametrize("axis", [-1, 1])
def test_torch_softmax_of_any_axis_length_matches_torch(shape, axis):
    """Short axes take another memory layout (faster on CPU): same values and gradients."""
    th.manual_seed(0)
    inputs = th.randn(*shape, requires_grad=True)
    weights = th.randn(shape)
    ours_grad, reference_grad = (
        th.autograd.grad((f(inputs) * weights).sum(), inputs)[0]
        for f in (lambda x: softmax(x, axis), lambda x: th.softmax(x, dim=axis))
    )
    th.testing.assert_close(softmax(inputs, axis), th.softmax(inputs, dim=axis), rtol=0, atol=1e-7)
    th.testing.assert_close(ours_grad, reference_grad, rtol=0, atol=1e-6)
    ours_grad, reference_grad = (
        th.autograd.grad((f(inputs) * weights).sum(), inputs)[0]
        for f in (log_softmax, lambda x: th.log_softmax(x, dim=-1))
    )
    th.testing.assert_close(log_softmax(inputs), th.log_softmax(inputs, dim=-1), rtol=0, atol=1e-6)
    th.testing.assert_close(ours_grad, reference_grad, rtol=0, atol=1e-6)


@pytest.mark.parametrize("deterministic", [True, False])
def test_categorical_draws_refuse_non_finite_logits(deterministic):
    with pytest.raises(ValueError, match="NaN or infinite"):
        categorical_actions(th.tensor([[0.0, float("nan")], [0.0, 1.0]]), deterministic)
