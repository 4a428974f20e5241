"""Scene names, room types and the train/val/test splits of the offline codebases (docs/method.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from iomnav_sb3.constants import ROOM_TYPES

DATASETS = ("ithor", "robothor")
SPLITS = ("train", "val", "test")
ROOM_TYPE_OFFSET = {"kitchen": 0, "living_room": 200, "bedroom": 300, "bathroom": 400}
APARTMENT = "apartment"  # the room type of every RoboTHOR scene

_ITHOR = re.compile(r"FloorPlan(\d+)")
_ROBOTHOR = re.compile(r"FloorPlan_(Train|Val)(\d+)_(\d+)")
_ROBOTHOR_APARTMENTS = {"Train": 12, "Val": 3}
_ROBOTHOR_VARIANTS = 5


@dataclass(frozen=True)
class SceneInfo:
    """What a scene name says: its dataset, room type and index within the type (1-30)."""

    name: str
    dataset: str
    room_type: str
    index: int


def parse_scene(name: str) -> SceneInfo:
    """Parse an iTHOR (``FloorPlan1``..``FloorPlan430``) or RoboTHOR (``FloorPlan_Train1_1``) name."""
    match = _ITHOR.fullmatch(name)
    if match:
        number = int(match.group(1))
        for room_type in reversed(ROOM_TYPES):
            index = number - ROOM_TYPE_OFFSET[room_type]
            if 1 <= index <= 30:
                return SceneInfo(name, "ithor", room_type, index)
    match = _ROBOTHOR.fullmatch(name)
    if match:
        kind, apartment, variant = match.group(1), int(match.group(2)), int(match.group(3))
        if 1 <= apartment <= _ROBOTHOR_APARTMENTS[kind] and 1 <= variant <= _ROBOTHOR_VARIANTS:
            return SceneInfo(name, "robothor", APARTMENT, apartment)
    raise ValueError(
        f"Unknown scene {name!r}: iTHOR scenes are FloorPlan1-30 (kitchens), 201-230 (living rooms), "
        "301-330 (bedrooms), 401-430 (bathrooms); RoboTHOR scenes are FloorPlan_Train1_1..FloorPlan_Train12_5 "
        "and FloorPlan_Val1_1..FloorPlan_Val3_5."
    )


def ithor_scenes(room_type: str) -> list[str]:
    """All 30 iTHOR scene names of one room type."""
    if room_type not in ROOM_TYPE_OFFSET:
        raise ValueError(f"Unknown room type {room_type!r}; choose from {ROOM_TYPES}.")
    return [f"FloorPlan{ROOM_TYPE_OFFSET[room_type] + i}" for i in range(1, 31)]


def _ithor_split(index: int) -> str:
    if index <= 20:
        return "train"
    return "val" if index % 2 == 1 else "test"


def split_scenes(split: str, dataset: str = "ithor", room_types: tuple[str, ...] | None = None) -> list[str]:
    """Scene names of ``split`` (train: 1-20 of each type; val: odd 21-29; test: even 22-30).

    RoboTHOR publishes no test scenes, so (as in the offline codebases) its val and test splits are
    both the 15 ``FloorPlan_Val*`` scenes and its train split the 60 ``FloorPlan_Train*`` scenes.
    """
    if split not in SPLITS:
        raise ValueError(f"Unknown split {split!r}; choose from {SPLITS}.")
    if dataset == "ithor":
        types = ROOM_TYPES if room_types is None else room_types
        return [name for room in types for name in ithor_scenes(room) if _ithor_split(parse_scene(name).index) == split]
    if dataset == "robothor":
        kind = "Train" if split == "train" else "Val"
        return [
            f"FloorPlan_{kind}{apartment}_{variant}"
            for apartment in range(1, _ROBOTHOR_APARTMENTS[kind] + 1)
            for variant in range(1, _ROBOTHOR_VARIANTS + 1)
        ]
    raise ValueError(f"Unknown dataset {dataset!r}; choose from {DATASETS}.")
