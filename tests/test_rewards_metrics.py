"""Every reward term, the metric formulas and their values in the env's episode metrics."""

import numpy as np
import pytest
from helpers import corridor_env, state_at

from iomnav_sb3.constants import DONE, MOVE_AHEAD, ROTATE_RIGHT
from iomnav_sb3.envs.metrics import sae, spl, summarize
from iomnav_sb3.envs.rewards import (
    StepOutcome,
    iom_repeat_done2_reward,
    iom_repeat_done_reward,
    iom_repeat_reward,
    iom_reward,
    sparse_reward,
)

QUIET = dict(moved=False, collided=False, success=False, target_found=False, approached=False, escaped_obstacle=False)


@pytest.mark.parametrize(
    "changes, expected",
    [
        ({}, -0.01),  # 1. every step
        (dict(moved=True), 0.0),  # 2. move forward while the target is not found
        (dict(moved=True, target_found=True), -0.01),  # ... no exploration bonus once found
        (dict(target_found=True, approached=True), 0.0),  # 3. approach the found target
        (dict(approached=True), -0.01),  # ... no approach bonus before it is found
        (dict(collided=True), -0.02),  # 4. collision
        (dict(moved=True, escaped_obstacle=True), 0.02),  # 5. get past a known obstacle (+ exploration)
        (dict(success=True), 4.99),  # 6. success
    ],
)
def test_each_iom_reward_term(changes, expected):
    assert iom_reward(StepOutcome(**{**QUIET, **changes})) == pytest.approx(expected)


def test_sparse_reward_ignores_shaping_terms():
    shaped = StepOutcome(
        moved=True, collided=False, success=False, target_found=True, approached=True, escaped_obstacle=True
    )
    assert sparse_reward(shaped) == pytest.approx(-0.01)
    assert sparse_reward(StepOutcome(**{**QUIET, "success": True})) == pytest.approx(4.99)


def test_a_repeated_collision_costs_more_only_in_the_repeat_reward():
    first, again = (StepOutcome(**{**QUIET, "collided": True, "repeated_collision": r}) for r in (False, True))
    assert iom_repeat_reward(first) == pytest.approx(iom_reward(first)) == pytest.approx(-0.02)
    assert iom_repeat_reward(again) == pytest.approx(-0.12) and iom_reward(again) == pytest.approx(-0.02)


def test_only_a_done_without_success_costs_more_in_the_done_reward():
    def outcome(**changes: bool) -> StepOutcome:
        return StepOutcome(**{**QUIET, **changes})

    for reward, wrong_done in ((iom_repeat_done_reward, -1.01), (iom_repeat_done2_reward, -2.01)):
        for same in (outcome(moved=True), outcome(collided=True, repeated_collision=True), outcome(success=True)):
            assert reward(same) == pytest.approx(iom_repeat_reward(same))
        assert reward(outcome(stopped=True, success=True)) == pytest.approx(4.99)
        assert reward(outcome(stopped=True)) == pytest.approx(wrong_done)


def test_env_charges_a_wrong_done_in_the_done_reward_only():
    for reward, expected in (("iom_repeat_done", -1.01), ("iom_repeat_done2", -2.01), ("iom_repeat", -0.01)):
        env = corridor_env(confidence_threshold=0.99, reward=reward)
        env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 180), "target": "Sink"})
        _, given, terminated, _, info = env.step(DONE)
        assert terminated and not info["is_success"] and given == pytest.approx(expected)


def test_env_rewards_a_bump_into_a_known_obstacle_as_a_repeat():
    env = corridor_env(confidence_threshold=0.99, reward="iom_repeat")
    env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 180), "target": "Sink"})
    rewards = [env.step(action)[1] for action in [MOVE_AHEAD, MOVE_AHEAD, ROTATE_RIGHT, MOVE_AHEAD]]
    assert rewards[:3] == pytest.approx([-0.02, -0.12, -0.01])  # the second bump: the IOM holds it
    assert env.repeat_collisions == 1


def test_env_rewards_collision_escape_and_exploration():
    env = corridor_env(confidence_threshold=0.99)  # the target never enters memory: never "found"
    env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 180), "target": "Sink"})
    rewards = [env.step(action)[1] for action in [MOVE_AHEAD] + [ROTATE_RIGHT] * 4 + [MOVE_AHEAD, MOVE_AHEAD]]
    assert rewards == pytest.approx([-0.02, -0.01, -0.01, -0.01, -0.01, 0.02, 0.0])


@pytest.mark.parametrize("reward, expected", [("iom", [0.0, 0.0, 0.0]), ("sparse", [-0.01, -0.01, -0.01])])
def test_env_rewards_approach_and_success(reward, expected):
    env = corridor_env(reward=reward)
    obs, _ = env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 0), "target": "Sink"})
    assert obs["target_mask"][0] == 1.0  # seen from the start: "found"
    rewards = [env.step(MOVE_AHEAD)[1] for _ in range(3)]
    assert rewards == pytest.approx(expected)
    assert env.scene.is_visible(env.state, env.target)
    _, reward_done, terminated, _, info = env.step(DONE)
    assert terminated and info["is_success"] and reward_done == pytest.approx(4.99)
    metrics = info["episode_metrics"]
    assert metrics["path_length"] == 4 and metrics["move_aheads"] == 3 and metrics["collisions"] == 0
    assert metrics["optimal_length"] == env.optimal_length
    assert metrics["spl"] == pytest.approx(env.optimal_length / 4) and metrics["sae"] == pytest.approx(3 / 4)


def test_metric_formulas_by_hand():
    assert spl(True, 5, 10) == 0.5 and spl(True, 5, 4) == 1.0 and spl(False, 5, 5) == 0.0
    assert sae(True, 3, 12) == 0.25 and sae(False, 3, 12) == 0.0 and sae(True, 0, 0) == 0.0
    episodes = [
        dict(success=True, spl=0.5, sae=0.25, optimal_length=6, collisions=2),
        dict(success=False, spl=0.0, sae=0.0, optimal_length=3, collisions=4),
        dict(success=True, spl=1.0, sae=0.5, optimal_length=2, collisions=0),
    ]
    summary = summarize(episodes)
    assert (
        summary["sr"] == pytest.approx(2 / 3)
        and summary["spl"] == pytest.approx(0.5)
        and summary["sae"] == pytest.approx(0.25)
    )
    assert summary["sr_long"] == 1.0 and summary["spl_long"] == 0.5 and summary["episodes_long"] == 1
    assert summary["collisions"] == pytest.approx(2.0)
    assert np.isnan(summarize([])["sr"])


def test_a_done_one_action_early_is_counted_as_such():
    env = corridor_env()
    env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 180), "target": "Sink"})
    while env.scene.optimal_length_from(env.state, env.target) > 2:  # the shortest path up to its last motion
        env.step(env.optimal_action())
    _, _, terminated, _, info = env.step(DONE)
    early = info["episode_metrics"]
    assert terminated and early["ending"] == "wrong_done" and early["actions_short"] == 1
    env.reset(seed=0, options={"start_state": state_at(env.scene, 0.25, 0.25, 180), "target": "Sink"})
    for _ in range(env.optimal_length):
        info = env.step(env.optimal_action())[4]
    assert info["episode_metrics"]["success"] and info["episode_metrics"]["actions_short"] == 0
    summary = summarize([early, info["episode_metrics"]])
    assert summary["ending_wrong_done"] == 0.5 and summary["wrong_done_one_action_short"] == 0.5
