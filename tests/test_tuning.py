"""Distributed tuning and ablation on Optuna: a real PostgreSQL server on loopback, worker
subprocesses sharing one study, a worker killed mid-job, storage errors."""

import os
import signal
import socket
import subprocess
import sys
import time

import optuna
import pytest
from optuna.trial import TrialState
from sweeps import (
    FAST,
    GRACE_S,
    TINY,
    WORKER_TIMEOUT_S,
    ablate,
    finish,
    free_port,
    start,
    tiny_ablation,
    wait_for,
)

from iomnav_sb3.cli import main
from iomnav_sb3.experiments import ablation
from iomnav_sb3.experiments.ablation import AblationJob, AblationSettings
from iomnav_sb3.experiments.ablation_worker import enqueue_jobs, run_ablation_worker, take_over_dead_workers
from iomnav_sb3.experiments.storage import StorageSettings, load_study, open_storage
from iomnav_sb3.experiments.tuning import TuneSettings, trial_train_settings
from iomnav_sb3.policies import IOMNavExtractor
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, train


def test_two_tune_workers_share_a_study(postgres, tmp_path):
    url = postgres("tune")
    command = [
        "iomnav",
        "tune",
        "--conf-file",
        str(TINY),
        "--timesteps",
        "64",
        "--imitation-episodes",
        "0",
        "--episodes",
        "1",
        "--n-trials",
        "2",
        "--n-evaluations",
        "2",
        "--metric",
        "spl",
        "--out",
        str(tmp_path / "runs"),
        "--storage",
        url,
        "--study-name",
        "tiny",
        "--heartbeat-interval",
        "5",
        *FAST,
    ]
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    outputs = finish([start(command, log) for log in logs], logs)
    assert all("Best trial" in output for output in outputs)

    study = optuna.load_study(study_name="tiny", storage=open_storage(StorageSettings(url, "tiny")))
    trials = study.get_trials()
    assert len(trials) == 4 and all(t.state == TrialState.COMPLETE for t in trials)
    workers = [t.user_attrs["worker"] for t in trials]
    assert len(set(workers)) == 2 and all(workers.count(w) == 2 for w in workers)  # 2 trials each, none twice
    assert sorted(t.user_attrs["run_dir"] for t in trials) == sorted(
        str(tmp_path / "runs" / "tiny" / f"trial_{t.number}") for t in trials
    )
    assert all(sorted(t.intermediate_values) == [1, 2] and t.value == t.user_attrs["spl"] for t in trials)
    assert len({t.params["learning_rate"] for t in trials}) == 4 and all(t.params["n_steps"] == 64 for t in trials)

    best = study.best_trial
    model, _, _ = load_run_model(best.user_attrs["run_dir"])
    assert isinstance(model.policy.features_extractor, IOMNavExtractor)
    settings = TuneSettings(TrainSettings(str(tmp_path), conf_file=str(TINY), timesteps=64), per_room_type=1)
    rebuilt = train(trial_train_settings(settings, best.params, tmp_path / "best"), progress_bar=False)
    assert rebuilt.lr_schedule(1.0) == best.params["learning_rate"] and rebuilt.n_steps == 64
    assert rebuilt.policy.lstm_actor.hidden_size == 32 and rebuilt.policy.features_extractor.features_dim == 64


