"""Models of an older observation format: refused with what to do, and converted once by
``scripts/convert_committed_runs.py`` with their weights and actions unchanged."""

from __future__ import annotations

import importlib.util
import json
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from helpers import code_config, make_env
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.save_util import data_to_json

from iomnav_sb3.envs.objectnav_env import CELL_KEYS, recorded_env_kwargs
from iomnav_sb3.policies import IOMLstmPolicy
from iomnav_sb3.training.callbacks import check_observation_keys, save_model, stored_observation_space
from iomnav_sb3.training.trainer import (
    OlderRunFormatError,
    TrainSettings,
    env_kwargs_of,
    load_run_model,
    read_settings,
    train,
)

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("convert_committed_runs", ROOT / "scripts" / "convert_committed_runs.py")
convert = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(convert)
TINY_POLICY = dict(lstm_hidden_size=16)


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {info.filename: archive.read(info) for info in archive.infolist()}


def _as_older_format(path: Path) -> None:
    """Rewrite a model zip as the version before ``CELL_KEYS`` saved it: its stored observation space
    without them (the other members as they are)."""
    members = _members(path)
    data = json.loads(members["data"])
    space = stored_observation_space(data)
    older = type(space)({key: value for key, value in space.spaces.items() if key not in CELL_KEYS})
    data["observation_space"] = json.loads(data_to_json({"observation_space": older}))["observation_space"]
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, json.dumps(data, indent=4) if name == "data" else content)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run folder's model of the older format (a few steps of training), and the batch of observations
    and the actions the model took on it before it was rewritten."""
    env = make_env()
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=16, batch_size=16, n_epochs=1, seed=0).learn(16)
    observations = {key: [] for key in env.observation_space.spaces}
    obs, _ = env.reset(seed=3)
    for step in range(24):
        for key, value in obs.items():
            observations[key].append(value)
        obs = env.step([0, 1, 2, 0][step % 4])[0]
    batch = {key: np.stack(values) for key, values in observations.items()}
    folder = tmp_path_factory.mktemp("run")
    save_model(model, folder / "model.zip")
    _as_older_format(folder / "model.zip")
    return folder, batch, _replay(model, batch)


def _replay(model, batch: dict[str, np.ndarray]) -> list[int]:
    actions, state = [], None
    for step in range(len(batch["pose"])):
        observation = {key: batch[key][step : step + 1] for key in model.observation_space.spaces}
        action, state = model.predict(observation, state, episode_start=np.array([step == 0]), deterministic=True)
        actions.append(int(action[0]))
    return actions


def test_a_model_of_the_older_format_is_refused_with_what_to_do(trained, tmp_path):
    folder, _, _ = trained
    with pytest.raises(OlderRunFormatError, match=r"lacks \['heading', 'iom_current'\].*convert_committed_runs.py"):
        load_run_model(folder)
    with pytest.raises(OlderRunFormatError, match=r"obstacle_memory='iom' reads .*'heading'.*convert_committed_runs"):
        RecurrentPPO.load(folder / "model.zip")  # SB3's own load: the extractor names what is missing
    run = tmp_path / "run"  # resuming it (16 steps of 64), rather than SB3's "Observation spaces do not match"
    run.mkdir()
    (run / "model.zip").write_bytes((folder / "model.zip").read_bytes())
    settings = TrainSettings(str(run), conf_file=str(ROOT / "tests" / "configs" / "tiny.yml"), timesteps=64)
    with pytest.raises(OlderRunFormatError, match=r"model.zip was saved by an older .*convert_committed_runs.py"):
        train(settings, progress_bar=False)


def test_the_conversion_keeps_the_weights_and_the_actions_and_runs_once(trained, tmp_path):
    folder, batch, actions = trained
    path = tmp_path / "model.zip"
    path.write_bytes((folder / "model.zip").read_bytes())
    before = _members(path)
    assert convert.convert_model(path)
    after = _members(path)
    assert after.keys() == before.keys()
    assert all(after[name] == before[name] for name in before if name != "data")  # weights byte for byte
    check_observation_keys(path)
    model, _, _ = load_run_model(path)
    assert model.observation_space == make_env().observation_space
    assert _replay(model, batch) == actions
    assert not convert.convert_model(path) and _members(path) == after  # a converted file is left as it is


@pytest.mark.skipif(not (ROOT / "results").exists(), reason="the committed results are not in this checkout")
def test_every_committed_model_is_of_the_current_format():
    models = sorted((ROOT / "results").rglob("*.zip")) + sorted((ROOT / "iomnav_sb3" / "pretrained").glob("*.zip"))
    assert len(models) >= 50
    for path in models:
        check_observation_keys(path)


def _apartment_run(folder: Path, rows: int) -> Path:
    """A RoboTHOR run folder of the former ``run.json`` format (no env kwargs recorded, the rows left to the
    default) whose model has ``rows`` IOM rows."""
    env = gym.make("ObjectNav-IOM-RoboTHOR-v0", scenes=["FloorPlan_Train1_1"], iom_rows=rows)
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=8, batch_size=8, n_epochs=1, seed=0, policy_kwargs=TINY_POLICY)
    folder.mkdir()
    save_model(model, folder / "model.zip")
    (folder / "run.json").write_text(TrainSettings(str(folder), env_id="ObjectNav-IOM-RoboTHOR-v0").to_json())
    return folder


def test_a_run_json_without_its_env_kwargs_is_refused_then_converted_once_with_its_model_rows(tmp_path):
    old = _apartment_run(tmp_path / "old", rows=14)
    new = _apartment_run(tmp_path / "new", rows=32)  # trained at today's default rows
    for run in (old, new):
        with pytest.raises(OlderRunFormatError, match=r"does not record the env settings.*convert_committed_runs.py"):
            load_run_model(run)
    convert.main(tmp_path)
    stored = json.loads((old / "run.json").read_text())
    assert stored["env_overrides"] == {"iom_rows": 14}
    model, env_kwargs, _ = load_run_model(old)
    assert env_kwargs == stored["env_kwargs"] == recorded_env_kwargs(env_kwargs)  # every kwarg, defaults included
    assert env_kwargs["dataset"] == "robothor" and env_kwargs["memory_eviction"] == "farthest"
    assert env_kwargs["iom_rows"] == 14 and model.observation_space["iom"].shape == (14, 10)
    assert json.loads((new / "run.json").read_text())["env_overrides"] == {}
    assert load_run_model(new)[1]["iom_rows"] == 32
    converted = {run: (run / "run.json").read_bytes() for run in (old, new)}
    convert.main(tmp_path)  # once
    assert all((run / "run.json").read_bytes() == text for run, text in converted.items())


def test_a_model_of_other_iom_rows_than_its_run_json_records_is_refused(tmp_path):
    run = _apartment_run(tmp_path / "run", rows=14)
    convert.main(tmp_path)
    stored = json.loads((run / "run.json").read_text())
    stored["env_kwargs"]["iom_rows"] = 32  # edited by hand
    (run / "run.json").write_text(json.dumps(stored))
    with pytest.raises(OlderRunFormatError, match=r"14 IOM rows, but its env settings give 32"):
        load_run_model(run)


def test_a_run_keeps_the_env_kwargs_it_trained_with_when_its_config_changes(tmp_path):
    config = tmp_path / "config.yml"
    shutil.copy(ROOT / "tests" / "configs" / "tiny.yml", config)
    settings = TrainSettings(str(tmp_path / "run"), conf_file=str(config), timesteps=64, n_envs=1)
    train(settings, progress_bar=False)
    config.write_text(config.read_text() + "    reward: sparse\n    memory_size: 8\n")
    _, env_kwargs, _ = load_run_model(tmp_path / "run")
    assert env_kwargs["reward"] == "iom" and env_kwargs["memory_size"] != 8
    assert env_kwargs == recorded_env_kwargs({"scenes": ["FloorPlan401", "FloorPlan402"]})
    with pytest.raises(ValueError, match=r"other settings \(env_kwargs is .*'reward': 'iom'.* there"):
        train(replace(settings, timesteps=128), progress_bar=False)


def test_the_conversion_reads_the_config_a_run_names_as_data(tmp_path):
    marker = tmp_path / "ran"
    config = code_config(tmp_path / "config.yml", marker, "dict(reward='sparse')")
    (tmp_path / "run.json").write_text(TrainSettings(str(tmp_path), conf_file=str(config)).to_json())
    with pytest.raises(
        ValueError, match=r"env_kwargs is str .* not a YAML mapping; loading a run folder evaluates no code"
    ):
        convert.record_run_env_kwargs(tmp_path / "run.json")
    assert not marker.exists()


@pytest.mark.skipif(not (ROOT / "results").exists(), reason="the committed results are not in this checkout")
def test_every_committed_run_records_its_env_kwargs_and_gives_its_model_iom_rows():
    runs = [path.parent for path in sorted((ROOT / "results").rglob("run.json"))]
    assert len(runs) >= 50
    for run in runs:
        env_kwargs = env_kwargs_of(read_settings(run))
        assert env_kwargs == recorded_env_kwargs(env_kwargs), run
        if (run / "model.zip").exists():
            assert not convert.record_iom_rows({}, env_kwargs, run / "model.zip"), run
    for entry in json.loads((ROOT / "iomnav_sb3" / "pretrained" / "models.json").read_text()).values():
        assert entry["env_kwargs"] == recorded_env_kwargs(entry["env_kwargs"])
        assert not convert.record_iom_rows({}, entry["env_kwargs"], ROOT / "iomnav_sb3" / "pretrained" / entry["file"])
