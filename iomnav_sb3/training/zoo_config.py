"""Read the rl_zoo3 hyperparameter files in ``zoo_configs/``: one source of truth for rl_zoo3 and
``iomnav train``. Values are converted the way rl_zoo3 converts them (schedules, kwargs strings)."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch.nn as nn
import yaml
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import get_class_by_name

_PACKAGE = Path(__file__).resolve().parents[1]
# An installed package holds a copy of the top-level zoo_configs/ (setup.py); a checkout has only that.
PACKAGE_CONFIGS = next(
    (p for p in (_PACKAGE / "zoo_configs", _PACKAGE.parent / "zoo_configs") if p.is_dir()),
    _PACKAGE.parent / "zoo_configs",
)


@dataclass
class ZooConfig:
    """One env's entry of a zoo YAML file, split into what goes where."""

    env_id: str
    policy: Any
    n_envs: int
    n_timesteps: int
    algo_kwargs: dict[str, Any]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    monitor_kwargs: dict[str, Any] = field(default_factory=dict)
    callbacks: list[Any] = field(default_factory=list)
    raw: dict[str, Any] = field(default_factory=dict)


def _evaluate(value: Any) -> Any:
    return eval(value, {"nn": nn, "dict": dict}) if isinstance(value, str) else value  # noqa: S307 (rl_zoo3 does the same)


def _callbacks(spec: Any) -> list[Any]:
    """Callback instances from a zoo ``callback`` entry: a class path, a list of them, or
    ``{class path: kwargs}`` mappings (rl_zoo3's forms)."""
    if spec is None:
        return []
    callbacks = []
    for entry in spec if isinstance(spec, list) else [spec]:
        name, kwargs = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
        callbacks.append(get_class_by_name(name)(**(kwargs or {})))
    return callbacks


def resolve_config_path(conf_file: str | Path) -> Path:
    """``conf_file`` as given, or relative to the package's ``zoo_configs/``."""
    path = Path(conf_file)
    if path.is_file():
        return path
    if (PACKAGE_CONFIGS / path).is_file():
        return PACKAGE_CONFIGS / path
    if (PACKAGE_CONFIGS / path.name).is_file():
        return PACKAGE_CONFIGS / path.name
    raise ValueError(f"Config file {conf_file!r} not found (looked there and in {PACKAGE_CONFIGS}).")


def load_env_kwargs(conf_file: str | Path, env_id: str) -> dict[str, Any]:
    """The ``env_kwargs`` of the ``env_id`` entry of ``conf_file``, read as YAML data only: nothing of
    the file is evaluated or imported (a run folder's model is loaded this way); ``ValueError`` when
    they are a string of code, which only :func:`load_zoo_config` (training) evaluates.

    :param conf_file: a zoo config file (see :func:`resolve_config_path`).
    :param env_id: its entry.
    """
    path = resolve_config_path(conf_file)
    entries = yaml.safe_load(path.read_text()) or {}
    entry = entries.get(env_id) if isinstance(entries, dict) else None
    if not isinstance(entry, dict):
        raise ValueError(f"{path} has no entry for {env_id!r}.")
    env_kwargs = entry.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ValueError(
            f"{path} [{env_id}]: env_kwargs is {type(env_kwargs).__name__} {env_kwargs!r}, not a YAML mapping; "
            "loading a run folder evaluates no code: write them as a mapping."
        )
    return env_kwargs


def load_zoo_config(conf_file: str | Path, env_id: str) -> ZooConfig:
    """The ``env_id`` entry of ``conf_file``, converted as rl_zoo3 converts it."""
    path = resolve_config_path(conf_file)
    entries = yaml.safe_load(path.read_text()) or {}
    if env_id not in entries:
        raise ValueError(f"{path} has no entry for {env_id!r}; it has {sorted(entries)}.")
    raw = copy.deepcopy(entries[env_id])
    hyperparams = ExperimentManager._preprocess_schedules(copy.deepcopy(raw))
    policy = hyperparams.pop("policy")
    if isinstance(policy, str) and "." in policy:
        policy = get_class_by_name(policy)
    for key in ("normalize", "frame_stack", "env_wrapper", "vec_env_wrapper"):
        if hyperparams.pop(key, None):
            raise ValueError(f"{path} [{env_id}]: {key!r} is not supported by iomnav train.")
    if "policy_kwargs" in hyperparams:
        hyperparams["policy_kwargs"] = _evaluate(hyperparams["policy_kwargs"])
    return ZooConfig(
        env_id=env_id,
        policy=policy,
        n_envs=int(hyperparams.pop("n_envs", 1)),
        n_timesteps=int(float(hyperparams.pop("n_timesteps"))),
        env_kwargs=_evaluate(hyperparams.pop("env_kwargs", {})) or {},
        monitor_kwargs=_evaluate(hyperparams.pop("monitor_kwargs", {})) or {},
        callbacks=_callbacks(hyperparams.pop("callback", None)),
        algo_kwargs=hyperparams,
        raw=raw,
    )
