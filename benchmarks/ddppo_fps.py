"""DD-PPO frames/s at 1 and 2 workers (torchrun, gloo on the CPU), one env per worker.

Each worker steps its own env in its own process (``env.vector=sync``: the env lives in the
worker, so N workers use N cores, one torch thread each) and runs its own learner; DDP
averages the gradients. The
figure is the whole job's frames per wall second over its updates (``metrics.json``'s
``sps``, frames summed over the workers), and the scaling ratio is 2 workers' over 1's (2.0
at perfect scaling). Machines are noisy: compare within one run.

    .venv/bin/python benchmarks/ddppo_fps.py                     # preset=cpu model, 6 updates
    .venv/bin/python benchmarks/ddppo_fps.py --workers 1 2 --updates 4 --preset smoke
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

FINETUNE = str(Path(sys.executable).parent / "tsgm-finetune")


def run(workers: int, preset: str, steps: int, updates: int, out: Path) -> dict:
    frames = workers * steps * updates  # one env per worker
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc_per_node={workers}", FINETUNE, f"preset={preset}", "ppo.num_envs=1",
           "ppo.num_minibatches=1", "ppo.env_groups=1", f"ppo.num_steps={steps}",
           f"ppo.total_frames={frames}",
           "env.vector=sync", "num_threads=1", "update_threads=1", "progress=false",
           "ppo.preempt_fraction=1.0",
           "checkpoint.every_n_updates=1000", f"hydra.run.dir={out}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
    m = json.loads((out / "metrics.json").read_text())
    rows = m["history"][1:] or m["history"]  # the first update pays the set-up
    per_update = workers * steps
    seconds = sum(per_update / r["sps"] for r in rows)  # each row's sps: all workers' frames
    sps = per_update * len(rows) / seconds
    return {"workers": workers, "frames": m["frames"], "sps": sps,
            "weight_spread": max(r.get("weight_spread", 0.0) for r in m["history"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=64, help="ppo.num_steps (per worker)")
    ap.add_argument("--updates", type=int, default=6)
    args = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            results.append(run(w, args.preset, args.steps, args.updates, Path(tmp) / f"w{w}"))
    base = results[0]["sps"]
    print(f"DD-PPO, preset={args.preset}, 1 env per worker, {args.steps} steps x "
          f"{args.updates} updates (the first update left out)\n")
    print("| workers | frames | frames/s | vs 1 worker | weight spread |")
    print("|---|---|---|---|---|")
    for r in results:
        print(f"| {r['workers']} | {r['frames']} | {r['sps']:.1f} | {r['sps'] / base:.2f}x | "
              f"{r['weight_spread']:.1e} |")


if __name__ == "__main__":
    main()
