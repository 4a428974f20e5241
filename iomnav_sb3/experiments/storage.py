"""The study storage shared by sweep workers: opening it, riding out database outages, and one
settings record per study (the trials themselves: :mod:`.trials`).

The storage is a database URL (``postgresql://user:password@host/db``: several machines) or a
journal file path (one machine). With a database, running trials send heartbeats: the trial of a
worker that stops beating is failed after ``grace_period`` seconds and queued again (at most
``max_retry`` times), and the next worker resumes it from the checkpoints in its run folder.
"""

from __future__ import annotations

import abc
import hashlib
import json
import re
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import optuna
import sqlalchemy.exc
from optuna.storages import BaseStorage, JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal import JournalFileBackend
from sqlalchemy.engine import make_url

from iomnav_sb3.training.zoo_config import resolve_config_path

T = TypeVar("T")
CONNECT_TIMEOUT_S = 10
RETRY_MAX_WAIT_S = 10.0  # the longest pause between two tries of a storage call
SETTINGS_ATTR = "settings"  # the study's settings, recorded by its first worker
MACHINE_FIELDS = ("out_dir", "run_dir", "device", "torch_threads")  # settings each worker chooses for itself
SETTINGS_WAIT_S = 5.0  # how long a joining worker waits for the creator to record them
# Errors of a database that is down or unreachable: the call is tried again. Anything else is not.
TRANSIENT = (
    sqlalchemy.exc.OperationalError,
    sqlalchemy.exc.InterfaceError,
    sqlalchemy.exc.DisconnectionError,
    sqlalchemy.exc.TimeoutError,
)


@dataclass(frozen=True)
class StorageSettings:
    """Where the study lives, how dead workers are detected (database storages only) and how long a
    worker waits for a database that went away."""

    storage: str
    study_name: str
    heartbeat_interval: int = 60
    grace_period: int = 180
    max_retry: int = 3
    outage_patience: int = 600  # seconds a storage call keeps retrying before the worker gives up

    def __post_init__(self) -> None:
        if self.grace_period <= self.heartbeat_interval:
            raise ValueError(
                f"--grace-period ({self.grace_period} s) must exceed --heartbeat-interval ({self.heartbeat_interval} s), "
                "or every running trial would look dead between two beats."
            )

    @property
    def heartbeats(self) -> bool:
        """Only database storages have heartbeats."""
        return "://" in self.storage

    @property
    def lease_s(self) -> float:
        """How long a worker may go without a successful heartbeat and still own its trial: one beat
        less than the grace period, so that it stops before any other worker may take the trial over."""
        return float(self.grace_period - self.heartbeat_interval)


def _transient(error: BaseException) -> bool:
    """Whether ``error`` (or what caused it: Optuna wraps SQLAlchemy's errors) says the database is unreachable."""
    while error is not None:
        if isinstance(error, TRANSIENT) or getattr(error, "connection_invalidated", False):
            return True
        error = error.__cause__ or error.__context__
    return False


