"""Every speed figure of the project in one run, each against its baseline measured in the same run.

* Training: ``train_speed.py`` with short and with long episodes (ours against stock RecurrentPPO at our
  architecture, stock RecurrentPPO's default policy and PPO, all in that same run).
* Inference at batch 1 (ms per decision, median over whole episodes), evaluation (seconds per episode
  over the quick run's 200 test episodes), one imitation epoch (episodes/s), one DAgger round (learner
  episodes collected, then its epochs over all episodes so far; seconds), our RecurrentPPO's training speed
  with short and with long episodes (steps/s of whole rollouts, as ``train_speed.py`` times them: what
  a change of our passes buys, tree against tree), and with ``--headline`` the
  results/dagger recipe at a tenth of its size (seconds of ``iomnav train``): each measured for this tree
  and for the ``--baseline`` commit (its ``iomnav_sb3`` exported by ``git archive``), the two taking turns
  in fresh processes, round by round, so that both see the same load; medians over the rounds.

The inference, evaluation and DAgger figures use the committed model results/dagger/runs/full_seed0
(a trained agent: its episodes, memories and lengths are what an evaluation and a DAgger round meet),
each tree its own copy of it (the baseline's is exported with its code: a model file's format follows
the code).

    python benchmarks/speed.py --baseline fa81fd1            # every figure (about 20 min on 2 idle cores)
    python benchmarks/speed.py --baseline fa81fd1 --only imitation dagger --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from latency import inference_latency_ms

ROOT = Path(__file__).resolve().parents[1]
MODEL_RUN = "results/dagger/runs/full_seed0"  # in the tree measured (a worker runs in it)
FIGURES = ("inference", "startup", "evaluation", "imitation", "dagger", "rollout", "rollout_long", "headline")
HIGHER_IS_BETTER = {"imitation", "rollout", "rollout_long"}
NO_RATIO = {"startup"}  # nothing to record in a baseline without recorded steps
UNITS = {
    "inference": "ms per decision (batch 1, median over 10 episodes, after 1,100 calls)",
    "startup": "s the first recording adds, once per process (the recording call and the two after it)",
    "evaluation": "s per episode (200 test episodes)",
    "imitation": "episodes/s (one epoch over 1,000 expert episodes)",
    "dagger": "s per DAgger round (300 learner episodes, 2 epochs over 1,300)",
    "rollout": "steps/s of RecurrentPPO(IOMLstmPolicy), rollouts with updates, train_speed.py's settings",
    "rollout_long": "steps/s of the same with train_speed.py's --long-episodes",
    "headline": "s of the results/dagger recipe at a tenth of its size",
}
WORKER_TIMEOUT = 1200  # seconds for one measurement; a hung worker stops the run with a message


def measure(figure: str) -> float:
    """One measurement of ``figure`` with the ``iomnav_sb3`` this process imports."""
    import torch as th

    th.set_num_threads(1)
    from iomnav_sb3.envs import ObjectNavEnv
    from iomnav_sb3.evaluation import ModelAgent, evaluate
    from iomnav_sb3.training.imitation import (
        ImitationConfig,
        collect_expert_episodes,
        collect_learner_episodes,
        pretrain,
    )
    from iomnav_sb3.training.trainer import load_run_model

    if figure in ("rollout", "rollout_long"):
        return rollout_steps_per_second(long_episodes=figure == "rollout_long")
    model, env_kwargs, _ = load_run_model(MODEL_RUN)
    if figure == "inference":
        return inference_latency_ms(model, ObjectNavEnv(**env_kwargs), episodes=10)[0]
    if figure == "startup":
        return trace_startup_seconds(model, ObjectNavEnv(**env_kwargs))
    if figure == "evaluation":
        evaluate(lambda: ModelAgent(model), per_room_type=2, repeats=1, env_kwargs=env_kwargs)  # warm-up
        report = evaluate(lambda: ModelAgent(model), per_room_type=50, repeats=1, env_kwargs=env_kwargs)
        return report["mean"]["seconds_per_episode"]
    config = ImitationConfig(episodes=1000, epochs=1, seed=0)
    episodes = model_keys(model, collect_expert_episodes(ObjectNavEnv(**env_kwargs), config))
    pretrain(model.policy, episodes[:64], config)  # warm-up
    begin = time.perf_counter()
    if figure == "imitation":
        pretrain(model.policy, episodes, config)
        return len(episodes) / (time.perf_counter() - begin)
    envs = [ObjectNavEnv(**env_kwargs) for _ in range(16)]
    episodes.extend(model_keys(model, collect_learner_episodes(model.policy, envs, 300, seed=10_000)))
    pretrain(model.policy, episodes, ImitationConfig(episodes=1000, epochs=2, seed=1))
    return time.perf_counter() - begin


def rollout_steps_per_second(long_episodes: bool) -> float:
    """Steps/s of RecurrentPPO(IOMLstmPolicy) over whole rollouts (collection and update), with the settings,
    VecEnv, callback and warm-up of ``train_speed.py`` (its defaults); the median of 4 rollouts."""
    import gymnasium as gym
    import numpy as np
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.env_util import make_vec_env
    from train_speed import NoDone, rollout_seconds

    from iomnav_sb3.policies import FastSequenceBuffer, IOMLstmPolicy
    from iomnav_sb3.policies.traced import TRACE_AFTER
    from iomnav_sb3.training.vec_env import InProcessVecEnv

    gym.make("ObjectNav-IOM-v0").unwrapped.load_scenes()
    wrapper = NoDone if long_episodes else None
    env = make_vec_env("ObjectNav-IOM-v0", n_envs=8, seed=0, wrapper_class=wrapper, vec_env_cls=InProcessVecEnv)
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=128, batch_size=256, n_epochs=4, seed=0, device="cpu")
    callback = FastSequenceBuffer()
    warm_up = 1 + -(-(TRACE_AFTER + 2) // model.n_steps)  # until a tree that records its rollout step has
    for _ in range(warm_up):
        rollout_seconds(model, callback)
    seconds = [rollout_seconds(model, callback) for _ in range(4)]
    return model.n_steps * model.n_envs / float(np.median(seconds))


def model_keys(model: Any, episodes: list[tuple[dict[str, Any], Any]]) -> list[tuple[dict[str, Any], Any]]:
    """``episodes`` with only the model's observation keys: the env gained ``turn_memory`` after the committed
    model was trained, and an older tree's imitation passes every key it recorded to the policy."""
    keys = list(model.observation_space.spaces)
    return [({key: observations[key] for key in keys}, labels) for observations, labels in episodes]


