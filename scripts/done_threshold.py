"""How near the decision boundary a model's wrong Dones are: ``python scripts/done_threshold.py RUN
[--split val] [--episodes 250] [--offsets 0 1 2]``.

Evaluates the run's model on the first episode list of the split (``--episodes`` per room type, most
likely actions) once per offset, with its Done logit lowered by that offset in every decision, and prints
SR, SPL, collisions and the endings of each. A diagnostic, not a recipe: the trained policy is changed at
test time. Wrong Dones that an offset of 1 or 2 takes away were made where Done only just led the other
actions; the SPL lost is the steps the agent then spends before its Done.
"""

from __future__ import annotations

import argparse
import types
from typing import Any

import torch as th

from iomnav_sb3.constants import DONE
from iomnav_sb3.envs.metrics import ENDINGS
from iomnav_sb3.evaluation import ModelAgent, evaluate
from iomnav_sb3.training.trainer import load_run_model


def offset_model(run: str, offset: float) -> tuple[Any, dict[str, Any]]:
    """The run's model, its Done logit lowered by ``offset`` in every pass, and its env settings."""
    model, env_kwargs, _ = load_run_model(run)
    policy = model.policy
    if not hasattr(policy, "_logits"):
        raise ValueError(f"{run}: the policy {type(policy).__name__} is not an IOMLstmPolicy; this script needs one.")
    logits_of = policy._logits  # bound before the trace of a decision is made, so the trace holds the offset

    def lowered(self: Any, latent_pi: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        logits = logits_of(latent_pi, obs)
        return logits - offset * (th.arange(logits.shape[-1], device=logits.device) == DONE)

    policy._logits = types.MethodType(lowered, policy)
    return model, env_kwargs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run folder")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--episodes", type=int, default=250, help="episodes per room type")
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="Done logit offsets")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"| offset | SR | SPL | collisions/ep | {' | '.join(ENDINGS)} % |")
    print("|---" * (4 + len(ENDINGS)) + "|")
    for offset in args.offsets:
        model, env_kwargs = offset_model(args.run, offset)
        report = evaluate(
            lambda model=model: ModelAgent(model), args.split, args.episodes, repeats=1, env_kwargs=env_kwargs
        )
        mean = report["mean"]
        endings = " | ".join(f"{100 * mean[f'ending_{name}']:.1f}" for name in ENDINGS)
        print(
            f"| {offset:g} | {100 * mean['sr']:.2f} | {100 * mean['spl']:.2f} | {mean['collisions']:.2f} | {endings} |"
        )


if __name__ == "__main__":
    main()
