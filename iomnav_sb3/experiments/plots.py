"""``iomnav plot``: figures a person would rather look at than read (PNG files).

* ``trajectory``: one episode's top-down path with the IOM's passable/impassable headings and the
  target (the paper's Fig. 7);
* ``attention``: NTMA's mean attention weight by memory age (Fig. 6);
* ``collisions``: collisions per episode by room type and method, from evaluation JSON files (Fig. 5);
* ``curves``: val-split SR / SPL / collisions against training steps, from run folders.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from iomnav_sb3.envs import ObjectNavEnv  # noqa: E402
from iomnav_sb3.evaluation import REFERENCE_AGENTS, ModelAgent, evaluation_episodes, reference_agent  # noqa: E402
from iomnav_sb3.evaluation.agents import Agent  # noqa: E402
from iomnav_sb3.evaluation.episodes import protocol_env_kwargs  # noqa: E402
from iomnav_sb3.training.callbacks import read_evaluations  # noqa: E402


def _agent(model: str) -> tuple[Agent, dict]:
    if model in REFERENCE_AGENTS:
        return reference_agent(model), {}
    from iomnav_sb3.training.trainer import load_run_model

    loaded, env_kwargs, _ = load_run_model(model)
    return ModelAgent(loaded, Path(model).name), env_kwargs


def _play(agent: Agent, env: ObjectNavEnv, options: dict, on_step: Callable[[Agent, dict], None] | None = None) -> dict:
    observation, _ = env.reset(options=options)
    start = True
    while True:
        batch = {key: value[None] for key, value in observation.items()}
        action = int(agent.act(batch, np.array([start]), [env])[0])
        if on_step is not None:
            on_step(agent, observation)
        start = False
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info["episode_metrics"]


def plot_trajectory(args: argparse.Namespace) -> list[Path]:
    """Play the evaluation episodes ``--episode`` .. of ``--split`` and save each top-down picture."""
    agent, env_kwargs = _agent(args.model)
    episodes = evaluation_episodes(args.split, max(args.episode + args.count, 1), args.seed, env_kwargs)
    chosen = [e for e in episodes if args.room_type in (None, e.room_type)][args.episode:args.episode + args.count]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for spec in chosen:
        env = ObjectNavEnv(scenes=[spec.scene], render_mode="rgb_array", **protocol_env_kwargs(env_kwargs))
        metrics = _play(agent, env, spec.reset_options())
        picture = Image.fromarray(env.render())
        scale = max(1, 480 // max(picture.size))
        picture = picture.resize((picture.width * scale, picture.height * scale), Image.NEAREST)
        path = out / f"trajectory_{spec.scene}_{spec.target}_{'success' if metrics['success'] else 'failure'}.png"
        picture.save(path)
        paths.append(path)
    return paths


def plot_attention(args: argparse.Namespace) -> list[Path]:
    """Mean NTMA weight of a memory row by its age (steps since the newest row), over episodes."""
    agent, env_kwargs = _agent(args.model)
    if not isinstance(agent, ModelAgent):
        raise ValueError("attention needs a trained model with NTMA, not a reference policy.")
    policy = agent.model.policy
    extractor = getattr(policy, "pi_features_extractor", None) or policy.features_extractor
    if getattr(extractor, "attention", "missing") == "missing":
        raise ValueError(f"{args.model}'s features extractor has no NTMA attention to plot.")
    weights_by_age: dict[int, list[float]] = {}

    def record(_: Agent, observation: dict) -> None:
        attention = extractor.attention
        count = int(observation["target_mask"].sum())
        if attention is None or count == 0:
            return
        row_weights = attention.detach().cpu().numpy().reshape(-1)[:count]
        for row, weight in enumerate(row_weights):
            weights_by_age.setdefault(count - 1 - row, []).append(float(weight))

    for spec in evaluation_episodes(args.split, args.count, args.seed, env_kwargs):
        _play(agent, ObjectNavEnv(scenes=[spec.scene], **protocol_env_kwargs(env_kwargs)), spec.reset_options(), record)
    if not weights_by_age:
        raise ValueError("The target memory stayed empty in every episode: nothing to plot.")
    ages = sorted(weights_by_age)
    figure, axis = plt.subplots(figsize=(7, 3.5))
    axis.bar(ages, [np.mean(weights_by_age[a]) for a in ages], color="#3a6fc8")
    axis.set_xlabel("memory age (rows newer than this one)")
    axis.set_ylabel("mean NTMA attention weight")
    axis.set_title(f"NTMA attention by memory age ({Path(args.model).name})")
    return [_save(figure, Path(args.out) / "attention_by_age.png")]


def plot_collisions(args: argparse.Namespace) -> list[Path]:
    """Grouped bars: collisions per episode by room type, one bar per evaluation JSON file."""
    reports = {Path(p).stem: json.loads(Path(p).read_text()) for p in args.reports}
    rooms = sorted({room for report in reports.values() for room in report["room_types"]})
    width = 0.8 / max(len(reports), 1)
    figure, axis = plt.subplots(figsize=(8, 4))
    for i, (name, report) in enumerate(reports.items()):
        means = [report["room_types"].get(room, {}).get("mean", {}).get("collisions", np.nan) for room in rooms]
        axis.bar(np.arange(len(rooms)) + i * width, means, width, label=name)
    axis.set_xticks(np.arange(len(rooms)) + width * (len(reports) - 1) / 2, rooms)
    axis.set_ylabel("collisions per episode")
    axis.legend()
    return [_save(figure, Path(args.out) / "collisions_by_room_type.png")]


def plot_curves(args: argparse.Namespace) -> list[Path]:
    """Val-split SR, SPL and collisions against training steps for each run folder."""
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    for run in args.runs:
        log = Path(run) / "evaluations.jsonl"
        if not log.exists():
            raise ValueError(f"{run} has no evaluations.jsonl (train with --eval-freq to log evaluations).")
        points = read_evaluations(log)
        steps = [p["timesteps"] for p in points]
        for axis, key in zip(axes, ("sr", "spl", "collisions")):
            axis.plot(steps, [p[key] for p in points], marker="o", label=Path(run).name)
            axis.set_title(key.upper() if key != "collisions" else "collisions / episode")
            axis.set_xlabel("training steps")
    axes[0].legend()
    return [_save(figure, Path(args.out) / "learning_curves.png")]


def _save(figure: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


PLOTS: dict[str, Callable[[argparse.Namespace], list[Path]]] = {
    "trajectory": plot_trajectory, "attention": plot_attention, "collisions": plot_collisions, "curves": plot_curves,
}


def add_plot_arguments(parser: argparse.ArgumentParser) -> None:
    kinds = parser.add_subparsers(dest="kind", required=True)
    for kind in ("trajectory", "attention"):
        sub = kinds.add_parser(kind, help=PLOTS[kind].__doc__)
        sub.add_argument("model", help="a run folder or model .zip" + (", or 'random' / 'oracle'" if kind == "trajectory" else ""))
        sub.add_argument("--split", default="test", choices=("train", "val", "test"))
        sub.add_argument("--seed", type=int, default=0)
        sub.add_argument("--count", type=int, default=3 if kind == "trajectory" else 20, help="episodes")
        if kind == "trajectory":
            sub.add_argument("--episode", type=int, default=0, help="first episode of the list")
            sub.add_argument("--room-type", default=None)
        sub.add_argument("--out", default="results/plots")
    collisions = kinds.add_parser("collisions", help=plot_collisions.__doc__)
    collisions.add_argument("reports", nargs="+", help="evaluation JSON files")
    collisions.add_argument("--out", default="results/plots")
    curves = kinds.add_parser("curves", help=plot_curves.__doc__)
    curves.add_argument("runs", nargs="+", help="run folders")
    curves.add_argument("--out", default="results/plots")
