"""The ObjectNav-IOM environment contract: spaces, checkers, determinism, vectorisation, errors."""

import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from helpers import assert_cell_keys_follow_the_pose, check_env_allowing_2d_keys, corridor_env
from stable_baselines3.common.vec_env import SubprocVecEnv

import iomnav_sb3
from iomnav_sb3.constants import ACTIONS, DONE, MOVE_AHEAD, NUM_CATEGORIES
from iomnav_sb3.envs import ObjectNavEnv

SMALL = dict(scenes=["FloorPlan401", "FloorPlan402"])
# Every env this package registers (as MiniGrid's tests walk its registry), each on its default split's first scene.
ENV_IDS = sorted(spec.id for spec in gym.registry.values() if str(spec.entry_point).startswith("iomnav_sb3"))


def first_scene(env_id: str) -> list[str]:
    return gym.make(env_id).unwrapped.scene_names[:1]


def test_the_registry_holds_the_package_envs():
    assert set(ENV_IDS) == set(iomnav_sb3.ENV_IDS)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("kwargs", [{}, dict(render_mode="rgb_array", reward="sparse")])
def test_passes_sb3_and_gymnasium_checkers(env_id, kwargs):
    check_env_allowing_2d_keys(gym.make(env_id, scenes=first_scene(env_id), **kwargs).unwrapped)


def test_registered_ids_make_with_defaults():
    for env_id in iomnav_sb3.ENV_IDS:
        env = gym.make(env_id)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert env.action_space.n == len(ACTIONS)
    assert gym.make("ObjectNav-IOM-v0", split="test", reward="sparse").unwrapped.reward_name == "sparse"


def test_make_with_module_prefix_without_importing_first():
    code = "import gymnasium as gym; env = gym.make('iomnav_sb3:ObjectNav-IOM-v0', scenes=['FloorPlan401']); print(env.reset(seed=0)[1]['scene'])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "FloorPlan401"


def test_observation_layout():
    env = ObjectNavEnv(**SMALL, iom_rows=5, memory_size=7)
    obs, info = env.reset(seed=1)
    assert obs["iom"].shape == (5, 10) and obs["target_memory"].shape == (7, 9) and obs["target_mask"].shape == (7,)
    assert obs["objects"].shape == (NUM_CATEGORIES, 6)
    assert obs["goal"].sum() == 1.0 and obs["goal"].argmax() == env.target
    assert np.array_equal(obs["objects"][:, 5], obs["goal"])  # the is-target column
    assert obs["pose"][:2].tolist() == [0.0, 0.0]  # positions are relative to the episode start
    assert info["target"] in iomnav_sb3.constants.TARGET_CATEGORIES


@pytest.mark.parametrize("retention", ["nearest", "recent"])
def test_heading_and_current_row_follow_the_pose(retention):
    assert_cell_keys_follow_the_pose(ObjectNavEnv(**SMALL, iom_rows=5, iom_retention=retention), steps=200)
    assert_cell_keys_follow_the_pose(corridor_env(iom_rows=3, iom_retention=retention), steps=60)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_registered_env_gives_the_heading_and_current_row(env_id):
    assert_cell_keys_follow_the_pose(gym.make(env_id, scenes=first_scene(env_id)), steps=60)


def _rollout(env, seed, steps=150):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        trace.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            trace.append(env.reset()[0])
    return trace


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_same_seed_same_rollout():
    first = _rollout(ObjectNavEnv(split="val"), seed=7)
    second = _rollout(ObjectNavEnv(split="val"), seed=7)
    assert all(_same(a, b) for a, b in zip(first, second))
    third = _rollout(ObjectNavEnv(split="val"), seed=8)
    assert not all(_same(a, b) for a, b in zip(first, third))


def test_observations_are_not_aliased_between_steps():
    env = ObjectNavEnv(**SMALL)
    obs, _ = env.reset(seed=0)
    before = {k: v.copy() for k, v in obs.items()}
    for _ in range(5):
        env.step(MOVE_AHEAD)
    assert _same(obs, before)


def test_pickling_round_trip_continues_identically():
    env = ObjectNavEnv(**SMALL)
    env.reset(seed=3)
    env.step(MOVE_AHEAD)
    clone = pickle.loads(pickle.dumps(env))
    for action in (2, 0, 0, 1, 3, 0):
        assert _same(env.step(action), clone.step(action))


