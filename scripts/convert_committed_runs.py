"""One-time conversions of the committed run folders under ``results/`` to the current formats.

Run from the repository root: ``python scripts/convert_committed_runs.py [results]``. Each conversion
rewrites only what changed (the ``data`` member of a ``model.zip``; the weights are left byte for
byte), through a temporary file, and is a no-op on a run already converted.

* extractor kwargs: ``obstacle_memory="iom", iom_encoding="paper"`` became ``obstacle_memory="iom_paper"``
  when the extractor's parts became registries (an option that only meant something beside another).
"""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path
from typing import Any

from iomnav_sb3.files import atomic_path


def extractor_kwargs_as_registry_names(data: dict[str, Any]) -> bool:
    """Rename the paper's IOM encoding in a model's stored policy kwargs; whether anything changed."""
    kwargs = data.get("policy_kwargs", {}).get("features_extractor_kwargs", {})
    encoding = kwargs.pop("iom_encoding", None)
    if encoding is None:
        return False
    if encoding == "paper":
        kwargs["obstacle_memory"] = "iom_paper"
    return True


CONVERSIONS = (extractor_kwargs_as_registry_names,)


def convert_model(path: Path) -> bool:
    """Apply every conversion to the ``data`` member of the model zip at ``path``; whether it changed."""
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
        if not any([convert(data) for convert in CONVERSIONS]):
            return False
        members = {info: archive.read(info) for info in archive.infolist()}
    with atomic_path(path) as partial, zipfile.ZipFile(partial, "w") as rewritten:
        for info, content in members.items():
            rewritten.writestr(info, json.dumps(data, indent=4) if info.filename == "data" else content)
    return True


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "results")
    for model in sorted(root.rglob("model.zip")):
        if convert_model(model):
            print(f"Converted {model}")
