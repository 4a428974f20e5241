"""Training callbacks: periodic protocol evaluation on the val split, and resumable checkpoints."""

from __future__ import annotations

import json
import re
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import json_to_data

from iomnav_sb3.checks import CONVERSION, OlderRunFormatError
from iomnav_sb3.envs.metrics import summarize
from iomnav_sb3.envs.objectnav_env import CELL_KEYS
from iomnav_sb3.evaluation import ModelAgent, evaluation_episodes, run_episodes
from iomnav_sb3.files import atomic_path, parse_json, write_text_atomic

T = TypeVar("T")

CHECKPOINT_PREFIX = "model_"
_CHECKPOINT_NAME = re.compile(rf"{CHECKPOINT_PREFIX}(\d{{1,18}})\.zip")  # model_<steps>.zip; other names are not ours


def read_evaluations(path: Path) -> list[dict[str, Any]]:
    """The records of an ``evaluations.jsonl`` log, without a last line that a crash cut short
    (older logs were appended to); ``ValueError`` naming the file and line for any other bad line.

    :param path: the log file.
    """
    lines = path.read_text().splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = parse_json(line, f"{path} line {number}")
        except ValueError as error:
            if number == len(lines):
                break
            raise ValueError(f"{error}; fix or delete that line.") from None
        if not isinstance(record, dict) or not isinstance(record.get("timesteps"), int):
            raise ValueError(
                f"{path} line {number} is not an evaluation record (no whole 'timesteps'); fix or delete that line."
            )
        records.append(record)
    return records


class ProtocolEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps, play a fixed val episode list and log SR, SPL, SAE, collisions.

    With ``log_path``, a resumed run keeps the log's evaluations up to its checkpoint (those after
    it are done again, not twice) and first does the evaluation that an interruption cut short.
    """

    def __init__(
        self,
        eval_freq: int,
        env_kwargs: dict[str, Any],
        per_room_type: int = 10,
        split: str = "val",
        log_path: Path | None = None,
    ) -> None:
        super().__init__()
        self.eval_freq = eval_freq
        self.env_kwargs = env_kwargs
        self.episodes = evaluation_episodes(split, per_room_type=per_room_type, seed=0, env_kwargs=env_kwargs)
        self.log_path = log_path
        self._records: list[dict[str, Any]] = []
        self._last = 0

    def _init_callback(self) -> None:
        if self.log_path is None:
            self._last = self.model.num_timesteps
            return
        logged = read_evaluations(self.log_path) if self.log_path.exists() else []
        self._records = [record for record in logged if record["timesteps"] <= self.model.num_timesteps]
        if self._records != logged:
            self._write_log()
        self._last = self._records[-1]["timesteps"] if self._records else 0

    def _on_training_start(self) -> None:
        self._evaluate_if_due()

    def _on_step(self) -> bool:
        self._evaluate_if_due()
        return True

    def _evaluate_if_due(self) -> None:
        if self.num_timesteps - self._last >= self.eval_freq:
            self._last = self.num_timesteps
            self.evaluate()

    def _write_log(self) -> None:
        write_text_atomic(self.log_path, "".join(json.dumps(record) + "\n" for record in self._records))

    def evaluate(self) -> dict[str, float]:
        results = run_episodes(ModelAgent(self.model), self.episodes, self.env_kwargs)
        summary = summarize(results)
        for key in ("sr", "spl", "sae", "sr_long", "spl_long", "collisions"):
            self.logger.record(f"eval/{key}", summary[key])
        self.logger.dump(self.num_timesteps)
        if self.log_path is not None:
            self._records.append({"timesteps": self.num_timesteps, **summary})
            self._write_log()
        return summary


class CheckpointEveryCallback(BaseCallback):
    """Save ``checkpoints/model_<steps>.zip`` every ``save_freq`` steps (keeping the last ``keep``)."""

    def __init__(self, save_freq: int, directory: Path, keep: int = 3) -> None:
        super().__init__()
        self.save_freq, self.directory, self.keep = save_freq, directory, keep
        self._last = 0

    def _init_callback(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._last = self.model.num_timesteps  # a resumed run counts from where it stopped

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.save_freq:
            self._last = self.num_timesteps
            save_checkpoint(self.model, self.directory, self.keep)
        return True


class StopCallback(BaseCallback):
    """Call ``check`` at every step; once it raises, save a checkpoint of the last update and let the
    error stop the training (a sweep worker whose trial may have been given to another stops this way).
    The checkpoint counts the steps learned from, not those of the rollout cut short, so a resumed
    run trains exactly as many steps as one that was not stopped.

    :param check: raises when the training must stop.
    :param directory: the run's ``checkpoints`` folder.
    """

    def __init__(self, check: Callable[[], None], directory: Path) -> None:
        super().__init__()
        self.check, self.directory = check, directory
        self._learned = 0

    def _init_callback(self) -> None:
        self._learned = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        self._learned = self.model.num_timesteps

    def _on_step(self) -> bool:
        try:
            self.check()
        except Exception:
            self.model.num_timesteps = self._learned
            save_checkpoint(self.model, self.directory)
            raise
        return True


def save_checkpoint(model: Any, directory: Path, keep: int = 3) -> Path:
    """Write the model at its current step count, atomically, and prune older checkpoints."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{CHECKPOINT_PREFIX}{model.num_timesteps}.zip"
    save_model(model, path)
    for old in checkpoints_newest_first(directory)[keep:]:
        old.unlink()
    return path


