"""The offline reader on a scene folder written by hand in the offline data's own conventions (not by
the exporter): 1-based DETR labels with 23 as padding, damaged and non-finite contents."""

from __future__ import annotations

import gc
import json
import os
import pickle
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

import iomnav_sb3  # noqa: F401  (registers the environments)
from iomnav_sb3.constants import CATEGORY_INDEX, TARGET_CATEGORIES
from iomnav_sb3.envs.offline import OfflineDataError, load_offline_scene, make_offline_loader
from iomnav_sb3.envs.offline.tables import MapCache

SCENE = "FloorPlan1"
XS = (0.0, 0.25, 0.5, 0.75)  # a corridor along x at z = 0
YAWS = range(0, 360, 45)
HORIZONS = (0, 30)
# object id, the (x, yaw) it is seen from, and the (label, confidence) of its DETR row there
OBJECTS = {
    "Toaster|+01.00|+00.90|+00.00": (0.75, 90),
    "AlarmClock|-00.25|+00.90|+00.00": (0.0, 270),
    "Sink|+00.25|+00.90|+00.50": (0.25, 0),
}
PADDING_SCORE = 0.95  # DETR's "no object" rows may score high; label 23 must not count


def _key(x: float, yaw: int, horizon: int) -> str:
    return f"{x:.2f}|0.00|{yaw}|{horizon}"


def _seen(x: float, yaw: int) -> list[str]:
    return [identifier for identifier, (ox, oyaw) in OBJECTS.items() if (ox, oyaw) == (x, yaw)]


def _detr_rows(x: float, yaw: int) -> np.ndarray:
    """100 x 264 rows as the offline data holds them: label = category index + 1, 23 pads."""
    rows = np.zeros((100, 264), dtype=np.float32)
    rows[:, 256], rows[:, 257], rows[:, 258], rows[:, 259] = PADDING_SCORE, 23, 0.01, 23
    rows[:, :256] = 0.5  # query features, unused
    rows[0, 256:258] = 0.7, 0  # label 0 is no category
    for i, identifier in enumerate(_seen(x, yaw), start=1):
        category = CATEGORY_INDEX[identifier.split("|")[0]]
        rows[i, 256:258] = 0.9, category + 1
        rows[i, 260:264] = 30.0, 60.0, 150.0, 240.0
        rows[i + 10, 256:258] = 0.5, category + 1  # a weaker duplicate: the best row wins
    return rows


def write_reference_scene(root: Path) -> Path:
    """A 64-state scene folder in the offline data's format, every file written here by hand."""
    folder = root / SCENE
    folder.mkdir(parents=True)
    states = [(x, yaw, h) for x in XS for yaw in YAWS for h in HORIZONS]
    links = []
    for x, yaw, h in states:
        here = _key(x, yaw, h)
        links += [{"source": here, "target": _key(x, (yaw + turn) % 360, h)} for turn in (45, -45)]
        links += [{"source": here, "target": _key(x, yaw, other)} for other in HORIZONS if other != h]
        step = {90: 0.25, 270: -0.25}.get(yaw)
        if step is not None and round(x + step, 2) in XS:
            links.append({"source": here, "target": _key(round(x + step, 2), yaw, h)})
    graph = {
        "directed": True,
        "multigraph": False,
        "graph": {},
        "nodes": [{"id": _key(*s)} for s in states],
        "links": links,
    }
    (folder / "graph.json").write_text(json.dumps(graph))
    (folder / "grid.json").write_text(json.dumps([{"x": x, "y": 0.9, "z": 0.0} for x in XS]))
    visible = {identifier: [_key(x, yaw, h) for h in HORIZONS] for identifier, (x, yaw) in OBJECTS.items()}
    (folder / "visible_object_map_1.5.json").write_text(json.dumps(visible))
    with (
        h5py.File(folder / "resnet18_featuremap.hdf5", "w") as resnet,
        h5py.File(folder / "detr_features_22cls.hdf5", "w") as detr,
    ):
        for x, yaw, h in states:
            resnet.create_dataset(_key(x, yaw, h), data=np.full((512, 7, 7), x + yaw / 360, dtype=np.float32))
            detr.create_dataset(_key(x, yaw, h), data=_detr_rows(x, yaw))
    return folder


@pytest.fixture()
def folder(tmp_path):
    return write_reference_scene(tmp_path)


def _state(scene, x: float, yaw: int, horizon: int = 0) -> int:
    return int(
        np.flatnonzero(
            (np.abs(scene.poses[:, 0] - x) < 1e-6) & (scene.poses[:, 2] == yaw) & (scene.poses[:, 3] == horizon)
        )[0]
    )


