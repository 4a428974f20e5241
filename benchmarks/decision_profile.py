"""Where a batch-1 decision's time goes: the recorded step against the ``predict`` call around it, and
against the eager step.

For the committed model results/dagger/runs/full_seed0 (one torch thread), after 1,100 warm-up calls (the
step recorded after 50: policies/traced.py), on the observations of one episode recorded beforehand:

* ``predict``: ms per call, observations to tensors, the recorded step, the action and states back to arrays;
* the recorded step alone: ms per call on the same inputs, already tensors;
* the eager step alone: ms per call of the policy's own step code on the same inputs.

Each figure is the median of ``--rounds`` rounds, the two taking turns; the best round is printed beside it
(on a shared machine the best is the closer to the code's own cost). No baseline: this splits one tree's
figure, ``speed.py`` compares trees.

    PYTHONPATH=$PWD python benchmarks/decision_profile.py --rounds 15
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

MODEL_RUN = "results/dagger/runs/full_seed0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15, help="rounds of each measurement, taken in turns")
    args = parser.parse_args()
    th.set_num_threads(1)
    from iomnav_sb3.envs import ObjectNavEnv
    from iomnav_sb3.policies.traced import _TRACES
    from iomnav_sb3.training.trainer import load_run_model

    model, env_kwargs, _ = load_run_model(MODEL_RUN)
    policy, env, keys = model.policy, ObjectNavEnv(**env_kwargs), list(model.observation_space.spaces)
    obs, _ = env.reset(seed=0)
    for _ in range(1100):
        model.predict({key: obs[key] for key in keys}, episode_start=np.ones(1, bool), deterministic=True)
    episode, state, done = [], None, False
    while not done:
        episode.append({key: obs[key] for key in keys})
        action, state = model.predict(
            episode[-1], state, episode_start=np.array([len(episode) == 1]), deterministic=True
        )
        obs, _, terminated, truncated, _ = env.step(int(action))
        done = terminated or truncated
    recorded = _TRACES[policy]["_decision_step"].recorded
    with th.inference_mode():
        inputs = [policy.obs_to_tensor(each)[0] for each in episode]
    lstm_size = policy.lstm_actor.hidden_size
    zeros, starts = tuple(th.zeros(1, 1, lstm_size) for _ in "hc"), th.zeros(1)  # the same operations as any state

    def predict_ms() -> float:
        state, begin = None, time.perf_counter()
        for step, each in enumerate(episode):
            _, state = model.predict(each, state, episode_start=np.array([step == 0]), deterministic=True)
        return (time.perf_counter() - begin) / len(episode) * 1e3

    def step_ms(step: Callable[..., Any]) -> float:
        with th.inference_mode():
            begin = time.perf_counter()
            for each in inputs:
                step(each, zeros, starts)
            return (time.perf_counter() - begin) / len(inputs) * 1e3

    rounds: dict[str, list[float]] = {"predict": [], "recorded": [], "eager": []}
    for _ in range(args.rounds):
        rounds["predict"].append(predict_ms())
        rounds["recorded"].append(step_ms(recorded))
        rounds["eager"].append(step_ms(policy._decision_step))
    (predict, best_predict), (step, best_step), (eager, best_eager) = (
        (statistics.median(v), min(v)) for v in rounds.values()
    )
    print(f"episode of {len(episode)} steps, LSTM {lstm_size} units, {args.rounds} rounds (median, best)")
    print(f"predict: {predict:.3f} ms, best {best_predict:.3f}")
    print(f"recorded step alone: {step:.3f} ms, best {best_step:.3f} ({step / predict:.0%} of predict)")
    print(f"around the recorded step: {predict - step:.3f} ms, best {best_predict - best_step:.3f}")
    print(f"eager step alone: {eager:.3f} ms, best {best_eager:.3f} ({eager / step:.2f}x the recorded one)")


if __name__ == "__main__":
    main()
