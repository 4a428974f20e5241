"""Per-state perception of the embedded simulator: image features, visibility and a detector.

Everything is a deterministic function of the state; the detector's noise, misses and false
positives are drawn once per scene from a seed of the scene name, so they are fixed per state.

Image features (``image_rays`` rays across the horizontal field of view, 4 channels each):
normalised depth of the first obstacle seen along the ray, then one-hot wall / tall furniture /
low furniture. An obstacle is seen when its top lies inside the vertical field of view at the
state's horizon, so low furniture close by is invisible looking straight ahead (horizon 0) and
appears after LookDown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iomnav_sb3.constants import CATEGORY_INDEX, IMAGE_SIZE, NUM_CATEGORIES, NUM_HEADINGS, ROTATION_STEP
from iomnav_sb3.envs.simulator.config import SimulatorConfig
from iomnav_sb3.envs.simulator.geometry import CELL, LOW, NO_OWNER, TALL, WALL, FloorRaster
from iomnav_sb3.envs.simulator.layout import Item, Layout, scene_seed

IMAGE_CHANNELS = 4  # depth, wall, tall furniture, low furniture
_POSITION_BLOCK = 64  # positions per vectorised ray-casting block


@dataclass
class StatePerception:
    """Perception tables for states ordered (position, heading, horizon), C = 22 categories."""

    image: np.ndarray  # (N, IMAGE_CHANNELS * rays) float32
    detections: np.ndarray  # (N, C, 5) float32
    visible: np.ndarray  # (N, C) bool
    target_distance: np.ndarray  # (N, C) float32


def _view_limits(config: SimulatorConfig) -> np.ndarray:
    """tan of the lowest viewing angle below horizontal per horizon (inf when it reaches straight down)."""
    lowest = np.radians(np.array(config.horizons, dtype=np.float64) + config.field_of_view / 2)
    return np.where(lowest < np.pi / 2 - 1e-9, np.tan(np.minimum(lowest, np.pi / 2 - 1e-9)), np.inf)


def image_features(positions: np.ndarray, raster: FloorRaster, config: SimulatorConfig) -> np.ndarray:
    """(G, 8, H, IMAGE_CHANNELS * rays) ray-cast image features of every position, heading, horizon."""
    rays = config.image_rays
    half = config.field_of_view / 2
    offsets = -half + config.field_of_view * (np.arange(rays) + 0.5) / rays
    angles = np.radians(np.arange(NUM_HEADINGS)[:, None] * ROTATION_STEP + offsets[None, :])  # (8, R)
    distances = np.arange(1, int(config.max_depth / CELL) + 1) * CELL  # (S,)
    dx = np.sin(angles)[..., None] * distances  # (8, R, S): yaw 0 faces +z, yaw 90 faces +x
    dz = np.cos(angles)[..., None] * distances
    limits = _view_limits(config)
    out = np.zeros((len(positions), NUM_HEADINGS, len(config.horizons), IMAGE_CHANNELS, rays), dtype=np.float32)
    for start in range(0, len(positions), _POSITION_BLOCK):
        block = positions[start : start + _POSITION_BLOCK].astype(np.float64)
        ix, iz = raster.cells(block[:, 0, None, None, None] + dx, block[:, 1, None, None, None] + dz)
        labels = raster.labels[ix, iz]
        drop = config.camera_height - raster.heights[ix, iz]  # how far below the camera an obstacle's top is
        for h, limit in enumerate(limits):
            seen = (labels > 0) & (drop <= distances * limit)
            hit = seen.any(axis=-1)
            first = seen.argmax(axis=-1)
            depth = np.where(hit, distances[first] / config.max_depth, 1.0)
            label = np.where(hit, np.take_along_axis(labels, first[..., None], axis=-1)[..., 0], 0)
            out[start : start + len(block), :, h, 0] = depth
            for channel, value in enumerate((WALL, TALL, LOW), start=1):
                out[start : start + len(block), :, h, channel] = label == value
    return out.reshape(len(positions), NUM_HEADINGS, len(config.horizons), IMAGE_CHANNELS * rays)


def line_of_sight(positions: np.ndarray, item: Item, raster: FloorRaster, config: SimulatorConfig) -> np.ndarray:
    """(G,) whether the line from the camera at each position to the item's centre is clear."""
    offset = np.array([item.x, item.z]) - positions
    length = np.linalg.norm(offset, axis=1)
    samples = int(np.ceil(config.detection_range / (CELL * 0.8))) + 1
    t = (np.arange(samples) + 0.5) / samples  # fractions of the way to the item
    points = positions[:, None, :] + t[None, :, None] * offset[:, None, :]
    ix, iz = raster.cells(points[..., 0], points[..., 1])
    line_height = config.camera_height + (item.y - config.camera_height) * t
    blocks = (raster.labels[ix, iz] > 0) & (raster.heights[ix, iz] > line_height[None, :])
    if item.support != NO_OWNER:  # the furniture an item stands on (or is) does not hide it
        blocks &= raster.owners[ix, iz] != item.support
    near_item = (1.0 - t)[None, :] * length[:, None] <= item.width / 2 + CELL
    return ~(blocks & ~near_item).any(axis=1)


