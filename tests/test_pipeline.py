"""``tsgm-pipeline``: the whole job at the smoke scale (collect -> BC -> PPO -> evaluate with the
bounds -> report), resumed without redoing steps; bad settings named before anything runs."""

from __future__ import annotations

import json

from stages import run_stage


def test_smoke_pipeline_runs_reports_and_resumes(tmp_path):
    out = tmp_path / "pipe"
    res = run_stage("pipeline", ["debug=smoke", f"hydra.run.dir={out}"], tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    record = json.loads((out / "pipeline.json").read_text())
    assert record["status"] == "completed"
    steps = [s["step"] for s in record["steps"]]
    assert steps == ["collect", "train_tsgm", "finetune_tsgm", "eval_oracle", "eval_random",
                     "eval_tsgm_bc", "eval_tsgm_ppo", "report"]
    report = (out / "report" / "report.md").read_text()
    oracle = next(line for line in report.splitlines() if line.startswith("| eval_oracle |"))
    assert oracle.split("|")[-3].strip() == "100.0"  # the upper bound: overall success
    assert "## PPO fine-tuning: `finetune_tsgm`" in report
    # the PPO run started from the BC checkpoint of the same pipeline
    ft = json.loads((out / "finetune_tsgm" / "metrics.json").read_text())
    assert ft["source"] == str(out / "train_tsgm" / "checkpoints" / "last.ckpt")
    # a rerun of the same directory skips every finished step
    res = run_stage("pipeline", ["debug=smoke", f"hydra.run.dir={out}"], tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    again = json.loads((out / "pipeline.json").read_text())["steps"]
    assert all(s["status"] == "skipped (done)" for s in again[:-1])


def test_bad_pipeline_settings_fail_naming_them(tmp_path):
    res = run_stage("pipeline", ["debug=smoke", "finetune=[vgm]",
                                 f"hydra.run.dir={tmp_path / 'p'}"], tmp_path)
    assert res.returncode != 0 and "finetune=['vgm']: ['vgm'] not among agents" in res.stderr
    res = run_stage("pipeline", ["debug=smoke", "encoders=learned",
                                 f"hydra.run.dir={tmp_path / 'q'}"], tmp_path)
    assert res.returncode != 0 and "encoders='learned'" in res.stderr
