"""PPO end-to-end frames/s against env-only frames/s with the same vector env.

* **env only**: the same ``num_envs`` envs (``env.vector``: async processes or in-process),
  uniformly random actions, gymnasium's autoreset: what the simulator alone delivers;
* **PPO**: ``tsgm-finetune`` updates - rollout through ``TSGMAgent.act`` (graph memory,
  networks) plus the PPO update (replay of the graphs, epochs x minibatches of
  forward/backward) - frames per wall second of whole updates, with the time split into env
  steps, agent steps (acting) and the update.

Target: PPO >= 50 % of env-only. Machines are noisy: compare within one run.

    .venv/bin/python benchmarks/ppo_fps.py                      # CPU preset, 2 async envs
    .venv/bin/python benchmarks/ppo_fps.py --num-envs 4 --updates 3 --preset none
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu", help="conf/preset/finetune/<name>")
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--num-steps", type=int, default=64)
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--vector", default="async")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("overrides", nargs="*", help="more finetune config overrides")
    a = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="ppo_fps_"))
    B, T = a.num_envs, a.num_steps
    overrides = [f"debug={a.preset}", f"ppo.num_envs={B}", f"ppo.num_steps={T}",
                 f"ppo.num_minibatches={min(B, 2)}", f"ppo.total_frames={(a.updates + 1) * B * T}",
                 f"env.vector={a.vector}", f"num_threads={a.threads}", "progress=false",
                 "bc_checkpoint=null", "max_minutes=null", *a.overrides]
    cfg = compose_cfg(out, overrides)
    env_fps = env_only_fps(cfg, a.updates * T)
    m = finetune(cfg, out)
    rows = m["history"][1:]  # the first update pays for start-up (house builds, allocation)
    ppo_fps = float(np.mean([r["sps"] for r in rows]))
    env_s = float(np.mean([r["env_seconds"] for r in rows]))
    act_s = float(np.mean([r["act_seconds"] for r in rows]))
    upd_s = float(np.mean([r["update_seconds"] for r in rows]))
    total = env_s + act_s + upd_s
    print(f"\nPPO fps, preset {a.preset}: {B} {a.vector} envs x {T} steps, {len(rows)} timed "
          f"updates, {a.threads} learner thread(s)\n")
    print("| what | frames/s | ratio |")
    print("| --- | ---: | ---: |")
    print(f"| env only (random actions) | {env_fps:.1f} | 1.00 |")
    print(f"| PPO end to end | {ppo_fps:.1f} | {ppo_fps / env_fps:.2f} |")
    print(f"\nper update ({B * T} frames): env steps {env_s:.2f} s ({env_s / total:.0%}), agent "
          f"acting {act_s:.2f} s ({act_s / total:.0%}), PPO update {upd_s:.2f} s "
          f"({upd_s / total:.0%})")
    print(f"target PPO >= 50 % of env only: {'met' if ppo_fps >= 0.5 * env_fps else 'NOT met'}")


if __name__ == "__main__":
    main()
