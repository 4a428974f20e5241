"""Steps per second of the offline-data backend beside the embedded one, in the same run.

Scenes are exported from the embedded simulator (or read from ``--data-dir``), read once outside
the timed loop, then stepped with the same random actions on each backend, twice: the offline
backend reads a state's image and detections from HDF5 when it first sees the state ("cold") and
keeps pooled images and detections afterwards ("warm"; full maps are always read).

    python benchmarks/offline_speed.py --scenes FloorPlan1 FloorPlan401 --steps 20000
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
from env_speed import steps_per_second  # noqa: E402  (benchmarks/env_speed.py)

import iomnav_sb3  # noqa: E402,F401  (registers the environments)
from iomnav_sb3.envs.offline import export_scene, load_offline_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["FloorPlan1", "FloorPlan401"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-dir", type=Path, help="offline data to read (default: export --scenes to a temporary folder)")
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
