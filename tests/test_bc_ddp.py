"""Behaviour cloning under Lightning's DDP on the CPU (gloo): ``tsgm-train trainer=ddp
trainer.accelerator=cpu trainer.devices=2``. The two ranks play disjoint episodes (the lane
sampler's shards), the recorded loss is the all-reduced one, rank zero alone writes
metrics.json, and a resume under DDP continues at the step it stopped, every rank with its
own lanes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

TRAIN = str(Path(sys.executable).parent / "tsgm-train")



def run_stage(stage: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """The console script itself: Lightning's DDP launcher starts rank 1 by rerunning
    ``sys.argv``, so it must be a real script path."""
    return subprocess.run([TRAIN, *args], cwd=cwd, capture_output=True, text=True, timeout=600,
                          stdin=subprocess.DEVNULL)


DDP = ["preset=smoke", "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2",
       "trainer.precision=32-true", "trainer.sync_batchnorm=false", "trainer.benchmark=false",
       "data.batch_size=1"]  # one lane per rank: each rank's one episode keeps it busy


@pytest.mark.slow
def test_bc_on_two_cpu_processes_shards_episodes_and_resumes(tmp_path, smoke_train_run):
    data = smoke_train_run / "data"  # the session's two collected episodes
    a = tmp_path / "a"
    res = run_stage("train", [*DDP, f"data_dir={data}", "trainer.max_steps=8",
                              f"hydra.run.dir={a}"], tmp_path)
    assert res.returncode == 0, res.stderr[-4000:]
    m = json.loads((a / "metrics.json").read_text())
    assert m["status"] == "completed" and m["steps"] == 8
    assert m["ranks"] == {"world_size": 2, "episodes": [1, 1], "shared_episodes": 0}
    assert list(a.rglob("metrics.json")) == [a / "metrics.json"]
    # the recorded loss is both ranks' mean, rank zero's own beside it (their episodes differ)
    history = torch.load(a / "checkpoints" / "last.ckpt", weights_only=False)["tsgm_bc"][
        "history"]
    assert all("loss_rank" in r for r in history)
    assert any(abs(r["loss"] - r["loss_rank"]) > 1e-6 for r in history)
    b = tmp_path / "b"
    res = run_stage("train", [*DDP, f"data_dir={data}", "trainer.max_steps=12",
                              f"ckpt_path={a / 'checkpoints' / 'last.ckpt'}",
                              f"hydra.run.dir={b}"], tmp_path)
    assert res.returncode == 0, res.stderr[-4000:]
    m2 = json.loads((b / "metrics.json").read_text())
    assert m2["steps"] == 12 and m2["resumed_from"].endswith("last.ckpt")
    assert m2["ranks"]["shared_episodes"] == 0
    steps = [r["step"] for r in torch.load(b / "checkpoints" / "last.ckpt",
                                           weights_only=False)["tsgm_bc"]["history"]]
    assert steps == list(range(12))  # 0-7 from the first run, 8-11 after the resume
