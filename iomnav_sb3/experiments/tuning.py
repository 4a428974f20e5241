"""``iomnav tune``: an Optuna study of PPO / RecurrentPPO hyperparameters in a shared storage
(:mod:`.storage`), worked on by any number of processes on any number of machines.

Each trial samples hyperparameters (:func:`sample_hyperparameters`), writes them into a zoo config in
its run folder (the base config's policy kwargs, IOM/NTMA extractor included, are kept), trains the
study's base :class:`~iomnav_sb3.training.trainer.TrainSettings` from it, and scores the val split
with :func:`~iomnav_sb3.evaluation.evaluate` (SR or SPL).
"""

from __future__ import annotations

import functools
import shlex
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import optuna
import yaml
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution
from optuna.storages import fail_stale_trials
from optuna.trial import TrialState

from iomnav_sb3.evaluation import ModelAgent, evaluate
from iomnav_sb3.experiments.storage import StorageSettings, join_study
from iomnav_sb3.experiments.trials import Heartbeat, InvalidEntry, refuse_other_run, run_owned_trial, worker_name
from iomnav_sb3.files import plain_name, write_text_atomic
from iomnav_sb3.training.trainer import TrainSettings, env_kwargs_of, train
from iomnav_sb3.training.zoo_config import load_zoo_config

METRICS = ("sr", "spl")
TRIAL_CONFIG = "config.yml"
RUN_FOLDER_ATTR = "run_folder"
NO_TRAINER_EVAL = 2**62  # trials evaluate themselves (and report to Optuna), not through the trainer's callback


@dataclass(frozen=True)
class TuneSettings:
    """What every trial of a tuning study shares.

    :param base: the training every trial runs, its config (``conf_file``) being the base of each
        trial's; its ``run_dir`` is the folder of the studies' trial folders (``--out``).
    :param metric: the val-split figure maximised.
    :param per_room_type: val episodes per room type at each evaluation.
    :param repeats: runs on different episode lists, averaged.
    :param n_evaluations: val evaluations per trial, reported to the pruner; the last is the score.
    :param fixed: parameters not to sample.
    """

    base: TrainSettings
    metric: str = "sr"
    per_room_type: int = 10
    repeats: int = 1
    n_evaluations: int = 1
    fixed: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"Unknown metric {self.metric!r}; choose from {METRICS}.")
        if not 1 <= self.n_evaluations <= self.total_timesteps:
            raise ValueError(
                f"Need 1 <= n_evaluations <= timesteps, got {self.n_evaluations} and {self.total_timesteps}."
            )
        check_params(self.fixed, self.base.algo, "--fixed")

    @property
    def total_timesteps(self) -> int:
        return self.base.timesteps or load_zoo_config(self.base.conf_file, self.base.env_id).n_timesteps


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


class _SearchSpace:
    """Stands in for a trial to read the distributions :func:`sample_hyperparameters` samples from."""

    def __init__(self) -> None:
        self.distributions: dict[str, BaseDistribution] = {}

    def suggest_float(self, name: str, low: float, high: float, log: bool = False) -> float:
        self.distributions[name] = FloatDistribution(low, high, log=log)
        return low

    def suggest_categorical(self, name: str, choices: list[Any]) -> Any:
        self.distributions[name] = CategoricalDistribution(choices)
        return choices[0]


def search_space(algo: str) -> dict[str, BaseDistribution]:
    """Parameter name -> the distribution it is sampled from, for ``algo``."""
    space = _SearchSpace()
    sample_hyperparameters(space, algo)  # type: ignore[arg-type]
    return space.distributions


def check_params(params: Any, algo: str, what: str) -> None:
    """``InvalidEntry`` naming ``what`` unless ``params`` maps names of the search space to values
    within their ranges (a queued trial's parameters, or ``--fixed``)."""
    space = search_space(algo)
    if not isinstance(params, dict):
        raise InvalidEntry(f"{what}: expected a mapping of parameters, got {type(params).__name__}")
    for name, value in params.items():
        distribution = space.get(name)
        if distribution is None:
            raise InvalidEntry(f"{what}: unknown parameter {name!r}; the search space has {sorted(space)}")
        try:
            inside = not isinstance(value, bool) and distribution._contains(distribution.to_internal_repr(value))
        except (ValueError, TypeError):
            inside = False
        if not inside:
            raise InvalidEntry(f"{what}: {name}={value!r} is outside its range {distribution}")


def write_trial_config(settings: TuneSettings, params: dict[str, Any], run_dir: Path) -> Path:
    """``<run_dir>/config.yml``: the base zoo config entry with a trial's parameters; train from it
    with ``iomnav train --conf-file`` or ``python -m rl_zoo3.train --conf-file``."""
    base_settings = settings.base
    algo_kwargs, policy_kwargs = sample_hyperparameters(optuna.trial.FixedTrial(params), base_settings.algo)
    base = load_zoo_config(base_settings.conf_file, base_settings.env_id)
    merged = dict(base.algo_kwargs.get("policy_kwargs", {}))
    for key, value in policy_kwargs.items():
        merged[key] = {**merged.get(key, {}), **value} if isinstance(value, dict) else value
    try:
        entry = {base_settings.env_id: {**base.raw, **algo_kwargs, "policy_kwargs": merged}}
        text = yaml.safe_dump(entry, sort_keys=False)
    except yaml.representer.RepresenterError:
        raise ValueError(
            f"Tuning needs plain-value policy_kwargs in {base_settings.conf_file}, got {merged}."
        ) from None
    path = run_dir / TRIAL_CONFIG
    write_text_atomic(path, text)
    return path


