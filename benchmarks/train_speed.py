"""Training speed on CPU: RecurrentPPO with IOMLstmPolicy against stock RecurrentPPO and feed-forward PPO.

Two stock baselines: sb3-contrib's policy with *our architecture* (IOMNavExtractor, one 64-unit actor LSTM,
feed-forward critic, the same fused Adam: only the passes differ, so ours / this is what our passes buy),
and its *default* policy (MultiInputLstmPolicy: SB3's extractor, two 256-unit LSTMs; most of that ratio
comes from the smaller architecture).

Every model trains on the same env with the same n_envs / n_steps / batch_size / n_epochs; each is timed
over whole rollouts (collection + update) after a warm-up rollout per thread count, with the env's scenes
compiled beforehand. Ours uses the FastSequenceBuffer callback, as zoo_configs/ppo_lstm.yml does, and the VecEnv
``iomnav train`` steps its envs with (InProcessVecEnv: SB3's DummyVecEnv without its deep copies); the
others SB3's DummyVecEnv. The models take
turns, one rollout each per round and thread count (the models are built once; the thread count is switched
inside each round), and each one's median over the rounds is reported: a shared machine's speed drifts by
tens of percent within minutes, and turns expose every model and thread count to the same drift (9 rounds:
stock RecurrentPPO's rounds alone spread by up to 2x, with the episode lengths of its rollouts). The last
line gives each model's speed with more threads over its speed with the first thread count. For
scale, also PPO with IOMMultiInputPolicy (the same extractor without the LSTM), and the per-step inference
latency of IOMLstmPolicy (batch 1, over whole episodes: median and best of several episodes).

With a random policy most episodes end at an early Done, so sequences are short, which flatters stock
RecurrentPPO (its LSTM loops over the longest sequence of each minibatch). ``--long-episodes`` turns
Done into RotateRight so episodes run to the step limit, as a trained agent's mostly do.

    python benchmarks/train_speed.py                      # ObjectNav-IOM-v0, 1 and 2 torch threads
    python benchmarks/train_speed.py --threads 1 --long-episodes
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from latency import inference_latency_ms
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.constants import DONE, ROTATE_RIGHT
from iomnav_sb3.policies import FastSequenceBuffer, IOMLstmPolicy, IOMMultiInputPolicy, IOMNavExtractor
from iomnav_sb3.training.vec_env import InProcessVecEnv

# sb3-contrib's policy built as IOMLstmPolicy's defaults build it
OUR_ARCHITECTURE = dict(
    features_extractor_class=IOMNavExtractor,
    net_arch=dict(pi=[], vf=[64]),
    lstm_hidden_size=64,
    enable_critic_lstm=False,
    optimizer_kwargs=dict(fused=True),
)


class NoDone(gym.ActionWrapper):
    """Done becomes RotateRight: episodes last until the step limit."""

    def action(self, action: int) -> int:
        return ROTATE_RIGHT if action == DONE else action


def rollout_seconds(model: BaseAlgorithm, callback: BaseCallback | None) -> float:
    """Wall time of one more rollout (collection + update)."""
    start = time.perf_counter()
    model.learn(model.n_steps * model.n_envs, reset_num_timesteps=False, callback=callback)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ObjectNav-IOM-v0")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--n-steps", type=int, default=128)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-epochs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=9, help="timed rollouts per model, taken in turns")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--long-episodes", action="store_true", help="disable Done (see above)")
    args = parser.parse_args()
    wrapper = NoDone if args.long_episodes else None
    hyper = dict(n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs, seed=0, device="cpu")
    runs = {  # name: algorithm, policy, policy_kwargs, callback, VecEnv class
        "stock RecurrentPPO(MultiInputLstmPolicy, our architecture)": (
            RecurrentPPO,
            "MultiInputLstmPolicy",
            OUR_ARCHITECTURE,
            None,
            DummyVecEnv,
        ),
        "stock RecurrentPPO(MultiInputLstmPolicy, default)": (
            RecurrentPPO,
            "MultiInputLstmPolicy",
            None,
            None,
            DummyVecEnv,
        ),
        "RecurrentPPO(IOMLstmPolicy)": (RecurrentPPO, IOMLstmPolicy, None, FastSequenceBuffer(), InProcessVecEnv),
        "PPO(MultiInputPolicy)": (PPO, "MultiInputPolicy", None, None, DummyVecEnv),
        "PPO(IOMMultiInputPolicy)": (PPO, IOMMultiInputPolicy, None, None, DummyVecEnv),  # same extractor, no LSTM
    }
    gym.make(args.env).unwrapped.load_scenes()  # compile every scene once (cached per process)
    setting = f"n_envs={args.n_envs} n_steps={args.n_steps} batch_size={args.batch_size} n_epochs={args.n_epochs}"
    print(f"{args.env}{' without Done' if wrapper else ''}: {setting}")
    models = {}
    for name, (algo, policy, policy_kwargs, _, vec_env_cls) in runs.items():
        env = make_vec_env(args.env, n_envs=args.n_envs, seed=0, wrapper_class=wrapper, vec_env_cls=vec_env_cls)
        models[name] = algo(policy, env, policy_kwargs=policy_kwargs, **hyper)
    for threads in args.threads:  # a warm-up rollout per model and thread count
        th.set_num_threads(threads)
        for name, (*_, callback, _) in runs.items():
            rollout_seconds(models[name], callback)
    seconds: dict[tuple[int, str], list[float]] = {(threads, name): [] for threads in args.threads for name in runs}
    for _ in range(args.rounds):
        for threads in args.threads:
            th.set_num_threads(threads)
            for name, (*_, callback, _) in runs.items():
                seconds[threads, name].append(rollout_seconds(models[name], callback))
    steps = args.n_steps * args.n_envs
    speeds = {key: steps / float(np.median(times)) for key, times in seconds.items()}
    for threads in args.threads:
        th.set_num_threads(threads)
        for name in runs:
            times = seconds[threads, name]
            print(
                f"[{threads} thread(s)] {name}: {speeds[threads, name]:.1f} steps/s "
                f"(rounds: {steps / max(times):.0f}-{steps / min(times):.0f})"
            )
        same, default, ours, ppo, _ = (speeds[threads, name] for name in runs)
        print(
            f"[{threads} thread(s)] ours / stock at our architecture = {ours / same:.2f}x, "
            f"ours / stock default = {ours / default:.1f}x, ours / PPO(MultiInputPolicy) = {ours / ppo:.2f}x"
        )
        median, best = inference_latency_ms(models["RecurrentPPO(IOMLstmPolicy)"], gym.make(args.env))
        print(
            f"[{threads} thread(s)] IOMLstmPolicy inference (batch 1): {median:.3f} ms/step (best episode {best:.3f})"
        )
    for threads in args.threads[1:]:
        gains = ", ".join(
            f"{name.split('(')[-1].rstrip(')')} {speeds[threads, name] / speeds[args.threads[0], name]:.2f}x"
            for name in runs
        )
        print(f"[{threads} vs {args.threads[0]} thread(s)] speed ratio per model: {gains}")


if __name__ == "__main__":
    main()
