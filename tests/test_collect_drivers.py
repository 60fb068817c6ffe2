"""tsgm-collect with other drivers than the oracle: DART noise, a DAgger round rolled out from a
checkpoint, and stop examples. Every stored label must be the oracle's action at the stored
pose: a fresh env replays each episode from its reset seed by executing the stored ``executed``
actions and asks its oracle at every step."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from tsgm.config import CONF_DIR
from tsgm.data.collect import make_env, run_collection
from tsgm.data.dataset import TrajectoryDataset
from tsgm.data.shards import open_shards, read_manifest, sha256_file
from tsgm.data.shards import tmp_path as shard_tmp
from tsgm.models.checkpoint import CheckpointError
from tsgm.sim.actions import Action
from tsgm.sim.oracle import rollout_oracle

MOVES = {int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)}


def collect(out: Path, *overrides: str) -> dict:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("collect", overrides=["preset=smoke", f"out_dir={out}", "progress=false",
                                            *overrides])
    return run_collection(cfg)


def episodes(out: Path):
    """(reader, row, steps) of every stored episode."""
    _, readers, _ = open_shards(out)
    keys = ["action", "executed", "off_path", "position", "heading", "distance_to_goal",
            "collided"]
    for reader in readers:
        for row in range(reader.num_episodes):
            n = int(reader.episodes["length"][row])
            yield reader, row, reader.read_steps(row, 0, n, keys)


def replay(out: Path, env_cfg: dict) -> None:
    """Each episode in a fresh env: the stored poses are reached by the stored executed
    actions, and the oracle's action at each of them is the stored label."""
    for reader, row, s in episodes(out):
        e = reader.episodes
        env = make_env(env_cfg, int(e["house_seed"][row]))
        try:
            difficulty = ("easy", "medium", "hard")[int(e["difficulty"][row])]
            _, info = env.reset(seed=int(e["reset_seed"][row]),
                                options={"difficulty": difficulty})
            for t in range(len(s["action"])):
                np.testing.assert_allclose(info["agent_position"], s["position"][t], atol=1e-5)
                assert info["collided"] == bool(s["collided"][t])
                assert env.unwrapped.oracle_action() == s["action"][t], t
                _, _, term, trunc, info = env.step(int(s["executed"][t]))
            assert term or trunc
            assert bool(e["success"][row]) == info["success"]
            assert int(e["collisions"][row]) == info["collisions"]
        finally:
            env.close()


@pytest.fixture(scope="module")
def dart(tmp_path_factory):
    out = tmp_path_factory.mktemp("dart") / "dart"
    metrics = collect(out, "rollout.policy=dart", "rollout.noise=0.5", "episodes_per_house=3")
    return out, metrics


def test_dart_labels_are_the_oracles_at_the_stored_poses(dart):
    out, _ = dart
    replay(out, read_manifest(out).config["env"])


def test_dart_shards_hold_states_off_the_oracle_path(dart):
    """Noise at half the steps takes the agent where the oracle's own walk never goes; checked
    against a fresh oracle rollout from each episode's start (no pose within half a step and
    half a turn)."""
    out, metrics = dart
    from tsgm.sim.house import generate_house

    house = generate_house(1000)
    off, total, deviations = 0, 0, 0
    for reader, row, s in episodes(out):
        e = reader.episodes
        field = house.navgrid.geodesic_field(np.asarray(e["goal_position"][row]))
        ref = rollout_oracle(house.navgrid, field, e["start_position"][row],
                             float(e["start_heading"][row]))
        for t in range(len(s["action"])):
            d = np.hypot(*(ref.positions - s["position"][t]).T)
            turn = np.abs((ref.headings - s["heading"][t] + math.pi) % (2 * math.pi) - math.pi)
            far = not ((d <= 0.125 + 1e-4) & (turn <= math.radians(5) + 1e-4)).any()
            assert bool(s["off_path"][t]) == far, t
            off += far
        total += len(s["action"])
        deviations += int((s["executed"] != s["action"]).sum())
        assert int(e["off_path_steps"][row]) == int(s["off_path"].sum())
        # a STOP label is never perturbed: one STOP state per episode, and it is executed
        assert (s["action"] == Action.STOP).sum() == 1 and s["executed"][-1] == Action.STOP
    assert off > 0 and deviations > 0
    # noise 0.5: about half the steps deviate (3 episodes: a wide margin)
    assert 0.25 < deviations / total < 0.75
    assert metrics["off_path_share"] == pytest.approx(off / total)
    assert sum(metrics["label_distribution"].values()) == pytest.approx(1.0)
    manifest = read_manifest(out)
    assert manifest.config["rollout"] == {"policy": "dart", "round": 0, "noise": 0.5}


def test_oracle_data_is_all_on_the_oracle_path_and_executes_its_labels(tmp_path):
    out = tmp_path / "oracle"
    metrics = collect(out)
    for _, _, s in episodes(out):
        assert not s["off_path"].any() and (s["executed"] == s["action"]).all()
    assert metrics["off_path_share"] == 0.0 and metrics["collisions_per_episode"] == 0.0
    assert metrics["stop_labels_per_episode"] == 1.0


