"""Recorded forward-only steps (policies/traced.py): the eager step's results at any batch size, weights
changed in place or by fused optimizers, tensors of equal values, its errors, steps that cannot be recorded."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch as th
from helpers import corridor_env
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from torch import nn

from iomnav_sb3.policies import IOMLstmPolicy, traced
from iomnav_sb3.policies.actions import categorical_actions, draw_categorical
from iomnav_sb3.policies.traced import _TRACES


@pytest.fixture(autouse=True)
def trace_at_once(monkeypatch):
    """Recorded from the first call."""
    monkeypatch.setattr(traced, "TRACE_AFTER", 0)


@pytest.fixture()
def model() -> RecurrentPPO:
    return RecurrentPPO(IOMLstmPolicy, corridor_env(), n_steps=16, batch_size=16, seed=0, device="cpu")


def observations(env, steps: int = 6) -> dict[str, np.ndarray]:
    """``steps`` observations of one episode, stacked as a batch."""
    obs, _ = env.reset(seed=0)
    seen = []
    for action in [1, 0, 2, 0, 1, 0][:steps]:
        seen.append(obs)
        obs, *_ = env.step(action)
    return {key: np.stack([o[key] for o in seen]) for key in seen[0]}


def recorded_and_eager(policy, obs: dict[str, np.ndarray]):
    """``policy``'s decision step on ``obs`` (zero LSTM states, episode starts), recorded and eager, flattened;
    the recorded one must have run (not the eager step a failed check falls back to)."""
    tensors = {key: th.as_tensor(value) for key, value in obs.items()}
    batch = len(next(iter(tensors.values())))
    args = (tensors, tuple(th.zeros(1, batch, 64) for _ in range(2)), th.ones(batch))
    with th.no_grad():
        outputs = policy._traced_decision_step(*args), policy._decision_step(*args)
    assert _TRACES[policy]["_decision_step"].recorded.current  # the recorded step ran, not the eager fallback
    return [traced._leaves(traced._layout(each), each) for each in outputs]


def test_recorded_decision_equals_the_eager_one(model):
    policy = model.policy.eval()
    obs = {key: th.as_tensor(value) for key, value in observations(model.env.envs[0].unwrapped).items()}
    states = tuple(th.randn(1, 6, 64) for _ in range(2))
    starts = th.tensor([1.0, 0, 0, 1, 0, 0])
    with th.no_grad():
        recorded = policy._traced_decision_step(obs, states, starts)
        eager = policy._decision_step(obs, states, starts)
    assert _TRACES[policy]["_decision_step"].recorded.current
    for ours, expected in zip((recorded[0], *recorded[1]), (eager[0], *eager[1]), strict=True):
        th.testing.assert_close(ours, expected, rtol=0, atol=1e-5)  # float32 rounding: another runtime


@pytest.mark.parametrize("deterministic", [True, False])
def test_recorded_predict_runs_on_arrays_with_the_eager_steps_results(model, monkeypatch, deterministic):
    """Once recorded, ``predict`` feeds the session arrays, without ``_traced_decision_step`` (and its tensors): the actions
    the eager step's logits give (the same draws for the same random state) and its states."""
    policy = model.policy
    obs = observations(model.env.envs[0].unwrapped)
    rng = np.random.default_rng(0)
    states = tuple(rng.standard_normal((1, 6, 64)).astype(np.float32) for _ in "hc")
    starts = np.array([1, 0, 0, 1, 0, 0], bool)
    model.predict(obs, deterministic=True)  # records the step
    method = _TRACES[policy]["_decision_step"]
    served = method.served
    with th.no_grad():
        logits, expected = policy._decision_step(
            {key: th.as_tensor(value) for key, value in obs.items()},
            tuple(th.as_tensor(each) for each in states),
            th.as_tensor(starts, dtype=th.float32),
        )
    th.manual_seed(1)
    expected_actions = draw_categorical(logits, deterministic).numpy()
    monkeypatch.setattr(policy, "_traced_decision_step", lambda *_: pytest.fail("predict took the tensors' path"))
    th.manual_seed(1)
    actions, next_states = model.predict(obs, state=states, episode_start=starts, deterministic=deterministic)
    assert method.served == served + 1 and (actions == expected_actions).all()
    for ours, theirs in zip(next_states, expected, strict=True):
        np.testing.assert_allclose(ours, theirs.numpy(), rtol=0, atol=1e-5)


