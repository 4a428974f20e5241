"""The iomnav command line: train, evaluate, ablate, tune, plot, and the AI2-THOR data tools.

Only the chosen command's options are built, and each command imports what it needs when it runs,
so that ``iomnav --help`` answers at once.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from iomnav_sb3 import ENV_IDS
from iomnav_sb3.constants import EPISODES_PER_ROOM_TYPE, REFERENCE_AGENTS
from iomnav_sb3.files import describe_os_error, plain_name, writable_folder
from iomnav_sb3.pretrained import PREFIX as PRETRAINED

SPLITS = ("train", "val", "test")
EVALUATION_STEM = "evaluation"  # <run>/evaluation.json and .md: a run's evaluation in its own folder
DISTRIBUTED_MODULES = ("optuna", "psycopg2")
DISTRIBUTED_HINT = "install the distributed extra: pip install 'iomnav-sb3[distributed]'"


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default, except where there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help_text = action.help or ""
        nothing = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if nothing or "default" in help_text or not action.option_strings:
            return help_text
        default = " ".join(map(str, action.default)) if isinstance(action.default, list) else action.default
        return f"{help_text} (default: {default})" if help_text else f"(default: {default})"


def whole_number(minimum: int, meaning: str = "", below: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum`` (and below ``below``, when given).

    :param minimum: the smallest value accepted.
    :param meaning: what ``minimum`` means, said in the error (for example "0: no imitation").
    :param below: the first value too large, or None.
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            hint = f" ({meaning})" if meaning else ""
            raise argparse.ArgumentTypeError(f"must be at least {minimum}{hint}, got {value}")
        if below is not None and value >= below:
            raise argparse.ArgumentTypeError(f"must be below {below}, got {value}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


def fraction(zero_allowed: bool) -> Callable[[str], float]:
    """An argparse type: a number in [0, 1) (``zero_allowed``) or in (0, 1]."""
    interval = "[0, 1)" if zero_allowed else "(0, 1]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {interval}, got {text!r}") from None
        if not (0.0 <= value < 1.0 if zero_allowed else 0.0 < value <= 1.0):
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {value}")
        return value

    parse.__name__ = f"number in {interval}"
    return parse


POSITIVE = whole_number(1)
SEED = whole_number(0, "seeds are non-negative", below=2**32)  # numpy's seeds
DEVICES = ("cpu", "cuda", "auto")  # --device (trainer.check_device also takes cuda:N)
DEVICE_HELP = (
    "torch device: cpu (fastest for the embedded simulator's small inputs), cuda, or auto (a GPU where there is one)"
)
TRAJECTORY_EPISODES = 1000  # --episode + --count: the protocol's list of 250 per room type


def _key_values(pairs: list[str] | None) -> dict[str, Any]:
    """``["reward=sparse", "iom_rows=8"]`` -> ``{"reward": "sparse", "iom_rows": 8}`` (YAML values)."""
    import yaml

    result = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"expected KEY=VALUE, got {pair!r}")
        result[key] = yaml.safe_load(value)
    return result


def _imitation(args: argparse.Namespace) -> Any:
    """The ``ImitationConfig`` of the imitation options (None for ``--imitation-episodes 0``); the DAgger
    sizes are the config's defaults where DAgger is off, so that they mean nothing there."""
    from iomnav_sb3.training.imitation import RECIPE, ImitationConfig

    if args.imitation_episodes == 0:
        return None
    rounds = RECIPE.dagger_rounds if args.dagger_rounds is None else args.dagger_rounds
    dagger = {}
    if rounds:
        dagger = dict(
            dagger_rounds=rounds,
            dagger_episodes=args.dagger_episodes or RECIPE.dagger_episodes,
            dagger_epochs=args.dagger_epochs or RECIPE.dagger_epochs,
        )
    return ImitationConfig(
        episodes=args.imitation_episodes,
        epochs=args.imitation_epochs,
        exploration=args.exploration,
        done_weight=args.done_weight,
        **dagger,
    )


