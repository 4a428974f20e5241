"""``iomnav ablate --storage``: every (row, seed) job of the ablation is one enqueued trial of an
Optuna study (:mod:`.storage`) whose objective is :func:`~iomnav_sb3.experiments.ablation.run_job`;
any number of workers run them, and each writes the comparison table from the run folders it sees.

A trial's job is read from the storage as data and checked (a row of the registry, a whole seed in
range, its name): one that is not is failed with a line naming it, and the other jobs go on.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import optuna
from optuna.storages import fail_stale_trials
from optuna.trial import TrialState

from iomnav_sb3.experiments.ablation import (
    AblationJob,
    AblationSettings,
    available_rows,
    job_result,
    jobs_for,
    run_job,
    write_comparison,
)
from iomnav_sb3.experiments.storage import StorageSettings, join_study
from iomnav_sb3.experiments.trials import (
    ERROR_ATTR,
    Heartbeat,
    InvalidEntry,
    fail_dead_local_trials,
    refuse_other_run,
    run_owned_trial,
    worker_name,
)

LIVE = (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE)
POLL_S = 5  # how often an idle ablation worker looks for jobs to take over
MAX_SEED = 2**32 - 1  # numpy's largest seed


def job_of(trial: optuna.trial.FrozenTrial | optuna.Trial) -> AblationJob | None:
    """The trial's job, None for a trial that holds none; ``InvalidEntry`` naming the trial when its
    attributes are not a job of the registry's rows with a whole seed in [0, 2**32 - 1]."""
    attrs = trial.user_attrs
    if not any(key in attrs for key in ("job", "row", "seed")):
        return None
    row, seed = attrs.get("row"), attrs.get("seed")
    if not isinstance(row, str) or row not in available_rows():
        raise InvalidEntry(
            f"trial {trial.number} of the study storage names the row {row!r}: not one of {available_rows()}"
        )
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise InvalidEntry(
            f"trial {trial.number} of the study storage has seed {seed!r}: not a whole number in [0, {MAX_SEED}]"
        )
    job = AblationJob(row, seed)
    if attrs.get("job") != job.name:
        raise InvalidEntry(
            f"trial {trial.number} of the study storage names the job {attrs.get('job')!r}, not {job.name!r}"
        )
    return job


def _valid_job(trial: optuna.trial.FrozenTrial) -> AblationJob | None:
    """:func:`job_of`, None for an invalid entry (it is refused when a worker picks it)."""
    try:
        return job_of(trial)
    except InvalidEntry:
        return None


def finished_here(settings: AblationSettings, job: AblationJob) -> bool:
    """Whether the job's run folder holds its evaluation (a damaged one counts as not finished)."""
    try:
        return job_result(settings, job) is not None
    except ValueError:
        return False


def enqueue_jobs(study: optuna.Study, jobs: list[AblationJob], settings: AblationSettings) -> list[AblationJob]:
    """Queue one trial per job that has no waiting or running trial and is not finished (complete in
    the study and its evaluation in its run folder); returns those queued."""
    present = set()
    for trial in study.get_trials(deepcopy=False, states=LIVE):
        job = _valid_job(trial)
        if job is not None and (trial.state != TrialState.COMPLETE or finished_here(settings, job)):
            present.add(job)
    missing = [job for job in jobs if job not in present]
    for job in missing:
        study.enqueue_trial({}, user_attrs={"job": job.name, "row": job.row, "seed": job.seed})
    return missing


def ablation_objective(settings: AblationSettings, study: optuna.Study):
    """The objective: run the trial's job (SR is the value; SPL, SAE... are user attributes, shown
    only). A trial whose job another trial already holds (two workers enqueued it at once) is pruned."""

    def objective(trial: optuna.Trial, heartbeat: Heartbeat) -> float:
        job = job_of(trial)
        if job is None:  # the queue ran dry between this worker's look and its pick: nothing to do
            trial.set_user_attr("idle", True)
            raise optuna.TrialPruned("no job left")
        holders = [t for t in study.get_trials(deepcopy=False, states=LIVE) if _valid_job(t) == job]
        held = [t for t in holders if t.state != TrialState.COMPLETE and t.number < trial.number]
        if held or finished_here(settings, job):
            trial.set_user_attr("duplicate", True)
            raise optuna.TrialPruned(f"{job.name} is held by another trial")
        trial.set_user_attr("worker", worker_name())
        refuse_other_run(settings.job_settings(job))
        report = run_job(settings, job, stop_check=heartbeat.check)
        trial.set_user_attr("evaluation", {k: v for k, v in report.items() if k != "runs"})
        return report["mean"]["sr"]

    return objective


