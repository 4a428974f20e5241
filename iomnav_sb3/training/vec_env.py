"""A DummyVecEnv without its deep copies, for envs that return fresh observation arrays and info dicts."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from stable_baselines3.common.vec_env.util import dict_to_obs


class InProcessVecEnv(DummyVecEnv):
    """:class:`DummyVecEnv` (every env stepped in this process, in turn) handing out each step's infos and
    observations without ``copy.deepcopy``: the infos list is a new list of the dicts the envs returned,
    the observations a copy of each array of the buffer (deep-copying both cost about a tenth of a rollout
    step of ``IOMLstmPolicy``). Only for envs whose ``step`` returns a new info dict every step, as
    ``ObjectNavEnv`` does (the Monitor wrapper adds its keys to that dict).

    Parameters: as :class:`DummyVecEnv`.
    """

    def step_wait(self) -> VecEnvStepReturn:
        for index, env in enumerate(self.envs):
            obs, self.buf_rews[index], terminated, truncated, info = env.step(self.actions[index])
            self.buf_dones[index] = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[index]:  # keep the last observation, then start the next episode
                info["terminal_observation"] = obs
                obs, self.reset_infos[index] = env.reset()
            self.buf_infos[index] = info
            self._save_obs(index, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)

    def _obs_from_buf(self) -> VecEnvObs:
        return dict_to_obs(self.observation_space, {key: array.copy() for key, array in self.buf_obs.items()})