def home_of(model: str) -> Path:
    """Where a model's outputs go unless ``--out`` says otherwise: its run folder (the folder of a
    ``.zip`` or ``.json`` file), ``runs/<name>`` for a reference policy, ``runs/pretrained_<name>``
    for a shipped one.

    :param model: a run folder, a file in one, a reference policy's name, or ``pretrained:NAME``.
    """
    if model in REFERENCE_AGENTS:
        return Path("runs") / model
    if model.startswith(PRETRAINED):
        return Path("runs") / f"pretrained_{plain_name(model.removeprefix(PRETRAINED), 'A pretrained name')}"
    path = Path(model)
    return path.parent if path.suffix in (".zip", ".json") else path


def _add_training_arguments(parser: argparse.ArgumentParser) -> None:
    from iomnav_sb3.training.imitation import RECIPE, RECIPE_TIMESTEPS  # loads torch: only for commands that train

    parser.add_argument("--env", default="ObjectNav-IOM-v0", choices=tuple(ENV_IDS), help="registered env id")
    parser.add_argument(
        "--timesteps",
        type=whole_number(0, "0: imitation only"),
        default=RECIPE_TIMESTEPS,
        help="RecurrentPPO (or PPO) steps after imitation (0: imitation pre-training only)",
    )
    parser.add_argument("--n-envs", type=POSITIVE, default=None, help="parallel envs (default: the config's n_envs)")
    parser.add_argument(
        "--vec-env",
        default="dummy",
        choices=("dummy", "subproc"),
        help="dummy: envs stepped in this process (fastest for the embedded simulator); subproc: one process per env (for slow backends)",
    )
    parser.add_argument(
        "--imitation-episodes",
        type=whole_number(0, "0: no imitation"),
        default=RECIPE.episodes,
        help="expert episodes for imitation pre-training (0: none)",
    )
    parser.add_argument(
        "--imitation-epochs",
        type=POSITIVE,
        default=RECIPE.epochs,
        help="passes of imitation pre-training over the expert episodes",
    )
    parser.add_argument(
        "--exploration",
        type=fraction(zero_allowed=True),
        default=RECIPE.exploration,
        help="share of random motion actions in expert episodes, in [0, 1)",
    )
    parser.add_argument(
        "--done-weight",
        type=fraction(zero_allowed=False),
        default=RECIPE.done_weight,
        help="weight of the expert's Done labels in the imitation loss, in (0, 1]: below 1 the learner waits where "
        "it cannot tell whether the target is visible yet",
    )
    parser.add_argument(
        "--dagger-rounds",
        type=whole_number(0, "0: no DAgger"),
        default=None,
        help=f"after imitation, rounds of the policy's own episodes labelled by the expert and trained on (default: "
        f"{RECIPE.dagger_rounds}, none without imitation; 0: none)",
    )
    parser.add_argument(  # default None: given without --dagger-rounds, it is refused rather than ignored
        "--dagger-episodes",
        type=POSITIVE,
        default=None,
        help=f"the policy's episodes per DAgger round (default: {RECIPE.dagger_episodes})",
    )
    parser.add_argument(
        "--dagger-epochs",
        type=POSITIVE,
        default=None,
        help=f"passes over all episodes so far after each DAgger round (default: {RECIPE.dagger_epochs})",
    )
    parser.add_argument("--device", default="cpu", choices=DEVICES, help=DEVICE_HELP)


def _add_run_arguments(parser: argparse.ArgumentParser, config_help: str, out: str, out_help: str) -> None:
    """Options of a command that trains from a zoo config into a folder."""
    parser.add_argument(
        "--algo",
        default="ppo_lstm",
        choices=("ppo_lstm", "ppo"),
        help="ppo_lstm: RecurrentPPO + IOMLstmPolicy; ppo: PPO + IOMMultiInputPolicy",
    )
    parser.add_argument("--conf-file", default=None, help=f"{config_help} (default: zoo_configs/<algo>.yml)")
    parser.add_argument("--out", default=out, help=out_help)
    parser.add_argument("--seed", type=SEED, default=0, help="seed of the envs, the weights and the imitation episodes")
    _add_training_arguments(parser)


def _add_protocol_arguments(parser: argparse.ArgumentParser, default_episodes: int, default_repeats: int = 3) -> None:
    parser.add_argument("--split", default="test", choices=SPLITS, help="scenes to evaluate on")
    parser.add_argument("--episodes", type=POSITIVE, default=default_episodes, help="episodes per room type")
    parser.add_argument(
        "--repeats", type=POSITIVE, default=default_repeats, help="runs on different fixed episode lists, averaged"
    )


