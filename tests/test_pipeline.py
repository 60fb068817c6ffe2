"""``tsgm-pipeline``: how each step's arguments come from the steps before it (encoder
checkpoints, thresholds and checkpoints read from stub ``metrics.json`` files, no stage run);
bad settings named before anything runs; and (slow) the whole job at the smoke scale
(collect -> BC -> PPO -> evaluate with the bounds -> report), resumed without redoing steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stages import compose_stage, run_stage
from tsgm.pipeline import (
    dagger_steps,
    data_and_encoder_steps,
    eval_steps,
    export_checkpoint_encoders,
    finetune_steps,
    train_steps,
)


def _stub(root: Path, step: str, **metrics) -> None:
    (root / step).mkdir(parents=True, exist_ok=True)
    (root / step / "metrics.json").write_text(json.dumps(metrics))


def _args(steps) -> dict[str, list[str]]:
    return {s.name: s.args for s in steps}


@pytest.fixture
def demo_root(tmp_path):
    """A demo-preset pipeline root whose collection and pretraining steps "ran": their
    metrics.json carry tau_i 0.61234 and tau_o 0.7; BC and PPO steps have last and best."""
    root = tmp_path / "pipe"
    _stub(root, "pretrain_image", tau_i=0.61234)
    _stub(root, "pretrain_object", tau_o=0.7)
    for step in ("train_tsgm", "train_vgm", "train_rgbd_rl", "finetune_tsgm"):
        _stub(root, step, checkpoint=f"/ck/{step}/last", best_checkpoint=f"/ck/{step}/best")
    return root


def test_default_wiring_pretrained_encoders_and_measured_thresholds(demo_root):
    cfg = compose_stage("pipeline", demo_root, "preset=demo")
    assert (cfg.encoders, cfg.thresholds, cfg.checkpoint) == ("pretrained", "measured", "last")
    first = data_and_encoder_steps(cfg, demo_root)
    assert [s.name for s in first] == ["collect", "pretrain_object", "pretrain_image"]
    assert all(s.args[0] == "preset=demo" for s in first)
    # one shared backbone: the image stage trains its branch on the object stage's trunk
    obj, img = _args(first[1:])["pretrain_object"], _args(first[1:])["pretrain_image"]
    assert "model.arch=shared" in obj
    assert f"backbone_checkpoint={demo_root / 'pretrain_object' / 'object_encoder.pt'}" in img
    sep = _args(data_and_encoder_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                                     "backbone=separate"), demo_root)[1:])
    assert "model.arch=object" in sep["pretrain_object"]
    assert not any(a.startswith("backbone_checkpoint") for a in sep["pretrain_image"])
    with pytest.raises(ValueError, match="backbone='both'"):
        data_and_encoder_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                             "backbone=both"), demo_root)
    train = _args(train_steps(cfg, demo_root))
    assert list(train) == ["train_tsgm", "train_vgm", "train_rgbd_rl"]
    assert train["train_vgm"] == [
        "preset=demo", "experiment=vgm", f"data_dir={demo_root / 'data'}", "seed=0",
        f"model.memory.image_checkpoint={demo_root / 'pretrain_image' / 'image_encoder.pt'}",
        f"model.memory.object_checkpoint={demo_root / 'pretrain_object' / 'object_encoder.pt'}",
        "model.memory.image_threshold=0.6123", "model.memory.object_threshold=0.7000"]
    assert _args(finetune_steps(cfg, demo_root))["finetune_tsgm"][1] == \
        "bc_checkpoint=/ck/train_tsgm/last"
    evals = _args(eval_steps(cfg, demo_root))
    assert list(evals) == ["eval_oracle", "eval_random", "eval_blind", "eval_tsgm_bc",
                           "eval_vgm_bc", "eval_rgbd_rl_bc", "eval_tsgm_ppo", "eval_released_tsgm",
                           "eval_released_tsgm_ppo"]
    assert "ckpt_path=/ck/finetune_tsgm/last" in evals["eval_tsgm_ppo"]
    assert "ckpt_path=/ck/train_vgm/last" in evals["eval_vgm_bc"]
    assert f"episodes={demo_root / 'eval_episodes.json'}" in evals["eval_oracle"]
    assert not any(a.startswith("ckpt_path") for a in evals["eval_random"])
    # the blind bound moves like this run's oracle data, on the same episodes
    assert evals["eval_blind"][:2] == ["agent=blind", f"blind_data={demo_root / 'data'}"]
    assert evals["eval_blind"][2:] == evals["eval_random"][1:]
    unbounded = _args(eval_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                               "bounds=false"), demo_root))
    assert list(unbounded) == list(evals)[3:]  # only the three bounds go


def test_best_checkpoints_paper_thresholds_and_descriptors(demo_root):
    cfg = compose_stage("pipeline", demo_root, "preset=demo", "checkpoint=best",
                        "thresholds=paper")
    train = _args(train_steps(cfg, demo_root))["train_tsgm"]
    assert not any("threshold" in a for a in train)  # the model config's 0.75 / 0.8
    assert any(a.startswith("model.memory.image_checkpoint=") for a in train)
    assert _args(finetune_steps(cfg, demo_root))["finetune_tsgm"][1] == \
        "bc_checkpoint=/ck/train_tsgm/best"
    assert "ckpt_path=/ck/finetune_tsgm/best" in _args(eval_steps(cfg, demo_root))["eval_tsgm_ppo"]
    cfg = compose_stage("pipeline", demo_root, "preset=demo", "encoders=descriptors")
    assert [s.name for s in data_and_encoder_steps(cfg, demo_root)] == ["collect"]
    assert not any("model.memory" in a for a in _args(train_steps(cfg, demo_root))["train_tsgm"])


def test_encoders_from_a_checkpoint_skip_pretraining_and_reuse_its_thresholds(demo_root):
    """encoders=checkpoint: no pretraining steps; every agent trains on the exported shared
    file (object half null: the same backbone) with the tau the export recorded."""
    cfg = compose_stage("pipeline", demo_root, "preset=demo", "encoders=checkpoint")
    assert [s.name for s in data_and_encoder_steps(cfg, demo_root)] == ["collect"]
    _stub(demo_root, "encoders", tau_i=0.6335, tau_o=0.6417, source="x.ckpt")
    train = _args(train_steps(cfg, demo_root))["train_vgm"]
    assert train[-4:] == [
        f"model.memory.image_checkpoint={demo_root / 'encoders' / 'image_encoder.pt'}",
        "model.memory.object_checkpoint=null",
        "model.memory.image_threshold=0.6335", "model.memory.object_threshold=0.6417"]
    paper = compose_stage("pipeline", demo_root, "preset=demo", "encoders=checkpoint",
                          "thresholds=paper")
    assert not any("threshold" in a for a in _args(train_steps(paper, demo_root))["train_tsgm"])
    missing = compose_stage("pipeline", demo_root, "preset=demo", "encoders=checkpoint",
                            f"encoders_checkpoint={demo_root / 'nope.ckpt'}")
    with pytest.raises(FileNotFoundError, match="encoders_checkpoint=.*nope.ckpt"):
        export_checkpoint_encoders(missing, demo_root / "fresh")


def test_extra_overrides_reach_their_step_kind_and_a_misspelt_kind_fails(demo_root):
    """Every step kind's ``extra`` list exists empty, so one is set without ``+``; a kind the
    pipeline has no steps of is refused naming it."""
    cfg = compose_stage("pipeline", demo_root, "preset=demo",
                        'extra.collect=["episodes_per_house=52"]')
    assert data_and_encoder_steps(cfg, demo_root)[0].args[-1] == "episodes_per_house=52"
    assert _args(train_steps(cfg, demo_root))["train_tsgm"][-1] != "episodes_per_house=52"
    with pytest.raises(Exception, match="colect"):
        compose_stage("pipeline", demo_root, "preset=demo", 'extra.colect=["a=1"]')


def test_the_released_agent_exports_its_encoders_and_thresholds(demo_root):
    """The released tsgm.ckpt was trained with tau_i 0.6335 / tau_o 0.6417 (its manifest's
    command): the export writes both beside a loadable shared encoder, once."""
    from tsgm.models.encoders import load_encoder
    from tsgm.release import RELEASE_DIR

    cfg = compose_stage("pipeline", demo_root, "preset=demo", "encoders=checkpoint",
                        f"encoders_checkpoint={RELEASE_DIR / 'tsgm.ckpt'}")
    root = demo_root / "fresh"
    export_checkpoint_encoders(cfg, root)
    m = json.loads((root / "encoders" / "metrics.json").read_text())
    assert (m["tau_i"], m["tau_o"]) == pytest.approx((0.6335, 0.6417), abs=1e-6)
    assert load_encoder(root / "encoders" / "image_encoder.pt").kind == "shared"
    stamp = (root / "encoders" / "image_encoder.pt").stat().st_mtime_ns
    export_checkpoint_encoders(cfg, root)  # done: skipped, as a finished step
    assert (root / "encoders" / "image_encoder.pt").stat().st_mtime_ns == stamp


def test_dagger_rounds_roll_out_the_previous_round_and_train_on_the_aggregate(demo_root):
    """il_rounds=2, il_beta=0.5: round r rolls out round r-1's checkpoint with beta 0.5^r and
    trains on the oracle data plus rounds 1..r; PPO and evaluation take round 2's."""
    cfg = compose_stage("pipeline", demo_root, "preset=demo", "agents=[tsgm]", "il_rounds=2")
    r1 = _args(dagger_steps(cfg, demo_root, 1))
    assert list(r1) == ["collect_tsgm_r1", "train_tsgm_r1"]
    assert r1["collect_tsgm_r1"][:8] == [
        "preset=demo", f"out_dir={demo_root / 'data_tsgm_r1'}", "name=data_tsgm_r1",
        "rollout.policy=dagger", "rollout.checkpoint=/ck/train_tsgm/last", "rollout.beta=0.5",
        "rollout.round=1", "env.max_steps=200"]
    assert f"extra_data_dirs=['{demo_root / 'data_tsgm_r1'}']" in r1["train_tsgm_r1"]
    assert f"data_dir={demo_root / 'data'}" in r1["train_tsgm_r1"]
    _stub(demo_root, "train_tsgm_r1", checkpoint="/ck/r1/last")
    r2 = _args(dagger_steps(cfg, demo_root, 2))
    assert "rollout.checkpoint=/ck/r1/last" in r2["collect_tsgm_r2"]
    assert "rollout.beta=0.25" in r2["collect_tsgm_r2"]
    assert (f"extra_data_dirs=['{demo_root / 'data_tsgm_r1'}','{demo_root / 'data_tsgm_r2'}']"
            in r2["train_tsgm_r2"])
    with pytest.raises(FileNotFoundError, match="train_tsgm_r2/metrics.json does not exist"):
        finetune_steps(cfg, demo_root)
    _stub(demo_root, "train_tsgm_r2", checkpoint="/ck/r2/last")
    assert _args(finetune_steps(cfg, demo_root))["finetune_tsgm"][1] == "bc_checkpoint=/ck/r2/last"
    assert "ckpt_path=/ck/r2/last" in _args(eval_steps(cfg, demo_root))["eval_tsgm_bc"]
    bad = compose_stage("pipeline", demo_root, "preset=demo", "il_beta=1.5")
    with pytest.raises(ValueError, match="il_beta=1.5"):
        data_and_encoder_steps(bad, demo_root)


