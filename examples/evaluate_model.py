"""Evaluate a trained model with the paper's protocol from Python, as ``iomnav evaluate`` does.

    python examples/evaluate_model.py runs/quick --episodes 50
    python examples/evaluate_model.py runs/custom_agent.zip --algo dqn

A run folder of ``iomnav train`` (or its ``model.zip``) brings its env settings along; any other SB3
model .zip (such as one saved by ``examples/custom_agent.py``; name its ``--algo``) is evaluated on the
default env.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch as th
from sb3_contrib import QRDQN, RecurrentPPO
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm

from iomnav_sb3.evaluation import ModelAgent, evaluate, report_markdown, write_report
from iomnav_sb3.training.trainer import RUN_FILE, load_run_model

ALGOS = {"recurrent_ppo": RecurrentPPO, "ppo": PPO, "a2c": A2C, "dqn": DQN, "qrdqn": QRDQN}


def load(path: str, algo: str) -> tuple[BaseAlgorithm, dict[str, Any]]:
    """A model and the env kwargs it was trained with: a run folder's (its run.json names the
    algorithm), or the default env's for a bare .zip of ``algo``."""
    run = Path(path) if Path(path).is_dir() else Path(path).parent
    if (run / RUN_FILE).exists():
        model, env_kwargs, _ = load_run_model(path)
        return model, env_kwargs
    return ALGOS[algo].load(path, device="cpu"), {}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="a run folder or a model .zip")
    parser.add_argument(
        "--algo",
        default="recurrent_ppo",
        choices=sorted(ALGOS),
        help="algorithm of a bare .zip (default: recurrent_ppo)",
    )
    parser.add_argument("--split", default="test", choices=("train", "val", "test"), help="scenes (default: test)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per room type (default: 50)")
    parser.add_argument("--repeats", type=int, default=1, help="runs on different episode lists (default: 1)")
    parser.add_argument("--out", default=None, help="folder for evaluation.json/.md (default: beside the model)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    model, env_kwargs = load(args.model, args.algo)
    path = Path(args.model).resolve()
    name = (
        path.stem
        if path.suffix == ".zip" and path.stem != "model"
        else (path.parent.name if path.suffix else path.name)
    )
    report = evaluate(lambda: ModelAgent(model, name), args.split, args.episodes, args.repeats, env_kwargs=env_kwargs)
    print(report_markdown(name, report))
    out = Path(args.out) if args.out else (Path(args.model) if Path(args.model).is_dir() else Path(args.model).parent)
    print("Wrote", *write_report(report, name, out, "evaluation"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
