"""The embedded simulator: splits, scene purity, plausible rooms, perception, shortest paths."""

import hashlib
import subprocess
import sys

import numpy as np
import pytest
from helpers import NO_NOISE, state_at

from iomnav_sb3.constants import CATEGORY_INDEX, DONE, LOOK_DOWN, MOVE_AHEAD
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.metrics import LONG_EPISODE, summarize
from iomnav_sb3.envs.scene_graph import shortest_paths
from iomnav_sb3.envs.scenes import parse_scene, split_scenes
from iomnav_sb3.envs.simulator import SimulatorConfig, compile_layout, load_scene
from iomnav_sb3.envs.simulator.geometry import LOW
from iomnav_sb3.envs.simulator.layout import Furniture, Layout, Rect, generate_layout
from iomnav_sb3.envs.simulator.perception import IMAGE_CHANNELS

sys.path.insert(0, "benchmarks")
from task_difficulty import random_rollouts  # noqa: E402


def test_ithor_splits():
    train, val, test = (split_scenes(s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (80, 20, 20)
    assert not set(train) & set(test) and not set(val) & set(test) and not set(train) & set(val)
    assert {parse_scene(n).index for n in val} == {21, 23, 25, 27, 29}
    assert {parse_scene(n).index for n in test} == {22, 24, 26, 28, 30}
    assert "FloorPlan20" in train and "FloorPlan430" in test and "FloorPlan229" in val
    assert split_scenes("train", room_types=("bathroom",)) == [f"FloorPlan{400 + i}" for i in range(1, 21)]
    assert ObjectNavEnv().scene_names == train  # the default never draws test scenes


def test_robothor_splits():
    train, test = split_scenes("train", "robothor"), split_scenes("test", "robothor")
    assert len(train) == 60 and len(test) == 15 and not set(train) & set(test)
    assert train[0] == "FloorPlan_Train1_1" and test[-1] == "FloorPlan_Val3_5"
    for bad in ("FloorPlan_Train13_1", "FloorPlan_Val1_6", "FloorPlan0", "FloorPlan231", "Kitchen1"):
        with pytest.raises(ValueError, match="Unknown scene"):
            parse_scene(bad)


def _digest(name: str) -> str:
    scene = load_scene(name)
    parts = [scene.next_state, scene.image, scene.detections, scene.visible]
    return hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in parts)).hexdigest()


def test_a_scene_is_a_pure_function_of_its_name():
    digest = _digest("FloorPlan_Val2_3")
    load_scene.cache_clear()
    assert _digest("FloorPlan_Val2_3") == digest
    code = "import sys; sys.path.insert(0, 'tests'); from test_simulator import _digest; print(_digest('FloorPlan_Val2_3'))"
    other = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONHASHSEED": "123", "PATH": ""},
    )
    assert other.returncode == 0, other.stderr
    assert other.stdout.strip() == digest
    assert _digest("FloorPlan_Val2_4") != digest


@pytest.mark.parametrize(
    "room, number, must_have",
    [
        ("kitchen", 1, {"Fridge", "StoveBurner", "Sink"}),
        ("living_room", 201, {"Television"}),
        ("bedroom", 301, set()),
        ("bathroom", 401, {"Sink"}),
    ],
)
def test_rooms_hold_what_their_type_holds(room, number, must_have):
    for index in range(20):
        layout = generate_layout(f"FloorPlan{number + index}")
        assert layout.room_type == room
        categories = {item.category for item in layout.items}
        kinds = {piece.kind for piece in layout.furniture}
        assert must_have <= categories and "LightSwitch" in categories
        if room == "bathroom":
            assert "Bathtub" in kinds
        if room == "bedroom":
            assert "Bed" in kinds
        for a in range(len(layout.furniture)):
            for b in range(a + 1, len(layout.furniture)):
                assert not layout.furniture[a].rect.overlaps(layout.furniture[b].rect)


