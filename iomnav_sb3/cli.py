"""The ``iomnav`` command line: train, evaluate, ablate, plot, and the AI2-THOR data tools."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from iomnav_sb3.evaluation.episodes import EPISODES_PER_ROOM_TYPE
from iomnav_sb3.files import plain_name
from iomnav_sb3.training.imitation import ImitationConfig


def _key_values(pairs: list[str] | None) -> dict[str, Any]:
    """``["reward=sparse", "iom_rows=8"]`` -> ``{"reward": "sparse", "iom_rows": 8}`` (YAML values)."""
    result = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: expected KEY=VALUE, got {pair!r}")
        result[key] = yaml.safe_load(value)
    return result


def _imitation(args: argparse.Namespace) -> dict[str, Any] | None:
    if args.imitation_episodes == 0:
        return None
    return {"episodes": args.imitation_episodes, "epochs": args.imitation_epochs, "exploration": args.exploration}


def _add_training_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="ObjectNav-IOM-v0", help="registered env id")
    parser.add_argument("--timesteps", type=int, default=None, help="RL steps (default: the config's n_timesteps)")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel envs (default: the config's n_envs)")
    parser.add_argument("--vec-env", default="dummy", choices=("dummy", "subproc"), help="subproc: one process per env (for slow backends)")
    parser.add_argument("--imitation-episodes", type=int, default=ImitationConfig.episodes, help="expert episodes for pre-training (0: none)")
    parser.add_argument("--imitation-epochs", type=int, default=ImitationConfig.epochs)
    parser.add_argument("--exploration", type=float, default=ImitationConfig.exploration, help="share of random actions in expert episodes")


def _add_run_arguments(parser: argparse.ArgumentParser, config_help: str, out: str, out_help: str) -> None:
    """Options of a command that trains from a zoo config into a folder."""
    parser.add_argument("--algo", default="ppo_lstm", choices=("ppo_lstm", "ppo"))
    parser.add_argument("--conf-file", default=None, help=f"{config_help} (default: zoo_configs/<algo>.yml)")
    parser.add_argument("--out", default=out, help=out_help)
    parser.add_argument("--seed", type=int, default=0)
    _add_training_arguments(parser)


def _add_protocol_arguments(parser: argparse.ArgumentParser, default_episodes: int) -> None:
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--episodes", type=int, default=default_episodes, help="episodes per room type")
    parser.add_argument("--repeats", type=int, default=3, help="runs on different fixed episode lists, averaged")


def _add_storage_arguments(parser: argparse.ArgumentParser, study_name: str, storage_default: str | None) -> None:
    parser.add_argument("--storage", default=storage_default,
                        help="Optuna storage shared by the workers: postgresql://user:password@host/db, or a journal file path (one machine)")
    parser.add_argument("--study-name", default=study_name)
    parser.add_argument("--heartbeat-interval", type=int, default=60, help="seconds between a running trial's heartbeats (database storage)")
    parser.add_argument("--grace-period", type=int, default=180, help="seconds without heartbeat before a trial is failed and retried")
    parser.add_argument("--max-retry", type=int, default=3, help="retries of a trial whose worker died")


def _storage(args: argparse.Namespace):
    from iomnav_sb3.experiments.tuning import StorageSettings

    return StorageSettings(args.storage, args.study_name, args.heartbeat_interval, args.grace_period, args.max_retry)


def _progress(total: int, description: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="ep")


def cmd_train(args: argparse.Namespace) -> None:
    from iomnav_sb3.evaluation import ModelAgent, evaluate, markdown_table, write_report
    from iomnav_sb3.training.trainer import TrainSettings, env_kwargs_of, train

    settings = TrainSettings(
        run_dir=args.out, algo=args.algo, env_id=args.env, conf_file=args.conf_file or f"{args.algo}.yml",
        timesteps=args.timesteps, n_envs=args.n_envs, seed=args.seed, env_overrides=_key_values(args.env_kwarg),
        policy_overrides=_key_values(args.policy_kwarg), imitation=_imitation(args), eval_freq=args.eval_freq,
        eval_episodes_per_room_type=args.eval_episodes, checkpoint_freq=args.checkpoint_freq, torch_threads=args.torch_threads,
        vec_env=args.vec_env,
    )
    try:
        model = train(settings, progress_bar=not args.no_progress)
    except KeyboardInterrupt:
        sys.exit(130)
    print(f"Saved {Path(args.out) / 'model.zip'}")
    if args.evaluate:
        env_kwargs = env_kwargs_of(settings)
        rooms = 1 if "RoboTHOR" in args.env else 4
        with _progress(args.evaluate * rooms * args.repeats, f"evaluating on {args.split}") as bar:
            report = evaluate(lambda: ModelAgent(model), args.split, args.evaluate, args.repeats, env_kwargs=env_kwargs, progress=bar.update)
        write_report(report, "evaluation", args.out)
        print(markdown_table({Path(args.out).name: report}))


def cmd_evaluate(args: argparse.Namespace) -> None:
    from iomnav_sb3.evaluation import REFERENCE_AGENTS, ModelAgent, evaluate, markdown_table, reference_agent, write_report
    from iomnav_sb3.training.trainer import load_run_model

    env_kwargs = _key_values(args.env_kwarg)
    if args.model in REFERENCE_AGENTS:
        name = args.name or args.model
        env_kwargs = {"dataset": args.dataset, **env_kwargs}
        factory = lambda: reference_agent(args.model, args.seed)  # noqa: E731
    else:
        model, model_env_kwargs, _ = load_run_model(args.model)
        path = Path(args.model).resolve()
        name = args.name or (path.parent.name if path.suffix == ".zip" else path.name)
        env_kwargs = {**model_env_kwargs, **env_kwargs}
        factory = lambda: ModelAgent(model, name)  # noqa: E731
    plain_name(name, "The report name (--name)")  # before the evaluation, not after it
    rooms = 1 if env_kwargs.get("dataset") == "robothor" else 4
    with _progress(args.episodes * rooms * args.repeats, f"evaluating {name}") as bar:
        report = evaluate(factory, args.split, args.episodes, args.repeats, seed=args.seed, env_kwargs=env_kwargs, progress=bar.update)
    json_path, md_path = write_report(report, name, args.out)
    print(markdown_table({name: report}))
    print(f"Wrote {json_path} and {md_path}")


def cmd_ablate(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments.ablation import AblationSettings, available_rows, run_ablation

    rows = args.rows or available_rows()
    settings = AblationSettings(
        out_dir=args.out, env_id=args.env, timesteps=args.timesteps, n_envs=args.n_envs, vec_env=args.vec_env, imitation=_imitation(args),
        split=args.split, per_room_type=args.episodes, repeats=args.repeats, eval_freq=args.eval_freq,
    )
    if args.storage:
        from iomnav_sb3.experiments.tuning import run_ablation_worker

        print(run_ablation_worker(settings, rows, args.seeds, _storage(args)))
    else:
        print(run_ablation(settings, rows, args.seeds))


def cmd_tune(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments.tuning import TuneSettings, tune

    settings = TuneSettings(
        out_dir=args.out, algo=args.algo, env_id=args.env, conf_file=args.conf_file, timesteps=args.timesteps,
        n_envs=args.n_envs, vec_env=args.vec_env, seed=args.seed, imitation=_imitation(args), metric=args.metric, per_room_type=args.episodes,
        repeats=args.repeats, n_evaluations=args.n_evaluations, fixed=_key_values(args.fixed),
    )
    study = tune(settings, _storage(args), args.n_trials, args.sampler, args.pruner)
    best = study.best_trial
    print(f"Best trial {best.number}: {args.metric} {best.value:.4f}, params {best.params}")
    print(f"Train it: iomnav train --algo {args.algo} --conf-file {best.user_attrs['run_dir']}/config.yml")


def cmd_plot(args: argparse.Namespace) -> None:
    from iomnav_sb3.experiments import plots

    outputs = plots.PLOTS[args.kind](args)
    for path in outputs:
        print(f"Wrote {path}")


def cmd_export_offline(argv: list[str]) -> int:
    from iomnav_sb3.envs.offline.export import main

    return main(argv)


def cmd_crawl_thor(argv: list[str]) -> int:
    from iomnav_sb3.envs.thor.crawl import main

    return main(argv)


PASS_THROUGH = {"export-offline": cmd_export_offline, "crawl-thor": cmd_crawl_thor}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="iomnav", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="imitation pre-training, then RecurrentPPO with our policy")
    _add_run_arguments(train, "zoo config", "runs/default", "run folder (rerun the same command to resume)")
    train.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="override an env kwarg")
    train.add_argument("--policy-kwarg", action="append", metavar="KEY=VALUE", help="override a policy kwarg")
    train.add_argument("--eval-freq", type=int, default=20_000, help="steps between val-split evaluations")
    train.add_argument("--eval-episodes", type=int, default=10, help="val episodes per room type at each evaluation")
    train.add_argument("--checkpoint-freq", type=int, default=20_000)
    train.add_argument("--torch-threads", type=int, default=1)
    train.add_argument("--evaluate", type=int, default=0, metavar="N", help="afterwards, evaluate on N episodes per room type")
    train.add_argument("--split", default="test", choices=("train", "val", "test"), help="split of --evaluate")
    train.add_argument("--repeats", type=int, default=1, help="runs of --evaluate")
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(func=cmd_train)

    evaluate = commands.add_parser("evaluate", help="the paper's protocol for a model or a reference policy")
    evaluate.add_argument("model", help="a run folder, a model .zip, or 'random' / 'oracle'")
    _add_protocol_arguments(evaluate, EPISODES_PER_ROOM_TYPE)
    evaluate.add_argument("--dataset", default="ithor", choices=("ithor", "robothor"), help="for reference policies")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the first episode list")
    evaluate.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE")
    evaluate.add_argument("--name", default=None, help="name in the table and of the output files")
    evaluate.add_argument("--out", default="results/evaluations")
    evaluate.set_defaults(func=cmd_evaluate)

    ablate = commands.add_parser("ablate", help="train and evaluate the paper's ablation rows over seeds")
    ablate.add_argument("--rows", nargs="+", default=None, help="rows (default: all files in zoo_configs/ablations)")
    ablate.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ablate.add_argument("--out", default="results/ablation")
    _add_training_arguments(ablate)
    _add_protocol_arguments(ablate, EPISODES_PER_ROOM_TYPE)
    ablate.add_argument("--eval-freq", type=int, default=50_000, help="steps between val evaluations and checkpoints")
    _add_storage_arguments(ablate, "iomnav-ablation", None)
    ablate.set_defaults(func=cmd_ablate)

    tune = commands.add_parser("tune", help="Optuna study of PPO/RecurrentPPO hyperparameters, val-split SR or SPL")
    _add_run_arguments(tune, "base zoo config", "runs/tune", "trial run folders: <out>/<study name>/trial_<n>")
    tune.add_argument("--metric", default="sr", choices=("sr", "spl"))
    tune.add_argument("--episodes", type=int, default=10, help="val episodes per room type")
    tune.add_argument("--repeats", type=int, default=1)
    tune.add_argument("--n-trials", type=int, default=20, help="trials this worker runs")
    tune.add_argument("--n-evaluations", type=int, default=1, help="val evaluations per trial (reported; pruning)")
    tune.add_argument("--sampler", default="tpe", choices=("tpe", "random"))
    tune.add_argument("--pruner", default="median", choices=("median", "none"))
    tune.add_argument("--fixed", action="append", metavar="PARAM=VALUE", help="a hyperparameter not to sample")
    _add_storage_arguments(tune, "iomnav-tune", "runs/tune/optuna.log")
    tune.set_defaults(func=cmd_tune)

    plot = commands.add_parser("plot", help="PNG figures: trajectory, attention, collisions, curves")
    from iomnav_sb3.experiments.plots import add_plot_arguments

    add_plot_arguments(plot)
    plot.set_defaults(func=cmd_plot)

    for name in PASS_THROUGH:
        commands.add_parser(name, help=f"see 'iomnav {name} --help'", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASS_THROUGH:
        return PASS_THROUGH[argv[0]](argv[1:])
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
