"""tsgm-draw-graph: build the graph memory along an oracle episode and draw it (PNG + GIF), with
metrics.json (conf/draw_graph.yaml; docs/memory.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from tsgm.config import plain_config, run_dir, stage_main
from tsgm.memory.graph import GraphConfig


@dataclass
class DrawGraphMemoryConfig(GraphConfig):
    """The graph rules (GraphConfig's fields and defaults) and the graph's variant."""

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
    memory: DrawGraphMemoryConfig = field(default_factory=DrawGraphMemoryConfig)


ConfigStore.instance().store(name="draw_graph_schema", node=DrawGraphConfig)


@stage_main("draw_graph")
def main(cfg: DictConfig) -> dict:
    """Build the graph memory along an oracle episode; draw it (PNG + GIF); metrics.json."""
    import gymnasium as gym
    import torch

    import tsgm.env  # noqa: F401
    from tsgm.memory import GraphBuilder
    from tsgm.models.graph_encoders import graph_encoders
    from tsgm.utils import write_metrics
    from tsgm.viz.graph_episode import build_graph_along_oracle, draw_graph_episode, save_graph_gif

    out = run_dir()
    image_encoder, object_encoder = graph_encoders(cfg.encoder, cfg.image_checkpoint,
                                                   cfg.object_checkpoint, cfg.fit_poses, cfg.seed)
    env = gym.make("tsgm/ImageGoalNav-v0", episodes=cfg.episodes, detector="gt")
    m = cfg.memory
    # objects=false: as TSGMAgent without objects, CO is undefined, localise on images alone
    image_only = {} if m.objects else {"max_object_nodes": 1, "empty_co_passes": True}
    builder = GraphBuilder(1, GraphConfig.from_node(m), **image_only)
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
