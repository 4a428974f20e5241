"""Write scenes in the offline AI2-THOR data format (``iomnav export-offline``).

:func:`write_offline_scene` writes any tabular scene plus its per-object visibility; the crawler of
the live backend uses it too. :func:`export_scene` does so for an embedded procedural scene.

Image features become ResNet18-shaped 512 x 7 x 7 maps by a fixed embedding: a vector of D <= 512
values fills channels 0..D-1 at all 49 cells (zeros after), so the offline backend's pooled image
(``image="pooled"``) starts with the original vector; a vector of 25088 values is the flattened map
itself. Detections become DETR rows in the offline data's convention: one row per detected category
(score, label = category index + 1, bbox in 300 x 300 pixels, zero query feature), the other rows
score 0 and label 23 (padding, "no object").
Objects get AI2-THOR ids ``Type|x|y|z`` from their centres.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from iomnav_sb3.constants import ACTIONS, IMAGE_SIZE, NUM_CATEGORIES, TARGET_CATEGORIES
from iomnav_sb3.envs.offline.format import (
    DETR_FILE,
    DETR_LAYOUT,
    DETR_ROWS,
    GRAPH_FILE,
    GRID_FILE,
    NO_OBJECT_LABEL,
    OPTIMAL_ACTION_FILE,
    REFERENCE_LABEL_BASE,
    RESNET_FILE,
    RESNET_SHAPE,
    VISIBLE_MAP_FILE,
    graph_to_json,
    object_id,
    state_key,
)
from iomnav_sb3.envs.scene_graph import SceneGraph
from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene
from iomnav_sb3.envs.simulator.geometry import SceneGeometry
from iomnav_sb3.envs.simulator.perception import line_of_sight, project_item

AGENT_Y = 0.9  # height of reachable points in grid.json (AI2-THOR's agent position y)
_COMPRESSION = {"compression": "gzip", "compression_opts": 1}


def resnet_embedding(features: np.ndarray) -> np.ndarray:
    """The 512 x 7 x 7 map standing for one state's image features (see the module docstring)."""
    vector = np.asarray(features, dtype=np.float32).ravel()
    if vector.size == np.prod(RESNET_SHAPE):
        return vector.reshape(RESNET_SHAPE)
    if vector.size > RESNET_SHAPE[0]:
        raise ValueError(
            f"cannot embed {vector.size} image values in a {RESNET_SHAPE} map (at most {RESNET_SHAPE[0]}, or exactly the map size)"
        )
    out = np.zeros(RESNET_SHAPE, dtype=np.float32)
    out[: vector.size] = vector[:, None, None]
    return out


def detr_rows(detection: np.ndarray) -> np.ndarray:
    """100 x 264 DETR rows holding one (22, 5) detection table (bbox / 300, confidence)."""
    rows = np.zeros((DETR_ROWS, DETR_LAYOUT.width), dtype=np.float32)
    rows[:, DETR_LAYOUT.label] = NO_OBJECT_LABEL
    rows[:, DETR_LAYOUT.label + 2] = NO_OBJECT_LABEL  # second-best label
    detected = np.flatnonzero(detection[:, 4] > 0)
    rows[: len(detected), DETR_LAYOUT.score] = detection[detected, 4]
    rows[: len(detected), DETR_LAYOUT.label] = detected + REFERENCE_LABEL_BASE
    rows[: len(detected), DETR_LAYOUT.bbox] = detection[detected, :4] * IMAGE_SIZE
    return rows