def _add_storage_arguments(parser: argparse.ArgumentParser, study_name: str, storage_default: str | None) -> None:
    parser.add_argument(
        "--storage",
        default=storage_default,
        help="Optuna storage shared by the workers: postgresql://user:password@host/db, or a journal file path (one machine)",
    )
    parser.add_argument("--study-name", default=study_name, help="the study's name in the storage")
    parser.add_argument(
        "--heartbeat-interval",
        type=POSITIVE,
        default=60,
        help="seconds between a running trial's heartbeats (database storage)",
    )
    parser.add_argument(
        "--grace-period",
        type=POSITIVE,
        default=180,
        help="seconds without heartbeat before a trial is failed and retried",
    )
    parser.add_argument("--max-retry", type=whole_number(0), default=3, help="retries of a trial whose worker died")


def _storage(args: argparse.Namespace) -> Any:
    from iomnav_sb3.experiments.storage import StorageSettings

    return StorageSettings(args.storage, args.study_name, args.heartbeat_interval, args.grace_period, args.max_retry)


def _progress(total: int, description: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="ep")


def _evaluate_and_report(
    factory: Callable[[], Any],
    name: str,
    env_kwargs: dict[str, Any],
    out: Path,
    stem: str,
    split: str,
    episodes: int,
    repeats: int,
    seed: int = 0,
    deterministic: bool = True,
    iom_codes_zeroed: bool = False,
    turn_memory_zeroed: bool = False,
) -> None:
    """Run the protocol, print the captioned table and write ``<out>/<stem>.json`` and ``.md``.

    :param factory: makes a fresh agent for each run.
    :param name: the method's name in the table.
    :param env_kwargs: the env settings of the agent.
    :param out: the output folder.
    :param stem: the output files' name.
    :param split: scenes to evaluate on.
    :param episodes: episodes per room type.
    :param repeats: runs on the episode lists of seeds ``seed``, ``seed + 1``, ...
    :param seed: seed of the first episode list.
    :param deterministic: whether the agent takes its most likely actions (recorded in the report).
    :param iom_codes_zeroed: whether the agent sees its IOM codes zeroed (recorded in the report).
    :param turn_memory_zeroed: whether the agent sees its turn memory zeroed (recorded in the report).
    """
    import torch as th

    from iomnav_sb3.evaluation import evaluate, report_markdown, write_report

    th.manual_seed(seed)  # sampled actions: the same draws for the same seed

    rooms = 1 if env_kwargs.get("dataset") == "robothor" else 4
    with _progress(episodes * rooms * repeats, f"evaluating {name} on {split}") as bar:
        report = evaluate(factory, split, episodes, repeats, seed=seed, env_kwargs=env_kwargs, progress=bar.update)
    report.update(deterministic=deterministic, iom_codes_zeroed=iom_codes_zeroed, turn_memory_zeroed=turn_memory_zeroed)
    json_path, md_path = write_report(report, name, out, stem)
    print(report_markdown(name, report))
    print(f"Wrote {json_path} and {md_path}")


def _training_settings(args: argparse.Namespace, run_dir: str, **more: Any) -> Any:
    """The ``TrainSettings`` of the options that ``_add_training_arguments`` built (train, ablate, tune), and
    ``more``."""
    from iomnav_sb3.training.trainer import TrainSettings

    return TrainSettings(
        run_dir=run_dir,
        env_id=args.env,
        timesteps=args.timesteps,
        n_envs=args.n_envs,
        vec_env=args.vec_env,
        imitation=_imitation(args),
        device=args.device,
        **more,
    )


def _run_settings(args: argparse.Namespace, **more: Any) -> Any:
    """The ``TrainSettings`` of the options that ``_add_run_arguments`` built (train, tune): those of
    :func:`_training_settings`, the algorithm, config and seed, and ``more``."""
    return _training_settings(
        args, args.out, algo=args.algo, conf_file=args.conf_file or f"{args.algo}.yml", seed=args.seed, **more
    )