def test_motion_follows_thor_conventions():
    scene = load_scene("FloorPlan401")
    for state in range(0, scene.num_states, 7):
        x, z, yaw, horizon = scene.poses[state]
        nxt = scene.poses[scene.transition(state, MOVE_AHEAD)]
        if not np.array_equal(nxt, scene.poses[state]):
            dx, dz = nxt[0] - x, nxt[1] - z
            assert (np.sign(dx), np.sign(dz)) == (
                np.sign(round(np.sin(np.radians(yaw)), 6)),
                np.sign(round(np.cos(np.radians(yaw)), 6)),
            )
            assert abs(dx) in (0.0, 0.25) and abs(dz) in (0.0, 0.25)
        assert scene.poses[scene.transition(state, 2)][2] == (yaw + 45) % 360  # RotateRight adds 45
        assert scene.poses[scene.transition(state, 1)][2] == (yaw - 45) % 360
        assert scene.poses[scene.transition(state, LOOK_DOWN)][3] == 30.0  # from 0 or, failing, at 30
        assert scene.poses[scene.transition(state, 4)][3] == 0.0


def test_low_furniture_is_out_of_view_straight_ahead_until_looking_down():
    layout = Layout("LowTable", "living_room", 1.0, 3.0)
    layout.furniture.append(Furniture("CoffeeTable", Rect(0.0, 1.3, 1.0, 1.9), 0.45))
    scene = compile_layout(layout, NO_NOISE)
    state = state_at(scene, 0.5, 0.75, 0, 0)
    assert scene.transition(state, MOVE_AHEAD) != state
    blocked = state_at(scene, 0.5, 1.0, 0, 0)
    assert scene.transition(blocked, MOVE_AHEAD) == blocked  # the table blocks motion ...
    rays = scene.image_features(blocked).reshape(IMAGE_CHANNELS, -1)
    assert rays[LOW].sum() == 0  # ... but is not in the image looking straight ahead ...
    down = scene.image_features(scene.transition(blocked, LOOK_DOWN)).reshape(IMAGE_CHANNELS, -1)
    assert down[LOW].sum() > 0  # ... and appears after LookDown
    far = scene.image_features(state_at(scene, 0.5, 0.25, 0, 0)).reshape(IMAGE_CHANNELS, -1)
    assert far[LOW].sum() > 0  # from farther away it is in view straight ahead


def test_detector_rates_are_configurable_and_fixed_per_state():
    clean = load_scene("FloorPlan402", SimulatorConfig(miss_rate=0.0, false_positive_rate=0.0))
    noisy = load_scene("FloorPlan402", SimulatorConfig(miss_rate=0.5, false_positive_rate=0.2))
    detected = lambda s: s.detections[..., 4] > 0  # noqa: E731
    present = clean.categories_present()
    kept = noisy.detections[..., 4] == clean.detections[..., 4]
    assert kept[detected(clean)].mean() == pytest.approx(0.5, abs=0.15)  # misses at about miss_rate
    absent = np.setdiff1d(np.arange(22), present)
    assert detected(clean)[:, absent].sum() == 0 and detected(noisy)[:, absent].mean() == pytest.approx(0.2, abs=0.03)
    assert np.array_equal(clean.visible, noisy.visible)  # visibility is ground truth, not the detector


def test_shortest_paths_on_a_hand_made_graph():
    # 0 -> 1 -> 2 (target visible at 2), 3 isolated; action 0 moves forward, others stay.
    next_state = np.array([[1, 0, 0, 0, 0], [2, 1, 1, 1, 1], [2, 2, 2, 2, 2], [3, 3, 3, 3, 3]])
    visible = np.array([[False], [False], [True], [False]])
    length, action = shortest_paths(next_state, visible)
    assert length[:, 0].tolist() == [3, 2, 1, 0] and action[:, 0].tolist() == [0, 0, DONE, -1]


