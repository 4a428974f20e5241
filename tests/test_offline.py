"""Offline AI2-THOR data backend: export procedural scenes, read them back, and compare with the embedded backend."""

from __future__ import annotations

import json
import pickle
import shutil

import gymnasium as gym
import h5py
import numpy as np
import pytest
from helpers import assert_cell_keys_follow_the_pose, check_env_allowing_2d_keys

import iomnav_sb3  # noqa: F401  (registers the environments)
from iomnav_sb3.constants import LOOK_DOWN, LOOK_UP, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT
from iomnav_sb3.envs.offline import OfflineDataError, export_scene, load_offline_scene, make_offline_loader
from iomnav_sb3.envs.offline.export import main as export_main
from iomnav_sb3.envs.offline.format import (
    DETR_FILE,
    GRAPH_FILE,
    RESNET_FILE,
    VISIBLE_MAP_FILE,
    graph_from_json,
    next_pose,
    parse_object_id,
    state_key,
)
from iomnav_sb3.envs.simulator import load_scene

SCENE = "FloorPlan405"  # the smallest bathroom (640 states)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("offline")
    export_scene(SCENE, out)
    return out


@pytest.fixture()
def scene_copy(data_dir, tmp_path):
    """A private copy of the exported folder, for tests that damage it."""
    return shutil.copytree(data_dir / SCENE, tmp_path / SCENE)


def test_next_pose_follows_the_motion_conventions():
    assert next_pose((0.0, 0.0, 0, 0), MOVE_AHEAD) == (0.0, 0.25, 0, 0)  # yaw 0 faces +z
    assert next_pose((0.0, 0.0, 90, 0), MOVE_AHEAD) == (0.25, 0.0, 90, 0)  # yaw 90 faces +x
    assert next_pose((0.0, 0.0, 45, 0), MOVE_AHEAD) == (0.25, 0.25, 45, 0)  # diagonal: both change
    assert next_pose((0.0, 0.0, 0, 0), ROTATE_RIGHT)[2] == 45
    assert next_pose((0.0, 0.0, 0, 0), ROTATE_LEFT)[2] == 315
    assert next_pose((0.0, 0.0, 0, 0), LOOK_DOWN)[3] == 30
    assert next_pose((0.0, 0.0, 0, 30), LOOK_UP)[3] == 0
    assert state_key(-0.001, 1.25, 360, 30) == "0.00|1.25|0|30"
    assert parse_object_id("Sink|+01.25|+00.90|-00.50")[0] == "Sink"
    with pytest.raises(ValueError, match="Type\\|x\\|y\\|z"):
        parse_object_id("Sink|1.0")


def test_exported_tables_match_the_procedural_scene(data_dir):
    procedural, offline = load_scene(SCENE), load_offline_scene(data_dir / SCENE)
    assert offline.name == SCENE and offline.room_type == procedural.room_type
    np.testing.assert_allclose(offline.poses, procedural.poses)
    np.testing.assert_array_equal(offline.next_state, procedural.next_state)
    np.testing.assert_array_equal(offline.visible, procedural.visible)
    np.testing.assert_array_equal(offline.optimal_length, procedural.optimal_length)
    np.testing.assert_array_equal(offline.optimal_action, procedural.optimal_action)
    detections = np.stack([offline.detection(state) for state in range(offline.num_states)])
    np.testing.assert_allclose(detections, procedural.detections, atol=1e-6)
    finite = np.isfinite(procedural.target_distance)
    np.testing.assert_array_equal(np.isfinite(offline.target_distance), finite)
    np.testing.assert_allclose(offline.target_distance[finite], procedural.target_distance[finite], atol=0.01)
    width = procedural.image_shape[0]
    for state in (0, 17, procedural.num_states - 1):  # pooled map = the features, zero-padded to 512
        image = offline.image_features(state)
        assert image.shape == (512,)
        np.testing.assert_allclose(image[:width], procedural.image_features(state), atol=1e-6)
        assert not image[width:].any()


def test_full_map_mode_is_the_flattened_resnet_map(data_dir):
    scene = load_offline_scene(data_dir / SCENE, image="map")
    assert scene.image_shape == (25088,)
    feature_map = scene.image_features(5).reshape(512, 7, 7)
    np.testing.assert_allclose(
        feature_map.mean(axis=(1, 2)), load_offline_scene(data_dir / SCENE).image_features(5), atol=1e-6
    )


