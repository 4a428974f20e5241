"""The tabular scene every precomputed backend produces: a state graph plus per-state perception.

A state is an integer id of an (x, z, yaw, horizon) pose. An episode step is a table look-up:
``next_state[state, action]`` (a failed action maps a state to itself), ``image[state]``,
``detections[state]``, ``visible[state]``. Shortest paths to each target category are derived once
from the graph and the visibility table by :func:`shortest_paths`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from iomnav_sb3.constants import DONE, NUM_CATEGORIES, NUM_MOTION_ACTIONS

UNREACHABLE = 0  # optimal_length of a state from which the target cannot be reached
_CATEGORY_BITS = 64  # shortest_paths keeps a state's categories as the bits of one integer


class Scene(Protocol):
    """What the environment asks of a scene, whatever the backend (tables or a live simulator)."""

    name: str
    room_type: str
    image_shape: tuple[int, ...]
    image_high: float
    layout: Any

    @property
    def num_states(self) -> int: ...
    def categories_present(self) -> np.ndarray: ...
    def start_states(self, category: int) -> np.ndarray: ...
    def transition(self, state: int, action: int) -> int: ...
    def pose(self, state: int) -> np.ndarray: ...
    def image_features(self, state: int) -> np.ndarray: ...
    def detection(self, state: int) -> np.ndarray: ...
    def is_visible(self, state: int, category: int) -> bool: ...
    def optimal_length_from(self, state: int, category: int) -> int: ...
    def optimal_action_from(self, state: int, category: int) -> int: ...
    def distance_to(self, state: int, category: int) -> float: ...


class FeatureTable(Protocol):
    """Anything indexable by a state id that returns that state's feature array (array or HDF5 view)."""

    def __getitem__(self, state: int) -> np.ndarray: ...


@dataclass
class SceneGraph:
    """A scene as tables indexed by state id (N states, C = 22 target categories).

    :param name: scene name, e.g. ``FloorPlan1``.
    :param room_type: ``kitchen``, ``living_room``, ``bedroom``, ``bathroom`` or ``apartment``.
    :param poses: (N, 4) float32 of x, z (metres), yaw and horizon (degrees).
    :param next_state: (N, 5) int32 successor per motion action (Done excluded); itself when it fails.
    :param image: per-state image features, ``image[state]`` of shape ``image_shape``.
    :param image_shape: shape of one state's image features.
    :param detections: (N, C, 5) float32 best detection per category: bbox x1, y1, x2, y2 divided by the
        300-pixel frame size, then confidence; all zeros where nothing is detected.
    :param visible: (N, C) bool, AI2-THOR visibility of any instance of the category.
    :param target_distance: (N, C) float32 Euclidean distance (m) from the state's position to the
        nearest instance of the category; ``inf`` where the scene has none.
    :param layout: backend-specific geometry used only for rendering (None where unknown).
    :param image_high: upper bound of the image features (their lower bound is 0).
    :param optimal_length: (N, C) int32 states on the shortest path to a state where the category is
        visible, the Done step included (edges + 1); ``UNREACHABLE`` (0) where there is none.
    :param optimal_action: (N, C) int8 first action of a shortest path (Done where visible); -1 where
        unreachable.
    """

    name: str
    room_type: str
    poses: np.ndarray
    next_state: np.ndarray
    image: FeatureTable
    image_shape: tuple[int, ...]
    detections: np.ndarray
    visible: np.ndarray
    target_distance: np.ndarray
    layout: Any = None
    image_high: float = 1.0
    optimal_length: np.ndarray = field(init=False, repr=False)
    optimal_action: np.ndarray = field(init=False, repr=False)
    _starts: dict[int, np.ndarray] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.poses)
        expected = {
            "poses": (n, 4),
            "next_state": (n, NUM_MOTION_ACTIONS),
            "detections": (n, NUM_CATEGORIES, 5),
            "visible": (n, NUM_CATEGORIES),
            "target_distance": (n, NUM_CATEGORIES),
        }
        for attribute, shape in expected.items():
            actual = np.shape(getattr(self, attribute))
            if actual != shape:
                raise ValueError(f"Scene {self.name}: {attribute} has shape {actual}, expected {shape}.")
        if n and (self.next_state.min() < 0 or self.next_state.max() >= n):
            raise ValueError(f"Scene {self.name}: next_state refers to states outside 0..{n - 1}.")
        self.optimal_length, self.optimal_action = shortest_paths(self.next_state, self.visible)

    @property
    def num_states(self) -> int:
        return len(self.poses)

    def transition(self, state: int, action: int) -> int:
        """Successor of ``state`` under motion ``action`` (itself when the action fails)."""
        return int(self.next_state[state, action])

    def pose(self, state: int) -> np.ndarray:
        """x, z (metres), yaw and horizon (degrees) of ``state``."""
        return self.poses[state]

    def image_features(self, state: int) -> np.ndarray:
        return np.asarray(self.image[state], dtype=np.float32).reshape(self.image_shape)

    def detection(self, state: int) -> np.ndarray:
        return self.detections[state]

    def is_visible(self, state: int, category: int) -> bool:
        return bool(self.visible[state, category])

    def optimal_length_from(self, state: int, category: int) -> int:
        return int(self.optimal_length[state, category])

    def optimal_action_from(self, state: int, category: int) -> int:
        return int(self.optimal_action[state, category])

    def distance_to(self, state: int, category: int) -> float:
        return float(self.target_distance[state, category])

    def categories_present(self) -> np.ndarray:
        """Indices of categories visible from at least one state."""
        return np.flatnonzero(self.visible.any(axis=0))

    def start_states(self, category: int) -> np.ndarray:
        """States an episode for ``category`` may start from: target reachable but not yet visible."""
        starts = self._starts.get(category)
        if starts is None:
            starts = self._starts[category] = np.flatnonzero(self.optimal_length[:, category] > 1)
        return starts


