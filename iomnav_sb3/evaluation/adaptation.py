"""The TPN's test-time step (ORG, Du et al., ECCV 2020): where an agent is back in a state it has already
been in this episode, its policy takes one gradient step towards what the tentative policy network
predicts, and acts with the stepped parameters.

The step is taken per env of a batch, in a scratch copy of the policy whose parameters are set to the
stepped ones: the stored model never changes, and the stepped parameters serve that env's step only;
every step starts from the stored parameters again (see docs/method.md). (``torch.func.functional_call``
would avoid the copy, but here it left the parameters of SB3's shared features extractor, one module
registered under several names, changed after the call.)
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch as th
from torch.nn import functional as F

from iomnav_sb3.policies.actions import draw_categorical
from iomnav_sb3.policies.tpn import POSE_KEY, TPNLstmPolicy, pose_states


class TentativeAdaptation:
    """``predict`` for a :class:`~iomnav_sb3.policies.tpn.TPNLstmPolicy` with the TPN's test-time step, for
    a batch of envs (the same arguments and results as SB3's recurrent ``predict``).

    Per env it keeps the states (:func:`~iomnav_sb3.policies.tpn.pose_states` of its ``pose``) visited in
    the episode and the memory the TPN reads: the actor's latent and action distribution of every earlier
    step (of the stored parameters, as in training). At a revisit, the TPN's most likely action is the
    target of one SGD step of ``inner_lr`` on the cross-entropy of the policy's logits there; the stepped
    parameters give that env's logits of the step. Its LSTM state goes on from the stored parameters.

    :param policy: the policy.
    :param inner_lr: the inner learning rate (None: the policy's ``tpn_inner_lr``; 0: no step).
    """

    def __init__(self, policy: TPNLstmPolicy, inner_lr: float | None = None) -> None:
        self.policy = policy
        self.inner_lr = policy.tpn_inner_lr if inner_lr is None else float(inner_lr)
        if not (self.inner_lr >= 0 and math.isfinite(self.inner_lr)):
            raise ValueError(f"inner_lr must be a finite number >= 0 (0: no test-time step), got {inner_lr}.")
        self._scratch = copy.deepcopy(policy)  # holds the stepped parameters
        self._visited: list[set[tuple[int, ...]]] = []
        self._memory: list[list[tuple[th.Tensor, th.Tensor]]] = []
        self.revisits = 0  # steps that were revisits so far (each took the step where inner_lr > 0)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool = True,
        active: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Actions (n_envs,) and the actor's LSTM states for a batch of observations, as ``policy.predict``
        gives them for a vectorized observation, with the test-time step at revisits (see :meth:`logits`)."""
        logits, states = self.logits(observation, state, episode_start, active)
        actions = draw_categorical(logits, deterministic).cpu().numpy()
        return actions, (states[0].cpu().numpy(), states[1].cpu().numpy())

    def logits(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        active: np.ndarray | None = None,
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The action logits (n_envs, n_actions) that :meth:`predict` acts on (those of the stepped parameters
        at revisits) and the actor's next LSTM states; records the step in the episode memories of the envs
        that ``active`` marks (None: all; an env whose episode has ended only pads the batch)."""
        policy = self.policy
        policy.set_training_mode(False)
        obs, _ = policy.obs_to_tensor(observation)
        n_envs = obs[POSE_KEY].shape[0]
        if state is None:
            lstm = policy.lstm_actor
            states = tuple(th.zeros(lstm.num_layers, n_envs, lstm.hidden_size, device=policy.device) for _ in "hc")
        else:
            states = tuple(th.as_tensor(np.asarray(each, np.float32), device=policy.device) for each in state[:2])
        starts = np.zeros(n_envs, bool) if episode_start is None else np.asarray(episode_start, bool).reshape(-1)
        starts_tensor = th.as_tensor(starts, dtype=th.float32, device=policy.device)
        with th.no_grad():
            latents, next_states = policy._actor_latent_step(obs, states, starts_tensor)
            logits = policy.action_net(latents)
        distributions = th.softmax(logits, -1)
        active = np.ones(n_envs, bool) if active is None else np.asarray(active, bool)
        for env in self._revisits(pose_states(obs[POSE_KEY]).tolist(), starts, active):
            self.revisits += 1
            if self.inner_lr > 0:
                target = self._tpn_action(env, latents[env])
                row = (
                    {key: value[env : env + 1] for key, value in obs.items()},
                    tuple(each[:, env : env + 1] for each in states),
                    starts_tensor[env : env + 1],
                )
                logits[env] = self._stepped_logits(row, target)[0]
        for env in np.flatnonzero(active):
            self._memory[env].append((latents[env], distributions[env]))
        return logits, next_states

    def _revisits(self, states: list[list[int]], starts: np.ndarray, active: np.ndarray) -> list[int]:
        """The active envs whose state was visited earlier in their episode; records the states (an episode
        start empties that env's visits and memory)."""
        if len(self._visited) != len(states):
            self._visited, self._memory = [set() for _ in states], [[] for _ in states]
        revisits = []
        for env in np.flatnonzero(active):
            pose_state, start = states[env], starts[env]
            if start:
                self._visited[env].clear()
                self._memory[env].clear()
            if tuple(pose_state) in self._visited[env]:
                revisits.append(env)
            self._visited[env].add(tuple(pose_state))
        return revisits

    def _tpn_action(self, env: int, latent: th.Tensor) -> th.Tensor:
        """The TPN's most likely action (1,) for ``env``'s current latent over its episode memory."""
        memory_states, memory_actions = (th.stack(each)[None] for each in zip(*self._memory[env]))
        valid = th.ones(1, 1, memory_states.shape[1], dtype=th.bool, device=latent.device)
        with th.no_grad():
            return self.policy.tpn(latent[None, None], memory_states, memory_actions, valid)[0].argmax(-1)

    def _stepped_logits(self, row: tuple[Any, ...], target: th.Tensor) -> th.Tensor:
        """The logits of one env's step (``row``: the ``_decision_step`` inputs of batch 1) with the
        parameters after one SGD step of the cross-entropy against ``target``."""
        stored = list(self.policy.parameters())
        with th.enable_grad():
            loss = F.cross_entropy(self.policy._decision_step(*row)[0], target)
            grads = th.autograd.grad(loss, stored, allow_unused=True)
        scratch = self._scratch
        scratch.set_training_mode(False)
        with th.no_grad():
            for parameter, original, grad in zip(scratch.parameters(), stored, grads):
                parameter.copy_(original if grad is None else original - self.inner_lr * grad)
            return scratch._decision_step(*row)[0]
