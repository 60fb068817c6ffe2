"""The explore stage (make demo's job until the training stages exist) and the viz outputs."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from stages import run_stage


def test_explore_smoke_writes_map_panoramas_and_metrics(tmp_path):
    out = tmp_path / "run"
    res = run_stage("explore", ["debug=smoke", f"hydra.run.dir={out}"], tmp_path)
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
