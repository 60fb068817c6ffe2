"""DD-PPO over torch.distributed (tsgm/rl/distributed.py): two gloo workers on the CPU.

- one update of two workers (one env each, gradients averaged by DDP) equals the one-process
  update over the same two envs and rollout, within 1e-5;
- ``torchrun --nproc_per_node=2 tsgm-finetune``: the workers hold identical weights after
  every update, rank zero alone writes metrics.json and checkpoints, which the evaluator loads;
- (slow) a job whose worker is killed resumes from the newest checkpoint, every worker with
  its own RNG state, envs and lane memories, and ends as the job never killed does;
- straggler preemption: a worker stops its rollout once enough others finished.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import tsgm.rl.ppo  # noqa: F401  (registers finetune_schema)
from stages import compose_stage
from tsgm.rl.distributed import Workers

ROOT = Path(__file__).resolve().parents[1]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
FINETUNE = str(Path(sys.executable).parent / "tsgm-finetune")
SMOKE = ["preset=smoke", "ppo.num_envs=1", "ppo.num_minibatches=1", "ppo.preempt_fraction=1.0"]


def _rollout(cfg):
    """A learner, and one rollout of its ``ppo.num_envs`` sync envs with advantages."""
    from tsgm.models.graph_encoders import fit_on_env_walks
    from tsgm.rl.envs import make_vector_env
    from tsgm.rl.ppo import EnvGroup, advantages, make_learner, rollout
    from tsgm.rl.storage import RolloutStorage

    learner = make_learner(cfg)
    B, T = int(cfg.ppo.num_envs), int(cfg.ppo.num_steps)
    g = EnvGroup(make_vector_env(cfg.env, B), slice(0, B), learner.agent.initial_state(B))
    fit_on_env_walks(learner.agent, [g.envs], cfg.fit_frames, cfg.seed)
    g.reset(cfg.seed)
    storage = RolloutStorage(T, B)
    ro = rollout(learner, [g], storage, T, cfg.ppo)
    adv, returns = advantages(learner, [g], storage, cfg.ppo)
    g.envs.close()
    return learner, storage, ro, adv, returns


def _equivalence_worker(rank: int, out: str, init_file: str) -> None:
    torch.set_num_threads(1)
    from tsgm.rl.ppo import Rollout, ppo_update, wrap_for_update

    cfg = compose_stage("finetune", Path(out) / "run", "preset=smoke", "ppo.num_minibatches=1")
    learner, storage, ro, adv, returns = _rollout(cfg)  # the same 2 envs in both processes
    ckpt_dir = Path(out) / "ck"
    if rank == 0:  # the one-process update over both envs
        single, s_storage, s_ro, s_adv, s_ret = _rollout(cfg)
        ppo_update(single, s_storage, s_ro, s_adv, s_ret, cfg, 0, ckpt_dir)
        torch.save([q.detach().clone() for q in single.params], Path(out) / "single.pt")
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        learner.workers = Workers(rank, 2)
        learner.forward = wrap_for_update(learner)
        lane = slice(rank, rank + 1)  # this worker's env of the two
        mine = Rollout(learner.agent.initial_state(1), steps=ro.steps, planned=ro.planned)
        with torch.no_grad():
            mine.start_state.rnn = ro.start_state.select(torch.tensor([rank])).rnn
        ppo_update(learner, storage.select(lane), mine, adv[:, lane], returns[:, lane], cfg, 0,
                   ckpt_dir)
        torch.save([q.detach().clone() for q in learner.params], Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_workers_update_as_one_process_over_the_same_envs(tmp_path):
    """Each worker holds one env of the rollout; DDP averages their gradients and the
    advantages are normalised over both: the weights after the update (2 epochs) equal the
    one-process update over the two envs within 1e-5, on both workers."""
    mp.spawn(_equivalence_worker, args=(str(tmp_path), str(tmp_path / "init")), nprocs=2)
    single = torch.load(tmp_path / "single.pt")
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    initial = [q.detach() for q in
               _rollout(compose_stage("finetune", tmp_path / "x", "preset=smoke"))[0].params]
    assert any(float((a - b).abs().max()) > 1e-4 for a, b in zip(single, initial, strict=True))
    for r, params in enumerate(ranks):
        for a, b in zip(params, single, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5, msg=f"rank {r}")
    for a, b in zip(*ranks, strict=True):
        assert torch.equal(a, b)


def _torchrun(out: Path, *overrides: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([*TORCHRUN, "--nproc_per_node=2", FINETUNE, *SMOKE,
                          f"hydra.run.dir={out}", *overrides], capture_output=True, text=True,
                         timeout=600, env=env, cwd=ROOT, stdin=subprocess.DEVNULL)
    if check:
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                    reason="no C compiler")  # same as the rest of the stage tests
def test_torchrun_two_workers_identical_weights_one_writer(tmp_path):
    out = tmp_path / "run"
    _torchrun(out, "ppo.total_frames=32")  # 2 workers x 1 env x 8 steps x 2 updates
    m = json.loads((out / "metrics.json").read_text())
    assert m["workers"] == 2 and m["updates"] == 2 and m["frames"] == 32
    for row in m["history"]:
        assert row["workers"] == 2 and row["weight_spread"] == 0.0
        assert row["replay_logprob_error"] < 1e-4 and row["preempted_workers"] == 0
    assert list(out.rglob("metrics.json")) == [out / "metrics.json"]
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert len(ckpt["worker_rng"]) == 2  # each worker's own RNG, for a resume
    assert not torch.equal(ckpt["worker_rng"][0]["generator"], ckpt["worker_rng"][1]["generator"])
    from tsgm.models.checkpoint import load_agent

    assert load_agent(out / "checkpoints" / "last.pt").device.type == "cpu"


@pytest.mark.slow
def test_a_killed_worker_resumes_from_the_newest_checkpoint(tmp_path):
    """Worker 1 is SIGKILLed after update 2's checkpoint: torchrun stops the job; the same
    command with ckpt_path resumes at update 2 with both workers' RNG states, envs mid-episode
    and lane memories, and runs to 3 as the job that was never killed does."""
    whole = tmp_path / "whole"
    _torchrun(whole, "ppo.total_frames=48")
    out = tmp_path / "run"
    res = _torchrun(out, "ppo.total_frames=48", "debug_kill_at_update=2", "debug_kill_rank=1",
                    check=False)
    assert res.returncode != 0 and not (out / "metrics.json").exists()
    saved = torch.load(out / "checkpoints" / "update_2.pt", weights_only=False)
    assert saved["update"] == 2 and len(saved["worker_rng"]) == 2
    assert [len(groups) for groups in saved["worker_envs"]] == [1, 1]  # each worker's group
    _torchrun(out, "ppo.total_frames=48", f"ckpt_path={out / 'checkpoints'}")
    m = json.loads((out / "metrics.json").read_text())
    assert m["updates"] == 3 and m["frames"] == 48
    assert m["history"][:2] == saved["history"]  # the first two updates are the killed run's
    assert m["history"][2]["weight_spread"] == 0.0
    assert m["source"].endswith("update_2.pt")
    timing = ("sps", "env_fraction", "env_seconds", "act_seconds", "update_seconds")
    expected = json.loads((whole / "metrics.json").read_text())["history"]
    assert ([{k: v for k, v in row.items() if k not in timing} for row in m["history"]]
            == [{k: v for k, v in row.items() if k not in timing} for row in expected])
    a = torch.load(whole / "checkpoints" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


class _Store:
    """A dict standing in for torchrun's TCPStore (``add`` is its only method used)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, key: str, amount: int) -> int:
        self.counts[key] = self.counts.get(key, 0) + amount
        return self.counts[key]


def test_stragglers_are_preempted_once_enough_workers_finished():
    """DD-PPO's rule with 4 workers, fraction 0.6 (3 of 4 must finish), min 0.25 of 8 steps:
    a worker stops after step 2 (its 2nd of 8) only when 3 others have finished, never
    before, and never with fraction 1.0."""
    store = _Store()
    w = Workers(rank=3, world_size=4, store=store)
    assert not w.preempted(0, 4, 8, 0.6, 0.25)  # nobody finished yet
    for _ in range(2):
        Workers(rank=0, world_size=4, store=store).finished_rollout(0)
    assert not w.preempted(0, 4, 8, 0.6, 0.25)  # 2 of the 3 needed
    Workers(rank=1, world_size=4, store=store).finished_rollout(0)
    assert not w.preempted(0, 0, 8, 0.6, 0.25)  # after 1 step: fewer than ceil(0.25 * 8) = 2
    assert w.preempted(0, 1, 8, 0.6, 0.25)  # after 2 steps
    assert not w.preempted(1, 4, 8, 0.6, 0.25)  # the next update counts afresh
    assert not w.preempted(0, 4, 8, 1.0, 0.25)  # preemption off
    assert not Workers().preempted(0, 4, 8, 0.6, 0.25)  # one process
