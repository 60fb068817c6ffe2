"""Cached frozen-encoder features (``tsgm.data.features``): the files beside the shards, their
manifest, reruns, kills and corrupt files; the Dataset joining them; and the point of it all -
graphs, events and logits built from cached features equal those built live, in
``build_memory`` and in a whole BC run."""

from __future__ import annotations

import copy
import json
import os

import h5py
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from torch.utils.data import DataLoader

from test_bc import history, train_cfg
from test_shards import write_collection
from tsgm.config import CONF_DIR
from tsgm.data.dataset import EpisodeLaneBatchSampler, TrajectoryDataset, collate_windows
from tsgm.data.features import (
    FeatureError,
    FeatureReader,
    cache_features,
    encoder_hash,
    features_dir,
    read_feature_manifest,
)
from tsgm.data.shards import ShardReader, feature_shard_path, open_shards, read_manifest
from tsgm.models.agent import FEATURE_KEYS, GraphEncoders
from tsgm.models.checkpoint import build_agent
from tsgm.models.graph_encoders import fit_on_shards
from tsgm.train.bc import make_tiny_data, run

torch.set_num_threads(1)


def fitted_descriptors(root, objects: bool = True) -> GraphEncoders:
    ge = GraphEncoders.from_paths(None, None, objects=objects)
    ds = TrajectoryDataset(root, seq_len=4, keys=("rgb", "depth"), goal_keys=(), verify="none")
    items = [ds[i] for i in range(6)]
    return ge.fit(torch.cat([it["rgb"] for it in items]), torch.cat([it["depth"] for it in items]))


@pytest.fixture
def collection(tmp_path):
    root = tmp_path / "c"
    names, _ = write_collection(root, [[5, 8], [13], [3, 4, 9]])
    return root, names, fitted_descriptors(root)


def test_files_manifest_values_and_rerun_skips(collection):
    root, names, ge = collection
    out = cache_features(root, ge, chunk=4, progress=False)
    digest = encoder_hash(ge)
    assert out == features_dir(root, ge) == root / "features" / digest
    assert sorted(p.name for p in out.glob("*.h5")) == sorted(names)
    assert not list(out.glob("*.tmp"))
    m = read_feature_manifest(out)
    assert m["encoder_hash"] == digest and m["encoder_arch"] == ge.arch and m["complete"]
    shards = read_manifest(root).shards
    for name in names:
        entry = m["files"][name]
        assert (entry["steps"], entry["episodes"]) == (shards[name].steps, shards[name].episodes)
        assert entry["shard_sha256"] == shards[name].sha256
        assert entry["bytes"] == (out / name).stat().st_size
    # the values are the live functions' on the shard's frames, row for row
    shard = ShardReader(root / names[0])
    with h5py.File(feature_shard_path(root, digest, names[0])) as f:
        img, obj = f["steps/graph_image_features"][()], f["steps/graph_object_features"][()]
        goal = f["episodes/graph_goal_features"][()]
    n = shard.num_steps
    rgb = torch.from_numpy(shard.read("steps", "rgb", slice(0, n)))
    depth = torch.from_numpy(shard.read("steps", "depth", slice(0, n)).astype(np.float32))
    boxes = torch.from_numpy(shard.read("steps", "det_boxes", slice(0, n)))
    mask = torch.from_numpy(shard.read("steps", "det_mask", slice(0, n)).astype(bool))
    assert img.shape == (n, ge.image_dim) and img.dtype == np.float32
    assert obj.shape == (n, 3, ge.object_dim) and goal.shape == (shard.num_episodes, ge.image_dim)
    np.testing.assert_allclose(img, ge.encode_images(rgb, depth).numpy(), atol=1e-6)
    np.testing.assert_allclose(obj, ge.encode_objects(rgb, boxes, mask).numpy(), atol=1e-6)
    # a rerun with the same encoders touches nothing; other encoders get their own directory
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}
    assert cache_features(root, copy.deepcopy(ge), progress=False) == out
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")} == stamps
    other = copy.deepcopy(ge)
    other.image.mean.add_(1e-3)  # another descriptor fit
    assert encoder_hash(other) != digest
    assert encoder_hash(GraphEncoders.from_paths(None, None, objects=False)) != encoder_hash(
        GraphEncoders.from_paths(None, None))
    with pytest.raises(RuntimeError, match="not fitted"):
        cache_features(root, GraphEncoders.from_paths(None, None), progress=False)


