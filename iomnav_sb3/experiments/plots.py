"""iomnav plot: figures a person would rather look at than read (PNG files, and GIFs of episodes).

* trajectory: one episode's top-down path, start, end, collisions and the IOM's passable/impassable
  headings, with title, legend and scale bar (the paper's Fig. 7); optionally an animated GIF;
* attention: NTMA's mean attention weight by memory age (Fig. 6);
* collisions: collisions per episode by room type and method, from evaluation JSON files (Fig. 5);
* curves: val-split SR / SPL / collisions against training steps, from run folders.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar  # noqa: E402
from PIL import Image  # noqa: E402

from iomnav_sb3.cli import home_of  # noqa: E402
from iomnav_sb3.constants import HEADING_STEPS, NUM_HEADINGS, REFERENCE_AGENTS, TARGET_CATEGORIES  # noqa: E402
from iomnav_sb3.envs import ObjectNavEnv  # noqa: E402
from iomnav_sb3.envs.memories import IMPASSABLE, PASSABLE  # noqa: E402
from iomnav_sb3.envs.rendering import COLOURS  # noqa: E402
from iomnav_sb3.envs.simulator.geometry import CELL, FLOOR, LOW, TALL, WALL  # noqa: E402
from iomnav_sb3.evaluation import ModelAgent, evaluation_episodes, reference_agent  # noqa: E402
from iomnav_sb3.evaluation.agents import Agent  # noqa: E402
from iomnav_sb3.evaluation.episodes import EpisodeSpec, protocol_env_kwargs  # noqa: E402
from iomnav_sb3.files import atomic_path, read_json  # noqa: E402
from iomnav_sb3.training.callbacks import read_evaluations  # noqa: E402

GIF_FRAME_MS = 150  # per step; the last frame stays 2 s


def _agent(model: str) -> tuple[Agent, dict]:
    if model in REFERENCE_AGENTS:
        return reference_agent(model), {}
    from iomnav_sb3.training.trainer import load_run_model

    loaded, env_kwargs, _ = load_run_model(model)
    return ModelAgent(loaded, _name(model)), env_kwargs


def _name(model: str) -> str:
    """A model's name in titles: its run folder's (``runs/quick/model.zip``: quick)."""
    return home_of(model).resolve().name


def _play(
    agent: Agent, env: ObjectNavEnv, options: dict, on_step: Callable[[dict, dict, dict], None] | None = None
) -> dict:
    """Play one episode; ``on_step(observation, next_observation, info)`` after each step, with the
    agent's internals (such as the attention) still those of the step. Returns ``episode_metrics``."""
    observation, _ = env.reset(options=options)
    start = True
    while True:
        batch = {key: value[None] for key, value in observation.items()}
        action = int(agent.act(batch, np.array([start]), [env])[0])
        start = False
        next_observation, _, terminated, truncated, info = env.step(action)
        if on_step is not None:
            on_step(observation, next_observation, info)
        observation = next_observation
        if terminated or truncated:
            return info["episode_metrics"]


@dataclass
class EpisodeRecord:
    """What a trajectory picture shows of an episode, step by step (index 0: the start), in world
    metres."""

    origin: np.ndarray  # world x, z of the start; observations count from there
    poses: list[np.ndarray] = field(default_factory=list)  # x, z, yaw (rad)
    ioms: list[np.ndarray] = field(default_factory=list)  # filled IOM rows: 8 heading codes, x, z
    collided: list[bool] = field(default_factory=list)

    def add(self, observation: dict, collided: bool) -> None:
        pose = observation["pose"]
        self.poses.append(np.array([pose[0] + self.origin[0], pose[1] + self.origin[1], pose[2]]))
        rows = observation["iom"][np.any(observation["iom"][:, :NUM_HEADINGS] != 0, axis=1)].copy()
        rows[:, NUM_HEADINGS : NUM_HEADINGS + 2] += self.origin
        self.ioms.append(rows)
        self.collided.append(collided)

    def on_step(self, observation: dict, next_observation: dict, info: dict) -> None:
        if not self.poses:
            self.add(observation, False)
        self.add(next_observation, bool(info["collided"]))