def _breadth_first_lengths(next_state: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Path lengths one category at a time, by a plain queue over the reversed graph."""
    predecessors = [[] for _ in next_state]
    for state, successors in enumerate(next_state):
        for successor in successors:
            predecessors[successor].append(state)
    lengths = np.zeros(visible.shape, np.int32)
    for category in range(visible.shape[1]):
        queue = list(np.flatnonzero(visible[:, category]))
        lengths[queue, category] = 1
        for state in queue:  # grows while it is walked
            for predecessor in predecessors[state]:
                if lengths[predecessor, category] == 0:
                    lengths[predecessor, category] = lengths[state, category] + 1
                    queue.append(predecessor)
    return lengths


@pytest.mark.parametrize("categories", [1, 22, 64])
def test_shortest_paths_equal_a_breadth_first_search_per_category(categories):
    rng = np.random.default_rng(categories)
    next_state = rng.integers(0, 300, size=(300, 5))
    blocked = rng.random((300, 5)) < 0.5
    next_state[blocked] = np.nonzero(blocked)[0]  # a failed action stays
    visible = rng.random((300, categories)) < 0.02
    length, action = shortest_paths(next_state, visible)
    np.testing.assert_array_equal(length, _breadth_first_lengths(next_state, visible))
    for state, category in zip(*np.nonzero(length > 1)):  # the first action that gets one step closer
        steps = [length[next_state[state, a], category] == length[state, category] - 1 for a in range(5)]
        assert action[state, category] == steps.index(True)
    assert (action[length == 0] == -1).all() and (action[visible] == DONE).all()


def test_shortest_paths_refuse_more_categories_than_bits():
    with pytest.raises(ValueError, match="at most 64 categories"):
        shortest_paths(np.zeros((2, 5), np.int64), np.zeros((2, 65), bool))


def _oracle_rollouts(env, episodes):
    results = []
    for episode in range(episodes):
        env.reset(seed=episode)
        while True:
            _, _, terminated, truncated, info = env.step(env.optimal_action())
            if terminated or truncated:
                results.append(info["episode_metrics"])
                break
    return results


def test_oracle_reaches_sr_and_spl_one_on_test_episodes():
    summary = summarize(_oracle_rollouts(ObjectNavEnv(split="test"), 60))
    assert summary["sr"] == 1.0 and summary["spl"] == 1.0
    summary = summarize(
        _oracle_rollouts(ObjectNavEnv(dataset="robothor", split="test", scenes=["FloorPlan_Val1_1"]), 10)
    )
    assert summary["sr"] == 1.0 and summary["spl"] == 1.0


def test_task_is_as_hard_as_ai2thor_for_a_random_policy():
    episodes = random_rollouts(ObjectNavEnv(split="test"), 300, seed=0)
    assert summarize(episodes)["sr"] < 0.10
    assert np.mean([e["optimal_length"] >= LONG_EPISODE for e in episodes]) >= 0.40


def test_every_category_appears_in_some_training_scene():
    seen = set()
    for name in split_scenes("train"):
        seen |= {item.category for item in generate_layout(name).items}
    assert seen == set(CATEGORY_INDEX)


def test_compiled_scenes_are_cached_on_disk(tmp_path, monkeypatch):
    from iomnav_sb3.envs.simulator import build, cache

    monkeypatch.setenv(cache.CACHE_ENV_VAR, str(tmp_path))
    load_scene.cache_clear()
    compiled = load_scene("FloorPlan405")
    files = list(tmp_path.glob("*/FloorPlan405.npz"))
    assert len(files) == 1
    load_scene.cache_clear()

    def no_compile(*args):
        raise AssertionError("compiled again instead of reading the cache")

    monkeypatch.setattr(build, "compile_tables", no_compile)
    cached = load_scene("FloorPlan405")
    assert np.array_equal(cached.detections, compiled.detections) and np.array_equal(
        cached.optimal_length, compiled.optimal_length
    )
    with np.load(files[0]) as data:  # NaN images under a checksum its writer recomputed
        tables = {key: data[key] for key in cache.TABLES}
    tables["image"][0, 0] = np.nan
    cache.write_tables("FloorPlan405", SimulatorConfig(), tables)
    load_scene.cache_clear()
    with pytest.warns(RuntimeWarning, match=r"\['image'\] tables hold NaN"):
        with pytest.raises(AssertionError, match="compiled again"):
            load_scene("FloorPlan405")
    files[0].write_bytes(b"damaged")
    monkeypatch.undo()
    monkeypatch.setenv(cache.CACHE_ENV_VAR, str(tmp_path))
    load_scene.cache_clear()
    assert np.array_equal(load_scene("FloorPlan405").visible, compiled.visible)  # recompiled and rewritten
    assert files[0].stat().st_size > 1000
    load_scene.cache_clear()