def _rollout(env, seed, actions):
    """Per step: everything but the image (embedded: 96 values; offline: those, zero-padded to 512)."""
    observation, info = env.reset(seed=seed)
    trace = [
        {
            "state": env.unwrapped.state,
            "target": info["target"],
            "optimal": env.unwrapped.optimal_length,
            **{k: v for k, v in observation.items() if k != "image"},
        }
    ]
    for action in actions:
        observation, reward, terminated, truncated, info = env.step(int(action))
        trace.append(
            {
                "state": env.unwrapped.state,
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                **info.get("episode_metrics", {}),
                "success": info["is_success"],
                "collided": info["collided"],
                **{k: v for k, v in observation.items() if k != "image"},
            }
        )
        if terminated or truncated:
            break
    return trace


def test_both_backends_play_the_same_episodes(data_dir):
    embedded = gym.make("ObjectNav-IOM-v0", scenes=[SCENE])
    offline = gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="offline", data_dir=str(data_dir))
    rng = np.random.default_rng(0)
    for seed in range(8):
        actions = rng.choice(6, size=60, p=[0.4, 0.15, 0.15, 0.1, 0.1, 0.1])
        left, right = _rollout(embedded, seed, actions), _rollout(offline, seed, actions)
        assert len(left) == len(right)
        for step_left, step_right in zip(left, right):
            assert step_left.keys() == step_right.keys()
            for key, value in step_left.items():
                if isinstance(value, (np.ndarray, float)):
                    np.testing.assert_allclose(step_right[key], value, atol=1e-5, err_msg=key)
                else:
                    assert step_right[key] == value, key
    for env in (embedded, offline):  # the oracle succeeds on both, in the optimal number of steps
        env.reset(seed=3)
        length, done = env.unwrapped.optimal_length, False
        while not done:
            _, _, terminated, truncated, info = env.step(env.unwrapped.optimal_action())
            done = terminated or truncated
        assert info["is_success"] and info["episode_metrics"]["path_length"] == length


def test_offline_env_gives_the_heading_and_current_row(data_dir):
    env = gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="offline", data_dir=str(data_dir))
    assert_cell_keys_follow_the_pose(env, steps=150)


def test_scenes_are_loaded_once_per_process_and_the_env_pickles(data_dir):
    loader = make_offline_loader(data_dir)
    assert loader(SCENE) is loader(SCENE)
    env = gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="offline", data_dir=str(data_dir)).unwrapped
    copy = pickle.loads(pickle.dumps(env))
    observation, _ = copy.reset(seed=0)
    np.testing.assert_array_equal(observation["image"], env.reset(seed=0)[0]["image"])


def test_only_procedural_scenes_export_by_name_or_graph(data_dir, tmp_path):
    with pytest.raises(ValueError, match="no procedural layout.*write_offline_scene"):
        export_scene(load_offline_scene(data_dir / SCENE), tmp_path)
    with pytest.raises(ValueError, match="Unknown scene"):
        export_scene("Kitchen7", tmp_path)


def test_export_command_writes_the_format(tmp_path, capsys):
    assert export_main(["--scenes", "FloorPlan403", "--out", str(tmp_path)]) == 0
    assert "FloorPlan403" in capsys.readouterr().out
    graph = graph_from_json(json.loads((tmp_path / "FloorPlan403" / GRAPH_FILE).read_text()))
    assert graph.is_directed() and graph.number_of_nodes() == load_scene("FloorPlan403").num_states
    with (
        h5py.File(tmp_path / "FloorPlan403" / RESNET_FILE) as resnet,
        h5py.File(tmp_path / "FloorPlan403" / DETR_FILE) as detr,
    ):
        key = next(iter(graph.nodes))
        assert resnet[key].shape == (512, 7, 7) and detr[key].shape == (100, 264)