def _long_enough(episodes: list[EpisodeSpec], env_kwargs: dict, min_length: int, wanted: int) -> list[EpisodeSpec]:
    """The first ``wanted`` of ``episodes`` whose shortest path takes ``min_length`` actions or more."""
    probe = ObjectNavEnv(scenes=sorted({e.scene for e in episodes}), **protocol_env_kwargs(env_kwargs))
    kept = []
    for spec in episodes:
        probe.reset(options=spec.reset_options())
        if probe.optimal_length >= min_length:
            kept.append(spec)
            if len(kept) == wanted:
                break
    return kept


def plot_trajectory(args: argparse.Namespace) -> list[Path]:
    """Play the episodes ``--episode`` .. of ``--split`` (of ``--room-type``, with L* of at least
    ``--min-length``) and save each top-down picture (and, with ``--gif``, an animation)."""
    model = args.inputs[0]
    agent, env_kwargs = _agent(model)
    wanted = args.episode + args.count
    candidates = evaluation_episodes(args.split, 4 * wanted, args.seed, env_kwargs)
    candidates = [e for e in candidates if args.room_type in (None, e.room_type)]
    chosen = _long_enough(candidates, env_kwargs, args.min_length, wanted)[args.episode :]
    if not chosen:
        raise ValueError(
            f"No episode of the {args.split} split matches --room-type {args.room_type} --min-length {args.min_length} "
            f"from --episode {args.episode}: lower --min-length or --episode."
        )
    paths = []
    for number, spec in enumerate(chosen, args.episode):
        env = ObjectNavEnv(scenes=[spec.scene], **protocol_env_kwargs(env_kwargs))
        env.reset(options=spec.reset_options())
        record = EpisodeRecord(origin=np.asarray(env.scene.pose(env.state)[:2], dtype=float))
        metrics = _play(agent, env, spec.reset_options(), record.on_step)
        scene = _Scene.of(env, spec, metrics, _name(model))
        outcome = "success" if metrics["success"] else "failure"
        stem = f"trajectory_{number:03d}_{spec.scene}_{spec.target}_{outcome}"  # the number: one file an episode
        paths.append(scene.save_png(record, Path(args.out) / f"{stem}.png"))
        if args.gif:
            paths.append(scene.save_gif(record, Path(args.out) / f"{stem}.gif"))
    return paths


def _rgb(name: str) -> tuple[float, float, float]:
    return tuple(c / 255 for c in COLOURS[name])


LEGEND = [
    Line2D([], [], color=_rgb("path"), lw=2, label="path"),
    Line2D([], [], marker="o", ls="", color="#1b9e3a", markeredgecolor="black", ms=8, label="start"),
    Line2D([], [], marker="s", ls="", color="black", ms=7, label="end (arrow: heading)"),
    Line2D([], [], marker="X", ls="", color="#ff7f00", markeredgecolor="black", ms=9, label="collision (size: count)"),
    Line2D([], [], marker="*", ls="", color=_rgb("target"), markeredgecolor="black", ms=13, label="target instance"),
    Line2D([], [], marker="o", ls="", color=_rgb("object"), ms=5, label="other object"),
    Line2D([], [], color=_rgb("passable"), lw=2, label="IOM: passable heading"),
    Line2D([], [], color=_rgb("impassable"), lw=2, label="IOM: impassable heading"),
    Patch(color=_rgb("wall"), label="wall"),
    Patch(color=_rgb("tall"), label="tall furniture"),
    Patch(color=_rgb("low"), label="low furniture (< 0.6 m)"),
]


