"""``iomnav tune`` and ``iomnav ablate --storage``: Optuna studies in a shared storage, worked on by
any number of processes on any number of machines.

The storage is a database URL (``postgresql://user:password@host/db``: several machines) or a
journal file path (one machine). With a database, running trials send heartbeats: the trial of a
worker that dies is failed after ``grace_period`` seconds and queued again, and the next worker
resumes it from the checkpoints in its run folder (when run folders are on shared storage).

* Tuning: each trial samples PPO / RecurrentPPO hyperparameters (:func:`sample_hyperparameters`),
  writes them into a zoo config in its run folder (the base config's policy kwargs, IOM/NTMA
  extractor included, are kept), trains with :func:`~iomnav_sb3.training.trainer.train` and scores
  the val split with :func:`~iomnav_sb3.evaluation.evaluate` (SR or SPL).
* Ablation: every (row, seed) job is one enqueued trial whose objective is
  :func:`~iomnav_sb3.experiments.ablation.run_job`; each worker then writes the comparison table.
"""

from __future__ import annotations

import functools
import json
import os
import re
import socket
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy.exc
import yaml
from optuna.storages import JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback, fail_stale_trials
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState
from sqlalchemy.engine import make_url

from iomnav_sb3.evaluation import ModelAgent, evaluate
from iomnav_sb3.experiments.ablation import (
    EVALUATION_FILE,
    AblationJob,
    AblationSettings,
    job_result,
    jobs_for,
    run_job,
    write_comparison,
)
from iomnav_sb3.files import plain_name, write_text_atomic
from iomnav_sb3.training.trainer import TrainSettings, env_kwargs_of, train
from iomnav_sb3.training.zoo_config import load_zoo_config

CONNECT_TIMEOUT_S = 10
METRICS = ("sr", "spl")
TRIAL_CONFIG = "config.yml"
RUN_FOLDER_ATTR = "run_folder"
NO_TRAINER_EVAL = 2**62  # trials evaluate themselves (and report to Optuna), not through the trainer's callback
LIVE = (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE)
POLL_S = 5  # how often an idle ablation worker looks for jobs to take over


@dataclass(frozen=True)
class StorageSettings:
    """Where the study lives and how dead workers are detected (database storages only)."""

    storage: str
    study_name: str
    heartbeat_interval: int = 60
    grace_period: int = 180
    max_retry: int = 3

    @property
    def heartbeats(self) -> bool:
        """Only database storages have heartbeats."""
        return "://" in self.storage


def open_storage(settings: StorageSettings) -> optuna.storages.BaseStorage:
    """An ``RDBStorage`` (with heartbeats and retries) for a URL, else a journal file storage.

    Raises ``ValueError`` naming the URL for a malformed URL or an unreachable database (after
    ``CONNECT_TIMEOUT_S`` seconds).
    """
    if not settings.heartbeats:
        if re.match(r"[A-Za-z][\w+.-]+:", settings.storage):
            raise ValueError(
                f"Bad storage URL {settings.storage!r}: expected scheme://... such as "
                "postgresql://user:password@host:5432/database, or a journal file path."
            )
        path = Path(settings.storage)
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    try:
        url = make_url(settings.storage)
    except (sqlalchemy.exc.ArgumentError, ValueError) as error:
        raise ValueError(
            f"Bad storage URL {settings.storage!r} ({error}); expected e.g. "
            "postgresql://user:password@host:5432/database, or a journal file path."
        ) from None
    if url.drivername == "postgresql":  # SQLAlchemy >= 2.1 means psycopg 3 by it; we depend on psycopg2
        url = url.set(drivername="postgresql+psycopg2")
    shown = url.render_as_string(hide_password=True)
    connect_args = {"connect_timeout": CONNECT_TIMEOUT_S} if url.get_backend_name() in ("postgresql", "mysql") else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry = RetryHeartbeatStaleTrialCallback(max_retry=settings.max_retry)

        def connect() -> RDBStorage:
            return RDBStorage(
                url.render_as_string(hide_password=False),
                engine_kwargs={"pool_pre_ping": True, "connect_args": connect_args},
                heartbeat_interval=settings.heartbeat_interval,
                grace_period=settings.grace_period,
                heartbeat_stale_trial_callback=retry,
            )

        try:
            try:
                return connect()
            except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
                time.sleep(1.0)  # workers creating the tables of a new database at once collide: they exist now
                return connect()
        except (sqlalchemy.exc.NoSuchModuleError, sqlalchemy.exc.ArgumentError, ImportError) as error:
            raise ValueError(f"Bad storage URL {shown}: {error}") from None
        except sqlalchemy.exc.OperationalError as error:
            raise ValueError(
                f"Cannot reach the study database {shown} (timeout {CONNECT_TIMEOUT_S} s): {_reason(error)}. "
                "Start the server, create the database (createdb), check host, port, user and password, "
                "or pass a journal file path to work on one machine."
            ) from None
        except sqlalchemy.exc.SQLAlchemyError as error:
            raise ValueError(f"Cannot use the study database {shown}: {_reason(error)}.") from None


