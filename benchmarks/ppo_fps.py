"""PPO end-to-end frames/s against env-only frames/s with the same vector env.

* **env only**: the same ``num_envs`` envs (``env.vector``: async processes or in-process),
  uniformly random actions, gymnasium's autoreset: what the simulator alone delivers;
* **PPO**: ``tsgm-finetune`` updates - rollout through ``TSGMAgent.act`` (graph memory,
  networks) plus the PPO update (replay of the graphs, epochs x minibatches of
  forward/backward) - frames per wall second of whole updates, with the time split into env
  steps, agent steps (acting) and the update.

Target: PPO >= 50 % of env-only. Machines are noisy: compare within one run.

    .venv/bin/python benchmarks/ppo_fps.py       # cpu preset: baselines and the preset's set-up
    .venv/bin/python benchmarks/ppo_fps.py --variant envs=4,groups=2,update_threads=2

A variant sets the envs, the env groups stepped in turn (``ppo.env_groups``: the learner acts
for one group while the others' processes step) and the learner's torch threads during the
rollout and the update (``num_threads`` / ``update_threads``: the envs wait during the
update, so its threads can use their cores).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from tsgm.config import CONF_DIR
from tsgm.rl.envs import make_vector_env
from tsgm.rl.ppo import finetune


def compose_cfg(out: Path, overrides: list[str]):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("finetune", overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(out)
    HydraConfig.instance().set_config(cfg)
    return cfg


def env_only_fps(cfg, steps: int) -> float:
    envs = make_vector_env(cfg.env, cfg.ppo.num_envs)
    rng = np.random.default_rng(0)
    envs.reset(seed=0)
    for _ in range(5):  # warm-up (houses built, geodesic fields cached)
        envs.step(rng.integers(0, 4, size=envs.num_envs))
    t0 = time.perf_counter()
    for _ in range(steps):
        envs.step(rng.integers(0, 4, size=envs.num_envs))
    fps = steps * envs.num_envs / (time.perf_counter() - t0)
    envs.close()
    return fps


def parse_variant(text: str) -> dict[str, int]:
    """``envs=4,groups=2,threads=1,update_threads=2`` (omitted keys: the defaults)."""
    v = {"envs": 2, "groups": 1, "threads": 1, "update_threads": 0}
    for part in filter(None, text.split(",")):
        key, _, value = part.partition("=")
        if key not in v:
            raise SystemExit(f"--variant {text!r}: unknown key {key!r} (one of {', '.join(v)})")
        v[key] = int(value)
    v["update_threads"] = v["update_threads"] or v["threads"]
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu", help="conf/preset/finetune/<name>")
    ap.add_argument("--variant", action="append", default=None,
                    help="a PPO set-up to time, e.g. envs=4,groups=2,threads=1,update_threads=2 "
                         "(repeatable; default: the cpu preset's set-up and the 1-group "
                         "1-thread baseline at 2 and 4 envs)")
    ap.add_argument("--num-steps", type=int, default=64)
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--vector", default="async")
    ap.add_argument("overrides", nargs="*", help="more finetune config overrides")
    a = ap.parse_args()
    texts = a.variant or ["envs=2", "envs=4", "envs=2,update_threads=2",
                          "envs=4,groups=2,update_threads=2"]
    variants = [parse_variant(t) for t in texts]
    T = a.num_steps
    env_fps: dict[int, float] = {}
    rows = []
    for v in variants:
        B = v["envs"]
        out = Path(tempfile.mkdtemp(prefix="ppo_fps_"))
        overrides = [f"preset={a.preset}", f"ppo.num_envs={B}", f"ppo.env_groups={v['groups']}",
                     f"ppo.num_steps={T}", f"ppo.num_minibatches={min(B, 2)}",
                     f"ppo.total_frames={(a.updates + 1) * B * T}", f"env.vector={a.vector}",
                     f"num_threads={v['threads']}", f"update_threads={v['update_threads']}",
                     "progress=false", "bc_checkpoint=null", "max_minutes=null", *a.overrides]
        cfg = compose_cfg(out, overrides)
        if B not in env_fps:  # env-only with the same number of envs, 1 thread (no learner)
            env_fps[B] = env_only_fps(cfg, a.updates * T)
        m = finetune(cfg, out)
        hist = m["history"][1:]  # the first update pays for start-up (house builds, allocation)
        split = {k: float(np.mean([r[f"{k}_seconds"] for r in hist]))
                 for k in ("env", "act", "update")}
        rows.append((v, float(np.mean([r["sps"] for r in hist])), split))
        print(f"done: {v}", flush=True)

    print(f"\nPPO fps, preset {a.preset}, {a.vector} envs x {T} steps, {a.updates} timed updates "
          "each (the first update is not timed)\n")
    print("| envs | groups | threads (rollout / update) | env-only frames/s | PPO frames/s "
          "| ratio | env wait / acting / update s per update |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | --- |")
    for v, fps, sp in rows:
        e = env_fps[v["envs"]]
        print(f"| {v['envs']} | {v['groups']} | {v['threads']} / {v['update_threads']} | {e:.1f} "
              f"| {fps:.1f} | **{fps / e:.2f}** | {sp['env']:.2f} / {sp['act']:.2f} / "
              f"{sp['update']:.2f} |")
    best = max(fps / env_fps[v["envs"]] for v, fps, _ in rows)
    print(f"\ntarget PPO >= 50 % of env only: {'met' if best >= 0.5 else 'NOT met'} (best "
          f"{best:.2f})")


if __name__ == "__main__":
    main()
