"""Floor raster, reachable grid positions and MoveAhead transitions of a layout."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iomnav_sb3.constants import GRID_SIZE, HEADING_STEPS
from iomnav_sb3.envs.simulator.layout import WALL_HEIGHT, WALL_THICKNESS, Layout, Rect

CELL = 0.05  # raster resolution, metres
AGENT_RADIUS = 0.2
FLOOR, WALL, TALL, LOW = 0, 1, 2, 3  # raster labels
NO_OWNER = -1


@dataclass
class FloorRaster:
    """Top-down raster: a label, an obstacle height and the furniture index owning each cell."""

    labels: np.ndarray  # (nx, nz) int8
    heights: np.ndarray  # (nx, nz) float32
    owners: np.ndarray  # (nx, nz) int16
    origin: float = -WALL_THICKNESS  # world coordinate of the raster's lower edge on both axes

    def cells(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raster indices of world points (clipped: outside the raster reads as the border wall)."""
        ix = np.clip(((x - self.origin) / CELL).astype(np.int32), 0, self.labels.shape[0] - 1)
        iz = np.clip(((z - self.origin) / CELL).astype(np.int32), 0, self.labels.shape[1] - 1)
        return ix, iz


@dataclass(frozen=True)
class SceneGeometry:
    """A scene's layout and its raster: what the top-down renderer draws."""

    layout: Layout
    raster: FloorRaster


def rasterize(layout: Layout) -> FloorRaster:
    """Rasterise the outer walls, interior walls and furniture of ``layout``."""
    origin = -WALL_THICKNESS
    nx = int(np.ceil((layout.width + 2 * WALL_THICKNESS) / CELL))
    nz = int(np.ceil((layout.depth + 2 * WALL_THICKNESS) / CELL))
    centres_x = origin + (np.arange(nx) + 0.5) * CELL
    centres_z = origin + (np.arange(nz) + 0.5) * CELL
    labels = np.zeros((nx, nz), dtype=np.int8)
    heights = np.zeros((nx, nz), dtype=np.float32)
    owners = np.full((nx, nz), NO_OWNER, dtype=np.int16)

    def cover(rect: Rect) -> tuple[np.ndarray, np.ndarray]:
        xs = (centres_x >= rect.x0) & (centres_x <= rect.x1)
        zs = (centres_z >= rect.z0) & (centres_z <= rect.z1)
        return xs[:, None] & zs[None, :], xs

    outside = ~(
        ((centres_x > 0) & (centres_x < layout.width))[:, None]
        & ((centres_z > 0) & (centres_z < layout.depth))[None, :]
    )
    labels[outside], heights[outside] = WALL, WALL_HEIGHT
    for wall in layout.walls:
        mask, _ = cover(wall)
        labels[mask], heights[mask] = WALL, WALL_HEIGHT
    for index, piece in enumerate(layout.furniture):
        mask, _ = cover(piece.rect)
        labels[mask] = LOW if piece.low else TALL
        heights[mask] = piece.height
        owners[mask] = index
    return FloorRaster(labels, heights, owners, origin)


def _disc_offsets(radius: float) -> np.ndarray:
    span = int(np.ceil(radius / CELL))
    grid = np.arange(-span, span + 1)
    di, dj = np.meshgrid(grid, grid, indexing="ij")
    keep = (di * CELL) ** 2 + (dj * CELL) ** 2 <= radius**2
    return np.stack([di[keep], dj[keep]], axis=1)


def disc_clear(raster: FloorRaster, x: np.ndarray, z: np.ndarray, radius: float = AGENT_RADIUS) -> np.ndarray:
    """Whether a disc of ``radius`` around each point (x, z) touches no obstacle cell."""
    ix, iz = raster.cells(np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64))
    offsets = _disc_offsets(radius)
    ci = np.clip(ix[:, None] + offsets[None, :, 0], 0, raster.labels.shape[0] - 1)
    cj = np.clip(iz[:, None] + offsets[None, :, 1], 0, raster.labels.shape[1] - 1)
    return (raster.labels[ci, cj] == FLOOR).all(axis=1)


@dataclass
class ReachableGrid:
    """Grid positions the agent can reach and the MoveAhead successor of each (position, heading)."""

    positions: np.ndarray  # (G, 2) float32 x, z in metres
    move: np.ndarray  # (G, 8) int32: successor position index per world heading, itself if blocked


def reachable_grid(layout: Layout, raster: FloorRaster) -> ReachableGrid:
    """The largest connected set of collision-free grid points and the moves between them."""
    gx, gz = np.meshgrid(
        np.arange(1, int(layout.width / GRID_SIZE)), np.arange(1, int(layout.depth / GRID_SIZE)), indexing="ij"
    )
    gx, gz = gx.ravel(), gz.ravel()
    free = disc_clear(raster, gx * GRID_SIZE, gz * GRID_SIZE)
    gx, gz = gx[free], gz[free]
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(gx, gz))}
    steps = np.array(HEADING_STEPS)
    mid_clear = disc_clear(
        raster,
        ((gx[:, None] + steps[None, :, 0] / 2) * GRID_SIZE).ravel(),
        ((gz[:, None] + steps[None, :, 1] / 2) * GRID_SIZE).ravel(),
    ).reshape(len(gx), len(steps))
    move = np.tile(np.arange(len(gx))[:, None], (1, len(steps)))
    for i, (a, b) in enumerate(zip(gx, gz)):
        for heading, (dx, dz) in enumerate(HEADING_STEPS):
            j = index.get((int(a) + dx, int(b) + dz))
            if j is not None and mid_clear[i, heading]:
                move[i, heading] = j
    keep = _largest_component(move)
    if keep.size == 0:
        raise ValueError(f"Scene {layout.name}: no reachable position (layout generation failed).")
    remap = np.full(len(gx), -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    positions = np.stack([gx[keep], gz[keep]], axis=1).astype(np.float32) * GRID_SIZE
    return ReachableGrid(positions, remap[move[keep]].astype(np.int32))


def _largest_component(move: np.ndarray) -> np.ndarray:
    """Sorted indices of the largest set of positions connected by moves."""
    label = np.full(len(move), -1)
    best: list[int] = []
    for seed in range(len(move)):
        if label[seed] >= 0:
            continue
        label[seed] = seed
        component, stack = [seed], [seed]
        while stack:
            for nxt in move[stack.pop()]:
                if label[nxt] < 0:
                    label[nxt] = seed
                    component.append(int(nxt))
                    stack.append(int(nxt))
        if len(component) > len(best):
            best = component
    return np.array(sorted(best), dtype=np.int64)
