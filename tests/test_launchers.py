"""Hydra's launchers (the ``launchers`` extra): a 2-job joblib multirun of local parallel jobs;
(slow) a submitit_local multirun, as submitit_slurm runs on a cluster; and (slow)
``tsgm-pipeline launcher=...`` handing a step's command to submitit as a job."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stages import compose_stage
from tsgm.pipeline import Step, make_launcher, run_step

ROOT = Path(__file__).resolve().parents[1]
EVALUATE = str(Path(sys.executable).parent / "tsgm-evaluate")


def _multirun(sweep: Path, *launcher: str) -> None:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    res = subprocess.run([EVALUATE, "-m", "agent=oracle,random", "preset=smoke", "max_episodes=1",
                          f"hydra.sweep.dir={sweep}", *launcher], capture_output=True, text=True,
                         timeout=600, env=env, cwd=ROOT, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    runs = {json.loads(p.read_text())["config"]["agent"]: json.loads(p.read_text())
            for p in sweep.glob("*/metrics.json")}
    assert sorted(runs) == ["oracle", "random"]
    assert runs["oracle"]["overall"]["success"] == 1.0 and runs["oracle"]["episodes"] == 1


def test_a_joblib_multirun_runs_its_two_jobs_in_parallel_processes(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    _multirun(tmp_path / "sweep", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")


@pytest.mark.slow
def test_a_submitit_local_multirun_completes(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    _multirun(tmp_path / "sweep", "hydra/launcher=submitit_local",
              "hydra.launcher.timeout_min=10")
    assert (tmp_path / "sweep" / ".submitit").is_dir()  # the jobs' submitit files


@pytest.mark.slow  # ~25 s: two submitit jobs
def test_the_pipeline_hands_a_step_to_a_submitit_job(tmp_path):
    pytest.importorskip("submitit")
    cfg = compose_stage("pipeline", tmp_path, "launcher=submitit_local",
                        "launcher_params={timeout_min: 10}")
    launcher = make_launcher(cfg, tmp_path)
    step = Step("eval_oracle", "evaluate", ["agent=oracle", "preset=smoke", "max_episodes=1"])
    record = run_step(step, tmp_path, launcher)
    assert record["status"] == "done" and record["job_id"]
    metrics = json.loads((tmp_path / "eval_oracle" / "metrics.json").read_text())
    assert metrics["overall"]["success"] == 1.0
    assert (tmp_path / "submitit").is_dir()
    # a failing step's job: the error names the step and its log
    bad = Step("eval_bad", "evaluate", ["agent=no_such_agent", "preset=smoke"])
    with pytest.raises(RuntimeError, match=r"pipeline step eval_bad failed .* log .*eval_bad"):
        run_step(bad, tmp_path, launcher)


def test_a_misspelt_pipeline_launcher_is_named(tmp_path):
    cfg = compose_stage("pipeline", tmp_path, "launcher=slurm")
    with pytest.raises(ValueError, match="launcher='slurm': choose one of local, submitit_local"):
        make_launcher(cfg, tmp_path)
