"""Training callbacks: periodic protocol evaluation on the val split, and resumable checkpoints."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from iomnav_sb3.evaluation import ModelAgent, evaluation_episodes, run_episodes
from iomnav_sb3.envs.metrics import summarize

CHECKPOINT_PREFIX = "model_"


class ProtocolEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps, play a fixed val episode list and log SR, SPL, SAE, collisions."""

    def __init__(self, eval_freq: int, env_kwargs: dict[str, Any], per_room_type: int = 10,
                 split: str = "val", log_path: Path | None = None) -> None:
        super().__init__()
        self.eval_freq = eval_freq
        self.env_kwargs = env_kwargs
        self.episodes = evaluation_episodes(split, per_room_type=per_room_type, seed=0, env_kwargs=env_kwargs)
        self.log_path = log_path
        self._last = 0

    def _init_callback(self) -> None:
        self._last = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.eval_freq:
            self._last = self.num_timesteps
            self.evaluate()
        return True

    def evaluate(self) -> dict[str, float]:
        results = run_episodes(ModelAgent(self.model), self.episodes, self.env_kwargs)
        summary = summarize(results)
        for key in ("sr", "spl", "sae", "sr_long", "spl_long", "collisions"):
            self.logger.record(f"eval/{key}", summary[key])
        self.logger.dump(self.num_timesteps)
        if self.log_path is not None:
            with self.log_path.open("a") as log:
                log.write(json.dumps({"timesteps": self.num_timesteps, **summary}) + "\n")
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


def save_checkpoint(model: Any, directory: Path, keep: int = 3) -> Path:
    """Write the model at its current step count, atomically, and prune older checkpoints."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{CHECKPOINT_PREFIX}{model.num_timesteps}.zip"
    partial = path.with_suffix(".partial.zip")
    model.save(partial)
    partial.replace(path)
    for old in sorted(directory.glob(f"{CHECKPOINT_PREFIX}*[0-9].zip"), key=_steps)[:-keep]:
        old.unlink()
    return path


def _steps(path: Path) -> int:
    return int(path.stem[len(CHECKPOINT_PREFIX):])


def latest_checkpoint(directory: Path) -> Path | None:
    """The checkpoint with the most steps, or None."""
    checkpoints = sorted(directory.glob(f"{CHECKPOINT_PREFIX}*[0-9].zip"), key=_steps)
    return checkpoints[-1] if checkpoints else None