def test_wiring_errors_name_the_file_and_key(demo_root):
    cfg = compose_stage("pipeline", demo_root, "preset=demo", "checkpoint=best")
    _stub(demo_root, "train_vgm", checkpoint="/ck/train_vgm/last", best_checkpoint=None)
    with pytest.raises(ValueError, match=r"checkpoint=best: .*train_vgm/metrics.json records no "
                                         r"best_checkpoint \(BC keeps"):
        eval_steps(cfg, demo_root)
    _stub(demo_root, "pretrain_object", nmi=0.5)
    with pytest.raises(ValueError, match=r"pretrain_object/metrics.json has no tau_o"):
        train_steps(cfg, demo_root)
    (demo_root / "pretrain_object" / "metrics.json").write_text("{torn")
    with pytest.raises(ValueError, match=r"pretrain_object/metrics.json is not valid JSON"):
        train_steps(cfg, demo_root)
    with pytest.raises(FileNotFoundError, match=r"train_smt/metrics.json does not exist"):
        finetune_steps(compose_stage("pipeline", demo_root, "preset=demo", "finetune=[smt]"),
                       demo_root)
    bad = compose_stage("pipeline", demo_root, "preset=demo", "checkpoint=newest")
    with pytest.raises(ValueError, match="checkpoint='newest': choose 'last' or 'best'"):
        data_and_encoder_steps(bad, demo_root)


