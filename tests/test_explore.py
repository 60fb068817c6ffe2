"""The explore stage (make demo's job until the training stages exist) and the viz outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from stages import run_stage


def test_explore_smoke_writes_map_panoramas_and_metrics(tmp_path):
    out = tmp_path / "run"
    res = run_stage("explore", ["preset=smoke", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 1 and metrics["oracle_success"] == 1.0
    assert metrics["oracle_spl"] >= 0.9 and metrics["steps_per_second"] > 0
    for name in ("topdown.png", "topdown_ep0.png", "panorama_start.png", "panorama_goal.png"):
        img = np.asarray(Image.open(out / name))
        assert img.ndim == 3 and img.std() > 10, name  # a real picture, not a blank
    strip = np.asarray(Image.open(out / "panorama_start.png"))
    assert strip.shape[:2] == (2 * 64 * 3, 252 * 3)  # RGB over depth, scaled 3x


def test_config_typo_fails_before_running_and_names_the_key(tmp_path):
    res = run_stage("explore", ["num_episode=2", f"hydra.run.dir={tmp_path / 'x'}"], tmp_path)
    assert res.returncode != 0
    assert "num_episode" in res.stderr
    assert not (tmp_path / "x" / "metrics.json").exists()
    res = run_stage("explore", ["num_episodes=three", f"hydra.run.dir={tmp_path / 'y'}"], tmp_path)
    assert res.returncode != 0 and "num_episodes" in res.stderr


@pytest.mark.slow  # ~23 s of rendering
def test_explore_an_aliased_house_draws_its_look_alike_rooms(tmp_path):
    """aliasing=high: house 1000's bathrooms 0 and 1 at the same pose are the same picture
    without objects (mean |RGB difference| < 1 of 255) and differ with them (> 3)."""
    out = tmp_path / "alias"
    res = run_stage("explore", ["preset=smoke", "house_seed=1000", "aliasing=high",
                                f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())["look_alike"]
    assert m["rooms"] == [0, 1] and m["type"] == "bathroom"
    assert m["mean_abs_rgb_difference"]["bare"] < 1.0 < 3.0 < m["mean_abs_rgb_difference"][
        "objects"]
    img = np.asarray(Image.open(out / "look_alike_rooms.png"))
    assert img.ndim == 3 and img.std() > 10
    res = run_stage("explore", ["preset=smoke", "aliasing=hgih", f"hydra.run.dir={tmp_path / 'z'}"],
                    tmp_path)
    assert res.returncode != 0 and "aliasing='hgih'" in res.stderr
