"""The shipped rl_zoo3 configs: generated from the row table, buildable, and runnable."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
from rl_zoo3.utils import get_class_by_name
from sb3_contrib import RecurrentPPO

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.experiments.rows import ROWS, hyperparams
from iomnav_sb3.experiments.zoo_files import write_zoo_files, zoo_files
from iomnav_sb3.policies import OBSTACLE_MEMORIES, TARGET_AGGREGATIONS, IOMLstmPolicy
from iomnav_sb3.training.trainer import TrainSettings, env_kwargs_of
from iomnav_sb3.training.zoo_config import load_zoo_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "zoo_configs"


def test_committed_zoo_files_are_the_generated_ones():
    generated = zoo_files()
    committed = {str(path.relative_to(CONFIGS)): path.read_text() for path in CONFIGS.rglob("*.yml")}
    assert committed == generated, "zoo_configs/ is stale: run `python -m iomnav_sb3.experiments.zoo_files`"


def test_the_main_configs_train_each_env_with_what_won_on_its_val_split(tmp_path):
    """In both envs the known-blocked mask with twice the wrong-Done cost (the full_masked row; results/design)."""
    won = {"ObjectNav-IOM-v0": ("iom_repeat_done2", True), "ObjectNav-IOM-RoboTHOR-v0": ("iom_repeat_done2", True)}
    for env_id, (reward, masked) in won.items():
        for name in ("ppo_lstm.yml", "ppo.yml"):
            assert load_zoo_config(name, env_id).env_kwargs == {"reward": reward}
        recurrent = load_zoo_config("ppo_lstm.yml", env_id).algo_kwargs.get("policy_kwargs", {})
        assert recurrent.get("known_blocked_mask", False) is masked
        assert "policy_kwargs" not in load_zoo_config("ppo.yml", env_id).algo_kwargs  # the mask is the LSTM policy's
        assert hyperparams[env_id]["env_kwargs"] == {"reward": reward}  # the Python form, iomnav_configs.py
        assert env_kwargs_of(TrainSettings(str(tmp_path), env_id=env_id))["reward"] == reward  # `iomnav train --env`
    headline = ROWS["full_masked"].hyperparams()["policy_kwargs"]["features_extractor_kwargs"]
    built = RecurrentPPO(
        load_zoo_config("ppo_lstm.yml", "ObjectNav-IOM-v0").policy, gym.make("ObjectNav-IOM-v0", scenes=["FloorPlan1"])
    ).policy.features_extractor  # the main config's extractor defaults are the headline row's parts
    assert type(built.obstacle_memory) is OBSTACLE_MEMORIES[headline["obstacle_memory"]]
    assert type(built.target_memory) is TARGET_AGGREGATIONS[headline["target_aggregation"]]
    assert built.turn_memory is not None and headline["turn_memory"] == "cell"
    assert load_zoo_config("ablations/full.yml", "ObjectNav-IOM-RoboTHOR-v0").env_kwargs["reward"] == "iom_repeat_done"


def test_generator_refuses_a_file_of_no_row(tmp_path):
    (tmp_path / "ablations").mkdir()
    (tmp_path / "ablations" / "removed_row.yml").write_text("{}")
    with pytest.raises(ValueError, match="removed_row.yml"):
        write_zoo_files(tmp_path)


@pytest.mark.parametrize("row", sorted(ROWS))
def test_each_row_file_builds_its_row_on_both_datasets(row):
    spec = ROWS[row]
    configs = [load_zoo_config(f"ablations/{row}.yml", env_id) for env_id in iomnav_sb3.ENV_IDS]
    config = configs[0]
    assert all(other.raw == config.raw for other in configs)  # one row for both datasets
    assert config.env_kwargs == spec.env
    env = gym.make("ObjectNav-IOM-v0", scenes=["FloorPlan1"], **config.env_kwargs)
    model = RecurrentPPO(config.policy, env, n_steps=8, batch_size=8, policy_kwargs=config.algo_kwargs["policy_kwargs"])
    assert type(model.policy) is get_class_by_name(spec.policy) and isinstance(model.policy, IOMLstmPolicy)
    extractor, kwargs = model.policy.features_extractor, spec.extractor
    assert type(extractor.obstacle_memory) is (OBSTACLE_MEMORIES[kwargs["obstacle_memory"]] or type(None))
    assert type(extractor.target_memory) is (TARGET_AGGREGATIONS[kwargs["target_aggregation"]] or type(None))
    assert env.unwrapped.reward_name == spec.env["reward"]


def run(*args: str) -> str:
    result = subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result.stdout


def test_rl_zoo3_train_and_enjoy_from_the_shipped_yaml(tmp_path):
    common = ["--env", "ObjectNav-IOM-v0", "--gym-packages", "iomnav_sb3", "--num-threads", "1", "-f", str(tmp_path)]
    scenes = ["--env-kwargs", "scenes:['FloorPlan1','FloorPlan201']"]
    run(
        "rl_zoo3.train",
        "--algo",
        "ppo_lstm",
        *common,
        "--conf-file",
        "zoo_configs/ppo_lstm.yml",
        "-n",
        "256",
        "-params",
        "n_envs:2",
        "n_steps:64",
        "batch_size:64",
        *scenes,
    )
    (model_path,) = tmp_path.glob("ppo_lstm/ObjectNav-IOM-v0_1/ObjectNav-IOM-v0.zip")
    assert type(RecurrentPPO.load(model_path, device="cpu").policy) is IOMLstmPolicy
    out = run("rl_zoo3.enjoy", "--algo", "ppo_lstm", *common, "-n", "300", "--no-render", *scenes)
    assert "Mean reward" in out
