"""Evaluation reports as JSON and captioned Markdown tables (percentages, mean ± spread over runs)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from iomnav_sb3.files import plain_name, write_text_atomic

PERCENT_KEYS = ("sr", "spl", "sae", "sr_long", "spl_long", "sae_long")
HEADERS = ("SR", "SPL", "SAE", "SR L>=5", "SPL L>=5", "SAE L>=5", "collisions/ep")


def _cell(mean: dict[str, float], std: dict[str, float], key: str, spread: bool) -> str:
    if math.isnan(mean[key]):
        return "–"  # no episode of the kind (such as none with L* >= 5)
    scale = 100 if key in PERCENT_KEYS else 1
    text = f"{scale * mean[key]:.2f}"
    return f"{text} ± {scale * std[key]:.2f}" if spread else text


def markdown_rows(name: str, report: dict[str, Any], per_room_type: bool = True) -> list[str]:
    """Table rows for one evaluated method: overall, then one per room type (± std over runs when
    there are several runs).

    :param name: the method's name in the first column.
    :param report: an :func:`iomnav_sb3.evaluation.evaluate` report.
    :param per_room_type: add a row per room type.
    """
    keys = PERCENT_KEYS + ("collisions",)
    spread = report["repeats"] > 1
    groups = [("all", report)] + (list(report["room_types"].items()) if per_room_type else [])
    return [
        f"| {name} | {room} | " + " | ".join(_cell(figures["mean"], figures["std"], k, spread) for k in keys) + " |"
        for room, figures in groups
    ]


def markdown_table(reports: dict[str, dict[str, Any]], per_room_type: bool = True) -> str:
    """A Markdown table of several methods' reports (metrics in %).

    :param reports: method name -> report.
    :param per_room_type: add a row per room type for each method.
    """
    lines = ["| method | rooms | " + " | ".join(HEADERS) + " |", "|" + "---|" * (len(HEADERS) + 2)]
    for name, report in reports.items():
        lines += markdown_rows(name, report, per_room_type)
    return "\n".join(lines) + "\n"


def caption(name: str, report: dict[str, Any]) -> str:
    """What a report's table shows: method, split, episodes, runs, how actions were chosen, speed.

    :param name: the method's name.
    :param report: an :func:`iomnav_sb3.evaluation.evaluate` report.
    """
    rooms = len(report["room_types"])
    repeats, seed = report["repeats"], report.get("seed", 0)
    runs = (
        f"{repeats} runs on the episode lists of seeds {seed}-{seed + repeats - 1}, mean ± std over runs"
        if repeats > 1
        else f"1 run on the episode list of seed {seed}"
    )
    actions = "sampled" if not report.get("deterministic", True) else "deterministic"
    if report.get("iom_codes_zeroed"):
        actions += " (IOM heading codes zeroed)"
    if report.get("turn_memory_zeroed"):
        actions += " (turn memory zeroed)"
    return (
        f"**{name}** on the {report['split']} split ({report['dataset']}): {report['per_room_type']} episodes per room type "
        f"x {rooms} room types = {report['per_room_type'] * rooms} episodes per run; {runs}; {actions} actions; "
        f"{report['mean']['seconds_per_episode']:.3f} s per episode. SR, SPL, SAE in %; L>=5: episodes whose "
        "shortest path takes 5 or more actions; –: no such episode."
    )


def report_markdown(name: str, report: dict[str, Any]) -> str:
    """A report's caption and table, as printed and as written to ``<name>.md``.

    :param name: the method's name.
    :param report: an :func:`iomnav_sb3.evaluation.evaluate` report.
    """
    return caption(name, report) + "\n\n" + markdown_table({name: report})


def write_report(report: dict[str, Any], name: str, out_dir: str | Path, stem: str | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.json`` (everything, episodes included) and ``<stem>.md`` into ``out_dir``,
    each through a temporary file.

    :param report: an :func:`iomnav_sb3.evaluation.evaluate` report.
    :param name: the method's name in the table.
    :param out_dir: the folder (created).
    :param stem: the files' name (default: ``name``).
    """
    out = Path(out_dir)
    stem = plain_name(stem or name, "The report name (--name)")  # the files stay in out_dir
    paths = out / f"{stem}.json", out / f"{stem}.md"
    for path, text in zip(paths, (json.dumps(report, indent=1), report_markdown(name, report))):
        write_text_atomic(path, text)
    return paths
