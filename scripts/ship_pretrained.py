"""Ship a trained model with the package: ``python scripts/ship_pretrained.py NAME RUN [RUN ...]
--command "iomnav ablate ..."``.

Of the run folders given (the seeds of one recipe), the one whose last val-split evaluation while
training (``evaluations.jsonl``) has the highest SR, then SPL, is chosen: the test split never
decides. Its ``model.zip`` is copied into ``iomnav_sb3/pretrained/NAME.zip`` without the optimizer's
moments (what playing needs, a third of the size), and ``models.json`` gets its entry: algorithm,
env id and settings, the run, the command that trained it, its test-split figures
(``evaluation.json``).
"""

from __future__ import annotations

import argparse
import json
import zipfile
from pathlib import Path

from iomnav_sb3.files import atomic_path, write_text_atomic
from iomnav_sb3.pretrained import FOLDER, INDEX
from iomnav_sb3.training.callbacks import read_evaluations, save_model
from iomnav_sb3.training.trainer import ALGOS, FINAL_MODEL, env_kwargs_of, load_current, read_settings

FIGURES = ("sr", "spl", "sae", "sr_long", "spl_long", "collisions")


def last_val(run: Path) -> tuple[float, float]:
    last = read_evaluations(run / "evaluations.jsonl")[-1]
    return last["sr"], last["spl"]


def ship(name: str, runs: list[Path], command: str) -> dict:
    run = max(runs, key=last_val)
    settings = read_settings(run)
    model = load_current(ALGOS[settings.algo], run / FINAL_MODEL, device="cpu")
    policy = model.policy
    policy.optimizer = policy.optimizer_class(policy.parameters(), lr=model.lr_schedule(1), **policy.optimizer_kwargs)
    target = FOLDER / f"{name}.zip"
    save_model(model, target)
    with zipfile.ZipFile(target) as stored, atomic_path(target) as partial:
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as packed:
            for info in stored.infolist():
                packed.writestr(info.filename, stored.read(info))
    report = json.loads((run / "evaluation.json").read_text())
    return {
        "file": target.name,
        "algo": settings.algo,
        "env_id": settings.env_id,
        "env_kwargs": env_kwargs_of(settings),
        "source": run.as_posix(),
        "chosen": f"best last val evaluation (SR, then SPL) of {', '.join(r.name for r in runs)}",
        "command": command,
        "figures": {
            "split": report["split"],
            "per_room_type": report["per_room_type"],
            "repeats": report["repeats"],
            **{key: report["mean"][key] for key in FIGURES},
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("name", help="the name users load it by")
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of one recipe (its seeds)")
    parser.add_argument("--command", required=True, help="the command that trained the runs")
    args = parser.parse_args()
    models = json.loads(INDEX.read_text()) if INDEX.exists() else {}
    models[args.name] = ship(args.name, args.runs, args.command)
    write_text_atomic(INDEX, json.dumps(models, indent=1) + "\n")
    print(f"Shipped {args.name}: {models[args.name]['source']}, figures {models[args.name]['figures']}")


if __name__ == "__main__":
    main()
