"""Released agent weights (data/checkpoints): the manifest's hashes and sizes (fast), every file
loading with weights_only, and each replaying its recorded success on 6 test_mini episodes
(slow); the export itself on the session's smoke checkpoint."""

from __future__ import annotations

import json

import pytest
import torch

from tsgm.data.shards import sha256_file
from tsgm.release import (
    MAX_TOTAL_BYTES,
    RELEASE_DIR,
    export_checkpoint,
    read_manifest,
    replay,
)


def _entries():
    return read_manifest(RELEASE_DIR)["checkpoints"]


def test_manifest_hashes_sizes_and_weights_only_loading():
    from tsgm.models.checkpoint import load_agent

    entries = _entries()
    assert entries, "no released checkpoints"
    total = 0
    for name, e in entries.items():
        path = RELEASE_DIR / e["file"]
        assert path.is_file(), name
        assert path.stat().st_size == e["bytes"] and sha256_file(path) == e["sha256"], name
        total += e["bytes"]
        ckpt = torch.load(path, weights_only=True)  # no pickled code in a released file
        assert set(ckpt) <= {"hyper_parameters", "state_dict", "tsgm_stop_rule"}, name
        assert load_agent(path).policy is not None
        assert e["command"] and e["commit"] and e["replay"]["episodes"] == 6, name
    assert total <= MAX_TOTAL_BYTES


@pytest.mark.slow
def test_released_checkpoints_replay_their_recorded_success():
    for name, e in _entries().items():
        got = replay(RELEASE_DIR / e["file"])
        assert got["success"] == pytest.approx(e["replay"]["success"]), name
        assert got["spl"] == pytest.approx(e["replay"]["spl"]), name
        # the same trajectories, not only the same counts: the mean final distance too
        assert got["distance_to_goal"] == pytest.approx(e["replay"]["distance_to_goal"]), name


def test_export_writes_a_weights_only_copy_that_replays(smoke_checkpoint, tmp_path):
    entry = export_checkpoint(smoke_checkpoint, "smoke", "tsgm-train preset=smoke", tmp_path)
    path = tmp_path / "smoke.ckpt"
    full, slim = smoke_checkpoint.stat().st_size, path.stat().st_size
    assert slim < full  # no optimizer, loop or lane state
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["checkpoints"]["smoke"]["sha256"] == sha256_file(path) == entry["sha256"]
    again = replay(path)
    assert again["success"] == pytest.approx(entry["replay"]["success"])
    assert again["distance_to_goal"] == pytest.approx(entry["replay"]["distance_to_goal"])
    # the evaluator plays it as any checkpoint
    from tsgm.models.checkpoint import load_agent

    a, b = load_agent(smoke_checkpoint), load_agent(path)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(),
                                                 b.state_dict().values(), strict=True))


def test_released_agent_encoders_export_to_a_file_that_gives_the_same_features(tmp_path):
    from tsgm.models.agent import GraphEncoders
    from tsgm.models.checkpoint import load_agent
    from tsgm.release import export_encoders

    src = RELEASE_DIR / "tsgm.ckpt"
    out = export_encoders(src, tmp_path / "image_encoder.pt")
    inside = load_agent(src).graph_encoders
    loaded = GraphEncoders.from_paths(str(out), None, objects=True)
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (2, 32, 128, 3), generator=g, dtype=torch.uint8)
    depth = torch.rand(2, 32, 128, generator=g) * 5
    boxes = torch.tensor([[[4.0, 4.0, 20.0, 20.0], [30.0, 2.0, 60.0, 28.0]]]).repeat(2, 1, 1)
    mask = torch.ones(2, 2, dtype=torch.bool)
    a_img, a_obj = inside.encode_frames(rgb, depth, boxes, mask)
    b_img, b_obj = loaded.encode_frames(rgb, depth, boxes, mask)
    assert torch.equal(a_img, b_img) and torch.equal(a_obj, b_obj)
    meta = torch.load(out, weights_only=True)["meta"]
    assert meta["tau_i"] == pytest.approx(0.6335) and meta["tau_o"] == pytest.approx(0.6417)


