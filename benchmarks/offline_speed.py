"""Speed of the offline-data backend: per-state reads against a raw h5py read, and steps per second.

Scenes are exported from the embedded simulator (or read from ``--data-dir``), read once outside
the timed loops.

1. Per state, in microseconds: reading and converting one state's image and detections with the
   backend's tables, on first visits ("first") and on later ones ("warm"), against the raw h5py read
   of the same two datasets that the reference code makes on every visit
   (``resnet[key][()]``, ``detr[key][()]``), in the same run; ratios are reference / ours (above 1:
   ours is faster), warm figures against the reference's second pass. The readers take turns state
   by state; each figure is the best of ``--rounds`` rounds. Measured on the files as written and on
   a copy in h5py's default layout (contiguous, uncompressed).
2. Steps per second of the embedded and offline backends with the same random actions, twice: the
   offline backend reads a state from HDF5 when it first sees it ("cold"), then keeps it ("warm").

    python benchmarks/offline_speed.py --scenes FloorPlan1 FloorPlan401 --steps 20000
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import h5py  # noqa: E402
from env_speed import steps_per_second  # noqa: E402  (benchmarks/env_speed.py)

import iomnav_sb3  # noqa: E402,F401  (registers the environments)
from iomnav_sb3.envs.offline import export_scene, load_offline_scene  # noqa: E402
from iomnav_sb3.envs.offline.format import DETR_FILE, GRAPH_FILE, RESNET_FILE  # noqa: E402
from iomnav_sb3.envs.offline.tables import DetectionTable, ResNetFeatureTable  # noqa: E402


def _interleaved_us(readers: dict[str, Callable[[int], object]], states: range) -> dict[str, float]:
    """Mean microseconds per state of each reader, all reading state s before any reads s + 1 (in an
    order rotating with s), so that a changing machine load falls on all alike."""
    totals = dict.fromkeys(readers, 0.0)
    names = list(readers)
    for state in states:
        for i in range(len(names)):
            name = names[(state + i) % len(names)]
            start = time.perf_counter()
            readers[name](state)
            totals[name] += time.perf_counter() - start
    return {name: total / len(states) * 1e6 for name, total in totals.items()}


def _contiguous_copy(folder: Path, keys: list[str], out: Path) -> Path:
    """The two HDF5 files of ``folder`` for ``keys``, rewritten in h5py's default layout."""
    out.mkdir(parents=True, exist_ok=True)
    for name in (RESNET_FILE, DETR_FILE):
        with h5py.File(folder / name, "r") as source, h5py.File(out / name, "w") as target:
            for key in keys:
                target.create_dataset(key, data=source[key][()])
    return out


def per_state_reads(folder: Path, keys: list[str], rounds: int) -> dict[str, float]:
    """Best-of-``rounds`` microseconds per state: the raw read, and ours on first and warm visits."""
    states = range(1, len(keys))  # state 0 opens the files, outside the timing
    best: dict[str, float] = {}
    for _ in range(rounds):
        with h5py.File(folder / RESNET_FILE, "r") as resnet, h5py.File(folder / DETR_FILE, "r") as detr:
            tables = {
                mode: (
                    ResNetFeatureTable(folder.name, folder / RESNET_FILE, keys, mode),
                    DetectionTable(folder.name, folder / DETR_FILE, keys),
                )
                for mode in ("pooled", "map")
            }
            detections = DetectionTable(folder.name, folder / DETR_FILE, keys)
            for table in (detections, *tables["pooled"], *tables["map"]):
                table[0]  # opens the file
            readers = {
                "reference": lambda s: (resnet[keys[s]][()], detr[keys[s]][()]),
                "reference detections": lambda s: detr[keys[s]][()],
                "detections": detections.__getitem__,
                **{
                    mode: lambda s, image=image, found=found: (image[s], found[s])
                    for mode, (image, found) in tables.items()
                },
            }
            first = _interleaved_us(readers, states)
            warm = _interleaved_us(
                {"reference": readers["reference"], "pooled": readers["pooled"], "map": readers["map"]}, states
            )
        figures = {**first, **{f"{name} warm": value for name, value in warm.items()}}
        best = {name: min(value, best.get(name, value)) for name, value in figures.items()}
    return best


def report_reads(label: str, figures: dict[str, float]) -> None:
    reference, warm = figures["reference"], figures["reference warm"]
    print(
        f"{label}: raw h5py read {reference:.0f} us/state (image + detections; {warm:.0f} us on the second pass), "
        f"{figures['reference detections']:.0f} us detections alone"
    )
    detections = figures["detections"]
    print(
        f"  detections, first visit: {detections:.0f} us ({figures['reference detections'] / detections:.2f}x the raw read)"
    )
    for mode in ("pooled", "map"):
        first, later = figures[mode], figures[f"{mode} warm"]
        print(
            f"  {mode}: first visit {first:.0f} us ({reference / first:.2f}x), warm {later:.1f} us ({warm / later:.1f}x)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["FloorPlan1", "FloorPlan401"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--states", type=int, default=500, help="states per scene for the per-state reads")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of per-state reads (the best counts)")
    parser.add_argument(
        "--data-dir", type=Path, help="offline data to read (default: export --scenes to a temporary folder)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        data_dir = args.data_dir or Path(scratch)
        if args.data_dir is None:
            start = time.perf_counter()
            for name in args.scenes:
                export_scene(name, data_dir)
            print(f"export: {len(args.scenes)} scene(s) in {time.perf_counter() - start:.2f} s")
        start = time.perf_counter()
        for name in args.scenes:
            load_offline_scene(data_dir / name)
        print(f"offline read: {len(args.scenes)} scene(s) in {time.perf_counter() - start:.2f} s")
        for name in args.scenes:
            keys = [node["id"] for node in json.loads((data_dir / name / GRAPH_FILE).read_text())["nodes"]][
                : args.states
            ]
            report_reads(f"{name}, files as written", per_state_reads(data_dir / name, keys, args.rounds))
            copy = _contiguous_copy(data_dir / name, keys, Path(scratch) / "contiguous" / name)
            report_reads(f"{name}, contiguous uncompressed copy", per_state_reads(copy, keys, args.rounds))
        backends = {
            "embedded": {},
            "offline (pooled 512)": {"backend": "offline", "data_dir": str(data_dir)},
            "offline (map 25088)": {"backend": "offline", "data_dir": str(data_dir), "image": "map"},
        }
        for label, options in backends.items():
            env = gym.make("ObjectNav-IOM-v0", scenes=args.scenes, **options).unwrapped
            env.load_scenes()  # read outside the timed loop
            cold, warm = (steps_per_second(env, args.steps, args.seed) for _ in range(2))
            print(f"{label}: {cold:,.0f} steps/s cold, {warm:,.0f} steps/s warm")


if __name__ == "__main__":
    main()