def test_stop_examples_add_k_stop_states_around_the_goal(tmp_path):
    """stop_examples=3: the first 3 times the oracle says STOP a turn (or a forward step that
    stays within its 0.5 m stop radius) is executed instead, so the episode ends with 4 STOP
    labels, all within the stop radius, and the last one is executed."""
    out = tmp_path / "stops"
    metrics = collect(out, "stop_examples=3")
    for reader, row, s in episodes(out):
        stops = np.flatnonzero(s["action"] == Action.STOP)
        assert stops.tolist() == list(range(len(s["action"]) - 4, len(s["action"])))
        assert set(s["executed"][stops[:-1]].tolist()) <= MOVES
        assert s["executed"][-1] == Action.STOP
        assert (s["distance_to_goal"][stops] <= 0.5 + 1e-6).all()
        assert int(reader.episodes["stop_examples"][row]) == 3
        assert bool(reader.episodes["success"][row])
    assert metrics["stop_labels_per_episode"] == 4.0
    replay(out, read_manifest(out).config["env"])
    ds = TrajectoryDataset(out, seq_len=64)
    item = ds[0]
    n = int(item["length"])
    # what the agent sees as its previous action at the final STOP: the executed stop example
    assert int(item["prev_action"][n - 1]) in MOVES and int(item["action"][n - 1]) == 0


@pytest.fixture(scope="module")
def dagger(tmp_path_factory, smoke_checkpoint):
    out = tmp_path_factory.mktemp("dagger") / "round1"
    metrics = collect(out, "rollout.policy=dagger", f"rollout.checkpoint={smoke_checkpoint}",
                      "rollout.beta=0.3", "rollout.round=1", "env.max_steps=40")
    return out, metrics, Path(smoke_checkpoint)


def test_a_dagger_round_writes_valid_shards_with_the_oracles_labels(dagger):
    out, metrics, ckpt = dagger
    manifest = read_manifest(out)
    assert manifest.complete and len(manifest.shards) == 2
    assert manifest.config["rollout"] == {
        "policy": "dagger", "round": 1, "checkpoint": str(ckpt.resolve()),
        "checkpoint_sha256": sha256_file(ckpt), "beta": 0.3, "deterministic": False}
    assert metrics["rollout"]["round"] == 1
    open_shards(out, verify="sha256")
    replay(out, manifest.config["env"])
    # the untrained smoke agent drives: most steps are its own, and the data is off-path
    steps = sum(len(s["action"]) for _, _, s in episodes(out))
    own = sum(int((s["executed"] != s["action"]).sum()) for _, _, s in episodes(out))
    assert own > 0 and metrics["off_path_share"] > 0 and steps > 2
    # failed episodes are kept: their labels are the oracle's all the same
    ds = TrajectoryDataset(out, seq_len=8)
    assert ds.num_episodes == 2


def test_a_killed_dagger_round_resumes_to_the_same_bytes(dagger, tmp_path):
    import shutil

    out, _, ckpt = dagger
    copy = tmp_path / "round1"
    shutil.copytree(out, copy)
    m = read_manifest(copy)
    name = m.plan[1]
    original = m.shards[name].sha256
    (copy / name).rename(shard_tmp(copy / name))  # killed while writing its second shard
    data = m.to_json()
    del data["shards"][name]
    (copy / "manifest.json").write_text(json.dumps(data))
    metrics = collect(copy, "rollout.policy=dagger", f"rollout.checkpoint={ckpt}",
                      "rollout.beta=0.3", "rollout.round=1", "env.max_steps=40")
    assert metrics["shards_written"] == 1 and metrics["temporary_files_removed"] == 1
    assert sha256_file(copy / name) == original  # seeded agent and driver: the same episode
    assert read_manifest(copy).complete


def test_a_dagger_round_needs_a_usable_checkpoint(tmp_path, smoke_checkpoint):
    with pytest.raises(ValueError, match="rollout.policy=dagger needs rollout.checkpoint"):
        collect(tmp_path / "a", "rollout.policy=dagger")
    missing = tmp_path / "nope.ckpt"
    with pytest.raises(FileNotFoundError, match=rf"rollout.checkpoint: no checkpoint at {missing}"):
        collect(tmp_path / "b", "rollout.policy=dagger", f"rollout.checkpoint={missing}")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=rf"rollout.checkpoint: {junk}: not a readable"):
        collect(tmp_path / "c", "rollout.policy=dagger", f"rollout.checkpoint={junk}")
    # a checkpoint of an older model: its policy input has no column for the collision bit
    ckpt = torch.load(smoke_checkpoint, map_location="cpu", weights_only=True)
    key = "agent.policy.input.0.weight"
    ckpt["state_dict"][key] = ckpt["state_dict"][key][:, :-1].clone()
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    with pytest.raises(CheckpointError, match=rf"{old}: state_dict does not fit .*"
                                              rf"{key.removeprefix('agent.')}"):
        collect(tmp_path / "d", "rollout.policy=dagger", f"rollout.checkpoint={old}")
    assert not (tmp_path / "d").exists()  # refused before the directory was made
    with pytest.raises(ValueError, match="rollout.checkpoint=.* is read only by"):
        collect(tmp_path / "e", "rollout.policy=dart", f"rollout.checkpoint={old}")
    with pytest.raises(ValueError, match="rollout.policy='dagr'"):
        collect(tmp_path / "f", "rollout.policy=dagr")
