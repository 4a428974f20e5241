"""Crawling a live scene (the stand-in player) into the offline format, then reading it back."""

from __future__ import annotations

import numpy as np
import pytest
from stand_in_player import write_launcher

from iomnav_sb3.envs.offline import load_offline_scene
from iomnav_sb3.envs.simulator import load_scene
from iomnav_sb3.envs.thor import ThorSetupError
from iomnav_sb3.envs.thor.crawl import main as crawl_main

SCENE = "FloorPlan405"


def test_crawled_scene_loads_with_the_offline_backend(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HOME", str(tmp_path))  # ai2thor's ~/.ai2thor (logs); no build there
    player = write_launcher(tmp_path)
    status = crawl_main(
        [
            "--scene",
            SCENE,
            "--out",
            str(tmp_path / "data"),
            "--local-executable-path",
            str(player),
            "--no-display-check",
            "--width",
            "64",
            "--height",
            "64",
            "--start-timeout",
            "30",
        ]
    )
    assert status == 0 and SCENE in capsys.readouterr().out
    crawled, procedural = load_offline_scene(tmp_path / "data" / SCENE), load_scene(SCENE)
    np.testing.assert_allclose(crawled.poses, procedural.poses)
    np.testing.assert_array_equal(crawled.next_state, procedural.next_state)
    np.testing.assert_array_equal(crawled.visible, procedural.visible)
    np.testing.assert_array_equal(crawled.optimal_length, procedural.optimal_length)
    finite = np.isfinite(procedural.target_distance)
    np.testing.assert_allclose(crawled.target_distance[finite], procedural.target_distance[finite], atol=0.01)
    detections = np.stack([crawled.detection(state) for state in range(crawled.num_states)])
    assert (detections[..., 4] > 0).any() and set(np.unique(detections[..., 4])) == {0.0, 1.0}  # ground-truth boxes
    assert crawled.image_features(0).shape == (512,) and crawled.image_features(0)[:192].any()


def test_crawl_refuses_to_run_without_a_player(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(ThorSetupError, match="No AI2-THOR build"):
        crawl_main(["--scene", SCENE, "--out", str(tmp_path), "--no-display-check"])
