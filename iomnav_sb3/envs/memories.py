"""The two episodic memories of the paper, updated from the agent's own experience.

* :class:`ImplicitObstacleMap` (IOM): per visited position, 8 heading codes (+1 passable,
  -1 impassable, 0 unknown) learned by trial and error, plus the position.
* :class:`TargetMemory` (NTMA's input): the target detections D_t seen with confidence above C.
* :class:`TurnMemory` (ours, not the paper's): what the agent did at its current cell without leaving
  it (headings faced, turns, steps and bumps since it last moved, visits), so that a policy can tell that it
  is turning in place.

Both keep their rows compact (filled rows first, in insertion order, zeros after), which is what
the observation shows.
"""

from __future__ import annotations

import numpy as np

from iomnav_sb3.checks import check_choice
from iomnav_sb3.constants import (
    CONFIDENCE_THRESHOLD,
    GRID_SIZE,
    IOM_CODES,
    IOM_POSITION,
    IOM_ROW_SIZE,
    IOM_ROWS,
    MEMORY_SIZE,
    NUM_HEADINGS,
)

IOM_RETENTIONS = ("nearest", "recent")
MEMORY_EVICTIONS = ("farthest", "fifo")
MEMORY_ROW_SIZE = 9  # bbox x1, y1, x2, y2 (/300), confidence, x, z, yaw, pitch
ANGLE_COLUMNS = slice(7, 9)  # yaw, pitch (radians): compared on the circle
PASSABLE, IMPASSABLE = 1.0, -1.0


def cell_of(x: float, z: float) -> tuple[int, int]:
    """The grid cell of a position (metres from the episode start)."""
    return round(x / GRID_SIZE), round(z / GRID_SIZE)