def test_exporting_encoders_of_a_descriptor_agent_is_refused_naming_the_file(smoke_checkpoint,
                                                                              tmp_path):
    from tsgm.release import export_encoders

    with pytest.raises(ValueError, match=str(smoke_checkpoint)):
        export_encoders(smoke_checkpoint, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_a_stop_rule_given_at_release_is_stored_and_played_by_default(smoke_checkpoint,
                                                                       tmp_path):
    """--stop-rule stop_threshold=1e-9: every p(STOP) passes, so each replay episode stops at
    its first step (the smoke agent's own rule would walk on); tsgm-evaluate plays the stored
    rule unless told otherwise."""
    from tsgm.eval.evaluate import CheckpointAgent
    from tsgm.release import parse_stop_rules

    entry = export_checkpoint(smoke_checkpoint, "smoke", "tsgm-train preset=smoke", tmp_path,
                              stop_rules=parse_stop_rules(["stop_threshold=1e-9"]))
    assert entry["replay"]["stop_threshold"] == 1e-9
    path = tmp_path / "smoke.ckpt"
    rule = torch.load(path, weights_only=True)["tsgm_stop_rule"]
    assert rule["stop_threshold"] == 1e-9 and rule["set_by"] == "tsgm-release --stop-rule"
    from tsgm.eval.evaluate import evaluate_in_memory
    from tsgm.models.checkpoint import load_agent

    rows = evaluate_in_memory(load_agent(path), "test_mini", indices=[0, 1], stop_threshold=1e-9)
    assert [r["steps"] for r in rows] == [1, 1]
    assert CheckpointAgent(str(path), False, 0, 1, tuned_stop=True).stop_threshold == 1e-9
    assert CheckpointAgent(str(path), False, 0, 1, tuned_stop=False).stop_threshold is None
    with pytest.raises(ValueError, match="no goal similarity"):
        export_checkpoint(smoke_checkpoint, "x", "c", tmp_path,
                          stop_rules={"goal_similarity_gate": 0.5})


def test_stored_goal_similarity_rules_reach_the_evaluator(tmp_path):
    """A gate stored in the released cue agent's file is played unless the call sets its own;
    tuned_stop=false plays none."""
    from tsgm.eval.evaluate import CheckpointAgent

    ckpt = torch.load(RELEASE_DIR / "tsgm.ckpt", weights_only=True)
    ckpt["tsgm_stop_rule"] = {"stop_threshold": None, "goal_similarity_gate": 0.4}
    path = tmp_path / "gated.ckpt"
    torch.save(ckpt, path)
    stored = CheckpointAgent(str(path), False, 0, 1, tuned_stop=True)
    assert stored.rules["goal_similarity_gate"] == 0.4 and stored.stop_rule == "tuned"
    own = CheckpointAgent(str(path), False, 0, 1, tuned_stop=True, goal_similarity_gate=0.6)
    assert own.rules["goal_similarity_gate"] == 0.6
    off = CheckpointAgent(str(path), False, 0, 1, tuned_stop=False)
    assert off.rules["goal_similarity_gate"] is None and off.stop_rule == "config"


@pytest.mark.parametrize("item, message", [
    ("goal_similarity_gate", "give NAME=VALUE"), ("gate=0.5", "give NAME=VALUE"),
    ("goal_similarity_gate=high", "not a number"),
    ("goal_similarity_gate=1.5", r"must lie in \[-1, 1\]"),
    ("stop_threshold=0", r"must lie in \(0, 1\]"),
])
def test_bad_stop_rules_at_release_are_refused_by_name(item, message):
    from tsgm.release import parse_stop_rules

    with pytest.raises(ValueError, match=message):
        parse_stop_rules([item])
    assert parse_stop_rules(["goal_similarity_gate=-0.2", "stop_threshold=0.3"]) == {
        "goal_similarity_gate": -0.2, "stop_threshold": 0.3}
