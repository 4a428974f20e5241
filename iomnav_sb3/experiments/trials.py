"""A sweep worker's trials: who runs one (``host:pid``), the heartbeat lease that tells a worker when
its trial may have been given to another, telling a result only while the trial is still this
worker's, and the checks of what the storage holds about a trial or its run folder.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from iomnav_sb3.experiments.storage import CONNECT_TIMEOUT_S, MACHINE_FIELDS, RetryingStorage, StorageSettings
from iomnav_sb3.training.trainer import TrainSettings, read_settings, resolved_settings

ERROR_ATTR = "error"  # why a worker failed a trial; a trial failed without it was stale (its retry is queued)
MAX_PID = 2**22  # Linux's largest process id


class InvalidEntry(ValueError):
    """A trial read from the shared storage holds something this worker refuses to act on."""


def refuse_other_run(settings: TrainSettings, free: tuple[str, ...] = ()) -> None:
    """``ValueError`` naming the first field in which the run stored in ``settings.run_dir`` differs
    from ``settings`` (besides :data:`MACHINE_FIELDS` and ``free``), before anything is written there:
    a job of a study trains only a folder of that study's settings.

    :param settings: the run about to train.
    :param free: fields that may differ (a tuning trial extends ``timesteps`` chunk by chunk).
    """
    stored = read_settings(Path(settings.run_dir))
    if stored is None:
        return
    ours, theirs = asdict(resolved_settings(settings)), asdict(stored)
    for name in ours:
        if name not in (*MACHINE_FIELDS, *free) and ours[name] != theirs[name]:
            raise ValueError(
                f"{settings.run_dir} holds a run with {name}={theirs[name]!r}, this job has {name}={ours[name]!r}: refused"
            )


def worker_name() -> str:
    """``host:pid``, this process's name in the ``worker`` attribute of the trials it runs."""
    return f"{socket.gethostname()}:{os.getpid()}"


def fail_dead_local_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Fail (and return) the running trials whose worker ran on this machine and no longer exists."""
    host, failed = socket.gethostname(), []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker_host, _, pid = str(trial.user_attrs.get("worker", "")).rpartition(":")
        if worker_host == host and pid.isdigit() and int(pid) <= MAX_PID and not _pid_alive(int(pid)):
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


class LeaseLost(Exception):
    """This worker could not send its trial's heartbeat for so long that another may take it over."""


class Heartbeat:
    """Beats for a running trial every ``heartbeat_interval`` seconds in a thread that outlives
    database errors; :meth:`check` raises :class:`LeaseLost` once no beat went through for
    :attr:`StorageSettings.lease_s` seconds. A journal storage has no heartbeats: never lost.

    :param study: the study of the trial.
    :param trial_id: the trial's storage id.
    :param settings: the heartbeat interval and grace period.
    """

    def __init__(self, study: optuna.Study, trial_id: int, settings: StorageSettings) -> None:
        self.storage = study._storage if isinstance(study._storage, RetryingStorage) else None
        self.trial_id, self.settings = trial_id, settings
        self.last = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{trial_id}", daemon=True)

    def __enter__(self) -> Heartbeat:
        if self.storage is not None:
            self.storage.call(
                self.storage.inner.record_heartbeat, self.trial_id
            )  # a trial with no beat never looks dead
            self.last = time.monotonic()
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=CONNECT_TIMEOUT_S + 5)

    def _run(self) -> None:
        while not self._stop.wait(self.settings.heartbeat_interval):
            try:
                self.storage.attempt(self.storage.inner.record_heartbeat, self.trial_id)
            except Exception:  # noqa: S112 (reported by the storage; the next beat tries again)
                continue
            self.last = time.monotonic()

    @property
    def silent_s(self) -> float:
        """Seconds since the last beat that went through."""
        return time.monotonic() - self.last

    def check(self) -> None:
        """``LeaseLost`` once the trial may have been given to another worker."""
        if self.storage is not None and self.silent_s > self.settings.lease_s:
            raise LeaseLost(
                f"no heartbeat reached the study database for {self.silent_s:.0f} s "
                f"(another worker may take the trial over after {self.settings.grace_period} s)"
            )


def still_owned(study: optuna.Study, trial: optuna.Trial, heartbeat: Heartbeat) -> bool:
    """Whether this worker may still tell ``trial``'s result: its heartbeat kept the lease and the
    storage still has the trial running (no other worker failed it meanwhile)."""
    try:
        heartbeat.check()
    except LeaseLost:
        return False
    return study._storage.get_trial(trial._trial_id).state == TrialState.RUNNING


def run_owned_trial(
    study: optuna.Study, settings: StorageSettings, objective: Callable[[optuna.Trial, Heartbeat], float]
) -> optuna.trial.FrozenTrial | None:
    """Ask for a trial, run ``objective`` on it while its heartbeat beats, and tell the result only if
    this worker still owns the trial. An exception fails the trial with one line naming it (the worker
    goes on); a lost lease leaves it to the worker that takes it over. Returns the trial as told, or
    None when its result was not told.

    :param study: the study.
    :param settings: heartbeat interval and grace period.
    :param objective: ``(trial, heartbeat) -> value``; it calls ``heartbeat.check()`` at its checkpoints.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Heartbeat of storage is supposed to be used with Study.optimize")
        trial = study.ask()  # this function beats for it
    with Heartbeat(study, trial._trial_id, settings) as heartbeat:
        state, value = TrialState.COMPLETE, None
        try:
            value = objective(trial, heartbeat)
        except optuna.TrialPruned:
            state = TrialState.PRUNED
        except LeaseLost as error:
            print(f"Trial {trial.number}: {error}: stopped, left to the worker that takes it over.", flush=True)
            return None
        except (KeyboardInterrupt, SystemExit):
            trial.set_user_attr(ERROR_ATTR, "interrupted")
            study.tell(trial, state=TrialState.FAIL)
            raise
        except Exception as error:
            print(f"Trial {trial.number} failed: {type(error).__name__}: {error}", flush=True)
            trial.set_user_attr(ERROR_ATTR, f"{type(error).__name__}: {error}"[:1000])
            state = TrialState.FAIL
        if not still_owned(study, trial, heartbeat):
            print(f"Trial {trial.number} was taken over by another worker: its result is not told.", flush=True)
            return None
        try:
            study.tell(trial, value, state=state, skip_if_finished=True)
        except optuna.exceptions.UpdateFinishedTrialError:  # told already: a retried call whose first try went through
            pass
        return study._storage.get_trial(trial._trial_id)
