"""Sweeps that outlive their database and trust no entry: a PostgreSQL server stopped under two
training workers, workers and run folders of other settings, hostile entries in the study storage."""

import time
from dataclasses import replace
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from sweeps import (
    GRACE_S,
    TINY,
    ablate,
    finish,
    start,
    tiny_ablation,
    wait_for,
)

from iomnav_sb3.cli import main
from iomnav_sb3.experiments import ablation
from iomnav_sb3.experiments.ablation import AblationJob
from iomnav_sb3.experiments.ablation_worker import run_ablation_worker
from iomnav_sb3.experiments.storage import StorageSettings, join_study, load_study
from iomnav_sb3.experiments.tuning import TuneSettings, best_trial_command, tune
from iomnav_sb3.training.callbacks import checkpoints_newest_first
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, resolved_settings, train

OUTAGE_S = 20  # how long the database is stopped under two training workers


def test_workers_ride_out_a_database_outage(postgres, tmp_path, rows_dir):
    """The server stops for 20 s under two training workers (grace period 5 s): each worker stops its
    job at a checkpoint once its lease runs out, waits for the server, then the jobs are taken over
    and finish once each; no worker exits, no traceback."""
    url = postgres("outage")
    out = tmp_path / "out"
    jobs = ["tiny_full_seed0", "tiny_none_seed0"]
    command = ablate(rows_dir, out, url, ["tiny_full", "tiny_none"], ["0"], "--timesteps", "512", "--eval-freq", "256")
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    gate = tmp_path / "gate"  # each job waits at its first checkpoint until the outage begins
    workers = [start(command, log, gate) for log in logs]
    study = load_study(StorageSettings(url, "ablation"))

    def both_training() -> bool:
        running = study.get_trials(states=(TrialState.RUNNING,))
        return len(running) == 2 and all(list((out / "runs" / job / "checkpoints").glob("model_*.zip")) for job in jobs)

    wait_for(both_training, workers, logs)
    postgres.stop()
    gate.touch()
    time.sleep(OUTAGE_S)
    assert all(worker.poll() is None for worker in workers)  # nobody died waiting
    postgres.start()
    outputs = finish(workers, logs)

    trials = load_study(StorageSettings(url, "ablation")).get_trials()
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert sorted(t.user_attrs["job"] for t in done) == jobs  # each job finished exactly once
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    # every trial lost in the outage was retried once (a job that finished before its lease ran out was not lost)
    retried = [t.system_attrs["failed_trial"] for t in done if "failed_trial" in t.system_attrs]
    assert sorted(t.number for t in failed) == sorted(retried)
    joined = "\n".join(outputs)
    # each lost trial was stopped by its own worker (which never told its result) before it was retried
    assert joined.count("stopped, left to the worker that takes it over") == len(failed)
    taken_over = joined.count("Resuming from") + joined.count("holds a finished run")  # stopped while evaluating
    assert taken_over >= len(failed) and "its result is not told" not in joined
    for output in outputs:
        assert "study database unreachable, retrying: postgresql+psycopg2://postgres@127.0.0.1" in output
        assert "study database reachable again" in output and "Traceback" not in output
    for job in jobs:
        model, _, _ = load_run_model(out / "runs" / job)
        assert model.num_timesteps == 512  # the stopped rollout was done again, not counted twice
    assert "| tiny_full | 1 |" in outputs[0] and "| tiny_none | 1 |" in outputs[0]


