"""The behaviour-cloning stage ``tsgm-train``: a few CPU steps on two tiny collected episodes,
checkpoint -> reloaded agent -> a step in the env; exact resume after a stop; the NaN guard;
typed config errors; baselines and fast_dev_run; the standalone smoke run; a grouped multirun.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import tsgm.env  # noqa: F401  (registers the env)
from stages import compose_stage, run_stage
from tsgm.config import CONF_DIR
from tsgm.data.dataset import EpisodeLaneBatchSampler, TrajectoryDataset
from tsgm.models.checkpoint import load_agent
from tsgm.train.bc import NonFiniteLossError, make_tiny_data, run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """The smoke collection (2 easy episodes of house 1000), made by the stage's own helper."""
    return make_tiny_data(tmp_path_factory.mktemp("bc") / "data")


def train_cfg(out: Path, *overrides: str):
    return compose_stage("train", out, *overrides)


def history(ckpt: Path) -> list[dict]:
    return torch.load(ckpt, weights_only=True)["tsgm_bc"]["history"]


def test_smoke_training_checkpoint_reload_and_env_step(tiny_data, tmp_path):
    out = tmp_path / "run"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={tiny_data}", "trainer.max_steps=6",
                      "seed=3"), out)
    assert m["status"] == "completed" and m["steps"] == 6 and m["train_episodes"] == 2
    assert m["descriptor_fit_frames"] == 32
    first, last = m["train_first"], m["train"]
    aux = m["config"]["loss"]["aux_weight"]
    for fig in (first, last):  # the logged figures hang together
        assert fig["loss"] == pytest.approx(
            fig["loss_action"] + aux * (fig["loss_progress"] + fig["loss_goal_sensor"]))
        per, freq = fig["per_action_accuracy"], fig["action_frequency"]
        assert set(per) == {"stop", "move_forward", "turn_left", "turn_right"}
        assert fig["action_accuracy"] == pytest.approx(
            sum(per[a] * freq[a] for a in per if per[a] is not None))
        assert sum(freq.values()) == pytest.approx(1.0)
    assert first["mean_image_nodes"] > 1  # 8-step oracle windows move: more than one node
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["steps"] == 6 and saved["checkpoint"].endswith("last.ckpt")
    assert (out / "checkpoints" / "step000004.ckpt").is_file()
    assert (out / "csv" / "metrics.csv").is_file()
    # the batches are the lane sampler's, reshuffled per epoch (seed 3 swaps the 2 episodes)
    ds = TrajectoryDataset(tiny_data, seq_len=8, verify="none")
    sampler = EpisodeLaneBatchSampler(ds, 2, seed=3)
    expected = []
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        expected += [[int(ds.window_episode[i]) if i >= 0 else -1 for i in b]
                     for b in sampler.batches()]
    hist = history(out / "checkpoints" / "last.ckpt")
    assert [r["episodes"] for r in hist] == expected[:6]
    assert [r["epoch"] for r in hist] == [0, 0, 0, 0, 1, 1] and expected[0] != expected[4]

    agent = load_agent(out / "checkpoints" / "last.ckpt")
    assert bool(agent.graph_encoders.fitted)  # the fitted descriptor travels in the checkpoint
    saved = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    for k, v in agent.state_dict().items():  # every weight is the trained one
        assert torch.equal(v, saved[f"agent.{k}"]), k
    env = gym.make("tsgm/ImageGoalNav-v0", split="test_mini")
    obs, _ = env.reset(seed=0)
    action, state, o = agent.act(obs, deterministic=True)
    assert action.tolist() == o.logits[:, 0].argmax(-1).tolist()
    _, _, again = load_agent(out / "checkpoints" / "last.ckpt").act(obs, deterministic=True)
    assert torch.equal(o.logits, again.logits)  # a second load acts the same
    obs, _, term, trunc, info = env.step(int(action))
    if not (term or trunc):
        action, state, o = agent.act(obs, state)
        assert int(o.num_image_nodes[0, 0]) >= 1 and int(state.graph.step[0]) == 2
    env.close()


