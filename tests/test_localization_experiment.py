"""tsgm-evaluate localization=true: the appendix's experiment (graph with / without object
nodes along oracle episodes, localisation accuracy of each)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from stages import run_stage


def _check(loc: dict, rows: int) -> None:
    for v in ("objects", "no_objects"):
        # oracle walks: the current node is nearly always the closest (measured 1.0 for the
        # stage, 0.89 for the return trips' descriptor fitted on 2 panoramas; docs/evaluation.md:
        # 98.7-99.5 % on test_mini); a node that lags or never moves scores far less
        assert loc[v]["accuracy"] >= 0.8
        assert loc[v]["steps"] > rows  # every step of every episode is scored
        assert loc[v]["image_nodes"] > 1
    assert loc["objects"]["object_nodes"] > 0  # TSGM's graph has object nodes ...
    assert loc["no_objects"]["object_nodes"] == 0  # ... the image-only one none


@pytest.mark.slow  # ~20 s: the experiment end to end
def test_localization_stage_writes_both_variants(tmp_path):
    out = tmp_path / "loc"
    res = run_stage("evaluate", ["preset=smoke", "localization=true", "max_episodes=2",
                                 f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "localization" and m["episodes"] == 2
    _check(m["localization"], 2)
    md = (out / "localization.md").read_text()
    assert "| with object nodes (TSGM) |" in md and "| without (image only, VGM) |" in md
    assert len((out / "localization.csv").read_text().splitlines()) == 3
    assert not (out / "results.md").exists()  # no agent evaluation in this mode
    res = run_stage("evaluate", ["preset=smoke", "localization=true", "agent=random",
                                 f"hydra.run.dir={tmp_path / 'r'}"], tmp_path)
    assert res.returncode != 0 and "agent='random' is not used" in res.stderr


def test_return_trip_revisits_places():
    """With the way back, the graph is kept: the agent re-localises to nodes of the way out."""
    import gymnasium as gym
    import torch
    from omegaconf import OmegaConf

    import tsgm.env  # noqa: F401
    from tsgm.env.episodes import load_episode_set, resolve_episode_file
    from tsgm.eval.localization import (
        LocalizationGraphConfig,
        run_localization,
        summarize_localization,
        with_return_trips,
    )
    from tsgm.models.descriptors import ObjectDescriptor, PanoramaDescriptor

    es = load_episode_set(resolve_episode_file("test_mini"))
    env = gym.make("tsgm/ImageGoalNav-v0", episodes=with_return_trips(es))
    assert len(env.unwrapped.episode_set) == 2 * len(es)
    back = env.unwrapped.episode_set[len(es)]
    assert back.start_position == es[0].goal_position and back.goal_position == es[0].start_position
    # the descriptor fitted on a few panoramas of the episodes' own starts: enough for a test
    rgbs, depths = [], []
    for i in (0, 1):
        obs, _ = env.reset(options={"episode_index": i})
        rgbs.append(obs["rgb"])
        depths.append(obs["depth"])
    image = PanoramaDescriptor().fit(torch.as_tensor(np.stack(rgbs)),
                                     torch.as_tensor(np.stack(depths)))
    g = OmegaConf.structured(LocalizationGraphConfig)
    with torch.no_grad():
        rows = run_localization(env, image, ObjectDescriptor(), [0, 1], g, 0, return_trip=True)
    env.close()
    assert all(r["steps"] > 2 * 5 for r in rows)  # out and back
    loc = summarize_localization(rows)
    _check(loc, 2)
    assert loc["objects"]["relocalized"] > 0
    # coming back along the way out, a re-localisation picks the right node of the way out
    assert loc["objects"]["relocalized_accuracy"] >= 0.5
    # the way back is where places are revisited: scored apart, against the chance choices
    assert loc["objects"]["revisit_steps"] == sum(r["revisit_steps"] for r in rows) > 5
    for v in ("objects", "no_objects"):
        s = loc[v]
        assert 0.0 < s["revisit_random_node"] < 1.0
        # back at old places the newest node (made at the goal) is the wrong one
        assert s["revisit_newest_node"] < s["revisit_accuracy"], (v, s)
        # every wrong revisit step is one of: stayed, localised elsewhere, made a node
        wrong = [s[f"revisit_wrong_{k}"] for k in ("stay", "localized", "new")]
        assert s["revisit_accuracy"] + sum(wrong) == pytest.approx(1.0), (v, s)
    # on images alone a view that passes tau_i against the current node passes the whole test
    # there (no CO gate), so the image-only graph never stays
    assert loc["no_objects"]["revisit_wrong_stay"] == 0.0


@pytest.mark.slow  # ~18 s: the experiment end to end
def test_a_trained_agent_can_drive_the_experiment(tmp_path, smoke_checkpoint):
    """agent=checkpoint: both graphs are built along the smoke agent's own trajectory (sampled,
    30 steps at most) and its own attention / current-node measure is reported beside them."""
    out = tmp_path / "agent"
    res = run_stage("evaluate", ["preset=smoke", "localization=true", "agent=checkpoint",
                                 f"ckpt_path={smoke_checkpoint}", "max_episodes=1",
                                 "max_steps=30", "deterministic=false",
                                 f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["driver"] == str(smoke_checkpoint) and m["episodes"] == 1
    (row,) = list(csv.DictReader((out / "localization.csv").open()))
    steps = int(row["steps"])
    assert 1 <= steps <= 30
    # every observation (the first included) is scored by both graphs, and by the agent's own
    # measure after its first act
    assert m["localization"]["objects"]["steps"] == steps + 1
    assert int(row["loc_steps"]) == steps
    assert m["agent_localization"]["steps"] == steps
    assert "agent last.ckpt" in (out / "localization.md").read_text()
    res = run_stage("evaluate", ["preset=smoke", "localization=true", "agent=checkpoint",
                                 f"ckpt_path={smoke_checkpoint}", "graph.return_trip=true",
                                 f"hydra.run.dir={tmp_path / 'bad'}"], tmp_path)
    assert res.returncode != 0 and "set graph.return_trip=false" in res.stderr