def test_one_based_labels_land_on_their_category(folder):
    scene = load_offline_scene(folder)
    for identifier, (x, yaw) in OBJECTS.items():
        category = CATEGORY_INDEX[identifier.split("|")[0]]
        for horizon in HORIZONS:
            table = scene.detection(_state(scene, x, yaw, horizon))
            np.testing.assert_allclose(table[category], [0.1, 0.2, 0.5, 0.8, 0.9], rtol=1e-6, err_msg=identifier)
            assert not np.delete(table, category, axis=0).any()  # padding (23) and label 0 count nowhere
    assert not scene.detection(_state(scene, 0.5, 0)).any()
    assert TARGET_CATEGORIES[0] == "AlarmClock" and TARGET_CATEGORIES[-1] == "Toaster"  # labels 1 and 22


def test_target_memory_fills_from_the_target_category(folder):
    env = gym.make(
        "ObjectNav-IOM-v0",
        scenes=[SCENE],
        targets=["Toaster"],
        backend="offline",
        data_dir=str(folder.parent),
        memory_eviction="fifo",
    ).unwrapped
    env.reset(seed=0)
    done, seen = False, 0
    while not done:
        observation, _, terminated, truncated, _ = env.step(env.optimal_action())
        done = terminated or truncated
        if not terminated:  # Done ends the episode: its observation enters no memory
            seen += int(observation["objects"][CATEGORY_INDEX["Toaster"], 4] > 0.8)
    assert seen > 0 and len(env.target_memory) == seen
    np.testing.assert_allclose(env.target_memory.table[:seen, 4], 0.9, rtol=1e-6)


def test_zero_based_labels_are_an_explicit_option(folder):
    with h5py.File(folder / "detr_features_22cls.hdf5", "a") as detr:
        for key in detr:
            rows = detr[key][()]
            rows[:, 257] = np.where(rows[:, 257] == 23, 22, rows[:, 257] - 1)
            detr[key][...] = rows
    state = _state(load_offline_scene(folder), 0.75, 90)
    toaster = CATEGORY_INDEX["Toaster"]
    assert load_offline_scene(folder, label_base=0).detection(state)[toaster, 4] == pytest.approx(0.9)
    # read as 1-based, the 0-based padding label 22 would be Toaster, and its label 21 Television
    assert load_offline_scene(folder).detection(state)[toaster, 4] == pytest.approx(PADDING_SCORE)
    scene = make_offline_loader(folder.parent, label_base=0)(SCENE)
    assert scene.detection(state)[toaster, 4] == pytest.approx(0.9)
    with pytest.raises(ValueError, match="label_base=2.*choose 1"):
        make_offline_loader(folder.parent, label_base=2)


def _write(folder: Path, file: str, key: str, change) -> None:
    with h5py.File(folder / file, "a") as data:
        values = data[key][()]
        change(values)
        data[key][...] = values


@pytest.mark.parametrize(
    "value, problem",
    [(np.nan, "non-finite"), (np.inf, "non-finite"), (1e6, "values in \\[0.*1e\\+06\\]"), (-100.0, "values in \\[-")],
)
@pytest.mark.parametrize("image", ["pooled", "map"])
def test_bad_image_values_name_the_file_and_state(folder, value, problem, image):
    key = _key(0.25, 45, 30)
    _write(folder, "resnet18_featuremap.hdf5", key, lambda v: v.__setitem__((3, 2, 1), value))
    scene = load_offline_scene(folder, image=image)
    with pytest.raises(OfflineDataError, match=f"{SCENE}: resnet18_featuremap.hdf5 .*state '{key}' holds {problem}"):
        scene.image_features(_state(scene, 0.25, 45, 30))
    assert np.isfinite(scene.image_features(0)).all()  # other states read as before


def test_bad_detection_values_name_the_file_and_state(folder):
    nan_key, high_key = _key(0.75, 90, 0), _key(0.75, 90, 30)
    _write(folder, "detr_features_22cls.hdf5", nan_key, lambda v: v.__setitem__((1, 261), np.nan))
    _write(folder, "detr_features_22cls.hdf5", high_key, lambda v: v.__setitem__((1, 256), 1.5))
    scene = load_offline_scene(folder)
    with pytest.raises(OfflineDataError, match=f"detr_features_22cls.hdf5 .*state '{nan_key}' holds non-finite"):
        scene.detection(_state(scene, 0.75, 90, 0))
    with pytest.raises(OfflineDataError, match=f"state '{high_key}' holds scores in \\[0, 1.5\\]"):
        scene.detection(_state(scene, 0.75, 90, 30))


def test_boxes_beyond_the_frame_are_clipped(folder):
    key = _key(0.75, 90, 0)
    _write(
        folder,
        "detr_features_22cls.hdf5",
        key,
        lambda v: v.__setitem__((1, slice(260, 264)), [-12.0, 30.0, 150.0, 312.0]),
    )
    scene = load_offline_scene(folder)
    np.testing.assert_allclose(
        scene.detection(_state(scene, 0.75, 90))[CATEGORY_INDEX["Toaster"], :4], [0.0, 0.1, 0.5, 1.0]
    )


