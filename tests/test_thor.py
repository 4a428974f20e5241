"""Live AI2-THOR backend: the real ai2thor client against the stand-in player (tests/stand_in_player)."""

from __future__ import annotations

import ctypes.util
import importlib.util
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from helpers import assert_cell_keys_follow_the_pose, check_env_allowing_2d_keys
from stand_in_player import write_launcher

import iomnav_sb3  # noqa: F401  (registers the environments)
from iomnav_sb3.constants import CATEGORY_INDEX, DONE, MOVE_AHEAD, NUM_MOTION_ACTIONS, ROTATE_LEFT, ROTATE_RIGHT
from iomnav_sb3.envs.simulator import load_scene
from iomnav_sb3.envs.thor import ThorConfig, ThorSetupError, make_thor_loader, path_in_states
from iomnav_sb3.envs.thor.encoders import MeanColourEncoder, make_encoder
from iomnav_sb3.envs.thor.runtime import controller_arguments

SCENE = "FloorPlan405"


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """ai2thor keeps builds and logs under ~/.ai2thor: use an empty home (no cached build, no download)."""
    folder = tmp_path_factory.mktemp("home")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HOME", str(folder))
        patch.delenv("DISPLAY", raising=False)
        yield folder


@pytest.fixture(scope="module")
def options(home, tmp_path_factory):
    player = write_launcher(tmp_path_factory.mktemp("player"))
    return {
        "local_executable_path": str(player),
        "require_display": False,
        "width": 64,
        "height": 64,
        "start_timeout": 30.0,
        "action_timeout": 30.0,
    }


@pytest.fixture(scope="module")
def scene(options):
    loader = make_thor_loader(**options)
    yield loader(SCENE)
    loader.close()


@pytest.fixture(scope="module")
def env(options):
    env = gym.make("ObjectNav-IOM-v0", scenes=[SCENE], backend="thor", **options)
    yield env
    env.unwrapped.scene.close()


def test_states_transitions_and_visibility_match_the_scene_behind_the_player(scene):
    procedural = load_scene(SCENE)
    np.testing.assert_allclose(scene.poses, procedural.poses)
    states = np.random.default_rng(0).choice(scene.num_states, size=120, replace=False)
    for state in states:
        for action in range(NUM_MOTION_ACTIONS):
            assert scene.transition(int(state), action) == procedural.next_state[state, action], (state, action)
        assert np.array_equal(scene.perception(int(state)).visible, procedural.visible[state])
    assert set(scene.categories_present()) == set(procedural.categories_present())


