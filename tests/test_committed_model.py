"""A committed model plays the same episodes as when the reference was written: the evaluation's
per-episode results, the learner episodes a DAgger round collects, and the expert episodes of imitation.

Labels and evaluation results are compared exactly; observations by each key's sum and sum of squares
per episode, to a relative 1e-6: the scene tables come from numpy's trigonometry, whose last bits differ
between CPUs with and without AVX-512, so exact bytes would test the machine, not the code.

The reference (``tests/data/committed_model_episodes.json``) was written by the code of the commit it
names; rewrite it only for a change meant to alter behaviour:

    PYTHONPATH=$PWD python tests/test_committed_model.py --write
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "results" / "dagger" / "runs" / "full_seed0" / "model.zip"
REFERENCE = Path(__file__).parent / "data" / "committed_model_episodes.json"
PER_ROOM_TYPE = 8  # evaluation episodes per room type (seed 0, test split)
LEARNER_EPISODES = 12
EXPERT_EPISODES = 6


def _digest(episodes: list[tuple[dict[str, np.ndarray], np.ndarray]], keys: list[str]) -> list[dict[str, Any]]:
    """Each episode's labels and, under ``keys``, the sum and the sum of squares of its observations."""
    return [
        {
            "labels": labels.tolist(),
            "observation_sums": {
                key: [
                    float(np.sum(observations[key], dtype=np.float64)),
                    float(np.sum(np.square(observations[key], dtype=np.float64))),
                ]
                for key in keys
            },
        }
        for observations, labels in episodes
    ]


def played_episodes(keys: list[str] | None = None) -> dict[str, Any]:
    """What the committed model does on a short evaluation and a DAgger collection (its steps traced from
    the first call: traced steps must play what eager ones played), and the expert's episodes.

    :param keys: the observation keys the hashes cover: the reference's (keys the env and the model gained
        since, derived from these, are not hashed); None: the model's.
    """
    from unittest import mock

    from iomnav_sb3.envs import ObjectNavEnv
    from iomnav_sb3.evaluation import ModelAgent, evaluate
    from iomnav_sb3.policies import traced
    from iomnav_sb3.training.imitation import ImitationConfig, collect_expert_episodes, collect_learner_episodes
    from iomnav_sb3.training.trainer import load_run_model

    model, env_kwargs, _ = load_run_model(MODEL)
    with mock.patch.object(traced, "TRACE_AFTER", 0):
        report = evaluate(lambda: ModelAgent(model), per_room_type=PER_ROOM_TYPE, repeats=1, env_kwargs=env_kwargs)
        learner_envs = [ObjectNavEnv(**env_kwargs) for _ in range(4)]
        learner = collect_learner_episodes(model.policy, learner_envs, LEARNER_EPISODES, seed=123)
    expert = collect_expert_episodes(ObjectNavEnv(**env_kwargs), ImitationConfig(episodes=EXPERT_EPISODES, seed=5))
    keys = sorted(keys or model.observation_space.spaces)
    return {
        "observation_keys": keys,
        "evaluation": report["runs"][0]["episodes"],
        "learner": _digest(learner, keys),
        "expert": _digest(expert, keys),
    }


@pytest.fixture(scope="module")
def reference() -> dict[str, Any]:
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="module")
def played(reference) -> dict[str, Any]:
    return played_episodes(reference["observation_keys"])


@pytest.mark.parametrize("part", ["evaluation", "learner", "expert"])
def test_committed_model_plays_the_reference_episodes(played, reference, part):
    assert len(played[part]) == len(reference[part])
    for index, (got, expected) in enumerate(zip(played[part], reference[part])):
        assert expected.keys() <= got.keys(), f"{part} episode {index} lacks {expected.keys() - got.keys()}"
        for key, values in expected.get("observation_sums", {}).items():
            assert got["observation_sums"][key] == pytest.approx(values, rel=1e-6), f"{part} episode {index}: {key}"
        # figures the episode metrics gained since the reference (derived from the same steps) are not compared
        exact = [key for key in expected if key != "observation_sums"]
        assert {key: got[key] for key in exact} == {key: expected[key] for key in exact}, (
            f"{part} episode {index} differs"
        )


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    data = {"written_by_commit": commit, **played_episodes()}
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {REFERENCE.relative_to(ROOT)} ({len(data['evaluation'])} evaluation episodes)")