def test_subproc_vec_env_and_async_vector_env():
    vec = SubprocVecEnv([lambda: ObjectNavEnv(**SMALL) for _ in range(2)])
    vec.seed(0)
    obs = vec.reset()
    obs, rewards, dones, infos = vec.step(np.array([MOVE_AHEAD, DONE]))
    assert obs["iom"].shape == (2, 14, 10) and dones[1] and "episode_metrics" in infos[1]
    vec.close()
    vector = gym.vector.AsyncVectorEnv([lambda: gym.make("ObjectNav-IOM-v0", **SMALL) for _ in range(2)])
    obs, _ = vector.reset(seed=0)
    obs, rewards, terminated, truncated, _ = vector.step(np.array([DONE, DONE]))
    assert obs["image"].shape[0] == 2 and terminated.all()
    vector.close()


def test_episode_limits_and_done():
    env = ObjectNavEnv(scenes=["FloorPlan401"], max_steps=3)
    env.reset(seed=0)
    results = [env.step(1) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True] and not any(r[2] for r in results)
    assert results[-1][4]["episode_metrics"]["path_length"] == 3
    living_room = ObjectNavEnv(scenes=["FloorPlan201"])
    living_room.reset(seed=0)
    assert living_room.max_episode_steps == 200
    env = ObjectNavEnv(scenes=["FloorPlan1"])
    env.reset(seed=0)
    assert env.max_episode_steps == 100
    _, _, terminated, truncated, info = env.step(DONE)
    assert terminated and not truncated and info["is_success"] is False  # starts never see the target


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(scenes=["FloorPlan31"]), "Unknown scene"),
        (dict(scenes="FloorPlan1"), "non-empty list"),
        (dict(split="holdout"), "Unknown split"),
        (dict(dataset="habitat"), "Unknown dataset"),
        (dict(reward="dense"), "Unknown reward"),
        (dict(targets=["Banana"]), "Unknown target"),
        (dict(max_steps=0), "max_steps"),
        (dict(iom_rows=0), "iom_rows"),
        (dict(memory_size=-1), "memory_size"),
        (dict(iom_retention="oldest"), "iom_retention"),
        (dict(memory_eviction="lifo"), "memory_eviction"),
        (dict(render_mode="human"), "render_mode"),
        (dict(backend="unity"), "Unknown backend"),
        (dict(image_rays=0), "image_rays"),
        (dict(horizons=(0, 45)), "horizons"),
        (dict(fog=True), "Unknown simulator option"),
    ],
)
def test_bad_settings_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObjectNavEnv(**kwargs)


def test_bad_reset_options_and_actions_raise_clear_errors():
    env = ObjectNavEnv(scenes=["FloorPlan401"])
    with pytest.raises(ValueError, match="not in scene FloorPlan401"):
        env.reset(options={"target": "Television"})
    with pytest.raises(ValueError, match="Unknown target"):
        env.reset(options={"target": "Banana"})
    with pytest.raises(ValueError, match="Unknown reset option"):
        env.reset(options={"start": 3})
    with pytest.raises(ValueError, match="Unknown scene"):
        env.reset(options={"scene": "FloorPlan999"})
    env.reset(seed=0)
    for action in (6, -1, 2.0, "MoveAhead", True):
        with pytest.raises(ValueError, match="Invalid action"):
            env.step(action)
    env.step(np.int64(0))  # numpy integers, as SB3 passes them, are accepted


def test_reset_options_fix_the_episode():
    env = ObjectNavEnv(split="train")
    obs, info = env.reset(seed=0, options={"scene": "FloorPlan5", "target": "Fridge"})
    assert info["scene"] == "FloorPlan5" and info["target"] == "Fridge"
    start = env.state
    env.reset(seed=99, options={"scene": "FloorPlan5", "target": "Fridge", "start_state": start})
    assert env.state == start


def test_render_shows_agent_and_iom():
    env = ObjectNavEnv(scenes=["FloorPlan401"], render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(12):
        env.step(MOVE_AHEAD)
    assert env.collisions > 0
    picture = env.render()
    assert picture.dtype == np.uint8 and picture.ndim == 3 and picture.shape[2] == 3
    colours = {tuple(c) for c in picture.reshape(-1, 3)}
    from iomnav_sb3.envs.rendering import COLOURS

    assert COLOURS["agent"] in colours and COLOURS["impassable"] in colours and COLOURS["target"] in colours
    assert ObjectNavEnv(scenes=["FloorPlan401"]).render() is None