def trace_startup_seconds(model: Any, env: Any) -> float:
    """Seconds the first recorded step adds to ``predict`` calls at batch 1: the call that records it and the two
    after it, over the median call after them (this tree's ``policies/traced.py``)."""
    import numpy as np

    from iomnav_sb3.policies.traced import TRACE_AFTER

    obs, _ = env.reset(seed=0)
    seconds = []
    for _ in range(TRACE_AFTER + 200):
        begin = time.perf_counter()
        model.predict(obs, episode_start=np.ones(1, bool), deterministic=True)
        seconds.append(time.perf_counter() - begin)
    first = TRACE_AFTER
    return float(np.sum(seconds[first : first + 3]) - 3 * np.median(seconds[first + 10 :]))


def headline_seconds(out: Path) -> float:
    """Seconds of the results/dagger recipe (run.json of full_seed0) at a tenth of its size."""
    command = [
        *(sys.executable, "-m", "iomnav_sb3.cli", "train", "--out", str(out), "--conf-file", "ablations/full.yml"),
        *("--timesteps", "30000", "--imitation-episodes", "800", "--imitation-epochs", "30", "--no-progress"),
        *("--dagger-rounds", "3", "--dagger-episodes", "150", "--dagger-epochs", "8"),
    ]
    begin = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, timeout=WORKER_TIMEOUT)
    return time.perf_counter() - begin


