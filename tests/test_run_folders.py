"""What a run folder is trusted with: its model files are code (SB3 unpickles them); everything
else (run.json, evaluations.jsonl, the config it names, checkpoint names) is read as bounded data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import code_config

from iomnav_sb3.training.callbacks import checkpoints_newest_first, read_evaluations
from iomnav_sb3.training.imitation import ImitationConfig
from iomnav_sb3.training.trainer import (
    OlderRunFormatError,
    TrainSettings,
    load_run_model,
    read_settings,
    resolved_settings,
)

ROOT = Path(__file__).resolve().parents[1]


def _run_folder(tmp_path, **fields) -> None:
    settings = TrainSettings(str(tmp_path))
    recorded = resolved_settings(settings)
    (tmp_path / "run.json").write_text(json.dumps({**json.loads(recorded.to_json()), **fields}))


def test_malformed_checkpoint_names_are_skipped(tmp_path):
    for name in ("model_a1.zip", "model_.zip", "model_12.zip.bak", "model_99999999999999999999999.zip", "model_3.zip"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "model_20.zip").write_bytes(b"")
    assert [p.name for p in checkpoints_newest_first(tmp_path)] == ["model_20.zip", "model_3.zip"]


def test_deeply_nested_json_names_the_file(tmp_path):
    (tmp_path / "run.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"run.json is damaged .*nests deeper than 64 levels"):
        read_settings(tmp_path)
    log = tmp_path / "evaluations.jsonl"
    log.write_text('{"timesteps": 1}\n' + "[" * 50_000 + "]" * 50_000 + '\n{"timesteps": 2}\n')
    with pytest.raises(ValueError, match=r"evaluations.jsonl line 2 nests deeper than 64 levels"):
        read_evaluations(log)
    log.write_text('{"timesteps": 1}\n["not", "a record"]\n')
    with pytest.raises(ValueError, match=r"evaluations.jsonl line 2 is not an evaluation record"):
        read_evaluations(log)


def test_unknown_algo_names_the_file(tmp_path):
    _run_folder(tmp_path, algo="a2c")
    with pytest.raises(ValueError, match=r"run.json is damaged \(unknown algo 'a2c'"):
        read_settings(tmp_path)


def test_loading_a_run_folder_runs_no_code_of_its_config(tmp_path):
    """Only model.zip is code: run.json records the env kwargs, and the config it names is not read."""
    marker = tmp_path / "ran"
    config = code_config(tmp_path / "config.yml", marker, "\n    reward: sparse")
    _run_folder(tmp_path, conf_file=str(config))
    (tmp_path / "model.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="Could not load a RecurrentPPO model"):
        load_run_model(tmp_path)
    assert not marker.exists()


def test_imitation_settings_round_trip_as_their_config_with_the_runs_seed(tmp_path):
    settings = TrainSettings(str(tmp_path), seed=7, imitation=ImitationConfig(episodes=12, dagger_rounds=1))
    settings = resolved_settings(settings)
    assert settings.imitation.seed == 7  # the run's seed seeds its expert data
    (tmp_path / "run.json").write_text(settings.to_json())
    assert read_settings(tmp_path) == settings


def test_a_run_json_of_the_older_imitation_format_is_refused_with_what_to_do(tmp_path):
    _run_folder(tmp_path, imitation={"episodes": 8000, "epochs": 30, "exploration": 0.25})
    with pytest.raises(OlderRunFormatError, match=r"older version .*lack \['batch_episodes'.*convert_committed_runs"):
        read_settings(tmp_path)


def test_every_committed_run_folder_reads_in_the_current_format():
    folders = sorted(path.parent for path in (ROOT / "results").rglob("run.json"))
    assert len(folders) >= 45
    for folder in folders:
        settings = read_settings(folder)
        assert settings.imitation is None or settings.imitation.seed == settings.seed, folder