def shortest_paths(next_state: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Breadth-first search backwards from the visible states of every category at once.

    Each state's categories are the bits of one integer, so a frontier step gathers N x 5 integers rather
    than N x 5 x C booleans. Returns ``(optimal_length, optimal_action)`` as described on :class:`SceneGraph`.
    """
    num_states, num_categories = visible.shape
    if num_categories > _CATEGORY_BITS:
        raise ValueError(f"shortest_paths takes at most {_CATEGORY_BITS} categories, got {num_categories}.")
    length = np.where(visible, 1, UNREACHABLE).astype(np.int32)
    reached = _category_bits(visible)
    frontier, level = reached, 1
    while frontier.any():
        level += 1
        frontier = functools.reduce(np.bitwise_or, frontier[next_state].T) & ~reached  # any successor's bit
        reached = reached | frontier
        np.copyto(length, level, where=_categories(frontier, num_categories))
    action = np.full((num_states, num_categories), -1, dtype=np.int8)
    steps = length > 1
    for motion in reversed(range(next_state.shape[1])):  # the first action of a shortest path wins
        action[steps & (length[next_state[:, motion]] == length - 1)] = motion
    action[visible] = DONE
    return length, action


def _category_bits(flags: np.ndarray) -> np.ndarray:
    """(N, C) booleans as N little-endian integers whose bit c is column c."""
    packed = np.packbits(flags, axis=1, bitorder="little")
    padded = np.zeros((len(flags), _CATEGORY_BITS // 8), np.uint8)
    padded[:, : packed.shape[1]] = packed
    return padded.view("<u8")[:, 0]


def _categories(bits: np.ndarray, num_categories: int) -> np.ndarray:
    """The (N, C) booleans of :func:`_category_bits`."""
    flags = np.unpackbits(bits.astype("<u8").view(np.uint8).reshape(len(bits), -1), axis=1, bitorder="little")
    return flags[:, :num_categories].view(bool)
