"""Categorical actions from logits without distribution objects: what SB3's ``CategoricalDistribution``
computes (the same draws for the same random state), in a few tensor operations."""

from __future__ import annotations

import torch as th

from iomnav_sb3.constants import IOM_CODES, MOVE_AHEAD
from iomnav_sb3.envs.memories import IMPASSABLE
from iomnav_sb3.policies.layers import finite, log_softmax, softmax

MASKED_LOGIT = -1e4  # exp() underflows to 0 in float32: no probability; log-probabilities and entropies stay finite
KNOWN_BLOCKED_KEYS = ("iom", "iom_current", "heading")  # what :func:`mask_known_blocked` reads


def draw_categorical(logits: th.Tensor, deterministic: bool) -> th.Tensor:
    """Actions (B,) for ``logits`` (B, n): the most likely action, or ``multinomial``'s one-sample draw,
    argmax(p / q) with q ~ Exp(1), made here without its checks of the probabilities (most of the cost at
    rollout batch sizes), so the same random state gives the same actions. Non-finite logits raise."""
    if not finite(logits):
        raise ValueError("The action logits hold NaN or infinite values: the policy's parameters have diverged.")
    if deterministic:
        return logits.argmax(-1)
    probabilities = softmax(logits, -1)
    # Exp(1) draws in row-major order, as multinomial's (empty_like would keep the softmax's transposed strides)
    draws = th.empty(probabilities.shape, dtype=probabilities.dtype, device=probabilities.device).exponential_()
    return (probabilities / draws).argmax(-1)


def categorical_actions(logits: th.Tensor, deterministic: bool) -> tuple[th.Tensor, th.Tensor]:
    """Actions (B,) drawn by :func:`draw_categorical` and their log-probabilities (B,)."""
    actions = draw_categorical(logits, deterministic)
    return actions, log_softmax(logits).gather(-1, actions[:, None])[:, 0]


def categorical_log_prob_entropy(logits: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Log-probabilities of ``actions`` (B,) and entropies (B,) under ``logits`` (B, n), as SB3's
    ``CategoricalDistribution.log_prob`` and ``entropy`` (up to float rounding)."""
    log_probs = log_softmax(logits)
    entropy = -(log_probs.exp() * log_probs).sum(dim=-1)
    return log_probs.gather(-1, actions.long()[:, None])[:, 0], entropy


def mask_known_blocked(logits: th.Tensor, observations: dict[str, th.Tensor]) -> th.Tensor:
    """``logits`` (B, n) with MoveAhead at :data:`MASKED_LOGIT` where the agent's own IOM marks the heading it
    faces impassable at its cell (``iom`` codes of the ``iom_current`` row at the one-hot ``heading``): that
    MoveAhead failed there before and fails again (moves are deterministic on the grid)."""
    here = (observations["iom_current"][..., None] * observations["iom"][..., IOM_CODES]).sum(-2)  # (B, 8)
    blocked = (here * observations["heading"]).sum(-1) < IMPASSABLE / 2  # (B,)
    move_ahead = th.arange(logits.shape[-1], device=logits.device) == MOVE_AHEAD
    return th.where(blocked[:, None] & move_ahead, MASKED_LOGIT, logits)
