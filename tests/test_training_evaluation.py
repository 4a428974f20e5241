"""The researcher's workflow: evaluation protocol, imitation, training with resume, CLI, plots."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TINY, train_argv
from stable_baselines3.common.callbacks import BaseCallback

from iomnav_sb3.cli import main
from iomnav_sb3.constants import DONE
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.evaluation import ModelAgent, evaluate, evaluation_episodes, reference_agent, run_episodes
from iomnav_sb3.training import trainer
from iomnav_sb3.training.callbacks import checkpoints_newest_first
from iomnav_sb3.training.imitation import (
    ImitationConfig,
    collect_expert_episodes,
    collect_learner_episodes,
    dagger,
    expert_accuracy,
    pretrain,
)
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, train

SHIPPED_RUN = Path(__file__).resolve().parents[1] / "results" / "rooms" / "runs" / "full_masked_seed2"


class AlwaysDone:
    name = "done"

    def act(self, observations, episode_starts, envs):
        return np.full(len(envs), DONE)


def test_episode_lists_are_fixed_and_shared_by_methods():
    first = evaluation_episodes("test", per_room_type=6, seed=4)
    assert first == evaluation_episodes("test", per_room_type=6, seed=4)
    assert first != evaluation_episodes("test", per_room_type=6, seed=5)
    assert [e.room_type for e in first].count("kitchen") == 6 and len(first) == 24
    played = {}
    for name in ("random", "oracle"):
        results = run_episodes(reference_agent(name), first, batch_size=5)
        played[name] = [(r["scene"], r["target"], r["optimal_length"]) for r in results]
    env = ObjectNavEnv(split="test")
    expected = []
    for spec in first:
        env.reset(options=spec.reset_options())
        expected.append((spec.scene, spec.target, env.optimal_length))
    assert played["random"] == played["oracle"] == expected


@pytest.mark.skipif(not (SHIPPED_RUN / "model.zip").exists(), reason="the committed results are not in this checkout")
def test_an_evaluation_ends_each_episode_alike_at_any_batch_size():
    """The evaluator's batch only groups the episodes: a committed model plays 24 test episodes to the same endings
    one env at a time, 5 at a time and all together."""
    model, env_kwargs, _ = load_run_model(SHIPPED_RUN)
    episodes = evaluation_episodes("test", 6, 0, env_kwargs)
    played = [run_episodes(ModelAgent(model), episodes, env_kwargs, batch_size=size) for size in (1, 5, 24)]
    assert played[0] == played[1] == played[2] and len(played[0]) == 24


def test_protocol_figures_for_reference_and_scripted_agents():
    oracle = evaluate(lambda: reference_agent("oracle"), "test", per_room_type=5, repeats=2)
    assert oracle["mean"]["sr"] == 1.0 and oracle["mean"]["spl"] == 1.0 and oracle["std"]["sr"] == 0.0
    assert set(oracle["room_types"]) == {"kitchen", "living_room", "bedroom", "bathroom"}
    assert len(oracle["runs"]) == 2 and oracle["runs"][0]["seed"] == 0 and oracle["runs"][1]["seed"] == 1
    done = evaluate(lambda: AlwaysDone(), "val", per_room_type=3, repeats=1)
    episodes = done["runs"][0]["episodes"]
    assert done["mean"]["sr"] == 0.0 and all(e["path_length"] == 1 and e["collisions"] == 0 for e in episodes)


def test_imitation_learns_expert_actions():
    from sb3_contrib import RecurrentPPO

    from iomnav_sb3.policies import IOMLstmPolicy

    env = ObjectNavEnv(scenes=["FloorPlan401"])
    config = ImitationConfig(episodes=40, epochs=15, exploration=0.2, learning_rate=3e-3)
    episodes = collect_expert_episodes(env, config)
    assert all(len(obs["goal"]) == len(labels) for obs, labels in episodes)
    model = RecurrentPPO(IOMLstmPolicy, env, seed=0, device="cpu")
    before = expert_accuracy(model.policy, episodes)
    losses = pretrain(model.policy, episodes, config)
    assert losses[-1] < 0.7 * losses[0]
    assert expert_accuracy(model.policy, episodes) > max(before, 0.5)


def test_a_lower_done_weight_makes_the_learner_wait_where_done_is_due():
    from sb3_contrib import RecurrentPPO

    from iomnav_sb3.constants import DONE
    from iomnav_sb3.policies import IOMLstmPolicy
    from iomnav_sb3.training.imitation import _batch, _log_likelihood

    env = ObjectNavEnv(scenes=["FloorPlan401"])
    episodes = collect_expert_episodes(env, ImitationConfig(episodes=30, seed=3))
    done_probability = {}
    for done_weight in (1.0, 0.2):
        model = RecurrentPPO(IOMLstmPolicy, env, seed=0, device="cpu")
        pretrain(model.policy, episodes, ImitationConfig(epochs=6, learning_rate=3e-3, done_weight=done_weight))
        sources, cells, labels, mask = _batch(episodes, model.policy)
        with torch.no_grad():
            log_prob = _log_likelihood(model.policy, sources, cells, torch.full_like(labels, DONE), mask, len(episodes))
        done_steps = (labels == DONE) & (mask > 0)
        done_probability[done_weight] = float(log_prob[done_steps].exp().mean())
    assert done_probability[0.2] < 0.8 * done_probability[1.0]


def test_training_resumes_from_checkpoint_after_interrupt(tmp_path, monkeypatch):
    settings = TrainSettings(
        run_dir=str(tmp_path / "run"),
        conf_file=TINY,
        timesteps=256,
        checkpoint_freq=64,
        eval_freq=10_000,
        eval_episodes_per_room_type=1,
    )

    class StopAt(BaseCallback):
        def _on_step(self):
            if self.num_timesteps >= 150:
                raise KeyboardInterrupt
            return True

    original = trainer.CallbackList
    monkeypatch.setattr(trainer, "CallbackList", lambda callbacks: original([*callbacks, StopAt()]))
    with pytest.raises(KeyboardInterrupt):
        train(settings, progress_bar=False)
    saved = checkpoints_newest_first(tmp_path / "run" / "checkpoints")[0]
    assert int(saved.stem.split("_")[1]) >= 150
    monkeypatch.setattr(trainer, "CallbackList", original)
    model = train(settings, progress_bar=False)
    done = int(saved.stem.split("_")[1])
    assert model.num_timesteps == done + 2 * 64  # continued from the checkpoint in whole rollouts of 64
    assert (tmp_path / "run" / "model.zip").exists()
    with pytest.raises(ValueError, match="other settings"):
        train(TrainSettings(run_dir=str(tmp_path / "run"), conf_file=TINY, seed=1), progress_bar=False)


def test_cli_train_evaluate_plot(tmp_path, capsys):
    run = tmp_path / "run"
    dagger = ["--dagger-rounds", "1", "--dagger-episodes", "2", "--dagger-epochs", "1"]
    code = main(train_argv(run, timesteps=128, imitation=4) + dagger + ["--evaluate", "1"])  # the last flag wins
    assert code == 0
    output = capsys.readouterr().out
    assert "| run | all |" in output and (run / "evaluation.json").exists() and (run / "imitation.zip").exists()
    assert "| run | all |" in (run / "evaluation.md").read_text()  # the method is named as printed
    imitation = json.loads((run / "imitation.json").read_text())
    assert len(imitation["dagger_losses"]) == 1 and imitation["config"]["dagger_episodes"] == 2
    assert main(["evaluate", str(run / "model.zip"), "--episodes", "1", "--repeats", "2"]) == 0  # into the run folder
    assert (
        json.loads((run / "evaluation.json").read_text())["repeats"] == 2
        and "0.00 ±" in (run / "evaluation.md").read_text()
    )
    assert (
        main(
            ["evaluate", str(run), "--episodes", "2", "--repeats", "1", "--split", "val", "--out", str(tmp_path / "ev")]
        )
        == 0
    )
    report = json.loads((tmp_path / "ev" / "run.json").read_text())
    assert report["split"] == "val" and len(report["runs"][0]["episodes"]) == 8
    assert main(["evaluate", "oracle", "--episodes", "2", "--repeats", "1", "--out", str(tmp_path / "ev")]) == 0
    assert (
        main(["plot", "curves", str(run)]) == 0 and (run / "plots" / "learning_curves.png").exists()
    )  # beside the run
    plots = tmp_path / "plots"
    assert main(["plot", "trajectory", "oracle", "--count", "1", "--room-type", "bathroom", "--out", str(plots)]) == 0
    assert main(["plot", "curves", str(run), "--out", str(plots)]) == 0
    assert (
        main(
            [
                "plot",
                "collisions",
                str(tmp_path / "ev" / "run.json"),
                str(tmp_path / "ev" / "oracle.json"),
                "--out",
                str(plots),
            ]
        )
        == 0
    )
    assert main(["plot", "attention", str(run), "--count", "3", "--out", str(plots)]) == 0
    assert {p.name for p in plots.glob("*.png")} >= {
        "learning_curves.png",
        "collisions_by_room_type.png",
        "attention_by_age.png",
    }
    assert any(p.name.startswith("trajectory_") and "_FloorPlan4" in p.name for p in plots.glob("*.png"))
    assert main(["evaluate", str(tmp_path / "missing")]) == 2


def test_learner_episodes_are_the_policys_own_labelled_by_the_expert():
    from sb3_contrib import RecurrentPPO

    from iomnav_sb3.policies import IOMLstmPolicy

    envs = [ObjectNavEnv(scenes=["FloorPlan401", "FloorPlan1"]) for _ in range(3)]
    model = RecurrentPPO(IOMLstmPolicy, envs[0], seed=0, device="cpu")
    episodes = collect_learner_episodes(model.policy, envs, 5, seed=100)
    assert len(episodes) == 5
    replay = ObjectNavEnv(scenes=["FloorPlan401", "FloorPlan1"])
    for i, (observations, labels) in enumerate(episodes):  # alone, episode i plays the same steps
        observation, _ = replay.reset(seed=100 + i)
        state, start = None, np.ones(1, dtype=bool)
        for step, label in enumerate(labels):
            assert np.array_equal(observation["pose"], observations["pose"][step])
            assert label == replay.optimal_action()
            batch = {key: value[None] for key, value in observation.items()}
            action, state = model.policy.predict(batch, state=state, episode_start=start, deterministic=True)
            observation, _, terminated, truncated, _ = replay.step(int(action[0]))
            start[:] = False
        assert terminated or truncated


def test_dagger_adds_learner_episodes_and_fits_them():
    from sb3_contrib import RecurrentPPO

    from iomnav_sb3.policies import IOMLstmPolicy

    envs = [ObjectNavEnv(scenes=["FloorPlan401"]) for _ in range(4)]
    config = ImitationConfig(
        episodes=30, epochs=5, learning_rate=3e-3, dagger_rounds=2, dagger_episodes=8, dagger_epochs=10
    )
    episodes = collect_expert_episodes(envs[0], config)
    model = RecurrentPPO(IOMLstmPolicy, envs[0], seed=0, device="cpu")
    pretrain(model.policy, episodes, config)
    losses = dagger(model.policy, envs, episodes, config)
    assert len(losses) == 2 and len(episodes) == 30 + 2 * 8
    learner_episodes = episodes[30:]
    assert expert_accuracy(model.policy, learner_episodes) > 0.4  # 0.01 before the rounds


def test_imitation_settings_are_checked():
    for bad in ({"dagger_rounds": -1}, {"dagger_episodes": 0}, {"dagger_epochs": 0}, {"bump": 1.0}, {"done_weight": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ImitationConfig(**bad)
