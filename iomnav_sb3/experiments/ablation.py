"""``iomnav ablate``: train and evaluate the rows of the paper's Table 2 (baseline, +IOM, +NTMA,
+RM and their combinations) and the comparisons of Tables 3-4 (grid map, TPN, TAMSA), over seeds, and
write one table beside the paper's numbers.

The rows are :data:`~iomnav_sb3.experiments.rows.ROWS`; each trains from its generated rl_zoo3 file
``zoo_configs/ablations/<row>.yml`` (the file rl_zoo3 users train it from). Each (row, seed) is a job whose run folder holds its checkpoints and its evaluation: a rerun resumes
unfinished jobs and skips finished ones.
"""

from __future__ import annotations

import functools
import json
import numbers
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from iomnav_sb3 import ENV_IDS
from iomnav_sb3.evaluation import ModelAgent, evaluate, write_report
from iomnav_sb3.evaluation.checks import run_checks
from iomnav_sb3.evaluation.report import PERCENT_KEYS
from iomnav_sb3.experiments.rows import ROWS
from iomnav_sb3.files import read_json, write_text_atomic
from iomnav_sb3.training.trainer import TrainSettings, env_kwargs_of, train
from iomnav_sb3.training.zoo_config import PACKAGE_CONFIGS

ABLATION_DIR = PACKAGE_CONFIGS / "ablations"
# The paper's AI2-THOR figures (%): SR, SPL, SAE, then the same for L* >= 5. Tables 2, 3 and 4; a row's
# ``paper`` key names its figures.
PAPER_RESULTS: dict[str, tuple[float, ...]] = {
    "baseline": (78.51, 46.50, 30.09, 71.45, 46.42, 34.07),
    "iom": (81.04, 46.61, 31.58, 74.25, 46.88, 35.43),
    "ntma": (80.24, 47.49, 30.48, 73.11, 47.78, 34.87),
    "rm": (78.72, 46.14, 28.93, 72.05, 46.46, 33.96),
    "iom_ntma": (82.23, 46.93, 31.22, 76.97, 47.35, 35.52),
    "iom_rm": (81.87, 47.46, 32.54, 75.83, 48.28, 35.39),
    "ntma_rm": (80.59, 47.48, 31.20, 73.17, 47.53, 34.88),
    "full": (82.99, 47.40, 33.04, 77.95, 48.78, 37.69),
    "grid_map": (76.07, 43.99, 28.34, 66.62, 42.61, 31.62),
    "tamsa": (79.22, 46.48, 30.21, 72.65, 46.53, 34.62),
    "tpn": (79.63, 45.02, 29.00, 72.51, 45.74, 34.15),
}
# The paper's RoboTHOR figures (Table 1: its full model only), in the same order.
PAPER_RESULTS_ROBOTHOR: dict[str, tuple[float, ...]] = {"full": (42.07, 27.47, 24.42, 37.26, 22.23, 25.04)}
EVALUATION_FILE = "evaluation.json"
PROTOCOL_FIELDS = {"split": str, "per_room_type": int, "repeats": int}  # how a report was measured, as it records


def available_rows() -> list[str]:
    """Row names, in the order of :data:`~iomnav_sb3.experiments.rows.ROWS`."""
    return list(ROWS)


@dataclass(frozen=True)
class AblationJob:
    """Train one row with one seed, then evaluate it with the protocol."""

    row: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.row}_seed{self.seed}"


@dataclass(frozen=True)
class AblationSettings:
    """What every job shares.

    :param base: the training of every job: its ``run_dir`` is the folder of ``comparison.md`` and of
        ``runs/<row>_seed<k>``; a job takes its row's config and its own seed (:meth:`job_settings`).
    :param split: scenes of the protocol's evaluation.
    :param per_room_type: its episodes per room type.
    :param repeats: its runs on different episode lists.
    """

    base: TrainSettings
    split: str = "test"
    per_room_type: int = 250
    repeats: int = 3

    def job_settings(self, job: AblationJob) -> TrainSettings:
        """The training run of ``job``; ``ValueError`` unless its row is one of :func:`available_rows`
        (a name read from a shared study cannot point at another file or folder).

        :param job: the (row, seed) to train.
        """
        if job.row not in available_rows():
            raise ValueError(f"Unknown ablation row {job.row!r}; rows: {available_rows()}.")
        return replace(
            self.base,
            run_dir=str(Path(self.base.run_dir) / "runs" / job.name),
            conf_file=_config_name(ABLATION_DIR / f"{job.row}.yml"),
            seed=job.seed,
        )