@pytest.mark.slow
def test_smoke_pipeline_runs_reports_and_resumes(tmp_path):
    out = tmp_path / "pipe"
    res = run_stage("pipeline", ["preset=smoke", f"hydra.run.dir={out}"], tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    record = json.loads((out / "pipeline.json").read_text())
    assert record["status"] == "completed"
    steps = [s["step"] for s in record["steps"]]
    assert steps == ["collect", "train_tsgm", "collect_tsgm_r1", "train_tsgm_r1",
                     "finetune_tsgm", "eval_oracle", "eval_random", "eval_blind",
                     "eval_tsgm_bc", "eval_tsgm_ppo", "report"]
    report = (out / "report" / "report.md").read_text()
    oracle = next(line for line in report.splitlines() if line.startswith("| eval_oracle |"))
    assert oracle.split("|")[-3].strip() == "100.0"  # the upper bound: overall success
    assert "## PPO fine-tuning: `finetune_tsgm`" in report
    # the DAgger round rolled out the first BC run and trained on both collections; PPO
    # started from that round's checkpoint
    r1 = json.loads((out / "collect_tsgm_r1" / "metrics.json").read_text())
    assert r1["rollout"]["checkpoint"] == str(out / "train_tsgm" / "checkpoints" / "last.ckpt")
    assert r1["rollout"]["round"] == 1 and r1["rollout"]["beta"] == 0.5
    bc1 = json.loads((out / "train_tsgm_r1" / "metrics.json").read_text())
    assert bc1["data_dirs"] == [str(out / "data"), str(out / "data_tsgm_r1")]
    ft = json.loads((out / "finetune_tsgm" / "metrics.json").read_text())
    assert ft["source"] == str(out / "train_tsgm_r1" / "checkpoints" / "last.ckpt")
    # a rerun of the same directory skips every finished step
    res = run_stage("pipeline", ["preset=smoke", f"hydra.run.dir={out}"], tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    again = json.loads((out / "pipeline.json").read_text())["steps"]
    assert all(s["status"] == "skipped (done)" for s in again[:-1])


def test_bad_pipeline_settings_fail_naming_them(tmp_path):
    res = run_stage("pipeline", ["preset=smoke", "finetune=[vgm]",
                                 f"hydra.run.dir={tmp_path / 'p'}"], tmp_path)
    assert res.returncode != 0 and "finetune=['vgm']: ['vgm'] not among agents" in res.stderr
    res = run_stage("pipeline", ["preset=smoke", "encoders=learned",
                                 f"hydra.run.dir={tmp_path / 'q'}"], tmp_path)
    assert res.returncode != 0 and "encoders='learned'" in res.stderr


def test_reproduce_selects_by_success_and_plays_the_best_checkpoints(demo_root, tmp_path):
    """make reproduce: BC keeps the best navigator on val_mini (its args compose in tsgm-train,
    every key valid) and PPO and evaluation take best.ckpt."""
    cfg = compose_stage("pipeline", demo_root, "preset=reproduce")
    assert cfg.checkpoint == "best"
    train = _args(train_steps(cfg, demo_root))["train_tsgm"]
    assert "selection.episodes=val_mini" in train and "selection.every_n_steps=400" in train
    import tsgm.train.schema  # noqa: F401  (registers the train schema)

    composed = compose_stage("train", tmp_path, *train)
    assert composed.selection.episodes == "val_mini" and composed.optim.fit_to_time
    assert _args(finetune_steps(cfg, demo_root))["finetune_tsgm"][1] == \
        "bc_checkpoint=/ck/train_tsgm/best"


def test_budgets_train_each_agent_per_budget_and_tabulate_success_by_budget(demo_root,
                                                                              tmp_path):
    """budgets=[...] (the scaling curve): one BC per budget with the cap written as
    trainer.max_time after the preset's extras, evaluated each, PPO from the largest;
    scaling_table joins each training run with its evaluation."""
    from tsgm.pipeline import scaling_table

    cfg = compose_stage("pipeline", demo_root, "preset=demo", "agents=[tsgm]",
                        "budgets=[15,7.5]")
    train = _args(train_steps(cfg, demo_root))
    assert list(train) == ["train_tsgm_7p5min", "train_tsgm_15min"]  # ascending
    assert train["train_tsgm_7p5min"][-1] == "trainer.max_time=00:00:07:30"
    assert train["train_tsgm_15min"][-1] == "trainer.max_time=00:00:15:00"
    import tsgm.train.schema  # noqa: F401  (registers the train schema)

    assert compose_stage("train", tmp_path, *train["train_tsgm_7p5min"]).trainer.max_time == \
        "00:00:07:30"  # the budget wins over the preset's own cap
    for b, steps in (("7p5min", 300), ("15min", 610)):
        _stub(demo_root, f"train_tsgm_{b}", checkpoint=f"/ck/{b}/last", steps=steps,
              train_seconds=60.0 * steps)
    assert _args(finetune_steps(cfg, demo_root))["finetune_tsgm"][1] == \
        "bc_checkpoint=/ck/15min/last"
    evals = _args(eval_steps(cfg, demo_root))
    assert "ckpt_path=/ck/7p5min/last" in evals["eval_tsgm_bc_7p5min"]
    assert "ckpt_path=/ck/15min/last" in evals["eval_tsgm_bc_15min"]
    _stub(demo_root, "eval_tsgm_bc_7p5min", episodes=30, overall={"success": 0.1, "spl": 0.08},
          easy={"success": 0.3, "spl": 0.24}, medium={"success": 0.0, "spl": 0.0},
          hard={"success": 0.0, "spl": 0.0})
    _stub(demo_root, "eval_tsgm_bc_15min", episodes=30, overall={"success": 0.2, "spl": 0.15})
    rows = scaling_table(cfg, demo_root)
    assert [(r["budget_minutes"], r["steps"], r["success_overall"], r["success_easy"])
            for r in rows] == [(7.5, 300, 0.1, 0.3), (15.0, 610, 0.2, None)]
    with pytest.raises(ValueError, match=r"budgets=\[0(\.0)?\]: give positive minutes"):
        data_and_encoder_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                             "budgets=[0]"), demo_root)
    with pytest.raises(ValueError, match="il_rounds=1"):
        data_and_encoder_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                             "budgets=[15]", "il_rounds=1"), demo_root)