def test_a_worker_with_other_settings_is_refused_atstart(postgres, tmp_path, rows_dir, monkeypatch, capsys):
    url = postgres("settings")
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    out = tmp_path / "out"
    recorded = tiny_ablation(out)
    join_study(StorageSettings(url, "ablation", 1, GRACE_S), recorded)  # the study's first worker
    arguments = ablate(rows_dir, out, url, ["tiny_none"], ["0"])[3:]
    for extra, field, theirs, ours in (
        (["--timesteps", "2048"], "base.timesteps", 64, 2048),
        (["--episodes", "7"], "per_room_type", 1, 7),
        (["--imitation-episodes", "20"], "base.imitation", None, "{'episodes': 20"),
    ):
        begin = time.monotonic()
        assert main([*arguments, *extra]) == 2
        error = capsys.readouterr().err
        assert f"was started with {field}={theirs!r}, this worker has {field}={ours}" in error, error
        assert time.monotonic() - begin < 10 and not out.exists()  # nothing written, no job taken
    assert load_study(StorageSettings(url, "ablation")).get_trials() == []
    tune_settings = TuneSettings(TrainSettings(str(tmp_path), conf_file=str(TINY), timesteps=64), per_room_type=1)
    join_study(StorageSettings(url, "tune"), tune_settings)
    with pytest.raises(ValueError, match=r"base\.timesteps=64, this worker has base\.timesteps=128"):
        join_study(
            StorageSettings(url, "tune"),
            TuneSettings(TrainSettings(str(tmp_path / "b"), conf_file=str(TINY), timesteps=128), per_room_type=1),
        )
    join_study(
        StorageSettings(url, "tune"),
        replace(tune_settings, base=TrainSettings(str(tmp_path / "other"), conf_file=str(TINY), timesteps=64)),
    )  # folders may differ


def test_hostile_ablation_entries_are_refused_and_the_other_jobsfinish(
    postgres, tmp_path, rows_dir, monkeypatch, capsys
):
    url = postgres("hostile")
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    storage = StorageSettings(url, "ablation", 1, GRACE_S)
    settings = tiny_ablation(tmp_path / "out")
    study = join_study(storage, settings)
    hostile = (
        {"job": "tiny_none_seedx", "row": "tiny_none", "seed": "x"},
        {"job": "tiny_none_seed0", "row": ["tiny_none"], "seed": 0},
        {"job": "tiny_none_seed0", "row": "tiny_none"},
        {"job": "row_seed0", "row": "../../elsewhere/row", "seed": 0},
        {"job": "tiny_none_seed1099511627776", "row": "tiny_none", "seed": 2**40},
        {"job": "tiny_full_seed1", "row": "tiny_none", "seed": 0},
    )
    for attrs in hostile:
        study.enqueue_trial({}, user_attrs=attrs)
    fake = {"mean": {key: 0.987654 for key in ("sr", "spl", "sae", "sr_long", "spl_long", "sae_long", "collisions")}}
    study.add_trial(  # a finished job that no worker ran: its figures must not reach the table
        optuna.create_trial(
            state=TrialState.COMPLETE,
            value=0.987654,
            user_attrs={"job": "tiny_full_seed0", "row": "tiny_full", "seed": 0, "evaluation": fake},
        )
    )
    table = run_ablation_worker(settings, ["tiny_full", "tiny_none"], [0], storage)
    printed = capsys.readouterr().out
    for number in range(len(hostile)):
        assert f"Trial {number} failed: InvalidEntry: trial {number} of the study storage" in printed
    assert "98.77" not in table and "| tiny_full | 1 |" in table and "| tiny_none | 1 |" in table
    trials = load_study(storage).get_trials()
    assert [t.state for t in trials[: len(hostile)]] == [TrialState.FAIL] * len(hostile)
    assert sorted(
        t.user_attrs["job"] for t in trials if t.state == TrialState.COMPLETE and "worker" in t.user_attrs
    ) == [
        "tiny_full_seed0",
        "tiny_none_seed0",
    ]


