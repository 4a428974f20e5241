"""Lazy per-state tables read from the HDF5 files: ResNet18 image features and detections.

Each table opens its file on first use in each process (h5py handles must not cross a fork) and
reads a state's dataset through h5py's low-level interface, straight into a NumPy array: the whole
512 x 7 x 7 map for images, only the score, label and bbox columns for detections. What it returns
is checked (finite, within the observation's bounds) and kept: 2 KiB per state for a pooled image,
440 bytes for a detection table, and full 25088-value maps up to a :class:`MapCache` budget.
"""

from __future__ import annotations

import numbers
import os
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np
from h5py import h5d, h5l, h5s

from iomnav_sb3.constants import IMAGE_SIZE, NUM_CATEGORIES
from iomnav_sb3.envs.offline.format import (
    DETECTION_LAYOUTS,
    LABEL_BASES,
    MAX_DETECTION_ROWS,
    REFERENCE_LABEL_BASE,
    RESNET_SHAPE,
    OfflineDataError,
    check_label_base,
)

IMAGE_MODES = ("pooled", "map")
# Upper bound declared for ResNet18 features: its activations are non-negative and, for ImageNet
# weights, stay far below this (an infinite bound would trip gymnasium's checker).
RESNET_FEATURE_HIGH = 1000.0
MAP_CACHE_MIB = 1024.0  # default memory for full maps, per loader and process (about 10,700 maps)
_POOL = np.full(
    RESNET_SHAPE[1] * RESNET_SHAPE[2], 1.0 / (RESNET_SHAPE[1] * RESNET_SHAPE[2]), dtype=np.float32
)  # 7 x 7 mean
_CATEGORY_LABELS = {
    base: np.arange(base, base + NUM_CATEGORIES, dtype=np.float32)[:, None] for base in LABEL_BASES
}  # (22, 1)
#: by the number of columns read (score to bbox end): the label column and the bbox columns among them
_READ_COLUMNS = {
    layout.read.stop - layout.read.start: (
        layout.label - layout.score,
        slice(layout.bbox.start - layout.score, layout.bbox.stop - layout.score),
    )
    for layout in DETECTION_LAYOUTS.values()
}


def image_shape(mode: str) -> tuple[int, ...]:
    """Observation shape of one state's image: ``pooled`` is (512,), ``map`` the flattened (25088,)."""
    if mode not in IMAGE_MODES:
        raise ValueError(f"Unknown image mode {mode!r}; choose from {IMAGE_MODES}.")
    return (RESNET_SHAPE[0],) if mode == "pooled" else (int(np.prod(RESNET_SHAPE)),)


def best_per_category(
    score: np.ndarray, label: np.ndarray, bbox: np.ndarray, label_base: int = REFERENCE_LABEL_BASE
) -> np.ndarray:
    """(22, 5) table from detector rows: per category its highest-scoring row (the first of equal
    scores), bbox clipped to the 300 x 300 frame and divided by 300, then the score; zeros elsewhere.

    :param score: (R,) confidences, non-negative; rows scoring 0 are ignored
    :param label: (R,) labels; row ``r`` belongs to category ``label[r] - label_base`` of
        :data:`~iomnav_sb3.constants.TARGET_CATEGORIES`, labels outside the 22 categories are ignored
    :param bbox: (R, 4) x1, y1, x2, y2 in pixels
    :param label_base: the label of the first category (1 in the offline data, see :data:`.format.LABEL_BASES`)
    """
    scores = (label == _CATEGORY_LABELS[label_base]) * score  # (22, R): a row's score under its category
    best = scores.argmax(axis=1)
    confidence = scores.max(axis=1)
    table = np.empty((NUM_CATEGORIES, 5), dtype=np.float32)
    table[:, 4] = confidence
    np.multiply(np.clip(bbox[best], 0.0, IMAGE_SIZE), ((confidence > 0) / IMAGE_SIZE)[:, None], out=table[:, :4])
    return table