def test_nan_stops_keeps_last_good_checkpoint_and_resume_continues_exactly(tiny_data, tmp_path):
    """A: 10 uninterrupted steps. B: the same run hit by a NaN loss at step 7 (a crash), its
    last good checkpoint is step 6, in the middle of the second epoch (4 batches an epoch).
    C: resumed from B's checkpoint directory -> steps 7..10 are A's, to the bit (same next
    batch, carried lanes, optimiser, schedule)."""
    common = ("preset=smoke", f"data_dir={tiny_data}", "~logger", "trainer.max_steps=10",
              "checkpoint.every_n_steps=2")
    run(train_cfg(tmp_path / "a", *common), tmp_path / "a")
    with pytest.raises(NonFiniteLossError, match="non-finite loss at global step 7"):
        run(train_cfg(tmp_path / "b", *common, "debug_nan_at_step=7"), tmp_path / "b")
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert b["status"] == "non_finite_loss" and "global step 7" in b["message"]
    ckpts = sorted(p.name for p in (tmp_path / "b" / "checkpoints").glob("*.ckpt"))
    assert ckpts == ["step000002.ckpt", "step000004.ckpt", "step000006.ckpt"]  # none after
    assert b["last_good_checkpoint"].endswith("step000006.ckpt")
    good = torch.load(b["last_good_checkpoint"], weights_only=True)
    assert good["global_step"] == 6 and good["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in good["state_dict"].values()
               if v.is_floating_point())
    # the lanes' graphs were carried across windows: after 2 windows of 8 steps, 16 updates
    lanes = torch.load(tmp_path / "b" / "checkpoints" / "step000002.ckpt",
                       weights_only=True)["tsgm_bc"]["lanes"]
    assert lanes["graph"]["step"].tolist() == [16, 16]

    c = run(train_cfg(tmp_path / "c", *common, f"ckpt_path={tmp_path / 'b' / 'checkpoints'}"),
            tmp_path / "c")
    assert c["resumed_from"].endswith("step000006.ckpt") and c["steps"] == 10
    ha, hc = history(tmp_path / "a" / "checkpoints" / "last.ckpt"), \
        history(tmp_path / "c" / "checkpoints" / "last.ckpt")
    assert [r["step"] for r in hc] == list(range(10))
    assert [r["loss"] for r in hc] == [r["loss"] for r in ha]
    wa = torch.load(tmp_path / "a" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    wc = torch.load(tmp_path / "c" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert all(torch.equal(wa[k], wc[k]) for k in wa)


@pytest.mark.parametrize("overrides", [["experiment=vgm"], ["experiment=rgbd_rl"],
                                       ["experiment=smt"],
                                       ["model/policy=lstm", "model/mixer=object"]])
def test_baselines_and_fast_dev_run(tiny_data, tmp_path, overrides):
    out = tmp_path / "fdr"
    m = run(train_cfg(out, "preset=smoke", "debug=fdr", f"data_dir={tiny_data}", *overrides), out)
    assert m["status"] == "completed" and m["steps"] == 1 and m["checkpoint"] is None
    assert m["experiment"] == {"experiment=vgm": "vgm", "experiment=rgbd_rl": "rgbd_rl",
                               "experiment=smt": "smt"}.get(overrides[0], "tsgm")
    model = m["config"]["model"]
    if overrides == ["experiment=vgm"]:
        assert model["memory"]["objects"] is False and model["mixer"]["update_type"] == "none"
        assert m["train"]["mean_object_nodes"] == 0 and m["train"]["mean_image_nodes"] > 1
    elif overrides == ["experiment=rgbd_rl"]:
        assert model["memory"]["type"] == "none" and "mean_image_nodes" not in m["train"]
    elif overrides == ["experiment=smt"]:  # every observation a memory entry, no graph network
        assert model["mixer"]["L"] == 0 and model["memory"]["objects"] is False
        assert m["train"]["mean_image_nodes"] == 8  # the smoke window: 8 steps, 8 entries
    else:
        assert model["policy"]["rnn"] == "lstm" and model["mixer"]["update_type"] == "object"


def test_config_errors_name_the_key_before_anything_runs(tmp_path):
    for bad, key in (("model.mixer.LL=3", "model.mixer.LL"), ("model.mixer.L=two", "model.mixer.L"),
                     ("model.mixer.update_type=crosss", "update_type"),
                     ("data.batch_size=eight", "data.batch_size")):
        with pytest.raises(ConfigCompositionException) as err:
            train_cfg(tmp_path, "preset=smoke", bad)
        text = f"{err.value} {err.value.__cause__}"
        assert key in text, text
    with pytest.raises(FileNotFoundError, match="tsgm-collect"):
        run(train_cfg(tmp_path, "preset=smoke", f"data_dir={tmp_path / 'none'}"), tmp_path)


def test_tsgm_train_smoke_runs_standalone(smoke_train_run):
    """``tsgm-train preset=smoke`` from nothing: it collects its own two episodes (the
    session's shared smoke run, conftest.py)."""
    out = smoke_train_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed" and m["steps"] == 12 and m["experiment"] == "tsgm"
    assert (out / "data" / "manifest.json").is_file()
    assert (out / "checkpoints" / "last.ckpt").is_file()
    assert m["train"]["loss"] < m["train_first"]["loss"]  # it learns something on 2 episodes


@pytest.mark.slow  # ~19 s: a 4-job multirun
def test_multirun_sweeps_and_groups_runs(tiny_data, tmp_path):
    sweep = tmp_path / "sweep"
    res = run_stage("train", ["-m", "model/mixer=none,cross", "seed=0,1", "preset=smoke",
                              "debug=fdr", f"data_dir={tiny_data}", f"hydra.sweep.dir={sweep}"],
                    tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = [json.loads((sweep / str(i) / "metrics.json").read_text()) for i in range(4)]
    updates = [r["config"]["model"]["mixer"]["update_type"] for r in runs]
    assert sorted(updates) == ["cross", "cross", "none", "none"]
    groups = {r["run"]["group"] for r in runs}
    assert groups == {"train/model/mixer=none", "train/model/mixer=cross"}  # seeds share a group
    assert len({r["run"]["name"] for r in runs}) == 4 and all(r["run"]["multirun"] for r in runs)


@pytest.fixture(scope="module")
def two_house_data(tmp_path_factory) -> Path:
    """One easy episode in each of houses 1000 and 1001 (the smoke preset over two houses)."""
    from tsgm.data.collect import CollectConfig, run_collection

    out = tmp_path_factory.mktemp("bc2") / "data"
    preset = OmegaConf.load(Path(CONF_DIR) / "preset" / "collect" / "smoke.yaml")
    run_collection(OmegaConf.merge(OmegaConf.structured(CollectConfig), preset, {
        "out_dir": str(out), "progress": False, "houses": [1000, 1001],
        "episodes_per_house": 1}))
    return out


def test_train_fraction_trains_on_half_the_houses(two_house_data, tmp_path):
    """data.train_fraction=0.5 of two houses (no validation): round(0.5 * 2) = 1 house, its one
    episode, trained on; a fraction outside (0, 1] fails naming the field before training."""
    out = tmp_path / "half"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={two_house_data}",
                      "data.train_fraction=0.5", "trainer.max_steps=1"), out)
    assert m["train_houses"] == 1 and m["train_episodes"] == 1
    with pytest.raises(ValueError, match="train_fraction must be in \\(0, 1\\], got 0.0"):
        run(train_cfg(tmp_path / "zero", "preset=smoke", f"data_dir={two_house_data}",
                      "data.train_fraction=0", "trainer.max_steps=1"), tmp_path / "zero")


def test_validation_keeps_the_best_checkpoint(two_house_data, tmp_path):
    """data.val_fraction=0.1 holds out one of the two houses, whole (at least one house is held
    out when the fraction is > 0); validating every 2 steps, ``best.ckpt`` is the checkpoint at
    the lowest ``val/loss`` of the CSV log, named in metrics.json, and an agent the evaluator
    loads. A resume never picks it (it is not where the run stopped)."""
    import csv

    from tsgm.train.common import newest_checkpoint

    out = tmp_path / "run"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={two_house_data}",
                      "data.val_fraction=0.1", "trainer.val_check_interval=2",
                      "trainer.max_steps=6"), out)
    assert m["train_episodes"] == 1 and m["val_episodes"] == 1
    assert len(m["val_houses"]) == 1 and m["val_houses"][0] in (1000, 1001)
    with (out / "csv" / "metrics.csv").open() as f:
        val = [(float(r["val/loss"]), int(r["step"])) for r in csv.DictReader(f)
               if r.get("val/loss")]
    # inside fit at steps 2, 4, 6 (logged at 1, 3, 5), the final validate() at 6; an epoch end
    # may add one
    assert {1, 3, 5, 6} <= {step for _, step in val}
    best_loss, best_step = min(val)
    assert m["best_checkpoint"] == str(out / "checkpoints" / "best.ckpt")
    assert m["best_val_loss"] == pytest.approx(best_loss, rel=1e-5)
    best = torch.load(m["best_checkpoint"], weights_only=False)
    # Lightning logs a validation inside fit at global step - 1 (the final validate() after
    # fit, at global step 6, repeats the step-6 model's loss: the tie goes to the earlier row)
    assert best["global_step"] == best_step + 1
    assert bool(load_agent(m["best_checkpoint"]).graph_encoders.fitted)
    assert newest_checkpoint(out / "checkpoints", ".ckpt").name != "best.ckpt"
    # the blind baselines beside the validation accuracy, on the same (held-out) episode
    bl = m["val_baselines"]
    assert bl["n"] == 3 and bl["steps"] == m["val"]["samples"]
    assert 0 <= bl["ngram_accuracy"] <= 1 and 0 <= bl["majority_accuracy"] <= 1
    assert 0 < bl["inflection_steps"] < bl["steps"]
    assert m["val"]["inflection_fraction"] == pytest.approx(bl["inflection_steps"] / bl["steps"])
    smoke = run(train_cfg(tmp_path / "noval", "preset=smoke", f"data_dir={two_house_data}",
                          "trainer.max_steps=2"), tmp_path / "noval")
    assert smoke["best_checkpoint"] is None and smoke["best_val_loss"] is None
    assert smoke["val_baselines"] is None