def _config_name(config: Path) -> str:
    """``config`` relative to the shipped configs where it is one of them (found again from any checkout
    or install), else as it is."""
    return str(config.relative_to(PACKAGE_CONFIGS)) if config.is_relative_to(PACKAGE_CONFIGS) else str(config)


def jobs_for(rows: list[str], seeds: list[int]) -> list[AblationJob]:
    return [AblationJob(row, seed) for row in rows for seed in seeds]


def job_result(settings: AblationSettings, job: AblationJob) -> dict[str, Any] | None:
    """The job's evaluation report if it has finished, else None; ``ValueError`` naming the file
    when it is not a report of the protocol (its figures and how they were measured)."""
    path = Path(settings.job_settings(job).run_dir) / EVALUATION_FILE
    if not path.is_file():
        return None
    report = read_json(path)
    mean = report.get("mean") if isinstance(report, dict) else None
    figures = PERCENT_KEYS + ("collisions",)
    if not isinstance(mean, dict) or not all(isinstance(mean.get(k), numbers.Real) for k in figures):
        raise ValueError(
            f"{path} is not an evaluation report (no mean {', '.join(figures)}); delete it to evaluate again."
        )
    if not all(isinstance(report.get(k), t) for k, t in PROTOCOL_FIELDS.items()):
        raise ValueError(
            f"{path} does not say how it was measured ({', '.join(PROTOCOL_FIELDS)}); delete it to evaluate again."
        )
    return report


def run_job(
    settings: AblationSettings,
    job: AblationJob,
    progress_bar: bool = False,
    stop_check: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) and evaluate one job; a finished job is read back, not rerun.

    :param settings: what every job shares.
    :param job: the (row, seed).
    :param progress_bar: whether to show the training's progress bar.
    :param stop_check: raises when the job must stop (see :func:`~iomnav_sb3.training.trainer.train`);
        also called before the evaluation is written.
    """
    finished = job_result(settings, job)
    if finished is not None:
        return finished
    train_settings = settings.job_settings(job)
    model = train(train_settings, progress_bar=progress_bar, stop_check=stop_check)
    env_kwargs = env_kwargs_of(train_settings)
    report = evaluate(
        lambda: ModelAgent(model, job.name),
        settings.split,
        settings.per_room_type,
        settings.repeats,
        env_kwargs=env_kwargs,
    )
    report["checks"] = run_checks(model, settings.split, settings.per_room_type, env_kwargs)
    run_dir = Path(train_settings.run_dir)
    if stop_check is not None:
        stop_check()
    write_report(report, job.name, run_dir)
    write_text_atomic(run_dir / EVALUATION_FILE, json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=1))
    return report


def run_ablation(settings: AblationSettings, rows: list[str], seeds: list[int], progress_bar: bool = False) -> str:
    """Run every job in turn (skipping finished ones) and write the comparison table."""
    for job in jobs_for(rows, seeds):
        print(f"== {job.name}")
        run_job(settings, job, progress_bar)
    return write_comparison(settings, rows, seeds)


def _spread(values: list[float], scale: float = 1.0) -> str:
    """Mean ± std of ``values`` (times ``scale``); the value alone for one seed."""
    mean = f"{scale * np.mean(values):.2f}"
    return mean if len(values) == 1 else f"{mean} ± {scale * np.std(values):.2f}"


def _mean_over_seeds(reports: list[dict[str, Any]], key: str, check: str | None = None) -> float:
    """Mean of ``key`` over the seeds' reports: of the protocol's mean, or of a check's figures."""
    return float(np.mean([(report["checks"][check] if check else report["mean"])[key] for report in reports]))


