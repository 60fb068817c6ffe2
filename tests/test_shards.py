"""Shard format, manifest and the BC Dataset on small synthetic shards (no rendering): round
trips, atomic writes, validation errors that name the file, windows, masks and the lane
sampler's continuation contract."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from tsgm.data.dataset import (
    AUG_SHIFT,
    IGNORE_ACTION,
    PAD_INDEX,
    Augment,
    EpisodeLaneBatchSampler,
    TrajectoryDataModule,
    TrajectoryDataset,
    augmented_index,
    held_out_houses,
    kept_training_houses,
    mirror_boxes,
    roll_boxes,
)
from tsgm.data.shards import (
    Manifest,
    ManifestError,
    ShardError,
    ShardReader,
    ShardWriter,
    StorageConfig,
    check_file,
    locked_manifest,
    open_shards,
    read_manifest,
    sha256_file,
    shard_name,
    tmp_path,
    write_manifest,
)

DIMS = {"H": 8, "W": 12, "K": 3}


def fake_episode(rng: np.random.Generator, length: int, index: int, house: int = 7):
    """Synthetic, self-consistent step and episode records of the shard schema."""
    h, w, k = DIMS["H"], DIMS["W"], DIMS["K"]
    d = np.linspace(3.0, 0.4, length)
    action = np.r_[rng.integers(1, 4, length - 1), 0]
    # a DART-like driver: some steps executed another move than the label
    flip = rng.random(length) < 0.3
    flip[-1] = False
    executed = np.where(flip, 1 + action % 3, action)
    steps = {
        "rgb": rng.integers(0, 256, (length, h, w, 3), dtype=np.uint8),
        "depth": rng.uniform(0.1, 39.0, (length, h, w)).astype(np.float32),
        "det_boxes": rng.uniform(0, 10, (length, k, 4)).astype(np.float32),
        "det_categories": rng.integers(0, 90, (length, k)),
        "det_scores": np.ones((length, k), np.float32),
        "det_instance_ids": rng.integers(-1, 500, (length, k)),
        "det_mask": rng.integers(0, 2, (length, k)).astype(np.int8),
        "action": action,
        "executed": executed,
        "off_path": flip,
        "distance_to_goal": d,
        "progress": np.clip(1 - d / d[0], 0, 1),
        "goal_sensor": d < 1.0,
        "collided": np.zeros(length, bool),
        "position": rng.uniform(0, 5, (length, 2)),
        "heading": rng.uniform(-3, 3, length),
    }
    meta = {
        "goal_rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "goal_depth": rng.uniform(0.1, 39.0, (h, w)).astype(np.float32),
        "goal_det_boxes": np.zeros((k, 4), np.float32),
        "goal_det_categories": np.zeros(k, np.int64),
        "goal_det_scores": np.zeros(k, np.float32),
        "goal_det_instance_ids": np.full(k, -1),
        "goal_det_mask": np.zeros(k, np.int8),
        "episode_id": f"h{house}-e{index:04d}",
        "episode_index": index,
        "goal_index": 0,
        "chained": False,
        "reset_seed": 2**63 + index,  # needs the full uint64 range
        "house_seed": house,
        "start_position": (1.0, 2.0),
        "start_heading": 0.5,
        "goal_position": (3.0, 4.0),
        "goal_heading": -0.5,
        "geodesic_distance": 3.0,
        "euclidean_distance": 2.8,
        "difficulty": "medium",
        "path_type": "curved",
        "success": True,
        "truncated": False,
        "spl": 1.0,
        "path_length": 3.1,
        "collisions": 0,
        "off_path_steps": int(flip.sum()),
        "stop_examples": 0,
    }
    return steps, meta


def write_collection(root, lengths_per_shard, house=7, storage=None, config=None):
    """A collection directory with one shard per entry of ``lengths_per_shard``; ``house``: one
    house seed, or one per shard."""
    rng = np.random.default_rng(0)
    storage = storage or StorageConfig()
    root.mkdir(parents=True, exist_ok=True)
    houses = house if isinstance(house, list) else [house] * len(lengths_per_shard)
    names = [shard_name(houses[i], 10 * i) for i in range(len(lengths_per_shard))]
    manifest = Manifest(name="synthetic", config=config or {"k": 1}, plan=names)
    records = {}
    for i, lengths in enumerate(lengths_per_shard):
        with ShardWriter(
            root / names[i], house_seed=houses[i], episode_start=10 * i, dims=DIMS,
            storage=storage
        ) as wr:
            for j, n in enumerate(lengths):
                steps, meta = fake_episode(rng, n, 10 * i + j, houses[i])
                records[(names[i], j)] = (steps, meta)
                wr.add_episode(steps, meta)
            manifest.shards[names[i]] = wr.finish()
    write_manifest(root, manifest)
    return names, records


@pytest.fixture
def collection(tmp_path):
    names, records = write_collection(tmp_path / "c", [[5, 8], [13], [3, 4, 9]])
    return tmp_path / "c", names, records


def test_round_trip_values_and_manifest(collection):
    root, names, records = collection
    m = read_manifest(root)
    assert m.complete and m.plan == names
    assert m.to_json()["totals"]["episodes"] == 6 and m.to_json()["totals"]["steps"] == 42
    for name in names:
        assert m.shards[name].sha256 == sha256_file(root / name)
        assert m.shards[name].bytes == (root / name).stat().st_size
        assert not tmp_path(root / name).exists()
    r = ShardReader(root / names[0], m.shards[names[0]])
    steps, meta = records[(names[0], 1)]
    got = r.read_steps(1, 0, 8, ["rgb", "depth", "action", "det_categories", "goal_sensor"])
    np.testing.assert_array_equal(got["rgb"], steps["rgb"])
    np.testing.assert_array_equal(got["action"], steps["action"])
    np.testing.assert_array_equal(got["det_categories"], steps["det_categories"])
    np.testing.assert_array_equal(got["goal_sensor"], steps["goal_sensor"])
    # float16 depth: relative error <= 2^-11 (docs/data.md)
    rel = np.abs(got["depth"].astype(np.float32) - steps["depth"]) / steps["depth"]
    assert rel.max() <= 2**-11
    assert r.episodes["reset_seed"][1] == 2**63 + 1
    assert r.episodes["episode_id"][1] == "h7-e0001"
    assert list(r.episodes["offset"]) == [0, 5] and list(r.episodes["length"]) == [5, 8]
    np.testing.assert_array_equal(r.read_goal(1, ["goal_rgb"])["goal_rgb"], meta["goal_rgb"])


def test_identical_data_gives_byte_identical_shards(tmp_path):
    write_collection(tmp_path / "a", [[4, 6]])
    write_collection(tmp_path / "b", [[4, 6]])
    name = shard_name(7, 0)
    assert sha256_file(tmp_path / "a" / name) == sha256_file(tmp_path / "b" / name)


def test_failed_write_leaves_no_shard_and_no_temporary(tmp_path):
    path = tmp_path / shard_name(1, 0)
    rng = np.random.default_rng(1)
    storage = StorageConfig()
    with (
        pytest.raises(RuntimeError, match="killed"),
        ShardWriter(path, house_seed=1, episode_start=0, dims=DIMS, storage=storage),
    ):
        assert tmp_path.joinpath(path.name + ".tmp").exists() and not path.exists()
        raise RuntimeError("killed")
    assert not path.exists() and not tmp_path.joinpath(path.name + ".tmp").exists()
    # a stale temporary file (a kill -9 leaves one) is replaced by the next writer
    tmp_path.joinpath(path.name + ".tmp").write_bytes(b"half a shard")
    with ShardWriter(path, house_seed=1, episode_start=0, dims=DIMS, storage=StorageConfig()) as w:
        w.add_episode(*fake_episode(rng, 3, 0, 1))
        info = w.finish()
    assert info.steps == 3 and path.exists() and not tmp_path.joinpath(path.name + ".tmp").exists()


def test_lzf_and_float32_depth_round_trip(tmp_path):
    storage = StorageConfig(compression="lzf", compression_level=None, depth_dtype="float32")
    names, records = write_collection(tmp_path / "c", [[6]], storage=storage)
    ds = TrajectoryDataset(tmp_path / "c", seq_len=6)
    np.testing.assert_array_equal(ds[0]["depth"].numpy(), records[(names[0], 0)][0]["depth"])
    with pytest.raises(ValueError, match="compression"):
        StorageConfig(compression="zstd")


def test_corrupt_shards_name_the_file_and_the_others_still_load(collection):
    root, names, _ = collection
    bad = root / names[1]
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=names[1]) as e:
        open_shards(root, verify="sha256")
    assert "sha256" in str(e.value) and e.value.path == bad
    with pytest.warns(UserWarning, match=names[1]):
        _, readers, bad_map = open_shards(root, verify="sha256", on_error="skip")
    assert [r.path.name for r in readers] == [names[0], names[2]]
    assert list(bad_map) == [str(bad)]
    with pytest.warns(UserWarning):
        ds = TrajectoryDataset(root, seq_len=4, on_error="skip")
    assert ds.num_episodes == 5

    # truncated: the size check says so; without it the HDF5 itself is unreadable
    bad.write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(ShardError, match=rf"{names[1]}.*truncated"):
        check_file(bad, read_manifest(root).shards[names[1]], "size")
    with pytest.raises(ShardError, match=rf"{names[1]}.*unreadable HDF5"):
        ShardReader(bad)


def test_structure_errors_missing_dataset_wrong_shape(collection):
    root, names, _ = collection
    path = root / names[0]
    with h5py.File(path, "a") as f:
        del f["steps/progress"]
    with pytest.raises(ShardError, match=r"dataset /steps/progress missing"):
        ShardReader(path)
    with h5py.File(path, "a") as f:
        f["steps"].create_dataset("progress", data=np.zeros((13, 2), np.float32))
    with pytest.raises(ShardError, match=rf"{names[0]}.*/steps/progress has shape \(13, 2\)"):
        ShardReader(path)
    with pytest.raises(ShardError, match=names[0]):
        open_shards(root, verify="none")


def test_flipped_chunk_byte_fails_at_read_time_via_fletcher32(collection):
    root, names, _ = collection
    path = root / names[1]
    with h5py.File(path, "r") as f:
        offset = f["steps/rgb"].id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as fh:
        fh.seek(offset + 10)
        b = fh.read(1)
        fh.seek(offset + 10)
        fh.write(bytes([b[0] ^ 0x55]))
    ds = TrajectoryDataset(root, seq_len=4, verify="none")  # structure is still fine
    first = ds.episode_windows(2)[0]  # shard 1 holds episode 2
    with pytest.raises(ShardError, match=rf"{names[1]}.*/steps/rgb"):
        ds[first]


def test_windows_masks_and_continuation_flags(collection):
    root, _, records = collection
    ds = TrajectoryDataset(root, seq_len=4)
    lengths = [5, 8, 13, 3, 4, 9]
    assert ds.num_episodes == 6 and ds.num_steps == sum(lengths)
    assert len(ds) == sum(-(-n // 4) for n in lengths)
    flat = [r for r in records.values()]
    for ep, n in enumerate(lengths):
        steps = flat[ep][0]
        actions = []
        for w, idx in enumerate(ds.episode_windows(ep)):
            item = ds[idx]
            valid = min(4, n - 4 * w)
            assert item["rgb"].shape == (4, 8, 12, 3) and item["rgb"].dtype == torch.uint8
            assert item["depth"].dtype == torch.float32 and item["det_mask"].dtype == torch.bool
            assert item["goal_rgb"].shape == (8, 12, 3)
            assert item["mask"].tolist() == [i < valid for i in range(4)]
            assert int(item["length"]) == valid and int(item["window_index"]) == w
            assert bool(item["continues"]) == (w > 0)
            assert item["episode_start"].tolist() == [w == 0, False, False, False]
            assert item["step"][:valid].tolist() == list(range(4 * w, 4 * w + valid))
            assert (item["action"][valid:] == IGNORE_ACTION).all()
            assert (item["step"][valid:] == -1).all()
            np.testing.assert_array_equal(item["rgb"][:valid], steps["rgb"][4 * w : 4 * w + valid])
            actions += item["action"][:valid].tolist()
            # prev_action: the action executed at the previous step (not its label), across
            # the window boundary too
            expect_prev = [-1, *steps["executed"][:-1]][4 * w : 4 * w + valid]
            assert item["prev_action"][:valid].tolist() == list(expect_prev)
            # inflection: the label differs from the previous step's label (the first step
            # of the episode counts), across the window boundary too; never in padding
            labels = steps["action"].tolist()
            expect_infl = [t == 0 or labels[t] != labels[t - 1] for t in range(len(labels))]
            assert item["inflection"][:valid].tolist() == expect_infl[4 * w : 4 * w + valid]
            assert not item["inflection"][valid:].any()
        assert actions == steps["action"].tolist() and actions[-1] == 0
    pad = ds[PAD_INDEX]
    real = ds[0]
    assert set(pad) == set(real)
    for k in real:
        assert pad[k].shape == real[k].shape and pad[k].dtype == real[k].dtype, k
    assert not pad["mask"].any() and not pad["continues"] and int(pad["episode_key"]) == -1


def test_lane_sampler_carries_episodes_lane_by_lane(collection):
    root, _, _ = collection
    ds = TrajectoryDataset(root, seq_len=4)
    sampler = EpisodeLaneBatchSampler(ds, batch_size=2, shuffle=True, seed=3)
    batches = list(sampler)
    seen = [i for b in batches for i in b if i != PAD_INDEX]
    assert sorted(seen) == list(range(len(ds)))  # every window exactly once
    loader = DataLoader(ds, batch_sampler=sampler)
    prev = None
    for batch in loader:
        assert batch["rgb"].shape[:2] == (2, 4)
        for lane in range(2):
            if batch["continues"][lane]:  # same episode, next window as the previous batch
                assert prev is not None
                assert batch["episode_key"][lane] == prev["episode_key"][lane]
                assert batch["window_index"][lane] == prev["window_index"][lane] + 1
            elif int(batch["episode_key"][lane]) >= 0:
                assert int(batch["window_index"][lane]) == 0
        prev = batch
    sampler.set_epoch(1)
    assert list(sampler) != batches  # reshuffled per epoch, deterministically
    sampler.set_epoch(0)
    assert list(sampler) == batches
    # DDP: ranks play disjoint episodes and get the same number of batches
    ranks = [EpisodeLaneBatchSampler(ds, 2, seed=3, rank=r, world_size=2) for r in range(2)]
    assert len(ranks[0]) == len(ranks[1])
    eps = [{int(ds.window_episode[i]) for b in s for i in b if i != PAD_INDEX} for s in ranks]
    assert eps[0].isdisjoint(eps[1]) and eps[0] | eps[1] == set(range(6))


def test_train_fraction_trains_on_nested_whole_houses_beside_the_same_validation(tmp_path):
    """The data-size knob: with 10 houses and val_fraction=0.2, 2 houses are held out and 8
    are left; train_fraction=0.5 trains on round(0.5 * 8) = 4 of them, 0.25 on 2, both whole
    houses and the 2 within the 4, the validation houses the same at every fraction."""
    houses = list(range(20, 30))
    write_collection(tmp_path / "c", [[3, 2]] * 10, house=houses)
    trained, val = {}, set()
    for f in (1.0, 0.5, 0.25):
        dm = TrajectoryDataModule(tmp_path / "c", seq_len=4, batch_size=2, val_fraction=0.2,
                                  train_fraction=f)
        dm.setup()
        seen = {int(dm.train_set.readers[s].attrs["house_seed"])
                for s in dm.train_set.episode_shard}
        assert seen == set(dm.train_houses)  # every kept house's episodes, no other house's
        assert dm.train_set.num_episodes == 2 * len(seen)
        trained[f] = seen
        val.add(tuple(dm.val_houses))
    assert len(val) == 1 and len(next(iter(val))) == 2
    assert [len(trained[f]) for f in (1.0, 0.5, 0.25)] == [8, 4, 2]
    assert trained[0.25] < trained[0.5] < trained[1.0]
    assert trained[1.0].isdisjoint(next(iter(val)))
    assert len(kept_training_houses(houses, [], 0.01)) == 1  # at least one house
    for bad in (0.0, 1.5):
        dm = TrajectoryDataModule(tmp_path / "c", val_fraction=0.2, train_fraction=bad)
        with pytest.raises(ValueError, match=f"train_fraction must be in \\(0, 1\\], got {bad}"):
            dm.setup()


def test_datamodule_holds_out_whole_houses_and_worker_processes(tmp_path):
    houses = [7, 8, 9, 10, 11]
    write_collection(tmp_path / "c", [[5, 8], [9, 3], [4, 5], [6, 7], [3, 3]], house=houses)
    dm = TrajectoryDataModule(
        tmp_path / "c", seq_len=4, batch_size=3, val_fraction=0.4, num_workers=2
    )
    dm.setup("fit")
    # 0.4 of 5 houses: 2 held out whole, the same 2 whatever the order they are listed in
    assert len(dm.val_houses) == 2 and set(dm.val_houses) < set(houses)
    assert held_out_houses(houses[::-1], 0.4) == dm.val_houses
    assert held_out_houses(houses, 0.1) == held_out_houses(houses, 0.1)[:1]  # at least one
    train_houses = {int(r.attrs["house_seed"]) for r in dm.train_set.readers
                    if any(dm.train_set.episode_shard == dm.train_set.readers.index(r))}
    val_eps = {(int(s), int(r)) for s, r in zip(dm.val_set.episode_shard,
                                                 dm.val_set.episode_row, strict=True)}
    train_eps = {(int(s), int(r)) for s, r in zip(dm.train_set.episode_shard,
                                                   dm.train_set.episode_row, strict=True)}
    assert train_houses.isdisjoint(dm.val_houses)
    assert len(val_eps) == 4 and len(train_eps) == 6 and val_eps.isdisjoint(train_eps)
    with pytest.raises(ValueError, match="val_fraction=0.5 holds out 1 of the collection's 1"):
        held_out_houses([7], 0.5)
    n = 0
    for batch in dm.train_dataloader():  # two worker processes, each opens its own handles
        n += int(batch["mask"].sum())
    assert n == dm.train_set.num_steps
    plain = TrajectoryDataModule(tmp_path / "c", seq_len=4, batch_size=3, carry_state=False)
    plain.setup()
    batch = next(iter(plain.train_dataloader()))
    assert batch["action"].shape == (3, 4)


def test_keys_subset_and_unknown_key(collection):
    root, names, records = collection
    ds = TrajectoryDataset(root, seq_len=4, keys=["action", "progress"], goal_keys=[])
    item = ds[1]
    assert "rgb" not in item and "goal_rgb" not in item and item["progress"].shape == (4,)
    steps, _ = records[(names[0], 0)]
    assert item["prev_action"][0] == steps["executed"][3]
    with pytest.raises(ValueError, match="rbg"):
        TrajectoryDataset(root, keys=["rbg"])


def test_manifest_lock_merges_and_rejects_foreign_files(tmp_path, collection):
    root, names, _ = collection
    with locked_manifest(root) as m:
        m.shards.pop(names[2])
        write_manifest(root, m)
    with pytest.warns(UserWarning, match="1 of 3 planned shards"):
        _, readers, _ = open_shards(root)
    assert len(readers) == 2
    other = tmp_path / "other"
    shutil.copytree(root, other)
    (other / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a tsgm-trajectories manifest"):
        read_manifest(other)
    with pytest.raises(ValueError, match="no manifest"):
        read_manifest(tmp_path / "nowhere")


def test_an_aggregate_of_collections_reads_them_all_and_refuses_mixed_env_versions(tmp_path):
    env = {"detector": "gt", "sliding": True, "max_detections": 3}
    oracle = {"env": env, "rollout": {"policy": "oracle"}}
    dart = {"env": env, "rollout": {"policy": "dart", "noise": 0.25}}
    write_collection(tmp_path / "a", [[5, 8]], house=7, config=oracle)
    write_collection(tmp_path / "b", [[6]], house=8, config=dart)
    for root in ("a", "b"):
        m = read_manifest(tmp_path / root)
        m.versions = {"generator_version": 3, "motion_version": 2}
        write_manifest(tmp_path / root, m)
    ds = TrajectoryDataset([tmp_path / "a", tmp_path / "b"], seq_len=4)
    assert ds.num_episodes == 3 and ds.num_steps == 19 and len(ds.readers) == 2
    assert ds[len(ds) - 1]["house_seed"] == 8  # the second collection's episode comes last
    # another motion version, or another env option, in one of them: named, file and field
    m = read_manifest(tmp_path / "b")
    m.versions["motion_version"] = 1
    write_manifest(tmp_path / "b", m)
    with pytest.raises(ManifestError, match=r"b/manifest.json: versions.motion_version is 1, "
                                            r"but .*a/manifest.json has 2"):
        TrajectoryDataset([tmp_path / "a", tmp_path / "b"], seq_len=4)
    m.versions["motion_version"] = 2
    m.config["env"] = {**env, "max_steps": 60}  # a step cap changes no observation or label
    write_manifest(tmp_path / "b", m)
    assert TrajectoryDataset([tmp_path / "a", tmp_path / "b"], seq_len=4).num_episodes == 3
    m.config["env"] = {**env, "sliding": False}
    write_manifest(tmp_path / "b", m)
    with pytest.raises(ManifestError, match=r"b/manifest.json: config.env.sliding is False"):
        TrajectoryDataset([tmp_path / "a", tmp_path / "b"], seq_len=4)


def test_successful_only_drops_failed_oracle_episodes_but_keeps_failed_driven_ones(tmp_path):
    """A failed episode's labels are still the oracle's: only where the oracle drove does a
    failure mean something went wrong with them."""
    for name, policy in (("oracle", "oracle"), ("dagger", "dagger")):
        names, _ = write_collection(tmp_path / name, [[5, 8]], house=7,
                                    config={"env": {}, "rollout": {"policy": policy}})
        with h5py.File(tmp_path / name / names[0], "r+") as f:
            f["episodes/success"][0] = 0
        m = read_manifest(tmp_path / name)
        info = m.shards[names[0]]
        m.shards[names[0]] = replace(info, sha256=sha256_file(tmp_path / name / names[0]),
                                     bytes=(tmp_path / name / names[0]).stat().st_size)
        write_manifest(tmp_path / name, m)
    with pytest.warns(UserWarning, match="left out 1 unsuccessful oracle episodes"):
        assert TrajectoryDataset(tmp_path / "oracle", seq_len=4).num_episodes == 1
    assert TrajectoryDataset(tmp_path / "dagger", seq_len=4).num_episodes == 2


def test_mirror_swaps_left_and_right_and_nothing_else(collection):
    """Under the mirror code every panorama and depth map is flipped along its width, every
    real box is x -> W - x, TURN_LEFT (2) and TURN_RIGHT (3) trade places in the action, the
    previous action and the executed one, and every other field is untouched."""
    root, _, _ = collection
    ds = TrajectoryDataset(root, seq_len=4)
    width = DIMS["W"]
    for window in range(len(ds)):
        plain, mirrored = ds[window], ds[augmented_index(window, 1)]
        assert set(plain) == set(mirrored)
        for key in plain:
            a, b = plain[key].numpy(), mirrored[key].numpy()
            if key in ("rgb", "depth"):
                np.testing.assert_array_equal(b, a[:, :, ::-1])
            elif key in ("goal_rgb", "goal_depth"):
                np.testing.assert_array_equal(b, a[:, ::-1])
            elif key.endswith("det_boxes"):
                m = plain[key.replace("boxes", "mask")].numpy().astype(bool)
                np.testing.assert_allclose(b[..., 0][m], width - a[..., 2][m])
                np.testing.assert_allclose(b[..., 2][m], width - a[..., 0][m])
                np.testing.assert_array_equal(b[..., [1, 3]], a[..., [1, 3]])
                np.testing.assert_array_equal(b[~m], a[~m])
            elif key in ("action", "prev_action", "executed"):
                swap = {2: 3, 3: 2}
                assert b.tolist() == [swap.get(int(x), int(x)) for x in a], key
            elif key in ("goal_direction", "path_direction"):  # bin j -> -j mod 12
                assert b.tolist() == [(-int(x)) % 12 if x >= 0 else int(x) for x in a], key
            else:
                np.testing.assert_array_equal(b, a, err_msg=key)
    # the box rule by hand: a 2-column box at x 1..3 of 12 columns is at 9..11 in the mirror
    boxes = np.array([[1.0, 0.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]], np.float32)
    got = mirror_boxes(boxes, np.array([1, 0]), 12)
    np.testing.assert_array_equal(got, [[9.0, 0.0, 11.0, 4.0], [0.0, 0.0, 0.0, 0.0]])


def test_direction_labels_are_the_bearings_of_the_goal_and_the_path_ahead(collection):
    """Each real step's goal_direction is round(bearing to the episode's goal relative to the
    heading / 30 degrees) mod 12; path_direction the same for the first later position of the
    episode 1 m away (the goal when there is none); padding is ignored (-100)."""
    root, names, records = collection
    ds = TrajectoryDataset(root, seq_len=4)
    checked = 0
    for window in range(len(ds)):
        item = ds[window]
        ep = int(item["episode_key"])
        steps, meta = records[(names[int(ds.episode_shard[ep])], int(ds.episode_row[ep]))]
        t0, n = int(item["step"][0]), int(item["length"])
        pos, head = steps["position"], steps["heading"]
        for i in range(4):
            if i >= n:
                assert item["goal_direction"][i] == item["path_direction"][i] == -100
                continue
            t = t0 + i
            later = [s for s in range(t + 1, len(pos)) if math.dist(pos[s], pos[t]) >= 1.0]
            for key, target in (("goal_direction", meta["goal_position"]),
                                ("path_direction", pos[later[0]] if later else
                                 meta["goal_position"])):
                rel = math.atan2(target[1] - pos[t][1], target[0] - pos[t][0]) - head[t]
                want = round(rel / (math.pi / 6)) % 12
                if math.dist(target, pos[t]) < 0.1:
                    want = -100
                assert int(item[key][i]) == want, (window, i, key)
                checked += 1
    assert checked > 20


def test_goal_roll_rolls_the_goal_and_keeps_every_label(collection):
    root, _, _ = collection
    ds = TrajectoryDataset(root, seq_len=4)
    plain, rolled = ds[2], ds[augmented_index(2, 5 << 1)]  # 5 columns
    np.testing.assert_array_equal(rolled["goal_rgb"], np.roll(plain["goal_rgb"], 5, axis=1))
    np.testing.assert_array_equal(rolled["goal_depth"], np.roll(plain["goal_depth"], 5, axis=1))
    for key in plain:
        if not key.startswith("goal_"):
            assert torch.equal(plain[key], rolled[key]), key
    # boxes by hand (100 columns): shifted, wrapped past the seam, or cut at it keeping the
    # larger part (ties to the left part)
    boxes = np.array([[60, 0, 70, 5], [90, 0, 98, 5], [80, 0, 90, 5], [2, 0, 6, 5]], np.float32)
    mask = np.array([1, 1, 1, 0])
    np.testing.assert_array_equal(roll_boxes(boxes[:1], mask[:1], 50, 100), [[10, 0, 20, 5]])
    np.testing.assert_array_equal(roll_boxes(boxes, mask, 5, 100),
                                  [[65, 0, 75, 5], [95, 0, 100, 5], [85, 0, 95, 5], [2, 0, 6, 5]])
    np.testing.assert_array_equal(roll_boxes(boxes[1:2], mask[1:2], 7, 100), [[0, 0, 5, 5]])
    np.testing.assert_array_equal(roll_boxes(boxes[2:3], mask[2:3], 15, 100), [[95, 0, 100, 5]])


def test_the_sampler_gives_each_episode_one_augmentation_per_epoch(collection):
    root, _, _ = collection
    ds = TrajectoryDataset(root, seq_len=4)
    sampler = EpisodeLaneBatchSampler(ds, 2, seed=3, augment=Augment(mirror=0.5, goal_roll=True))

    def codes() -> dict[int, set[int]]:
        out: dict[int, set[int]] = {}
        for batch in sampler:
            for i in batch:
                if i != PAD_INDEX:
                    window = i & ((1 << AUG_SHIFT) - 1)
                    out.setdefault(int(ds.window_episode[window]), set()).add(i >> AUG_SHIFT)
        return out

    first = codes()
    assert sorted(first) == list(range(6)) and all(len(c) == 1 for c in first.values())
    assert all(0 <= (c >> 1) < DIMS["W"] for (c,) in first.values())
    # rolls by whole views only: a 252-column panorama of 12 views rolls by multiples of 21
    rolls = {Augment(goal_roll=True).code(3, 0, e, 252) >> 1 for e in range(40)}
    assert rolls <= set(range(0, 252, 21)) and len(rolls) > 5
    with pytest.raises(ValueError, match="not a whole number of 12 views"):
        Augment(goal_roll=True).code(0, 0, 0, 250)
    sampler.set_epoch(1)
    assert codes() != first
    sampler.set_epoch(0)
    assert codes() == first  # a pure function of (seed, epoch, episode): resumable
    plain = EpisodeLaneBatchSampler(ds, 2, seed=3, augment=Augment())
    assert max(i for b in plain for i in b) < len(ds)  # no augmentation: plain indices
    with pytest.raises(ValueError, match=r"augment.mirror=1.5"):
        Augment(mirror=1.5)
