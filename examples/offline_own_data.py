"""Train and evaluate on your own scenes in the offline AI2-THOR data format.

    python examples/offline_own_data.py --data-dir ~/Data/AI2Thor_offline_data_2.0.2 --scenes FloorPlan1 FloorPlan2

Each scene is a folder ``<data-dir>/<scene>/`` with ``graph.json``, ``visible_object_map_1.5.json``,
``resnet18_featuremap.hdf5`` and ``detr_features_22cls.hdf5`` (docs/backends.md describes them and
their errors). Without ``--data-dir`` the example first exports one embedded scene to a temporary
folder, as a stand-in for your data.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence

import gymnasium as gym
import torch as th
from sb3_contrib import RecurrentPPO

import iomnav_sb3  # noqa: F401  (registers ObjectNav-IOM-v0)
from iomnav_sb3.constants import TARGET_CATEGORIES
from iomnav_sb3.envs.metrics import summarize
from iomnav_sb3.envs.offline import export_scene
from iomnav_sb3.envs.scenes import parse_scene
from iomnav_sb3.evaluation import EpisodeSpec, ModelAgent, run_episodes
from iomnav_sb3.policies import FastSequenceBuffer, IOMLstmPolicy


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data-dir", default=None, help="folder of scene folders (default: one exported embedded scene)"
    )
    parser.add_argument(
        "--scenes", nargs="+", default=["FloorPlan401"], help="scene folder names (default: FloorPlan401)"
    )
    parser.add_argument("--timesteps", type=int, default=5000, help="RecurrentPPO steps (default: 5000)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes to evaluate (default: 20)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.data_dir is not None:
        return run(args, args.data_dir)
    with tempfile.TemporaryDirectory(prefix="iomnav_offline_") as data_dir:
        for scene in args.scenes:
            print(f"exported {export_scene(scene, data_dir)}")
        return run(args, data_dir)


def run(args: argparse.Namespace, data_dir: str) -> int:
    """Train RecurrentPPO with our policy on the scenes of ``data_dir``, then evaluate it there."""
    env_kwargs = dict(backend="offline", data_dir=data_dir, scenes=args.scenes)
    env = gym.make("ObjectNav-IOM-v0", **env_kwargs)
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=128, batch_size=128, seed=0, device="cpu")
    model.learn(args.timesteps, callback=FastSequenceBuffer())
    # A fixed list of episodes of your scenes (scene, target, start state), drawn once from seeds.
    probe = env.unwrapped
    episodes = []
    for index in range(args.episodes):
        probe.reset(seed=index)
        name = probe.scene.name
        episodes.append(EpisodeSpec(name, TARGET_CATEGORIES[probe.target], probe.state, parse_scene(name).room_type))
    results = run_episodes(ModelAgent(model, "offline"), episodes, env_kwargs)
    summary = summarize(results)
    print(f"SR {100 * summary['sr']:.1f}%, SPL {100 * summary['spl']:.1f}% on {len(results)} episodes of {args.scenes}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
