"""Faults injected on purpose: damaged cache files, runs killed (SIGKILL), interrupted (SIGINT) or
stopped (SIGTERM) at awkward moments, two writers in one run folder, bad settings, a full disk,
hostile entries in a shared study, players that hang or die, misuse of the env."""

import json
import resource
import shutil
import signal
import subprocess
import sys
import time
import warnings
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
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
from iomnav_sb3.training.callbacks import checkpoints_newest_first, read_evaluations
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, read_settings, train

REPOSITORY = Path(__file__).resolve().parents[1]
TINY = str(Path(__file__).parent / "configs" / "tiny.yml")
# `iomnav <argv[4:]>`, where the `count`-th call of `moment` (an evaluation while training, a model
# save, imitation, a DAgger round's training, the evaluation of --evaluate) writes the marker file
# and waits there until it is signalled or the marker is removed; a save first writes half its file.
CHILD = r"""
import os, sys, time
from pathlib import Path
from stable_baselines3.common.base_class import BaseAlgorithm
import iomnav_sb3.evaluation.evaluator as evaluator
import iomnav_sb3.training.callbacks as callbacks
import iomnav_sb3.training.imitation as imitation
import iomnav_sb3.training.trainer as trainer
from iomnav_sb3.cli import main

marker, moment, count = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
calls = 0

def pausing(function):
    def wrapper(*args, **kwargs):
        global calls
        calls += 1
        if calls == count:
            if moment == "save":
                function(*args, **kwargs)
                path = Path(args[1])
                path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
            marker.touch()
            deadline = time.monotonic() + 600
            while marker.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
        return function(*args, **kwargs)
    return wrapper

if moment == "evaluation":
    callbacks.run_episodes = pausing(callbacks.run_episodes)
elif moment == "save":
    BaseAlgorithm.save = pausing(BaseAlgorithm.save)
elif moment == "dagger":
    imitation.pretrain = pausing(imitation.pretrain)
elif moment == "report":
    evaluator.run_episodes = pausing(evaluator.run_episodes)
else:
    trainer.pretrain = pausing(trainer.pretrain)
sys.exit(main(sys.argv[4:]))
"""


def _train_argv(run: Path, timesteps: int = 320, imitation: int = 0) -> list[str]:
    return [
        "train",
        "--conf-file",
        TINY,
        "--out",
        str(run),
        "--timesteps",
        str(timesteps),
        "--imitation-episodes",
        str(imitation),
        "--imitation-epochs",
        "1",
        "--dagger-rounds",
        "0",
        "--eval-freq",
        "64",
        "--eval-episodes",
        "1",
        "--checkpoint-freq",
        "128",
        "--no-progress",
    ]


def _paused_child(marker: Path, moment: str, count: int, argv: list[str]) -> subprocess.Popen:
    """``iomnav argv`` in a child, once it waits at the ``count``-th ``moment``."""
    marker.unlink(missing_ok=True)  # left by a child killed there before
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(marker), moment, str(count), *argv],
        cwd=REPOSITORY,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 240
    while not marker.exists():
        if child.poll() is not None or time.monotonic() > deadline:
            child.kill()
            raise AssertionError(f"the child never reached the fault: {child.communicate()[0]}")
        time.sleep(0.05)
    return child


def _signal_at(tmp_path: Path, moment: str, count: int, sig: signal.Signals, argv: list[str]) -> tuple[int, str]:
    """Run ``iomnav argv`` in a child, send ``sig`` once it waits at the ``count``-th ``moment``;
    returns its exit code and its output."""
    child = _paused_child(tmp_path / "paused", moment, count, argv)
    try:
        child.send_signal(sig)
        output = child.communicate(timeout=120)[0]
    finally:
        child.kill()
    return child.returncode, output


def _logged_steps(run: Path) -> list[int]:
    return [record["timesteps"] for record in read_evaluations(run / "evaluations.jsonl")]