def _reason(error: BaseException) -> str:
    while error.__cause__ is not None:
        error = error.__cause__
    lines = str(getattr(error, "orig", None) or error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


class _RetryingStorage(BaseStorage, BaseHeartbeat):
    """A database storage whose calls are tried again, with back-off, while the database is
    unreachable (up to ``patience`` seconds); one line is printed when an outage begins and one when
    it ends."""

    def __init__(self, inner: RDBStorage, shown: str, patience: float) -> None:
        self.inner, self.shown, self.patience = inner, shown, patience
        self._lock = threading.Lock()
        self._down_since: float | None = None

    def attempt(self, method: Callable[..., T], *args: Any) -> T:
        """One try of ``method(*args)``: a transient error is reported (once per outage) and raised."""
        try:
            result = method(*args)
        except Exception as error:
            if _transient(error):
                self._report_down(error)
            raise
        self._report_up()
        return result

    def call(self, method: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``method(*args, **kwargs)``, tried again while the database is unreachable; ``ValueError``
        naming the URL once ``patience`` seconds have passed."""
        begin, pause = time.monotonic(), 0.5
        while True:
            try:
                return self.attempt(lambda: method(*args, **kwargs))
            except Exception as error:
                waited = time.monotonic() - begin
                if not _transient(error):
                    raise
                if waited >= self.patience:
                    raise ValueError(
                        f"study database unreachable for {waited:.0f} s, giving up: {self.shown} ({_reason(error)}). "
                        "Start the server again, then rerun this worker: it resumes where it stopped."
                    ) from None
                time.sleep(min(pause, self.patience - waited))
                pause = min(2 * pause, RETRY_MAX_WAIT_S)

    def _report_down(self, error: BaseException) -> None:
        with self._lock:
            if self._down_since is None:
                self._down_since = time.monotonic()
                print(
                    f"study database unreachable, retrying: {self.shown}, up to {self.patience:.0f} s ({_reason(error)})",
                    flush=True,
                )

    def _report_up(self) -> None:
        if self._down_since is None:
            return
        with self._lock:
            if self._down_since is not None:
                print(f"study database reachable again after {time.monotonic() - self._down_since:.0f} s", flush=True)
                self._down_since = None


def _retried(name: str) -> Callable[..., Any]:
    def method(self: _RetryingStorage, *args: Any, **kwargs: Any) -> Any:
        return self.call(getattr(self.inner, name), *args, **kwargs)

    method.__name__ = method.__qualname__ = name
    return method


# Every storage and heartbeat method of the database storage, tried again during outages.
RetryingStorage = abc.ABCMeta(
    "RetryingStorage",
    (_RetryingStorage,),
    {
        name: _retried(name)
        for name in BaseStorage.__abstractmethods__
        | BaseHeartbeat.__abstractmethods__
        | {"get_n_trials", "get_best_trial", "check_trial_is_updatable"}
    },
)


def open_storage(settings: StorageSettings) -> optuna.storages.BaseStorage:
    """A database storage (heartbeats, retries of stale trials, calls retried during outages) for a
    URL, else a journal file storage.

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
                inner = connect()
            except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
                time.sleep(1.0)  # workers creating the tables of a new database at once collide: they exist now
                inner = connect()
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
    return RetryingStorage(inner, shown, settings.outage_patience)


def load_study(settings: StorageSettings, **kwargs: Any) -> optuna.Study:
    """Create the study, or load it if another worker already has (``maximize``); no settings check."""
    return optuna.create_study(
        storage=open_storage(settings),
        study_name=settings.study_name,
        load_if_exists=True,
        direction="maximize",
        **kwargs,
    )


def study_settings(settings: Any) -> dict[str, Any]:
    """What every worker of a study must share, as JSON data: the settings dataclass without what
    may differ between machines (:data:`MACHINE_FIELDS`: folders, mounted at different paths, the
    torch device and threads), config files by their content's SHA-256.

    :param settings: a settings dataclass (``TuneSettings``, ``AblationSettings``).
    """

    def plain(value: Any, key: str = "") -> Any:
        if isinstance(value, dict):
            return {k: plain(v, k) for k, v in value.items() if k not in MACHINE_FIELDS}
        if key == "conf_file" and isinstance(value, str):
            return "sha256:" + hashlib.sha256(resolve_config_path(value).read_bytes()).hexdigest()
        return value

    return json.loads(json.dumps(plain(asdict(settings))))


def join_study(storage: StorageSettings, settings: Any, **kwargs: Any) -> optuna.Study:
    """Create the study and record ``settings`` in it, or load it and check them against the record:
    ``ValueError`` naming the first field that differs (nothing is written then).

    :param storage: where the study is.
    :param settings: this worker's settings dataclass (see :func:`study_settings`).
    :param kwargs: sampler and pruner.
    """
    mine = study_settings(settings)
    backend = open_storage(storage)
    try:
        study = optuna.create_study(storage=backend, study_name=storage.study_name, direction="maximize", **kwargs)
        study.set_user_attr(SETTINGS_ATTR, mine)
        return study
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=storage.study_name, storage=backend, **kwargs)
    deadline = time.monotonic() + SETTINGS_WAIT_S
    while (recorded := study.user_attrs.get(SETTINGS_ATTR)) is None and time.monotonic() < deadline:
        time.sleep(0.5)  # its creator records them right after creating it
    if recorded is None:  # a study of an older version: these settings become its record
        study.set_user_attr(SETTINGS_ATTR, mine)
        return study
    differing = _first_difference(recorded, mine)
    if differing is not None:
        field, theirs, ours = differing
        raise ValueError(
            f"Study {storage.study_name!r} was started with {field}={theirs!r}, this worker has {field}={ours!r}: "
            "start it with the study's settings, or give another --study-name."
        )
    return study


def _first_difference(recorded: Any, mine: Any, path: str = "") -> tuple[str, Any, Any] | None:
    if isinstance(recorded, dict) and isinstance(mine, dict):
        for key in sorted(set(recorded) | set(mine)):
            found = _first_difference(recorded.get(key), mine.get(key), f"{path}.{key}" if path else key)
            if found is not None:
                return found
        return None
    return None if recorded == mine else (path, recorded, mine)