def test_recorded_step_follows_weights_written_in_place(model):
    policy = model.policy
    obs = observations(model.env.envs[0].unwrapped, 1)
    before, _ = policy.predict(obs, deterministic=True)
    with th.no_grad():
        policy.action_net.bias.copy_(th.tensor([-9.0] * 5 + [9.0]))  # Done by far the most likely
    recorded, eager = recorded_and_eager(policy, obs)
    for ours, expected in zip(recorded, eager, strict=True):
        th.testing.assert_close(ours, expected, rtol=0, atol=1e-5)
    assert policy.predict(obs, deterministic=True)[0] == 5 != before


def test_rollout_steps_are_eager_bit_for_bit(model):
    """RecurrentPPO's rollout steps are not recorded: training computes the eager step's bits."""
    policy = model.policy.eval()
    obs = {key: th.as_tensor(value) for key, value in observations(model.env.envs[0].unwrapped, 4).items()}
    states = tuple(th.randn(1, 4, 64) for _ in range(2))
    lstm_states, starts = RNNStates(states, tuple(each.clone() for each in states)), th.tensor([1.0, 0, 0, 1])
    with th.no_grad():
        for _ in range(3):  # more calls than TRACE_AFTER (0 here)
            th.manual_seed(0)
            actions, values, log_prob, next_states = policy(obs, lstm_states, starts)
        logits, expected_values, expected_pi, expected_vf = policy._rollout_step(obs, lstm_states, starts)
    th.manual_seed(0)
    expected_actions, expected_log_prob = categorical_actions(logits, deterministic=False)
    for ours, expected in [
        (actions, expected_actions),
        (values, expected_values),
        (log_prob, expected_log_prob),
        (th.cat((*next_states.pi, *next_states.vf)), th.cat((*expected_pi, *expected_vf))),
    ]:
        assert th.equal(ours, expected)
    assert "_rollout_step" not in _TRACES.get(policy, {})


def test_recorded_decision_step_follows_a_fused_adam_step(model):
    """Fused Adam (the policy's default) leaves the tensors' version counters alone: its steps are counted."""
    policy = model.policy.eval()
    assert policy.optimizer.defaults["fused"]
    obs = observations(model.env.envs[0].unwrapped, 4)
    recorded_and_eager(policy, obs)  # recorded with the initial weights
    versions = [tensor._version for tensor in policy.parameters()]
    loss = sum(tensor.square().sum() for tensor in policy.parameters())
    loss.backward()
    policy.optimizer.step()
    assert [tensor._version for tensor in policy.parameters()] == versions  # what the count is for
    recorded, eager = recorded_and_eager(policy, obs)
    for ours, expected in zip(recorded, eager, strict=True):
        th.testing.assert_close(ours, expected, rtol=0, atol=1e-5)


def test_tensors_equal_when_recorded_stay_apart(model):
    """The exporter merges inputs of equal values: zero-initialised biases of one shape must not be merged."""
    policy = model.policy.eval()
    obs = observations(model.env.envs[0].unwrapped, 2)
    extractor = policy.features_extractor
    image_bias, objects_bias = extractor.image.linear.bias, extractor.objects.project.bias
    assert th.equal(image_bias, objects_bias)
    recorded_and_eager(policy, obs)
    with th.no_grad():
        objects_bias.add_(0.5)  # one of the two alone
    recorded, eager = recorded_and_eager(policy, obs)
    for ours, expected in zip(recorded, eager, strict=True):
        th.testing.assert_close(ours, expected, rtol=0, atol=1e-5)


def test_a_new_torch_thread_count_makes_a_new_session(model):
    policy, obs = model.policy, observations(model.env.envs[0].unwrapped, 1)
    threads = th.get_num_threads()
    model.predict(obs, deterministic=True)
    recorded = _TRACES[policy]["_decision_step"].recorded
    assert recorded.key[0] == threads
    try:
        th.set_num_threads(threads + 1)
        assert not recorded.current
        model.predict(obs, deterministic=True)
        assert recorded.current and recorded.key[0] == threads + 1
    finally:
        th.set_num_threads(threads)


def test_recorded_predict_names_a_non_finite_observation(model):
    obs = observations(model.env.envs[0].unwrapped, 2)
    model.predict(obs, deterministic=True)  # records the step
    obs["pose"][1, 0] = np.nan
    with pytest.raises(ValueError, match=r"Observation key\(s\) \['pose'\] hold NaN"):
        model.predict(obs, deterministic=True)


