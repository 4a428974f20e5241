"""The tentative policy network row (``tpn``): the revisit test from poses, the TPN's imitation loss at revisit
steps only, the test-time step, and the row trained, saved, loaded and evaluated."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from helpers import corridor_env, state_at
from sb3_contrib import RecurrentPPO
from torch.nn import functional as F

from iomnav_sb3.constants import DONE, LOOK_DOWN, LOOK_UP, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT
from iomnav_sb3.evaluation import ModelAgent, evaluate
from iomnav_sb3.evaluation.adaptation import TentativeAdaptation
from iomnav_sb3.experiments.rows import ROWS
from iomnav_sb3.policies import TPNLstmPolicy
from iomnav_sb3.policies.tpn import INNER_LR, pose_states, revisited
from iomnav_sb3.training.imitation import ImitationConfig, _batch, _tpn_loss, pretrain
from iomnav_sb3.training.trainer import TrainSettings, train

# In the corridor, from (0.25, 0.25) facing +z: a look down and back up, a full turn, a move, a turn back and forth.
ACTIONS = [LOOK_DOWN, LOOK_UP, *[ROTATE_RIGHT] * 8, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, DONE]
REVISITS = [2, 10, 13]  # the steps whose cell, heading and horizon an earlier step had


@pytest.fixture(scope="module")
def episode():
    """The scripted corridor episode: its observations (T, ...) and the expert's labels (T,)."""
    env = corridor_env()
    env.reset(options={"target": "Sink"})
    obs, _ = env.reset(options={"target": "Sink", "start_state": state_at(env.scene, 0.25, 0.25, 0)})
    frames, labels = [], []
    for action in ACTIONS:
        frames.append(obs)
        labels.append(env.optimal_action())
        obs, _, terminated, truncated, _ = env.step(action)
    assert terminated
    return {key: np.stack([frame[key] for frame in frames]) for key in frames[0]}, np.array(labels)


@pytest.fixture()
def policy(episode) -> TPNLstmPolicy:
    """A fresh policy of the ``tpn`` row's architecture, in evaluation mode."""
    kwargs = dict(features_extractor_kwargs=ROWS["tpn"].extractor)
    policy = RecurrentPPO(TPNLstmPolicy, corridor_env(), seed=0, device="cpu", policy_kwargs=kwargs).policy
    policy.set_training_mode(False)
    return policy


def test_revisits_are_the_steps_back_in_an_earlier_cell_heading_and_horizon(episode):
    poses = th.as_tensor(episode[0]["pose"])[None]
    real = th.ones(1, len(ACTIONS), dtype=th.bool)
    assert revisited(pose_states(poses), real)[0].nonzero().flatten().tolist() == REVISITS
    noisy = poses + th.empty_like(poses).uniform_(-1e-3, 1e-3, generator=th.Generator().manual_seed(0))
    assert th.equal(pose_states(noisy), pose_states(poses))  # float noise in the pose changes no state
    real[0, 1:3] = False  # padding is neither visited nor a revisit
    assert revisited(pose_states(poses), real)[0].nonzero().flatten().tolist() == [10, 13]


def test_the_tpn_loss_counts_only_revisit_steps_and_trains_only_the_tpn(episode, policy):
    observations, labels = episode

    def loss(*episodes) -> th.Tensor:
        return _tpn_loss(policy, _batch(list(episodes), policy), len(episodes))

    reference = loss((observations, labels))
    others = labels.copy()
    others[[step for step in range(len(labels)) if step not in REVISITS]] = DONE
    assert th.equal(loss((observations, others)), reference)
    changed = labels.copy()
    changed[10] = (labels[10] + 1) % 6
    assert not th.allclose(loss((observations, changed)), reference)
    short = ({key: value[:2] for key, value in observations.items()}, labels[:2])  # no revisit: adds nothing
    assert th.allclose(loss((observations, labels), short), reference, atol=1e-6)
    assert loss(short).item() == 0.0
    policy.zero_grad()
    reference.backward()
    with_grad = {name.split(".")[0] for name, p in policy.named_parameters() if p.grad is not None}
    assert with_grad == {"tpn"}
    before = copy.deepcopy(policy.tpn.state_dict())
    pretrain(policy, [(observations, labels)], ImitationConfig(epochs=1, batch_episodes=1))
    assert any(not th.equal(before[key], value) for key, value in policy.tpn.state_dict().items())


