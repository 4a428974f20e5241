"""Read one scene folder of the offline AI2-THOR data into a :class:`SceneGraph`.

* Transitions: the graph's node order gives the state ids; an action succeeds when the pose it aims
  at (:func:`.format.next_pose`) is a successor of the state in ``graph.json``; otherwise the state
  maps to itself.
* Image: the ResNet18 map of each state, average-pooled to 512 values (``image="pooled"``, default)
  or flattened to 25088 (``image="map"``), read from the HDF5 file when the state is first observed.
* Detections: per category, the highest-scoring detector row labelled with the category's index in
  :data:`TARGET_CATEGORIES` plus ``label_base`` (1: the offline data's 1-based labels, 23 pads;
  other labels and rows with score 0 are ignored); bbox clipped to the 300 x 300 frame and divided
  by 300, then the score. DETR's second score/label and query features are unused. Also read when
  the state is first observed.
* Visibility: ``visible_object_map_1.5.json`` (object id -> state keys), or the older ``metadata.json``
  (state key -> object metadata with ``objectId`` and ``visible``).
* Target distance: horizontal (x, z) distance to the nearest instance, positions parsed from the
  object ids ``Type|x|y|z``.

Every problem with a folder raises :class:`OfflineDataError` naming the scene, the file and what is
wrong; so do non-finite or out-of-bound values, naming the state, when it is first observed. A
dataset that is present but unreadable (e.g. truncated data) raises ``OSError`` naming them then.
"""

from __future__ import annotations

import functools
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from iomnav_sb3.constants import CATEGORY_INDEX, NUM_CATEGORIES, NUM_MOTION_ACTIONS
from iomnav_sb3.envs.offline.format import (
    DETECTION_LAYOUTS,
    DETR_FILE,
    GRAPH_FILE,
    MAX_DETECTION_ROWS,
    OLD_DETECTION_FILE,
    OLD_METADATA_FILE,
    REFERENCE_LABEL_BASE,
    RESNET_FILE,
    RESNET_SHAPE,
    VISIBLE_MAP_FILE,
    OfflineDataError,
    check_label_base,
    graph_from_json,
    grid_key,
    next_pose,
    parse_object_id,
    parse_state_key,
)
from iomnav_sb3.envs.offline.tables import (
    MAP_CACHE_MIB,
    RESNET_FEATURE_HIGH,
    DetectionTable,
    MapCache,
    ResNetFeatureTable,
    image_shape,
    open_dataset,
)
from iomnav_sb3.envs.scene_graph import SceneGraph
from iomnav_sb3.envs.scenes import parse_scene
from iomnav_sb3.files import parse_json

__all__ = ["OfflineDataError", "load_offline_scene", "make_offline_loader"]


def _require(scene: str, folder: Path, *names: str) -> Path:
    """The first of ``names`` present in ``folder``; it must be a regular file inside the folder (a
    FIFO or device would block or never end, a link out of the folder reads what it was not given)."""
    for name in names:
        path = folder / name
        if not (path.exists() or path.is_symlink()):
            continue
        if not path.resolve().is_relative_to(folder.resolve()):
            raise OfflineDataError(scene, path, "links outside the scene folder: refused (copy the file in)")
        if not stat.S_ISREG(path.stat().st_mode):
            raise OfflineDataError(scene, path, "not a regular file (a FIFO, device or folder): refused")
        return path
    raise OfflineDataError(
        scene, folder / names[0], "missing" + (f" (nor {', '.join(names[1:])})" if names[1:] else "")
    )


def _read_json(scene: str, path: Path) -> Any:
    try:
        return parse_json(path.read_text(), "the file")
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise OfflineDataError(scene, path, f"not readable JSON: {error}") from error