def open_dataset(scene: str, path: Path, file: h5py.File, key: str) -> h5d.DatasetID:
    """The dataset of state ``key`` in ``file``, refused (:class:`OfflineDataError`) unless its data
    lies in this file in chunks no larger than the dataset: no external link, external raw storage or
    virtual dataset (they read other files), no chunk that would inflate beyond what the shape declares.

    :param scene: the scene, for the message.
    :param path: the file's path, for the message.
    :param file: the open HDF5 file.
    :param key: the state key naming the dataset.
    """
    name = key.encode()

    def refused(problem: str) -> OfflineDataError:
        return OfflineDataError(scene, path, f"state {key!r} {problem}: refused")

    if file.id.links.get_info(name).type not in (h5l.TYPE_HARD, h5l.TYPE_SOFT):
        raise refused("is an external link to another file")
    dataset = h5d.open(file.id, name)
    plist = dataset.get_create_plist()
    layout = plist.get_layout()
    if layout == h5d.VIRTUAL or plist.get_external_count():
        raise refused("keeps its data in other files (virtual dataset or external storage)")
    if layout == h5d.CHUNKED and any(c > max(d, 1) for c, d in zip(plist.get_chunk(), dataset.shape)):
        raise refused(f"has chunks {plist.get_chunk()} larger than its shape {dataset.shape}")
    return dataset


class MapCache:
    """Full ResNet maps kept in memory, the least recently used dropped beyond ``mib`` MiB.

    One cache serves every scene of a loader; it pickles empty (each process fills its own).

    :param mib: memory budget in MiB (0 keeps no map: every read goes to the file)
    """

    def __init__(self, mib: float = MAP_CACHE_MIB):
        if not isinstance(mib, numbers.Real) or isinstance(mib, bool) or not 0 <= mib < float("inf"):
            raise ValueError(f"map_cache_mib must be a non-negative number of MiB, got {mib!r}.")
        self.budget = int(mib * 2**20)
        self.used = 0
        self._maps: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self._maps)

    def get(self, key: tuple[str, int]) -> np.ndarray | None:
        value = self._maps.get(key)
        if value is not None:
            self._maps.move_to_end(key)
        return value

    def __setitem__(self, key: tuple[str, int], value: np.ndarray) -> None:
        if value.nbytes > self.budget:
            return
        self._maps[key] = value
        self.used += value.nbytes
        while self.used > self.budget:
            self.used -= self._maps.popitem(last=False)[1].nbytes

    def __getstate__(self) -> dict:
        return {"budget": self.budget, "used": 0, "_maps": OrderedDict()}


class _StateTable:
    """``table[state]`` read from the dataset named by the state's key, converted, checked and kept."""

    def __init__(self, scene: str, path: Path, keys: list[str], cache: MapCache | None = None):
        self.scene, self.path, self.keys = scene, path, keys
        self._file: h5py.File | None = None
        self._pid = -1
        self._cache: dict[tuple[str, int], np.ndarray] | MapCache = {} if cache is None else cache
        self._tag = str(path)

    def __len__(self) -> int:
        return len(self.keys)

    def _read(self, dataset: h5d.DatasetID, key: str) -> np.ndarray:
        """The raw values needed from the dataset of the state ``key``."""
        raise NotImplementedError

    def _convert(self, raw: np.ndarray, key: str) -> np.ndarray:
        """The state's value from ``_read``'s, or :class:`OfflineDataError` naming the state ``key``."""
        raise NotImplementedError

    def _error(self, key: str, problem: str) -> OfflineDataError:
        return OfflineDataError(self.scene, self.path, f"state {key!r} {problem}")

    def __getitem__(self, state: int) -> np.ndarray:
        value = self._cache.get((self._tag, state))
        if value is not None:
            return value
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        key = self.keys[state]
        try:
            raw = self._read(open_dataset(self.scene, self.path, self._file, key), key)
        except OfflineDataError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError) as error:  # what h5py raises for damaged data
            raise OSError(
                f"Offline scene {self.scene}: {self.path.name} ({self.path}): cannot read state {key!r}: {error}"
            ) from error
        value = self._convert(raw, key)
        value.flags.writeable = False  # shared by every later read
        self._cache[(self._tag, state)] = value
        return value

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None, "_pid": -1}