def _check_lines(settings: AblationSettings, rows: list[str], seeds: list[int]) -> list[str]:
    """The failure figures and the checks per row (mean over seeds; see :mod:`iomnav_sb3.evaluation.checks`)."""
    lines = [
        "\nHow episodes fail, and the checks (one run each on the first episode list): mean over seeds. Repeat = share of "
        "collisions at a (cell, heading) the IOM already marked blocked; timeouts: stuck pushing into obstacles "
        "(no successful move, collisions in the last 20 steps), spinning (no move tried), wandering; % of episodes.\n",
        "| row | repeat collisions % | timeouts: collision loop / spinning / wandering % | wrong Done % "
        "| sampled: SR / collisions | IOM codes zeroed: SR / collisions | turn memory zeroed: SR / spinning % |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        reports = [
            r for r in (job_result(settings, AblationJob(row, s)) for s in seeds) if r is not None and "checks" in r
        ]
        if not reports:
            continue

        mean = functools.partial(_mean_over_seeds, reports)
        timeouts = " / ".join(
            f"{100 * mean(f'ending_timeout_{kind}'):.1f}" for kind in ("collision_loop", "spinning", "wandering")
        )
        wrong_done = f"{100 * mean('ending_wrong_done'):.1f}"
        if all("wrong_done_one_action_short" in r["mean"] for r in reports):
            wrong_done += f" ({100 * mean('wrong_done_one_action_short'):.1f} one action short)"
        sampled = f"{100 * mean('sr', 'sampled'):.2f} / {mean('collisions', 'sampled'):.2f}"
        zeroed = turns_zeroed = "—"
        if all("iom_zeroed" in r["checks"] for r in reports):
            zeroed = f"{100 * mean('sr', 'iom_zeroed'):.2f} / {mean('collisions', 'iom_zeroed'):.2f}"
        if all("turn_memory_zeroed" in r["checks"] for r in reports):
            check = "turn_memory_zeroed"
            turns_zeroed = f"{100 * mean('sr', check):.2f} / {100 * mean('ending_timeout_spinning', check):.1f}"
        lines.append(
            f"| {row} | {100 * mean('repeat_collision_share'):.1f} | {timeouts} | {wrong_done} "
            f"| {sampled} | {zeroed} | {turns_zeroed} |"
        )
    return lines


def _recorded_protocol(settings: AblationSettings, rows: list[str], seeds: list[int]) -> tuple[Any, ...]:
    """(split, episodes per room type, repeats) as the finished runs' reports record them (the
    settings' when none has finished); ``ValueError`` naming the runs when they differ."""
    found: dict[tuple[Any, ...], list[str]] = {}
    for job in jobs_for(rows, seeds):
        report = job_result(settings, job)
        if report is not None:
            found.setdefault(tuple(report[k] for k in PROTOCOL_FIELDS), []).append(job.name)
    if len(found) > 1:
        described = "; ".join(f"{', '.join(names)}: {dict(zip(PROTOCOL_FIELDS, key))}" for key, names in found.items())
        raise ValueError(
            f"The runs in {settings.base.run_dir} were evaluated differently ({described}): one table needs one protocol."
        )
    return next(iter(found), (settings.split, settings.per_room_type, settings.repeats))


def write_comparison(settings: AblationSettings, rows: list[str], seeds: list[int]) -> str:
    """``comparison.md`` / ``.json``: per row, mean ± std over seeds of each seed's protocol mean,
    beside the paper's figures for the same dataset."""
    robothor = ENV_IDS[settings.base.env_id].get("dataset") == "robothor"
    dataset, papers = ("RoboTHOR", PAPER_RESULTS_ROBOTHOR) if robothor else ("AI2-THOR", PAPER_RESULTS)
    split, per_room_type, repeats = _recorded_protocol(settings, rows, seeds)
    lines = [
        f"{split} split, {per_room_type} episodes per room type x {repeats} runs per seed; "
        f"mean ± std over seeds; paper figures ({dataset}) in brackets.\n",
        "| row | seeds | SR | SPL | SAE | SR L>=5 | SPL L>=5 | SAE L>=5 | collisions/ep | SR per seed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    table: dict[str, Any] = {}
    for row in rows:
        reports = [r for r in (job_result(settings, AblationJob(row, s)) for s in seeds) if r is not None]
        if not reports:
            continue
        figures = {k: [r["mean"][k] for r in reports] for k in PERCENT_KEYS + ("collisions",)}
        table[row] = {k: {"mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in figures.items()}
        paper = papers.get(ROWS[row].paper) if row in ROWS else None
        cells = []
        for i, key in enumerate(PERCENT_KEYS):
            cells.append(_spread(figures[key], 100) + (f" [{paper[i]:.2f}]" if paper else ""))
        cells.append(_spread(figures["collisions"]))
        cells.append(", ".join(f"{100 * sr:.2f}" for sr in figures["sr"]))
        lines.append(f"| {row} | {len(reports)} | " + " | ".join(cells) + " |")
    lines += _check_lines(settings, rows, seeds)
    out = Path(settings.base.run_dir)
    text = "\n".join(lines) + "\n"
    write_text_atomic(out / "comparison.md", text)
    write_text_atomic(out / "comparison.json", json.dumps(table, indent=1))
    return text
