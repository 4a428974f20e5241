"""Compile a procedural scene into a :class:`SceneGraph` (state graph + per-state perception), once."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from iomnav_sb3.constants import (
    LOOK_DOWN,
    LOOK_UP,
    MOVE_AHEAD,
    NUM_HEADINGS,
    NUM_MOTION_ACTIONS,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    ROTATION_STEP,
)
from iomnav_sb3.envs.scene_graph import SceneGraph
from iomnav_sb3.envs.simulator.cache import read_tables, write_tables
from iomnav_sb3.envs.simulator.config import SimulatorConfig
from iomnav_sb3.envs.simulator.geometry import SceneGeometry, rasterize, reachable_grid
from iomnav_sb3.envs.simulator.layout import Layout, generate_layout
from iomnav_sb3.envs.simulator.perception import perceive


def state_transitions(move: np.ndarray, num_horizons: int) -> np.ndarray:
    """(N, 5) successor table for states ordered (position, heading, horizon)."""
    positions = np.arange(len(move))[:, None, None]
    headings = np.arange(NUM_HEADINGS)[None, :, None]
    horizons = np.arange(num_horizons)[None, None, :]

    def state(p: np.ndarray, h: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (p * NUM_HEADINGS + h) * num_horizons + v

    shape = (len(move), NUM_HEADINGS, num_horizons)
    table = np.empty(shape + (NUM_MOTION_ACTIONS,), dtype=np.int32)
    table[..., MOVE_AHEAD] = state(move[:, :, None], headings, horizons)
    table[..., ROTATE_LEFT] = state(positions, (headings - 1) % NUM_HEADINGS, horizons)
    table[..., ROTATE_RIGHT] = state(positions, (headings + 1) % NUM_HEADINGS, horizons)
    table[..., LOOK_DOWN] = state(positions, headings, np.minimum(horizons + 1, num_horizons - 1))
    table[..., LOOK_UP] = state(positions, headings, np.maximum(horizons - 1, 0))
    return table.reshape(-1, NUM_MOTION_ACTIONS)


@lru_cache(maxsize=128)
def load_scene(name: str, config: SimulatorConfig = SimulatorConfig()) -> SceneGraph:
    """The compiled scene ``name``, cached in the process and on disk (see ``cache``); raises
    ``ValueError`` for unknown names."""
    layout = generate_layout(name)
    tables = read_tables(name, config)
    if tables is None:
        tables = compile_tables(layout, config)
        write_tables(name, config, tables)
    return _scene_graph(layout, config, tables)


def compile_layout(layout: Layout, config: SimulatorConfig = SimulatorConfig()) -> SceneGraph:
    """State graph and per-state perception of any layout (procedural or hand-made)."""
    return _scene_graph(layout, config, compile_tables(layout, config))


def compile_tables(layout: Layout, config: SimulatorConfig) -> dict[str, np.ndarray]:
    """The state tables of a layout: poses, transitions and per-state perception."""
    raster = rasterize(layout)
    grid = reachable_grid(layout, raster)
    perception = perceive(layout.name, layout, grid.positions, raster, config)
    num_horizons = len(config.horizons)
    repeat = NUM_HEADINGS * num_horizons
    poses = np.zeros((len(grid.positions) * repeat, 4), dtype=np.float32)
    poses[:, :2] = np.repeat(grid.positions, repeat, axis=0)
    poses[:, 2] = np.tile(np.repeat(np.arange(NUM_HEADINGS) * ROTATION_STEP, num_horizons), len(grid.positions))
    poses[:, 3] = np.tile(np.array(config.horizons), len(grid.positions) * NUM_HEADINGS)
    return {
        "poses": poses,
        "next_state": state_transitions(grid.move, num_horizons),
        "image": perception.image,
        "detections": perception.detections,
        "visible": perception.visible,
        "target_distance": perception.target_distance,
    }


def _scene_graph(layout: Layout, config: SimulatorConfig, tables: dict[str, np.ndarray]) -> SceneGraph:
    return SceneGraph(
        name=layout.name,
        room_type=layout.room_type,
        image_shape=tables["image"].shape[1:],
        layout=SceneGeometry(layout, rasterize(layout)),
        **tables,
    )
