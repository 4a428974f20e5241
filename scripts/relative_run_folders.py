"""One-time conversion (issue 25): take the machine paths out of committed run folders.

Older versions of ``iomnav train`` stored the run folder's absolute path in ``run.json``
(``run_dir``) and in every saved model's ``data`` (``tensorboard_log``). This drops both and leaves
every other byte as it was: the weights, and so the figures the folders were evaluated to, do not
change. Run from the repository root: ``python scripts/relative_run_folders.py results``.
"""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

from iomnav_sb3.files import atomic_path, write_text_atomic


def convert_settings(path: Path) -> bool:
    """Drop ``run_dir`` from a ``run.json``; returns whether the file changed."""
    settings = json.loads(path.read_text())
    if "run_dir" not in settings:
        return False
    del settings["run_dir"]
    write_text_atomic(path, json.dumps(settings, indent=1))
    return True


def convert_model(path: Path) -> bool:
    """Drop ``tensorboard_log`` from an SB3 model's ``data`` member, copying the other members
    byte for byte; returns whether the file changed."""
    with zipfile.ZipFile(path) as source:
        data = json.loads(source.read("data"))
        if data.get("tensorboard_log") is None:
            return False
        del data["tensorboard_log"]
        with atomic_path(path) as partial, zipfile.ZipFile(partial, "w") as target:
            for info in source.infolist():
                content = json.dumps(data, indent=4).encode() if info.filename == "data" else source.read(info)
                target.writestr(info, content)
    return True


def main(root: str) -> None:
    settings = [p for p in sorted(Path(root).rglob("run.json")) if convert_settings(p)]
    models = [p for p in sorted(Path(root).rglob("*.zip")) if convert_model(p)]
    print(f"{len(settings)} run.json and {len(models)} model files converted under {root}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results")