def trial_train_settings(settings: TuneSettings, params: dict[str, Any], run_dir: str | Path) -> TrainSettings:
    """The training run of a trial (or of the best trial's parameters, in another folder): the
    study's base run with the trial's folder and config."""
    run_dir = Path(run_dir)
    return replace(
        settings.base,
        run_dir=str(run_dir),
        conf_file=str(write_trial_config(settings, params, run_dir)),
        timesteps=settings.total_timesteps,
        eval_freq=NO_TRAINER_EVAL,
        eval_episodes_per_room_type=settings.per_room_type,
        checkpoint_freq=settings.total_timesteps // settings.n_evaluations,
    )


def trial_folder(study: optuna.Study, trial: optuna.Trial | optuna.trial.FrozenTrial) -> str:
    """``trial_<n>``: the trial's own number, or for a retry (its worker died) its failed original's,
    whose folder it resumes; ``InvalidEntry`` for anything else the storage names (a folder must not
    be taken from another trial, nor point outside ``--out``)."""
    own = f"trial_{trial.number}"
    folder = trial.user_attrs.get(RUN_FOLDER_ATTR, own)
    if folder == own:
        return own
    original = study._storage.get_trial_system_attrs(trial._trial_id).get("failed_trial")
    if isinstance(original, int) and not isinstance(original, bool) and folder == f"trial_{original}":
        previous = study.get_trials(deepcopy=False)
        failed = next((t for t in previous if t.number == original), None)
        holders = [t for t in previous if t.user_attrs.get(RUN_FOLDER_ATTR) == folder and t.number != trial.number]
        if (
            failed is not None
            and failed.state == TrialState.FAIL
            and failed.params == trial.params
            and all(t.state == TrialState.FAIL for t in holders)
        ):
            return folder
    raise InvalidEntry(
        f"trial {trial.number} of the study storage names the run folder {folder!r}: refused "
        f"(a trial trains in {own}, or a retry in its failed original's folder)"
    )


def trial_run_dir(settings: TuneSettings, study_name: str, folder: str) -> Path:
    """``<out>/<study>/<folder>``.

    :param settings: the study's settings (``base.run_dir``: ``--out``).
    :param study_name: the study's name, a plain folder name.
    :param folder: a folder checked by :func:`trial_folder`.
    """
    return Path(settings.base.run_dir) / plain_name(study_name, "--study-name") / folder


def tune_objective(settings: TuneSettings, study: optuna.Study, study_name: str):
    """The objective: train the trial's run (in ``n_evaluations`` chunks, each reported, pruning
    allowed), return the val split's ``metric``."""

    def objective(trial: optuna.Trial, heartbeat: Heartbeat) -> float:
        queued = study._storage.get_trial_system_attrs(trial._trial_id).get("fixed_params", {})
        check_params(queued, settings.base.algo, f"queued trial {trial.number}")
        sample_hyperparameters(trial, settings.base.algo)
        check_params(trial.params, settings.base.algo, f"trial {trial.number}")
        folder = trial_folder(study, trial)
        trial.set_user_attr("worker", worker_name())
        trial.set_user_attr(RUN_FOLDER_ATTR, folder)
        run_dir = trial_run_dir(settings, study_name, folder)
        trial.set_user_attr("run_dir", str(run_dir))  # shown to the user, never read back
        train_settings = trial_train_settings(settings, trial.params, run_dir)
        refuse_other_run(train_settings, free=("timesteps",))
        env_kwargs = env_kwargs_of(train_settings)
        for step in range(1, settings.n_evaluations + 1):
            chunk = replace(train_settings, timesteps=train_settings.timesteps * step // settings.n_evaluations)
            model = train(chunk, progress_bar=False, stop_check=heartbeat.check)
            report = evaluate(
                functools.partial(ModelAgent, model, run_dir.name),
                "val",
                settings.per_room_type,
                settings.repeats,
                env_kwargs=env_kwargs,
            )
            heartbeat.check()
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
    """Run ``n_trials`` trials of the study in this worker (start as many workers as you like); a
    trial that fails or is refused is failed with one line, and the worker goes on."""
    samplers = {"tpe": lambda: optuna.samplers.TPESampler(n_startup_trials=5), "random": optuna.samplers.RandomSampler}
    pruners = {"median": lambda: optuna.pruners.MedianPruner(n_startup_trials=5), "none": optuna.pruners.NopPruner}
    if sampler not in samplers or pruner not in pruners:
        raise ValueError(f"Choose a sampler from {sorted(samplers)} and a pruner from {sorted(pruners)}.")
    base = samplers[sampler]()
    if settings.fixed:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            base = optuna.samplers.PartialFixedSampler(settings.fixed, base)
    study = join_study(storage, settings, sampler=base, pruner=pruners[pruner]())
    objective = tune_objective(settings, study, storage.study_name)
    for _ in range(n_trials):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            fail_stale_trials(study)  # the storage's retry callback queues them again
        run_owned_trial(study, storage, objective)
    return study


def best_trial_command(settings: TuneSettings, study: optuna.Study, study_name: str) -> str:
    """The best complete trial whose config this worker can find in its checked folder, and the shell
    command (quoted) that trains it."""
    found = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        try:
            config = trial_run_dir(settings, study_name, trial_folder(study, trial)) / TRIAL_CONFIG
        except InvalidEntry:
            continue
        if isinstance(trial.value, float) and config.is_file():
            found.append((trial.value, -trial.number, trial, config))
    if not found:
        raise ValueError(f"Study {study_name!r} has no complete trial with a run folder here yet.")
    *_, best, config = max(found)
    summary = f"Best trial {best.number}: {settings.metric} {best.value:.4f}, params {best.params}"
    command = f"iomnav train --algo {shlex.quote(settings.base.algo)} --conf-file {shlex.quote(str(config))}"
    return f"{summary}\nTrain it: {command}"
