"""The on-disk format of the offline AI2-THOR data (``AI2Thor_offline_data_2.0.2``), one folder per scene.

Shared by the reader (:mod:`.loader`, :mod:`.tables`), the writers (:mod:`.export`,
:mod:`iomnav_sb3.envs.thor.crawl`) and the tests: file names, state keys and the pose arithmetic
between them, object ids, detection row layouts and label convention, the networkx node-link round
trip, and the error every reading problem raises.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np

from iomnav_sb3.constants import (
    GRID_SIZE,
    HEADING_STEPS,
    HORIZON_STEP,
    LOOK_DOWN,
    LOOK_UP,
    MOVE_AHEAD,
    NUM_CATEGORIES,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    ROTATION_STEP,
)

GRAPH_FILE = "graph.json"
GRID_FILE = "grid.json"
VISIBLE_MAP_FILE = "visible_object_map_1.5.json"
OPTIMAL_ACTION_FILE = "optimal_action.json"
RESNET_FILE = "resnet18_featuremap.hdf5"
DETR_FILE = "detr_features_22cls.hdf5"
OLD_DETECTION_FILE = "det_feature_categories.hdf5"  # older releases (ORG/HOZ)
OLD_METADATA_FILE = "metadata.json"  # older releases: state key -> object metadata list

RESNET_SHAPE = (512, 7, 7)
DETR_ROWS = 100
MAX_DETECTION_ROWS = 1024  # rows a detection dataset may declare (DETR writes 100, the older files 22)
_KEY = re.compile(r"(-?\d+\.\d+)\|(-?\d+\.\d+)\|(-?\d+)\|(-?\d+)")


class OfflineDataError(ValueError):
    """A scene folder of the offline data is missing a file or holds something malformed."""

    def __init__(self, scene: str, file: str | Path, problem: str):
        super().__init__(f"Offline scene {scene}: {Path(file).name} ({file}): {problem}")


@dataclass(frozen=True)
class DetectionLayout:
    """Columns of one detection row: query feature, score, label and bbox (pixels, 300 x 300 frame).

    The reader reads only the columns from ``score`` to the end of ``bbox`` (:attr:`read`).
    """

    width: int
    score: int
    label: int
    bbox: slice

    @property
    def read(self) -> slice:
        """The columns the reader needs: score up to the end of the bbox."""
        return slice(self.score, self.bbox.stop)


#: Row layouts by row width: DETR (``detr_features_22cls.hdf5``, 100 x 264: 256 feature, score, label,
#: second score/label, bbox) and the older per-category files (``det_feature_categories.hdf5``,
#: rows of 512 feature, score, label, bbox).
DETECTION_LAYOUTS = {
    264: DetectionLayout(264, score=256, label=257, bbox=slice(260, 264)),
    518: DetectionLayout(518, score=512, label=513, bbox=slice(514, 518)),
}
DETR_LAYOUT = DETECTION_LAYOUTS[264]
#: Label conventions, by the label of the first category (AlarmClock): 1, the lineage's files (a row
#: labelled L belongs to category L - 1 of TARGET_CATEGORIES, 23 pads); 0, folders written by
#: iomnav-sb3 before it followed them (label = category index, 22 pads). Either way, labels outside
#: the 22 categories are ignored.
LABEL_BASES = (1, 0)
REFERENCE_LABEL_BASE = 1
NO_OBJECT_LABEL = NUM_CATEGORIES + REFERENCE_LABEL_BASE  # 23, the padding rows' label


def check_label_base(label_base: int) -> None:
    """``ValueError`` unless ``label_base`` is one of :data:`LABEL_BASES`."""
    if label_base not in LABEL_BASES or isinstance(label_base, bool):
        raise ValueError(
            f"label_base={label_base!r}: choose 1 (the offline data's convention, label L = category L - 1) "
            "or 0 (folders exported by iomnav-sb3 before it followed that convention, label = category index)."
        )


def _coordinate(value: float) -> str:
    return f"{round(float(value), 2) + 0.0:.2f}"  # + 0.0 turns -0.0 into 0.0


def state_key(x: float, z: float, yaw: float, horizon: float) -> str:
    """``"{x:.2f}|{z:.2f}|{rotation:d}|{horizon:d}"``, e.g. ``0.25|0.00|0|30``."""
    return f"{_coordinate(x)}|{_coordinate(z)}|{int(round(yaw)) % 360:d}|{int(round(horizon)):d}"


def next_pose(pose: np.ndarray | tuple[float, ...], action: int) -> tuple[float, float, int, int]:
    """Pose (x, z, yaw, horizon) that motion ``action`` aims at from ``pose``, were nothing in the way.

    AI2-THOR's conventions, kept by the offline data: yaw 0 faces +z, 90 faces +x; a diagonal MoveAhead changes x and z by one grid
    step each; RotateRight adds 45 degrees; LookDown adds 30 (positive looks down). Whether the pose is
    reachable (walls, horizon limits) is for the caller to decide.
    """
    x, z, yaw, horizon = float(pose[0]), float(pose[1]), int(round(pose[2])) % 360, int(round(pose[3]))
    if action == MOVE_AHEAD:
        dx, dz = HEADING_STEPS[yaw // ROTATION_STEP]
        return x + dx * GRID_SIZE, z + dz * GRID_SIZE, yaw, horizon
    if action in (ROTATE_LEFT, ROTATE_RIGHT):
        return x, z, (yaw + (ROTATION_STEP if action == ROTATE_RIGHT else -ROTATION_STEP)) % 360, horizon
    if action in (LOOK_DOWN, LOOK_UP):
        return x, z, yaw, horizon + (HORIZON_STEP if action == LOOK_DOWN else -HORIZON_STEP)
    raise ValueError(f"action {action!r} is not a motion action (0..4)")


def grid_key(pose: np.ndarray | tuple[float, ...]) -> tuple[int, int, int, int]:
    """A hashable pose: x, z in centimetres, yaw modulo 360 and horizon in whole degrees."""
    return (
        int(round(float(pose[0]) * 100)),
        int(round(float(pose[1]) * 100)),
        int(round(float(pose[2]))) % 360,
        int(round(float(pose[3]))),
    )


def parse_state_key(key: str) -> tuple[float, float, int, int]:
    """x, z, yaw, horizon of a state key; ``ValueError`` when it is not in the offline key format."""
    match = _KEY.fullmatch(key) if isinstance(key, str) else None
    if match is None:
        raise ValueError(f"state key {key!r} is not of the form 'x.xx|z.zz|yaw|horizon' (e.g. '0.25|0.00|0|30')")
    x, z, yaw, horizon = match.groups()
    return float(x), float(z), int(yaw), int(horizon)


def object_id(object_type: str, x: float, y: float, z: float) -> str:
    """AI2-THOR's object id ``Type|x|y|z`` (signed, two decimals), e.g. ``Sink|+01.25|+00.90|-00.50``."""
    return "|".join([object_type] + [f"{float(v):+06.2f}" for v in (x, y, z)])


def parse_object_id(identifier: str) -> tuple[str, np.ndarray]:
    """Type and (x, y, z) of an object id ``Type|x|y|z`` (extra ``|`` parts, e.g. slices, are ignored)."""
    parts = identifier.split("|") if isinstance(identifier, str) else []
    try:
        position = np.array([float(v) for v in parts[1:4]], dtype=np.float64)
    except ValueError:
        position = np.empty(0)
    if len(position) != 3:
        raise ValueError(f"object id {identifier!r} is not of the form 'Type|x|y|z'")
    return parts[0], position


def graph_from_json(data: dict[str, Any]) -> nx.DiGraph:
    """Read a node-link graph whose edges are under ``"links"`` (networkx >= 3.6 needs ``edges=``)."""
    try:
        return nx.node_link_graph(data, edges="links")
    except TypeError:  # networkx < 3.4 has no ``edges`` argument and reads "links" by default
        return nx.node_link_graph(data)


def graph_to_json(graph: nx.DiGraph) -> dict[str, Any]:
    """Write a node-link graph with its edges under ``"links"``, as the offline data does."""
    try:
        return nx.node_link_data(graph, edges="links")
    except TypeError:
        return nx.node_link_data(graph)
