"""Navigation metrics of the paper: success rate (SR), SPL and SAE, for all episodes and L* >= 5."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from iomnav_sb3.envs.scene_graph import UNREACHABLE

LONG_EPISODE = 5  # the "L >= 5" subset: optimal length at least this
STUCK_WINDOW = 20  # steps before a timeout that tell how the agent was stuck
ENDINGS = ("success", "wrong_done", "timeout_collision_loop", "timeout_spinning", "timeout_wandering")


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


def actions_short(optimal_length_left: int) -> int:
    """Motion actions a shortest path still needs, from where an episode ended, before its Done: 0 where the
    target is visible, 1 for a Done one action too early; -1 where the target cannot be reached from there.

    :param optimal_length_left: the optimal length (Done included) from the episode's last state.
    """
    return optimal_length_left - 1 if optimal_length_left != UNREACHABLE else -1


def episode_ending(success: bool, truncated: bool, outcomes: list[str]) -> str:
    """How an episode ended, one of :data:`ENDINGS`: a success, a Done where the target is not visible, or a
    timeout, told apart by its last :data:`STUCK_WINDOW` steps (``outcomes``: "moved", "collided" or
    "turned" per step): no successful move but collisions (pushing into obstacles), no move attempted at
    all (spinning or looking in place), or still moving (wandering)."""
    if success:
        return "success"
    if not truncated:
        return "wrong_done"
    window = outcomes[-STUCK_WINDOW:]
    if "moved" in window:
        return "timeout_wandering"
    return "timeout_collision_loop" if "collided" in window else "timeout_spinning"


def summarize(episodes: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """SR, SPL, SAE (in [0, 1]) over all episodes and over those with optimal length >= 5, plus
    collisions and episode count, from the ``episode_metrics`` dicts the environment reports; where the
    episodes carry them, the share of collisions that repeat one the IOM already holds
    (``repeat_collision_share``), the share of episodes per ending (``ending_<name>``) and of those that
    ended in a Done one action too early (``wrong_done_one_action_short``)."""
    episodes = list(episodes)
    long = [e for e in episodes if e["optimal_length"] >= LONG_EPISODE]
    summary: dict[str, float] = {"episodes": float(len(episodes)), "episodes_long": float(len(long))}
    for suffix, subset in (("", episodes), ("_long", long)):
        for key, field in (("sr", "success"), ("spl", "spl"), ("sae", "sae")):
            summary[key + suffix] = float(np.mean([float(e[field]) for e in subset])) if subset else float("nan")
    summary["collisions"] = float(np.mean([e["collisions"] for e in episodes])) if episodes else float("nan")
    if episodes and "repeat_collisions" in episodes[0]:
        collisions = sum(e["collisions"] for e in episodes)
        summary["repeat_collision_share"] = (
            sum(e["repeat_collisions"] for e in episodes) / collisions if collisions else 0.0
        )
        for ending in ENDINGS:
            summary[f"ending_{ending}"] = float(np.mean([e["ending"] == ending for e in episodes]))
    if episodes and "actions_short" in episodes[0]:
        summary["wrong_done_one_action_short"] = float(
            np.mean([e["ending"] == "wrong_done" and e["actions_short"] == 1 for e in episodes])
        )
    return summary
