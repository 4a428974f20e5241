"""One-time conversions of the committed run folders under ``results/`` to the current formats.

Run from the repository root: ``python scripts/convert_committed_runs.py [FOLDER ...]`` (default
``results``; any folder of run folders or model zips, ``iomnav_sb3/pretrained`` too). Each conversion
changes only what it names (a key of ``run.json``, or of the ``data`` member of a model zip: the
other members, the weights among them, are copied byte for byte, so the figures the folders were
evaluated to do not change), writes through a temporary file, and does nothing to a folder already
converted.

* No machine paths: ``run.json``'s ``run_dir`` and a model's ``tensorboard_log`` held the run
  folder's absolute path; both are dropped.
* Imitation settings: ``run.json`` stored only the imitation fields its command set; it holds every
  field of ``ImitationConfig`` now, the others at the values those runs used (the defaults then, the
  run's seed; ``done_weight``, added later, at 1: plain cross-entropy).
* Extractor kwargs: ``obstacle_memory="iom", iom_encoding="paper"`` became ``obstacle_memory="iom_paper"``
  when the extractor's parts became registries.
* Where the agent is on the IOM: the env's observation gained ``heading`` and ``iom_current`` (which the
  egocentric IOM encoder used to derive from ``pose``); they are added to a model's stored observation
  space, and the observation SB3 keeps for a later ``learn()`` (``_last_obs``, which lacks them) is dropped,
  as SB3's ``load(env=...)`` does anyway: that ``learn()`` resets the env.
* The apartments' IOM rows: ``ObjectNav-IOM-RoboTHOR-v0`` defaulted to 14 rows and defaults to 32 now; a
  run (``run.json``'s ``env_overrides``) or shipped model (``models.json``'s ``env_kwargs``) whose model has
  other rows than its settings give today records the rows of its model.
* The env settings a run trained with: ``run.json`` named its config file, whose ``env_kwargs`` were read
  again at every load (a change of the file changed the run); it records every env kwarg now, as its
  config and overrides resolve today (after the rows above), with the defaults they leave out. A shipped
  model's ``env_kwargs`` gets those defaults as well.
"""

from __future__ import annotations

import json
import sys
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.save_util import data_to_json

from iomnav_sb3.envs.objectnav_env import CELL_KEYS, cell_spaces, iom_rows_of, recorded_env_kwargs
from iomnav_sb3.files import atomic_path, write_text_atomic
from iomnav_sb3.training.callbacks import checkpoints_newest_first, stored_observation_space
from iomnav_sb3.training.imitation import ImitationConfig
from iomnav_sb3.training.trainer import configured_env_kwargs


def drop_run_dir(settings: dict[str, Any]) -> bool:
    """Drop the absolute ``run_dir`` of a ``run.json``; whether anything changed."""
    return settings.pop("run_dir", None) is not None


def drop_tensorboard_log(data: dict[str, Any]) -> bool:
    """Drop the absolute ``tensorboard_log`` of a model's data; whether anything changed."""
    return data.pop("tensorboard_log", None) is not None


def extractor_kwargs_as_registry_names(data: dict[str, Any]) -> bool:
    """Rename the paper's IOM encoding in a model's stored policy kwargs; whether anything changed."""
    kwargs = data.get("policy_kwargs", {}).get("features_extractor_kwargs", {})
    encoding = kwargs.pop("iom_encoding", None)
    if encoding == "paper":
        kwargs["obstacle_memory"] = "iom_paper"
    return encoding is not None


def add_cell_keys(data: dict[str, Any]) -> bool:
    """Add ``heading`` and ``iom_current`` to a model's stored observation space (and drop its ``_last_obs``);
    whether anything changed."""
    space = stored_observation_space(data)
    if not isinstance(space, spaces.Dict) or all(key in space.spaces for key in CELL_KEYS):
        return False
    converted = spaces.Dict({**cell_spaces(space["iom"].shape[0]), **space.spaces})
    data["observation_space"] = json.loads(data_to_json({"observation_space": converted}))["observation_space"]
    data["_last_obs"] = None
    return True


def complete_imitation(settings: dict[str, Any]) -> bool:
    """Give a ``run.json``'s imitation settings every field: the ones it lacks were the defaults, and the
    seed the run's; whether anything changed."""
    imitation = settings.get("imitation")
    if imitation is None:
        return False
    complete = {**asdict(ImitationConfig(seed=settings["seed"])), **imitation}
    settings["imitation"] = complete
    return complete != imitation


