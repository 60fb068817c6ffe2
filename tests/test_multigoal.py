"""Multi-goal episodes (``goals_per_episode``): after a successful STOP the episode goes on to a
new goal from where the agent stands, the memory kept. An ``/episodes`` row is one goal
segment; the later segments of an episode are ``chained``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from tsgm.config import CONF_DIR
from tsgm.data.collect import make_env, run_collection
from tsgm.data.dataset import EpisodeLaneBatchSampler, TrajectoryDataset
from tsgm.data.shards import DIFFICULTY_LABELS, PATH_TYPES, open_shards, read_manifest
from tsgm.env.episodes import DIFFICULTIES, Episode
from tsgm.sim.actions import Action


def collect(out: Path, *overrides: str) -> dict:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("collect", overrides=["preset=smoke", f"out_dir={out}", "progress=false",
                                            *overrides])
    return run_collection(cfg)


@pytest.fixture(scope="module")
def three_goals(tmp_path_factory):
    out = tmp_path_factory.mktemp("multigoal") / "mg"
    return out, collect(out, "goals_per_episode=3")


def rows(out: Path):
    _, readers, _ = open_shards(out)
    keys = ["action", "executed", "position", "heading"]
    for reader in readers:
        e = reader.episodes
        yield reader, [(row, reader.read_steps(row, 0, int(e["length"][row]), keys))
                       for row in range(reader.num_episodes)]


def test_each_goal_starts_where_the_last_one_stopped(three_goals):
    out, metrics = three_goals
    for reader, segments in rows(out):
        e = reader.episodes
        assert [int(e["goal_index"][r]) for r, _ in segments] == [0, 1, 2]
        assert [bool(e["chained"][r]) for r, _ in segments] == [False, True, True]
        assert len({int(e["episode_index"][r]) for r, _ in segments}) == 1
        for (prev, ps), (row, s) in zip(segments, segments[1:], strict=False):
            assert ps["action"][-1] == Action.STOP and ps["executed"][-1] == Action.STOP
            assert bool(e["success"][prev])
            # STOP does not move: the next goal's start is the pose of the STOP step
            np.testing.assert_allclose(e["start_position"][row], ps["position"][-1], atol=1e-5)
            assert e["start_heading"][row] == pytest.approx(ps["heading"][-1], abs=1e-5)
            np.testing.assert_allclose(s["position"][0], ps["position"][-1], atol=1e-5)
            assert not np.allclose(e["goal_position"][row], e["goal_position"][prev])
            # the same difficulty as the episode's first goal, within its distance band
            lo, hi = DIFFICULTIES[DIFFICULTY_LABELS[int(e["difficulty"][row])]]
            assert lo <= e["geodesic_distance"][row] < hi
            assert e["difficulty"][row] == e["difficulty"][segments[0][0]]
    assert metrics["episodes"] == 2 and metrics["goal_segments"] == 6
    assert metrics["goal_segments_per_episode"] == 3.0 and metrics["oracle_success"] == 1.0


def test_every_goal_segment_replays_with_the_oracles_labels(three_goals):
    out, _ = three_goals
    env_cfg = read_manifest(out).config["env"]
    for reader, segments in rows(out):
        e = reader.episodes
        env = make_env(env_cfg, int(e["house_seed"][0]))
        try:
            for row, s in segments:
                if not e["chained"][row]:
                    difficulty = DIFFICULTY_LABELS[int(e["difficulty"][row])]
                    _, info = env.reset(seed=int(e["reset_seed"][row]),
                                        options={"difficulty": difficulty})
                else:
                    ep = Episode(str(e["episode_id"][row]), int(e["house_seed"][row]),
                                 tuple(e["start_position"][row]), float(e["start_heading"][row]),
                                 tuple(e["goal_position"][row]), float(e["goal_heading"][row]),
                                 float(e["geodesic_distance"][row]),
                                 float(e["euclidean_distance"][row]),
                                 DIFFICULTY_LABELS[int(e["difficulty"][row])],
                                 PATH_TYPES[int(e["path_type"][row])])
                    _, info = env.reset(options={"episode": ep})
                goal = reader.read_goal(row, ["goal_rgb"])["goal_rgb"]
                np.testing.assert_array_equal(env.unwrapped._goal_obs["goal_rgb"], goal)
                for t in range(len(s["action"])):
                    np.testing.assert_allclose(info["agent_position"], s["position"][t],
                                               atol=1e-5)
                    assert env.unwrapped.oracle_action() == s["action"][t]
                    _, _, term, _, info = env.step(int(s["executed"][t]))
                assert term and info["success"]
        finally:
            env.close()


def test_the_dataset_plays_an_episodes_goals_in_one_lane_with_the_memory_kept(three_goals):
    out, _ = three_goals
    ds = TrajectoryDataset(out, seq_len=8)
    assert ds.num_episodes == 6 and [len(c) for c in ds.chains] == [3, 3]
    sampler = EpisodeLaneBatchSampler(ds, batch_size=1, shuffle=False)
    lane = [i for (i,) in sampler]
    items = [ds[i] for i in lane]
    windows = [int(it["episode_key"]) for it in items]
    assert windows == sorted(windows)  # one episode's segments, in order, then the next
    for prev, item in zip(items, items[1:], strict=False):
        new_segment = int(item["window_index"]) == 0
        chained = new_segment and bool(ds.episode_chained[int(item["episode_key"])])
        if chained:  # a new goal: memory carried, the previous action was the STOP
            assert bool(item["continues"]) and not bool(item["episode_start"][0])
            assert int(item["prev_action"][0]) == Action.STOP
            assert not torch.equal(item["goal_rgb"], prev["goal_rgb"])
        elif new_segment:  # a new episode
            assert not bool(item["continues"]) and bool(item["episode_start"][0])
            assert int(item["prev_action"][0]) == -1
        else:
            assert bool(item["continues"]) and torch.equal(item["goal_rgb"], prev["goal_rgb"])
    assert sum(int(ds[i]["window_index"]) == 0 and ds.episode_chained[int(ds[i]["episode_key"])]
               for i in lane) == 4


def test_a_chain_is_cut_where_a_segment_is_filtered_out(three_goals):
    """Leaving out a segment (here: its goal index) leaves out the rest of its episode, whose
    memory would start from a state the data no longer has."""
    out, _ = three_goals
    ds = TrajectoryDataset(out, seq_len=8, episode_filter=lambda m: m["goal_index"] != 1)
    assert [len(c) for c in ds.chains] == [1, 1] and not ds.episode_chained.any()


def test_a_dagger_driver_keeps_its_memory_across_goals(tmp_path, smoke_checkpoint):
    """beta 1: the oracle's actions are executed (so every goal is reached) while the agent
    acts at every step, across the goal change."""
    out = tmp_path / "dg"
    metrics = collect(out, "goals_per_episode=2", "rollout.policy=dagger",
                      f"rollout.checkpoint={smoke_checkpoint}", "rollout.beta=1.0")
    assert metrics["goal_segments"] == 4 and metrics["oracle_success"] == 1.0
    for _, segments in rows(out):
        for _, s in segments:
            assert (s["executed"] == s["action"]).all()


def test_bc_trains_on_multi_goal_data(three_goals, tmp_path):
    from stages import compose_stage
    from tsgm.train.bc import run

    out = tmp_path / "bc"
    cfg = compose_stage("train", out, "preset=smoke", f"data_dir={three_goals[0]}",
                        "trainer.max_steps=3")
    m = run(cfg, out)
    assert m["train_episodes"] == 6 and m["steps"] == 3


def test_an_episode_ends_where_no_next_goal_can_be_drawn(monkeypatch):
    """A position from which no goal of the band is reachable ends the episode after the
    goals so far, instead of failing the shard."""
    import tsgm.env.episodes as episodes
    from tsgm.data.collect import collect_episode

    def unreachable(house, position, *args, **kwargs):
        raise RuntimeError(f"house {house.seed}: could not sample a next easy goal")

    monkeypatch.setattr(episodes, "next_goal", unreachable)
    env = make_env({"max_steps": 500}, 1000)
    try:
        segments = collect_episode(env, 0, 1000, 0, "easy", goals=3)
    finally:
        env.close()
    assert len(segments) == 1 and segments[0][1]["success"]
