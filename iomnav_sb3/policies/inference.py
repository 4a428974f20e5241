"""Cheaper ``predict`` for the IOM policies: the same actions and states as SB3's, with less work per call."""

from __future__ import annotations

import functools

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, maybe_transpose
from stable_baselines3.common.utils import is_vectorized_observation


class FastPredictMixin:
    """For an SB3 policy (listed before it in the bases): ``predict`` in ``torch.inference_mode``, a Dict
    observation turned into tensors without SB3's deep copy of it (each array is copied once) and with
    ``torch.from_numpy``, several times cheaper than ``torch.as_tensor`` for small arrays, and a cheap
    ``device``.
    """

    observation_space: spaces.Space

    @property
    def device(self) -> th.device:
        """The parameters' device, read from the action head once it exists (SB3 walks the module tree for
        it, ~20 us a call, several calls a ``predict``)."""
        head = self._modules.get("action_net")  # type: ignore[attr-defined]
        return head.weight.device if head is not None else super().device  # type: ignore[misc]

    def obs_to_arrays(self, observation: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], bool]:
        """A Dict observation as arrays of shape (n_envs, *space.shape) (views where possible), and whether
        it was vectorized."""
        arrays, vectorized = {}, False
        for key, obs in observation.items():
            space, image, box = self._observation_layouts[key]
            array = maybe_transpose(obs, space) if image else np.asarray(obs)
            if box and array.shape[1:] == space.shape:  # one per env: SB3's answer for a Box, without its cost
                vectorized = True
            elif not box or array.shape != space.shape:
                vectorized = is_vectorized_observation(array, space) or vectorized  # SB3's answer, or its error
            arrays[key] = array.reshape((-1, *space.shape))
        return arrays, vectorized

    @functools.cached_property
    def _observation_layouts(self) -> dict[str, tuple[spaces.Space, bool, bool]]:
        """Each Dict key's space, whether it is an image space (SB3 transposes those) and whether a Box."""
        return {
            key: (space, is_image_space(space), isinstance(space, spaces.Box))
            for key, space in self.observation_space.spaces.items()  # type: ignore[attr-defined]
        }

    def obs_to_tensor(
        self, observation: np.ndarray | dict[str, np.ndarray]
    ) -> tuple[th.Tensor | dict[str, th.Tensor], bool]:
        if not isinstance(observation, dict):
            return super().obs_to_tensor(observation)  # type: ignore[misc]
        arrays, vectorized = self.obs_to_arrays(observation)
        device = self.device
        return {key: th.from_numpy(np.array(array)).to(device) for key, array in arrays.items()}, vectorized

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        with th.inference_mode():
            return super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]