def test_dataset_items_padding_and_collate_match_encode_batch(collection):
    root, _, ge = collection
    out = cache_features(root, ge, progress=False)
    live = TrajectoryDataset(root, seq_len=4, verify="none")
    cached = TrajectoryDataset(root, seq_len=4, verify="none", features_dir=out)
    item = cached[1]
    assert item["graph_image_features"].shape == (4, ge.image_dim)
    assert item["graph_object_features"].shape == (4, 3, ge.object_dim)
    assert item["graph_goal_features"].shape == (ge.image_dim,)
    sampler = EpisodeLaneBatchSampler(live, 4, seed=1)  # 4 lanes: some idle (padding items)
    batches = sampler.batches()
    assert any(-1 in b for b in batches)
    for b in batches:
        batch = collate_windows([cached[i] for i in b])
        want = ge.encode_batch(collate_windows([live[i] for i in b]))
        for key in FEATURE_KEYS:
            assert batch[key].shape == want[key].shape, key
            torch.testing.assert_close(batch[key], want[key], rtol=0, atol=1e-6)
    # worker processes reopen the feature files (pickled readers)
    loader = DataLoader(cached, batch_sampler=sampler, collate_fn=collate_windows, num_workers=1)
    assert sum(int(b["mask"].sum()) for b in loader) == cached.num_steps


def _rewrite(path, edit):
    """Apply ``edit(h5py.File)`` to a feature file in place (keeping the manifest's size)."""
    with h5py.File(path, "a") as f:
        edit(f)


