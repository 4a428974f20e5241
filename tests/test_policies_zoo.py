"""The shipped rl_zoo3 configs: consistent with zoo_configs/iomnav_configs.py, buildable, and runnable."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import yaml
from sb3_contrib import RecurrentPPO

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import IOMLstmPolicy
from iomnav_sb3.policies.grid_map import GridMapEncoder
from iomnav_sb3.policies.iom import EgocentricIOMEncoder, IOMEncoder
from iomnav_sb3.policies.mean_memory import MeanMemory
from iomnav_sb3.policies.ntma import NTMA
from iomnav_sb3.policies.tamsa import TAMSA

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "zoo_configs"
spec = importlib.util.spec_from_file_location("iomnav_configs", CONFIGS / "iomnav_configs.py")
iomnav_configs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(iomnav_configs)


MODULES = {
    "iom": EgocentricIOMEncoder,
    "iom_paper": IOMEncoder,
    "grid_map": GridMapEncoder,
    "ntma": NTMA,
    "mean": MeanMemory,
    "tamsa": TAMSA,
    "none": type(None),
}


def load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def settings(entry: dict) -> dict:
    """An entry's PPO settings, with rl_zoo3's string forms evaluated."""
    return {key: eval(entry[key]) if key == "monitor_kwargs" else entry[key] for key in iomnav_configs.PPO_SETTINGS}


@pytest.mark.parametrize("name", ["ppo_lstm.yml", "ppo.yml"])
def test_main_configs_cover_both_envs_with_the_shared_settings(name):
    config = load(CONFIGS / name)
    assert set(config) == set(iomnav_configs.ENV_IDS)
    for entry in config.values():
        assert settings(entry) == iomnav_configs.PPO_SETTINGS
        assert entry["policy"].startswith("iomnav_sb3.policies.")


def test_python_config_matches_ppo_lstm_yml():
    expected = load(CONFIGS / "ppo_lstm.yml")
    for env_id, entry in iomnav_configs.hyperparams.items():
        assert (entry["policy"], entry["callback"]) == (expected[env_id]["policy"], expected[env_id]["callback"])
        assert {key: entry[key] for key in iomnav_configs.PPO_SETTINGS} == settings(expected[env_id])


@pytest.mark.parametrize("row", sorted(iomnav_configs.ABLATIONS))
def test_ablation_file_matches_its_row_and_builds(row):
    config = load(CONFIGS / "ablations" / f"{row}.yml")
    assert set(config) == set(iomnav_configs.ENV_IDS)
    assert config["ObjectNav-IOM-v0"] == config["ObjectNav-IOM-RoboTHOR-v0"]  # one row for both datasets
    entry = config["ObjectNav-IOM-v0"]
    expected = iomnav_configs.recurrent(**iomnav_configs.ABLATIONS[row])
    assert settings(entry) == iomnav_configs.PPO_SETTINGS
    assert entry["callback"] == expected["callback"]
    assert eval(entry["policy_kwargs"]) == expected["policy_kwargs"]
    assert entry["env_kwargs"] == expected["env_kwargs"]
    env = gym.make("ObjectNav-IOM-v0", scenes=["FloorPlan1"], **entry["env_kwargs"])
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=8, batch_size=8, policy_kwargs=eval(entry["policy_kwargs"]))
    extractor, variant = model.policy.features_extractor, iomnav_configs.ABLATIONS[row]
    paper = variant.get("iom_encoding") == "paper"
    assert type(extractor.obstacle_memory) is MODULES[variant["obstacle_memory"] + ("_paper" if paper else "")]
    assert type(extractor.target_memory) is MODULES[variant["target_aggregation"]]
    assert env.unwrapped.reward_name == variant["reward"]


def test_ablation_files_are_one_per_row():
    assert {path.stem for path in (CONFIGS / "ablations").glob("*.yml")} == set(iomnav_configs.ABLATIONS)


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
