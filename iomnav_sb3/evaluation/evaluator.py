"""The paper's evaluation protocol: fixed episodes per room type, repeated, SR/SPL/SAE for all
episodes and L* >= 5, per room type, collisions and seconds per episode."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.metrics import ENDINGS, summarize
from iomnav_sb3.evaluation.agents import Agent
from iomnav_sb3.evaluation.episodes import EPISODES_PER_ROOM_TYPE, EpisodeSpec, evaluation_episodes, protocol_env_kwargs
from iomnav_sb3.evaluation.playing import play_episodes

METRIC_KEYS = (
    "sr",
    "spl",
    "sae",
    "sr_long",
    "spl_long",
    "sae_long",
    "collisions",
    "seconds_per_episode",
    "repeat_collision_share",
    *(f"ending_{ending}" for ending in ENDINGS),
    "wrong_done_one_action_short",
)
# in-process envs that play an evaluation together; an episode's result does not depend on it, and 64 measured no
# faster (0.97x: the episode lists end in a tail where most of the batch only pads; README, Performance)
EVALUATION_BATCH = 16


def run_episodes(
    agent: Agent,
    episodes: list[EpisodeSpec],
    env_kwargs: dict[str, Any] | None = None,
    batch_size: int = EVALUATION_BATCH,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Play every episode once with ``agent`` (``batch_size`` in-process envs acting together);
    returns each episode's ``episode_metrics`` (plus ``index``, the episode's position in the list)."""
    scenes = sorted({e.scene for e in episodes})
    envs = [
        ObjectNavEnv(scenes=scenes, **protocol_env_kwargs(env_kwargs)) for _ in range(min(batch_size, len(episodes)))
    ]
    results = []
    for played in play_episodes(agent, envs, [{"options": e.reset_options()} for e in episodes]):
        results.append({**played.info["episode_metrics"], "index": played.index})
        if progress is not None:
            progress(1)
    return sorted(results, key=lambda r: r["index"])


def _summary(results: list[dict[str, Any]], seconds: float) -> dict[str, float]:
    summary = summarize(results)
    summary["seconds_per_episode"] = seconds / max(len(results), 1)
    return summary


def evaluate(
    agent_factory: Callable[[], Agent],
    split: str = "test",
    per_room_type: int = EPISODES_PER_ROOM_TYPE,
    repeats: int = 3,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    batch_size: int = EVALUATION_BATCH,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run the protocol: ``repeats`` runs, run r on the episode list of seed ``seed + r`` (the same
    lists for every method), a fresh agent each run. Returns per-run and averaged figures:
    ``{"runs": [...], "mean": {...}, "std": {...}, "room_types": {room: {"mean": .., "std": ..}}}``."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}.")
    runs = []
    for repeat in range(repeats):
        episodes = evaluation_episodes(split, per_room_type, seed + repeat, env_kwargs)
        begin = time.perf_counter()
        results = run_episodes(agent_factory(), episodes, env_kwargs, batch_size, progress)
        seconds = time.perf_counter() - begin
        room_types = sorted({r["room_type"] for r in results})
        runs.append(
            {
                "seed": seed + repeat,
                "overall": _summary(results, seconds),
                "room_types": {room: summarize(r for r in results if r["room_type"] == room) for room in room_types},
                "episodes": results,
            }
        )
    report: dict[str, Any] = {
        "split": split,
        "dataset": (env_kwargs or {}).get("dataset", "ithor"),
        "per_room_type": per_room_type,
        "repeats": repeats,
        "seed": seed,
        "runs": runs,
    }
    report.update(_mean_std([run["overall"] for run in runs]))
    report["room_types"] = {
        room: _mean_std([run["room_types"][room] for run in runs]) for room in runs[0]["room_types"]
    }
    return report


def _mean_std(summaries: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    keys = [k for k in METRIC_KEYS if k in summaries[0]]
    return {
        "mean": {k: float(np.mean([s[k] for s in summaries])) for k in keys},
        "std": {k: float(np.std([s[k] for s in summaries])) for k in keys},
    }