def test_robothor_scenes_use_the_locobot_without_motion_noise(options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ai2thor warns about RoboTHOR scenes without the LoCoBot
        loader = make_thor_loader(**options)
        scene = loader("FloorPlan_Train1_1")
    try:
        parameters = scene.session.controller.initialization_parameters
        assert parameters["agentMode"] == "locobot" and parameters["snapToGrid"] is False
        assert parameters["movementGaussianSigma"] == parameters["rotateGaussianSigma"] == 0.0
        procedural = load_scene("FloorPlan_Train1_1")
        assert scene.room_type == "apartment" and scene.num_states == procedural.num_states
        for state in np.random.default_rng(1).choice(scene.num_states, size=10, replace=False):
            assert scene.transition(int(state), MOVE_AHEAD) == procedural.next_state[state, MOVE_AHEAD]
    finally:
        loader.close()


def test_detections_come_from_instance_segmentation(scene):
    procedural = load_scene(SCENE)
    sink = CATEGORY_INDEX["Sink"]
    state = int(np.flatnonzero(procedural.visible[:, sink])[0])
    x1, y1, x2, y2, confidence = scene.detection(state)[sink]
    assert confidence == 1.0 and 0 <= x1 < x2 <= 1 and 0 <= y1 < y2 <= 1
    assert scene.image_features(state).shape == (192,)


def test_optimal_length_follows_get_shortest_path(scene):
    procedural = load_scene(SCENE)
    sink = CATEGORY_INDEX["Sink"]
    visible = int(np.flatnonzero(procedural.visible[:, sink])[0])
    far = int(np.argmax(procedural.optimal_length[:, sink]))
    assert scene.optimal_length_from(visible, sink) == 1 and scene.optimal_action_from(visible, sink) == DONE
    assert scene.optimal_length_from(far, sink) > 1 and scene.optimal_action_from(far, sink) in range(
        NUM_MOTION_ACTIONS
    )
    missing = next(c for c in range(22) if c not in set(scene.categories_present()))
    assert scene.optimal_length_from(far, missing) == 0 and len(scene.start_states(missing)) == 0


def test_path_in_states_counts_moves_turns_and_done():
    targets = np.array([[0.0, 2.0]])
    straight = [{"x": 0.0, "y": 0.9, "z": 0.0}, {"x": 0.0, "y": 0.9, "z": 1.5}]
    assert path_in_states(straight, 0, targets, reach=1.0) == (4 + 1, MOVE_AHEAD)  # 4 moves to z=1.0, Done
    assert path_in_states(straight, 90, targets, reach=1.0) == (4 + 2 + 1, ROTATE_LEFT)  # turn 90 -> 0 first
    diagonal = [{"x": 0.0, "y": 0.9, "z": 0.0}, {"x": 1.0, "y": 0.9, "z": 1.0}]
    assert path_in_states(diagonal, 45, np.array([[1.0, 1.5]]), reach=0.5) == (4 + 1 + 1, MOVE_AHEAD)  # then face +z
    assert path_in_states(diagonal, 0, np.array([[1.0, 1.5]]), reach=0.5)[1] == ROTATE_RIGHT


def test_env_resets_steps_collides_and_ends_on_done(env):
    procedural = load_scene(SCENE)
    sink = CATEGORY_INDEX["Sink"]
    blocked = next(
        s
        for s in range(procedural.num_states)
        if procedural.next_state[s, MOVE_AHEAD] == s and not procedural.visible[s, sink]
    )
    observation, info = env.reset(seed=0, options={"target": "Sink", "start_state": blocked})
    assert info["scene"] == SCENE and observation["image"].shape == (192,)
    _, _, terminated, _, info = env.step(MOVE_AHEAD)
    assert info["collided"] and not terminated and env.unwrapped.state == blocked
    _, _, terminated, _, info = env.step(DONE)
    assert terminated and not info["is_success"]
    ahead = procedural.next_state[:, MOVE_AHEAD]
    before = int(
        np.flatnonzero(~procedural.visible[:, sink] & procedural.visible[ahead, sink])[0]
    )  # one step from seeing it
    seen = int(ahead[before])
    env.reset(seed=1, options={"target": "Sink", "start_state": before})
    _, _, _, _, info = env.step(MOVE_AHEAD)
    assert not info["collided"] and env.unwrapped.state == seen
    _, reward, terminated, _, info = env.step(DONE)
    assert terminated and info["is_success"] and reward > 1 and info["episode_metrics"]["success"]


def test_thor_env_passes_sb3_and_gymnasium_checks(env):
    check_env_allowing_2d_keys(env.unwrapped)


def test_thor_env_gives_the_heading_and_current_row(env):
    assert_cell_keys_follow_the_pose(env, steps=40)


# ---------------------------------------------------------------------------------------- setup errors
def test_a_pickled_loader_starts_its_own_player_when_used(scene, options):
    loader = make_thor_loader(**options)
    copy = pickle.loads(pickle.dumps(loader))
    assert copy.config == loader.config and copy.session.controller is None


def test_unknown_options_and_encoders_are_rejected(options):
    with pytest.raises(ValueError, match="Unknown thor backend option.*'gridsize'.*known"):
        make_thor_loader(gridsize=0.5)
    with pytest.raises(ValueError, match="Unknown encoder"):
        make_encoder(ThorConfig(encoder="vit"))
    with pytest.raises(ThorSetupError, match="resnet_weights"):
        make_encoder(ThorConfig(encoder="resnet18"))


def test_resnet_encoder_needs_torchvision_and_a_local_file(tmp_path):
    config = ThorConfig(encoder="resnet18", resnet_weights=str(tmp_path / "resnet18.pth"))
    expected = "do not exist" if importlib.util.find_spec("torchvision") else "needs torchvision"
    with pytest.raises(ThorSetupError, match=expected):
        make_encoder(config)


def test_resnet_encoder_gives_pooled_or_full_maps(tmp_path):
    torch = pytest.importorskip("torch")
    torchvision = pytest.importorskip("torchvision")
    weights = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), weights)
    frame = np.random.default_rng(0).integers(0, 256, (300, 300, 3), dtype=np.uint8)
    for image, shape in (("pooled", (512,)), ("map", (25088,))):
        encoder = make_encoder(ThorConfig(encoder="resnet18", resnet_weights=str(weights), image=image))
        assert encoder.shape == shape and encoder(frame).shape == shape


