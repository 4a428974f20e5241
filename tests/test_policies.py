"""The SB3 policies built on IOMNavExtractor: the stock passes' results, learning, saving and predicting."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import make_env, minibatches, recurrent_model
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent.policies import (
    RecurrentMultiInputActorCriticPolicy,
)
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.policies import MultiInputActorCriticPolicy

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import (
    FastSequenceBuffer,
    IOMLstmPolicy,
    IOMMultiInputPolicy,
    IOMNavExtractor,
)

ROLLOUT_POLICIES = [
    {},
    dict(enable_critic_lstm=True, n_lstm_layers=2),
    dict(shared_lstm=True, enable_critic_lstm=False),
]


def stock_twin(policy: IOMLstmPolicy, **policy_kwargs) -> RecurrentMultiInputActorCriticPolicy:
    """sb3-contrib's own policy with ``policy``'s architecture and weights (its stock passes throughout)."""
    twin = RecurrentMultiInputActorCriticPolicy(
        policy.observation_space,
        policy.action_space,
        lambda _: 1e-4,
        net_arch=dict(pi=[], vf=[64]),
        features_extractor_class=IOMNavExtractor,
        lstm_hidden_size=64,
        **{"enable_critic_lstm": False, **policy_kwargs},
    )
    twin.load_state_dict(policy.state_dict())
    return twin.eval()


@pytest.mark.parametrize("policy_kwargs", ROLLOUT_POLICIES)
def test_rollout_forward_matches_the_stock_policy(policy_kwargs):
    """forward and predict_values (rollout collection): the stock policy's actions, values, log-probs and
    LSTM states."""
    model = recurrent_model(3, n_steps=16, batch_size=48, **policy_kwargs)
    policy, env = model.policy.eval(), model.env
    stock = stock_twin(policy, **policy_kwargs)
    obs, states = env.reset(), None
    starts = th.ones(3)
    for step in range(12):
        tensors = {key: th.as_tensor(value) for key, value in obs.items()}
        states = states or RNNStates(*(2 * [tuple(th.zeros(policy.lstm_actor.num_layers, 3, 64) for _ in range(2))]))
        outputs = []
        for each in (policy, stock):
            th.manual_seed(step)
            with th.no_grad():
                outputs.append(each(tensors, states, starts, deterministic=step % 2 == 0))
        (actions, values, log_prob, new_states), (stock_actions, stock_values, stock_log_prob, stock_states) = outputs
        assert th.equal(actions, stock_actions)
        th.testing.assert_close(values, stock_values)
        th.testing.assert_close(log_prob, stock_log_prob)
        for ours, expected in zip((*new_states.pi, *new_states.vf), (*stock_states.pi, *stock_states.vf), strict=True):
            th.testing.assert_close(ours, expected)
        with th.no_grad():
            values_only = [each.predict_values(tensors, states.vf, starts) for each in (policy, stock)]
        th.testing.assert_close(*values_only)
        th.testing.assert_close(values_only[0], values)
        obs, _, dones, _ = env.step(actions.numpy())
        states, starts = new_states, th.as_tensor(dones, dtype=th.float32)


def test_grid_map_policy_learns_and_predicts():
    model = RecurrentPPO(
        IOMLstmPolicy,
        make_env(),
        n_steps=32,
        batch_size=32,
        seed=0,
        device="cpu",
        policy_kwargs=dict(features_extractor_kwargs=dict(obstacle_memory="grid_map")),
    )
    model.learn(32)
    action, state = model.predict(make_env().reset(seed=0)[0], deterministic=True)
    assert model.action_space.contains(int(action)) and state[0].shape == (1, 1, 64)


@pytest.mark.parametrize(
    ("algo", "policy", "policy_kwargs"),
    [
        (RecurrentPPO, IOMLstmPolicy, {}),
        (
            RecurrentPPO,
            IOMLstmPolicy,
            dict(
                enable_critic_lstm=True,
                features_extractor_kwargs=dict(obstacle_memory="grid_map", target_aggregation="tamsa"),
            ),
        ),
        (PPO, IOMMultiInputPolicy, {}),
        (PPO, "MultiInputPolicy", dict(features_extractor_class=IOMNavExtractor)),
        (A2C, IOMMultiInputPolicy, dict(features_extractor_kwargs=dict(target_aggregation="mean"))),
    ],
)
def test_learns_with_sb3_algorithms(algo, policy, policy_kwargs):
    n_steps = dict(n_steps=64, batch_size=32) if algo is not A2C else dict(n_steps=16)
    model = algo(policy, make_env(), policy_kwargs=policy_kwargs, seed=0, device="cpu", **n_steps)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(192)
    after = list(model.policy.parameters())
    assert isinstance(model.policy.features_extractor, IOMNavExtractor)
    assert all(th.isfinite(p).all() for p in after)
    assert any(not th.equal(a, b) for a, b in zip(after, before, strict=True))


def rollout_actions(model, env: gym.Env, steps: int = 40) -> list[int]:
    obs, _ = env.reset(seed=3)
    state, start, actions = None, np.ones(1, dtype=bool), []
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(int(action))
        start = np.array([terminated or truncated])
        if start[0]:
            obs, _ = env.reset()
        actions.append(int(action))
    return actions


def test_save_load_round_trip(tmp_path, env):
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    model.learn(32)
    model.save(tmp_path / "model.zip")
    loaded = RecurrentPPO.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is IOMLstmPolicy
    for expected, actual in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(expected, actual)
    assert rollout_actions(loaded, env) == rollout_actions(model, env)


def test_inference_matches_training_pass(env):
    """predict() step by step (lstm_cell) equals one evaluate pass over the whole episode."""
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    policy = model.policy.eval()
    obs, _ = env.reset(seed=1)
    frames, state, logits = [], None, []
    for step in range(12):
        frames.append(obs)
        tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            distribution, state = policy.get_distribution(
                tensor, state or policy_zero_state(policy), th.tensor([float(step == 0)])
            )
        logits.append(distribution.distribution.logits)
        obs, *_ = env.step(step % 5)
    stacked = {key: th.as_tensor(np.stack([f[key] for f in frames])) for key in obs}
    starts = th.zeros(12)
    starts[0] = 1.0
    with th.no_grad():
        distribution, _ = policy.get_distribution(stacked, policy_zero_state(policy), starts)
    th.testing.assert_close(distribution.distribution.logits, th.cat(logits), rtol=1e-5, atol=1e-6)


def policy_zero_state(policy: IOMLstmPolicy) -> tuple[th.Tensor, th.Tensor]:
    return th.zeros(policy.lstm_hidden_state_shape), th.zeros(policy.lstm_hidden_state_shape)


@pytest.mark.parametrize(
    ("algo", "policy", "sb3_class"),
    [
        (RecurrentPPO, IOMLstmPolicy, RecurrentMultiInputActorCriticPolicy),
        (PPO, IOMMultiInputPolicy, MultiInputActorCriticPolicy),
    ],
)
def test_fast_predict_matches_sb3(env, algo, policy, sb3_class):
    """FastPredictMixin (and IOMLstmPolicy's distribution-free step): the observation tensors, actions and
    states of SB3's own obs_to_tensor and predict."""
    model = algo(policy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    if policy is IOMLstmPolicy:
        stock = stock_twin(model.policy)
    else:
        stock = MultiInputActorCriticPolicy(
            model.observation_space,
            model.action_space,
            lambda _: 1e-4,
            net_arch=dict(pi=[64], vf=[64]),
            features_extractor_class=IOMNavExtractor,
        )
        stock.load_state_dict(model.policy.state_dict())
    obs, _ = env.reset(seed=2)
    vectorized = {key: np.stack([value, value * 0.5]) for key, value in obs.items()}
    for observation in (obs, vectorized):
        tensors, is_vectorized = model.policy.obs_to_tensor(observation)
        expected, expected_vectorized = sb3_class.obs_to_tensor(model.policy, observation)
        assert is_vectorized == expected_vectorized
        assert tensors.keys() == expected.keys() and all(th.equal(tensors[k], expected[k]) for k in expected)
        n_envs = tensors["goal"].shape[0]
        for deterministic in (True, False):
            results = []
            for predict in (model.policy.predict, stock.predict):
                th.manual_seed(0)
                _, state = predict(observation, None, np.ones(n_envs, dtype=bool), deterministic)
                results.append(predict(observation, state, np.zeros(n_envs, dtype=bool), deterministic))  # carried
            (actions, states), (expected_actions, expected_states) = results
            assert np.array_equal(actions, expected_actions)
            assert (states is None) == (expected_states is None)
            if states is not None:  # lstm_cell against the LSTM call: equal up to float rounding
                for ours, expected_state in zip(states, expected_states, strict=True):
                    np.testing.assert_allclose(ours, expected_state, rtol=1e-5, atol=1e-6)


def test_predict_leaves_out_keys_the_model_lacks_and_names_a_missing_one(env):
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    obs, _ = env.reset(seed=2)
    action, _ = model.predict(obs, deterministic=True)
    assert model.predict({**obs, "heading_index": np.zeros(1, np.float32)}, deterministic=True)[0] == action
    with pytest.raises(ValueError, match="lacks key 'pose', which the model reads"):
        model.predict({key: value for key, value in obs.items() if key != "pose"}, deterministic=True)


def test_shared_lstm_critic_sends_no_gradient_into_the_actor_lstm():
    """With shared_lstm the critic reads the actor's LSTM output detached (as the parent does): the value
    alone gives the LSTM no gradient, on a SequenceBatch and on a padded batch."""
    model = recurrent_model(2, n_steps=32, batch_size=32, shared_lstm=True, enable_critic_lstm=False)
    model.learn(64, callback=FastSequenceBuffer())
    policy = model.policy
    for sequence_batches in (True, False):
        (data, *_) = minibatches(model.rollout_buffer, 32, sequence_batches)
        policy.zero_grad()
        values, log_prob, _ = policy.evaluate_actions(
            data.observations, data.actions.long().flatten(), data.lstm_states, data.episode_starts
        )
        values.sum().backward()
        assert all(p.grad is None or (p.grad == 0).all() for p in policy.lstm_actor.parameters())
        assert policy.value_net.weight.grad.abs().sum() > 0
        policy.zero_grad()
        log_prob.sum().backward()  # while the action head's loss does reach it
        assert any(p.grad.abs().sum() > 0 for p in policy.lstm_actor.parameters())


def test_same_seed_same_training():
    """Two runs with one seed (RecurrentPPO with our buffer and policy) end with identical weights and
    rollouts; another seed does not (as SB3's test_deterministic)."""

    def trained(seed: int) -> RecurrentPPO:
        model = RecurrentPPO(
            IOMLstmPolicy,
            make_vec_env(make_env, n_envs=2, seed=seed),
            n_steps=32,
            batch_size=32,
            n_epochs=2,
            seed=seed,
            device="cpu",
        )
        return model.learn(128, callback=FastSequenceBuffer())

    first, second, other = trained(0), trained(0), trained(1)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert not all(
        th.equal(a, b)
        for a, b in zip(first.policy.state_dict().values(), other.policy.state_dict().values(), strict=True)
    )
    env = make_env()
    assert rollout_actions(first, env) == rollout_actions(second, env)