def test_truncated_corrupt_and_mismatched_files_name_the_file(collection):
    root, names, ge = collection
    out = cache_features(root, ge, progress=False)
    bad = out / names[1]
    size = bad.stat().st_size
    with open(bad, "r+b") as f:  # truncated (a copy cut short, a full disk)
        f.truncate(size // 2)
    with pytest.raises(FeatureError, match=f"{bad}.*truncated"):
        TrajectoryDataset(root, seq_len=4, verify="none", features_dir=out)
    _, shards, _ = open_shards(root, verify="none")
    with pytest.raises(FeatureError, match=f"{bad}.*unreadable HDF5"):
        FeatureReader(bad, shards[1])  # without the manifest's size: HDF5 itself refuses it
    # a rerun recomputes the bad file (a warning names it) and the dataset loads again
    with pytest.warns(UserWarning, match=names[1]):
        cache_features(root, ge, progress=False)
    assert TrajectoryDataset(root, seq_len=4, verify="none", features_dir=out).num_steps == 42

    def fewer_rows(f):  # features of another shard / an older collection under this name
        data = f["steps/graph_image_features"][:-1]
        del f["steps/graph_image_features"]
        f.create_dataset("steps/graph_image_features", data=data)

    reader = FeatureReader(bad, shards[1])  # a good file opens
    assert reader.num_steps == shards[1].num_steps
    _rewrite(bad, fewer_rows)
    with pytest.raises(FeatureError, match=f"{bad}.*has 12 rows, its shard .* has 13"):
        FeatureReader(bad, shards[1])
    os.remove(out / names[2])
    with pytest.raises(FeatureError, match=f"{out / names[2]}.*missing"):
        FeatureReader(out / names[2], shards[2])
    m = json.loads((out / "manifest.json").read_text())
    del m["files"][names[0]]
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(FeatureError, match=f"{out / names[0]}.*no cached features"):
        TrajectoryDataset(root, seq_len=4, verify="none", features_dir=out)


def test_a_killed_write_leaves_no_whole_looking_file(collection, monkeypatch):
    root, names, ge = collection
    calls = {"n": 0}
    encode = ge.encode_images

    def dies_on_the_second_shard(rgb, depth):
        calls["n"] += 1
        if calls["n"] > 6:  # shard 0: 4 chunks of steps, the padding goal, 1 chunk of goals
            raise KeyboardInterrupt
        return encode(rgb, depth)

    monkeypatch.setattr(ge, "encode_images", dies_on_the_second_shard)
    with pytest.raises(KeyboardInterrupt):
        cache_features(root, ge, chunk=4, progress=False)
    out = features_dir(root, ge)
    assert [p.name for p in out.glob("*.h5")] == [names[0]] and not list(out.glob("*.tmp"))
    assert list(read_feature_manifest(out)["files"]) == [names[0]]
    assert not read_feature_manifest(out)["complete"]
    monkeypatch.setattr(ge, "encode_images", encode)
    stamp = (out / names[0]).stat().st_mtime_ns
    cache_features(root, ge, chunk=4, progress=False)  # finishes the other two, keeps the first
    assert (out / names[0]).stat().st_mtime_ns == stamp
    assert read_feature_manifest(out)["complete"]


# ------------------------------------------------------------------ cached == live, on real data


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return make_tiny_data(tmp_path_factory.mktemp("features") / "data")


def smoke_agent(root, *overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["preset=smoke", *overrides])
    torch.manual_seed(0)
    agent = build_agent(cfg.model)
    fit_on_shards(agent, root, cfg.model.memory.fit_frames, 0)
    return agent.eval()


@pytest.fixture(scope="module")
def shared_checkpoint(tmp_path_factory):
    """An (untrained) shared-backbone encoder checkpoint: one trunk pass for both features."""
    from tsgm.models.encoders import SharedEncoder, save_encoder

    torch.manual_seed(5)
    enc = SharedEncoder(width=8, object_hidden=16, object_dim=8, image_dim=16, image_hidden=16)
    return save_encoder(enc, tmp_path_factory.mktemp("shared") / "shared.pt")


@pytest.mark.parametrize("experiment", ["tsgm", "vgm", "shared"])
def test_build_memory_and_logits_from_cached_features_equal_live(tiny_data, experiment,
                                                                 shared_checkpoint):
    overrides = [f"experiment={experiment}"]
    if experiment == "shared":  # TSGM on a shared backbone; untrained features are all alike,
        # so thresholds near 1 make the graphs grow
        overrides = ["experiment=tsgm", f"model.memory.image_checkpoint={shared_checkpoint}",
                     "model.memory.image_threshold=0.9999",
                     "model.memory.object_threshold=0.9999"]
    agent = smoke_agent(tiny_data, *overrides)
    if experiment == "shared":
        assert agent.graph_encoders.shared is not None
    out = cache_features(tiny_data, agent.graph_encoders, progress=False)
    live = TrajectoryDataset(tiny_data, seq_len=8, verify="none")
    cached = TrajectoryDataset(tiny_data, seq_len=8, verify="none", features_dir=out)
    sampler = EpisodeLaneBatchSampler(live, 3, seed=0)  # 2 episodes on 3 lanes: an idle lane
    s_live = s_cached = None
    nodes = 0
    with torch.no_grad():
        for b in sampler.batches():
            bl = collate_windows([live[i] for i in b])
            bc = collate_windows([cached[i] for i in b])
            s_live = agent.initial_state(3) if s_live is None else s_live
            s_cached = agent.initial_state(3) if s_cached is None else s_cached
            ml, mc = agent.build_memory(bl, s_live), agent.build_memory(bc, s_cached)
            for key in ("events", "num_image_nodes", "num_object_nodes", "source", "lane",
                        "step"):  # the graphs: identical
                assert torch.equal(getattr(ml, key), getattr(mc, key)), key
            assert torch.equal(ml.view.A_im, mc.view.A_im)
            pairs = [(ml.image_features, mc.image_features),
                     (ml.goal_features, mc.goal_features),
                     (ml.view.image_features, mc.view.image_features)]
            if experiment != "vgm":
                assert torch.equal(ml.view.node_objects, mc.view.node_objects)
                pairs.append((ml.view.object_features, mc.view.object_features))
            ol, s_live = agent.forward_memory(bl, ml, s_live)
            oc, s_cached = agent.forward_memory(bc, mc, s_cached)
            pairs += [(ol.logits, oc.logits), (ol.progress, oc.progress)]
            for a, c in pairs:
                # descriptors: bit-equal; a conv backbone's float sums depend on the batch
                # size (the cache encodes 32 frames a call, the live path the window's)
                if experiment == "shared":
                    assert torch.allclose(a, c, atol=1e-5)
                else:
                    assert torch.equal(a, c)
            nodes = max(nodes, int(ml.num_image_nodes.max()))
    assert nodes >= 2  # the graphs grew: the comparison saw real graph building


def test_bc_stage_with_cached_features_trains_exactly_as_live(tiny_data, tmp_path):
    common = ("preset=smoke", f"data_dir={tiny_data}", "~logger", "trainer.max_steps=4")
    a = run(train_cfg(tmp_path / "a", *common), tmp_path / "a")
    b = run(train_cfg(tmp_path / "b", *common, "data.cache_features=true"), tmp_path / "b")
    assert a["features_dir"] is None and b["features_dir"] is not None
    out = b["features_dir"]
    assert read_feature_manifest(out)["complete"]
    ha = history(tmp_path / "a" / "checkpoints" / "last.ckpt")
    hb = history(tmp_path / "b" / "checkpoints" / "last.ckpt")
    assert [r["loss"] for r in ha] == [r["loss"] for r in hb]
    assert [r["image_nodes"] for r in ha] == [r["image_nodes"] for r in hb]
    # a second run with the same encoders (same seed: same descriptor fit) reuses the files
    stamps = {p.name: p.stat().st_mtime_ns for p in os.scandir(out) if p.name.endswith(".h5")}
    c = run(train_cfg(tmp_path / "c", *common, "data.cache_features=true"), tmp_path / "c")
    assert c["features_dir"] == out
    assert {p.name: p.stat().st_mtime_ns for p in os.scandir(out)
            if p.name.endswith(".h5")} == stamps