# ---------------------------------------------------------------------------------------- bad input
def test_missing_data_dir_and_options_are_reported(tmp_path):
    with pytest.raises(ValueError, match="needs data_dir"):
        gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="offline")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_offline_loader(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="Unknown image mode"):
        make_offline_loader(tmp_path, image="huge")
    with pytest.raises(OfflineDataError, match=f"{SCENE}.*no such scene folder"):
        load_offline_scene(tmp_path / SCENE)


def test_missing_file_names_scene_and_file(scene_copy):
    (scene_copy / RESNET_FILE).unlink()
    with pytest.raises(OfflineDataError, match=f"Offline scene {SCENE}: {RESNET_FILE}.*missing"):
        load_offline_scene(scene_copy)


def test_wrong_key_format_is_reported(scene_copy):
    data = json.loads((scene_copy / GRAPH_FILE).read_text())
    data["nodes"][0]["id"] = "0.25,0.00,0,30"
    (scene_copy / GRAPH_FILE).write_text(json.dumps(data))
    with pytest.raises(OfflineDataError, match=f"{SCENE}: {GRAPH_FILE}.*'0.25,0.00,0,30' is not of the form"):
        load_offline_scene(scene_copy)


def test_graph_state_missing_from_features_is_reported(scene_copy):
    key = json.loads((scene_copy / GRAPH_FILE).read_text())["nodes"][3]["id"]
    with h5py.File(scene_copy / RESNET_FILE, "a") as file:
        del file[key]
    with pytest.raises(OfflineDataError, match=f"{SCENE}: {RESNET_FILE}.*missing, e.g. '{key}'"):
        load_offline_scene(scene_copy)


def test_truncated_hdf5_is_reported(scene_copy):
    path = scene_copy / DETR_FILE
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(OfflineDataError, match=f"{SCENE}: {DETR_FILE}.*truncated"):
        load_offline_scene(scene_copy)


def test_broken_json_and_object_ids_are_reported(scene_copy):
    (scene_copy / VISIBLE_MAP_FILE).write_text(json.dumps({"Sink": []}))
    with pytest.raises(OfflineDataError, match=f"{VISIBLE_MAP_FILE}.*'Sink' is not of the form 'Type\\|x\\|y\\|z'"):
        load_offline_scene(scene_copy)
    (scene_copy / GRAPH_FILE).write_text("{not json")
    with pytest.raises(OfflineDataError, match=f"{GRAPH_FILE}.*not readable JSON"):
        load_offline_scene(scene_copy)


def test_older_metadata_file_gives_the_same_visibility(scene_copy):
    objects = json.loads((scene_copy / VISIBLE_MAP_FILE).read_text())
    keys = [node["id"] for node in json.loads((scene_copy / GRAPH_FILE).read_text())["nodes"]]
    metadata = {key: [{"objectId": o, "visible": key in set(states)} for o, states in objects.items()] for key in keys}
    (scene_copy / VISIBLE_MAP_FILE).unlink()
    (scene_copy / "metadata.json").write_text(json.dumps(metadata))
    np.testing.assert_array_equal(load_offline_scene(scene_copy).visible, load_scene(SCENE).visible)


def test_older_per_category_detection_file_gives_the_same_detections(scene_copy):
    procedural = load_scene(SCENE)
    keys = [node["id"] for node in json.loads((scene_copy / GRAPH_FILE).read_text())["nodes"]]
    with h5py.File(scene_copy / "det_feature_categories.hdf5", "w") as file:
        for state, key in enumerate(keys):  # 22 rows of 512 feature, score, label, bbox (pixels)
            rows = np.zeros((22, 518), dtype=np.float32)
            rows[:, 512], rows[:, 513] = procedural.detections[state, :, 4], np.arange(1, 23)  # 1-based labels
            rows[:, 514:518] = procedural.detections[state, :, :4] * 300
            file.create_dataset(key, data=rows)
    (scene_copy / DETR_FILE).unlink()
    scene = load_offline_scene(scene_copy)
    for state in (0, 100, 639):
        np.testing.assert_allclose(scene.detection(state), procedural.detections[state], atol=1e-6)


# ---------------------------------------------------------------------------------------- contracts
def test_offline_env_passes_sb3_and_gymnasium_checks(data_dir):
    env = gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="offline", data_dir=str(data_dir)).unwrapped
    check_env_allowing_2d_keys(env)