def test_the_scaling_preset_trains_tsgm_at_four_budgets_and_evaluates_on_val(demo_root):
    cfg = compose_stage("pipeline", demo_root, "preset=scaling")
    assert list(cfg.budgets) == [15, 30, 60, 120] and list(cfg.agents) == ["tsgm"]
    assert cfg.eval_episodes == "val" and cfg.eval_per_difficulty is None
    assert list(cfg.finetune) == [] and cfg.stage_preset == "cpu"
    names = [s.name for s in train_steps(cfg, demo_root)]
    assert names == ["train_tsgm_15min", "train_tsgm_30min", "train_tsgm_60min",
                     "train_tsgm_120min"]
    # the time cap, not the preset's 2,000 steps, ends every run
    assert all("trainer.max_steps=1000000" in s.args for s in train_steps(cfg, demo_root))


def test_the_gpu_pipeline_evaluates_its_agents_on_the_gpu(demo_root):
    """The gpu preset's evaluations pass device=auto (CUDA when visible), the default the
    CPU; tsgm-evaluate has a gpu preset of its own that does the same."""
    for step in ("train_smt", "finetune_vgm", "finetune_rgbd_rl", "finetune_smt"):
        _stub(demo_root, step, checkpoint=f"/ck/{step}/last", best_checkpoint=f"/ck/{step}/best")
    evals = _args(eval_steps(compose_stage("pipeline", demo_root, "preset=gpu"), demo_root))
    assert len(evals) == 3 + 4 + 4  # the bounds, four agents after BC and after PPO
    assert all("device=auto" in args for args in evals.values())
    evals = _args(eval_steps(compose_stage("pipeline", demo_root), demo_root))
    assert all("device=cpu" in args for args in evals.values())
    import tsgm.eval.evaluate  # noqa: F401  (registers evaluate_schema)

    cfg = compose_stage("evaluate", demo_root, "preset=gpu")
    assert cfg.device == "auto" and cfg.num_envs == 16


