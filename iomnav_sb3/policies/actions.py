"""Categorical actions without distribution objects: what SB3's CategoricalDistribution computes, op for op."""

from __future__ import annotations

import math

import torch as th


def draw_categorical(logits: th.Tensor, deterministic: bool) -> th.Tensor:
    """Actions (B,) for action ``logits`` (B, n), as SB3's ``CategoricalDistribution.get_actions`` draws
    them: the most likely action, or ``multinomial``'s draw of one sample per row, argmax(p / q) with
    q ~ Exp(1), made here without its checks of the probabilities (several reductions, most of the cost
    at rollout batch sizes), so the same random state gives the same actions. Logits with a NaN or an
    infinity raise a ValueError, as ``multinomial`` would."""
    if not math.isfinite(float(logits.sum())):  # one reduction: cheaper than isfinite(logits).all()
        raise ValueError("The action logits hold NaN or infinite values: the policy's parameters have diverged.")
    if deterministic:
        return logits.argmax(dim=-1)
    probabilities = th.softmax(logits, dim=-1)
    return (probabilities / th.empty_like(probabilities).exponential_()).argmax(dim=-1)


def categorical_actions(logits: th.Tensor, deterministic: bool) -> tuple[th.Tensor, th.Tensor]:
    """Actions (B,) drawn by :func:`draw_categorical` and their log-probabilities (B,)."""
    actions = draw_categorical(logits, deterministic)
    return actions, th.log_softmax(logits, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def categorical_log_prob_entropy(logits: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Log-probabilities of ``actions`` (B,) and entropies (B,) under ``logits`` (B, n): SB3's
    ``CategoricalDistribution.log_prob`` and ``entropy``, up to float rounding, in four operations."""
    log_probs = th.log_softmax(logits, dim=-1)
    entropy = -(log_probs.exp() * log_probs).sum(dim=-1)
    return log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1), entropy
