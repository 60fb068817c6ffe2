"""tsgm-evaluate: bounds, tables, resume, a trained checkpoint through the same path."""

from __future__ import annotations

import json

from stages import run_stage


def test_oracle_smoke_writes_tables_and_resumes(tmp_path):
    out = tmp_path / "ev"
    res = run_stage("evaluate", ["debug=smoke", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 3 and m["overall"]["success"] == 1.0 and m["overall"]["spl"] > 0.95
    assert m["easy"]["episodes"] == 3  # test_mini starts with its easy episodes
    md = (out / "results.md").read_text()
    assert "Table 1" in md and "| oracle | 100.0 | 100.0 |" in md
    assert "| straight | oracle |" in md and "| curved | oracle |" in md
    assert len((out / "results.csv").read_text().splitlines()) == 4  # header + 3 episodes
    # resume: 2 more episodes, the first 3 are not run again
    lines = (out / "episodes.jsonl").read_text().splitlines()
    res = run_stage("evaluate", ["debug=smoke", "max_episodes=5", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 5 and m["resumed"] == 3 and m["evaluated"] == 2
    assert (out / "episodes.jsonl").read_text().splitlines()[:3] == lines


def test_random_is_the_lower_bound(tmp_path):
    out = tmp_path / "r"
    res = run_stage(
        "evaluate",
        [
            "agent=random",
            "episodes=test_mini",
            "max_episodes=6",
            "progress=false",
            f"hydra.run.dir={out}",
        ],
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["overall"]["success"] <= 0.5 and m["overall"]["spl"] < 0.5


def test_checkpoint_agent_needs_a_checkpoint(tmp_path):
    res = run_stage("evaluate", ["agent=checkpoint", f"hydra.run.dir={tmp_path / 'c'}"], tmp_path)
    assert res.returncode != 0 and "needs ckpt_path" in res.stderr
    res = run_stage(
        "evaluate",
        ["agent=checkpoint", "ckpt_path=/nope/last.ckpt", f"hydra.run.dir={tmp_path / 'd'}"],
        tmp_path,
    )
    assert res.returncode != 0 and "no checkpoint at /nope/last.ckpt" in res.stderr


def test_trained_checkpoint_runs_through_the_evaluator(tmp_path):
    res = run_stage("train", ["debug=smoke", f"hydra.run.dir={tmp_path / 'train'}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = tmp_path / "train" / "checkpoints" / "last.ckpt"
    out = tmp_path / "ev"
    res = run_stage(
        "evaluate",
        [
            "agent=checkpoint",
            f"ckpt_path={ckpt}",
            "max_episodes=1",
            "progress=false",
            f"hydra.run.dir={out}",
        ],
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 1 and 1 <= m["overall"]["steps"] <= 500
    assert "| last.ckpt |" in (out / "results.md").read_text()
