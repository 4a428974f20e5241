"""Training speed on CPU: RecurrentPPO with IOMLstmPolicy against stock RecurrentPPO and feed-forward PPO.

Every model trains on the same env with the same n_envs / n_steps / batch_size / n_epochs; each is timed
over whole rollouts (collection + update) after one warm-up rollout, with the env's scenes compiled
beforehand. Ours uses the FastSequenceBuffer callback, as zoo_configs/ppo_lstm.yml does. Stock
RecurrentPPO is slow, so it is timed over fewer rollouts. For scale, also PPO with IOMMultiInputPolicy
(the same extractor without the LSTM), and the per-step inference latency of IOMLstmPolicy (batch 1).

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
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.constants import DONE, ROTATE_RIGHT
from iomnav_sb3.policies import FastSequenceBuffer, IOMLstmPolicy, IOMMultiInputPolicy


class NoDone(gym.ActionWrapper):
    """Done becomes RotateRight: episodes last until the step limit."""

    def action(self, action: int) -> int:
        return ROTATE_RIGHT if action == DONE else action


def steps_per_second(model: BaseAlgorithm, rollouts: int, callback: BaseCallback | None) -> float:
    """Training steps per second over ``rollouts`` rollouts, after one warm-up rollout."""
    rollout = model.n_steps * model.n_envs
    model.learn(rollout, callback=callback)
    start = time.perf_counter()
    model.learn(rollout * rollouts, reset_num_timesteps=False, callback=callback)
    return rollout * rollouts / (time.perf_counter() - start)


def inference_latency_ms(model: RecurrentPPO, env_id: str, calls: int = 500) -> float:
    """Mean wall time of one ``predict`` call (batch 1, deterministic, recurrent state carried)."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    state, start = None, np.ones(1, dtype=bool)
    for _ in range(20):
        _, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
    begin = time.perf_counter()
    for _ in range(calls):
        _, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        start[:] = False
    return (time.perf_counter() - begin) / calls * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ObjectNav-IOM-v0")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--n-steps", type=int, default=128)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-epochs", type=int, default=4)
    parser.add_argument("--rollouts", type=int, default=3, help="timed rollouts for ours and PPO")
    parser.add_argument("--stock-rollouts", type=int, default=1, help="timed rollouts for stock RecurrentPPO")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--long-episodes", action="store_true", help="disable Done (see above)")
    args = parser.parse_args()
    wrapper = NoDone if args.long_episodes else None
    hyper = dict(n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs, seed=0, device="cpu")
    runs = {
        "stock RecurrentPPO(MultiInputLstmPolicy)": (RecurrentPPO, "MultiInputLstmPolicy", args.stock_rollouts, None),
        "RecurrentPPO(IOMLstmPolicy)": (RecurrentPPO, IOMLstmPolicy, args.rollouts, FastSequenceBuffer()),
        "PPO(MultiInputPolicy)": (PPO, "MultiInputPolicy", args.rollouts, None),
        "PPO(IOMMultiInputPolicy)": (PPO, IOMMultiInputPolicy, args.rollouts, None),  # same extractor, no LSTM
    }
    gym.make(args.env).unwrapped.load_scenes()  # compile every scene once (cached per process)
    setting = f"n_envs={args.n_envs} n_steps={args.n_steps} batch_size={args.batch_size} n_epochs={args.n_epochs}"
    print(f"{args.env}{' without Done' if wrapper else ''}: {setting}")
    for threads in args.threads:
        th.set_num_threads(threads)
        speed, models = {}, {}
        for name, (algo, policy, rollouts, callback) in runs.items():
            env = make_vec_env(args.env, n_envs=args.n_envs, seed=0, wrapper_class=wrapper)
            models[name] = algo(policy, env, **hyper)
            speed[name] = steps_per_second(models[name], rollouts, callback)
            print(f"[{threads} thread(s)] {name}: {speed[name]:.1f} steps/s")
        stock, ours, ppo, _ = speed.values()
        print(f"[{threads} thread(s)] ours / stock = {ours / stock:.1f}x, ours / PPO = {ours / ppo:.2f}x")
        latency = inference_latency_ms(models["RecurrentPPO(IOMLstmPolicy)"], args.env)
        print(f"[{threads} thread(s)] IOMLstmPolicy inference (batch 1): {latency:.3f} ms/step")


if __name__ == "__main__":
    main()
