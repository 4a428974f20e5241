"""InProcessVecEnv: DummyVecEnv's steps without its deep copies."""

from __future__ import annotations

import numpy as np
from helpers import corridor_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from iomnav_sb3.training.vec_env import InProcessVecEnv


def test_in_process_vec_env_steps_as_dummy_vec_env():
    vec_envs = [make_vec_env(corridor_env, n_envs=3, seed=0, vec_env_cls=cls) for cls in (DummyVecEnv, InProcessVecEnv)]
    for obs, ours in zip(*(vec_env.reset() for vec_env in vec_envs)):
        np.testing.assert_array_equal(obs, ours)
    endings, info_lists = 0, []
    for step_actions in np.random.default_rng(0).integers(6, size=(40, 3)):
        (obs, rewards, dones, infos), (ours, our_rewards, our_dones, our_infos) = (
            vec_env.step(step_actions) for vec_env in vec_envs
        )
        for key in obs:
            np.testing.assert_array_equal(obs[key], ours[key])
            assert not np.shares_memory(ours[key], vec_envs[1].buf_obs[key])
        np.testing.assert_array_equal(rewards, our_rewards)
        np.testing.assert_array_equal(dones, our_dones)
        for info, our_info in zip(infos, our_infos, strict=True):
            assert info.keys() == our_info.keys()
            for key, value in info.get("terminal_observation", {}).items():
                np.testing.assert_array_equal(value, our_info["terminal_observation"][key])
        endings += int(dones.sum())
        info_lists.append(our_infos)  # kept: ids stay unique
    assert (
        endings > 0 and len({id(infos) for infos in info_lists}) == 40
    )  # episodes ended on the way; a new infos list each step