def test_the_test_time_step_moves_towards_the_tpn_and_leaves_the_weights(episode, policy):
    observations = episode[0]
    stored = copy.deepcopy(policy.state_dict())
    stepped, plain = TentativeAdaptation(policy, inner_lr=0.5), TentativeAdaptation(policy, inner_lr=0.0)
    states = {"stepped": None, "plain": None}
    logits, history, latents, actions = {"stepped": [], "plain": []}, [], [], []
    for step in range(len(ACTIONS)):
        batch = {key: value[step : step + 1] for key, value in observations.items()}
        start = np.array([step == 0])
        history.append((batch, states["plain"], start))
        for name, adaptation in (("stepped", stepped), ("plain", plain)):
            step_logits, next_states = adaptation.logits(batch, states[name], start)
            logits[name].append(step_logits[0])
            states[name] = tuple(each.numpy() for each in next_states)
        assert np.array_equal(states["stepped"][0], states["plain"][0])  # the LSTM goes on from the stored weights
        obs, _ = policy.obs_to_tensor(batch)
        with th.no_grad():
            latent, _ = policy._actor_latent_step(obs, _tensors(history[-1][1], policy), th.as_tensor(start).float())
        latents.append(latent[0])
        actions.append(th.softmax(policy.action_net(latent[0]), -1))
    assert stepped.revisits == plain.revisits == len(REVISITS)
    for step in range(len(ACTIONS)):
        if step not in REVISITS:
            assert th.equal(logits["stepped"][step], logits["plain"][step])
            continue
        memory = th.stack(latents[:step])[None], th.stack(actions[:step])[None]
        with th.no_grad():
            target = policy.tpn(latents[step][None, None], *memory, th.ones(1, 1, step, dtype=th.bool))[0].argmax(-1)
        before, after = (th.softmax(logits[name][step], -1)[target] for name in ("plain", "stepped"))
        assert after > before  # towards the TPN's most likely action
        # the same as one SGD step on a copy of the policy
        copied = copy.deepcopy(policy)
        batch, state, start = history[step]
        row = (copied.obs_to_tensor(batch)[0], _tensors(state, copied), th.as_tensor(start).float())
        F.cross_entropy(copied._decision_step(*row)[0], target).backward()
        with th.no_grad():
            for parameter in copied.parameters():
                if parameter.grad is not None:
                    parameter -= 0.5 * parameter.grad
            assert th.allclose(copied._decision_step(*row)[0][0], logits["stepped"][step], atol=1e-5)
    assert all(th.equal(value, policy.state_dict()[key]) for key, value in stored.items())
    stepped.logits(batch, states["stepped"], np.array([False]), active=np.array([False]))  # a padding env
    assert stepped.revisits == len(REVISITS)  # is neither checked nor remembered


def _tensors(state, policy) -> tuple[th.Tensor, th.Tensor]:
    if state is None:
        return tuple(th.zeros(1, 1, policy.lstm_actor.hidden_size) for _ in "hc")
    return tuple(th.as_tensor(each) for each in state)


def test_tpn_settings_are_checked(policy):
    for bad in ({"tpn_inner_lr": -0.1}, {"tpn_loss_coef": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RecurrentPPO(TPNLstmPolicy, corridor_env(), policy_kwargs=bad, device="cpu")
    with pytest.raises(ValueError, match="inner_lr"):
        ModelAgent(policy, tpn_inner_lr=float("inf"))


def test_the_tpn_row_trains_saves_loads_and_evaluates(tmp_path):
    scenes = dict(scenes=["FloorPlan401", "FloorPlan402"])
    settings = TrainSettings(
        run_dir=str(tmp_path / "run"),
        conf_file="ablations/tpn.yml",
        timesteps=256,
        n_envs=2,
        env_overrides=scenes,
        imitation=ImitationConfig(episodes=6, epochs=2, dagger_rounds=1, dagger_episodes=4, dagger_epochs=1),
        eval_freq=10**6,
        checkpoint_freq=10**6,
    )
    train(settings, progress_bar=False)
    imitated = RecurrentPPO.load(tmp_path / "run" / "imitation.zip", device="cpu")
    final = RecurrentPPO.load(tmp_path / "run" / "model.zip", device="cpu")
    assert type(final.policy) is TPNLstmPolicy and final.policy.tpn_inner_lr == INNER_LR
    assert final.num_timesteps == 256
    for key, value in imitated.policy.tpn.state_dict().items():  # RL leaves the TPN as imitation made it
        assert th.equal(value, final.policy.tpn.state_dict()[key])
    assert not th.equal(imitated.policy.action_net.weight, final.policy.action_net.weight)
    report = evaluate(lambda: ModelAgent(final), "val", per_room_type=1, repeats=1, env_kwargs=dict(reward="sparse"))
    assert len(report["runs"][0]["episodes"]) == 4
