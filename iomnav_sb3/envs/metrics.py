"""Navigation metrics of the paper: success rate (SR), SPL and SAE, for all episodes and L* >= 5."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

LONG_EPISODE = 5  # the "L >= 5" subset: optimal length at least this


def spl(success: bool, optimal_length: int, path_length: int) -> float:
    """Success weighted by path length: success * L* / max(L, L*), lengths in states/actions."""
    if not success:
        return 0.0
    return optimal_length / max(path_length, optimal_length)


def sae(success: bool, move_ahead_count: int, action_count: int) -> float:
    """Success weighted by action efficiency: success * MoveAhead count / action count."""
    if not success or action_count == 0:
        return 0.0
    return move_ahead_count / action_count


def summarize(episodes: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """SR, SPL, SAE (in [0, 1]) over all episodes and over those with optimal length >= 5, plus
    collisions and episode count, from the ``episode_metrics`` dicts the environment reports."""
    episodes = list(episodes)
    long = [e for e in episodes if e["optimal_length"] >= LONG_EPISODE]
    summary: dict[str, float] = {"episodes": float(len(episodes)), "episodes_long": float(len(long))}
    for suffix, subset in (("", episodes), ("_long", long)):
        for key, field in (("sr", "success"), ("spl", "spl"), ("sae", "sae")):
            summary[key + suffix] = float(np.mean([float(e[field]) for e in subset])) if subset else float("nan")
    summary["collisions"] = float(np.mean([e["collisions"] for e in episodes])) if episodes else float("nan")
    return summary