def test_two_ablation_workers_run_each_job_once(postgres, tmp_path, rows_dir, monkeypatch, capsys):
    url = postgres("ablation")
    command = ablate(rows_dir, tmp_path / "out", url, ["tiny_full", "tiny_none"], ["0", "1"], "--eval-freq", "32")
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    gate = tmp_path / "gate"  # each job waits at its first checkpoint until both workers hold a job
    workers = [start(command, log, gate) for log in logs]
    study = load_study(StorageSettings(url, "ablation"))

    def both_holding_a_job() -> bool:
        running = study.get_trials(states=(TrialState.RUNNING,))
        return len({t.user_attrs.get("worker") for t in running} - {None}) == 2

    wait_for(both_holding_a_job, workers, logs)
    gate.touch()
    outputs = finish(workers, logs)

    done = [t for t in study.get_trials() if t.state == TrialState.COMPLETE]
    assert sorted(t.user_attrs["job"] for t in done) == [
        "tiny_full_seed0",
        "tiny_full_seed1",
        "tiny_none_seed0",
        "tiny_none_seed1",
    ]
    assert not [t for t in study.get_trials() if t.state in (TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING)]
    assert len({t.user_attrs["worker"] for t in done}) == 2  # both workers took jobs
    table = (tmp_path / "out" / "comparison.md").read_text()
    assert all(table in output for output in outputs)  # each worker printed the full table
    assert "| tiny_full | 2 |" in table and "| tiny_none | 2 |" in table

    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)  # a rerun, in this process
    settings = tiny_ablation(tmp_path / "out", eval_freq=32, checkpoint_freq=32)
    assert (
        run_ablation_worker(settings, ["tiny_full", "tiny_none"], [0, 1], StorageSettings(url, "ablation", 1, GRACE_S))
        == table
    )
    assert "queued 0 of 4 jobs" in capsys.readouterr().out
    assert len(study.get_trials()) == len(load_study(StorageSettings(url, "ablation")).get_trials())


def test_killed_worker_job_is_retried_by_another(postgres, tmp_path, rows_dir):
    url = postgres("killed")
    out = tmp_path / "out"
    command = ablate(rows_dir, out, url, ["tiny_full"], ["0"], "--timesteps", "512", "--eval-freq", "128")
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    gate = tmp_path / "gate"  # the job waits at its first checkpoint until its worker is killed
    workers = [start(command, log, gate) for log in logs]
    study = load_study(StorageSettings(url, "ablation"))
    checkpoints = out / "runs" / "tiny_full_seed0" / "checkpoints"
    holders = []

    def holder_saved_a_checkpoint() -> bool:  # a worker runs the job and has saved a checkpoint
        running = [t.user_attrs.get("worker", "") for t in study.get_trials(states=(TrialState.RUNNING,))]
        if running and list(checkpoints.glob("model_*[0-9].zip")):
            holders.extend(w for w in workers if running[0].endswith(f":{w.pid}"))
        return bool(holders)

    wait_for(holder_saved_a_checkpoint, workers, logs)
    holder = holders[0]
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    gate.touch()
    [survivor] = [w for w in workers if w is not holder]
    [output] = finish([survivor], [logs[workers.index(survivor)]])

    trials = load_study(StorageSettings(url, "ablation")).get_trials()
    [failed] = [t for t in trials if t.state == TrialState.FAIL]
    [done] = [t for t in trials if t.state == TrialState.COMPLETE]
    assert (
        done.system_attrs["failed_trial"] == failed.number and done.user_attrs["worker"] != failed.user_attrs["worker"]
    )
    # Workers that start at once may both queue the job (one copy yields), or pick just after the queue ran dry.
    others = [t for t in trials if t not in (failed, done)]
    assert all(t.state == TrialState.PRUNED and ("duplicate" in t.user_attrs or "idle" in t.user_attrs) for t in others)
    assert "Resuming from" in output and "| tiny_full | 1 |" in output
    model, _, _ = load_run_model(out / "runs" / "tiny_full_seed0")
    assert model.num_timesteps >= 512


def test_journal_storage_requeues_jobs_of_dead_local_workers(tmp_path):
    """A journal file has no heartbeats: a job whose worker process is gone is queued again."""
    storage = StorageSettings(str(tmp_path / "journal.log"), "jobs")
    settings = AblationSettings(TrainSettings(str(tmp_path / "out")))
    study = load_study(storage)
    jobs = [AblationJob("full", 0), AblationJob("full", 1)]
    assert enqueue_jobs(study, jobs, settings) == jobs and enqueue_jobs(study, jobs, settings) == []
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    trial = study.ask()  # the worker popped a job, then was killed
    trial.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}")
    alive = study.ask()
    alive.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
    take_over_dead_workers(study, storage, settings)
    states = [(t.state, t.user_attrs["job"]) for t in study.get_trials()]
    assert states == [
        (TrialState.FAIL, trial.user_attrs["job"]),
        (TrialState.RUNNING, alive.user_attrs["job"]),
        (TrialState.WAITING, trial.user_attrs["job"]),
    ]
    assert enqueue_jobs(study, jobs, settings) == []