def _reason(error: sqlalchemy.exc.SQLAlchemyError) -> str:
    return str(getattr(error, "orig", None) or error).strip().splitlines()[0]


def load_study(settings: StorageSettings, **kwargs: Any) -> optuna.Study:
    """Create the study, or join it if another worker already has (``maximize``)."""
    return optuna.create_study(
        storage=open_storage(settings),
        study_name=settings.study_name,
        load_if_exists=True,
        direction="maximize",
        **kwargs,
    )


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def fail_dead_local_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Fail (and return) the running trials whose worker ran on this machine and no longer exists."""
    host, failed = socket.gethostname(), []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker_host, _, pid = str(trial.user_attrs.get("worker", "")).rpartition(":")
        if worker_host == host and pid.isdigit() and not _pid_alive(int(pid)):
            study.tell(trial.number, state=TrialState.FAIL)
            failed.append(trial)
    return failed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# -- tuning ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TuneSettings:
    """What every trial of a tuning study shares."""

    out_dir: str
    algo: str = "ppo_lstm"
    env_id: str = "ObjectNav-IOM-v0"
    conf_file: str | None = None  # None: <algo>.yml
    timesteps: int | None = None  # None: the config's n_timesteps
    n_envs: int | None = None
    vec_env: str = "dummy"
    seed: int = 0
    imitation: dict[str, Any] | None = None
    metric: str = "sr"
    per_room_type: int = 10
    repeats: int = 1
    n_evaluations: int = 1  # val evaluations per trial, reported to the pruner; the last is the score
    fixed: dict[str, Any] = field(default_factory=dict)  # parameters not to sample
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"Unknown metric {self.metric!r}; choose from {METRICS}.")
        if not 1 <= self.n_evaluations <= self.total_timesteps:
            raise ValueError(
                f"Need 1 <= n_evaluations <= timesteps, got {self.n_evaluations} and {self.total_timesteps}."
            )

    @property
    def config_file(self) -> str:
        return self.conf_file or f"{self.algo}.yml"

    @property
    def total_timesteps(self) -> int:
        return self.timesteps or load_zoo_config(self.config_file, self.env_id).n_timesteps


def sample_hyperparameters(trial: optuna.Trial, algo: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """PPO / RecurrentPPO hyperparameters: (algo kwargs, policy kwargs). Both are merged into the base
    config's, so the features extractor and its kwargs are kept."""
    algo_kwargs = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "n_steps": trial.suggest_categorical("n_steps", [64, 128, 256, 512]),
        "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256]),
        "n_epochs": trial.suggest_categorical("n_epochs", [2, 4, 8]),
        "gamma": trial.suggest_categorical("gamma", [0.95, 0.98, 0.99, 0.995]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98]),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-4, 0.05, log=True),
        "vf_coef": trial.suggest_float("vf_coef", 0.25, 1.0),
        "max_grad_norm": trial.suggest_categorical("max_grad_norm", [0.3, 0.5, 1.0, 2.0]),
    }
    policy_kwargs: dict[str, Any] = {
        "features_extractor_kwargs": {"features_dim": trial.suggest_categorical("features_dim", [64, 128, 256])}
    }
    if algo == "ppo_lstm":
        policy_kwargs["lstm_hidden_size"] = trial.suggest_categorical("lstm_hidden_size", [32, 64, 128])
    return algo_kwargs, policy_kwargs


def write_trial_config(settings: TuneSettings, params: dict[str, Any], run_dir: Path) -> Path:
    """``<run_dir>/config.yml``: the base zoo config entry with a trial's parameters; train from it
    with ``iomnav train --conf-file`` or ``python -m rl_zoo3.train --conf-file``."""
    algo_kwargs, policy_kwargs = sample_hyperparameters(optuna.trial.FixedTrial(params), settings.algo)
    base = load_zoo_config(settings.config_file, settings.env_id)
    merged = dict(base.algo_kwargs.get("policy_kwargs", {}))
    for key, value in policy_kwargs.items():
        merged[key] = {**merged.get(key, {}), **value} if isinstance(value, dict) else value
    try:
        text = yaml.safe_dump({settings.env_id: {**base.raw, **algo_kwargs, "policy_kwargs": merged}}, sort_keys=False)
    except yaml.representer.RepresenterError:
        raise ValueError(f"Tuning needs plain-value policy_kwargs in {settings.config_file}, got {merged}.") from None
    path = run_dir / TRIAL_CONFIG
    write_text_atomic(path, text)
    return path