def cmd_train(args: argparse.Namespace) -> None:
    from iomnav_sb3.evaluation import ModelAgent
    from iomnav_sb3.training.trainer import env_kwargs_of, train

    settings = _run_settings(
        args,
        env_overrides=_key_values(args.env_kwarg),
        policy_overrides=_key_values(args.policy_kwarg),
        eval_freq=args.eval_freq,
        eval_episodes_per_room_type=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq,
        torch_threads=args.torch_threads,
    )
    model = train(settings, progress_bar=not args.no_progress)
    print(f"{Path(args.out) / 'model.zip'} holds the model")
    if args.evaluate:
        name = Path(args.out).resolve().name
        _evaluate_and_report(
            lambda: ModelAgent(model, name),
            name,
            env_kwargs_of(settings),
            Path(args.out),
            EVALUATION_STEM,
            args.split,
            args.evaluate,
            args.repeats,
        )


def cmd_evaluate(args: argparse.Namespace) -> None:
    if args.model in REFERENCE_AGENTS:
        from iomnav_sb3.evaluation import reference_agent

        name = args.name or args.model
        env_kwargs = {"dataset": args.dataset, **_key_values(args.env_kwarg)}
        factory = lambda: reference_agent(args.model, args.seed)  # noqa: E731
    else:
        from iomnav_sb3.evaluation import ModelAgent
        from iomnav_sb3.evaluation.checks import uses_turn_memory
        from iomnav_sb3.training.trainer import load_run_model

        model, model_env_kwargs, _ = load_run_model(args.model, args.device)
        if args.zero_turn_memory and not uses_turn_memory(model):
            raise ValueError(f"--zero-turn-memory: the model of {args.model} has no turn memory; leave the flag out.")
        name = args.name or home_of(args.model).resolve().name
        env_kwargs = {**model_env_kwargs, **_key_values(args.env_kwarg)}
        factory = lambda: ModelAgent(  # noqa: E731
            model, name, not args.sample, args.zero_iom_codes, args.zero_turn_memory
        )
    if args.model in REFERENCE_AGENTS and (args.sample or args.zero_iom_codes or args.zero_turn_memory):
        raise ValueError(
            "--sample, --zero-iom-codes and --zero-turn-memory apply to a trained model, not to 'random' or 'oracle'."
        )
    _refuse_scene_choice(_key_values(args.env_kwarg))
    plain_name(name, "The report name (--name)")  # before the evaluation, not after it
    out, stem = (Path(args.out), name) if args.out else (home_of(args.model), EVALUATION_STEM)
    writable_folder(out, "--out")  # before the evaluation, not after it
    _evaluate_and_report(
        factory,
        name,
        env_kwargs,
        out,
        stem,
        args.split,
        args.episodes,
        args.repeats,
        args.seed,
        deterministic=not args.sample,
        iom_codes_zeroed=args.zero_iom_codes,
        turn_memory_zeroed=args.zero_turn_memory,
    )


def _refuse_scene_choice(overrides: dict[str, Any]) -> None:
    """The protocol's episode list chooses the scenes: an override that would too is refused, not ignored."""
    from iomnav_sb3.evaluation.episodes import SCENE_CHOICE_KWARGS

    chosen = sorted(set(overrides) & set(SCENE_CHOICE_KWARGS))
    if chosen:
        raise ValueError(
            f"--env-kwarg {', '.join(chosen)}: the evaluation protocol chooses the scenes by --split; "
            "give --split instead, or plot trajectory --room-type for one room type."
        )


def cmd_pretrained(args: argparse.Namespace) -> None:
    from iomnav_sb3.pretrained import figures_table

    print(figures_table())
    print(f"\nUse one: iomnav evaluate {PRETRAINED}NAME, iomnav plot trajectory {PRETRAINED}NAME, or in Python")
    print("iomnav_sb3.load_pretrained(NAME).")