def run_worker(figure: str, source: Path) -> float:
    """``figure`` measured in a fresh process importing the ``iomnav_sb3`` under ``source``."""
    env = {**os.environ, "PYTHONPATH": str(source), "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, __file__, "--worker", figure, "--worker-out", out]
        try:
            done = subprocess.run(command, cwd=source, env=env, capture_output=True, text=True, timeout=WORKER_TIMEOUT)
        except subprocess.TimeoutExpired:
            sys.exit(f"The {figure} measurement of {source} ran over {WORKER_TIMEOUT} s; is the machine overloaded?")
    if done.returncode:
        sys.exit(f"The {figure} measurement of {source} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])["value"]


def export_baseline(ref: str, into: Path) -> Path:
    """``ref``'s ``iomnav_sb3``, ``zoo_configs`` and ``MODEL_RUN`` exported into ``into`` (the folder to put on
    PYTHONPATH)."""
    archive = subprocess.run(
        ["git", "archive", ref, "iomnav_sb3", "zoo_configs", MODEL_RUN], cwd=ROOT, capture_output=True, check=True
    )
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def train_speed(long_episodes: bool, rounds: int) -> None:
    """Print ``train_speed.py``'s figures (one torch thread), with short or long episodes."""
    command = [sys.executable, str(ROOT / "benchmarks" / "train_speed.py"), "--threads", "1", "--rounds", str(rounds)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    output = subprocess.run(
        command + ["--long-episodes"] * long_episodes, env=env, capture_output=True, text=True, timeout=3600
    )
    if output.returncode:
        sys.exit(f"train_speed.py failed:\n{output.stderr[-3000:]}")
    print(output.stdout, end="", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", help="git commit to compare against (its iomnav_sb3, exported)")
    parser.add_argument("--rounds", type=int, default=3, help="measurements per figure and tree, taken in turns")
    parser.add_argument("--only", nargs="+", choices=("training", *FIGURES), help="figures to measure")
    parser.add_argument("--headline", action="store_true", help="also the recipe at a tenth of its size (minutes)")
    parser.add_argument("--worker", choices=FIGURES, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        value = headline_seconds(Path(args.worker_out)) if args.worker == "headline" else measure(args.worker)
        print(json.dumps({"value": value}))
        return
    figures = args.only or ["training", *FIGURES[:-1], *(["headline"] if args.headline else [])]
    if "training" in figures:
        for long_episodes in (False, True):
            train_speed(long_episodes, max(args.rounds, 3))
    compared = [figure for figure in figures if figure != "training"]
    if not compared:
        return
    if not args.baseline:
        sys.exit("--baseline is required for " + ", ".join(compared) + ": a git commit, e.g. --baseline main.")
    with tempfile.TemporaryDirectory() as folder:
        baseline = export_baseline(args.baseline, Path(folder))
        for figure in compared:
            values: dict[str, list[float]] = {"this tree": [], args.baseline: []}
            for _ in range(args.rounds):
                values["this tree"].append(run_worker(figure, ROOT))
                if figure not in NO_RATIO:
                    values[args.baseline].append(run_worker(figure, baseline))
            ours, theirs = (statistics.median(v) if v else float("nan") for v in values.values())
            rounds, their_rounds = (", ".join(f"{v:.4g}" for v in each) for each in values.values())
            if figure in NO_RATIO:
                print(f"{figure}: {ours:.4g} here ({UNITS[figure]}; rounds {rounds})", flush=True)
                continue
            gain = ours / theirs if figure in HIGHER_IS_BETTER else theirs / ours
            print(
                f"{figure}: {ours:.4g} here, {theirs:.4g} at {args.baseline} ({UNITS[figure]}): {gain:.2f}x "
                f"(rounds here {rounds}; at {args.baseline} {their_rounds})",
                flush=True,
            )


if __name__ == "__main__":
    main()