def trial_train_settings(settings: TuneSettings, params: dict[str, Any], run_dir: str | Path) -> TrainSettings:
    """The training run of a trial (or of the best trial's parameters, in another folder)."""
    run_dir = Path(run_dir)
    return TrainSettings(
        run_dir=str(run_dir),
        algo=settings.algo,
        env_id=settings.env_id,
        conf_file=str(write_trial_config(settings, params, run_dir)),
        timesteps=settings.total_timesteps,
        n_envs=settings.n_envs,
        vec_env=settings.vec_env,
        seed=settings.seed,
        imitation=settings.imitation,
        eval_freq=NO_TRAINER_EVAL,
        eval_episodes_per_room_type=settings.per_room_type,
        checkpoint_freq=settings.total_timesteps // settings.n_evaluations,
        device=settings.device,
    )


def trial_run_dir(settings: TuneSettings, study_name: str, trial: optuna.Trial) -> Path:
    """``<out>/<study>/trial_<n>``: a retried trial (its worker died) inherits its original's user
    attributes, so it resumes in that folder; ``ValueError`` for a folder name in the shared storage
    that is not ``trial_<n>`` (it must not point outside ``--out``).

    :param settings: the study's settings (``out_dir``).
    :param study_name: the study's name, a plain folder name.
    :param trial: the trial to run.
    """
    folder = trial.user_attrs.get(RUN_FOLDER_ATTR, f"trial_{trial.number}")
    if not isinstance(folder, str) or not re.fullmatch(r"trial_\d+", folder):
        raise ValueError(
            f"Trial {trial.number} of the study storage names the run folder {folder!r}, not trial_<n>: refused "
            "(run folders stay inside --out)."
        )
    return Path(settings.out_dir) / plain_name(study_name, "--study-name") / folder


