"""Lazy per-state image features read from ``resnet18_featuremap.hdf5``."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from iomnav_sb3.envs.offline.format import RESNET_SHAPE

IMAGE_MODES = ("pooled", "map")


def image_shape(mode: str) -> tuple[int, ...]:
    """Observation shape of one state's image: ``pooled`` is (512,), ``map`` the flattened (25088,)."""
    if mode not in IMAGE_MODES:
        raise ValueError(f"Unknown image mode {mode!r}; choose from {IMAGE_MODES}.")
    return (RESNET_SHAPE[0],) if mode == "pooled" else (int(np.prod(RESNET_SHAPE)),)


class ResNetFeatureTable:
    """``table[state]``: the ResNet18 map of that state, average-pooled to 512 or flattened to 25088.

    The HDF5 file is opened on first use in each process (h5py handles must not cross a fork), and
    pooled vectors are cached (2 KiB per state); full maps are read from disk every time.
    """

    def __init__(self, scene: str, path: Path, keys: list[str], mode: str = "pooled"):
        self.scene, self.path, self.keys, self.mode = scene, path, keys, mode
        self.shape = image_shape(mode)
        self._file: h5py.File | None = None
        self._pid = -1
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, state: int) -> np.ndarray:
        cached = self._cache.get(state)
        if cached is not None:
            return cached
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        try:
            feature_map = np.asarray(self._file[self.keys[state]][()], dtype=np.float32)
        except (OSError, KeyError) as error:
            raise OSError(
                f"Scene {self.scene}: cannot read state {self.keys[state]!r} from {self.path}: {error}"
            ) from error
        if self.mode == "map":
            return feature_map.reshape(self.shape)
        pooled = feature_map.mean(axis=(1, 2))
        self._cache[state] = pooled
        return pooled

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None, "_pid": -1}