def _awaiting_retry(
    trials: list[optuna.trial.FrozenTrial], jobs: list[AblationJob], max_retry: int
) -> list[AblationJob]:
    """Those of ``jobs`` whose latest trial was failed as stale and is about to be queued again (failing
    it and queueing its retry are two storage calls, by whichever worker failed it)."""
    latest: dict[AblationJob, optuna.trial.FrozenTrial] = {}
    for trial in trials:
        job = _valid_job(trial)
        if job in jobs and (job not in latest or trial.number > latest[job].number):
            latest[job] = trial
    return [
        job
        for job, t in latest.items()
        if t.state == TrialState.FAIL
        and ERROR_ATTR not in t.user_attrs
        and len(t.system_attrs.get("retry_history", [])) < max_retry
    ]


def take_over_dead_workers(study: optuna.Study, storage: StorageSettings, settings: AblationSettings) -> None:
    """Queue again the jobs of dead workers: those whose heartbeat stopped (database storage), or, on a
    journal file (one machine, no heartbeats), those whose worker process no longer exists."""
    if storage.heartbeats:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            fail_stale_trials(study)  # the storage's retry callback queues them
    else:
        dead = [job for job in map(_valid_job, fail_dead_local_trials(study)) if job is not None]
        enqueue_jobs(study, dead, settings)


def run_ablation_worker(settings: AblationSettings, rows: list[str], seeds: list[int], storage: StorageSettings) -> str:
    """Join the study (refused, before anything is written, when its settings differ from these),
    queue the jobs missing from it, run queued jobs until none is waiting or running (taking over
    those of dead workers), then write the comparison table from the run folders. A job that raises
    is left failed with one line (the worker goes on; a rerun queues it again); ``ValueError`` after
    the table when some job is not finished."""
    jobs = jobs_for(rows, seeds)
    for job in jobs:
        settings.job_settings(job)  # unknown rows fail here, before anything is queued
    study = join_study(storage, settings)
    take_over_dead_workers(study, storage, settings)
    queued = enqueue_jobs(study, jobs, settings)
    print(f"Study {storage.study_name!r}: queued {len(queued)} of {len(jobs)} jobs.", flush=True)
    objective = ablation_objective(settings, study)
    retry_wait_since = None
    while True:
        trials = study.get_trials(deepcopy=False)
        ours = [t for t in trials if t.state in (TrialState.WAITING, TrialState.RUNNING) and _valid_job(t) in jobs]
        if any(t.state == TrialState.WAITING for t in ours):
            run_owned_trial(study, storage, objective)
            retry_wait_since = None
            continue
        awaiting = _awaiting_retry(trials, jobs, storage.max_retry)
        if awaiting and not ours:
            retry_wait_since = retry_wait_since or time.monotonic()
            if time.monotonic() - retry_wait_since > storage.grace_period:
                # the worker that failed them died in between, or is still waiting for the database to
                # queue them: queue them here (a job queued twice runs once: the second trial is pruned)
                enqueue_jobs(study, awaiting, settings)
                retry_wait_since = None
                continue
        if ours or awaiting:  # running in other workers (wait, in case one dies), or being queued again
            time.sleep(min(POLL_S, storage.heartbeat_interval))
            take_over_dead_workers(study, storage, settings)
        else:
            break
    table = write_comparison(settings, rows, seeds)
    done = {_valid_job(t) for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))}
    elsewhere = [job.name for job in jobs if job in done and not finished_here(settings, job)]
    if elsewhere:
        print(f"Finished by workers whose run folders are not in {Path(settings.base.run_dir)}: {elsewhere}")
    unfinished = [job.name for job in jobs if job not in done]
    if unfinished:
        print(table)
        raise ValueError(f"{len(unfinished)} of {len(jobs)} jobs not finished (failed; rerun to retry): {unfinished}")
    return table