def test_training_on_an_aggregate_of_collections(tiny_data, two_house_data, tmp_path):
    """data_dir plus extra_data_dirs: every episode of both collections is trained on (2 + 2);
    a directory that is not a collection is named with its setting."""
    out = tmp_path / "agg"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={tiny_data}",
                      f"extra_data_dirs=[{two_house_data}]", "trainer.max_steps=2"), out)
    assert m["train_episodes"] == 4 and m["data_dirs"] == [str(tiny_data), str(two_house_data)]
    with pytest.raises(FileNotFoundError, match=r"extra_data_dirs\[0\]=.*nowhere: no trajectory"):
        run(train_cfg(tmp_path / "bad", "preset=smoke", f"data_dir={tiny_data}",
                      f"extra_data_dirs=[{tmp_path / 'nowhere'}]"), tmp_path / "bad")


def test_augmented_training_runs_live_and_refuses_cached_features(tiny_data, tmp_path):
    out = tmp_path / "aug"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={tiny_data}", "data.augment.mirror=0.5",
                      "data.augment.goal_roll=true", "trainer.max_steps=3"), out)
    assert m["steps"] == 3 and m["features_dir"] is None
    with pytest.raises(ValueError, match="data.augment is on but data.cache_features=true"):
        run(train_cfg(tmp_path / "c", "preset=smoke", f"data_dir={tiny_data}",
                      "data.augment.mirror=0.5", "data.cache_features=true"), tmp_path / "c")


