"""The known-blocked mask: MoveAhead gets no probability where the agent's own IOM knows it is blocked."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import make_env, recurrent_model
from sb3_contrib import RecurrentPPO

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.constants import MOVE_AHEAD
from iomnav_sb3.policies import FastSequenceBuffer, IOMLstmPolicy
from iomnav_sb3.policies.actions import MASKED_LOGIT, mask_known_blocked


def test_mask_takes_move_ahead_away_only_where_the_faced_heading_is_known_blocked():
    iom = th.zeros(4, 3, 10)
    iom[0, 1, 2] = -1.0  # the current row, the faced heading: blocked
    iom[1, 1, 2] = 1.0  # passable
    iom[2, 1, 3] = -1.0  # blocked, but another heading
    iom[3, 0, 2] = -1.0  # blocked, but another row (cell)
    observations = {
        "iom": iom,
        "iom_current": th.tensor([0.0, 1.0, 0.0]).expand(4, 3),
        "heading": th.nn.functional.one_hot(th.tensor(2), 8).float().expand(4, 8),
    }
    logits = th.randn(4, 6)
    masked = mask_known_blocked(logits, observations)
    assert masked[0, MOVE_AHEAD] == MASKED_LOGIT
    assert th.equal(masked[0, 1:], logits[0, 1:])
    assert th.equal(masked[1:], logits[1:])
    assert th.softmax(masked, -1)[0, MOVE_AHEAD] == 0.0


def repeat_collisions(model: RecurrentPPO, episodes: int) -> tuple[int, int]:
    """Collisions and repeated collisions of ``model``'s sampled actions over ``episodes`` episodes, its action
    head biased to MoveAhead and away from Done (an untrained policy that pushes into walls)."""
    with th.no_grad():
        model.policy.action_net.bias.copy_(th.tensor([2.0, 0.0, 0.0, -5.0, -5.0, -10.0]))
    env, collisions, repeats = make_env(), 0, 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        state, start, done = None, True, False
        while not done:
            action, state = model.predict(obs, state, episode_start=np.array([start]), deterministic=False)
            obs, _, terminated, truncated, info = env.step(int(action))
            start, done = False, terminated or truncated
        collisions += info["episode_metrics"]["collisions"]
        repeats += info["episode_metrics"]["repeat_collisions"]
    return collisions, repeats


def test_a_masked_policy_never_repeats_a_known_collision():
    masked = recurrent_model(1, n_steps=16, batch_size=16, known_blocked_mask=True)
    plain = recurrent_model(1, n_steps=16, batch_size=16)
    th.manual_seed(0)
    collisions, repeats = repeat_collisions(masked, 6)
    th.manual_seed(0)
    plain_collisions, plain_repeats = repeat_collisions(plain, 6)
    assert collisions > 0 and repeats == 0
    assert plain_repeats > 0  # the same untrained policy without the mask repeats them


def test_training_scores_the_rollout_actions_with_the_mask_the_rollout_used():
    model = recurrent_model(2, n_steps=64, batch_size=64, known_blocked_mask=True)
    model.learning_rate, model.lr_schedule = 0.0, lambda _: 0.0  # the update leaves the policy as it acted
    model.learn(128, callback=FastSequenceBuffer())
    buffer = model.rollout_buffer
    masked_steps = 0
    for samples in buffer.get(64):
        _, log_prob, _ = model.policy.evaluate_actions(
            samples.observations, samples.actions.long().flatten(), samples.lstm_states, samples.episode_starts
        )
        real = samples.mask > 0
        assert th.allclose(
            log_prob[real], samples.old_log_prob[real], atol=1e-3
        )  # one-step and sequence LSTM kernels round apart
        blocked = mask_known_blocked(
            th.zeros(len(samples.observations.observations["iom"]), 6), samples.observations.observations
        )
        masked_steps += int((blocked[:, MOVE_AHEAD] == MASKED_LOGIT).sum())
    assert masked_steps > 0  # the rollout met known-blocked states


def test_the_mask_is_saved_with_the_model_and_refused_where_it_cannot_work(tmp_path):
    model = recurrent_model(1, n_steps=16, batch_size=16, known_blocked_mask=True)
    model.save(tmp_path / "model.zip")
    assert RecurrentPPO.load(tmp_path / "model.zip").policy.known_blocked_mask
    with pytest.raises(ValueError, match="FastSequenceBuffer"):
        model.learn(16)  # RecurrentPPO's own buffer: padded observations
    box = spaces.Dict({"iom": spaces.Box(-1, 1, (3, 10))})
    with pytest.raises(ValueError, match="missing: \\['iom_current', 'heading'\\]"):
        IOMLstmPolicy(box, spaces.Discrete(6), lambda _: 1e-4, known_blocked_mask=True)
