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
    from tsgm.train.bc import load_agent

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
    entry = export_checkpoint(smoke_checkpoint, "smoke", "tsgm-train debug=smoke", tmp_path)
    path = tmp_path / "smoke.ckpt"
    full, slim = smoke_checkpoint.stat().st_size, path.stat().st_size
    assert slim < full  # no optimizer, loop or lane state
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["checkpoints"]["smoke"]["sha256"] == sha256_file(path) == entry["sha256"]
    again = replay(path)
    assert again["success"] == pytest.approx(entry["replay"]["success"])
    assert again["distance_to_goal"] == pytest.approx(entry["replay"]["distance_to_goal"])
    # the evaluator plays it as any checkpoint
    from tsgm.train.bc import load_agent

    a, b = load_agent(smoke_checkpoint), load_agent(path)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(),
                                                 b.state_dict().values(), strict=True))
