"""Lazy per-state tables read from the HDF5 files: ResNet18 image features and detections.

Each table opens its file on first use in each process (h5py handles must not cross a fork) and
caches what it returns per state: 2 KiB for a pooled image, 440 bytes for a detection table (a
full 25088-value map is read from disk every time).
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from iomnav_sb3.constants import IMAGE_SIZE, NUM_CATEGORIES
from iomnav_sb3.envs.offline.format import DETECTION_LAYOUTS, RESNET_SHAPE

IMAGE_MODES = ("pooled", "map")
# Upper bound declared for ResNet18 features: its activations are non-negative and, for ImageNet
# weights, stay far below this (an infinite bound would trip gymnasium's checker).
RESNET_FEATURE_HIGH = 1000.0


def image_shape(mode: str) -> tuple[int, ...]:
    """Observation shape of one state's image: ``pooled`` is (512,), ``map`` the flattened (25088,)."""
    if mode not in IMAGE_MODES:
        raise ValueError(f"Unknown image mode {mode!r}; choose from {IMAGE_MODES}.")
    return (RESNET_SHAPE[0],) if mode == "pooled" else (int(np.prod(RESNET_SHAPE)),)


def best_per_category(rows: np.ndarray, width: int) -> np.ndarray:
    """(22, 5) table from detector rows: per category the highest-scoring row labelled with its index
    (labels outside 0..21 and scores <= 0 ignored), bbox / 300 then the score; zeros elsewhere."""
    layout = DETECTION_LAYOUTS[width]
    score, label = rows[:, layout.score], rows[:, layout.label]
    valid = np.flatnonzero((score > 0) & (label >= 0) & (label < NUM_CATEGORIES) & (label == np.round(label)))
    order = valid[np.argsort(score[valid], kind="stable")]  # ascending: a repeated category keeps its best row
    table = np.zeros((NUM_CATEGORIES, 5), dtype=np.float32)
    table[label[order].astype(int), :4] = rows[order, layout.bbox] / IMAGE_SIZE
    table[label[order].astype(int), 4] = score[order]
    return table


class _StateTable:
    """``table[state]`` read from the dataset named by the state's key, converted and cached."""

    cache = True

    def __init__(self, scene: str, path: Path, keys: list[str]):
        self.scene, self.path, self.keys = scene, path, keys
        self._file: h5py.File | None = None
        self._pid = -1
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def _convert(self, dataset: h5py.Dataset) -> np.ndarray:
        raise NotImplementedError

    def __getitem__(self, state: int) -> np.ndarray:
        cached = self._cache.get(state)
        if cached is not None:
            return cached
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        key = self.keys[state]
        try:
            value = self._convert(self._file[key])
        except (OSError, KeyError, ValueError) as error:
            raise OSError(f"Offline scene {self.scene}: {self.path.name} ({self.path}): cannot read state {key!r}: {error}") from error
        if self.cache:
            self._cache[state] = value
        return value

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None, "_pid": -1}


class ResNetFeatureTable(_StateTable):
    """The ResNet18 map of a state, average-pooled to 512 (``pooled``) or flattened to 25088 (``map``)."""

    def __init__(self, scene: str, path: Path, keys: list[str], mode: str = "pooled"):
        super().__init__(scene, path, keys)
        self.mode, self.shape = mode, image_shape(mode)
        self.cache = mode == "pooled"

    def _convert(self, dataset: h5py.Dataset) -> np.ndarray:
        if dataset.shape != RESNET_SHAPE:
            raise ValueError(f"shape {dataset.shape}, expected {RESNET_SHAPE}")
        feature_map = np.asarray(dataset[()], dtype=np.float32)
        return feature_map.mean(axis=(1, 2)) if self.mode == "pooled" else feature_map.reshape(self.shape)


class DetectionTable(_StateTable):
    """The (22, 5) best detection per category of a state (:func:`best_per_category`)."""

    def __init__(self, scene: str, path: Path, keys: list[str]):
        super().__init__(scene, path, keys)
        self.shape = (len(keys), NUM_CATEGORIES, 5)

    def _convert(self, dataset: h5py.Dataset) -> np.ndarray:
        width = dataset.shape[-1] if dataset.ndim == 2 else None
        if width not in DETECTION_LAYOUTS:
            raise ValueError(f"shape {dataset.shape}, expected (rows, w) with w in {sorted(DETECTION_LAYOUTS)}")
        layout = DETECTION_LAYOUTS[width]
        rows = np.zeros((dataset.shape[0], width), dtype=np.float32)
        rows[:, layout.score : layout.bbox.stop] = dataset[:, layout.score : layout.bbox.stop]
        return best_per_category(rows, width)