def _check_size(name: str, value: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")


class ImplicitObstacleMap:
    """At most ``rows`` rows ``[z_0..z_7, x, z]``, one per visited position.

    Rules (docs/method.md): a newly reached position adds a row of unknowns; after MoveAhead, a blocked move
    marks the current heading of the current position impassable, a successful one marks the heading
    of the position just left passable. When a new row would exceed ``rows``, ``retention="nearest"``
    (the paper) drops the row farthest from the new position and ``"recent"`` (the reference code)
    drops the oldest row.
    """

    def __init__(self, rows: int = IOM_ROWS, retention: str = "nearest") -> None:
        _check_size("iom_rows", rows)
        check_choice("iom_retention", retention, IOM_RETENTIONS)
        self.rows = rows
        self.retention = retention
        self.table = np.zeros((rows, IOM_ROW_SIZE), dtype=np.float32)
        self.mask = np.zeros(rows, dtype=np.float32)  # 1 for the filled rows (a prefix)
        self._here = (0, 0)  # the agent's cell: where it was reset to or last moved to (it always has a row)
        self._keys: list[tuple[int, int]] = []
        self._index: dict[tuple[int, int], int] = {}

    def __len__(self) -> int:
        return len(self._keys)

    def reset(self, x: float, z: float) -> None:
        """Forget everything and add the start position (coordinates relative to the episode start)."""
        self.table.fill(0.0)
        self.mask.fill(0.0)
        self._keys.clear()
        self._index.clear()
        self._here = cell_of(x, z)
        self.visit(x, z)

    def visit(self, x: float, z: float) -> None:
        """Add a row for a position not in the map (evicting one if full)."""
        key = cell_of(x, z)
        if key in self._index:
            return
        if len(self._keys) == self.rows:
            self._evict(x, z)
        slot = len(self._keys)
        self.table[slot, IOM_CODES] = 0.0
        self.table[slot, IOM_POSITION] = x, z
        self._keys.append(key)
        self._index[key] = slot
        self.mask[slot] = 1.0

    def _evict(self, x: float, z: float) -> None:
        if self.retention == "recent":
            slot = 0
        else:
            offsets = self.table[:, IOM_POSITION] - np.array([x, z], dtype=np.float32)
            slot = int(np.argmax(np.einsum("ij,ij->i", offsets, offsets)))
        self.table[slot:-1] = self.table[slot + 1 :].copy()
        self.table[-1] = 0.0
        self.mask[len(self._keys) - 1] = 0.0
        del self._keys[slot]
        self._index = {key: i for i, key in enumerate(self._keys)}

    def record_move(self, x: float, z: float, heading: int, new_x: float, new_z: float, moved: bool) -> None:
        """Apply a MoveAhead taken at (x, z) facing world ``heading`` that ended at (new_x, new_z)."""
        slot = self._index.get(cell_of(x, z))
        if not moved:
            if slot is not None:
                self.table[slot, heading] = IMPASSABLE
            return
        if slot is not None:
            self.table[slot, heading] = PASSABLE
        self._here = cell_of(new_x, new_z)
        self.visit(new_x, new_z)

    def current(self) -> np.ndarray:
        """(rows,) float32: 1 for the row of the agent's cell, 0 elsewhere (all 0 if that cell has no row)."""
        current = np.zeros(self.rows, dtype=np.float32)
        slot = self._index.get(self._here)
        if slot is not None:
            current[slot] = 1.0
        return current

    def has_impassable(self, x: float, z: float) -> bool:
        """Whether the row of (x, z) holds an impassable heading."""
        slot = self._index.get(cell_of(x, z))
        return slot is not None and bool((self.table[slot, IOM_CODES] == IMPASSABLE).any())

    def is_impassable(self, x: float, z: float, heading: int) -> bool:
        """Whether the row of (x, z) marks world ``heading`` impassable."""
        slot = self._index.get(cell_of(x, z))
        return slot is not None and bool(self.table[slot, heading] == IMPASSABLE)

    def codes(self, x: float, z: float) -> np.ndarray | None:
        """The 8 heading codes of (x, z), or None if the position has no row."""
        slot = self._index.get(cell_of(x, z))
        return None if slot is None else self.table[slot, IOM_CODES].copy()


class TargetMemory:
    """At most ``size`` target detections D_t (9 values each) whose confidence exceeds ``threshold``.

    When full, ``eviction="farthest"`` (the paper) drops the stored entry farthest from the new D_t
    (Euclidean over all 9 values, yaw and pitch differences taken on the circle, so 315 and 0 degrees
    are 45 apart); ``"fifo"`` (the reference code) drops the oldest.
    """

    def __init__(
        self, size: int = MEMORY_SIZE, eviction: str = "farthest", threshold: float = CONFIDENCE_THRESHOLD
    ) -> None:
        _check_size("memory_size", size)
        check_choice("memory_eviction", eviction, MEMORY_EVICTIONS)
        if not 0.0 <= threshold < 1.0:
            raise ValueError(f"confidence_threshold must be in [0, 1), got {threshold!r}.")
        self.size = size
        self.eviction = eviction
        self.threshold = threshold
        self.table = np.zeros((size, MEMORY_ROW_SIZE), dtype=np.float32)
        self.mask = np.zeros(size, dtype=np.float32)
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def reset(self) -> None:
        self.table.fill(0.0)
        self.mask.fill(0.0)
        self.count = 0

    def add(self, entry: np.ndarray) -> bool:
        """Store D_t if its confidence (entry[4]) exceeds the threshold; returns whether it did."""
        if entry[4] <= self.threshold:
            return False
        if self.count == self.size:
            if self.eviction == "fifo":
                slot = 0
            else:
                offsets = self.table - entry
                offsets[:, ANGLE_COLUMNS] = (offsets[:, ANGLE_COLUMNS] + np.pi) % (2 * np.pi) - np.pi
                slot = int(np.argmax(np.einsum("ij,ij->i", offsets, offsets)))
            self.table[slot:-1] = self.table[slot + 1 :].copy()
            self.count -= 1
        self.table[self.count] = entry
        self.mask[self.count] = 1.0
        self.count += 1
        return True


TURN_MEMORY_SIZE = (
    NUM_HEADINGS + 4
)  # headings faced here (agent frame), turns here, steps and bumps since a move, visits
TURN_MEMORY_SCALES = (8.0, 8.0, 8.0, 4.0)  # counts are divided by these ...
TURN_MEMORY_CAP = 4.0  # ... and capped here (32 turns, steps or bumps, 16 visits)
# [faced heading bits, current heading] -> the 8 flags of the headings 0..7 turns of RotateRight from it
_FACED_AHEAD = np.array(
    [
        [[(bits >> ((heading + k) % NUM_HEADINGS)) & 1 for k in range(NUM_HEADINGS)] for heading in range(NUM_HEADINGS)]
        for bits in range(1 << NUM_HEADINGS)
    ],
    dtype=np.float32,
)


class TurnMemory:
    """Per visited cell, what the agent did there; :attr:`features` describes the current cell.

    ``features`` (``TURN_MEMORY_SIZE`` values): 8 flags, 1 where the heading k turns of RotateRight
    away from the current one has already been faced at this cell this episode (k = 0, the current
    heading, is always 1); the RotateLeft/RotateRight actions taken at this cell over all visits / 8;
    since the last successful MoveAhead (or the episode start), the turns and looks / 8 and the blocked
    MoveAheads / 8 (apart, so that turning in place and pushing into an obstacle look different); the
    visits to this cell (the start counts as one) / 4. Counts are capped at ``TURN_MEMORY_CAP``.
    """

    def __init__(self) -> None:
        self.features = np.zeros(TURN_MEMORY_SIZE, dtype=np.float32)
        self._cells: dict[tuple[int, int], list[int]] = {}  # cell -> [faced heading bits, turns, visits]
        self._since_move = [0, 0]  # turns and looks, blocked MoveAheads

    def reset(self, x: float, z: float, heading: int) -> None:
        """Forget everything; the agent starts at (x, z) facing world ``heading``."""
        self._cells.clear()
        self._since_move = [0, 0]
        self._arrive(x, z, heading)

    def _arrive(self, x: float, z: float, heading: int) -> None:
        cell = self._cells.setdefault(cell_of(x, z), [0, 0, 0])
        cell[2] += 1
        self._face(cell, heading)

    def _face(self, cell: list[int], heading: int) -> None:
        cell[0] |= 1 << heading
        self.features[:NUM_HEADINGS] = _FACED_AHEAD[cell[0], heading]
        counts = (cell[1], *self._since_move, cell[2])  # exact ratios: Python floats round as numpy's did
        self.features[NUM_HEADINGS:] = [min(n / s, TURN_MEMORY_CAP) for n, s in zip(counts, TURN_MEMORY_SCALES)]

    def record(self, x: float, z: float, heading: int, moved: bool, collided: bool, turned: bool) -> None:
        """Apply a step that left the agent at (x, z) facing world ``heading``.

        :param moved: whether it was a successful MoveAhead (the agent is at a new cell).
        :param collided: whether it was a blocked MoveAhead.
        :param turned: whether it was RotateLeft or RotateRight (neither, nor a MoveAhead: a look).
        """
        if moved:
            self._since_move = [0, 0]
            self._arrive(x, z, heading)
            return
        self._since_move[collided] += 1
        cell = self._cells[cell_of(x, z)]
        cell[1] += turned
        self._face(cell, heading)
