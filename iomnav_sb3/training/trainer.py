"""``iomnav train``: optional imitation pre-training, then RecurrentPPO (or PPO) from a zoo config,
with the envs stepped in-process (``vec_env="subproc"`` for slow backends), val-split evaluation in
TensorBoard, checkpoints and resume."""

from __future__ import annotations

import json
import shutil
import signal
import sys
import threading
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat
from stable_baselines3.common.utils import get_latest_run_id
from stable_baselines3.common.vec_env import SubprocVecEnv
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from iomnav_sb3 import ENV_IDS, pretrained
from iomnav_sb3.checks import CONVERSION, OlderRunFormatError
from iomnav_sb3.constants import APARTMENT_IOM_ROWS
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.objectnav_env import iom_rows_of, recorded_env_kwargs
from iomnav_sb3.envs.options import from_options
from iomnav_sb3.files import atomic_path, read_json, refuse_if_written, writable_folder, write_text_atomic, writer_lock
from iomnav_sb3.training.callbacks import (
    CheckpointEveryCallback,
    ProtocolEvalCallback,
    StopCallback,
    check_observation_keys,
    checkpoint_steps,
    checkpoints_newest_first,
    load_first_valid,
    save_checkpoint,
    save_model,
)
from iomnav_sb3.training.imitation import (
    ImitationConfig,
    collect_expert_episodes,
    dagger,
    dagger_round_episodes,
    expert_accuracy,
    pretrain,
)
from iomnav_sb3.training.vec_env import InProcessVecEnv
from iomnav_sb3.training.zoo_config import load_env_kwargs, load_zoo_config

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo_lstm": RecurrentPPO, "ppo": PPO}
VEC_ENVS = {"dummy": InProcessVecEnv, "subproc": SubprocVecEnv}
RUN_FILE = "run.json"
IMITATION_CHECKPOINT = "imitation.zip"
IMITATION_POINTS = "imitation_points"  # <run>/imitation_points/phase_<k>.pt until imitation.zip is written
POINT_PREFIX = "phase_"
DAGGER_ENVS = 16  # learner episodes played together in DAgger rounds
FINAL_MODEL = "model.zip"
# may differ when a run is resumed: it may be extended, moved, or go on on another device
FREE_ON_RESUME = ("timesteps", "run_dir", "device")


@dataclass
class TrainSettings:
    """Everything a training run depends on; stored as ``run.json`` in the run folder."""

    run_dir: str
    algo: str = "ppo_lstm"
    env_id: str = "ObjectNav-IOM-v0"
    conf_file: str = "ppo_lstm.yml"
    timesteps: int | None = None  # None: the config's n_timesteps
    n_envs: int | None = None  # None: the config's n_envs
    seed: int = 0
    env_overrides: dict[str, Any] = field(default_factory=dict)
    # every ObjectNavEnv kwarg the run trains with (see env_kwargs_of); None until training resolves them
    env_kwargs: dict[str, Any] | None = None
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    imitation: ImitationConfig | None = None  # None: no imitation pre-training; its seed is always the run's
    eval_freq: int = 20_000
    eval_episodes_per_room_type: int = 10
    checkpoint_freq: int = 20_000
    torch_threads: int = 1
    # "dummy" steps the envs in the training process. The embedded env steps at ~40k steps/s, so
    # inter-process messaging costs more than it saves ("subproc" measured 3.4x slower on 2 cores);
    # "subproc" (SubprocVecEnv, one process per env) pays off for slow backends such as live THOR.
    vec_env: str = "dummy"
    # "cpu": the embedded simulator's inputs are small, and a GPU's transfers cost more than they save;
    # "cuda" / "auto" for the offline backend's ResNet maps or live AI2-THOR on a GPU machine.
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.imitation is not None and self.imitation.seed != self.seed:  # each run seeds its own expert data
            self.imitation = replace(self.imitation, seed=self.seed)

    def to_json(self) -> str:
        """The settings as ``run.json`` holds them: without the run folder, which is where the file is."""
        return json.dumps({k: v for k, v in asdict(self).items() if k != "run_dir"}, indent=1)