def tune_objective(settings: TuneSettings, study_name: str):
    """The objective: train the trial's run (in ``n_evaluations`` chunks, each reported, pruning
    allowed), return the val split's ``metric``."""

    def objective(trial: optuna.Trial) -> float:
        sample_hyperparameters(trial, settings.algo)
        trial.set_user_attr("worker", _worker())
        run_dir = trial_run_dir(settings, study_name, trial)
        trial.set_user_attr(RUN_FOLDER_ATTR, run_dir.name)
        trial.set_user_attr("run_dir", str(run_dir))  # shown to the user, never read back
        train_settings = trial_train_settings(settings, trial.params, run_dir)
        env_kwargs = env_kwargs_of(train_settings)
        for step in range(1, settings.n_evaluations + 1):
            chunk = replace(train_settings, timesteps=train_settings.timesteps * step // settings.n_evaluations)
            model = train(chunk, progress_bar=False)
            report = evaluate(
                functools.partial(ModelAgent, model, run_dir.name),
                "val",
                settings.per_room_type,
                settings.repeats,
                env_kwargs=env_kwargs,
            )
            score = report["mean"][settings.metric]
            trial.report(score, step)
            if step < settings.n_evaluations and trial.should_prune():
                raise optuna.TrialPruned()
        for key in ("sr", "spl", "sae"):
            trial.set_user_attr(key, report["mean"][key])
        return score

    return objective


def tune(
    settings: TuneSettings, storage: StorageSettings, n_trials: int, sampler: str = "tpe", pruner: str = "median"
) -> optuna.Study:
    """Run ``n_trials`` trials of the study in this worker (start as many workers as you like)."""
    samplers = {"tpe": lambda: optuna.samplers.TPESampler(n_startup_trials=5), "random": optuna.samplers.RandomSampler}
    pruners = {"median": lambda: optuna.pruners.MedianPruner(n_startup_trials=5), "none": optuna.pruners.NopPruner}
    if sampler not in samplers or pruner not in pruners:
        raise ValueError(f"Choose a sampler from {sorted(samplers)} and a pruner from {sorted(pruners)}.")
    base = samplers[sampler]()
    if settings.fixed:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            base = optuna.samplers.PartialFixedSampler(settings.fixed, base)
    study = load_study(storage, sampler=base, pruner=pruners[pruner]())
    study.optimize(tune_objective(settings, storage.study_name), n_trials=n_trials, gc_after_trial=True)
    return study


# -- distributed ablation -------------------------------------------------------------------------


def _job_of(trial: optuna.trial.FrozenTrial | optuna.Trial) -> AblationJob | None:
    attrs = trial.user_attrs
    return AblationJob(attrs["row"], int(attrs["seed"])) if "row" in attrs else None


def enqueue_jobs(study: optuna.Study, jobs: list[AblationJob]) -> list[AblationJob]:
    """Queue one trial per job that has no waiting, running or complete trial; returns those queued."""
    present = {_job_of(t) for t in study.get_trials(deepcopy=False, states=LIVE)}
    missing = [job for job in jobs if job not in present]
    for job in missing:
        study.enqueue_trial({}, user_attrs={"job": job.name, "row": job.row, "seed": job.seed})
    return missing


def ablation_objective(settings: AblationSettings, study: optuna.Study):
    """The objective: run the trial's job (SR is the value; SPL, SAE... are user attributes). A trial
    whose job another trial already holds (two workers enqueued it at once) is pruned, not run."""

    def objective(trial: optuna.Trial) -> float:
        job = _job_of(trial)
        if job is None:  # the queue ran dry between this worker's look and its pick: nothing to do
            trial.set_user_attr("idle", True)
            raise optuna.TrialPruned("no job left")
        holders = [t for t in study.get_trials(deepcopy=False, states=LIVE) if _job_of(t) == job]
        if any(t.state == TrialState.COMPLETE for t in holders) or min(t.number for t in holders) != trial.number:
            trial.set_user_attr("duplicate", True)
            raise optuna.TrialPruned(f"{job.name} is held by another trial")
        trial.set_user_attr("worker", _worker())
        report = run_job(settings, job)
        trial.set_user_attr("evaluation", {k: v for k, v in report.items() if k != "runs"})
        return report["mean"]["sr"]

    return objective


def take_over_dead_workers(study: optuna.Study, storage: StorageSettings) -> None:
    """Queue again the jobs of dead workers: those whose heartbeat stopped (database storage), or, on a
    journal file (one machine, no heartbeats), those whose worker process no longer exists."""
    if storage.heartbeats:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            fail_stale_trials(study)  # the storage's retry callback queues them
    else:
        enqueue_jobs(study, [job for job in map(_job_of, fail_dead_local_trials(study)) if job is not None])


def run_ablation_worker(settings: AblationSettings, rows: list[str], seeds: list[int], storage: StorageSettings) -> str:
    """Queue the jobs missing from the study, run queued jobs until none is waiting or running (taking
    over those of dead workers), then write the comparison table. A job that raises is left failed
    (the worker goes on; a rerun queues it again)."""
    jobs = jobs_for(rows, seeds)
    for job in jobs:
        settings.job_settings(job)  # unknown rows fail here, before anything is queued
    study = load_study(storage)
    take_over_dead_workers(study, storage)
    queued = enqueue_jobs(study, jobs)
    print(f"Study {storage.study_name!r}: queued {len(queued)} of {len(jobs)} jobs.")
    objective = ablation_objective(settings, study)
    while True:
        ours = [
            t
            for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING))
            if _job_of(t) in jobs
        ]
        if any(t.state == TrialState.WAITING for t in ours):
            study.optimize(objective, n_trials=1, catch=(Exception,))
        elif ours:  # running in other workers: wait, in case one dies
            time.sleep(min(POLL_S, storage.heartbeat_interval))
            take_over_dead_workers(study, storage)
        else:
            break
    _write_missing_results(settings, study, jobs)
    unfinished = [job.name for job in jobs if job_result(settings, job) is None]
    if unfinished:
        print(f"Not finished (failed; rerun to retry): {unfinished}")
    return write_comparison(settings, rows, seeds)


def _write_missing_results(settings: AblationSettings, study: optuna.Study, jobs: list[AblationJob]) -> None:
    """Copy the evaluations of jobs that ran on other machines from the study into their run folders
    (a no-op when run folders are shared), so every worker writes the complete table."""
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        job = _job_of(trial)
        if job in jobs and job_result(settings, job) is None and "evaluation" in trial.user_attrs:
            write_text_atomic(
                Path(settings.job_settings(job).run_dir) / EVALUATION_FILE,
                json.dumps(trial.user_attrs["evaluation"], indent=1),
            )