class ResNetFeatureTable(_StateTable):
    """The ResNet18 map of a state, average-pooled to 512 (``pooled``) or flattened to 25088 (``map``).

    :param mode: ``"pooled"`` or ``"map"``
    :param map_cache: where full maps are kept (``map`` mode; a cache of :data:`MAP_CACHE_MIB` when None)
    """

    def __init__(
        self, scene: str, path: Path, keys: list[str], mode: str = "pooled", map_cache: MapCache | None = None
    ):
        self.mode, self.shape = mode, image_shape(mode)
        if mode == "map" and map_cache is None:
            map_cache = MapCache()
        super().__init__(scene, path, keys, map_cache if mode == "map" else None)

    def _read(self, dataset: h5d.DatasetID, key: str) -> np.ndarray:
        if dataset.shape != RESNET_SHAPE:
            raise self._error(key, f"has shape {dataset.shape}, expected {RESNET_SHAPE}")
        feature_map = np.empty(RESNET_SHAPE, dtype=np.float32)
        dataset.read(h5s.ALL, h5s.ALL, feature_map)
        return feature_map

    def _convert(self, raw: np.ndarray, key: str) -> np.ndarray:
        if self.mode == "pooled":
            value = raw.reshape(RESNET_SHAPE[0], -1) @ _POOL
        else:
            value = raw.reshape(self.shape)
        low, high = value.min(), value.max()  # NaN anywhere in the map makes both NaN
        if not (0.0 <= low and high <= RESNET_FEATURE_HIGH):
            problem = (
                "non-finite values (NaN or infinity)"
                if not np.isfinite([low, high]).all()
                else f"values in [{low:g}, {high:g}]"
            )
            raise self._error(
                key,
                f"holds {problem}; ResNet18 features are finite and within [0, {RESNET_FEATURE_HIGH:g}]: "
                "the file is damaged or holds other features (extract them again)",
            )
        return value


class DetectionTable(_StateTable):
    """The (22, 5) best detection per category of a state (:func:`best_per_category`).

    Only the score, label and bbox columns are read (the query features are not used); a score
    outside [0, 1] or a non-finite value among them is an error, a bbox beyond the frame is clipped.

    :param label_base: the label of the first category (see :data:`.format.LABEL_BASES`)
    """

    def __init__(self, scene: str, path: Path, keys: list[str], label_base: int = REFERENCE_LABEL_BASE):
        check_label_base(label_base)
        super().__init__(scene, path, keys)
        self.label_base = label_base
        self.shape = (len(keys), NUM_CATEGORIES, 5)
        self._whole_rows: bool | None = None

    def _read(self, dataset: h5d.DatasetID, key: str) -> np.ndarray:
        shape = dataset.shape
        layout = DETECTION_LAYOUTS.get(shape[-1]) if len(shape) == 2 and 0 < shape[0] <= MAX_DETECTION_ROWS else None
        if layout is None:
            raise self._error(
                key,
                f"has shape {shape}, expected (rows, w) with 0 < rows <= {MAX_DETECTION_ROWS} "
                f"and w in {sorted(DETECTION_LAYOUTS)}",
            )
        if self._whole_rows is None:  # decided once per file, from its first dataset
            self._whole_rows = dataset.get_create_plist().get_layout() != h5d.CHUNKED
        if self._whole_rows:  # one contiguous read beats a strided one
            rows = np.empty(shape, dtype=np.float32)
            dataset.read(h5s.ALL, h5s.ALL, rows)
            return rows[:, layout.read]
        rows = np.empty((shape[0], layout.read.stop - layout.read.start), dtype=np.float32)
        selection = dataset.get_space()  # chunked: only the chunks holding these columns are decompressed
        selection.select_hyperslab((0, layout.read.start), rows.shape)
        dataset.read(h5s.create_simple(rows.shape), selection, rows)
        return rows

    def _convert(self, raw: np.ndarray, key: str) -> np.ndarray:
        if not np.isfinite(raw).all():
            raise self._error(
                key,
                "holds non-finite scores, labels or boxes (NaN or infinity): the file is damaged (extract the detections again)",
            )
        label, bbox = _READ_COLUMNS[raw.shape[1]]
        score = raw[:, 0]
        if not (0.0 <= score.min() and score.max() <= 1.0):
            raise self._error(
                key, f"holds scores in [{score.min():g}, {score.max():g}]; detection confidences are within [0, 1]"
            )
        return best_per_category(score, raw[:, label], raw[:, bbox], self.label_base)
