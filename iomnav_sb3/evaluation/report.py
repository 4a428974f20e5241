"""Evaluation reports as JSON and Markdown tables (percentages, mean ± spread over runs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from iomnav_sb3.files import plain_name, write_text_atomic

PERCENT_KEYS = ("sr", "spl", "sae", "sr_long", "spl_long", "sae_long")
HEADERS = ("SR", "SPL", "SAE", "SR L>=5", "SPL L>=5", "SAE L>=5", "collisions/ep", "s/ep")


def _cell(mean: dict[str, float], std: dict[str, float], key: str) -> str:
    if key in PERCENT_KEYS:
        return f"{100 * mean[key]:.2f} ± {100 * std[key]:.2f}"
    return f"{mean[key]:.3f} ± {std[key]:.3f}" if key == "seconds_per_episode" else f"{mean[key]:.2f} ± {std[key]:.2f}"


def markdown_rows(name: str, report: dict[str, Any], per_room_type: bool = True) -> list[str]:
    """Table rows for one evaluated method: overall, then one per room type."""
    keys = PERCENT_KEYS + ("collisions", "seconds_per_episode")
    rows = [f"| {name} | all | " + " | ".join(_cell(report["mean"], report["std"], k) for k in keys) + " |"]
    if per_room_type:
        for room, figures in report["room_types"].items():
            cells = [_cell(figures["mean"], figures["std"], k) if k in figures["mean"] else "" for k in keys]
            rows.append(f"| {name} | {room} | " + " | ".join(cells) + " |")
    return rows


def markdown_table(reports: dict[str, dict[str, Any]], per_room_type: bool = True) -> str:
    """A Markdown table of several methods' reports (metrics in %, mean ± std over runs)."""
    lines = ["| method | rooms | " + " | ".join(HEADERS) + " |", "|" + "---|" * (len(HEADERS) + 2)]
    for name, report in reports.items():
        lines += markdown_rows(name, report, per_room_type)
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], name: str, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``<name>.json`` (everything, episodes included) and ``<name>.md`` into ``out_dir``.

    :param report: an evaluation report.
    :param name: the method's name, a plain file name (``ValueError`` otherwise: it stays in ``out_dir``).
    :param out_dir: the folder to write to.
    """
    out = Path(out_dir)
    plain_name(name, "The report name (--name)")
    json_path, md_path = out / f"{name}.json", out / f"{name}.md"
    write_text_atomic(json_path, json.dumps(report, indent=1))
    header = (f"{report['split']} split ({report['dataset']}), {report['per_room_type']} episodes per room type, "
              f"{report['repeats']} runs (mean ± std)\n\n")
    write_text_atomic(md_path, header + markdown_table({name: report}))
    return json_path, md_path
