"""The IOM and target-memory update rules (docs/method.md), on the memories and through the env."""

import numpy as np
import pytest
from helpers import corridor_env, state_at

from iomnav_sb3.constants import DONE, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT
from iomnav_sb3.envs.memories import IMPASSABLE, PASSABLE, ImplicitObstacleMap, TargetMemory


def test_blocked_move_marks_current_heading_impassable():
    iom = ImplicitObstacleMap(rows=4)
    iom.reset(0.0, 0.0)
    iom.record_move(0.0, 0.0, heading=2, new_x=0.0, new_z=0.0, moved=False)
    assert iom.codes(0.0, 0.0).tolist() == [0, 0, IMPASSABLE, 0, 0, 0, 0, 0]
    assert len(iom) == 1 and iom.has_impassable(0.0, 0.0)


def test_successful_move_marks_heading_of_position_left_passable_and_adds_row():
    iom = ImplicitObstacleMap(rows=4)
    iom.reset(0.0, 0.0)
    iom.record_move(0.0, 0.0, heading=1, new_x=0.25, new_z=0.25, moved=True)
    assert iom.codes(0.0, 0.0)[1] == PASSABLE
    assert iom.codes(0.25, 0.25).tolist() == [0] * 8
    assert iom.table[1, 8:].tolist() == [0.25, 0.25]
    assert len(iom) == 2


def test_revisited_position_updates_its_row():
    iom = ImplicitObstacleMap(rows=4)
    iom.reset(0.0, 0.0)
    iom.record_move(0.0, 0.0, 0, 0.0, 0.25, moved=True)
    iom.record_move(0.0, 0.25, 4, 0.0, 0.0, moved=True)  # back to the start
    iom.record_move(0.0, 0.0, 2, 0.0, 0.0, moved=False)
    assert len(iom) == 2
    assert iom.codes(0.0, 0.0).tolist() == [PASSABLE, 0, IMPASSABLE, 0, 0, 0, 0, 0]
    assert iom.codes(0.0, 0.25)[4] == PASSABLE


@pytest.mark.parametrize(
    "retention, kept",
    [
        ("recent", [(0.5, 0.0), (0.75, 0.0), (0.0, 0.25)]),  # the oldest row (0, 0) goes
        ("nearest", [(0.0, 0.0), (0.5, 0.0), (0.0, 0.25)]),  # the row farthest from (0, 0.25) goes
    ],
)
def test_full_map_retention(retention, kept):
    iom = ImplicitObstacleMap(rows=3, retention=retention)
    iom.reset(0.0, 0.0)
    iom.visit(0.5, 0.0)
    iom.visit(0.75, 0.0)
    iom.visit(0.0, 0.25)  # a fourth position: one row must go
    rows = [tuple(row[8:].tolist()) for row in iom.table[: len(iom)]]
    assert len(iom) == 3
    assert sorted(rows) == sorted(kept)


def _entry(confidence: float, x: float = 0.0) -> np.ndarray:
    return np.array([0.1, 0.1, 0.2, 0.2, confidence, x, 0.0, 0.0, 0.0], dtype=np.float32)


def test_target_memory_keeps_only_confident_detections():
    memory = TargetMemory(size=3, threshold=0.4)
    assert not memory.add(_entry(0.4))
    assert memory.add(_entry(0.41))
    assert len(memory) == 1 and memory.mask.tolist() == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("eviction, kept_x", [("fifo", [1.0, 2.0, 0.5]), ("farthest", [0.0, 1.0, 0.5])])
def test_full_target_memory_eviction(eviction, kept_x):
    memory = TargetMemory(size=3, eviction=eviction)
    for x in (0.0, 1.0, 2.0, 0.5):
        memory.add(_entry(0.9, x))
    assert memory.table[:, 5].tolist() == kept_x
    assert memory.mask.tolist() == [1.0, 1.0, 1.0]


def test_farthest_eviction_compares_yaw_on_the_circle():
    memory = TargetMemory(size=2, eviction="farthest")
    yaws = np.radians([315.0, 90.0, 0.0])  # from 0 degrees: 315 is 45 away, 90 is 90 away
    for yaw in yaws:
        entry = _entry(0.9)
        entry[7] = yaw
        memory.add(entry)
    np.testing.assert_allclose(memory.table[:, 7], yaws[[0, 2]], rtol=1e-6)


@pytest.mark.parametrize("kwargs", [dict(rows=0), dict(rows=2.5), dict(retention="oldest")])
def test_iom_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError):
        ImplicitObstacleMap(**kwargs)


def test_env_records_wall_ahead_and_revisits_in_a_corridor():
    env = corridor_env()
    scene = env.scene
    start = state_at(scene, 0.25, 0.5, 0)
    obs, _ = env.reset(seed=0, options={"start_state": start, "target": "Sink"})
    assert obs["iom"][0].tolist() == [0.0] * 10
    env.step(ROTATE_RIGHT)  # heading 1: a diagonal into the side wall
    obs, _, _, _, info = env.step(MOVE_AHEAD)
    assert info["collided"] and obs["iom"][0, 1] == IMPASSABLE
    env.step(ROTATE_LEFT)
    obs, _, _, _, info = env.step(MOVE_AHEAD)  # heading 0: along the corridor
    assert not info["collided"]
    assert obs["iom"][0, 0] == PASSABLE and obs["iom"][1].tolist() == [0.0] * 8 + [0.0, 0.25]
    env.step(ROTATE_RIGHT), env.step(ROTATE_RIGHT), env.step(ROTATE_RIGHT), env.step(ROTATE_RIGHT)
    obs, _, _, _, _ = env.step(MOVE_AHEAD)  # heading 4: back to the start cell
    assert np.count_nonzero(np.abs(obs["iom"]).sum(axis=1)) == 2  # no new row for a revisited cell
    assert obs["iom"][1, 4] == PASSABLE
    assert obs["pose"][:2].tolist() == [0.0, 0.0]


def test_env_target_memory_fills_when_target_is_detected():
    env = corridor_env()
    far = state_at(env.scene, 0.25, 0.25, 0)
    obs, _ = env.reset(seed=0, options={"start_state": far, "target": "Sink"})
    detections = [obs["objects"][18, 4]]
    for _ in range(3):
        obs, _, _, _, _ = env.step(MOVE_AHEAD)
        detections.append(obs["objects"][18, 4])
    confident = [c > 0.4 for c in detections]
    assert int(obs["target_mask"].sum()) == sum(confident) > 0
    filled = obs["target_memory"][obs["target_mask"] == 1]
    assert np.all(filled[:, 4] > 0.4) and np.all(filled[:, 7] == 0.0)  # yaw 0 at every detection
    _, _, terminated, _, info = env.step(DONE)
    assert terminated and info["is_success"] is True