def test_feature_caching_phase_uses_every_core_then_restores_the_cap():
    import os

    from tsgm.train.common import all_cores

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the cpu preset's training-loop cap
    try:
        with all_cores():
            assert torch.get_num_threads() == len(os.sched_getaffinity(0))
        assert torch.get_num_threads() == 1
        with pytest.raises(KeyError), all_cores():
            raise KeyError("a failed phase restores the cap too")
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        with all_cores(1):  # data.cache_threads: a run sharing the machine takes its share
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(ValueError, match="threads=0"), all_cores(0):
            pass
    finally:
        torch.set_num_threads(before)


def test_a_bad_cache_thread_count_is_refused_at_launch_before_any_work(tiny_data, tmp_path,
                                                                       monkeypatch):
    import tsgm.train.bc as bc

    def fit_must_not_run(*args, **kwargs):
        raise AssertionError("the descriptor fit ran before data.cache_threads was checked")

    monkeypatch.setattr(bc, "fit_on_shards", fit_must_not_run)
    out = tmp_path / "t"
    with pytest.raises(ValueError, match="data.cache_threads=0"):
        run(train_cfg(out, "preset=smoke", f"data_dir={tiny_data}", "data.cache_features=true",
                      "data.cache_threads=0"), out)
    assert not list(out.rglob("*.ckpt")) and not (out / "metrics.json").exists()


