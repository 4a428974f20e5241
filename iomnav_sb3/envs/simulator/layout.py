"""Procedural AI2-THOR-like rooms: a layout is a pure function of the scene name.

Each room type has furniture against the walls, furniture in the middle and small objects on
surfaces, following what iTHOR scenes hold (a Fridge and StoveBurners in kitchens, a Television in
living rooms, a bed in bedrooms, a bathtub in bathrooms). Furniture lower than ``LOW_HEIGHT`` blocks
motion but is out of view when the camera looks straight ahead from close by: the obstacle the
paper's implicit obstacle map is for. RoboTHOR-like scenes are apartments of 2-3 rooms joined by doors.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from iomnav_sb3.envs.scenes import APARTMENT, parse_scene

LOW_HEIGHT = 0.6  # furniture below this height is "low"
WALL_HEIGHT = 2.5
WALL_THICKNESS = 0.1
DOOR_WIDTH = 1.0
CLEARANCE = 0.6  # free gap kept around furniture placed in the middle of a room


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle on the floor, in metres."""

    x0: float
    z0: float
    x1: float
    z1: float

    def overlaps(self, other: Rect, margin: float = 0.0) -> bool:
        return not (
            self.x1 + margin <= other.x0
            or other.x1 + margin <= self.x0
            or self.z1 + margin <= other.z0
            or other.z1 + margin <= self.z0
        )

    @property
    def center(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2, (self.z0 + self.z1) / 2


@dataclass(frozen=True)
class Furniture:
    """A motion-blocking piece; ``category`` is set where it is itself a target (Fridge, Chair...)."""

    kind: str
    rect: Rect
    height: float
    category: str | None = None
    surface: bool = False

    @property
    def low(self) -> bool:
        return self.height < LOW_HEIGHT


@dataclass(frozen=True)
class Item:
    """A target-category instance: centre position (x, y, z) and its size (width, height) in metres."""

    category: str
    x: float
    y: float
    z: float
    width: float
    height: float
    support: int = -1  # index of the furniture it stands on or is; -1 (NO_OWNER): on a wall


@dataclass
class Layout:
    """Everything placed in a scene."""

    name: str
    room_type: str
    width: float
    depth: float
    walls: list[Rect] = field(default_factory=list)  # interior walls; the outer walls bound the room
    furniture: list[Furniture] = field(default_factory=list)
    items: list[Item] = field(default_factory=list)
    rooms: list[tuple[Rect, str]] = field(default_factory=list)


# Furniture specs: kind, width, depth, height, category, surface, probability, count range.
_Spec = tuple[str, float, float, float, str | None, bool, float, tuple[int, int]]
_WALL_UNITS: dict[str, list[_Spec]] = {
    "kitchen": [
        ("Fridge", 0.8, 0.75, 1.8, "Fridge", False, 1.0, (1, 1)),
        ("CounterTop", 2.0, 0.6, 0.9, None, True, 1.0, (2, 3)),
        ("GarbageCan", 0.35, 0.35, 0.45, "GarbageCan", False, 0.9, (1, 1)),
        ("Shelf", 0.8, 0.35, 1.8, None, True, 0.4, (1, 1)),
    ],
    "living_room": [
        ("Sofa", 2.0, 0.9, 0.8, None, True, 1.0, (1, 1)),
        ("TVStand", 1.4, 0.5, 0.5, None, True, 1.0, (1, 1)),
        ("Shelf", 1.0, 0.4, 1.8, None, True, 0.8, (1, 2)),
        ("ArmChair", 0.9, 0.9, 0.8, None, True, 0.6, (1, 2)),
        ("FloorLamp", 0.4, 0.4, 1.7, "FloorLamp", False, 0.8, (1, 1)),
        ("GarbageCan", 0.35, 0.35, 0.45, "GarbageCan", False, 0.7, (1, 1)),
        ("SideTable", 0.5, 0.5, 0.55, None, True, 0.7, (1, 2)),
    ],
    "bedroom": [
        ("Bed", 1.6, 2.0, 0.55, None, True, 1.0, (1, 1)),
        ("SideTable", 0.5, 0.45, 0.55, None, True, 1.0, (1, 2)),
        ("Dresser", 1.2, 0.5, 1.0, None, True, 0.9, (1, 1)),
        ("Desk", 1.2, 0.6, 0.75, None, True, 0.8, (1, 1)),
        ("FloorLamp", 0.4, 0.4, 1.7, "FloorLamp", False, 0.4, (1, 1)),
        ("GarbageCan", 0.35, 0.35, 0.45, "GarbageCan", False, 0.8, (1, 1)),
    ],
    "bathroom": [
        ("Bathtub", 1.6, 0.75, 0.55, None, True, 1.0, (1, 1)),
        ("Toilet", 0.45, 0.7, 0.45, None, False, 1.0, (1, 1)),
        ("SinkCabinet", 0.9, 0.55, 0.85, None, True, 1.0, (1, 1)),
        ("GarbageCan", 0.3, 0.3, 0.4, "GarbageCan", False, 0.9, (1, 1)),
    ],
}
_MIDDLE_UNITS: dict[str, list[_Spec]] = {
    "kitchen": [
        ("DiningTable", 1.2, 0.8, 0.75, None, True, 0.6, (1, 1)),
        ("KitchenIsland", 1.6, 0.9, 0.9, None, True, 0.5, (1, 1)),
    ],
    "living_room": [
        ("CoffeeTable", 1.1, 0.6, 0.45, None, True, 1.0, (1, 1)),
        ("DiningTable", 1.2, 0.8, 0.75, None, True, 0.5, (1, 1)),
        ("Ottoman", 0.6, 0.6, 0.4, None, False, 0.6, (1, 2)),
    ],
    "bedroom": [("Ottoman", 0.6, 0.5, 0.4, None, False, 0.5, (1, 1))],
    "bathroom": [],
}
_CHAIR = ("Chair", 0.45, 0.45, 0.9, "Chair", False, 1.0, (1, 1))
_TABLES_WITH_CHAIRS = ("DiningTable", "Desk")

# Small objects: category -> (width, height, surfaces it may stand on).
_SURFACE_ITEMS: dict[str, tuple[float, float, tuple[str, ...]]] = {
    "StoveBurner": (0.25, 0.05, ("CounterTop",)),
    "Sink": (0.5, 0.15, ("CounterTop", "SinkCabinet")),
    "Toaster": (0.3, 0.2, ("CounterTop", "KitchenIsland")),
    "CoffeeMachine": (0.3, 0.4, ("CounterTop",)),
    "Microwave": (0.5, 0.3, ("CounterTop", "Shelf")),
    "Kettle": (0.2, 0.25, ("CounterTop", "KitchenIsland")),
    "Pan": (0.3, 0.08, ("CounterTop", "KitchenIsland")),
    "Pot": (0.3, 0.2, ("CounterTop", "KitchenIsland")),
    "Bowl": (0.2, 0.08, ("CounterTop", "DiningTable", "KitchenIsland", "CoffeeTable", "Shelf")),
    "Plate": (0.25, 0.03, ("CounterTop", "DiningTable", "KitchenIsland", "Shelf")),
    "Television": (1.0, 0.6, ("TVStand", "Dresser")),
    "RemoteControl": (0.15, 0.03, ("Sofa", "CoffeeTable", "ArmChair", "TVStand")),
    "Laptop": (0.35, 0.25, ("Desk", "CoffeeTable", "Bed", "DiningTable")),
    "Book": (0.2, 0.05, ("Shelf", "Desk", "Bed", "CoffeeTable", "SideTable", "Dresser")),
    "CellPhone": (0.08, 0.02, ("Bed", "SideTable", "Desk", "Sofa", "CounterTop", "SinkCabinet")),
    "AlarmClock": (0.15, 0.1, ("SideTable", "Dresser", "Desk")),
    "DeskLamp": (0.25, 0.45, ("Desk", "SideTable", "Dresser")),
}
# Room type -> (category, probability, count range) of small objects to place.
_ITEMS: dict[str, list[tuple[str, float, tuple[int, int]]]] = {
    "kitchen": [
        ("StoveBurner", 1.0, (2, 4)),
        ("Sink", 1.0, (1, 1)),
        ("Toaster", 0.8, (1, 1)),
        ("CoffeeMachine", 0.8, (1, 1)),
        ("Microwave", 0.8, (1, 1)),
        ("Kettle", 0.6, (1, 1)),
        ("Pan", 0.7, (1, 1)),
        ("Pot", 0.7, (1, 2)),
        ("Bowl", 0.7, (1, 2)),
        ("Plate", 0.6, (1, 2)),
    ],
    "living_room": [
        ("Television", 1.0, (1, 1)),
        ("RemoteControl", 0.9, (1, 1)),
        ("Laptop", 0.6, (1, 1)),
        ("Book", 0.8, (1, 3)),
        ("Bowl", 0.4, (1, 1)),
        ("CellPhone", 0.4, (1, 1)),
    ],
    "bedroom": [
        ("AlarmClock", 0.9, (1, 1)),
        ("Book", 0.9, (1, 2)),
        ("CellPhone", 0.8, (1, 1)),
        ("Laptop", 0.7, (1, 1)),
        ("DeskLamp", 0.8, (1, 1)),
        ("Television", 0.3, (1, 1)),
    ],
    "bathroom": [("Sink", 1.0, (1, 2)), ("CellPhone", 0.3, (1, 1))],
}
_ROOM_SIZES = {  # (width range, depth range) in metres
    "kitchen": ((3.5, 5.5), (3.5, 6.0)),
    "living_room": ((5.0, 8.0), (4.5, 7.0)),
    "bedroom": ((4.0, 6.0), (3.5, 5.5)),
    "bathroom": ((2.5, 3.5), (2.25, 3.5)),
}
_APARTMENT_ROOMS = ("living_room", "bedroom", "kitchen")
LIGHT_SWITCH_HEIGHT = 1.3


def scene_seed(name: str, purpose: str) -> int:
    """A seed from the scene name, identical on every machine and run (unlike ``hash``)."""
    return int.from_bytes(hashlib.sha256(f"{name}/{purpose}".encode()).digest()[:8], "little")


def _snap(value: float) -> float:
    return round(value * 4) / 4


class _Placer:
    """Places furniture and objects into one room rectangle without overlaps."""

    def __init__(self, layout: Layout, room: Rect, room_type: str, keep_clear: list[Rect], rng: np.random.Generator):
        self.layout, self.room, self.room_type, self.rng = layout, room, room_type, rng
        self.keep_clear = keep_clear

    def _free(self, rect: Rect, margin: float) -> bool:
        inside = (
            rect.x0 >= self.room.x0 - 1e-6
            and rect.x1 <= self.room.x1 + 1e-6
            and rect.z0 >= self.room.z0 - 1e-6
            and rect.z1 <= self.room.z1 + 1e-6
        )
        return (
            inside
            and not any(rect.overlaps(f.rect, margin) for f in self.layout.furniture)
            and not any(rect.overlaps(zone) for zone in self.keep_clear)
        )

    def _add(self, spec: _Spec, rect: Rect) -> int:
        kind, _, _, height, category, surface, _, _ = spec
        self.layout.furniture.append(Furniture(kind, rect, height, category, surface))
        return len(self.layout.furniture) - 1

    def against_wall(self, spec: _Spec) -> int | None:
        _, width, depth, _, _, _, _, _ = spec
        room = self.room
        for _ in range(30):
            wall = int(self.rng.integers(4))
            if wall in (0, 2):  # south (z0) / north (z1) walls: width runs along x
                span = room.x1 - room.x0 - width
                if span < 0:
                    continue
                x0 = room.x0 + self.rng.uniform(0, span)
                z0 = room.z0 if wall == 0 else room.z1 - depth
                rect = Rect(x0, z0, x0 + width, z0 + depth)
            else:  # west (x0) / east (x1) walls: the piece is turned, width runs along z
                span = room.z1 - room.z0 - width
                if span < 0:
                    continue
                z0 = room.z0 + self.rng.uniform(0, span)
                x0 = room.x0 if wall == 3 else room.x1 - depth
                rect = Rect(x0, z0, x0 + depth, z0 + width)
            if self._free(rect, 0.02):
                return self._add(spec, rect)
        return None

    def in_middle(self, spec: _Spec) -> int | None:
        _, width, depth, _, _, _, _, _ = spec
        room = self.room
        for _ in range(30):
            if self.rng.random() < 0.5:
                width, depth = depth, width
            x0 = (
                self.rng.uniform(room.x0 + CLEARANCE, room.x1 - CLEARANCE - width)
                if room.x1 - room.x0 > width + 2 * CLEARANCE
                else None
            )
            z0 = (
                self.rng.uniform(room.z0 + CLEARANCE, room.z1 - CLEARANCE - depth)
                if room.z1 - room.z0 > depth + 2 * CLEARANCE
                else None
            )
            if x0 is None or z0 is None:
                return None
            rect = Rect(x0, z0, x0 + width, z0 + depth)
            if self._free(rect, CLEARANCE):
                return self._add(spec, rect)
        return None

    def chairs_around(self, table: int) -> None:
        rect = self.layout.furniture[table].rect
        cx, cz = rect.center
        size = _CHAIR[1]
        spots = [
            (cx - size / 2, rect.z0 - size - 0.05),
            (cx - size / 2, rect.z1 + 0.05),
            (rect.x0 - size - 0.05, cz - size / 2),
            (rect.x1 + 0.05, cz - size / 2),
        ]
        for index in self.rng.permutation(len(spots))[: int(self.rng.integers(1, 4))]:
            x0, z0 = spots[index]
            chair = Rect(x0, z0, x0 + size, z0 + size)
            if self._free(chair, 0.02):
                self._add(_CHAIR, chair)

    def place_furniture(self) -> None:
        for specs, place in (
            (_WALL_UNITS[self.room_type], self.against_wall),
            (_MIDDLE_UNITS[self.room_type], self.in_middle),
        ):
            for spec in specs:
                probability, (low, high) = spec[6], spec[7]
                if self.rng.random() >= probability:
                    continue
                for _ in range(int(self.rng.integers(low, high + 1))):
                    index = place(spec)
                    if index is not None and spec[0] in _TABLES_WITH_CHAIRS:
                        self.chairs_around(index)

    def place_items(self, first_furniture: int) -> None:
        pieces = list(enumerate(self.layout.furniture))[first_furniture:]
        for index, piece in pieces:
            if piece.category is not None:
                cx, cz = piece.rect.center
                width = min(piece.rect.x1 - piece.rect.x0, piece.rect.z1 - piece.rect.z0)
                self.layout.items.append(Item(piece.category, cx, piece.height / 2, cz, width, piece.height, index))
        for category, probability, (low, high) in _ITEMS[self.room_type]:
            if self.rng.random() >= probability:
                continue
            width, height, surfaces = _SURFACE_ITEMS[category]
            candidates = [i for i, piece in pieces if piece.kind in surfaces]
            for _ in range(int(self.rng.integers(low, high + 1)) if candidates else 0):
                index = candidates[int(self.rng.integers(len(candidates)))]
                rect = self.layout.furniture[index].rect
                margin = min(0.1, (rect.x1 - rect.x0) / 4, (rect.z1 - rect.z0) / 4)
                x = self.rng.uniform(rect.x0 + margin, rect.x1 - margin)
                z = self.rng.uniform(rect.z0 + margin, rect.z1 - margin)
                top = self.layout.furniture[index].height
                self.layout.items.append(Item(category, x, top + height / 2, z, width, height, index))

    def place_light_switch(self, door: Rect) -> None:
        """A LightSwitch on the wall beside the door, inside this room."""
        room = self.room
        if abs(door.z0 - room.z0) < 1e-6 or abs(door.z1 - room.z1) < 1e-6:
            z = room.z0 + 0.02 if abs(door.z0 - room.z0) < 1e-6 else room.z1 - 0.02
            x = min(max(door.x1 + 0.3, room.x0 + 0.2), room.x1 - 0.2)
        else:
            x = room.x0 + 0.02 if abs(door.x0 - room.x0) < 1e-6 else room.x1 - 0.02
            z = min(max(door.z1 + 0.3, room.z0 + 0.2), room.z1 - 0.2)
        self.layout.items.append(Item("LightSwitch", x, LIGHT_SWITCH_HEIGHT, z, 0.1, 0.12))


def _door_zone(room: Rect, rng: np.random.Generator) -> Rect:
    """A strip in front of the room's entrance on a random outer wall, kept free of furniture."""
    wall = int(rng.integers(4))
    if wall in (0, 2):
        x0 = _snap(rng.uniform(room.x0 + 0.3, room.x1 - DOOR_WIDTH - 0.3))
        z0 = room.z0 if wall == 0 else room.z1 - 0.8
        return Rect(x0, z0, x0 + DOOR_WIDTH, z0 + 0.8)
    z0 = _snap(rng.uniform(room.z0 + 0.3, room.z1 - DOOR_WIDTH - 0.3))
    x0 = room.x0 if wall == 3 else room.x1 - 0.8
    return Rect(x0, z0, x0 + 0.8, z0 + DOOR_WIDTH)


def _single_room(name: str, room_type: str, rng: np.random.Generator) -> Layout:
    (w_low, w_high), (d_low, d_high) = _ROOM_SIZES[room_type]
    width, depth = _snap(rng.uniform(w_low, w_high)), _snap(rng.uniform(d_low, d_high))
    layout = Layout(name, room_type, width, depth)
    room = Rect(0.0, 0.0, width, depth)
    layout.rooms.append((room, room_type))
    door = _door_zone(room, rng)
    placer = _Placer(layout, room, room_type, [door], rng)
    placer.place_furniture()
    placer.place_items(0)
    placer.place_light_switch(door)
    return layout


def _apartment(name: str, rng: np.random.Generator) -> Layout:
    """Two or three rooms split by interior walls with door gaps."""
    width, depth = _snap(rng.uniform(7.0, 9.5)), _snap(rng.uniform(5.5, 7.5))
    layout = Layout(name, APARTMENT, width, depth)
    split_x = _snap(rng.uniform(0.4, 0.6) * width)
    half = WALL_THICKNESS / 2
    door_z = _snap(rng.uniform(0.5, depth - DOOR_WIDTH - 0.5))
    layout.walls += [
        Rect(split_x - half, 0.0, split_x + half, door_z),
        Rect(split_x - half, door_z + DOOR_WIDTH, split_x + half, depth),
    ]
    doors = [Rect(split_x - 0.8, door_z, split_x + 0.8, door_z + DOOR_WIDTH)]
    rooms = [Rect(0.0, 0.0, split_x - half, depth)]
    right = Rect(split_x + half, 0.0, width, depth)
    if rng.random() < 0.6:  # split the right part again along z
        split_z = _snap(rng.uniform(0.4, 0.6) * depth)
        door_x = _snap(rng.uniform(right.x0 + 0.3, width - DOOR_WIDTH - 0.3))
        layout.walls += [
            Rect(right.x0, split_z - half, door_x, split_z + half),
            Rect(door_x + DOOR_WIDTH, split_z - half, width, split_z + half),
        ]
        doors.append(Rect(door_x, split_z - 0.8, door_x + DOOR_WIDTH, split_z + 0.8))
        rooms += [Rect(right.x0, 0.0, width, split_z - half), Rect(right.x0, split_z + half, width, depth)]
    else:
        rooms.append(right)
    types = [str(t) for t in rng.permutation(_APARTMENT_ROOMS)[: len(rooms)]]
    for room, room_type in zip(rooms, types):
        layout.rooms.append((room, room_type))
        placer = _Placer(layout, room, room_type, doors, rng)
        first = len(layout.furniture)
        placer.place_furniture()
        placer.place_items(first)
        touching = [d for d in doors if d.overlaps(room)]
        placer.place_light_switch(touching[0])
    return layout


def generate_layout(name: str) -> Layout:
    """The layout of scene ``name`` (raises ``ValueError`` for an unknown name)."""
    info = parse_scene(name)
    rng = np.random.default_rng(scene_seed(name, "layout"))
    if info.room_type == APARTMENT:
        return _apartment(name, rng)
    return _single_room(name, info.room_type, rng)
