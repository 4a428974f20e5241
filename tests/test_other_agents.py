"""IOMNavExtractor dropped into the SB3 agents users pick for discrete actions (PPO, A2C, DQN,
QR-DQN, RecurrentPPO), and the scripts in examples/ run as a user would run them."""

import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from iomnav_sb3.policies import IOMNavExtractor

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name: str):
    """Import ``examples/<name>.py`` as a module."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


custom_agent = example("custom_agent")
# Few steps, and learning that starts within them: every agent's update runs at least once.
QUICK = {
    "ppo": dict(n_steps=64, batch_size=32, n_epochs=1),
    "a2c": dict(n_steps=8),
    "dqn": dict(learning_starts=64, buffer_size=1000),
    "qrdqn": dict(learning_starts=64, buffer_size=1000),
    "recurrent_ppo": dict(n_steps=64, batch_size=32, n_epochs=1),
}


@pytest.mark.parametrize("algo", sorted(custom_agent.AGENTS))
def test_extractor_trains_and_acts_in_each_agent(algo):
    env = gym.make("ObjectNav-IOM-v0", scenes=["FloorPlan401"])
    model = custom_agent.make_agent(algo, env, **QUICK[algo])
    extractors = [m for m in model.policy.modules() if isinstance(m, IOMNavExtractor)]
    assert extractors, f"{algo}'s policy does not use IOMNavExtractor"
    before = [p.detach().clone() for p in extractors[0].parameters()]
    model.learn(256)
    assert any(not th.equal(a, b) for a, b in zip(before, extractors[0].parameters())), "the extractor was not trained"
    observation, _ = env.reset(seed=1)
    action, _ = model.predict(observation, deterministic=True)
    assert env.action_space.contains(int(np.asarray(action).item()))


def test_examples_train_evaluate_and_use_offline_data(tmp_path, capsys):
    saved = tmp_path / "a2c.zip"
    assert custom_agent.main(["--algo", "a2c", "--timesteps", "64", "--out", str(saved)]) == 0 and saved.exists()
    assert example("evaluate_model").main([str(saved), "--algo", "a2c", "--episodes", "1", "--out", str(tmp_path)]) == 0
    assert "**a2c** on the test split" in capsys.readouterr().out
    assert json.loads((tmp_path / "evaluation.json").read_text())["per_room_type"] == 1
    assert example("offline_own_data").main(["--timesteps", "128", "--episodes", "2"]) == 0
    assert "on 2 episodes of ['FloorPlan401']" in capsys.readouterr().out
