"""tsgm-explore: render a built-in house, run the oracle on a few episodes, draw the map and
the panorama strips, and write metrics.json into the run directory (conf/explore.yaml)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from tsgm.config import plain_config, run_dir, stage_main


@dataclass
class ExploreEnvConfig:
    detector: str = "gt"
    max_steps: int = 500


@dataclass
class ExploreConfig:
    """Typed schema: a misspelt key or a wrong type fails before anything runs."""

    house_seed: int = MISSING
    aliasing: str = "none"  # the house generator's setting: none | rooms | high
    difficulty: str = "hard"
    num_episodes: int = 3
    seed: int = 0
    env: ExploreEnvConfig = field(default_factory=ExploreEnvConfig)


ConfigStore.instance().store(name="explore_schema", node=ExploreConfig)


@stage_main("explore")
def main(cfg: DictConfig) -> dict:
    """Explore one house with the oracle: map, panoramas, metrics."""
    import gymnasium as gym
    import numpy as np

    import tsgm.env  # noqa: F401  (registers the env)
    from tsgm.utils import write_metrics
    from tsgm.viz.topdown import save_panorama_strip, save_topdown

    out = run_dir()
    env = gym.make(
        "tsgm/ImageGoalNav-v0",
        house_seed=cfg.house_seed,
        difficulty=cfg.difficulty,
        detector=cfg.env.detector,
        max_steps=cfg.env.max_steps,
        aliasing=cfg.aliasing,
    )
    unwrapped = env.unwrapped
    house = unwrapped.sim.get_house(cfg.house_seed)
    results, steps, t0 = [], 0, time.perf_counter()
    for i in range(cfg.num_episodes):
        obs, info = env.reset(seed=cfg.seed + i)
        ep = unwrapped.episode
        if i == 0:
            save_panorama_strip(out / "panorama_start.png", obs["rgb"], obs["depth"])
            save_panorama_strip(out / "panorama_goal.png", obs["goal_rgb"], obs["goal_depth"])
        path = [info["agent_position"]]
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(unwrapped.oracle_action())
            path.append(info["agent_position"])
            steps += 1
            done = term or trunc
        save_topdown(
            out / f"topdown_ep{i}.png",
            house,
            positions=np.array(path),
            start=ep.start_position,
            start_heading=ep.start_heading,
            goal=ep.goal_position,
            title=f"house {cfg.house_seed} {ep.difficulty}/{ep.path_type}: "
            f"geodesic {ep.geodesic_distance:.2f} m, SPL {info['spl']:.3f}",
        )
        results.append(info)
        print(
            f"episode {i}: {ep.difficulty}/{ep.path_type} geodesic {ep.geodesic_distance:.2f} m"
            f" -> success={info['success']} spl={info['spl']:.3f} steps={info['steps']}"
        )
    elapsed = time.perf_counter() - t0
    save_topdown(out / "topdown.png", house, title=f"house {cfg.house_seed}")
    metrics = {
        "house_seed": cfg.house_seed,
        "rooms": [r.type for r in house.rooms],
        "objects": len(house.detectable_objects),
        "navigable_area_m2": round(house.navgrid.navigable_area(), 2),
        "episodes": len(results),
        "oracle_success": float(np.mean([r["success"] for r in results])),
        "oracle_spl": float(np.mean([r["spl"] for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "steps_per_second": steps / elapsed,
        "config": plain_config(cfg),
    }
    if cfg.aliasing != "none":  # the look-alike rooms, bare and furnished, side by side
        from tsgm.viz.aliasing import save_look_alike_figure

        metrics["look_alike"] = save_look_alike_figure(
            out / "look_alike_rooms.png", house, {"detector": cfg.env.detector})
    write_metrics(out, metrics)
    env.close()
    print(f"wrote {out}/metrics.json, topdown*.png, panorama_*.png"
          + (", look_alike_rooms.png" if cfg.aliasing != "none" else ""))
    return metrics