def test_weighted_loss_options_train_and_report_and_bad_values_are_refused(tiny_data, tmp_path):
    common = ("preset=smoke", f"data_dir={tiny_data}", "~logger", "trainer.max_steps=3")
    m = run(train_cfg(tmp_path / "w", *common, "loss.inflection_weight=2.5",
                      "loss.stop_weight=2.0", "loss.prev_action_dropout=0.5"), tmp_path / "w")
    assert m["steps"] == 3 and np.isfinite(m["train"]["loss"])
    for key in ("inflection_accuracy", "inflection_fraction", "stop_recall"):
        assert key in m["train"], key
    assert 0 < m["train"]["inflection_fraction"] < 1
    for bad, match in (("loss.stop_weight=0", r"loss.stop_weight must be > 0"),
                       ("loss.prev_action_dropout=1.0",
                        r"loss.prev_action_dropout must be in \[0, 1\)")):
        with pytest.raises(ValueError, match=match):
            run(train_cfg(tmp_path / "bad", *common, bad), tmp_path / "bad")


def test_selection_by_success_keeps_the_best_evaluated_checkpoint(tiny_data, tmp_path):
    """selection.episodes: the agent plays 2 test_mini episodes (sampled, 12 steps) after every
    training step (a learning rate that moves the weights in 3 steps, so they play apart);
    best.ckpt is the step with the best (success, SPL, -final distance), the earliest on a tie,
    and replaying best.ckpt through tsgm-evaluate gives exactly the figures recorded for it."""
    from tsgm.eval.evaluate import EvaluateConfig, evaluate
    from tsgm.train.selection import better

    out = tmp_path / "sel"
    m = run(train_cfg(out, "preset=smoke", f"data_dir={tiny_data}", "~logger",
                      "trainer.max_steps=3", "checkpoint.every_n_steps=1", "optim.lr=0.05",
                      "selection.episodes=test_mini", "selection.every_n_steps=1",
                      "selection.max_episodes=2", "selection.max_steps=12",
                      "selection.num_envs=2", "selection.stop_thresholds=[null,0.3]"), out)
    hist = m["selection"]["history"]
    assert [h["step"] for h in hist] == [1, 2, 3] and all(h["episodes"] == 2 for h in hist)
    key = [(h["success"], h["spl"], -h["distance_to_goal"], -h["step"]) for h in hist]
    best = hist[max(range(3), key=lambda i: key[i])]  # ties: the earlier step (-step larger)
    assert m["best_step"] == best["step"]
    assert len({h["distance_to_goal"] for h in hist}) > 1  # a real choice, not a 3-way tie
    assert m["best_checkpoint"] == str(out / "checkpoints" / "best.ckpt")
    # best.ckpt holds the weights of that step's periodic checkpoint
    chosen = torch.load(m["best_checkpoint"], weights_only=False)["state_dict"]
    same = torch.load(out / "checkpoints" / f"step{best['step']:06d}.ckpt",
                      weights_only=False)["state_dict"]
    assert all(torch.equal(chosen[k], same[k]) for k in same)
    cfg = OmegaConf.structured(EvaluateConfig)
    for k, v in dict(agent="checkpoint", ckpt_path=m["best_checkpoint"], max_episodes=2,
                     max_steps=12, deterministic=False, num_envs=2, vector="sync",
                     progress=False, tuned_stop=False).items():
        OmegaConf.update(cfg, k, v)
    (tmp_path / "replay").mkdir()
    replay = evaluate(cfg, tmp_path / "replay")
    assert replay["overall"]["success"] == pytest.approx(best["success"])
    assert replay["overall"]["spl"] == pytest.approx(best["spl"])
    assert replay["overall"]["distance_to_goal"] == pytest.approx(best["distance_to_goal"])
    assert replay["stop_rule"] == "config" and replay["stop_threshold"] is None
    # the stop rule: best.ckpt's agent played with tau = 0.3 too; the better rule is stored
    rule = m["stop_rule"]
    table = {r["stop_threshold"]: r for r in rule["table"]}
    assert set(table) == {None, 0.3} and table[None]["success"] == best["success"]
    want = 0.3 if better(table[0.3], table[None]) else None
    assert rule["stop_threshold"] == want
    assert torch.load(m["best_checkpoint"], weights_only=True)["tsgm_stop_rule"][
        "stop_threshold"] == want
    OmegaConf.update(cfg, "tuned_stop", True)  # tsgm-evaluate's default: the stored rule
    (tmp_path / "tuned").mkdir()
    tuned = evaluate(cfg, tmp_path / "tuned")
    assert tuned["stop_rule"] == "tuned" and tuned["stop_threshold"] == want
    assert tuned["overall"]["distance_to_goal"] == pytest.approx(
        table[want]["distance_to_goal"])


