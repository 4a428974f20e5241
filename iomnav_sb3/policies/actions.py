"""Categorical actions without distribution objects: what SB3's CategoricalDistribution computes, op for op,
on torch tensors or numpy arrays (see :mod:`iomnav_sb3.policies.arrays`)."""

from __future__ import annotations

import math

import torch as th

from iomnav_sb3.policies.arrays import Array, TorchOps, array_ops


def draw_categorical(logits: Array, deterministic: bool) -> Array:
    """Actions (B,) for action ``logits`` (B, n), as SB3's ``CategoricalDistribution.get_actions`` draws
    them: the most likely action, or ``multinomial``'s draw of one sample per row, argmax(p / q) with
    q ~ Exp(1) from torch's generator, made here without its checks of the probabilities (several
    reductions, most of the cost at rollout batch sizes), so the same random state gives the same actions.
    Logits with a NaN or an infinity raise a ValueError, as ``multinomial`` would."""
    if not math.isfinite(float(logits.sum())):  # one reduction: cheaper than isfinite(logits).all()
        raise ValueError("The action logits hold NaN or infinite values: the policy's parameters have diverged.")
    if deterministic:
        return logits.argmax(-1)
    ops = array_ops(logits)
    probabilities = ops.softmax(logits, -1)
    return (probabilities / ops.exponential_like(probabilities)).argmax(-1)


def categorical_actions(logits: Array, deterministic: bool) -> tuple[Array, Array]:
    """Actions (B,) drawn by :func:`draw_categorical` and their log-probabilities (B,)."""
    ops, actions = array_ops(logits), draw_categorical(logits, deterministic)
    return actions, ops.take_last(ops.log_softmax(logits), actions)


def categorical_log_prob_entropy(logits: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Log-probabilities of ``actions`` (B,) and entropies (B,) under ``logits`` (B, n): SB3's
    ``CategoricalDistribution.log_prob`` and ``entropy``, up to float rounding, in four operations."""
    log_probs = TorchOps.log_softmax(logits)
    entropy = -(log_probs.exp() * log_probs).sum(dim=-1)
    return TorchOps.take_last(log_probs, actions.long()), entropy