def _open_hdf5(scene: str, path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except (OSError, RuntimeError) as error:
        raise OfflineDataError(scene, path, f"not a readable HDF5 file (truncated or corrupt?): {error}") from error


def _parse_keys(scene: str, path: Path, keys: list[Any]) -> np.ndarray:
    try:
        return np.array([parse_state_key(key) for key in keys], dtype=np.float32).reshape(-1, 4)
    except ValueError as error:
        raise OfflineDataError(scene, path, str(error)) from error


def _transitions(graph: Any, keys: list[str], poses: np.ndarray) -> np.ndarray:
    index = {grid_key(pose): state for state, pose in enumerate(poses)}
    next_state = np.repeat(np.arange(len(keys), dtype=np.int32)[:, None], NUM_MOTION_ACTIONS, axis=1)
    for state, key in enumerate(keys):
        successors = set(graph[key])  # successors (neighbours if the graph is undirected)
        for action in range(NUM_MOTION_ACTIONS):
            target = index.get(grid_key(next_pose(poses[state], action)))
            if target is not None and keys[target] in successors:
                next_state[state, action] = target
    return next_state


def _check_file(scene: str, path: Path, keys: list[str], shape: tuple[int, ...] | None) -> None:
    """Every graph state has a dataset; the first has ``shape`` (others are checked when read)."""
    with _open_hdf5(scene, path) as file:
        try:
            stored = set(file.keys())
            actual = open_dataset(scene, path, file, keys[0]).shape if keys[0] in stored else None
        except (OSError, RuntimeError, KeyError) as error:  # h5py's errors for damaged metadata
            raise OfflineDataError(scene, path, f"not a readable HDF5 file (damaged metadata?): {error}") from error
        missing = [key for key in keys if key not in stored]
        if missing:
            raise OfflineDataError(
                scene, path, f"{len(missing)} state(s) of {GRAPH_FILE} are missing, e.g. {missing[0]!r}"
            )
        if shape is not None and actual != shape:
            raise OfflineDataError(scene, path, f"state {keys[0]!r} has shape {actual}, expected {shape}")
        if shape is None and (len(actual) != 2 or actual[1] not in DETECTION_LAYOUTS or actual[0] > MAX_DETECTION_ROWS):
            raise OfflineDataError(
                scene,
                path,
                f"state {keys[0]!r} has shape {actual}, expected (rows, w) with rows <= {MAX_DETECTION_ROWS} "
                f"and w in {sorted(DETECTION_LAYOUTS)}",
            )


def _visible_objects(scene: str, folder: Path) -> tuple[Path, dict[str, list[str]]]:
    """The file read and object id -> state keys it is visible from (visibility map, or older metadata)."""
    path = _require(scene, folder, VISIBLE_MAP_FILE, OLD_METADATA_FILE)
    data = _read_json(scene, path)
    if not isinstance(data, dict):
        raise OfflineDataError(scene, path, f"expected a JSON object, got {type(data).__name__}")
    if path.name == VISIBLE_MAP_FILE:
        return path, data
    objects: dict[str, list[str]] = {}
    for key, metadata in data.items():
        for entry in metadata if isinstance(metadata, list) else []:
            if isinstance(entry, dict) and "objectId" in entry:
                objects.setdefault(entry["objectId"], [])
                if entry.get("visible", False):
                    objects[entry["objectId"]].append(key)
    return path, objects


def _visibility(scene: str, folder: Path, keys: list[str], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    path, objects = _visible_objects(scene, folder)
    state_of = {key: state for state, key in enumerate(keys)}
    visible = np.zeros((len(keys), NUM_CATEGORIES), dtype=bool)
    distance = np.full((len(keys), NUM_CATEGORIES), np.inf, dtype=np.float32)
    for identifier, visible_from in objects.items():
        try:
            object_type, position = parse_object_id(identifier)
        except ValueError as error:
            raise OfflineDataError(scene, path, str(error)) from error
        category = CATEGORY_INDEX.get(object_type)
        if category is None:
            continue
        if not isinstance(visible_from, list):
            raise OfflineDataError(
                scene, path, f"{identifier!r} maps to {type(visible_from).__name__}, expected a list of state keys"
            )
        _parse_keys(scene, path, visible_from)  # format check; states outside the graph are ignored
        states = [state_of[key] for key in visible_from if key in state_of]
        visible[states, category] = True
        gap = np.hypot(poses[:, 0] - position[0], poses[:, 1] - position[2])
        distance[:, category] = np.minimum(distance[:, category], gap)
    return visible, distance


def load_offline_scene(
    folder: str | Path, image: str = "pooled", label_base: int = REFERENCE_LABEL_BASE, map_cache: MapCache | None = None
) -> SceneGraph:
    """Read the scene stored in ``folder`` (named after the scene, e.g. ``.../FloorPlan1``).

    :param folder: the scene's folder
    :param image: ``"pooled"`` (512 values) or ``"map"`` (the flattened 512 x 7 x 7 map)
    :param label_base: the detection label of the first category: 1 for the offline data, 0 for
        folders exported by iomnav-sb3 before it wrote 1-based labels
    :param map_cache: where ``map`` mode keeps full maps (a cache of its own when None)
    """
    folder = Path(folder)
    scene = folder.name
    shape = image_shape(image)
    check_label_base(label_base)
    try:
        room_type = parse_scene(scene).room_type
    except ValueError as error:
        raise OfflineDataError(scene, folder, f"the folder name is not a scene name: {error}") from error
    if not folder.is_dir():
        raise OfflineDataError(scene, folder, "no such scene folder")
    graph_path = _require(scene, folder, GRAPH_FILE)
    try:
        graph = graph_from_json(_read_json(scene, graph_path))
    except (KeyError, TypeError, AttributeError) as error:
        raise OfflineDataError(
            scene, graph_path, f"not a networkx node-link graph with 'nodes' and 'links': {error!r}"
        ) from error
    keys = list(graph.nodes)
    if not keys:
        raise OfflineDataError(scene, graph_path, "the graph has no states")
    poses = _parse_keys(scene, graph_path, keys)
    visible, target_distance = _visibility(scene, folder, keys, poses)
    detection_path = _require(scene, folder, DETR_FILE, OLD_DETECTION_FILE)
    _check_file(scene, detection_path, keys, None)
    resnet_path = _require(scene, folder, RESNET_FILE)
    _check_file(scene, resnet_path, keys, RESNET_SHAPE)
    return SceneGraph(
        name=scene,
        room_type=room_type,
        poses=poses,
        next_state=_transitions(graph, keys, poses),
        image=ResNetFeatureTable(scene, resnet_path, keys, image, map_cache),
        image_shape=shape,
        image_high=RESNET_FEATURE_HIGH,
        detections=DetectionTable(scene, detection_path, keys, label_base),
        visible=visible,
        target_distance=target_distance,
    )


@functools.cache
def _cached_scene(root: Path, image: str, label_base: int, map_cache: MapCache, name: str) -> SceneGraph:
    return load_offline_scene(root / name, image, label_base, map_cache)


def make_offline_loader(
    data_dir: str | Path | None = None,
    image: str = "pooled",
    label_base: int = REFERENCE_LABEL_BASE,
    map_cache_mib: float = MAP_CACHE_MIB,
) -> Callable[[str], SceneGraph]:
    """Scene name -> scene read (once per process) from ``data_dir/<name>``; picklable.

    :param data_dir: the folder holding one folder per scene (``AI2Thor_offline_data_2.0.2``)
    :param image: ``"pooled"`` or ``"map"`` (see :func:`load_offline_scene`)
    :param label_base: the detection label of the first category (see :func:`load_offline_scene`)
    :param map_cache_mib: memory for full maps (``image="map"``) shared by the loader's scenes, per
        process; the least recently used are read again from the file beyond it
    """
    if data_dir is None:
        raise ValueError(
            "The offline backend needs data_dir=<path to AI2Thor_offline_data_2.0.2> (one folder per scene)."
        )
    root = Path(data_dir).expanduser().resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"Offline data directory {root} does not exist.")
    image_shape(image)  # reject bad options before any scene is read
    check_label_base(label_base)
    return functools.partial(_cached_scene, root, image, label_base, MapCache(map_cache_mib))