def test_goal_directed_options_train_and_report_and_mismatches_are_refused(tiny_data, tmp_path):
    common = ("preset=smoke", f"data_dir={tiny_data}", "~logger", "trainer.max_steps=3")
    recipe = ("model.policy.aux_from=recurrent", "model.policy.feed_aux=true",
              "model.policy.direction_bins=12", "loss.direction_weight=1.0", "model.node_age=true",
              "model.goal_objects=true", "model.fusion=early")
    m = run(train_cfg(tmp_path / "g", *common, *recipe), tmp_path / "g")
    tr = m["train"]
    assert m["steps"] == 3 and np.isfinite(tr["loss"])
    for key in ("loss_goal_direction", "loss_path_direction", "loss_distance"):
        assert np.isfinite(tr[key]), key
    for key in ("goal_direction", "path_direction"):  # the majority bin printed beside it
        assert 0 <= tr[f"{key}_accuracy"] <= 1 and 0 < tr[f"{key}_majority"] <= 1
    agent = load_agent(m["checkpoint"])  # the options travel in the checkpoint
    assert agent.policy.direction_bins == 12 and agent.node_age is not None
    assert agent.goal_objects and agent.fusion == "early"
    for bad in (("model.policy.direction_bins=12",), ("loss.direction_weight=1.0",)):
        with pytest.raises(ValueError, match="loss.direction_weight"):
            run(train_cfg(tmp_path / "bad", *common, *bad), tmp_path / "bad")
    with pytest.raises(ConfigCompositionException):
        train_cfg(tmp_path / "bad2", *common, "model.policy.aux_from=hiden")
