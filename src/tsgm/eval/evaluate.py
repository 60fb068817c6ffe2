"""``tsgm-evaluate``: run an agent on a fixed episode set and tabulate the paper's metrics.

Agents: ``oracle`` (the shortest-path follower: the upper bound), ``random`` (uniform over the
four actions, seeded: the lower bound) and ``checkpoint`` (a ``tsgm-train`` checkpoint).

Per episode: success (STOP within 1 m), SPL, soft SPL, final distance to goal, episode length,
collisions. Tables: the paper's Table 1 (easy / medium / hard / overall) and Table 2 (straight /
curved x difficulty), and per house. Results stream into ``episodes.jsonl`` in the run
directory, one line per finished episode: rerunning with the same ``hydra.run.dir`` skips the
episodes already there (an interrupted evaluation resumes). Episodes run one after another in
one env (vectorised evaluation is a later step).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tsgm.config import CONF_DIR, run_dir

METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "steps", "collisions")
DIFFICULTIES = ("easy", "medium", "hard")


@dataclass
class EvaluateConfig:
    """Typed schema of conf/evaluate.yaml."""

    agent: str = "oracle"  # oracle | random | checkpoint
    ckpt_path: str | None = None
    episodes: str = "test_mini"
    max_episodes: int | None = None
    deterministic: bool = True
    detector: str = "gt"
    seed: int = 0
    progress: bool = True
    debug: Any = None


ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)


class OracleAgent:
    def reset(self) -> None:
        pass

    def act(self, env, obs: dict) -> int:
        return env.oracle_action()


class RandomAgent:
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, env, obs: dict) -> int:
        return int(self.rng.integers(4))


class CheckpointAgent:
    """A trained agent, one env: the same ``TSGMAgent.act`` that PPO rollouts use."""

    def __init__(self, path: str, deterministic: bool, seed: int) -> None:
        import torch

        from tsgm.train.bc import load_agent

        if not Path(path).is_file():
            raise FileNotFoundError(f"ckpt_path: no checkpoint at {path}")
        self.agent = load_agent(path)
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(seed)
        self.state = None

    def reset(self) -> None:
        self.state = None

    def act(self, env, obs: dict) -> int:
        import torch

        with torch.no_grad():
            actions, self.state, _ = self.agent.act(obs, self.state, self.deterministic,
                                                    generator=self.generator)
        return int(actions[0])


def make_agent(cfg: DictConfig):
    if cfg.agent == "oracle":
        return OracleAgent()
    if cfg.agent == "random":
        return RandomAgent(cfg.seed)
    if cfg.agent == "checkpoint":
        if not cfg.ckpt_path:
            raise ValueError("agent=checkpoint needs ckpt_path=<a tsgm-train .ckpt>")
        return CheckpointAgent(cfg.ckpt_path, cfg.deterministic, cfg.seed)
    raise ValueError(f"agent={cfg.agent!r}: choose oracle, random or checkpoint")


def run_episode(env, agent, index: int, seed: int) -> dict[str, Any]:
    obs, info = env.reset(seed=seed, options={"episode_index": index})
    agent.reset()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(agent.act(env.unwrapped, obs))
        done = term or trunc
    return {k: info[k] for k in ("episode_id", "house_seed", "difficulty", "path_type",
                                  "geodesic_distance", *METRICS)} | {"index": index}


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([float(r[key]) for r in rows])) if rows else float("nan")


def summarize(rows: list[dict]) -> dict[str, Any]:
    """Means per difficulty and overall, per path type x difficulty, per house."""
    def block(sel: Iterable[dict]) -> dict[str, float]:
        sel = list(sel)
        return {"episodes": len(sel), **{k: _mean(sel, k) for k in METRICS}}

    out: dict[str, Any] = {d: block(r for r in rows if r["difficulty"] == d)
                           for d in DIFFICULTIES}
    out["overall"] = block(rows)
    out["path_type"] = {t: {d: block(r for r in rows if r["difficulty"] == d
                                     and r["path_type"] == t) for d in (*DIFFICULTIES,)}
                        | {"overall": block(r for r in rows if r["path_type"] == t)}
                        for t in ("straight", "curved")}
    out["house"] = {str(h): block(r for r in rows if r["house_seed"] == h)
                    for h in sorted({r["house_seed"] for r in rows})}
    return out


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.1f}"


def markdown_tables(summary: dict[str, Any], name: str) -> str:
    cols = [*DIFFICULTIES, "overall"]
    head = "| Method | " + " | ".join(f"{c.title()} Success | {c.title()} SPL" for c in cols)
    sep = "| --- |" + " ---: | ---: |" * len(cols)
    t1 = "\n".join([head + " |", sep, f"| {name} | " + " | ".join(
        f"{_pct(summary[c]['success'])} | {_pct(summary[c]['spl'])}" for c in cols) + " |"])
    rows = []
    for t in ("straight", "curved"):
        pt = summary["path_type"][t]
        rows.append(f"| {t} | {name} | " + " | ".join(
            f"{_pct(pt[c]['success'])} | {_pct(pt[c]['spl'])}" for c in cols) + " |")
    t2 = "\n".join(["| Path type |" + head[1:] + " |", "| --- " + sep, *rows])
    return (f"## Table 1 (success / SPL, %)\n\n{t1}\n\n"
            f"## Table 2 (straight / curved)\n\n{t2}\n")


def evaluate(cfg: DictConfig, out: Path) -> dict[str, Any]:
    import gymnasium as gym

    import tsgm.env  # noqa: F401

    env = gym.make("tsgm/ImageGoalNav-v0", episodes=cfg.episodes, detector=cfg.detector)
    n = len(env.unwrapped.episode_set)
    indices = list(range(n if cfg.max_episodes is None else min(n, cfg.max_episodes)))
    log = out / "episodes.jsonl"
    done_rows: list[dict] = []
    if log.exists():  # resume: keep the finished episodes (a torn last line is dropped)
        for line in log.read_text().splitlines():
            try:
                done_rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    finished = {r["index"] for r in done_rows}
    todo = [i for i in indices if i not in finished]
    agent = make_agent(cfg)
    from tqdm import tqdm

    t0 = time.perf_counter()
    rows = [r for r in done_rows if r["index"] in set(indices)]
    with log.open("a") as f, tqdm(total=len(indices), initial=len(indices) - len(todo),
                                  disable=not cfg.progress, unit="ep") as bar:
        for i in todo:
            row = run_episode(env, agent, i, cfg.seed + i)
            f.write(json.dumps(row) + "\n")
            f.flush()
            rows.append(row)
            bar.update(1)
            bar.set_postfix(ep_per_min=f"{bar.n / max(time.perf_counter() - t0, 1e-9) * 60:.0f}")
    env.close()
    rows.sort(key=lambda r: r["index"])
    summary = summarize(rows)
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    name = cfg.agent if cfg.agent != "checkpoint" else Path(cfg.ckpt_path).name
    (out / "results.md").write_text(f"# {name} on {cfg.episodes} ({len(rows)} episodes)\n\n"
                                    + markdown_tables(summary, name))
    return {"agent": cfg.agent, "episodes": len(rows), "resumed": len(finished),
            "evaluated": len(todo), **summary,
            "config": OmegaConf.to_container(cfg, resolve=True)}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="evaluate")
def main(cfg: DictConfig) -> dict[str, Any]:
    from tsgm.utils import write_metrics

    out = run_dir()
    metrics = evaluate(cfg, out)
    write_metrics(out, metrics)
    o = metrics["overall"]
    print(f"{cfg.agent} on {cfg.episodes}: {metrics['episodes']} episodes, success "
          f"{_pct(o['success'])} %, SPL {_pct(o['spl'])} %; wrote {out}/results.md")
    return metrics


__all__ = ["EvaluateConfig", "evaluate", "main", "markdown_tables", "summarize"]