def project_item(item: Item, positions: np.ndarray, config: SimulatorConfig) -> dict[str, np.ndarray]:
    """Viewing geometry of an item from every (position, heading, horizon): (G, 8, H) arrays."""
    vx, vz = item.x - positions[:, 0], item.z - positions[:, 1]
    horizontal = np.hypot(vx, vz)[:, None, None]
    yaw = np.radians(np.arange(NUM_HEADINGS) * ROTATION_STEP)[None, :, None]
    azimuth = (np.arctan2(vx, vz)[:, None, None] - yaw + np.pi) % (2 * np.pi) - np.pi
    below = np.arctan2(config.camera_height - item.y, horizontal)
    elevation = below - np.radians(np.array(config.horizons))[None, None, :]
    azimuth, elevation = np.broadcast_arrays(azimuth, elevation)
    half = np.radians(config.field_of_view / 2)
    focal = (IMAGE_SIZE / 2) / np.tan(half)
    depth = np.maximum(horizontal * np.cos(azimuth), 1e-3)
    cx = IMAGE_SIZE / 2 + focal * np.tan(np.clip(azimuth, -1.5, 1.5))
    cy = IMAGE_SIZE / 2 + focal * np.tan(np.clip(elevation, -1.5, 1.5))
    half_w, half_h = focal * item.width / 2 / depth, focal * item.height / 2 / depth
    raw = np.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], axis=-1)
    box = np.clip(raw, 0, IMAGE_SIZE)
    raw_area = (raw[..., 2] - raw[..., 0]) * (raw[..., 3] - raw[..., 1])
    area = (box[..., 2] - box[..., 0]) * (box[..., 3] - box[..., 1])
    gap_h = np.maximum(horizontal - item.width / 2, 0.0)
    gap_v = np.maximum(np.abs(config.camera_height - item.y) - item.height / 2, 0.0)
    return {
        "in_view": (np.abs(azimuth) <= half) & (np.abs(elevation) <= half),
        "distance": np.broadcast_to(np.hypot(gap_h, gap_v), azimuth.shape),
        "box": box / IMAGE_SIZE,
        "in_frame": np.where(raw_area > 0, area / np.maximum(raw_area, 1e-9), 0.0),
        "pixels": np.sqrt(np.maximum(area, 0.0)),
    }


def perceive(
    name: str, layout: Layout, positions: np.ndarray, raster: FloorRaster, config: SimulatorConfig
) -> StatePerception:
    """Image features, visibility, detections and target distances of every state."""
    num_positions, num_horizons = len(positions), len(config.horizons)
    shape = (num_positions, NUM_HEADINGS, num_horizons)
    num_states = int(np.prod(shape))
    image = image_features(positions, raster, config).reshape(num_states, -1)
    visible = np.zeros((num_states, NUM_CATEGORIES), dtype=bool)
    detections = np.zeros((num_states, NUM_CATEGORIES, 5), dtype=np.float32)
    target_distance = np.full((num_states, NUM_CATEGORIES), np.inf, dtype=np.float32)
    rng = np.random.default_rng(scene_seed(name, "detector"))
    for item in layout.items:
        category = CATEGORY_INDEX[item.category]
        view = project_item(item, positions, config)
        clear = line_of_sight(positions, item, raster, config)[:, None, None]
        seen = view["in_view"] & clear
        visible[:, category] |= (seen & (view["distance"] <= config.visibility_distance)).reshape(-1)
        noise = rng.normal(0.0, config.confidence_noise, shape)
        missed = rng.random(shape) < config.miss_rate
        confidence = 1.0 - 0.1 * view["distance"] - 0.3 * (1.0 - view["in_frame"]) + noise
        confidence *= np.clip(view["pixels"] / 20.0, 0.3, 1.0)
        detected = seen & ~missed & (view["distance"] <= config.detection_range)
        confidence = np.where(detected, np.clip(confidence, 0.0, 0.99), 0.0).reshape(-1)
        better = confidence > detections[:, category, 4]
        detections[better, category, :4] = view["box"].reshape(-1, 4)[better]
        detections[better, category, 4] = confidence[better]
        distance = np.hypot(positions[:, 0] - item.x, positions[:, 1] - item.z)
        target_distance[:, category] = np.minimum(
            target_distance[:, category], np.repeat(distance, NUM_HEADINGS * num_horizons)
        )
    _add_false_positives(detections, rng, config)
    return StatePerception(image, detections, visible, target_distance)


def _add_false_positives(detections: np.ndarray, rng: np.random.Generator, config: SimulatorConfig) -> None:
    """Spurious boxes for undetected categories, at ``false_positive_rate`` per state and category."""
    num_states = detections.shape[0]
    spurious = (rng.random((num_states, NUM_CATEGORIES)) < config.false_positive_rate) & (detections[..., 4] == 0)
    centre = rng.uniform(0.1, 0.9, (num_states, NUM_CATEGORIES, 2))
    size = rng.uniform(0.05, 0.2, (num_states, NUM_CATEGORIES, 2))
    box = np.concatenate([centre - size / 2, centre + size / 2], axis=-1).clip(0.0, 1.0)
    confidence = rng.uniform(0.1, 0.6, (num_states, NUM_CATEGORIES))
    detections[spurious, :4] = box[spurious]
    detections[spurious, 4] = confidence[spurious]