def _tensorboard_steps(run: Path, tag: str) -> list[int]:
    """The steps of ``tag`` as TensorBoard shows them (what a resumed run logged again replaces the first)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (folder,) = (run / "tensorboard").iterdir()
    events = EventAccumulator(str(folder))
    events.Reload()
    return [event.step for event in events.Scalars(tag)]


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


def test_sigkill_while_a_checkpoint_is_written_resumes_without_duplicate_evaluations(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "save", 2, signal.SIGKILL, _train_argv(run))  # checkpoint 256, after eval 192
    assert code == -signal.SIGKILL, output
    assert _logged_steps(run) == [64, 128, 192]
    assert [p.name for p in checkpoints_newest_first(run / "checkpoints")] == ["model_128.zip"]
    assert main(_train_argv(run)) == 0  # resumes from step 128: evaluation 192 is done again, not twice
    assert _logged_steps(run) == [64, 128, 192, 256, 320]
    assert _tensorboard_steps(run, "eval/sr") == [64, 128, 192, 256, 320]  # the first 192 is hidden there too


def test_sigint_during_an_evaluation_redoes_it_on_resume(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "evaluation", 2, signal.SIGINT, _train_argv(run, timesteps=256))
    assert code == 130 and "Interrupted: saved" in output and "model_128.zip" in output, output
    assert _logged_steps(run) == [64]
    assert main(_train_argv(run, timesteps=256)) == 0
    assert _logged_steps(run) == [64, 128, 192, 256]


def test_sigkill_while_model_zip_is_written_leaves_the_checkpoints_in_charge(tmp_path, capsys):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "save", 3, signal.SIGKILL, _train_argv(run, timesteps=256))  # model.zip
    assert code == -signal.SIGKILL, output
    assert not (run / "model.zip").exists()
    model, _, _ = load_run_model(run)
    assert model.num_timesteps == 256
    (run / "model.zip").write_bytes(
        (run / "checkpoints" / "model_256.zip").read_bytes()[:500]
    )  # as an old version left it
    with pytest.warns(RuntimeWarning, match="Skipped .*model.zip.*loaded .*model_256.zip"):
        assert load_run_model(run)[0].num_timesteps == 256
    assert (
        main(
            ["evaluate", str(run), "--episodes", "1", "--repeats", "1", "--split", "val", "--out", str(tmp_path / "ev")]
        )
        == 0
    )


def test_sigint_during_imitation_says_what_happened(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "imitation", 1, signal.SIGINT, _train_argv(run, timesteps=64, imitation=2))
    assert code == 130 and "Interrupted during imitation pre-training: kept nothing" in output, output
    assert "same command again" in output and "Traceback" not in output
    assert not (run / "imitation.zip").exists()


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


def test_a_second_writer_is_refused_at_once_and_the_first_finishes_whole(tmp_path, capsys):
    run, marker = tmp_path / "run", tmp_path / "paused"
    first = _paused_child(marker, "evaluation", 2, _train_argv(run, timesteps=256))  # holds the folder
    try:
        start = time.monotonic()
        assert main(_train_argv(run, timesteps=192)) == 2
        error = capsys.readouterr().err
        assert time.monotonic() - start < 5
        assert f"{run} is being written by another process (pid {first.pid} " in error and "--out" in error, error
        assert error.count("\n") == 1
        marker.unlink()  # the first goes on
        output = first.communicate(timeout=240)[0]
    finally:
        first.kill()
    assert first.returncode == 0, output
    assert _logged_steps(run) == [64, 128, 192, 256]
    assert load_run_model(run)[0].num_timesteps == 256 and read_settings(run).timesteps == 256
    assert not (run / ".writer.lock").exists()


def test_sigkill_at_the_last_checkpoint_keeps_the_final_evaluation(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "evaluation", 4, signal.SIGKILL, _train_argv(run, timesteps=256))
    assert code == -signal.SIGKILL, output
    assert (run / "checkpoints" / "model_256.zip").exists() and not (run / "model.zip").exists()
    assert _logged_steps(run) == [64, 128, 192]
    assert main(_train_argv(run, timesteps=256)) == 0  # the lock died with its holder
    assert _logged_steps(run) == [64, 128, 192, 256]
    assert _tensorboard_steps(run, "eval/sr") == [64, 128, 192, 256]
    assert load_run_model(run)[0].num_timesteps == 256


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
        assert main(_train_argv(run, timesteps=64) + extra) == 2, extra
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1 and "error:" in error, error
        assert "--env-kwarg" in error or "--policy-kwarg" in error
        assert not run.exists(), extra
    assert main([*_train_argv(run, timesteps=64), "--conf-file", "nope.yml"]) == 2
    assert "'nope.yml' not found" in capsys.readouterr().err and not run.exists()
    with pytest.raises(SystemExit):
        main([*_train_argv(run, timesteps=64), "--seed", "99999999999"])
    assert "must be below 4294967296" in capsys.readouterr().err and not run.exists()
    assert main(_train_argv(run, timesteps=64)) == 0
    assert main([*_train_argv(run, timesteps=64), "--env-kwarg", "reward=sparse"]) == 2
    assert "env_overrides is {} there, {'reward': 'sparse'} now" in capsys.readouterr().err


def test_a_finished_run_is_never_trained_again(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(_train_argv(run, timesteps=128)) == 0
    shutil.rmtree(run / "checkpoints")  # as the committed runs in results/ are kept
    before = {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()}
    capsys.readouterr()
    for timesteps in (128, 64):  # the same command, and a shorter one
        assert main(_train_argv(run, timesteps=timesteps)) == 0
        assert "holds a finished run (128 steps" in capsys.readouterr().out
    assert {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()} == before
    assert not (run / "checkpoints").exists()
    assert main(_train_argv(run, timesteps=192)) == 0  # longer: goes on from model.zip
    assert _logged_steps(run) == [64, 128, 192] and load_run_model(run)[0].num_timesteps == 192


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


def test_dagger_killed_in_its_second_round_goes_on_from_the_first(tmp_path):
    argv = lambda run: [  # noqa: E731
        *_train_argv(run, timesteps=0, imitation=3),
        *("--dagger-rounds", "3", "--dagger-episodes", "2", "--dagger-epochs", "1"),
    ]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(argv(whole)) == 0
    code, output = _signal_at(tmp_path, "dagger", 2, signal.SIGKILL, argv(cut))  # in round 2's training
    assert code == -signal.SIGKILL, output
    assert sorted(p.name for p in (cut / "imitation_points").iterdir()) == ["phase_0.pt", "phase_1.pt"]
    code, output = _signal_at(tmp_path, "dagger", 1, signal.SIGTERM, argv(cut))  # round 2 again, stopped
    assert code == 130 and "kept " in output and "phase_1.pt" in output and "Traceback" not in output, output
    assert main(argv(cut)) == 0
    assert not (cut / "imitation_points").exists()
    assert _weights(cut / "imitation.zip") == _weights(whole / "imitation.zip")  # bit for bit
    cut_log, whole_log = (json.loads((run / "imitation.json").read_text()) for run in (cut, whole))
    assert cut_log == whole_log and len(cut_log["dagger_losses"]) == 3


def _weights(path: Path) -> bytes:
    with zipfile.ZipFile(path) as model:
        return model.read("policy.pth")


def test_sigterm_while_training_saves_a_checkpoint_as_ctrl_c_does(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "evaluation", 2, signal.SIGTERM, _train_argv(run, timesteps=256))
    assert code == 130 and "Interrupted: saved" in output and "model_128.zip" in output, output
    assert "Traceback" not in output


def test_ctrl_c_during_train_evaluate_is_one_line(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(
        tmp_path, "report", 1, signal.SIGINT, [*_train_argv(run, timesteps=64), "--evaluate", "1"]
    )
    assert code == 130 and "interrupted" in output and "Traceback" not in output, output
    assert (run / "model.zip").exists()


# -- errors of the file system: one line naming the problem and the fix --------------------------


def test_out_that_cannot_be_a_folder_is_refused_before_anything_runs(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out in (a_file, a_file / "run"):
        assert main(_train_argv(out, timesteps=64)) == 2
        error = capsys.readouterr().err
        assert f"{a_file} is a file, not a folder; choose another --out" in error and error.count("\n") == 1


def test_a_folder_that_cannot_be_written_is_refused_before_the_work(tmp_path, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("iomnav_sb3.files.tempfile.TemporaryFile", refuse)  # a read-only folder, even for root
    start = time.monotonic()
    assert main(["evaluate", "oracle", "--episodes", "50", "--out", str(tmp_path / "ev")]) == 2
    assert time.monotonic() - start < 5  # before the evaluation, not after it
    assert main(_train_argv(tmp_path / "run", timesteps=64)) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 2 and all("Permission denied); choose another --out or make it writable" in e for e in errors)


def test_a_full_disk_is_one_line_naming_the_file(tmp_path):
    def small_files() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    run = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "iomnav_sb3.cli", *_train_argv(run, timesteps=128)],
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
