"""Thin entry points, one per stage (``tsgm-<stage>``), each a Hydra app over ``conf/<stage>.yaml``.

Stage implementations live in their own modules (imported lazily, so ``tsgm-explore`` does not
pay for torch-heavy imports it does not need); see tsgm.config for the conventions.
"""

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


@dataclass
class MemoryConfig:
    max_image_nodes: int = 100
    max_object_nodes: int = 500
    image_threshold: float = 0.75
    object_threshold: float = 0.8
    co_threshold: float = 0.1
    #: false: the image-only graph (VGM's): no detections reach the builder, localisation by
    #: tau_i alone, as the localisation experiment's no_objects variant
    objects: bool = True


@dataclass
class DrawGraphConfig:
    episodes: str = "test_mini"
    episode_index: int = 25
    encoder: str = "descriptor"
    image_checkpoint: str | None = None
    object_checkpoint: str | None = None
    fit_poses: int = 120
    gif: bool = True
    gif_every: int = 2
    seed: int = 0
    memory: MemoryConfig = field(default_factory=MemoryConfig)


ConfigStore.instance().store(name="draw_graph_schema", node=DrawGraphConfig)


@stage_main("explore")
def explore(cfg: DictConfig) -> dict:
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


def pretrain_object() -> None:
    """tsgm-pretrain-object: object encoder with Supervised Contrastive learning."""
    from tsgm.train.pretrain_object import main

    main()


def pretrain_image() -> None:
    """tsgm-pretrain-image: unsupervised image-similarity encoder (PCL-style)."""
    from tsgm.train.pretrain_image import main

    main()


def train() -> None:
    """tsgm-train: behaviour cloning of the TSGM agent (or a baseline) on collected data."""
    from tsgm.train.bc import main

    main()


def finetune() -> None:
    """tsgm-finetune: recurrent PPO fine-tuning from a BC checkpoint (or from scratch)."""
    from tsgm.rl.ppo import main

    main()


def pipeline() -> None:
    """tsgm-pipeline: collect -> pretrain -> BC -> PPO -> evaluate -> report, one command."""
    from tsgm.pipeline import main

    main()


def report() -> None:
    """tsgm-report: the tables and figures of a set of runs on one Markdown page."""
    from tsgm.viz.report import main

    main()


def evaluate() -> None:
    """tsgm-evaluate: an agent (oracle | random | checkpoint) on a fixed episode set."""
    from tsgm.eval.evaluate import main

    main()


def collect() -> None:
    """tsgm-collect: oracle trajectories in the training houses, as shards + manifest."""
    from tsgm.data.collect import main

    main()


def _graph_encoders(cfg: DictConfig):
    """(image_encoder, object_encoder) callables for the graph builder, by config."""
    import numpy as np
    import torch

    if cfg.encoder == "descriptor":
        from tsgm.models.descriptors import ObjectDescriptor, PanoramaDescriptor
        from tsgm.sim.simulator import Simulator
        from tsgm.sim.splits import split_seeds

        # the mean spectrum comes from training houses, never from the evaluated ones
        sim, rng, rgbs, depths = Simulator(), np.random.default_rng(cfg.seed), [], []
        seeds = split_seeds("train")[:4]
        for seed in seeds:
            house = sim.load_house(seed)
            for x, y in house.navgrid.sample_navigable(rng, house.free_space,
                                                       size=max(1, cfg.fit_poses // len(seeds))):
                pano = sim.render_at(x, y, rng.uniform(-np.pi, np.pi))
                rgbs.append(pano.rgb)
                depths.append(pano.depth)
        sim.close()
        image = PanoramaDescriptor().fit(torch.as_tensor(np.stack(rgbs)),
                                         torch.as_tensor(np.stack(depths)))
        return image, ObjectDescriptor()
    if cfg.encoder == "checkpoint":
        from tsgm.models.encoders import graph_encoders_from_checkpoints

        return graph_encoders_from_checkpoints(cfg.image_checkpoint, cfg.object_checkpoint)
    raise ValueError(f"encoder={cfg.encoder!r}: choose 'descriptor' or 'checkpoint'")


@stage_main("draw_graph")
def draw_graph(cfg: DictConfig) -> dict:
    """Build the graph memory along an oracle episode; draw it (PNG + GIF); metrics.json."""
    import gymnasium as gym
    import torch

    import tsgm.env  # noqa: F401
    from tsgm.memory import GraphBuilder
    from tsgm.utils import write_metrics
    from tsgm.viz.graph_episode import build_graph_along_oracle, draw_graph_episode, save_graph_gif

    out = run_dir()
    image_encoder, object_encoder = _graph_encoders(cfg)
    env = gym.make("tsgm/ImageGoalNav-v0", episodes=cfg.episodes, detector="gt")
    m = cfg.memory
    builder = GraphBuilder(1, m.max_image_nodes, m.max_object_nodes if m.objects else 1,
                           m.image_threshold, m.object_threshold, co_threshold=m.co_threshold,
                           empty_co_passes=not m.objects)
    with torch.no_grad():
        episode = build_graph_along_oracle(env.unwrapped, image_encoder, object_encoder, builder,
                                           episode_index=cfg.episode_index, objects=m.objects)
    house = env.unwrapped.sim.house
    draw_graph_episode(out / "graph.png", house, episode)
    if cfg.gif:
        save_graph_gif(out / "graph.gif", house, episode, every=cfg.gif_every)
    last = episode.frames[-1]
    metrics = {
        "episode_index": cfg.episode_index, "house_seed": episode.house_seed,
        "steps": len(episode.frames) - 1, "image_nodes": len(last.image_positions),
        "object_nodes": len(last.object_positions), "image_edges": len(last.image_edges),
        "localization_accuracy": episode.localization_accuracy,
        "oracle_success": bool(episode.info["success"]),
        "config": plain_config(cfg),
    }
    write_metrics(out, metrics)
    env.close()
    print(f"{metrics['image_nodes']} image nodes, {metrics['object_nodes']} object nodes, "
          f"localisation {metrics['localization_accuracy']:.1%}; wrote {out}/graph.png")
    return metrics