def test_damaged_hdf5_metadata_names_the_file(folder):
    path = folder / "detr_features_22cls.hdf5"
    data = bytearray(path.read_bytes())
    at = data.find(b"SNOD")  # a symbol table node of the root group
    data[at : at + 4] = b"XXXX"
    path.write_bytes(bytes(data))
    with pytest.raises(OfflineDataError, match=f"{SCENE}: detr_features_22cls.hdf5 .*damaged metadata.*symbol table"):
        load_offline_scene(folder)


def test_deeply_nested_graph_names_the_file(folder):
    (folder / "graph.json").write_text('{"nodes": ' + "[" * 100_000 + "]" * 100_000 + ', "links": []}')
    with pytest.raises(OfflineDataError, match=f"{SCENE}: graph.json .*nests deeper than 64 levels"):
        load_offline_scene(folder)


def test_full_maps_are_kept_within_the_cache_budget(folder):
    cache = MapCache(mib=0.5)  # room for 5 maps of 98 KiB
    scene = load_offline_scene(folder, image="map", map_cache=cache)
    first = scene.image_features(0)
    assert np.shares_memory(scene.image_features(0), first) and not first.flags.writeable
    for state in range(1, 8):
        scene.image_features(state)
    assert len(cache) == 5 and cache.used <= cache.budget
    assert not np.shares_memory(scene.image_features(0), first)  # the least recently used went first
    np.testing.assert_array_equal(scene.image_features(0), first)
    assert len(pickle.loads(pickle.dumps(cache))) == 0 and pickle.loads(pickle.dumps(cache)).budget == cache.budget
    uncached = make_offline_loader(folder.parent, image="map", map_cache_mib=0)(SCENE)
    assert not np.shares_memory(uncached.image_features(0), uncached.image_features(0))
    with pytest.raises(ValueError, match="map_cache_mib"):
        make_offline_loader(folder.parent, image="map", map_cache_mib=-1)


def _replace(folder: Path, name: str, key: str, **dataset) -> None:
    """Replace the dataset of state ``key`` in the HDF5 file ``name`` (``dataset``: h5py's create_dataset
    arguments, or ``link=`` an h5py link object)."""
    with h5py.File(folder / name, "a") as file:
        del file[key]
        if "link" in dataset:
            file[key] = dataset["link"]
        else:
            file.create_dataset(key, **dataset)


@pytest.mark.parametrize(
    "name, dataset, problem",
    [
        ("detr_features_22cls.hdf5", {"shape": (8_000_000, 264), "dtype": "f4"}, "has shape \\(8000000, 264\\)"),
        ("detr_features_22cls.hdf5", {"link": h5py.ExternalLink("/tmp/elsewhere.hdf5", "/x")}, "external link"),
        (
            "resnet18_featuremap.hdf5",
            {
                "shape": (512, 7, 7),
                "dtype": "f4",
                "maxshape": (None, 7, 7),
                "chunks": (100_000, 7, 7),
                "compression": "gzip",
            },
            "chunks \\(100000, 7, 7\\) larger than its shape",
        ),
        ("resnet18_featuremap.hdf5", {"shape": (512, 7, 7), "dtype": "f4", "external": True}, "external storage"),
    ],
)
def test_hdf5_entries_beyond_the_format_are_refused_before_reading(folder, tmp_path, name, dataset, problem):
    """Oversized detection tables, chunks that inflate, data kept in other files: refused by shape and
    layout, nothing read; the first state is checked when the scene loads, the others when first read."""
    if dataset.pop("external", False):
        dataset["external"] = [(str(tmp_path / "raw.bin"), 0, 512 * 49 * 4)]
    key = _key(0.5, 135, 30)
    _replace(folder, name, key, **dataset)
    scene = load_offline_scene(folder)
    read = scene.detection if name.startswith("detr") else scene.image_features
    with pytest.raises(OfflineDataError, match=f"{SCENE}: {name} .*state '{key}' {problem}"):
        read(_state(scene, 0.5, 135, 30))
    read(0)  # the other states read as before
    del scene, read
    gc.collect()  # closes the scene's file handles
    first = next(iter(json.loads((folder / "graph.json").read_text())["nodes"]))["id"]
    _replace(folder, name, first, **dataset)
    with pytest.raises(OfflineDataError, match=f"{SCENE}: {name} .*state '{first}' {problem}"):
        load_offline_scene(folder)


def test_only_regular_files_inside_the_scene_folder_are_opened(folder, tmp_path):
    outside = tmp_path / "elsewhere.json"
    outside.write_text((folder / "graph.json").read_text())
    (folder / "graph.json").unlink()
    (folder / "graph.json").symlink_to(outside)
    with pytest.raises(OfflineDataError, match=f"{SCENE}: graph.json .*links outside the scene folder"):
        load_offline_scene(folder)
    (folder / "graph.json").unlink()
    os.mkfifo(folder / "graph.json")  # reading it would block for ever
    with pytest.raises(OfflineDataError, match=f"{SCENE}: graph.json .*not a regular file"):
        load_offline_scene(folder)