def test_fallback_encoder_is_an_8x8_colour_grid():
    frame = np.zeros((64, 48, 3), dtype=np.uint8)
    frame[:32] = 255
    features = MeanColourEncoder()(frame).reshape(8, 8, 3)
    assert features.shape == (8, 8, 3) and np.all(features[:4] == 1.0) and np.all(features[4:] == 0.0)


def test_missing_or_unusable_player_is_reported(home, tmp_path):
    with pytest.raises(ThorSetupError, match="does not exist"):
        controller_arguments(ThorConfig(local_executable_path=str(tmp_path / "thor")), SCENE)
    script = tmp_path / "thor"
    script.write_text("#!/bin/sh\n")
    with pytest.raises(ThorSetupError, match="not executable"):
        controller_arguments(ThorConfig(local_executable_path=str(script)), SCENE)
    with pytest.raises(ThorSetupError, match="No AI2-THOR build.*never downloads"):
        controller_arguments(ThorConfig(), SCENE)


def test_missing_display_is_reported(options, monkeypatch):
    player = options["local_executable_path"]
    with pytest.raises(ThorSetupError, match="needs an X display.*Xvfb"):
        controller_arguments(ThorConfig(local_executable_path=player), SCENE)
    monkeypatch.setenv("DISPLAY", ":97")  # no X server there
    with pytest.raises(ThorSetupError, match="X display :97 cannot run AI2-THOR"):
        controller_arguments(ThorConfig(local_executable_path=player, check_timeout=5.0), SCENE)


def _cache_build(home, platform: str) -> None:
    """A fake build in ai2thor's cache, as ai2thor's own download would leave it."""
    import ai2thor.build

    name = f"thor-{platform}-{ai2thor.build.COMMIT_ID}"
    folder = home / ".ai2thor" / "releases" / name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text("#!/bin/sh\n")
    (folder / name).chmod(0o755)
    (folder / "metadata.json").write_text('{"server_types": ["FIFO"]}')


def test_a_cached_build_is_used_without_any_download(tmp_path, monkeypatch):
    import ai2thor.platform

    monkeypatch.setenv("HOME", str(tmp_path))
    _cache_build(tmp_path, "Linux64")
    arguments = controller_arguments(ThorConfig(platform="Linux64", require_display=False), SCENE)
    assert arguments["platform"] is ai2thor.platform.Linux64 and "local_executable_path" not in arguments
    _cache_build(tmp_path, "CloudRendering")
    config = ThorConfig(platform="CloudRendering")
    if ctypes.util.find_library("vulkan") is None:
        with pytest.raises(ThorSetupError, match="CloudRendering needs the Vulkan loader"):
            controller_arguments(config, SCENE)
    else:
        assert controller_arguments(config, SCENE)["platform"] is ai2thor.platform.CloudRendering