def env_kwargs_of(settings: TrainSettings) -> dict[str, Any]:
    """The ``ObjectNavEnv`` kwargs a run trains with, which evaluation must use too: those its ``run.json``
    records, or for a run not started yet those its settings give today (:func:`configured_env_kwargs`,
    with every default they leave out, as :func:`~iomnav_sb3.envs.objectnav_env.recorded_env_kwargs`).

    :param settings: the run.
    """
    if settings.env_kwargs is not None:
        return dict(settings.env_kwargs)
    configured = configured_env_kwargs(settings.env_id, settings.conf_file, settings.env_overrides)
    return recorded_env_kwargs(configured)


def resolved_settings(settings: TrainSettings) -> TrainSettings:
    """``settings`` with the env kwargs they train with (:func:`env_kwargs_of`), as ``run.json`` records them.

    :param settings: the run.
    """
    return replace(settings, env_kwargs=env_kwargs_of(settings))


def configured_env_kwargs(
    env_id: str, conf_file: str, overrides: dict[str, Any], as_data: bool = False
) -> dict[str, Any]:
    """The env kwargs of the registered id, then of its config entry, then ``overrides``.

    :param env_id: a registered env id.
    :param conf_file: a zoo config file.
    :param overrides: the run's ``--env-kwarg`` settings.
    :param as_data: read the config's ``env_kwargs`` as YAML data only, running none of its code.
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"Unknown env id {env_id!r}; choose from {sorted(ENV_IDS)}.")
    if as_data:
        config_kwargs = load_env_kwargs(conf_file, env_id)
    else:
        config_kwargs = load_zoo_config(conf_file, env_id).env_kwargs
    return {**ENV_IDS[env_id], **config_kwargs, **overrides}


def read_settings(run_dir: Path) -> TrainSettings | None:
    """The settings stored in ``<run_dir>/run.json``, or None when there is none; ``ValueError``
    naming the file when it is cut short, edited, or written by a version with other fields. The run
    folder is where the file is (older files stored it as a path, which is not read).

    :param run_dir: a run folder.
    """
    path = run_dir / RUN_FILE
    if not path.exists():
        return None
    try:
        stored = read_json(path)
        if not isinstance(stored, dict):
            raise TypeError(f"expected a JSON object, got {type(stored).__name__}")
        stored.pop("run_dir", None)
        if stored.get("imitation") is not None:
            stored["imitation"] = _stored_imitation(stored["imitation"], path)
        settings = from_options(TrainSettings, {**stored, "run_dir": str(run_dir)}, f"{path} field")
        if settings.algo not in ALGOS:
            raise TypeError(f"unknown algo {settings.algo!r}, expected one of {sorted(ALGOS)}")
        if settings.env_kwargs is None:
            raise OlderRunFormatError(
                f"{path} was written by an older version of iomnav (it does not record the env settings it "
                f"trained with); {CONVERSION}, or train in a new --out"
            )
        return settings
    except OlderRunFormatError:
        raise
    except (ValueError, TypeError) as error:
        raise ValueError(
            f"{path} is damaged ({error}); restore it, or delete it to train this folder with the settings given now."
        ) from None


def _stored_imitation(stored: Any, path: Path) -> ImitationConfig:
    """The imitation settings of a ``run.json`` (every field of :class:`ImitationConfig`): those of a file
    written by an older version, which stored only some, are refused with what to do."""
    if not isinstance(stored, dict):
        raise TypeError(f"imitation is {type(stored).__name__}, expected an object")
    missing = sorted({f.name for f in fields(ImitationConfig)} - set(stored))
    if missing:
        raise OlderRunFormatError(
            f"{path} was written by an older version of iomnav (its imitation settings lack {missing}); {CONVERSION}, "
            "or train in a new --out"
        )
    return from_options(ImitationConfig, stored, f"{path} imitation field")


def _check_resumable(run_dir: Path, settings: TrainSettings) -> None:
    previous = read_settings(run_dir)
    if previous is None:
        return
    stored, current = asdict(previous), asdict(settings)
    differ = [key for key in stored if key not in FREE_ON_RESUME and stored[key] != current[key]]
    if differ:
        listed = "; ".join(f"{key} is {stored[key]!r} there, {current[key]!r} now" for key in differ)
        raise ValueError(
            f"{run_dir} holds a run with other settings ({listed}); choose another --out, or the settings of {run_dir / RUN_FILE} to resume."
        )


def _validated(settings: TrainSettings) -> tuple[Any, TrainSettings, int]:
    """Every check that needs no model, before anything is written: (zoo config, the settings with their
    env kwargs resolved, steps)."""
    if settings.algo not in ALGOS:
        raise ValueError(f"Unknown algo {settings.algo!r}; choose from {sorted(ALGOS)}.")
    if settings.vec_env not in VEC_ENVS:
        raise ValueError(f"Unknown vec_env {settings.vec_env!r}; choose from {sorted(VEC_ENVS)}.")
    if not 0 <= settings.seed < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {settings.seed}; give a smaller --seed.")
    check_device(settings.device)
    config = load_zoo_config(settings.conf_file, settings.env_id)
    settings = resolved_settings(settings)
    try:
        ObjectNavEnv(**settings.env_kwargs).close()
    except (TypeError, ValueError, OverflowError) as error:
        raise ValueError(
            f"The env settings {settings.env_overrides} are refused: {error} Fix or remove that --env-kwarg."
        ) from None
    total = settings.timesteps if settings.timesteps is not None else config.n_timesteps
    return config, settings, total


def check_device(device: str) -> str:
    """``device`` when torch can use it: ``cpu``, ``auto`` (a GPU when there is one), ``cuda`` or
    ``cuda:N`` (refused where no GPU is visible, rather than falling back to the CPU unsaid).

    :param device: the device's name.
    """
    if device in ("cpu", "auto"):
        return device
    if device != "cuda" and not device.startswith("cuda:"):
        raise ValueError(f"Unknown device {device!r}; choose cpu, cuda or auto.")
    if not th.cuda.is_available():
        raise ValueError(f"--device {device}: torch sees no CUDA GPU here; give --device cpu (or auto).")
    return device


def _new_model(
    algo: type[BaseAlgorithm], config: Any, vec_env: Any, settings: TrainSettings, tensorboard: Path
) -> BaseAlgorithm:
    policy_kwargs = {**config.algo_kwargs.get("policy_kwargs", {}), **settings.policy_overrides}
    algo_kwargs = {**config.algo_kwargs, "policy_kwargs": policy_kwargs}
    try:
        return algo(
            config.policy,
            vec_env,
            seed=settings.seed,
            device=settings.device,
            verbose=0,
            tensorboard_log=str(tensorboard),
            **algo_kwargs,
        )
    except (TypeError, ValueError, RuntimeError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(
            f"The policy settings {policy_kwargs} are refused ({reason}); fix or remove that --policy-kwarg."
        ) from None


def load_current(algo: type[BaseAlgorithm], path: Path, **kwargs: Any) -> BaseAlgorithm:
    """``algo.load(path, **kwargs)`` for a model of this version's format; ``OlderRunFormatError`` (before
    SB3 compares its spaces with an env's, which would not say what to do) for an older one.

    :param algo: the model's class.
    :param path: a model zip.
    """
    check_observation_keys(path)
    return algo.load(path, **kwargs)


def _load(algo: type[BaseAlgorithm], path: Path, vec_env: Any, settings: TrainSettings, tensorboard: Path) -> Any:
    return load_current(algo, path, env=vec_env, device=settings.device, tensorboard_log=str(tensorboard))


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM (``kill``, a scheduler's stop) raises ``KeyboardInterrupt`` as
    Ctrl-C does, so that it saves what Ctrl-C saves (only in the main thread, where signals land)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _tensorboard_logger(tensorboard: Path, steps: int) -> Logger:
    """SB3's TensorBoard logger for ``tensorboard/run_<latest>``; a resumed run (``steps`` > 0) hides
    what the interrupted one logged after its checkpoint, which is done again (TensorBoard's purge)."""
    folder = tensorboard / f"run_{get_latest_run_id(str(tensorboard), 'run')}"
    _wait_past_event_files(folder)
    output = TensorBoardOutputFormat.__new__(TensorBoardOutputFormat)
    output.writer = SummaryWriter(log_dir=str(folder), purge_step=steps + 1 if steps else None)
    output._is_closed = False
    return Logger(str(folder), [output])


def _wait_past_event_files(folder: Path) -> None:
    """Wait (at most a second) until a new event file in ``folder`` sorts after those there: TensorBoard
    reads a folder's files in name order, and a name starts with the second it was made in, then the
    host and the pid, so a run resumed within the second its interrupted run started would come first.
    """
    made = [int(path.name.split(".")[3]) for path in folder.glob("events.out.tfevents.*") if path.name.count(".") >= 3]
    if made:
        time.sleep(min(max(max(made) + 1 - time.time(), 0.0), 1.0))


def saved_steps(path: Path) -> int | None:
    """The steps a saved SB3 model had trained, read from its ``data`` (nothing is unpickled, and
    the model need not fit today's env); None for a file that is damaged or no SB3 model.

    :param path: a model ``.zip``.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, zipfile.BadZipFile, KeyError, ValueError, TypeError):
        return None


def _finished_or_latest(
    run_dir: Path, load: Callable[[Path], BaseAlgorithm], load_alone: Callable[[Path], BaseAlgorithm], total: int
) -> tuple[BaseAlgorithm | None, bool]:
    """The model to go on from: ``model.zip`` or the checkpoint with the most steps, whichever has
    more (loaded by ``load``), and whether it is finished: ``model.zip`` with ``total`` steps or more,
    decided by what the file says and loaded without the env by ``load_alone`` (a finished run is
    never trained again, even where its spaces are not today's env's). (None, False): nothing to go
    on from."""
    final = run_dir / FINAL_MODEL
    steps = saved_steps(final) if final.exists() else None
    if steps is not None and steps >= total:
        return load_alone(final), True
    if final.exists() and steps is None:
        warnings.warn(f"Skipped {final}: not a readable SB3 model.", RuntimeWarning, stacklevel=3)
    saved = checkpoints_newest_first(run_dir / "checkpoints")
    if steps is not None:
        saved = [path for path in saved if checkpoint_steps(path) > steps] + [final]
    if not saved:
        return None, False
    model, resume_from = load_first_valid(
        saved, load, f"a checkpoint of {run_dir} to resume from (delete the damaged ones, or choose another --out)"
    )
    print(f"Resuming from {resume_from} ({model.num_timesteps} steps done)")
    return model, False


def train(
    settings: TrainSettings, progress_bar: bool = True, stop_check: Callable[[], None] | None = None
) -> BaseAlgorithm:
    """Run (or resume) a training run; returns the trained model, saved as ``<run_dir>/model.zip``.

    Every setting is checked before anything is written. One process at a time trains a run
    folder (another is refused at once, naming the one that holds it). A finished run (its
    ``model.zip`` has the steps asked for) is returned as it is, nothing written. Otherwise a run
    goes on from ``model.zip`` or its newest checkpoint that loads, whichever has more steps;
    imitation resumes from its last finished phase and is skipped once ``imitation.zip`` exists.
    Ctrl-C or SIGTERM saves a checkpoint before stopping. Every file is written through a
    temporary file, so a crash never leaves one half written.

    :param settings: the run.
    :param progress_bar: whether to show SB3's progress bar.
    :param stop_check: called at every step; when it raises, a checkpoint of the last update is saved
        and the error propagates (a sweep worker that may have lost its trial stops this way).
    """
    run_dir = writable_folder(settings.run_dir, "--out")
    refuse_if_written(run_dir)  # at once, before the slower checks
    config, settings, total = _validated(settings)
    env_kwargs = env_kwargs_of(settings)
    th.set_num_threads(settings.torch_threads)
    _check_resumable(run_dir, settings)
    tensorboard = run_dir / "tensorboard"
    algo = ALGOS[settings.algo]
    vec_env = make_vec_env(
        ObjectNavEnv,
        n_envs=settings.n_envs or config.n_envs,
        seed=settings.seed,
        env_kwargs=env_kwargs,
        monitor_kwargs=config.monitor_kwargs or {"info_keywords": ("is_success",)},
        vec_env_cls=VEC_ENVS[settings.vec_env],
    )
    try:
        fresh = _new_model(algo, config, vec_env, settings, tensorboard)  # checks the policy settings
        with writer_lock(run_dir), _sigterm_as_interrupt():
            _check_resumable(run_dir, settings)  # again: another process may have started it meanwhile
            model, finished = _finished_or_latest(
                run_dir,
                lambda path: _load(algo, path, vec_env, settings, tensorboard),
                lambda path: load_current(algo, path, device=settings.device),
                total,
            )
            if finished:
                print(
                    f"{run_dir} holds a finished run ({model.num_timesteps} steps in {run_dir / FINAL_MODEL}): "
                    f"nothing to train. To train it longer, give --timesteps above {model.num_timesteps}."
                )
                return model
            steps = model.num_timesteps if model is not None else 0
            recorded = replace(settings, timesteps=max(total, steps)) if steps > total else settings
            write_text_atomic(run_dir / RUN_FILE, recorded.to_json())
            if model is None:
                model = fresh
                _prepare_fresh(model, settings, env_kwargs, run_dir, progress_bar)
            stop = [StopCallback(stop_check, run_dir / "checkpoints")] if stop_check else []
            return _learn(model, config, settings, env_kwargs, run_dir, max(total, steps), progress_bar, stop)
    finally:
        vec_env.close()


def _prepare_fresh(
    model: BaseAlgorithm, settings: TrainSettings, env_kwargs: dict[str, Any], run_dir: Path, progress_bar: bool
) -> None:
    """Give a new model its imitation weights: from ``imitation.zip``, or by imitation pre-training."""
    if (run_dir / IMITATION_CHECKPOINT).exists():
        model.set_parameters(str(run_dir / IMITATION_CHECKPOINT), device=settings.device)
        print(f"Loaded imitation weights from {run_dir / IMITATION_CHECKPOINT}")
        shutil.rmtree(run_dir / IMITATION_POINTS, ignore_errors=True)
    elif settings.imitation is not None:
        try:
            _imitation_phase(model, settings, env_kwargs, run_dir, progress_bar)
        except KeyboardInterrupt:
            kept = latest_imitation_point(run_dir / IMITATION_POINTS)
            print(
                f"\nInterrupted during imitation pre-training: kept {kept[1] if kept else 'nothing of it'}; "
                "run the same command again to go on from there.",
                file=sys.stderr,
            )
            raise


def _learn(
    model: BaseAlgorithm,
    config: Any,
    settings: TrainSettings,
    env_kwargs: dict[str, Any],
    run_dir: Path,
    total: int,
    progress_bar: bool,
    extra_callbacks: list[Any],
) -> BaseAlgorithm:
    """RL up to ``total`` steps (the evaluation due at a checkpoint first), then ``model.zip``."""
    checkpoints = run_dir / "checkpoints"
    evaluation = ProtocolEvalCallback(
        settings.eval_freq, env_kwargs, settings.eval_episodes_per_room_type, log_path=run_dir / "evaluations.jsonl"
    )
    callbacks = CallbackList(
        [
            *config.callbacks,
            CheckpointEveryCallback(settings.checkpoint_freq, checkpoints),
            evaluation,
            *extra_callbacks,
        ]
    )
    model.set_logger(_tensorboard_logger(run_dir / "tensorboard", model.num_timesteps))
    remaining = max(total - model.num_timesteps, 0)
    try:
        if remaining:
            model.learn(
                remaining, callback=callbacks, reset_num_timesteps=False, progress_bar=progress_bar, tb_log_name="run"
            )
        else:  # stopped at its last checkpoint: the evaluation that was due there
            evaluation.init_callback(model)
            evaluation.on_training_start({}, {})
        save_model(model, run_dir / FINAL_MODEL)
    except KeyboardInterrupt:
        path = save_checkpoint(model, checkpoints)
        print(f"\nInterrupted: saved {path}; run the same command again to resume.")
        raise
    finally:
        model.logger.close()
    save_checkpoint(model, checkpoints)
    return model


def latest_imitation_point(folder: Path) -> tuple[int, Path] | None:
    """The last finished imitation phase saved in ``folder`` (0: pre-training on the expert's
    episodes, k: DAgger round k) and its file, or None."""
    points = sorted(folder.glob(f"{POINT_PREFIX}*[0-9].pt"), key=lambda p: int(p.stem[len(POINT_PREFIX) :]))
    return (int(points[-1].stem[len(POINT_PREFIX) :]), points[-1]) if points else None


def _save_point(folder: Path, phase: int, model: BaseAlgorithm, losses: list[float]) -> None:
    """The weights after ``phase``, its losses, and torch's random state (NTMA's dropout draws from it)."""
    with atomic_path(folder / f"{POINT_PREFIX}{phase}.pt") as partial:
        th.save({"policy": model.policy.state_dict(), "losses": losses, "torch_rng": th.get_rng_state()}, partial)


def _load_point(folder: Path, phase: int, model: BaseAlgorithm) -> list[float]:
    """Back to where ``phase`` ended (weights and random state); returns its losses."""
    path = folder / f"{POINT_PREFIX}{phase}.pt"
    try:
        point = th.load(path, map_location=model.device, weights_only=True)
        model.policy.load_state_dict(point["policy"])
        th.set_rng_state(point["torch_rng"].cpu())
    except Exception as error:  # a damaged file
        raise ValueError(
            f"{path} is damaged ({type(error).__name__}: {error}); delete it to redo that phase."
        ) from None
    return point["losses"]


def _imitation_phase(
    model: BaseAlgorithm, settings: TrainSettings, env_kwargs: dict[str, Any], run_dir: Path, progress_bar: bool
) -> None:
    """Imitation pre-training, then the DAgger rounds; each phase leaves a point in
    ``imitation_points/`` (the policy's weights, written atomically) that a rerun goes on from."""
    config = settings.imitation
    points = run_dir / IMITATION_POINTS
    latest = latest_imitation_point(points)
    done = min(latest[0], config.dagger_rounds) if latest else -1  # the phases finished before
    env = ObjectNavEnv(**env_kwargs)
    episodes = []
    if done < config.dagger_rounds:  # the expert's episodes are trained on in every phase still to do
        with tqdm(total=config.episodes, desc="expert episodes", disable=not progress_bar) as bar:
            episodes = collect_expert_episodes(env, config, progress=bar.update)
    if done < 0:
        with tqdm(total=config.epochs, desc="imitation epochs", disable=not progress_bar) as bar:

            def report(info: dict[str, Any]) -> None:
                bar.set_postfix(loss=f"{info['loss']:.3f}")
                bar.update(1)

            losses = pretrain(model.policy, episodes, config, progress=report)
        _save_point(points, 0, model, losses)
    else:
        losses = _load_point(points, 0, model)
        print(f"Imitation: going on after phase {done} of {config.dagger_rounds} ({points})")
    dagger_losses: list[float] = []
    if 0 < done == config.dagger_rounds:
        dagger_losses = _load_point(points, done, model)
    elif config.dagger_rounds:
        learner_envs = [ObjectNavEnv(**env_kwargs) for _ in range(DAGGER_ENVS)]
        for phase in range(1, done + 1):  # the rounds done: their episodes again, from the weights they had
            episodes.extend(dagger_round_episodes(model.policy, learner_envs, config, phase - 1))
            dagger_losses = _load_point(points, phase, model)
        with tqdm(
            total=config.dagger_rounds, initial=max(done, 0), desc="DAgger rounds", disable=not progress_bar
        ) as bar:

            def report_round(info: dict[str, Any]) -> None:
                dagger_losses.append(info["loss"])
                _save_point(points, info["round"], model, dagger_losses)
                bar.set_postfix(loss=f"{info['loss']:.3f}", episodes=info["episodes"])
                bar.update(1)

            dagger(model.policy, learner_envs, episodes, config, progress=report_round, first_round=max(done, 0))
    _finish_imitation(model, env, config, run_dir, losses, dagger_losses)


def _finish_imitation(
    model: BaseAlgorithm,
    env: ObjectNavEnv,
    config: ImitationConfig,
    run_dir: Path,
    losses: list[float],
    dagger_losses: list[float],
) -> None:
    """Measure the imitation policy on 100 held-out expert episodes, write ``imitation.json`` and
    ``imitation.zip``, and drop the phases' points."""
    held_out = collect_expert_episodes(env, replace(config, episodes=100, seed=config.seed + 1))
    accuracy = expert_accuracy(model.policy, held_out)
    print(
        f"Imitation: losses per epoch {[round(loss, 3) for loss in losses]}, accuracy on 100 held-out episodes {accuracy:.3f}"
    )
    record = {"losses": losses, "dagger_losses": dagger_losses, "held_out_accuracy": accuracy, "config": asdict(config)}
    write_text_atomic(run_dir / "imitation.json", json.dumps(record, indent=1))
    save_model(model, run_dir / IMITATION_CHECKPOINT)
    shutil.rmtree(run_dir / IMITATION_POINTS, ignore_errors=True)


def load_run_model(path: str | Path, device: str = "cpu") -> tuple[BaseAlgorithm, dict[str, Any], str]:
    """Load a model: a shipped one (``pretrained:NAME``), a ``.zip``, or a run folder's newest one
    that loads (``model.zip``, then the checkpoints, most steps first). Loading unpickles code stored
    in the file: load only models you trust. Nothing else of a run folder runs: ``run.json``, which
    records the env kwargs, is read as data.

    :param path: ``pretrained:NAME``, a run folder or a model ``.zip`` (its folder's ``run.json``
        gives algo and env).
    :param device: where the model goes (``cpu``, ``cuda``, ``auto``), whichever it was trained on.
    :return: (model, env kwargs, env id).
    """
    check_device(device)
    if str(path).startswith(pretrained.PREFIX):
        entry = pretrained.pretrained_entry(str(path))
        candidates = [pretrained.FOLDER / entry["file"]]
        algo, env_kwargs, env_id = entry["algo"], dict(entry["env_kwargs"]), entry["env_id"]
    else:
        candidates = _model_files(Path(path))
        run_dir = Path(path) if Path(path).is_dir() else Path(path).parent
        settings = read_settings(run_dir)
        if settings is not None:
            algo, env_kwargs, env_id = settings.algo, env_kwargs_of(settings), settings.env_id
        else:
            algo, env_id = "ppo_lstm", "ObjectNav-IOM-v0"
            env_kwargs = dict(ENV_IDS[env_id])
    model, _ = load_first_valid(
        candidates,
        lambda candidate: load_current(ALGOS[algo], candidate, device=device),
        f"a {ALGOS[algo].__name__} model (a damaged file, or a model of another algo)",
    )
    _check_iom_rows(model, env_kwargs, path)
    return model, env_kwargs, env_id


def _check_iom_rows(model: BaseAlgorithm, env_kwargs: dict[str, Any], path: str | Path) -> None:
    """``OlderRunFormatError`` for a model whose IOM rows are not those its env settings give: a RoboTHOR
    run written when the apartments' default was 14 rows, and not converted since."""
    space = model.observation_space
    rows = iom_rows_of(env_kwargs)
    if isinstance(space, spaces.Dict) and "iom" in space.spaces and space["iom"].shape[0] != rows:
        raise OlderRunFormatError(
            f"{path} holds a model of {space['iom'].shape[0]} IOM rows, but its env settings give {rows} "
            f"(the apartments' default was 14 rows before it became {APARTMENT_IOM_ROWS}); {CONVERSION}."
        )


def _model_files(path: Path) -> list[Path]:
    """The model files to try for a run folder or a ``.zip``, the preferred first."""
    if path.is_dir():
        final = [path / FINAL_MODEL] if (path / FINAL_MODEL).exists() else []
        candidates = final + checkpoints_newest_first(path / "checkpoints")
        if not candidates:
            raise ValueError(f"{path} holds no {FINAL_MODEL} and no checkpoint.")
        return candidates
    if path.exists():
        return [path]
    raise ValueError(f"No model at {path}.")