@dataclass
class _Scene:
    """The still part of an episode's picture: the room, where it lies, and the titles."""

    background: np.ndarray | None  # RGB, rows from the far (+z) edge, columns along +x
    extent: tuple[float, float, float, float] | None  # left, right, bottom, top in world metres
    targets: np.ndarray  # (K, 2) world x, z of the target's instances
    objects: np.ndarray  # (M, 2) world x, z of the other objects
    title: str

    @classmethod
    def of(cls, env: ObjectNavEnv, spec: EpisodeSpec, metrics: dict, name: str) -> _Scene:
        layout = env.scene.layout
        outcome = "SUCCESS" if metrics["success"] else "FAILURE"
        title = (
            f"{name}: find {spec.target} in {spec.scene} ({spec.room_type.replace('_', ' ')})\n"
            f"{outcome} after {metrics['path_length']} steps (shortest {metrics['optimal_length']}), "
            f"SPL {metrics['spl']:.2f}, {metrics['collisions']} collisions"
        )
        if layout is None:  # no room geometry (offline data): the path on white
            return cls(None, None, np.zeros((0, 2)), np.zeros((0, 2)), title)
        colours = np.zeros((max(FLOOR, WALL, TALL, LOW) + 1, 3), dtype=np.uint8)
        for label, name in ((FLOOR, "floor"), (WALL, "wall"), (TALL, "tall"), (LOW, "low")):
            colours[label] = COLOURS[name]
        labels = layout.raster.labels  # (x cells, z cells)
        x0 = z0 = float(layout.raster.origin)
        extent = (x0, x0 + labels.shape[0] * CELL, z0, z0 + labels.shape[1] * CELL)
        target = TARGET_CATEGORIES[env.target]
        places = {True: [], False: []}
        for item in layout.layout.items:
            places[item.category == target].append((item.x, item.z))
        return cls(
            colours[labels].transpose(1, 0, 2)[::-1],
            extent,
            np.array(places[True]).reshape(-1, 2),
            np.array(places[False]).reshape(-1, 2),
            title,
        )

    def figure(self, record: EpisodeRecord) -> tuple[plt.Figure, plt.Axes]:
        """The room, target, legend, title and scale bar."""
        figure, axis = plt.subplots(figsize=(9.5, 6))
        if self.background is not None:
            axis.imshow(self.background, extent=self.extent, interpolation="nearest", zorder=0)
        else:
            everywhere = np.array(record.poses)[:, :2]
            axis.set_xlim(everywhere[:, 0].min() - 0.5, everywhere[:, 0].max() + 0.5)
            axis.set_ylim(everywhere[:, 1].min() - 0.5, everywhere[:, 1].max() + 0.5)
        axis.scatter(self.objects[:, 0], self.objects[:, 1], s=18, color=_rgb("object"), zorder=1)
        axis.scatter(
            self.targets[:, 0],
            self.targets[:, 1],
            marker="*",
            s=260,
            color=_rgb("target"),
            edgecolors="black",
            zorder=5,
        )
        axis.set_title(self.title, fontsize=10)
        axis.set_xticks([])
        axis.set_yticks([])
        axis.set_aspect("equal")
        axis.autoscale(False)
        axis.add_artist(
            AnchoredSizeBar(axis.transData, 1.0, "1 m", "lower left", pad=0.4, frameon=True, size_vertical=0.04)
        )
        axis.legend(handles=LEGEND, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
        figure.tight_layout()
        return figure, axis

    def draw_state(self, axis: plt.Axes, record: EpisodeRecord, step: int) -> list:
        """The episode up to ``step``: IOM headings under the path, collisions, start and agent."""
        artists = []
        for row in record.ioms[step]:
            x, z = row[NUM_HEADINGS], row[NUM_HEADINGS + 1]
            for heading, code in enumerate(row[:NUM_HEADINGS]):
                if code in (PASSABLE, IMPASSABLE):
                    dx, dz = HEADING_STEPS[heading]
                    colour = _rgb("passable" if code == PASSABLE else "impassable")
                    artists += axis.plot([x, x + 0.12 * dx], [z, z + 0.12 * dz], color=colour, lw=2, zorder=2)
        poses = np.array(record.poses[: step + 1])
        artists += axis.plot(poses[:, 0], poses[:, 1], color=_rgb("path"), lw=1.5, alpha=0.9, zorder=3)
        hits = [tuple(p[:2]) for p, hit in zip(record.poses[: step + 1], record.collided[: step + 1]) if hit]
        if hits:
            places, counts = np.unique(np.array(hits), axis=0, return_counts=True)
            artists.append(
                axis.scatter(
                    places[:, 0],
                    places[:, 1],
                    marker="X",
                    s=60 + 40 * counts,
                    color="#ff7f00",
                    edgecolors="black",
                    zorder=6,
                )
            )
        artists += axis.plot(*poses[0, :2], marker="o", color="#1b9e3a", markeredgecolor="black", ms=10, zorder=7)
        x, z, yaw = poses[-1]
        artists += axis.plot(x, z, marker="s", color="black", ms=8, zorder=8)
        artists.append(axis.arrow(x, z, 0.25 * np.sin(yaw), 0.25 * np.cos(yaw), width=0.03, color="black", zorder=8))
        return artists

    def save_png(self, record: EpisodeRecord, path: Path) -> Path:
        figure, axis = self.figure(record)
        self.draw_state(axis, record, len(record.poses) - 1)
        return _save(figure, path)

    def save_gif(self, record: EpisodeRecord, path: Path) -> Path:
        """One frame per step, the IOM filling in as the agent moves: the still part is drawn once,
        each step's artists over a copy of it."""
        figure, axis = self.figure(record)
        figure.set_dpi(80)
        figure.canvas.draw()
        still = figure.canvas.copy_from_bbox(figure.bbox)
        palette = None  # the last frame's 128 colours (it shows them all), for every frame
        frames = []
        for step in [len(record.poses) - 1, *range(len(record.poses))]:
            figure.canvas.restore_region(still)
            label = axis.text(
                0.99,
                0.01,
                f"step {step} / {len(record.poses) - 1}",
                transform=axis.transAxes,
                ha="right",
                va="bottom",
                fontsize=9,
                bbox=dict(facecolor="white", alpha=0.8, lw=0),
            )
            artists = [*self.draw_state(axis, record, step), label]
            for artist in artists:
                axis.draw_artist(artist)
                artist.remove()
            frame = Image.fromarray(np.asarray(figure.canvas.buffer_rgba())[..., :3])
            if palette is None:
                palette = frame.quantize(colors=128)
            else:
                frames.append(frame.quantize(palette=palette, dither=Image.Dither.NONE))
        plt.close(figure)
        durations = [GIF_FRAME_MS] * (len(frames) - 1) + [2000]
        with atomic_path(path) as partial:
            frames[0].save(partial, format="GIF", save_all=True, append_images=frames[1:], duration=durations, loop=0)
        return path


def plot_attention(args: argparse.Namespace) -> list[Path]:
    """Mean NTMA weight of a memory row by its age (steps since the newest row), over episodes."""
    model = args.inputs[0]
    agent, env_kwargs = _agent(model)
    if not isinstance(agent, ModelAgent):
        raise ValueError("attention needs a trained model with NTMA, not a reference policy.")
    policy = agent.model.policy
    extractor = getattr(policy, "pi_features_extractor", None) or policy.features_extractor
    if getattr(extractor, "attention", "missing") == "missing":
        raise ValueError(f"{model}'s features extractor has no NTMA attention to plot.")
    weights_by_age: dict[int, list[float]] = {}

    def record(observation: dict, _next: dict, _info: dict) -> None:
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
    axis.set_title(f"NTMA attention by memory age ({_name(model)}, {args.count} {args.split} episodes per room type)")
    return [_save(figure, Path(args.out) / "attention_by_age.png")]


def plot_collisions(args: argparse.Namespace) -> list[Path]:
    """Grouped bars: collisions per episode by room type, one bar per evaluation JSON file."""
    reports = {Path(p).stem: read_json(p) for p in args.inputs}
    rooms = sorted({room for report in reports.values() for room in report["room_types"]})
    width = 0.8 / max(len(reports), 1)
    figure, axis = plt.subplots(figsize=(8, 4))
    for i, (name, report) in enumerate(reports.items()):
        means = [report["room_types"].get(room, {}).get("mean", {}).get("collisions", np.nan) for room in rooms]
        axis.bar(np.arange(len(rooms)) + i * width, means, width, label=name)
    axis.set_xticks(np.arange(len(rooms)) + width * (len(reports) - 1) / 2, rooms)
    axis.set_ylabel("collisions per episode")
    splits = sorted(
        {f"{report['split']} split, {report['per_room_type']} episodes per room type" for report in reports.values()}
    )
    axis.set_title(f"Collisions per episode by room type ({'; '.join(splits)})")
    axis.legend()
    return [_save(figure, Path(args.out) / "collisions_by_room_type.png")]


def plot_curves(args: argparse.Namespace) -> list[Path]:
    """Val-split SR, SPL and collisions against training steps for each run folder."""
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    for run in args.inputs:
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
    figure.suptitle("Val-split evaluations during training")
    return [_save(figure, Path(args.out) / "learning_curves.png")]


def _save(figure: plt.Figure, path: Path) -> Path:
    figure.tight_layout()
    with atomic_path(path) as partial:
        figure.savefig(partial, dpi=120, format=path.suffix[1:])
    plt.close(figure)
    return path


PLOTS: dict[str, Callable[[argparse.Namespace], list[Path]]] = {
    "trajectory": plot_trajectory,
    "attention": plot_attention,
    "collisions": plot_collisions,
    "curves": plot_curves,
}
