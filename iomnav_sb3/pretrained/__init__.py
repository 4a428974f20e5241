"""Trained models shipped with the package, by name: ``load_pretrained("full")``,
``iomnav evaluate pretrained:full``. ``models.json`` says, for each name, its model file (in this
folder), the algorithm and env settings it plays with, the run it comes from, the command that
trained that run, and its figures on the evaluation protocol. Shipping other models is editing that
file and putting their ``.zip`` here (``scripts/ship_pretrained.py`` writes both from a run folder)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).resolve().parent
INDEX = FOLDER / "models.json"
PREFIX = "pretrained:"  # how a command line names one: iomnav evaluate pretrained:full


@cache
def pretrained_models() -> dict[str, dict[str, Any]]:
    """Every shipped model's entry of ``models.json``, by name."""
    return json.loads(INDEX.read_text())


def pretrained_entry(name: str) -> dict[str, Any]:
    """The entry of ``name`` (``ValueError`` listing the names for another).

    :param name: a shipped model's name, with or without ``pretrained:``.
    """
    name = name.removeprefix(PREFIX)
    models = pretrained_models()
    if name not in models:
        raise ValueError(f"No pretrained model {name!r}; the shipped ones are {sorted(models)} (iomnav pretrained).")
    return models[name]


def load_pretrained(name: str, device: str = "cpu") -> Any:
    """The shipped model ``name`` as its SB3 algorithm (``RecurrentPPO`` or ``PPO``), ready for
    ``predict``; play it on ``gym.make(entry["env_id"], **entry["env_kwargs"])``.

    :param name: a name of ``iomnav pretrained`` (e.g. ``full``, ``baseline``, ``robothor_full``).
    :param device: ``cpu``, ``cuda`` or ``auto``.
    """
    from iomnav_sb3.training.trainer import load_run_model

    return load_run_model(PREFIX + name.removeprefix(PREFIX), device)[0]


def figures_table() -> str:
    """The shipped models and their figures, a Markdown table (``iomnav pretrained``)."""
    lines = [
        "| name | env | SR | SPL | collisions/ep | protocol | from |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, entry in pretrained_models().items():
        figures = entry["figures"]
        protocol = f"{figures['split']}, {figures['per_room_type']} per room type x {figures['repeats']}"
        lines.append(
            f"| {name} | {entry['env_id']} | {100 * figures['sr']:.2f} | {100 * figures['spl']:.2f} | "
            f"{figures['collisions']:.2f} | {protocol} | {entry['source']} |"
        )
    commands = [f"{name}: {entry['command']}" for name, entry in pretrained_models().items()]
    return "\n".join(lines) + "\n\nTrained by:\n" + "\n".join(commands)
