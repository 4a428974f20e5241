"""Top-down pictures of an episode: room, furniture, objects, target, path, agent and the IOM."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from iomnav_sb3.constants import HEADING_STEPS, IOM_CODES, IOM_POSITION, TARGET_CATEGORIES
from iomnav_sb3.envs.memories import IMPASSABLE, PASSABLE

if TYPE_CHECKING:
    from iomnav_sb3.envs.objectnav_env import ObjectNavEnv

PIXELS_PER_METRE = 60
MARGIN = 0.5  # metres around the drawn area where no geometry is known
COLOURS = {
    "floor": (236, 236, 232),
    "wall": (70, 70, 78),
    "tall": (150, 105, 70),
    "low": (214, 180, 120),
    "object": (60, 110, 200),
    "target": (230, 40, 160),
    "path": (90, 90, 220),
    "agent": (20, 20, 20),
    "passable": (40, 170, 60),
    "impassable": (220, 40, 40),
    "unknown": (255, 255, 255),
}
_LABEL_COLOURS = np.array([COLOURS["floor"], COLOURS["wall"], COLOURS["tall"], COLOURS["low"]], dtype=np.uint8)


class _Canvas:
    """An RGB image addressed in world metres (x to the right, z upwards)."""

    def __init__(self, x0: float, z0: float, width: float, depth: float, background: np.ndarray | None = None):
        self.x0, self.z0 = x0, z0
        if background is None:
            shape = (int(depth * PIXELS_PER_METRE) + 1, int(width * PIXELS_PER_METRE) + 1, 3)
            self.image = np.full(shape, COLOURS["unknown"], dtype=np.uint8)
        else:
            self.image = background

    def pixel(self, x: float, z: float) -> tuple[int, int]:
        return (self.image.shape[0] - 1 - int((z - self.z0) * PIXELS_PER_METRE), int((x - self.x0) * PIXELS_PER_METRE))

    def dot(self, x: float, z: float, colour: tuple[int, int, int], radius: int) -> None:
        row, col = self.pixel(x, z)
        rows, cols = np.ogrid[: self.image.shape[0], : self.image.shape[1]]
        self.image[(rows - row) ** 2 + (cols - col) ** 2 <= radius**2] = colour

    def line(
        self, a: tuple[float, float], b: tuple[float, float], colour: tuple[int, int, int], width: int = 1
    ) -> None:
        (r0, c0), (r1, c1) = self.pixel(*a), self.pixel(*b)
        count = max(abs(r1 - r0), abs(c1 - c0), 1) + 1
        rows = np.linspace(r0, r1, count).round().astype(int)
        cols = np.linspace(c0, c1, count).round().astype(int)
        for dr in range(-(width // 2), width // 2 + 1):
            for dc in range(-(width // 2), width // 2 + 1):
                self.image[
                    np.clip(rows + dr, 0, self.image.shape[0] - 1), np.clip(cols + dc, 0, self.image.shape[1] - 1)
                ] = colour


def _canvas_for(env: ObjectNavEnv) -> _Canvas:
    geometry = env.scene.layout
    if geometry is not None:  # the embedded simulator's raster: 0.05 m cells, x along rows of the array
        labels = geometry.raster.labels
        scale = max(1, round(PIXELS_PER_METRE * 0.05))
        picture = _LABEL_COLOURS[labels].repeat(scale, axis=0).repeat(scale, axis=1)
        return _Canvas(
            geometry.raster.origin, geometry.raster.origin, 0, 0, np.ascontiguousarray(picture.transpose(1, 0, 2)[::-1])
        )
    poses = np.array([env.scene.pose(s)[:2] for s in env.trajectory])
    low, high = poses.min(axis=0) - MARGIN, poses.max(axis=0) + MARGIN
    return _Canvas(float(low[0]), float(low[1]), float(high[0] - low[0]), float(high[1] - low[1]))


def render_top_down(env: ObjectNavEnv) -> np.ndarray:
    """An (H, W, 3) uint8 picture of ``env``'s current episode."""
    canvas = _canvas_for(env)
    geometry = env.scene.layout
    if geometry is not None:
        target = TARGET_CATEGORIES[env.target]
        for item in geometry.layout.items:
            canvas.dot(
                item.x,
                item.z,
                COLOURS["target"] if item.category == target else COLOURS["object"],
                4 if item.category == target else 2,
            )
    path = [tuple(env.scene.pose(s)[:2]) for s in env.trajectory]
    for a, b in zip(path, path[1:]):
        canvas.line(a, b, COLOURS["path"], width=3)
    x, z, yaw, _ = (float(v) for v in env.scene.pose(env.state))
    canvas.dot(x, z, COLOURS["agent"], 5)
    canvas.line(
        (x, z), (x + 0.3 * np.sin(np.radians(yaw)), z + 0.3 * np.cos(np.radians(yaw))), COLOURS["agent"], width=3
    )
    origin = env._origin
    for row in env.iom.table[: len(env.iom)]:
        x, z = (float(v) for v in row[IOM_POSITION] + origin)
        for heading, code in enumerate(row[IOM_CODES]):
            if code in (PASSABLE, IMPASSABLE):
                dx, dz = HEADING_STEPS[heading]
                tip = (x + 0.15 * dx, z + 0.15 * dz)
                canvas.line((x, z), tip, COLOURS["passable" if code == PASSABLE else "impassable"], width=3)
    return canvas.image
