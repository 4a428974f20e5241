"""Does ``torch.compile`` pay for itself on our training passes? The extractor's forward + backward on
minibatches of real observations, eager against ``torch.compile`` (Inductor's C++ kernels; the default
``dynamic=None``: one graph per shape first, then shape-generic graphs after a size changes), one torch thread.

Observations come from ``--steps`` steps of random actions in ObjectNav-IOM-v0 (so the memories fill as in
training). Minibatches have the sizes a RecurrentPPO update gives the extractor (real rows of a 256-step
minibatch: ``--sizes``), drawn once; both take turns over ``--rounds`` rounds on the same minibatches.
Printed: the compile time (the first pass over the minibatches, recompilations included), each pass's median
time per minibatch and the eager / compiled ratio (above 1: compiled faster).

    PYTHONPATH=$PWD python benchmarks/compile_speed.py
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch as th

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.policies import IOMNavExtractor


def observations(steps: int, seed: int) -> dict[str, th.Tensor]:
    """``steps`` observations of random actions, stacked per key."""
    env, rng = ObjectNavEnv(split="train"), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        rows.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            obs, _ = env.reset()
    return {key: th.as_tensor(np.stack([row[key] for row in rows])) for key in rows[0]}


def pass_seconds(extractor: th.nn.Module, batches: list[dict[str, th.Tensor]]) -> list[float]:
    """Wall time of forward + backward per minibatch."""
    times = []
    for batch in batches:
        begin = time.perf_counter()
        extractor(batch).sum().backward()
        times.append(time.perf_counter() - begin)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2048, help="observations collected")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 240, 224, 200], help="minibatch sizes")
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds of each, taken in turns")
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(0)
    data = observations(args.steps, seed=0)
    rng = np.random.default_rng(0)
    batches = [
        {key: value[index] for key, value in data.items()}
        for index in (th.from_numpy(rng.choice(args.steps, size, replace=False)) for size in args.sizes * 4)
    ]
    space = ObjectNavEnv(split="train").observation_space
    eager = IOMNavExtractor(space).train()
    compiled = th.compile(eager)
    begin = time.perf_counter()
    pass_seconds(compiled, batches)
    print(f"torch.compile: {time.perf_counter() - begin:.1f} s to compile (first pass over {len(batches)} minibatches)")
    medians: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(args.rounds):
        medians["eager"].append(statistics.median(pass_seconds(eager, batches)))
        medians["compiled"].append(statistics.median(pass_seconds(compiled, batches)))
    eager_ms, compiled_ms = (statistics.median(medians[name]) * 1e3 for name in ("eager", "compiled"))
    print(f"extractor forward + backward per minibatch: eager {eager_ms:.2f} ms, compiled {compiled_ms:.2f} ms")
    print(f"eager / compiled = {eager_ms / compiled_ms:.2f}x (above 1: compiled faster)")


if __name__ == "__main__":
    main()