def write_offline_scene(scene: SceneGraph, out_dir: str | Path, objects: dict[str, np.ndarray]) -> Path:
    """Write ``scene`` to ``out_dir/<scene.name>/``; ``objects``: object id -> (N,) bool visibility."""
    import networkx as nx

    folder = Path(out_dir) / scene.name
    folder.mkdir(parents=True, exist_ok=True)
    keys = [state_key(*pose) for pose in scene.poses]
    if len(set(keys)) != len(keys):
        raise ValueError(f"Scene {scene.name}: two states share a pose key; cannot write the offline format.")
    graph = nx.DiGraph()
    graph.add_nodes_from(keys)
    for state, successors in enumerate(scene.next_state):
        graph.add_edges_from((keys[state], keys[int(s)]) for s in successors if s != state)
    positions = np.unique(scene.poses[:, :2], axis=0)
    optimal = {
        key: {
            TARGET_CATEGORIES[c]: ACTIONS[scene.optimal_action[state, c]]
            for c in range(NUM_CATEGORIES)
            if scene.optimal_action[state, c] >= 0
        }
        for state, key in enumerate(keys)
    }
    documents = {
        GRAPH_FILE: graph_to_json(graph),
        GRID_FILE: [{"x": float(x), "y": AGENT_Y, "z": float(z)} for x, z in positions],
        VISIBLE_MAP_FILE: {identifier: [keys[s] for s in np.flatnonzero(seen)] for identifier, seen in objects.items()},
        OPTIMAL_ACTION_FILE: optimal,
    }
    for name, document in documents.items():
        (folder / name).write_text(json.dumps(document))
    with h5py.File(folder / RESNET_FILE, "w") as resnet, h5py.File(folder / DETR_FILE, "w") as detr:
        for state, key in enumerate(keys):
            resnet.create_dataset(key, data=resnet_embedding(scene.image_features(state)), **_COMPRESSION)
            detr.create_dataset(key, data=detr_rows(scene.detection(state)), **_COMPRESSION)
    return folder


def procedural_objects(scene: SceneGraph, config: SimulatorConfig) -> dict[str, np.ndarray]:
    """Object id -> per-state visibility of every item of a procedural scene built with ``config``."""
    layout, raster = scene.layout.layout, scene.layout.raster
    positions = scene.poses[:: 8 * len(config.horizons), :2].astype(np.float64)
    objects: dict[str, np.ndarray] = {}
    for item in layout.items:
        view = project_item(item, positions, config)
        clear = line_of_sight(positions, item, raster, config)[:, None, None]
        seen = (view["in_view"] & clear & (view["distance"] <= config.visibility_distance)).reshape(-1)
        identifier = object_id(item.category, item.x, item.y, item.z)
        objects[identifier] = objects.get(identifier, np.zeros_like(seen)) | seen
    return objects


def export_scene(scene: SceneGraph | str, out_dir: str | Path, config: SimulatorConfig | None = None) -> Path:
    """Write a procedural scene (a name, or a scene built by ``load_scene(name, config)``) in the offline format."""
    config = config or SimulatorConfig()
    graph = load_scene(scene, config) if isinstance(scene, str) else scene
    if not isinstance(graph.layout, SceneGeometry):
        raise ValueError(
            f"Scene {graph.name} has no procedural layout; write other scenes with write_offline_scene(scene, out_dir, objects)."
        )
    objects = procedural_objects(graph, config)
    by_category = np.zeros_like(graph.visible)
    for identifier, seen in objects.items():
        by_category[:, TARGET_CATEGORIES.index(identifier.split("|")[0])] |= seen
    if not np.array_equal(by_category, graph.visible):
        raise ValueError(
            f"Scene {graph.name}: its visibility does not match config {config}; pass the config it was built with."
        )
    return write_offline_scene(graph, out_dir, objects)


def main(argv: Sequence[str] | None = None) -> int:
    """``iomnav export-offline --scenes FloorPlan1 [FloorPlan2 ...] --out DIR``."""
    parser = argparse.ArgumentParser(prog="iomnav export-offline", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", required=True, help="procedural scene names, e.g. FloorPlan401")
    parser.add_argument("--out", required=True, type=Path, help="output directory (one folder per scene)")
    args = parser.parse_args(argv)
    for name in args.scenes:
        print(f"{name}: wrote {export_scene(name, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
