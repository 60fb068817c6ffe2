"""Evaluation throughput by torch thread count: ``tsgm-evaluate agent=checkpoint`` alone and
two side by side, with ``num_threads=1`` (the default) and ``num_threads=null`` (torch's
default, one thread per core), in episodes per minute of wall time.

    .venv/bin/python benchmarks/eval_threads.py [--ckpt data/checkpoints/tsgm.ckpt]
        [--episodes val_mini] [--max-episodes 4]

On the 2-core box the two-at-once pair with torch's default threads is the case that
collapses (spinning worker threads oversubscribe the cores). Run it on an otherwise idle
machine; timings are noisy, so compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def launch(ckpt: str, episodes: str, n: int, threads: str, out: Path) -> subprocess.Popen:
    cmd = [str(ROOT / ".venv/bin/tsgm-evaluate"), "agent=checkpoint", f"ckpt_path={ckpt}",
           f"episodes={episodes}", f"max_episodes={n}", "num_envs=2", "seed=0", "max_steps=200",
           "deterministic=false", "progress=false", f"num_threads={threads}",
           f"hydra.run.dir={out}"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def play(ckpt: str, episodes: str, n: int, threads: str, together: int, tmp: Path
         ) -> list[float]:
    """Episodes a minute of each of ``together`` evaluations started at once."""
    t0 = time.perf_counter()
    procs = [launch(ckpt, episodes, n, threads, tmp / f"{threads}_{together}_{k}")
             for k in range(together)]
    rates = []
    for p in procs:
        _, err = p.communicate()
        if p.returncode:
            raise RuntimeError(f"tsgm-evaluate failed:\n{err[-2000:]}")
        rates.append(n / ((time.perf_counter() - t0) / 60))
    return rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", default="data/checkpoints/tsgm.ckpt")
    ap.add_argument("--episodes", default="val_mini")
    ap.add_argument("--max-episodes", type=int, default=4)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for threads in ("1", "null"):
            for together in (1, 2):
                rates = play(a.ckpt, a.episodes, a.max_episodes, threads, together, Path(d))
                rows.append((threads, together, min(rates)))
    print("| num_threads | evaluations at once | episodes / min (slowest) |")
    print("| --- | ---: | ---: |")
    for threads, together, rate in rows:
        print(f"| {threads} | {together} | {rate:.1f} |")
    one = {(t, k): r for t, k, r in rows}
    print(f"\nsecond evaluation beside: num_threads=1 keeps {one['1', 2] / one['1', 1]:.2f}x of "
          f"its alone rate, torch's default {one['null', 2] / one['null', 1]:.2f}x; two at once "
          f"with 1 thread against the default: {one['1', 2] / one['null', 2]:.1f}x")


if __name__ == "__main__":
    main()