def test_a_run_folder_of_other_settings_is_refused_and_kept(tmp_path, rows_dir, monkeypatch, capsys):
    """A job whose run folder holds another run (other steps) is failed with one line naming the field;
    the folder is left as it was, and the worker exits non-zero after the table."""
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    settings = tiny_ablation(tmp_path / "out")
    other = resolved_settings(replace(settings.job_settings(AblationJob("tiny_none", 0)), timesteps=4096))
    run_json = Path(other.run_dir) / "run.json"
    run_json.parent.mkdir(parents=True)
    run_json.write_text(other.to_json())
    storage = StorageSettings(str(tmp_path / "journal.log"), "ablation")
    with pytest.raises(ValueError, match=r"1 of 1 jobs not finished .*\['tiny_none_seed0'\]"):
        run_ablation_worker(settings, ["tiny_none"], [0], storage)
    assert "holds a run with timesteps=4096, this job has timesteps=64: refused" in capsys.readouterr().out
    assert run_json.read_text() == other.to_json() and sorted(p.name for p in run_json.parent.iterdir()) == ["run.json"]
    [trial] = load_study(storage).get_trials()
    assert trial.state == TrialState.FAIL and "timesteps=4096" in trial.user_attrs["error"]


def test_a_job_whose_run_folder_holds_its_interrupted_run_resumes_it(tmp_path, rows_dir, monkeypatch, capsys):
    """A job taken over after its worker stopped (its run.json and checkpoint in the folder, written with
    the env kwargs resolved) is resumed there, not refused as another run."""
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    settings = tiny_ablation(tmp_path / "out", timesteps=128, checkpoint_freq=64)
    job = settings.job_settings(AblationJob("tiny_none", 0))
    train(job, progress_bar=False)
    run = Path(job.run_dir)
    for path in (run / "model.zip", run / "checkpoints" / "model_128.zip"):  # stopped after 64 steps
        path.unlink()
    assert [path.name for path in checkpoints_newest_first(run / "checkpoints")] == ["model_64.zip"]
    run_ablation_worker(settings, ["tiny_none"], [0], StorageSettings(str(tmp_path / "journal.log"), "ablation"))
    assert "Resuming from" in capsys.readouterr().out
    assert load_run_model(job.run_dir)[0].num_timesteps == 128


def test_hostile_tune_entries_are_refused_and_the_worker_goes_on(tmp_path, capsys):
    storage = StorageSettings(str(tmp_path / "journal.log"), "tiny")
    fixed = {"n_steps": 64, "batch_size": 64, "n_epochs": 2, "features_dim": 64, "lstm_hidden_size": 32}
    settings = TuneSettings(
        TrainSettings(str(tmp_path / "runs"), conf_file=str(TINY), timesteps=64), per_room_type=1, fixed=fixed
    )
    study = tune(settings, storage, 1, sampler="random")
    config = tmp_path / "runs" / "tiny" / "trial_0" / "config.yml"
    before = config.read_text()
    study.enqueue_trial({"learning_rate": 0.5, "vf_coef": 100.0})  # outside the sampled ranges
    study.enqueue_trial({"learning_rate": 1e-4}, user_attrs={"run_folder": "trial_0"})  # another trial's folder
    study.enqueue_trial({"learning_rate": "x"})
    study.add_trial(
        optuna.create_trial(state=TrialState.COMPLETE, value=99.0, user_attrs={"run_dir": "x; touch pwned; echo"})
    )
    tune(settings, storage, 4, sampler="random")
    printed = capsys.readouterr().out
    assert "Trial 1 failed: InvalidEntry: queued trial 1: learning_rate=0.5 is outside its range" in printed
    assert "Trial 2 failed: InvalidEntry: trial 2 of the study storage names the run folder 'trial_0'" in printed
    assert "Trial 3 failed: InvalidEntry: queued trial 3: learning_rate='x'" in printed
    assert config.read_text() == before
    states = [t.state for t in load_study(storage).get_trials()]
    assert states == [TrialState.COMPLETE] + [TrialState.FAIL] * 3 + [TrialState.COMPLETE] * 2
    command = best_trial_command(settings, load_study(storage), "tiny")
    assert "touch" not in command and command.split(":")[0] in ("Best trial 0", "Best trial 4", "Best trial 5")
