"""Crawl a live AI2-THOR scene into the offline data format (``iomnav crawl-thor``).

Every state of the scene (reachable positions x 8 headings x horizons) is rendered once; MoveAhead is
tried from each in Unity, while turning and looking (which AI2-THOR never refuses within the horizon
limits) follow the grid. The result is written with :func:`iomnav_sb3.envs.offline.write_offline_scene`,
image features embedded as described there (store ``image="map"`` ResNet maps to keep them whole).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from iomnav_sb3.constants import MOVE_AHEAD, NUM_CATEGORIES, NUM_MOTION_ACTIONS
from iomnav_sb3.envs.offline.export import write_offline_scene
from iomnav_sb3.envs.options import from_options
from iomnav_sb3.envs.scene_graph import SceneGraph
from iomnav_sb3.envs.thor.runtime import ThorConfig
from iomnav_sb3.envs.thor.scene import ThorScene, ThorSceneLoader


def crawl_scene(scene: ThorScene) -> tuple[SceneGraph, dict[str, np.ndarray]]:
    """The scene as tables, and object id -> (N,) visibility of every object seen from some state."""
    count = scene.num_states
    next_state = np.repeat(np.arange(count, dtype=np.int32)[:, None], NUM_MOTION_ACTIONS, axis=1)
    for state in range(count):
        for action in range(NUM_MOTION_ACTIONS):
            if action == MOVE_AHEAD:
                next_state[state, action] = scene.transition(state, action)
            else:
                target = scene.target_state(state, action)
                next_state[state, action] = state if target is None else target
    perception = [scene.perception(state) for state in range(count)]
    objects: dict[str, np.ndarray] = {}
    for state, seen in enumerate(perception):
        for identifier in seen.visible_objects:
            objects.setdefault(identifier, np.zeros(count, dtype=bool))[state] = True
    graph = SceneGraph(
        name=scene.name,
        room_type=scene.room_type,
        poses=scene.poses,
        next_state=next_state,
        image=np.stack([p.image for p in perception]),
        image_shape=scene.image_shape,
        image_high=scene.image_high,
        detections=np.stack([p.detection for p in perception]),
        visible=np.stack([p.visible for p in perception]),
        target_distance=np.array(
            [[scene.distance_to(s, c) for c in range(NUM_CATEGORIES)] for s in range(count)], dtype=np.float32
        ),
    )
    return graph, objects


def crawl(name: str, out_dir: str | Path, config: ThorConfig) -> Path:
    """Crawl scene ``name`` with a player started from ``config``; the folder written."""
    loader = ThorSceneLoader(config)
    try:
        graph, objects = crawl_scene(loader(name))
    finally:
        loader.close()
    return write_offline_scene(graph, out_dir, objects)


def main(argv: Sequence[str] | None = None) -> int:
    """``iomnav crawl-thor --scene FloorPlan1 [...] --out DIR [--local-executable-path PLAYER ...]``."""
    parser = argparse.ArgumentParser(prog="iomnav crawl-thor", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scene", nargs="+", required=True, help="AI2-THOR scene name(s), e.g. FloorPlan1 or FloorPlan_Train1_1"
    )
    parser.add_argument("--out", required=True, type=Path, help="output directory (one folder per scene)")
    parser.add_argument("--local-executable-path", help="Unity player to run (otherwise a build already in ~/.ai2thor)")
    parser.add_argument("--platform", choices=("Linux64", "CloudRendering"), help="platform of the cached build")
    parser.add_argument("--x-display", help="X display for Linux64, e.g. :0 (default $DISPLAY)")
    parser.add_argument(
        "--no-display-check",
        dest="require_display",
        action="store_false",
        help="skip the X display check (players that need none)",
    )
    parser.add_argument("--encoder", choices=("fallback", "resnet18"), default="fallback")
    parser.add_argument("--resnet-weights", help="local ResNet18 state-dict file for --encoder resnet18")
    parser.add_argument(
        "--image", choices=("pooled", "map"), default="map", help="ResNet18 output to store (map keeps 512x7x7)"
    )
    parser.add_argument("--width", type=int, default=ThorConfig.width, help="frame width in pixels")
    parser.add_argument("--height", type=int, default=ThorConfig.height, help="frame height in pixels")
    parser.add_argument("--start-timeout", type=float, default=ThorConfig.start_timeout)
    parser.add_argument("--action-timeout", type=float, default=ThorConfig.action_timeout)
    args = vars(parser.parse_args(argv))
    scenes, out = args.pop("scene"), args.pop("out")
    config = from_options(ThorConfig, args, "crawl-thor")  # every other argument is a ThorConfig field
    for name in scenes:
        print(f"{name}: wrote {crawl(name, out, config)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
