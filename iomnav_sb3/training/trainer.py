"""``iomnav train``: optional imitation pre-training, then RecurrentPPO (or PPO) from a zoo config,
with the envs stepped in-process (``vec_env="subproc"`` for slow backends), val-split evaluation in
TensorBoard, checkpoints and resume."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch as th
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from tqdm import tqdm

from iomnav_sb3 import ENV_IDS
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.options import from_options
from iomnav_sb3.files import write_text_atomic
from iomnav_sb3.training.callbacks import (
    CheckpointEveryCallback,
    ProtocolEvalCallback,
    checkpoints_newest_first,
    load_first_valid,
    save_checkpoint,
    save_model,
)
from iomnav_sb3.training.imitation import (
    ImitationConfig,
    collect_expert_episodes,
    dagger,
    expert_accuracy,
    pretrain,
)
from iomnav_sb3.training.zoo_config import load_zoo_config

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo_lstm": RecurrentPPO, "ppo": PPO}
VEC_ENVS = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}
RUN_FILE = "run.json"
IMITATION_CHECKPOINT = "imitation.zip"
DAGGER_ENVS = 16  # learner episodes played together in DAgger rounds
FINAL_MODEL = "model.zip"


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
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    imitation: dict[str, Any] | None = None  # ImitationConfig fields, or None to skip
    eval_freq: int = 20_000
    eval_episodes_per_room_type: int = 10
    checkpoint_freq: int = 20_000
    torch_threads: int = 1
    # "dummy" steps the envs in the training process. The embedded env steps at ~40k steps/s, so
    # inter-process messaging costs more than it saves ("subproc" measured 3.4x slower on 2 cores);
    # "subproc" (SubprocVecEnv, one process per env) pays off for slow backends such as live THOR.
    vec_env: str = "dummy"

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)


def env_kwargs_of(settings: TrainSettings) -> dict[str, Any]:
    """The ``ObjectNavEnv`` kwargs a run trains with (the registered id's, the config entry's, then
    overrides): evaluation must use the same."""
    if settings.env_id not in ENV_IDS:
        raise ValueError(f"Unknown env id {settings.env_id!r}; choose from {sorted(ENV_IDS)}.")
    config = load_zoo_config(settings.conf_file, settings.env_id)
    return {**ENV_IDS[settings.env_id], **config.env_kwargs, **settings.env_overrides}


def read_settings(run_dir: Path) -> TrainSettings | None:
    """The settings stored in ``<run_dir>/run.json``, or None when there is none; ``ValueError``
    naming the file when it is cut short, edited, or written by a version with other fields.

    :param run_dir: a run folder.
    """
    path = run_dir / RUN_FILE
    if not path.exists():
        return None
    try:
        stored = json.loads(path.read_text())
        if not isinstance(stored, dict):
            raise TypeError(f"expected a JSON object, got {type(stored).__name__}")
        return from_options(TrainSettings, stored, f"{path} field")
    except (json.JSONDecodeError, TypeError) as error:
        raise ValueError(
            f"{path} is damaged ({error}); restore it, or delete it to train this folder with the settings given now."
        ) from None


def _check_resumable(run_dir: Path, settings: TrainSettings) -> None:
    previous = read_settings(run_dir)
    if previous is None:
        return
    stored, current = asdict(previous), json.loads(settings.to_json())
    for free in ("timesteps", "run_dir"):  # a run may be extended, and its folder moved or named another way
        stored.pop(free)
        current.pop(free)
    if stored != current:
        raise ValueError(
            f"{run_dir} holds a run with other settings ({run_dir / RUN_FILE}); choose another --out or the same settings to resume."
        )


def train(settings: TrainSettings, progress_bar: bool = True) -> BaseAlgorithm:
    """Run (or resume) a training run; returns the trained model, saved as ``<run_dir>/model.zip``.

    Resuming: a run folder with checkpoints continues from the newest one that loads; the imitation
    phase is skipped once ``imitation.zip`` exists. Ctrl-C saves a checkpoint before stopping (during
    imitation it keeps nothing of it). Every file is written through a temporary file, so a crash
    never leaves one half written.
    """
    if settings.algo not in ALGOS:
        raise ValueError(f"Unknown algo {settings.algo!r}; choose from {sorted(ALGOS)}.")
    if settings.vec_env not in VEC_ENVS:
        raise ValueError(f"Unknown vec_env {settings.vec_env!r}; choose from {sorted(VEC_ENVS)}.")
    th.set_num_threads(settings.torch_threads)
    run_dir = Path(settings.run_dir)
    _check_resumable(run_dir, settings)
    write_text_atomic(run_dir / RUN_FILE, settings.to_json())
    config = load_zoo_config(settings.conf_file, settings.env_id)
    env_kwargs = env_kwargs_of(settings)
    n_envs = settings.n_envs or config.n_envs
    total = settings.timesteps if settings.timesteps is not None else config.n_timesteps
    vec_env = make_vec_env(
        ObjectNavEnv,
        n_envs=n_envs,
        seed=settings.seed,
        env_kwargs=env_kwargs,
        monitor_kwargs=config.monitor_kwargs or {"info_keywords": ("is_success",)},
        vec_env_cls=VEC_ENVS[settings.vec_env],
    )
    algo = ALGOS[settings.algo]
    checkpoints = run_dir / "checkpoints"
    saved = checkpoints_newest_first(checkpoints)
    try:
        if saved:
            model, resume_from = load_first_valid(
                saved,
                lambda path: algo.load(path, env=vec_env, device="cpu", tensorboard_log=str(run_dir / "tensorboard")),
                f"a checkpoint of {run_dir} to resume from (delete the damaged ones, or choose another --out)",
            )
            print(f"Resuming from {resume_from} ({model.num_timesteps} steps done)")
        else:
            policy_kwargs = {**config.algo_kwargs.get("policy_kwargs", {}), **settings.policy_overrides}
            algo_kwargs = {**config.algo_kwargs, "policy_kwargs": policy_kwargs}
            model = algo(
                config.policy,
                vec_env,
                seed=settings.seed,
                device="cpu",
                verbose=0,
                tensorboard_log=str(run_dir / "tensorboard"),
                **algo_kwargs,
            )
            if (run_dir / IMITATION_CHECKPOINT).exists():
                model.set_parameters(str(run_dir / IMITATION_CHECKPOINT), device="cpu")
                print(f"Loaded imitation weights from {run_dir / IMITATION_CHECKPOINT}")
            elif settings.imitation is not None:
                try:
                    _imitation_phase(model, settings, env_kwargs, run_dir)
                except KeyboardInterrupt:
                    print(
                        f"\nInterrupted during imitation pre-training: nothing of it is kept ({IMITATION_CHECKPOINT} is "
                        "written when it ends); run the same command again to start it over.",
                        file=sys.stderr,
                    )
                    raise
        callbacks = CallbackList(
            [
                *config.callbacks,
                CheckpointEveryCallback(settings.checkpoint_freq, checkpoints),
                ProtocolEvalCallback(
                    settings.eval_freq,
                    env_kwargs,
                    settings.eval_episodes_per_room_type,
                    log_path=run_dir / "evaluations.jsonl",
                ),
            ]
        )
        remaining = max(total - model.num_timesteps, 0)
        try:
            if remaining:
                model.learn(
                    remaining,
                    callback=callbacks,
                    reset_num_timesteps=False,
                    progress_bar=progress_bar,
                    tb_log_name="run",
                )
            save_model(model, run_dir / FINAL_MODEL)
        except KeyboardInterrupt:
            path = save_checkpoint(model, checkpoints)
            print(f"\nInterrupted: saved {path}; run the same command again to resume.")
            raise
        save_checkpoint(model, checkpoints)
        return model
    finally:
        vec_env.close()


def _imitation_phase(model: BaseAlgorithm, settings: TrainSettings, env_kwargs: dict[str, Any], run_dir: Path) -> None:
    config = ImitationConfig(**{"seed": settings.seed, **settings.imitation})  # each run seed its own expert data
    env = ObjectNavEnv(**env_kwargs)
    with tqdm(total=config.episodes, desc="expert episodes") as bar:
        episodes = collect_expert_episodes(env, config, progress=bar.update)
    with tqdm(total=config.epochs, desc="imitation epochs") as bar:

        def report(info: dict[str, Any]) -> None:
            bar.set_postfix(loss=f"{info['loss']:.3f}")
            bar.update(1)

        losses = pretrain(model.policy, episodes, config, progress=report)
    dagger_losses: list[float] = []
    if config.dagger_rounds:
        learner_envs = [ObjectNavEnv(**env_kwargs) for _ in range(DAGGER_ENVS)]
        with tqdm(total=config.dagger_rounds, desc="DAgger rounds") as bar:

            def report_round(info: dict[str, Any]) -> None:
                bar.set_postfix(loss=f"{info['loss']:.3f}", episodes=info["episodes"])
                bar.update(1)

            dagger_losses = dagger(model.policy, learner_envs, episodes, config, progress=report_round)
    held_out = collect_expert_episodes(
        env, ImitationConfig(**{**asdict(config), "episodes": 100, "seed": config.seed + 1})
    )
    accuracy = expert_accuracy(model.policy, held_out)
    print(
        f"Imitation: losses per epoch {[round(loss, 3) for loss in losses]}, accuracy on 100 held-out episodes {accuracy:.3f}"
    )
    write_text_atomic(
        run_dir / "imitation.json",
        json.dumps(
            {"losses": losses, "dagger_losses": dagger_losses, "held_out_accuracy": accuracy, "config": asdict(config)},
            indent=1,
        ),
    )
    save_model(model, run_dir / IMITATION_CHECKPOINT)


def load_run_model(path: str | Path) -> tuple[BaseAlgorithm, dict[str, Any], str]:
    """Load a model: a ``.zip``, or a run folder's newest one that loads (``model.zip``, then the
    checkpoints, most steps first). Loading unpickles code stored in the file: load only models you trust.

    :param path: a run folder or a model ``.zip`` (its folder's ``run.json`` gives algo and env).
    :return: (model, env kwargs, env id).
    """
    path = Path(path)
    run_dir = path if path.is_dir() else path.parent
    if path.is_dir():
        final = [run_dir / FINAL_MODEL] if (run_dir / FINAL_MODEL).exists() else []
        candidates = final + checkpoints_newest_first(run_dir / "checkpoints")
        if not candidates:
            raise ValueError(f"{run_dir} holds no {FINAL_MODEL} and no checkpoint.")
    elif path.exists():
        candidates = [path]
    else:
        raise ValueError(f"No model at {path}.")
    settings = read_settings(run_dir)
    if settings is not None:
        algo, env_kwargs, env_id = settings.algo, env_kwargs_of(settings), settings.env_id
    else:
        algo, env_id = "ppo_lstm", "ObjectNav-IOM-v0"
        env_kwargs = dict(ENV_IDS[env_id])
    model, _ = load_first_valid(
        candidates,
        lambda candidate: ALGOS[algo].load(candidate, device="cpu"),
        f"a {ALGOS[algo].__name__} model (a damaged file, or a model of another algo)",
    )
    return model, env_kwargs, env_id