def checkpoint_steps(path: Path) -> int:
    """The step count in a checkpoint's name (``model_<steps>.zip``); ``ValueError`` for another name."""
    match = _CHECKPOINT_NAME.fullmatch(path.name)
    if match is None:
        raise ValueError(f"{path} is not named {CHECKPOINT_PREFIX}<steps>.zip")
    return int(match[1])


def save_model(model: Any, path: Path) -> None:
    """``model.save(path)`` through a temporary file: a crash leaves the previous file or none.

    :param model: an SB3 model.
    :param path: the ``.zip`` to write.
    """
    with atomic_path(path) as partial:
        model.save(partial, exclude=["tensorboard_log"])  # a path of this machine: the run folder says where


def checkpoints_newest_first(directory: Path) -> list[Path]:
    """The checkpoints ``model_<steps>.zip`` in ``directory``, most steps first (other names are skipped).

    :param directory: a run's ``checkpoints`` folder.
    """
    found = [path for path in directory.glob("*.zip") if _CHECKPOINT_NAME.fullmatch(path.name)]
    return sorted(found, key=checkpoint_steps, reverse=True)


def stored_observation_space(data: dict[str, Any]) -> spaces.Space:
    """The observation space of a model zip's ``data`` member (as JSON data: SB3 stores it cloudpickled)."""
    return json_to_data(json.dumps({"observation_space": data["observation_space"]}))["observation_space"]


def check_observation_keys(path: Path) -> None:
    """``OlderRunFormatError`` for a model saved before the env gave the keys ``CELL_KEYS``.

    :param path: a model zip.
    """
    with zipfile.ZipFile(path) as archive:
        stored = stored_observation_space(json.loads(archive.read("data")))
    missing = [key for key in CELL_KEYS if isinstance(stored, spaces.Dict) and key not in stored.spaces]
    if missing:
        raise OlderRunFormatError(
            f"{path} was saved by an older version of iomnav (its observation space lacks {missing}); {CONVERSION}."
        )


def load_first_valid(paths: list[Path], load: Callable[[Path], T], what: str) -> tuple[T, Path]:
    """The first of ``paths`` that ``load`` can read, and its path; a ``RuntimeWarning`` names each
    damaged one passed over, and ``ValueError`` lists them all when none can be read. A file of an older
    format (``OlderRunFormatError``) stops the search: the others of its run are of that format too.

    :param paths: model files, the preferred first.
    :param load: reads one (e.g. ``RecurrentPPO.load``).
    :param what: what is loaded, for the message.
    """
    errors = []
    for path in paths:
        try:
            loaded = load(path)
        except OlderRunFormatError:
            raise
        except Exception as error:  # whatever a damaged zip raises: BadZipFile, EOFError, "No data found", ...
            errors.append(f"{path} ({type(error).__name__}: {error})")
            continue
        for skipped in errors:
            warnings.warn(f"Skipped {skipped}; loaded {path} instead.", RuntimeWarning, stacklevel=2)
        return loaded, path
    raise ValueError(f"Could not load {what}: " + "; ".join(errors) + ".")
