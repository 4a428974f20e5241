"""Cheaper ``predict`` for the IOM policies: the same actions and states as SB3's, with less work per call."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space


class FastPredictMixin:
    """For an SB3 policy (listed before it in the bases): ``predict`` in ``torch.inference_mode``, a Dict
    of Box observations turned into tensors without SB3's deep copy of it (each array is copied once, by
    ``torch.from_numpy`` of a copy: several times cheaper than ``torch.as_tensor`` for small arrays; keys
    the observation space lacks, such as those an env gained after the model was saved, are left out), and
    a cheap ``device``. Other observations (images, which SB3 may transpose; other spaces) take SB3's
    conversion.
    """

    observation_space: spaces.Space

    @property
    def device(self) -> th.device:
        """The parameters' device, read from the action head once it exists (SB3 walks the module tree for
        it, ~20 us a call, several calls a ``predict``)."""
        head = self._modules.get("action_net")  # type: ignore[attr-defined]
        return head.weight.device if head is not None else super().device  # type: ignore[misc]

    def obs_to_tensor(
        self, observation: np.ndarray | dict[str, np.ndarray]
    ) -> tuple[th.Tensor | dict[str, th.Tensor], bool]:
        arrays = self.obs_to_arrays(observation)
        if arrays is None:
            return super().obs_to_tensor(observation)  # type: ignore[misc]
        return self.arrays_to_tensors(arrays[0]), arrays[1]

    def arrays_to_tensors(self, arrays: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
        """``obs_to_arrays``' arrays as tensors on the policy's device (on CPU sharing their memory)."""
        device = self.device
        tensors = {key: th.from_numpy(array) for key, array in arrays.items()}
        return tensors if device.type == "cpu" else {key: tensor.to(device) for key, tensor in tensors.items()}

    def obs_to_arrays(self, observation: Any) -> tuple[dict[str, np.ndarray], bool] | None:
        """A Dict observation of Boxes as ``obs_to_tensor`` gives it, in fresh numpy arrays (batch first, the
        space's dtype) in place of tensors, and whether it was vectorized; None for other observations."""
        spaces_by_key = self._box_spaces()
        if not isinstance(observation, dict) or spaces_by_key is None:
            return None
        arrays, vectorized = {}, False
        for key, space in spaces_by_key.items():
            if key not in observation:
                raise ValueError(
                    f"The observation lacks key {key!r}, which the model reads; give it the observations of the "
                    "env settings it was trained with."
                )
            array = np.asarray(observation[key])
            if array.shape == space.shape:
                array = array[None]
            elif array.shape[1:] == space.shape:
                vectorized = True
            else:
                raise ValueError(
                    f"Observation key {key!r} has shape {array.shape}; expected {space.shape} or (n_envs, *{space.shape})."
                )
            arrays[key] = np.array(array, dtype=space.dtype)
        return arrays, vectorized

    def _box_spaces(self) -> dict[str, spaces.Box] | None:
        """The Dict observation space's Boxes by key, or None where it is no Dict of non-image Boxes (decided
        once: the space does not change)."""
        if getattr(self, "_box_spaces_of", None) is not self.observation_space:
            by_key = getattr(self.observation_space, "spaces", None)
            boxes = by_key is not None and all(
                isinstance(space, spaces.Box) and not is_image_space(space) for space in by_key.values()
            )
            self._box_spaces_cached = dict(by_key) if boxes else None
            self._box_spaces_of = self.observation_space
        return self._box_spaces_cached

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        with th.inference_mode():
            return self._predict_arrays(observation, state, episode_start, deterministic)

    def _predict_arrays(self, *args: Any) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """``predict``'s work, in inference mode: SB3's (a policy may override it with a cheaper one)."""
        return super().predict(*args)  # type: ignore[misc]
