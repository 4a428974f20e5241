"""Hand-made scenes, the policy tests' env and observation batch, and the env checker shared by the tests."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.constants import GRID_SIZE, IOM_POSITION, NUM_HEADINGS
from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.envs.scene_graph import SceneGraph
from iomnav_sb3.envs.simulator import SimulatorConfig, compile_layout
from iomnav_sb3.envs.simulator.layout import Item, Layout
from iomnav_sb3.policies import PaddedDictRolloutBuffer
from iomnav_sb3.training.callbacks import read_evaluations

NO_NOISE = SimulatorConfig(miss_rate=0.0, false_positive_rate=0.0, confidence_noise=0.0)


def corridor_scene(length: float = 2.0) -> SceneGraph:
    """A 0.5 m wide corridor along +z: grid positions x = 0.25, z = 0.25 .. length - 0.25, so only
    headings 0 (+z) and 4 (-z) can move; a Sink hangs on the far wall."""
    layout = Layout("Corridor", "kitchen", 0.5, length)
    layout.items.append(Item("Sink", 0.25, 1.2, length - 0.05, 0.3, 0.2))
    return compile_layout(layout, NO_NOISE)


def corridor_env(**kwargs) -> ObjectNavEnv:
    scene = corridor_scene()
    return ObjectNavEnv(backend=lambda name: scene, scenes=["Corridor"], **kwargs)


def state_at(scene: SceneGraph, x: float, z: float, yaw: int, horizon: int = 0) -> int:
    """The state id of a pose."""
    for state, pose in enumerate(scene.poses):
        if tuple(float(v) for v in pose) == (x, z, float(yaw), float(horizon)):
            return state
    raise KeyError((x, z, yaw, horizon))


EXPECTED_WARNING = "unconventional shape"  # SB3's note on 2-D Box keys, which our extractor handles
TWO_D_KEYS = {"iom", "target_memory", "objects"}


def check_env_allowing_2d_keys(env) -> None:
    """SB3's and gymnasium's env checkers pass with no warning but SB3's note on our 2-D Box keys."""
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
        gym_check_env(env, skip_render_check=env.render_mode is None)
    unexpected = [str(w.message) for w in caught if EXPECTED_WARNING not in str(w.message)]
    assert unexpected == []
    flagged = {str(w.message).split()[2] for w in caught if EXPECTED_WARNING in str(w.message)}
    assert flagged <= TWO_D_KEYS


ENV_ID = "ObjectNav-IOM-v0"


ENV_KWARGS = dict(scenes=["FloorPlan1", "FloorPlan201"])  # two scenes: compiled once, fast resets


def make_env() -> gym.Env:
    return gym.make(ENV_ID, **ENV_KWARGS)


def random_motion_batch(env: gym.Env) -> dict[str, th.Tensor]:
    """32 observations of one episode of random motion (no Done): memories from empty to well filled."""
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    frames = [obs]
    while len(frames) < 32:
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        frames.append(env.reset()[0] if terminated or truncated else obs)
    return {key: th.as_tensor(np.stack([frame[key] for frame in frames])) for key in obs}


def zeros_like(batch: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    return {key: th.zeros_like(value) for key, value in batch.items()}


def minibatches(buffer: PaddedDictRolloutBuffer, batch_size: int, bucketed: bool) -> list:
    """The buffer's minibatches for one seed, with padded observations or sequence batches."""
    buffer.sequence_batches = bucketed
    np.random.seed(0)
    return list(buffer.get(batch_size))


def recurrent_model(n_envs: int, n_steps: int, batch_size: int, seed: int = 0, **policy_kwargs: Any) -> Any:
    """RecurrentPPO with ``IOMLstmPolicy`` on ``n_envs`` copies of :func:`make_env`, on the CPU."""
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.env_util import make_vec_env

    from iomnav_sb3.policies import IOMLstmPolicy

    env = make_vec_env(make_env, n_envs=n_envs, seed=seed)
    kwargs = dict(policy_kwargs=policy_kwargs) if policy_kwargs else {}
    return RecurrentPPO(IOMLstmPolicy, env, n_steps=n_steps, batch_size=batch_size, seed=seed, device="cpu", **kwargs)


def assert_cell_keys_follow_the_pose(env: gym.Env, steps: int = 120, seed: int = 0) -> None:
    """Over a random walk (no Done), ``heading`` is the one-hot round(yaw / 45 degrees) and ``iom_current``
    marks the one filled IOM row at the agent's position (no other filled row within half a grid step)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        heading = round(float(obs["pose"][2]) / (2 * np.pi / NUM_HEADINGS)) % NUM_HEADINGS
        assert obs["heading"].tolist() == np.eye(NUM_HEADINGS)[heading].tolist()
        near = np.abs(obs["iom"][:, IOM_POSITION] - obs["pose"][:2]).max(-1) < GRID_SIZE / 2
        assert obs["iom_current"].tolist() == (near & (obs["iom_mask"] > 0)).astype(np.float32).tolist()
        assert obs["iom_current"].sum() == 1.0
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            obs, _ = env.reset()


TINY = str(Path(__file__).parent / "configs" / "tiny.yml")  # a small zoo config for run-folder tests


def train_argv(run: Path, timesteps: int = 320, imitation: int = 0) -> list[str]:
    """``iomnav train`` arguments of a tiny run into ``run``: evaluations every 64 steps, checkpoints every 128."""
    return [
        "train",
        "--conf-file",
        TINY,
        "--out",
        str(run),
        "--timesteps",
        str(timesteps),
        "--imitation-episodes",
        str(imitation),
        "--imitation-epochs",
        "1",
        "--dagger-rounds",
        "0",
        "--eval-freq",
        "64",
        "--eval-episodes",
        "1",
        "--checkpoint-freq",
        "128",
        "--no-progress",
    ]


def logged_steps(run: Path) -> list[int]:
    """The steps of the val evaluations a run folder's ``evaluations.jsonl`` records."""
    return [record["timesteps"] for record in read_evaluations(run / "evaluations.jsonl")]


def code_config(path: Path, marker: Path, env_kwargs: str) -> Path:
    """A zoo config at ``path`` whose policy kwargs and callback, if evaluated, create ``marker``; its
    ``env_kwargs`` entry is the YAML text ``env_kwargs``."""
    path.write_text(
        "ObjectNav-IOM-v0:\n"
        "  policy: iomnav_sb3.policies.IOMLstmPolicy\n"
        f"  policy_kwargs: \"__import__('pathlib').Path('{marker}').touch() or dict()\"\n"
        f"  callback: \"os.system('touch {marker}')\"\n"
        "  n_timesteps: 64\n"
        f"  env_kwargs: {env_kwargs}\n"
    )
    return path
