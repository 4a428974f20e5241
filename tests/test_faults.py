"""Faults injected on purpose: damaged cache files, damaged run files, bad settings, a full disk,
hostile entries in a shared study, players that hang or die, misuse of the env (runs interrupted at
awkward moments: ``test_interrupts.py``)."""

import json
import resource
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import logged_steps, train_argv
from optuna.trial import TrialState
from stand_in_player import write_launcher

from iomnav_sb3.cli import main
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene
from iomnav_sb3.envs.simulator.cache import TABLES, cache_folder, read_tables
from iomnav_sb3.envs.thor import ThorSetupError, make_thor_loader
from iomnav_sb3.experiments.ablation import AblationSettings
from iomnav_sb3.experiments.ablation_worker import ablation_objective
from iomnav_sb3.experiments.storage import StorageSettings, load_study
from iomnav_sb3.experiments.trials import InvalidEntry, run_owned_trial
from iomnav_sb3.experiments.tuning import trial_folder
from iomnav_sb3.training.callbacks import read_evaluations
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, read_settings, train

REPOSITORY = Path(__file__).resolve().parents[1]


# -- scene cache ------------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncated", "empty", "flipped byte", "other scene", "wrong shape", "nan"])
def test_a_damaged_or_foreign_cache_file_is_recompiled_and_rewritten(damage, tmp_path, monkeypatch):
    monkeypatch.setenv("IOMNAV_CACHE_DIR", str(tmp_path))
    config = SimulatorConfig(miss_rate=0.05)  # not the lru-cached default: load_scene reads the disk
    expected = read_or_compile("FloorPlan402", config)
    path = cache_folder(config) / "FloorPlan402.npz"
    good = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "flipped byte":
        path.write_bytes(good[:2000] + bytes([good[2000] ^ 0xFF]) + good[2001:])
    else:
        other = read_or_compile("FloorPlan403", config)
        with np.load(path) as data:
            tables = {key: data[key] for key in data.files}
        if damage == "other scene":
            tables.update({key: other[key] for key in TABLES})
        elif damage == "wrong shape":
            tables["image"] = tables["image"][:, :10]
        else:
            tables["image"][0, 0] = np.nan
        np.savez(path, **tables)
    load_scene.cache_clear()
    with pytest.warns(RuntimeWarning, match=f"{path}.*compiling FloorPlan402 again"):
        scene = load_scene("FloorPlan402", config)
    assert scene.image.shape == expected["image"].shape and np.array_equal(scene.image, expected["image"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(read_tables("FloorPlan402", config)["next_state"], expected["next_state"])  # rewritten
    assert not list(path.parent.glob(".*"))  # no temporary file left


def read_or_compile(name: str, config: SimulatorConfig) -> dict[str, np.ndarray]:
    load_scene.cache_clear()
    load_scene(name, config)
    return read_tables(name, config)


def test_cache_dir_with_a_tilde_is_in_the_home(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("IOMNAV_CACHE_DIR", "~/scenes")
    assert cache_folder(SimulatorConfig()).parent == tmp_path / "scenes"


# -- interrupted runs -------------------------------------------------------------------------------


def test_damaged_run_files_are_named(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text('{"run_dir": "x", "alg')
    with pytest.raises(ValueError, match=f"{run / 'run.json'} is damaged"):
        read_settings(run)
    (run / "run.json").write_text(json.dumps({"run_dir": str(run), "colour": "blue"}))
    with pytest.raises(ValueError, match=r"run.json field option\(s\) \['colour'\]"):
        read_settings(run)
    records = [{"timesteps": 64, "sr": 0.5, "spl": 0.2, "collisions": 1.0}] * 2
    (run / "evaluations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + '{"timesteps": 19')
    assert main(["plot", "curves", str(run), "--out", str(tmp_path / "plots")]) == 0
    (run / "evaluations.jsonl").write_text('{"timest\n' + json.dumps(records[0]) + "\n")
    with pytest.raises(ValueError, match="evaluations.jsonl line 1"):
        read_evaluations(run / "evaluations.jsonl")


# -- shared study storage ---------------------------------------------------------------------------


def test_hostile_study_entries_cannot_leave_out_or_run_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "evilrow.yml").write_text(
        "ObjectNav-IOM-v0:\n  policy: MultiInputPolicy\n  n_timesteps: 64\n"
        "  policy_kwargs: \"__import__('pathlib').Path('PWNED').touch() or dict()\"\n"
    )
    out = tmp_path / "a" / "b" / "c" / "out"
    storage = StorageSettings(str(tmp_path / "journal.log"), "hostile")
    study = load_study(storage)
    study.enqueue_trial({}, user_attrs={"job": "x", "row": "../../../../elsewhere/evilrow", "seed": 0})
    run_owned_trial(study, storage, ablation_objective(AblationSettings(TrainSettings(str(out))), study))
    assert study.trials[0].state == TrialState.FAIL and "InvalidEntry" in study.trials[0].user_attrs["error"]
    assert not (tmp_path / "PWNED").exists() and not (tmp_path / "a").exists()

    study.enqueue_trial({}, user_attrs={"run_dir": str(elsewhere)})  # an old attribute: never read
    assert trial_folder(study, study.ask()) == "trial_1"
    for folder in ("../../escape", "/somewhere", "trial_2/../../x", 7, "trial_0"):
        study.enqueue_trial({}, user_attrs={"run_folder": folder})
        with pytest.raises(InvalidEntry, match="names the run folder .*: refused"):
            trial_folder(study, study.ask())


def test_evaluate_name_cannot_leave_out(tmp_path, capsys):
    start = time.monotonic()
    assert main(["evaluate", "oracle", "--name", "../escape", "--episodes", "1", "--out", str(tmp_path / "ev")]) == 2
    assert "plain name" in capsys.readouterr().err and time.monotonic() - start < 5
    assert not list(tmp_path.rglob("escape*"))


# -- AI2-THOR player start --------------------------------------------------------------------------


@pytest.mark.parametrize("fault, timeout", [("exit", 60.0), ("hang", 3.0)])  # margins for a loaded machine
def test_a_dying_or_hanging_player_fails_fast_with_its_cause(fault, timeout, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setenv("STAND_IN_FAULT", fault)
    player = write_launcher(tmp_path)
    import ai2thor.controller  # noqa: F401  (the backend imports it lazily: its ~0.5 s of CPU is no spinning)
    import ai2thor.fifo_server  # noqa: F401

    start, cpu = time.monotonic(), time.process_time()
    expected = (
        "exited with code 3 while starting" if fault == "exit" else "did not start scene .* within start_timeout=3 s"
    )
    with pytest.raises(ThorSetupError, match=f"{expected}.*unity.log.*Player.log"):
        make_thor_loader(local_executable_path=str(player), require_display=False, start_timeout=timeout)(
            "FloorPlan405"
        )
    elapsed = time.monotonic() - start
    assert (
        (elapsed < timeout / 2) if fault == "exit" else (timeout <= elapsed < timeout + 15)
    )  # the exit: not waited out
    assert time.process_time() - cpu < 1.0  # no spinning on a closed pipe


# -- env misuse --------------------------------------------------------------------------------------


def test_step_after_the_end_is_refused_until_reset():
    env = ObjectNavEnv(scenes=["FloorPlan401"], max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        *_, terminated, truncated, info = env.step(0)
    assert truncated and info["episode_metrics"]["path_length"] == 3
    with pytest.raises(RuntimeError, match="episode has ended.*reset"):
        env.step(0)
    env.reset(seed=1)
    *_, terminated, _, info = env.step(5)
    assert terminated and info["episode_metrics"]["path_length"] == 1
    with pytest.raises(RuntimeError, match="episode has ended"):
        env.step(5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"room_types": []}, "room_types must be a non-empty list"),
        ({"targets": []}, "targets must be a non-empty list"),
        ({"confidence_noise": -1}, "confidence_noise .* must be >= 0"),
        ({"confidence_noise": float("nan")}, "confidence_noise .* must be >= 0"),
        ({"image_rays": 2.5}, "image_rays must be a whole number"),
        ({"max_depth": float("inf") * 0}, "max_depth must be a positive finite number"),
        ({"max_depth": float("inf")}, "max_depth must be a positive finite number"),
        ({"detection_range": float("inf")}, "detection_range must be a positive finite number"),
    ],
)
def test_bad_env_arguments_are_refused_up_front(kwargs, message):
    start = time.monotonic()
    with pytest.raises(ValueError, match=message):
        ObjectNavEnv(**kwargs)
    assert time.monotonic() - start < 1.0


# -- one writer per run folder, finished runs, settings checked first, stopped runs ----------------


BAD_SETTINGS = [
    (["--env-kwarg", "reward=foo"], "Unknown reward 'foo'"),
    (["--env-kwarg", "iom_rows=0"], "iom_rows must be a positive integer"),
    (["--env-kwarg", "max_depth=.inf"], "max_depth must be a positive finite number"),
    (["--env-kwarg", "detection_range=.inf"], "detection_range must be a positive finite number"),
    (["--policy-kwarg", "bogus=1"], "bogus"),
    (["--policy-kwarg", "lstm_hidden_size=-1"], "lstm_hidden_size"),
]


def test_a_refused_start_writes_nothing_and_the_fixed_command_runs(tmp_path, capsys):
    run = tmp_path / "run"
    for extra, message in BAD_SETTINGS:
        assert main(train_argv(run, timesteps=64) + extra) == 2, extra
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1 and "error:" in error, error
        assert "--env-kwarg" in error or "--policy-kwarg" in error
        assert not run.exists(), extra
    assert main([*train_argv(run, timesteps=64), "--conf-file", "nope.yml"]) == 2
    assert "'nope.yml' not found" in capsys.readouterr().err and not run.exists()
    with pytest.raises(SystemExit):
        main([*train_argv(run, timesteps=64), "--seed", "99999999999"])
    assert "must be below 4294967296" in capsys.readouterr().err and not run.exists()
    assert main(train_argv(run, timesteps=64)) == 0
    assert main([*train_argv(run, timesteps=64), "--env-kwarg", "reward=sparse"]) == 2
    assert "env_overrides is {} there, {'reward': 'sparse'} now" in capsys.readouterr().err


def test_a_finished_run_is_never_trained_again(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train_argv(run, timesteps=128)) == 0
    shutil.rmtree(run / "checkpoints")  # as the committed runs in results/ are kept
    before = {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()}
    capsys.readouterr()
    for timesteps in (128, 64):  # the same command, and a shorter one
        assert main(train_argv(run, timesteps=timesteps)) == 0
        assert "holds a finished run (128 steps" in capsys.readouterr().out
    assert {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()} == before
    assert not (run / "checkpoints").exists()
    assert main(train_argv(run, timesteps=192)) == 0  # longer: goes on from model.zip
    assert logged_steps(run) == [64, 128, 192] and load_run_model(run)[0].num_timesteps == 192


@pytest.mark.skipif(not (REPOSITORY / "results" / "dagger" / "runs" / "full_seed1").is_dir(), reason="no results/")
def test_a_committed_run_rerun_with_its_settings_trains_nothing(tmp_path, capsys):
    run = tmp_path / "full_seed1"
    shutil.copytree(REPOSITORY / "results" / "dagger" / "runs" / "full_seed1", run)
    model = (run / "model.zip").read_bytes()
    start = time.monotonic()
    train(replace(read_settings(run), run_dir=str(run)), progress_bar=False)
    assert time.monotonic() - start < 60  # its 8000 imitation episodes and 300k steps: not again
    assert "holds a finished run (300032 steps" in capsys.readouterr().out  # 300000 rounded up to rollouts
    assert (run / "model.zip").read_bytes() == model and not (run / "checkpoints").exists()


# -- errors of the file system: one line naming the problem and the fix --------------------------


def test_out_that_cannot_be_a_folder_is_refused_before_anything_runs(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out in (a_file, a_file / "run"):
        assert main(train_argv(out, timesteps=64)) == 2
        error = capsys.readouterr().err
        assert f"{a_file} is a file, not a folder; choose another --out" in error and error.count("\n") == 1


def test_a_folder_that_cannot_be_written_is_refused_before_the_work(tmp_path, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("iomnav_sb3.files.tempfile.TemporaryFile", refuse)  # a read-only folder, even for root
    start = time.monotonic()
    assert main(["evaluate", "oracle", "--episodes", "50", "--out", str(tmp_path / "ev")]) == 2
    assert time.monotonic() - start < 5  # before the evaluation, not after it
    assert main(train_argv(tmp_path / "run", timesteps=64)) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 2 and all("Permission denied); choose another --out or make it writable" in e for e in errors)


def test_a_full_disk_is_one_line_naming_the_file(tmp_path):
    def small_files() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    run = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "iomnav_sb3.cli", *train_argv(run, timesteps=128)],
        cwd=REPOSITORY,
        capture_output=True,
        text=True,
        preexec_fn=small_files,
        timeout=300,
    )
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert "File too large" in line and f"{run}" in line and "free disk space" in line, line


def test_an_evaluation_log_line_that_is_not_a_record_is_named(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "evaluations.jsonl").write_text('{"timesteps": 64, "sr": 0.5}\n5\n{"timesteps": 128, "sr": 0.6}\n')
    assert main(["plot", "curves", str(run), "--out", str(tmp_path / "plots")]) == 2
    assert "evaluations.jsonl line 2 is not an evaluation record" in capsys.readouterr().err