def test_training_mode_and_gradients_take_the_eager_step(model):
    policy = model.policy.train()
    obs = {key: th.as_tensor(value) for key, value in observations(model.env.envs[0].unwrapped, 2).items()}
    states = tuple(th.zeros(1, 2, 64) for _ in range(2))
    logits, _ = policy._traced_decision_step(obs, states, th.ones(2))
    assert logits.requires_grad and policy not in _TRACES


def test_a_recorded_policy_is_freed_with_its_model():
    model = RecurrentPPO(IOMLstmPolicy, corridor_env(), n_steps=16, batch_size=16, seed=0, device="cpu")
    model.predict(observations(model.env.envs[0].unwrapped, 1), deterministic=True)
    policy = weakref.ref(model.policy)
    assert _TRACES[model.policy]["_decision_step"].recorded.current
    del model
    gc.collect()
    assert policy() is None


def test_a_step_is_recorded_once_after_its_eager_calls_for_every_batch_size(model, monkeypatch):
    monkeypatch.setattr(traced, "TRACE_AFTER", 3)
    obs = observations(model.env.envs[0].unwrapped, 3)
    pair = {key: value[:2] for key, value in obs.items()}
    actions = [model.predict(pair, deterministic=True)[0] for _ in range(2)]
    single = model.predict({key: value[:1] for key, value in obs.items()}, deterministic=True)[0]
    method = _TRACES[model.policy]["_decision_step"]
    assert method.recorded is None and method.steady == 3  # eager so far, both sizes counted
    actions.append(model.predict(pair, deterministic=True)[0])
    recorded = method.recorded
    assert recorded.current and method.served == 1
    assert all((each == actions[0]).all() for each in actions) and single == actions[0][0]
    assert (model.predict(obs, deterministic=True)[0][:2] == actions[0]).all()  # a new batch size, same recording
    assert model.predict({key: value[:1] for key, value in obs.items()}, deterministic=True)[0] == single
    assert method.recorded is recorded and method.served == 3


def test_weights_changing_every_few_calls_take_the_eager_step(model, monkeypatch):
    """A session that served fewer than TRACE_AFTER calls is not remade until the weights hold that long."""
    monkeypatch.setattr(traced, "TRACE_AFTER", 3)
    policy, obs = model.policy, observations(model.env.envs[0].unwrapped, 1)
    for _ in range(4):
        model.predict(obs, deterministic=True)  # 3 eager calls, then the first session
    method = _TRACES[policy]["_decision_step"]
    assert method.recorded.current and method.served == 1
    for _ in range(3):  # weights changed before each call
        with th.no_grad():
            policy.action_net.bias.add_(0.01)
        model.predict(obs, deterministic=True)
    assert not method.recorded.current and method.steady == 1
    for _ in range(3):
        model.predict(obs, deterministic=True)
    assert method.recorded.current and method.served == 1  # held for 3 eager calls, then a new session


def test_forget_starts_the_calls_afresh_and_keeps_the_graph(model, monkeypatch):
    monkeypatch.setattr(traced, "TRACE_AFTER", 2)
    obs = observations(model.env.envs[0].unwrapped, 1)
    for _ in range(3):
        model.predict(obs, deterministic=True)
    method = _TRACES[model.policy]["_decision_step"]
    graph = method.recorded.graph
    traced.forget(model.policy)
    assert not method.recorded.current
    for _ in range(2):
        model.predict(obs, deterministic=True)
    assert not method.recorded.current  # eager again for TRACE_AFTER calls
    model.predict(obs, deterministic=True)
    assert method.recorded.current and method.recorded.graph is graph


class BatchFixedStep(nn.Module):
    """A step whose shapes hold the batch size as a constant (``reshape(len(x), -1)``): its graph would serve
    that batch size only."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(th.ones(6))

    def step(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        return obs["x"].reshape(len(obs["x"]), -1) * self.weight


def test_a_step_whose_graph_fixes_the_batch_stays_eager_with_a_warning():
    module, x = BatchFixedStep(), th.arange(12.0).reshape(2, 3, 2)
    with th.no_grad(), pytest.warns(UserWarning, match=r"BatchFixedStep.step runs eagerly: recording it failed"):
        out = traced.traced_call(module, "step", {"x": x})
    th.testing.assert_close(out, x.reshape(2, 6))
    assert _TRACES[module]["step"].failed
    with th.no_grad():
        th.testing.assert_close(traced.traced_call(module, "step", {"x": x[:1]}), x[:1].reshape(1, 6))
