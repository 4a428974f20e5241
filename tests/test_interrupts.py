"""Runs interrupted on purpose: killed (SIGKILL), interrupted (SIGINT) or stopped (SIGTERM) at awkward
moments, and two writers in one run folder; each resumes or refuses without losing work."""

import json
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from helpers import logged_steps, train_argv

from iomnav_sb3.cli import main
from iomnav_sb3.training.callbacks import checkpoints_newest_first
from iomnav_sb3.training.trainer import load_run_model, read_settings

REPOSITORY = Path(__file__).resolve().parents[1]

# `iomnav <argv[4:]>`, where the `count`-th call of `moment` (an evaluation while training, a model
# save, imitation, a DAgger round's training, the evaluation of --evaluate) writes the marker file
# and waits there until it is signalled or the marker is removed; a save first writes half its file.
CHILD = r"""
import os, signal, sys, time
from pathlib import Path
from stable_baselines3.common.base_class import BaseAlgorithm
import iomnav_sb3.evaluation.evaluator as evaluator
import iomnav_sb3.training.callbacks as callbacks
import iomnav_sb3.training.imitation as imitation
import iomnav_sb3.training.trainer as trainer
from iomnav_sb3.cli import main

signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C as in a terminal, even when launched with it ignored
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


def _tensorboard_steps(run: Path, tag: str) -> list[int]:
    """The steps of ``tag`` as TensorBoard shows them (what a resumed run logged again replaces the first)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (folder,) = (run / "tensorboard").iterdir()
    events = EventAccumulator(str(folder))
    events.Reload()
    return [event.step for event in events.Scalars(tag)]


def test_sigkill_while_a_checkpoint_is_written_resumes_without_duplicate_evaluations(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "save", 2, signal.SIGKILL, train_argv(run))  # checkpoint 256, after eval 192
    assert code == -signal.SIGKILL, output
    assert logged_steps(run) == [64, 128, 192]
    assert [p.name for p in checkpoints_newest_first(run / "checkpoints")] == ["model_128.zip"]
    assert main(train_argv(run)) == 0  # resumes from step 128: evaluation 192 is done again, not twice
    assert logged_steps(run) == [64, 128, 192, 256, 320]
    assert _tensorboard_steps(run, "eval/sr") == [64, 128, 192, 256, 320]  # the first 192 is hidden there too


def test_sigint_during_an_evaluation_redoes_it_on_resume(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "evaluation", 2, signal.SIGINT, train_argv(run, timesteps=256))
    assert code == 130 and "Interrupted: saved" in output and "model_128.zip" in output, output
    assert logged_steps(run) == [64]
    assert main(train_argv(run, timesteps=256)) == 0
    assert logged_steps(run) == [64, 128, 192, 256]


def test_sigkill_while_model_zip_is_written_leaves_the_checkpoints_in_charge(tmp_path, capsys):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "save", 3, signal.SIGKILL, train_argv(run, timesteps=256))  # model.zip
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
    code, output = _signal_at(tmp_path, "imitation", 1, signal.SIGINT, train_argv(run, timesteps=64, imitation=2))
    assert code == 130 and "Interrupted during imitation pre-training: kept nothing" in output, output
    assert "same command again" in output and "Traceback" not in output
    assert not (run / "imitation.zip").exists()


def test_a_second_writer_is_refused_at_once_and_the_first_finishes_whole(tmp_path, capsys):
    run, marker = tmp_path / "run", tmp_path / "paused"
    first = _paused_child(marker, "evaluation", 2, train_argv(run, timesteps=256))  # holds the folder
    try:
        start = time.monotonic()
        assert main(train_argv(run, timesteps=192)) == 2
        error = capsys.readouterr().err
        assert time.monotonic() - start < 5
        assert f"{run} is being written by another process (pid {first.pid} " in error and "--out" in error, error
        assert error.count("\n") == 1
        marker.unlink()  # the first goes on
        output = first.communicate(timeout=240)[0]
    finally:
        first.kill()
    assert first.returncode == 0, output
    assert logged_steps(run) == [64, 128, 192, 256]
    assert load_run_model(run)[0].num_timesteps == 256 and read_settings(run).timesteps == 256
    assert not (run / ".writer.lock").exists()


def test_sigkill_at_the_last_checkpoint_keeps_the_final_evaluation(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "evaluation", 4, signal.SIGKILL, train_argv(run, timesteps=256))
    assert code == -signal.SIGKILL, output
    assert (run / "checkpoints" / "model_256.zip").exists() and not (run / "model.zip").exists()
    assert logged_steps(run) == [64, 128, 192]
    assert main(train_argv(run, timesteps=256)) == 0  # the lock died with its holder
    assert logged_steps(run) == [64, 128, 192, 256]
    assert _tensorboard_steps(run, "eval/sr") == [64, 128, 192, 256]
    assert load_run_model(run)[0].num_timesteps == 256


def test_a_run_resumed_within_its_first_second_logs_after_it(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from iomnav_sb3.training.trainer import _tensorboard_logger

    first = tmp_path / "tensorboard" / "run_0"
    writer = SummaryWriter(log_dir=str(first))
    for step in (64, 128, 192, 256):
        writer.add_scalar("eval/sr", 0.5, step)
    writer.close()
    (made,) = first.iterdir()  # as if made this second, here, by a process with a larger pid
    made.rename(first / f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.99999999.0")
    logger = _tensorboard_logger(tmp_path / "tensorboard", steps=192)
    logger.record("eval/sr", 0.75)
    logger.dump(256)
    logger.close()
    assert _tensorboard_steps(tmp_path, "eval/sr") == [64, 128, 192, 256]


def test_dagger_killed_in_its_second_round_goes_on_from_the_first(tmp_path):
    argv = lambda run: [  # noqa: E731
        *train_argv(run, timesteps=0, imitation=3),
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
    code, output = _signal_at(tmp_path, "evaluation", 2, signal.SIGTERM, train_argv(run, timesteps=256))
    assert code == 130 and "Interrupted: saved" in output and "model_128.zip" in output, output
    assert "Traceback" not in output


def test_ctrl_c_during_train_evaluate_is_one_line(tmp_path):
    run = tmp_path / "run"
    code, output = _signal_at(tmp_path, "report", 1, signal.SIGINT, [*train_argv(run, timesteps=64), "--evaluate", "1"])
    assert code == 130 and "interrupted" in output and "Traceback" not in output, output
    assert (run / "model.zip").exists()