def test_storage_errors_are_clear_and_quick(tmp_path, capsys):
    port = free_port()
    begin = time.monotonic()
    with pytest.raises(
        ValueError,
        match=rf"Cannot reach the study database postgresql\+psycopg2://u:\*\*\*@127.0.0.1:{port}/db .*createdb",
    ):
        open_storage(StorageSettings(f"postgresql://u:secret@127.0.0.1:{port}/db", "s"))
    assert time.monotonic() - begin < 15
    for bad in ("postgresql:/u@host/db", "nosuchdb://host/db", "postgresql://u@host:port/db"):
        with pytest.raises(ValueError, match="Bad storage URL"):
            open_storage(StorageSettings(bad, "s"))
    assert main(["tune", "--storage", "postgresql:/u@host/db", "--timesteps", "64"]) == 2
    assert "Bad storage URL 'postgresql:/u@host/db'" in capsys.readouterr().err
    assert main(["ablate", "--rows", "nope", "--storage", str(tmp_path / "journal.log")]) == 2
    assert "Unknown ablation row 'nope'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="metric"):
        TuneSettings(TrainSettings(str(tmp_path), timesteps=64), metric="reward")


def test_rl_zoo3_optimize_keeps_the_extractor_class_but_not_its_kwargs(tmp_path, rows_dir):
    """rl_zoo3 -optimize on our storage: its ppo_lstm sampler replaces policy_kwargs, so the
    IOMLstmPolicy defaults give IOM + NTMA even for a row without obstacle memory (see docs/distributed.md)."""
    journal = str(tmp_path / "zoo.log")  # rl_zoo3 takes a journal file by its .log suffix
    study = load_study(StorageSettings(journal, "zoo"))
    study.enqueue_trial(
        {  # small values, so the trial takes seconds
            "batch_size_pow": 6,
            "n_steps_pow": 6,
            "one_minus_gamma": 0.01,
            "one_minus_gae_lambda": 0.05,
            "learning_rate": 3e-4,
            "ent_coef": 0.01,
            "clip_range": 0.2,
            "n_epochs": 1,
            "max_grad_norm": 0.5,
            "net_arch": "tiny",
            "activation_fn": "tanh",
        }
    )
    zoo = subprocess.run(
        [
            sys.executable,
            "-m",
            "rl_zoo3.train",
            "--algo",
            "ppo_lstm",
            "--env",
            "ObjectNav-IOM-v0",
            "--gym-packages",
            "iomnav_sb3",
            "--conf-file",
            str(rows_dir / "tiny_none.yml"),
            "-optimize",
            "--storage",
            journal,
            "--study-name",
            "zoo",
            "--n-trials",
            "1",
            "-n",
            "64",
            "--n-evaluations",
            "1",
            "--eval-episodes",
            "1",
            "--num-threads",
            "1",
            "--optimization-log-path",
            str(tmp_path / "trials"),
            "-f",
            str(tmp_path / "logs"),
        ],
        capture_output=True,
        text=True,
        timeout=WORKER_TIMEOUT_S,
    )
    # rl_zoo3 writes a CSV report at the end, which needs pandas (not a dependency of ours).
    assert zoo.returncode == 0 or "pandas" in zoo.stderr.splitlines()[-1], zoo.stderr[-3000:]
    assert [t.state for t in load_study(StorageSettings(journal, "zoo")).get_trials()] == [TrialState.COMPLETE]
    from sb3_contrib import RecurrentPPO

    policy = RecurrentPPO.load(tmp_path / "trials" / "trial_0" / "best_model.zip", device="cpu").policy
    assert isinstance(policy.features_extractor, IOMNavExtractor)
    assert type(policy.features_extractor.obstacle_memory).__name__ == "EgocentricIOMEncoder"  # the row asked for none
    assert policy.lstm_actor.hidden_size == 64 and policy.net_arch == {"pi": [64], "vf": [64]}  # not the row's 32