def test_released_agents_play_the_trained_agents_episodes_and_a_misspelt_one_fails(demo_root):
    """The demo plays the released TSGM agents beside the ones it trains: same episodes, same
    evaluation arguments, the files of data/checkpoints/; a name that is neither released nor a
    file fails before any step runs, naming it and the released names."""
    released = Path(__file__).resolve().parents[1] / "data" / "checkpoints"
    cfg = compose_stage("pipeline", demo_root, "preset=demo")
    evals = _args(eval_steps(cfg, demo_root))
    assert list(evals)[-2:] == ["eval_released_tsgm", "eval_released_tsgm_ppo"]
    ppo = evals["eval_released_tsgm_ppo"]
    assert f"ckpt_path={released / 'tsgm_ppo.ckpt'}" in ppo
    assert ppo[:2] == ["agent=checkpoint", "figures=2"]
    # everything after the checkpoint is the trained agents' evaluation, episodes included
    assert ppo[3:] == evals["eval_tsgm_bc"][3:]
    assert f"episodes={demo_root / 'eval_episodes.json'}" in ppo
    mine = demo_root / "mine.ckpt"
    mine.write_bytes(b"")
    cfg = compose_stage("pipeline", demo_root, "preset=demo", f"released=[{mine}]")
    assert f"ckpt_path={mine}" in _args(eval_steps(cfg, demo_root))["eval_released_mine"]
    assert "eval_released_mine" not in _args(eval_steps(
        compose_stage("pipeline", demo_root, "preset=demo", "released=[]"), demo_root))
    bad = compose_stage("pipeline", demo_root, "preset=demo", "released=[tsgm_ppo2]")
    with pytest.raises(ValueError, match=r"released=\[tsgm_ppo2\].*tsgm_ppo"):
        data_and_encoder_steps(bad, demo_root)
    # a path whose stem is a released name would share its step: both eval_released_tsgm
    (demo_root / "other").mkdir()
    (demo_root / "other" / "tsgm.ckpt").write_bytes(b"")
    twice = compose_stage("pipeline", demo_root, "preset=demo",
                          f"released=[tsgm,{demo_root / 'other' / 'tsgm.ckpt'}]")
    with pytest.raises(ValueError, match=r"\['tsgm'\] named twice"):
        data_and_encoder_steps(twice, demo_root)


def test_released_agents_without_a_release_directory_fail_naming_it(demo_root, monkeypatch):
    """Installed from a wheel there is no data/checkpoints/: the demo's released names fail
    naming the missing manifest and the way out, before any step runs."""
    import tsgm.release

    monkeypatch.setattr(tsgm.release, "RELEASE_DIR", demo_root / "no_release")
    cfg = compose_stage("pipeline", demo_root, "preset=demo")
    with pytest.raises(FileNotFoundError, match=r"released=\[tsgm\]: .*no_release/manifest.json "
                                                r"does not exist.*released=\[\]"):
        data_and_encoder_steps(cfg, demo_root)
    assert data_and_encoder_steps(compose_stage("pipeline", demo_root, "preset=demo",
                                                "released=[]"), demo_root)
