"""A stand-in AI2-THOR player for the tests of the live backend (see ``player.py``)."""

from __future__ import annotations

import sys
from pathlib import Path

PLAYER = Path(__file__).with_name("player.py")
REPOSITORY = Path(__file__).resolve().parents[2]


def write_launcher(folder: Path) -> Path:
    """An executable that ai2thor can start as ``local_executable_path``: runs the stand-in with this Python."""
    launcher = Path(folder) / "stand-in-player"
    launcher.write_text(
        f'#!/bin/sh\nPYTHONPATH="{REPOSITORY}${{PYTHONPATH:+:$PYTHONPATH}}" exec "{sys.executable}" "{PLAYER}" "$@"\n'
    )
    launcher.chmod(0o755)
    return launcher
