"""Traced forward-only steps (policies/traced.py): the eager step's results, the live parameters, its errors."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch as th
from helpers import corridor_env
from sb3_contrib import RecurrentPPO

from iomnav_sb3.policies import IOMLstmPolicy, traced
from iomnav_sb3.policies.traced import _TRACES


@pytest.fixture(autouse=True)
def trace_at_once(monkeypatch):
    """Traced from the first call."""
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


def test_traced_decision_equals_the_eager_one(model):
    policy = model.policy.eval()
    obs = {key: th.as_tensor(value) for key, value in observations(model.env.envs[0].unwrapped).items()}
    states = tuple(th.randn(1, 6, 64) for _ in range(2))
    starts = th.tensor([1.0, 0, 0, 1, 0, 0])
    with th.no_grad():
        traced = policy._step("_decision_step", obs, states, starts)
        eager = policy._decision_step(obs, states, starts)
    assert ("_decision_step", 6) in _TRACES[policy]
    for ours, expected in zip((traced[0], *traced[1]), (eager[0], *eager[1]), strict=True):
        th.testing.assert_close(ours, expected, rtol=0, atol=0)


def test_traced_step_reads_the_parameters_updated_in_place(model):
    policy = model.policy
    obs = observations(model.env.envs[0].unwrapped, 1)
    before, _ = policy.predict(obs, deterministic=True)
    logits = {}
    with th.no_grad():
        policy.action_net.bias.copy_(th.tensor([-9.0] * 5 + [9.0]))  # Done by far the most likely
        for name, step in (("traced", policy._step), ("eager", None)):
            tensors = {key: th.as_tensor(value) for key, value in obs.items()}
            states = tuple(th.zeros(1, 1, 64) for _ in range(2))
            args = (tensors, states, th.ones(1))
            logits[name] = step("_decision_step", *args)[0] if step else policy._decision_step(*args)[0]
    th.testing.assert_close(logits["traced"], logits["eager"], rtol=0, atol=0)
    assert policy.predict(obs, deterministic=True)[0] == 5 != before


def test_traced_predict_names_a_non_finite_observation(model):
    obs = observations(model.env.envs[0].unwrapped, 2)
    model.predict(obs, deterministic=True)  # records the trace
    obs["pose"][1, 0] = np.nan
    with pytest.raises(ValueError, match=r"Observation key\(s\) \['pose'\] hold NaN"):
        model.predict(obs, deterministic=True)


def test_training_mode_and_gradients_take_the_eager_step(model):
    policy = model.policy.train()
    obs = {key: th.as_tensor(value) for key, value in observations(model.env.envs[0].unwrapped, 2).items()}
    states = tuple(th.zeros(1, 2, 64) for _ in range(2))
    logits, _ = policy._step("_decision_step", obs, states, th.ones(2))
    assert logits.requires_grad and policy not in _TRACES


def test_a_traced_policy_is_freed_with_its_model():
    model = RecurrentPPO(IOMLstmPolicy, corridor_env(), n_steps=16, batch_size=16, seed=0, device="cpu")
    model.predict(observations(model.env.envs[0].unwrapped, 1), deterministic=True)
    policy = weakref.ref(model.policy)
    assert isinstance(_TRACES[model.policy][("_decision_step", 1)], traced.TracedStep)
    del model
    gc.collect()
    assert policy() is None


def test_a_step_is_traced_after_its_eager_calls_at_any_batch_size(model, monkeypatch):
    monkeypatch.setattr(traced, "TRACE_AFTER", 3)
    obs = observations(model.env.envs[0].unwrapped, 3)
    pair = {key: value[:2] for key, value in obs.items()}
    actions = [model.predict(pair, deterministic=True)[0] for _ in range(2)]
    single = model.predict({key: value[:1] for key, value in obs.items()}, deterministic=True)[0]
    traces = _TRACES[model.policy]
    assert traces["_decision_step"] == 3 and ("_decision_step", 2) not in traces  # eager so far, both sizes
    actions.append(model.predict(pair, deterministic=True)[0])
    assert isinstance(traces["_decision_step", 2], traced.TracedStep) and ("_decision_step", 1) not in traces
    assert all((each == actions[0]).all() for each in actions) and single == actions[0][0]
    model.predict(obs, deterministic=True)  # a new batch size: recorded at its first call
    assert isinstance(traces["_decision_step", 3], traced.TracedStep) and traces["_decision_step"] == 3
