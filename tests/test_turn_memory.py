"""The turn memory (ours): the env's ``turn_memory`` observation, its encoder, its zeroing check, and
models saved before the key existed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from helpers import corridor_env, state_at
from sb3_contrib import RecurrentPPO

from iomnav_sb3.constants import LOOK_DOWN, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT
from iomnav_sb3.envs.memories import TURN_MEMORY_CAP, TurnMemory
from iomnav_sb3.evaluation import ModelAgent
from iomnav_sb3.evaluation.agents import observations_for
from iomnav_sb3.evaluation.checks import uses_turn_memory
from iomnav_sb3.evaluation.episodes import evaluation_episodes
from iomnav_sb3.evaluation.evaluator import run_episodes
from iomnav_sb3.policies import IOMLstmPolicy, IOMNavExtractor
from iomnav_sb3.policies.turn_memory import TURN_MEMORY_KEY
from iomnav_sb3.training.trainer import TrainSettings, load_run_model

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "results" / "dagger" / "runs" / "full_seed0"


def test_turning_in_place_fills_the_faced_headings_in_the_agent_frame():
    memory = TurnMemory()
    memory.reset(0.0, 0.0, heading=2)
    assert memory.features.tolist() == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.25]
    memory.record(0.0, 0.0, heading=3, moved=False, collided=False, turned=True)  # RotateRight
    # heading 2 is now one turn to the left: code 7 (seven turns of RotateRight away)
    assert memory.features[:8].tolist() == [1, 0, 0, 0, 0, 0, 0, 1]
    assert memory.features[8:].tolist() == [1 / 8, 1 / 8, 0, 1 / 4]
    memory.record(0.0, 0.0, heading=3, moved=False, collided=False, turned=False)  # a look
    assert memory.features[8:].tolist() == [1 / 8, 2 / 8, 0, 1 / 4]
    memory.record(0.0, 0.0, heading=3, moved=False, collided=True, turned=False)  # a blocked MoveAhead
    assert memory.features[8:].tolist() == [1 / 8, 2 / 8, 1 / 8, 1 / 4]  # counted apart from turns and looks


def test_a_move_resets_the_steps_and_a_revisit_remembers_the_cell():
    memory = TurnMemory()
    memory.reset(0.0, 0.0, heading=0)
    memory.record(0.0, 0.0, 2, moved=False, collided=False, turned=True)
    memory.record(0.0, 0.0, 2, moved=False, collided=True, turned=False)
    memory.record(0.25, 0.0, 2, moved=True, collided=False, turned=False)
    assert memory.features.tolist() == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.25]  # a new cell
    memory.record(0.25, 0.0, 6, moved=False, collided=False, turned=True)
    memory.record(0.0, 0.0, 6, moved=True, collided=False, turned=False)  # back at the start, facing 6
    # headings 0 and 2 were faced here: 2 and 4 turns of RotateRight from 6; one turn here; two visits
    assert memory.features[:8].tolist() == [1, 0, 1, 0, 1, 0, 0, 0]
    assert memory.features[8:].tolist() == [1 / 8, 0, 0, 2 / 4]


def test_counts_are_capped_at_the_observation_bound():
    memory = TurnMemory()
    memory.reset(0.0, 0.0, 0)
    for step in range(100):
        memory.record(0.0, 0.0, (step + 1) % 8, moved=False, collided=False, turned=True)
        memory.record(0.0, 0.0, (step + 1) % 8, moved=False, collided=True, turned=False)
    assert memory.features.tolist() == [1] * 8 + [TURN_MEMORY_CAP] * 3 + [0.25]


def test_env_observes_the_turn_memory_within_its_space():
    env = corridor_env()
    scene = env._scene("Corridor")
    obs, _ = env.reset(options={"scene": "Corridor", "target": "Sink", "start_state": state_at(scene, 0.25, 0.25, 0)})
    assert obs[TURN_MEMORY_KEY].tolist() == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.25]
    for action in (ROTATE_RIGHT, ROTATE_RIGHT, MOVE_AHEAD, LOOK_DOWN, ROTATE_LEFT, ROTATE_LEFT):
        obs, *_ = env.step(action)  # the MoveAhead facing +x is blocked by the corridor's wall
        assert env.observation_space.contains(obs)
    assert obs[TURN_MEMORY_KEY].tolist() == [1, 1, 1, 0, 0, 0, 0, 0, 4 / 8, 5 / 8, 1 / 8, 0.25]
    obs, *_ = env.step(MOVE_AHEAD)  # along the corridor: a new cell
    assert obs[TURN_MEMORY_KEY].tolist() == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.25]


def _space_without_key(env):
    from gymnasium import spaces

    return spaces.Dict({k: v for k, v in env.observation_space.spaces.items() if k != TURN_MEMORY_KEY})


def test_extractor_reads_the_turn_memory_only_where_the_space_has_it():
    env = corridor_env()
    assert IOMNavExtractor(env.observation_space).turn_memory is not None  # the default: on
    assert IOMNavExtractor(env.observation_space, turn_memory="none").turn_memory is None
    assert IOMNavExtractor(_space_without_key(env)).turn_memory is None  # a model saved before the key
    with pytest.raises(ValueError, match="turn_memory='cell' needs a 'turn_memory' observation key"):
        IOMNavExtractor(_space_without_key(env), turn_memory="cell")


def test_zeroing_the_turn_memory_changes_only_that_key():
    env = corridor_env()
    model = RecurrentPPO(IOMLstmPolicy, env, n_steps=8, batch_size=8, seed=0)
    assert uses_turn_memory(model)
    seen = []
    model.predict = lambda observations, **kwargs: (seen.append(observations) or np.zeros(1, int), None)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(ROTATE_RIGHT)
    batch = {key: value[None] for key, value in obs.items()}
    for zero in (False, True):
        ModelAgent(model, zero_turn_memory=zero).act(batch, np.ones(1, bool), [env])
    plain, zeroed = seen
    assert plain[TURN_MEMORY_KEY].any() and not zeroed[TURN_MEMORY_KEY].any()
    assert all(np.array_equal(plain[key], zeroed[key]) for key in plain if key != TURN_MEMORY_KEY)
    assert batch[TURN_MEMORY_KEY].any()  # the caller's batch is left as it was


def test_a_model_is_given_only_the_keys_of_its_own_space():
    env = corridor_env()
    obs, _ = env.reset(seed=0)
    older = _space_without_key(env)
    assert set(observations_for(older, obs)) == set(older.spaces)
    assert set(observations_for(env.observation_space, obs)) == set(obs)
    with pytest.raises(ValueError, match=r"observation key\(s\) \['turn_memory'\] that the env does not give"):
        observations_for(env.observation_space, {k: v for k, v in obs.items() if k != TURN_MEMORY_KEY})


@pytest.mark.skipif(not (COMMITTED_RUN / "model.zip").exists(), reason="the committed results are not in this checkout")
def test_a_committed_model_without_the_key_plays_its_committed_episodes_again():
    """results/dagger full_seed0 was trained before the turn memory: it loads without one and its first
    episodes of the committed test evaluation end exactly as recorded there."""
    import json

    model, env_kwargs, _ = load_run_model(COMMITTED_RUN)
    assert TURN_MEMORY_KEY not in model.observation_space.spaces and not uses_turn_memory(model)
    report = json.loads((COMMITTED_RUN / "full_seed0.json").read_text())
    episodes = evaluation_episodes("test", report["per_room_type"], report["runs"][0]["seed"], env_kwargs)
    chosen = list(range(0, len(episodes), len(episodes) // 8))[:8]  # two per room type
    th.manual_seed(0)
    played = run_episodes(ModelAgent(model), [episodes[i] for i in chosen], env_kwargs, batch_size=8)
    recorded = {episode["index"]: episode for episode in report["runs"][0]["episodes"]}
    keys = ("success", "path_length", "collisions", "ending")
    assert [{k: e[k] for k in keys} for e in played] == [{k: recorded[i][k] for k in keys} for i in chosen]


@pytest.mark.parametrize("turn_memory", ["cell", "none"])
def test_checks_zero_the_turn_memory_of_a_model_that_reads_it(turn_memory):
    from iomnav_sb3.envs import ObjectNavEnv
    from iomnav_sb3.evaluation.checks import run_checks

    kwargs = dict(features_extractor_kwargs=dict(turn_memory=turn_memory))
    model = RecurrentPPO(IOMLstmPolicy, ObjectNavEnv(split="val"), n_steps=8, batch_size=8, policy_kwargs=kwargs)
    checks = run_checks(model, "val", 1, env_kwargs={"max_steps": 20})
    expected = {"sampled", "iom_zeroed"} | ({"turn_memory_zeroed"} if turn_memory == "cell" else set())
    assert set(checks) == expected


def test_comparison_shows_the_turn_memory_check(tmp_path):
    import json

    from iomnav_sb3.evaluation.evaluator import METRIC_KEYS
    from iomnav_sb3.experiments.ablation import AblationSettings, write_comparison

    settings = AblationSettings(TrainSettings(str(tmp_path)), split="val", per_room_type=1, repeats=1)
    figures = {key: 0.5 for key in METRIC_KEYS}
    for row, checks in (("full", ("sampled", "iom_zeroed", "turn_memory_zeroed")), ("baseline", ("sampled",))):
        run = tmp_path / "runs" / f"{row}_seed0"
        run.mkdir(parents=True)
        report = {"split": "val", "per_room_type": 1, "repeats": 1, "mean": figures}
        report["checks"] = {name: dict(figures) for name in checks}
        report["checks"].get("turn_memory_zeroed", {}).update(sr=0.7, ending_timeout_spinning=0.22)
        (run / "evaluation.json").write_text(json.dumps(report))
    lines = write_comparison(settings, ["full", "baseline"], [0]).splitlines()
    header = next(line for line in lines if "turn memory zeroed: SR / spinning %" in line)
    full = next(line for line in lines if line.startswith("| full |") and "repeat" not in line and "50.0 |" in line)
    baseline = next(line for line in lines if line.startswith("| baseline |") and "50.0 |" in line)
    assert header.count("|") == full.count("|") == baseline.count("|")
    assert full.endswith("| 70.00 / 22.0 |") and baseline.endswith("| — |")


@pytest.mark.skipif(not (COMMITTED_RUN / "model.zip").exists(), reason="the committed results are not in this checkout")
def test_zeroing_the_turn_memory_of_a_model_without_one_is_refused(capsys):
    from iomnav_sb3.cli import main

    assert main(["evaluate", str(COMMITTED_RUN), "--zero-turn-memory", "--episodes", "1", "--repeats", "1"]) == 2
    assert "has no turn memory; leave the flag out" in capsys.readouterr().err