RUN_FILE_CONVERSIONS = (drop_run_dir, complete_imitation)
MODEL_CONVERSIONS = (drop_tensorboard_log, extractor_kwargs_as_registry_names, add_cell_keys)


def stored_iom_rows(model: Path) -> int | None:
    """The IOM rows of a model zip's stored observation space; None for a model without an ``iom`` key."""
    with zipfile.ZipFile(model) as archive:
        space = stored_observation_space(json.loads(archive.read("data")))
    return space["iom"].shape[0] if isinstance(space, spaces.Dict) and "iom" in space.spaces else None


def record_iom_rows(kwargs: dict[str, Any], env_kwargs: dict[str, Any], model: Path) -> bool:
    """Write the rows of ``model`` into ``kwargs`` when the env settings ``env_kwargs`` give other rows
    (the default they leave it to changed); whether anything changed."""
    rows = stored_iom_rows(model)
    if rows is None or rows == iom_rows_of(env_kwargs):
        return False
    kwargs["iom_rows"] = rows
    return True


def stored_configured_env_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """The env kwargs a ``run.json``'s config and overrides give today, its config read as data."""
    return configured_env_kwargs(settings["env_id"], settings["conf_file"], settings["env_overrides"], as_data=True)


def record_run_iom_rows(path: Path) -> bool:
    """:func:`record_iom_rows` for the ``run.json`` at ``path`` (one that does not record its env kwargs yet),
    by its folder's newest model; whether it changed."""
    folder = path.parent
    models = (
        [folder / "model.zip"] if (folder / "model.zip").exists() else checkpoints_newest_first(folder / "checkpoints")
    )
    stored = json.loads(path.read_text())
    if not models or stored.get("env_kwargs") is not None:
        return False
    if not record_iom_rows(stored["env_overrides"], stored_configured_env_kwargs(stored), models[0]):
        return False
    write_text_atomic(path, json.dumps(stored, indent=1))
    return True


def record_run_env_kwargs(path: Path) -> bool:
    """Record in the ``run.json`` at ``path`` every env kwarg its run trains with; whether it changed."""
    stored = json.loads(path.read_text())
    if stored.get("env_kwargs") is not None:
        return False
    stored["env_kwargs"] = recorded_env_kwargs(stored_configured_env_kwargs(stored))
    write_text_atomic(path, json.dumps(stored, indent=1))
    return True


def record_shipped_env_kwargs(path: Path) -> bool:
    """:func:`record_iom_rows` for each model of the ``models.json`` at ``path``, then the env defaults its
    ``env_kwargs`` leave out; whether it changed."""
    entries = json.loads(path.read_text())
    changed = False
    for entry in entries.values():
        changed |= record_iom_rows(entry["env_kwargs"], entry["env_kwargs"], path.parent / entry["file"])
        recorded = recorded_env_kwargs(entry["env_kwargs"])
        changed |= recorded != entry["env_kwargs"]
        entry["env_kwargs"] = recorded
    if not changed:
        return False
    write_text_atomic(path, json.dumps(entries, indent=1) + "\n")
    return True


def convert_run_file(path: Path) -> bool:
    """Apply every ``run.json`` conversion to ``path``; whether it changed."""
    settings = json.loads(path.read_text())
    if not any([convert(settings) for convert in RUN_FILE_CONVERSIONS]):
        return False
    write_text_atomic(path, json.dumps(settings, indent=1))
    return True


def convert_model(path: Path) -> bool:
    """Apply every model conversion to the ``data`` member of the model zip at ``path``; whether it changed."""
    with zipfile.ZipFile(path) as source:
        data = json.loads(source.read("data"))
        if not any([convert(data) for convert in MODEL_CONVERSIONS]):
            return False
        with atomic_path(path) as partial, zipfile.ZipFile(partial, "w") as target:
            for info in source.infolist():
                content = json.dumps(data, indent=4).encode() if info.filename == "data" else source.read(info)
                target.writestr(info, content)
    return True


def main(root: Path) -> None:
    settings = [path for path in sorted(root.rglob("run.json")) if convert_run_file(path)]
    models = [path for path in sorted(root.rglob("*.zip")) if convert_model(path)]
    for convert in (record_run_iom_rows, record_run_env_kwargs):
        settings += [path for path in sorted(root.rglob("run.json")) if convert(path) and path not in settings]
    shipped = [path for path in sorted(root.rglob("models.json")) if record_shipped_env_kwargs(path)]
    print(f"{len(settings)} run.json, {len(models)} model and {len(shipped)} models.json files converted under {root}")


if __name__ == "__main__":
    for folder in sys.argv[1:] or ["results"]:
        main(Path(folder))
