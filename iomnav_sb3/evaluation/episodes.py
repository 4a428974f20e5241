"""The fixed episode lists of the evaluation protocol: every method sees the same episodes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from iomnav_sb3.constants import EPISODES_PER_ROOM_TYPE, TARGET_CATEGORIES
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.scenes import parse_scene, split_scenes

SCENE_CHOICE_KWARGS = ("split", "scenes", "room_types")  # the protocol chooses the episodes itself


def protocol_env_kwargs(env_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """A model's env kwargs without those that choose scenes (the observation settings stay)."""
    return {k: v for k, v in (env_kwargs or {}).items() if k not in SCENE_CHOICE_KWARGS}


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode: the reset options that reproduce it."""

    scene: str
    target: str
    start_state: int
    room_type: str

    def reset_options(self) -> dict[str, Any]:
        return {"scene": self.scene, "target": self.target, "start_state": self.start_state}


def evaluation_episodes(
    split: str = "test",
    per_room_type: int = EPISODES_PER_ROOM_TYPE,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> list[EpisodeSpec]:
    """``per_room_type`` episodes for each room type of ``split`` (of the ``dataset`` in
    ``env_kwargs``, iTHOR by default): scenes in turn, target and start drawn from ``seed``. The list
    depends only on these arguments and the scenes, never on a method."""
    if per_room_type < 1:
        raise ValueError(f"per_room_type must be at least 1, got {per_room_type}.")
    env_kwargs = protocol_env_kwargs(env_kwargs)
    scenes = split_scenes(split, env_kwargs.get("dataset", "ithor"))
    by_room: dict[str, list[str]] = {}
    for name in scenes:
        by_room.setdefault(parse_scene(name).room_type, []).append(name)
    env = ObjectNavEnv(scenes=scenes, **env_kwargs)
    episodes = []
    for room_index, (room_type, names) in enumerate(sorted(by_room.items())):
        for index in range(per_room_type):
            scene = names[index % len(names)]
            env.reset(seed=seed * 1_000_003 + room_index * 100_003 + index, options={"scene": scene})
            episodes.append(EpisodeSpec(scene, TARGET_CATEGORIES[env.target], env.state, room_type))
    return episodes