def cmd_ablate(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments.ablation import AblationSettings, available_rows, run_ablation, write_comparison

    rows = args.rows or available_rows()
    settings = AblationSettings(
        _training_settings(args, args.out, eval_freq=args.eval_freq, checkpoint_freq=args.eval_freq),
        split=args.split,
        per_room_type=args.episodes,
        repeats=args.repeats,
    )
    if args.table_only:
        print(write_comparison(settings, rows, args.seeds))
    elif args.storage:
        from iomnav_sb3.experiments.ablation_worker import run_ablation_worker

        print(run_ablation_worker(settings, rows, args.seeds, _storage(args)))
    else:
        print(run_ablation(settings, rows, args.seeds))


def cmd_tune(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments.tuning import TuneSettings, best_trial_command, tune

    settings = TuneSettings(
        base=_run_settings(args),
        metric=args.metric,
        per_room_type=args.episodes,
        repeats=args.repeats,
        n_evaluations=args.n_evaluations,
        fixed=_key_values(args.fixed),
    )
    study = tune(settings, _storage(args), args.n_trials, args.sampler, args.pruner)
    print(best_trial_command(settings, study, args.study_name))


def cmd_plot(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments import plots

    if args.out is None:
        args.out = str(home_of(args.inputs[0]) / "plots")
    writable_folder(args.out, "--out")  # before the episodes are played, not after
    for path in plots.PLOTS[args.kind](args):
        print(f"Wrote {path}")


def _train_options(parser: argparse.ArgumentParser) -> None:
    _add_run_arguments(parser, "zoo config", "runs/default", "run folder (rerun the same command to resume)")
    parser.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="override an env kwarg (repeatable)")
    parser.add_argument(
        "--policy-kwarg", action="append", metavar="KEY=VALUE", help="override a policy kwarg (repeatable)"
    )
    parser.add_argument(
        "--eval-freq",
        type=POSITIVE,
        default=20_000,
        help="steps between val-split evaluations (TensorBoard, evaluations.jsonl)",
    )
    parser.add_argument(
        "--eval-episodes", type=POSITIVE, default=10, help="val episodes per room type at each evaluation"
    )
    parser.add_argument(
        "--checkpoint-freq", type=POSITIVE, default=20_000, help="steps between checkpoints in <out>/checkpoints"
    )
    parser.add_argument(
        "--torch-threads", type=POSITIVE, default=1, help="torch threads (one trains fastest on small CPUs)"
    )
    parser.add_argument(
        "--evaluate",
        type=whole_number(0, "0: no evaluation"),
        default=0,
        metavar="N",
        help="afterwards, evaluate on N episodes per room type into <out>/evaluation.json and .md (0: no evaluation)",
    )
    parser.add_argument("--split", default="test", choices=SPLITS, help="split of --evaluate")
    parser.add_argument("--repeats", type=POSITIVE, default=1, help="runs of --evaluate on different episode lists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _evaluate_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "model",
        help=f"a run folder, a model .zip, a shipped model {PRETRAINED}NAME (iomnav pretrained), or 'random' / 'oracle'",
    )
    _add_protocol_arguments(parser, EPISODES_PER_ROOM_TYPE)
    parser.add_argument(
        "--dataset",
        default="ithor",
        choices=("ithor", "robothor"),
        help="dataset of a reference policy (a model uses its own)",
    )
    parser.add_argument("--seed", type=SEED, default=0, help="seed of the first episode list (run r uses seed + r)")
    parser.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="override an env kwarg (repeatable)")
    parser.add_argument("--name", default=None, help="method name in the table (default: the run folder's name)")
    parser.add_argument(
        "--sample", action="store_true", help="sample a model's actions instead of taking the most likely"
    )
    parser.add_argument(
        "--zero-iom-codes",
        action="store_true",
        help="show a model IOM rows with their heading codes zeroed: what its results owe to its IOM",
    )
    parser.add_argument(
        "--zero-turn-memory",
        action="store_true",
        help="show a model a zero turn_memory observation: what its results (spinning) owe to its turn memory",
    )
    parser.add_argument(
        "--out",
        default=None,
        help="write <out>/<name>.json and .md (default: evaluation.json and .md in the run folder; in runs/<name> for random/oracle)",
    )
    parser.add_argument("--device", default="cpu", choices=DEVICES, help=DEVICE_HELP)


def _ablate_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rows", nargs="+", default=None, help="rows (default: every file in zoo_configs/ablations)")
    parser.add_argument("--seeds", nargs="+", type=SEED, default=[0, 1, 2], help="training seeds of each row")
    parser.add_argument(
        "--out", default="runs/ablation", help="folder of comparison.md and the runs/<row>_seed<n> run folders"
    )
    _add_training_arguments(parser)
    _add_protocol_arguments(parser, EPISODES_PER_ROOM_TYPE)
    parser.add_argument(
        "--eval-freq", type=POSITIVE, default=50_000, help="steps between val evaluations and checkpoints"
    )
    _add_storage_arguments(parser, "iomnav-ablation", None)
    parser.add_argument(
        "--table-only",
        action="store_true",
        help="train nothing: write comparison.md from the run folders that have finished (a row with some seeds)",
    )


def _tune_options(parser: argparse.ArgumentParser) -> None:
    _add_run_arguments(parser, "base zoo config", "runs/tune", "trial run folders: <out>/<study name>/trial_<n>")
    parser.add_argument("--metric", default="sr", choices=("sr", "spl"), help="val-split figure to maximise")
    _add_protocol_arguments(parser, 10, default_repeats=1)
    parser.add_argument("--n-trials", type=POSITIVE, default=20, help="trials this worker runs")
    parser.add_argument(
        "--n-evaluations", type=POSITIVE, default=1, help="val evaluations per trial (reported; pruning)"
    )
    parser.add_argument("--sampler", default="tpe", choices=("tpe", "random"), help="Optuna sampler")
    parser.add_argument("--pruner", default="median", choices=("median", "none"), help="Optuna pruner")
    parser.add_argument(
        "--fixed", action="append", metavar="PARAM=VALUE", help="a hyperparameter not to sample (repeatable)"
    )
    _add_storage_arguments(parser, "iomnav-tune", "runs/tune/optuna.log")


PLOT_KINDS = {
    "trajectory": "top-down pictures of episodes: path, start, end, collisions and the IOM's headings (Fig. 7); --gif adds an animation",
    "attention": "NTMA's mean attention weight by memory age (Fig. 6)",
    "collisions": "collisions per episode by room type, one bar per evaluation JSON file (Fig. 5)",
    "curves": "val-split SR, SPL and collisions against training steps, one line per run folder",
}
PLOT_OUT_HELP = "output folder (default: plots/ in the folder of the first input; runs/<name>/plots for random/oracle)"


def _plot_options(parser: argparse.ArgumentParser) -> None:
    kinds = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind, help_text in PLOT_KINDS.items():
        sub = kinds.add_parser(kind, help=help_text, description=help_text, formatter_class=HelpFormatter)
        if kind in ("trajectory", "attention"):
            sub.add_argument(
                "inputs",
                nargs=1,
                metavar="model",
                help=f"a run folder, a model .zip, {PRETRAINED}NAME"
                + (", or 'random' / 'oracle'" if kind == "trajectory" else ""),
            )
            sub.add_argument("--split", default="test", choices=SPLITS, help="scenes of the episodes")
            sub.add_argument("--seed", type=SEED, default=0, help="seed of the evaluation episode list")
            sub.add_argument("--count", type=POSITIVE, default=3 if kind == "trajectory" else 20, help="episodes")
        if kind == "trajectory":
            sub.add_argument("--episode", type=whole_number(0), default=0, help="first episode of the (filtered) list")
            sub.add_argument(
                "--room-type",
                default=None,
                choices=("kitchen", "living_room", "bedroom", "bathroom"),
                help="only episodes in this room type",
            )
            sub.add_argument(
                "--min-length",
                type=whole_number(1),
                default=5,
                help="only episodes whose shortest path L* has at least this many actions (the paper's long episodes: 5)",
            )
            sub.add_argument(
                "--gif", action="store_true", help="also write an animated GIF of each episode, the IOM filling in"
            )
        if kind == "collisions":
            sub.add_argument("inputs", nargs="+", metavar="report", help="evaluation JSON files")
        if kind == "curves":
            sub.add_argument("inputs", nargs="+", metavar="run", help="run folders")
        sub.add_argument("--out", default=None, help=PLOT_OUT_HELP)


def _pass_through(module: str) -> Callable[[list[str]], int]:
    def run(argv: list[str]) -> int:
        import importlib

        return importlib.import_module(module).main(argv)

    return run


# name: (help, add the options, run); a pass-through command parses its own options.
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None] | None, Callable[..., Any]]] = {
    "train": (
        "imitation pre-training, then RecurrentPPO (or PPO) with the IOM/NTMA policy, into a run folder",
        _train_options,
        cmd_train,
    ),
    "evaluate": (
        "the paper's protocol for a run or a reference policy: SR/SPL/SAE table, JSON and Markdown",
        _evaluate_options,
        cmd_evaluate,
    ),
    "ablate": (
        "train and evaluate the paper's ablation rows over seeds, and a table beside the paper's figures",
        _ablate_options,
        cmd_ablate,
    ),
    "tune": (
        "Optuna study of PPO/RecurrentPPO hyperparameters on val-split SR or SPL (needs the [distributed] extra)",
        _tune_options,
        cmd_tune,
    ),
    "plot": ("PNG figures (and GIFs) of episodes, attention, collisions and learning curves", _plot_options, cmd_plot),
    "pretrained": (
        "the trained models shipped with iomnav-sb3, their figures and the commands that trained them",
        lambda parser: None,
        cmd_pretrained,
    ),
    "export-offline": (
        "write embedded scenes in the offline AI2-THOR data format (docs/backends.md)",
        None,
        _pass_through("iomnav_sb3.envs.offline.export"),
    ),
    "crawl-thor": (
        "crawl live AI2-THOR scenes into the offline data format (docs/backends.md)",
        None,
        _pass_through("iomnav_sb3.envs.thor.crawl"),
    ),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``iomnav`` parser, with the options of ``command`` only (all commands are listed).

    :param command: the command whose options to build; None: none (enough for ``iomnav --help``).
    """
    parser = argparse.ArgumentParser(
        prog="iomnav",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
        epilog="'iomnav COMMAND --help' lists a command's options.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, add_options, run) in COMMANDS.items():
        sub = commands.add_parser(
            name, help=help_text, description=help_text, formatter_class=HelpFormatter, add_help=add_options is not None
        )
        if name == command and add_options is not None:
            add_options(sub)
            sub.set_defaults(func=run)
    return parser


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks that involve more than one option."""
    if args.command == "train" and args.timesteps == 0 and args.imitation_episodes == 0:
        parser.error(
            "--timesteps 0 with --imitation-episodes 0 trains nothing: give --timesteps N or --imitation-episodes N above 0"
        )
    if getattr(args, "dagger_rounds", None) and args.imitation_episodes == 0:  # given, not the default
        parser.error("--dagger-rounds needs imitation: give --imitation-episodes N above 0, or --dagger-rounds 0")
    for flag in ("dagger_episodes", "dagger_epochs"):
        if getattr(args, flag, None) is not None and (args.dagger_rounds == 0 or args.imitation_episodes == 0):
            parser.error(
                f"--{flag.replace('_', '-')} has no effect without DAgger rounds (--dagger-rounds 0 and "
                "--imitation-episodes 0 turn them off): leave it out, or give DAgger rounds"
            )
    if getattr(args, "episode", 0) + getattr(args, "count", 0) > TRAJECTORY_EPISODES:
        parser.error(f"--episode plus --count must be at most {TRAJECTORY_EPISODES} (the protocol's episode list)")


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``iomnav``; returns the exit status.

    :param argv: the arguments (default: ``sys.argv[1:]``).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    if command is not None and COMMANDS[command][1] is None:
        return COMMANDS[command][2](argv[1:])
    parser = build_parser(command)
    args = parser.parse_args(argv)
    _check(parser, args)
    try:
        args.func(args)
    except KeyboardInterrupt:  # Ctrl-C or, while training, SIGTERM: what it saved is said where it saved it
        print(f"iomnav {command}: interrupted.", file=sys.stderr)
        return 130
    except ValueError as error:  # bad input, a damaged file, a run folder another process writes
        print(f"error: {error}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as error:
        if error.name not in DISTRIBUTED_MODULES:
            raise
        print(f"error: iomnav {command} needs {error.name}: {DISTRIBUTED_HINT}", file=sys.stderr)
        return 2
    except OSError as error:  # a full disk, a folder made read-only meanwhile, ...
        print(f"error: {describe_os_error(error)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
