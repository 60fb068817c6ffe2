"""tsgm-collect on two tiny oracle episodes: manifest, replay of the stored actions in a fresh env,
labels, reruns that skip or repair shards, leftovers of a killed run, corruption, the Dataset
over real shards, and the standalone ``tsgm-collect preset=smoke``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from tsgm.config import CONF_DIR
from tsgm.data.collect import (
    data_config,
    episode_difficulty,
    episode_seed,
    make_env,
    make_plan,
    run_collection,
)
from tsgm.data.dataset import TrajectoryDataset
from tsgm.data.shards import (
    ManifestError,
    ShardError,
    ShardReader,
    open_shards,
    read_manifest,
    sha256_file,
)
from tsgm.data.shards import tmp_path as shard_tmp
from tsgm.sim.actions import Action


def smoke_cfg(out_dir: Path, *overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("collect", overrides=["preset=smoke", f"out_dir={out_dir}",
                                             "progress=false", *overrides])


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke preset collected once: 2 easy episodes of house 1000, one shard each."""
    out = tmp_path_factory.mktemp("collect") / "smoke"
    cfg = smoke_cfg(out)
    metrics = run_collection(cfg)
    return out, cfg, metrics


def copy_of(smoke, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(smoke[0], out)
    return out


def test_plan_seeds_and_difficulty_mix_are_reproducible():
    cfg = smoke_cfg(
        Path("/nonexistent"),
        "houses=null",
        "num_houses=3",
        "episodes_per_house=200",
        "episodes_per_shard=50",
        "difficulty_mix=[easy,medium,hard]",
    )
    data = data_config(cfg)
    plan = make_plan(data)
    assert [t.name for t in plan[:5]] == [
        "shard-h1000-e0000.h5",
        "shard-h1000-e0050.h5",
        "shard-h1000-e0100.h5",
        "shard-h1000-e0150.h5",
        "shard-h1001-e0000.h5",
    ]
    assert sum(t.episodes for t in plan) == 600
    assert episode_seed(0, 1000, 5) == episode_seed(0, 1000, 5) != episode_seed(0, 1000, 6)
    assert episode_seed(0, 1000, 5) != episode_seed(1, 1000, 5) != episode_seed(0, 1001, 5)
    mix = data["difficulty_mix"]
    counts = {d: 0 for d in mix}
    for h in range(1000, 1072):  # the paper's 72 x 200: exact thirds overall
        for i in range(200):
            counts[episode_difficulty(mix, h, i)] += 1
    assert counts == {"easy": 4800, "medium": 4800, "hard": 4800}
    with pytest.raises(ValueError, match="difficulty_mix"):
        data_config(smoke_cfg(Path("/x"), "difficulty_mix=[easy,extreme]"))


def test_manifest_and_metrics(smoke):
    out, _, metrics = smoke
    m = read_manifest(out)
    assert m.complete and len(m.shards) == 2 and m.name == "smoke"
    assert m.config["houses"] == [1000] and m.config["episodes_per_house"] == 2
    for name, info in m.shards.items():
        assert info.episodes == 1 and info.successes == 1 and info.steps > 5
        assert info.sha256 == sha256_file(out / name)
        assert info.bytes == (out / name).stat().st_size
    assert metrics["episodes"] == 2 and metrics["shards_written"] == 2
    assert metrics["steps"] == sum(s.steps for s in m.shards.values())
    # the rates are the counts over the one wall-clock time the run reports
    elapsed = metrics["elapsed_s"]
    assert elapsed > 0
    assert metrics["steps_per_second"] == pytest.approx(metrics["steps"] / elapsed)
    assert metrics["episodes_per_minute"] == pytest.approx(60 * metrics["episodes"] / elapsed)
    # one in-process worker: its busy time is part of the wall-clock time, so its rate is higher
    assert metrics["workers"] == 1
    assert metrics["steps_per_second_per_worker"] >= metrics["steps_per_second"]
    assert metrics["mean_episode_steps"] == metrics["steps"] / 2
    assert metrics["oracle_success"] == 1.0 and metrics["collection_complete"]
    assert not list(out.glob("*.tmp"))


def test_stored_actions_are_the_oracles_and_replay_to_the_stored_poses(smoke):
    out, cfg, _ = smoke
    _, readers, _ = open_shards(out)
    for reader in readers:
        e = reader.episodes
        n = int(e["length"][0])
        steps = reader.read_steps(
            0,
            0,
            n,
            ["action", "position", "heading", "rgb", "progress", "goal_sensor", "distance_to_goal"],
        )
        difficulty = ("easy", "medium", "hard")[int(e["difficulty"][0])]
        assert int(e["reset_seed"][0]) == episode_seed(0, 1000, int(e["episode_index"][0]))
        env = make_env(dict(cfg.env), int(e["house_seed"][0]))
        try:
            obs, info = env.reset(seed=int(e["reset_seed"][0]), options={"difficulty": difficulty})
            u = env.unwrapped
            assert u.episode.start_position == tuple(e["start_position"][0])
            np.testing.assert_array_equal(obs["rgb"], steps["rgb"][0])
            np.testing.assert_array_equal(
                obs["goal_rgb"], reader.read_goal(0, ["goal_rgb"])["goal_rgb"]
            )
            for t in range(n):
                np.testing.assert_allclose(info["agent_position"], steps["position"][t], atol=1e-5)
                assert info["agent_heading"] == pytest.approx(steps["heading"][t], abs=1e-5)
                np.testing.assert_array_equal(obs["rgb"], steps["rgb"][t])  # no reused buffers
                assert u.oracle_action() == steps["action"][t]  # (obs_t, a_t): a_t from obs_t
                obs, _, term, trunc, info = env.step(int(steps["action"][t]))
                assert term == (t == n - 1) and not trunc
            assert info["success"] and bool(e["success"][0])
        finally:
            env.close()
        # labels: p* = clip(1 - d/d0), 0 at the start; s* = d < 1 m, true at the final STOP
        assert steps["action"][-1] == Action.STOP and (steps["action"][:-1] != Action.STOP).all()
        assert steps["progress"][0] == 0.0
        d = steps["distance_to_goal"]
        np.testing.assert_allclose(steps["progress"], np.clip(1 - d / d[0], 0, 1), atol=1e-6)
        np.testing.assert_array_equal(steps["goal_sensor"], d < 1.0)
        assert steps["goal_sensor"][-1] == 1 and steps["goal_sensor"][0] == 0
        assert d[0] == pytest.approx(float(e["geodesic_distance"][0]), abs=2e-3)


def test_rerun_skips_completed_shards(smoke, tmp_path):
    out = copy_of(smoke, tmp_path)
    before = {p.name: (p.stat().st_mtime_ns, sha256_file(p)) for p in out.glob("*.h5")}
    metrics = run_collection(smoke_cfg(out))
    assert metrics["shards_written"] == 0 and metrics["shards_skipped"] == 2
    assert metrics["steps"] == 0 and metrics["collection_complete"]
    after = {p.name: (p.stat().st_mtime_ns, sha256_file(p)) for p in out.glob("*.h5")}
    assert after == before


def test_killed_run_leftover_is_ignored_then_replaced(smoke, tmp_path):
    out = copy_of(smoke, tmp_path)
    m = read_manifest(out)
    name = m.plan[1]
    original = m.shards[name].sha256
    # a run killed while writing shard 2: only its temporary file, no manifest entry
    (out / name).rename(shard_tmp(out / name))
    data = m.to_json()
    del data["shards"][name]
    (out / "manifest.json").write_text(json.dumps(data))
    with pytest.warns(UserWarning, match="incomplete"):
        ds = TrajectoryDataset(out, seq_len=8)
    assert ds.num_episodes == 1 and len(ds.readers) == 1  # the .tmp file is never read
    metrics = run_collection(smoke_cfg(out))
    assert metrics["shards_written"] == 1 and metrics["temporary_files_removed"] == 1
    assert not shard_tmp(out / name).exists()
    assert sha256_file(out / name) == original  # deterministic: the very same bytes
    assert read_manifest(out).complete


def test_corrupted_shard_is_named_and_recollected(smoke, tmp_path):
    out = copy_of(smoke, tmp_path)
    m = read_manifest(out)
    bad, good = out / m.plan[0], m.plan[1]
    raw = bytearray(bad.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with pytest.raises(ShardError, match=bad.name) as e:
        TrajectoryDataset(out, seq_len=8)
    assert "sha256" in str(e.value) and good not in str(e.value).split("\n")[0]
    with pytest.warns(UserWarning, match=bad.name):
        ds = TrajectoryDataset(out, seq_len=8, on_error="skip")
    assert [r.path.name for r in ds.readers] == [good]
    # truncation: named by the size check, and unreadable as HDF5 without it
    bad.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(ShardError, match=rf"{bad.name}.*truncated"):
        open_shards(out, verify="size")
    with pytest.raises(ShardError, match=rf"{bad.name}.*unreadable HDF5"):
        ShardReader(bad)
    metrics = run_collection(smoke_cfg(out, "verify=size"))
    assert metrics["shards_recollected"] == [bad.name] and metrics["shards_written"] == 1
    assert sha256_file(bad) == m.shards[bad.name].sha256
    open_shards(out, verify="sha256")


def test_config_change_on_the_same_directory_is_refused(smoke, tmp_path):
    out = copy_of(smoke, tmp_path)
    with pytest.raises(ManifestError, match="seed"):
        run_collection(smoke_cfg(out, "seed=1"))


def test_dataset_over_real_shards(smoke):
    out, _, _ = smoke
    ds = TrajectoryDataset(out, seq_len=8)
    assert ds.num_episodes == 2
    item = ds[0]
    assert item["rgb"].shape == (8, 64, 252, 3) and item["depth"].shape == (8, 64, 252)
    assert item["det_boxes"].shape == (8, 32, 4) and item["goal_rgb"].shape == (64, 252, 3)
    assert item["progress"][0] == 0 and item["prev_action"][0] == -1 and item["mask"].all()
    last = ds[ds.episode_windows(0)[-1]]
    n = int(last["length"])
    assert last["action"][n - 1] == Action.STOP and last["goal_sensor"][n - 1] == 1.0
    assert bool(last["continues"]) == (len(ds.episode_windows(0)) > 1)
    assert item["depth"].max() <= 40.0 and item["depth"][item["depth"] > 0].min() > 0.05


def test_collect_smoke_standalone(tmp_path):
    """``tsgm-collect preset=smoke`` from a bare directory: default out_dir, metrics.json."""
    exe = Path(sys.executable).with_name("tsgm-collect")
    cmd = (
        [str(exe)]
        if exe.exists()
        else [
            sys.executable,
            "-c",
            "import sys; from tsgm.cli import collect; sys.argv[0] = 'tsgm-collect'; collect()",
        ]
    )
    run = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run(
        [*cmd, "preset=smoke", f"hydra.run.dir={run}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    out = tmp_path / "data" / "trajectories" / "smoke"
    assert metrics["out_dir"] == str(out) and metrics["episodes"] == 2
    assert metrics["steps_per_second"] > 0 and "steps/s" in res.stdout
    assert read_manifest(out).complete
    # a typo fails before anything runs, naming the key
    bad = subprocess.run(
        [*cmd, "preset=smoke", "episodes_per_hous=3", f"hydra.run.dir={run}2"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "episodes_per_hous" in bad.stderr


def test_presets_compose():
    def cfg(preset: str):
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return compose("collect", overrides=[f"preset={preset}"])

    def difficulty_counts(preset) -> dict[str, int]:
        counts: dict[str, int] = {}
        for t in make_plan(data_config(preset)):
            for i in range(t.episode_start, t.episode_start + t.episodes):
                d = episode_difficulty(preset.difficulty_mix, t.house_seed, i)
                counts[d] = counts.get(d, 0) + 1
        return counts

    cpu, demo = cfg("cpu"), cfg("demo")
    assert (cpu.name, cpu.episodes_per_house) == ("small", 13)
    assert cpu.out_dir == "data/trajectories/small"
    # every collection preset draws from all 72 training houses (72 x 13 / 3 = 312 each)
    assert data_config(cpu)["houses"] == data_config(demo)["houses"] == list(range(1000, 1072))
    assert difficulty_counts(cpu) == {"easy": 312, "medium": 312, "hard": 312}
    assert difficulty_counts(demo) == {"easy": 48, "medium": 48, "hard": 48}
    for paper in (cfg("gpu"), cfg("none")):  # the defaults are the paper's scale
        data = data_config(paper)
        assert len(data["houses"]) == 72 and data["episodes_per_house"] == 200
        assert sum(t.episodes for t in make_plan(data)) == 14_400 and paper.name == "paper"


@pytest.mark.slow
def test_two_spawned_workers_write_the_same_bytes(smoke, tmp_path):
    out = tmp_path / "two"
    metrics = run_collection(smoke_cfg(out, "workers=2"))
    assert metrics["workers"] == 2 and metrics["shards_written"] == 2
    ref = read_manifest(smoke[0])
    assert {n: s.sha256 for n, s in read_manifest(out).shards.items()} == {
        n: s.sha256 for n, s in ref.shards.items()
    }
