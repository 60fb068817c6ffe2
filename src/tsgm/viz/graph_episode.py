"""Build the graph memory along an oracle episode and draw it as in the paper's figures: image
nodes as blue circles at the positions where they were created, object nodes as pink triangles
at their objects, edges between them, the agent path coloured by time; and a GIF of the graph
growing step by step.

Node positions are recorded for drawing and for the localisation metric only (the policy never
sees them). An object node is drawn at the object it was created from: the ground-truth
detector reports instance ids, and a new object node is matched to the detection whose feature
it holds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tsgm.memory import GraphBuilder, GraphEvent, NodePositionRecorder


@dataclass
class GraphFrame:
    """The graph after one step (numpy, for drawing)."""

    step: int
    agent_position: tuple[float, float]
    agent_heading: float
    image_positions: np.ndarray  # (n, 2)
    object_positions: np.ndarray  # (m, 2)
    image_edges: list[tuple[int, int]]
    image_object_edges: list[tuple[int, int]]
    current: int
    event: int


@dataclass
class GraphEpisode:
    house_seed: int
    start: tuple[float, float]
    start_heading: float
    goal: tuple[float, float]
    path: np.ndarray
    frames: list[GraphFrame] = field(default_factory=list)
    localization_correct: list[bool] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def localization_accuracy(self) -> float:
        return float(np.mean(self.localization_correct)) if self.localization_correct else 0.0


def _obs_tensors(obs: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(obs[f"{prefix}{k}"])[None] for k in
            ("rgb", "depth", "det_boxes", "det_categories", "det_scores", "det_mask",
             "det_instance_ids")}


def build_graph_along_oracle(env, image_encoder, object_encoder, builder: GraphBuilder,
                             episode_index: int = 0, max_steps: int = 500,
                             objects: bool = True) -> GraphEpisode:
    """Run the oracle on one episode of ``env`` (unwrapped ImageGoalNavEnv, ground-truth
    detector) and build the graph with the given encoders. ``image_encoder(rgb, depth)`` ->
    (1, Di); ``object_encoder(rgb, boxes, mask)`` -> (1, K, Do). ``objects=False``: the
    image-only graph, the builder sees one always-masked detection slot per step (give it a
    builder with ``empty_co_passes=True``)."""
    obs, info = env.reset(options={"episode_index": episode_index})
    ep = env.episode
    house = env.sim.house
    positions = {o.instance_id: o.position[:2] for o in house.objects}
    builder.reset()
    recorder = NodePositionRecorder(1, builder.config.max_image_nodes, position_dim=2)
    object_instance: dict[int, int] = {}
    out = GraphEpisode(house.seed, ep.start_position, ep.start_heading, ep.goal_position,
                       path=np.zeros((0, 2)))
    path = [info["agent_position"]]
    done, step = False, 0
    while True:
        t = _obs_tensors(obs)
        img = image_encoder(t["rgb"], t["depth"])
        mask = t["det_mask"].bool()
        objf = object_encoder(t["rgb"], t["det_boxes"], mask, depth=t["depth"])
        before = int(builder.state.num_object_nodes[0]) if step > 0 else 0
        if objects:
            events = builder.update(img, objf, t["det_categories"], t["det_scores"], mask)
        else:
            events = builder.update(img, objf[:, :1], t["det_categories"][:, :1],
                                    t["det_scores"][:, :1], torch.zeros_like(mask[:, :1]))
        s = builder.state
        pos = torch.tensor([info["agent_position"]], dtype=torch.float64)
        recorder.record(events, s.current_node, pos)
        # new object nodes hold the (normalised) feature of the detection that made them
        after = int(s.num_object_nodes[0])
        if after > before:
            dets = torch.nn.functional.normalize(objf[0], dim=-1)
            for k in range(before, after):
                j = int((dets @ s.object_features[0, k]).argmax())
                object_instance[k] = int(t["det_instance_ids"][0, j])
        correct, evaluable = recorder.correct(s.current_node, pos)
        if bool(evaluable[0]):
            out.localization_correct.append(bool(correct[0]))
        out.frames.append(_frame(s, recorder, object_instance, positions, step, info,
                                 int(events[0])))
        if done or step >= max_steps:
            break
        obs, _, term, trunc, info = env.step(env.oracle_action())
        path.append(info["agent_position"])
        done = term or trunc
        step += 1
    out.path = np.asarray(path)
    out.info = info
    return out


def _frame(s, recorder: NodePositionRecorder, object_instance: dict[int, int],
           positions: dict[int, tuple[float, float]], step: int, info: dict,
           event: int) -> GraphFrame:
    n = int(s.num_image_nodes[0])
    m = int(s.num_object_nodes[0])
    a_im = s.A_im[0, :n, :n].cpu().numpy()
    rows, cols = np.nonzero(np.triu(a_im, 1))
    node_objects = s.node_objects[0, :n].cpu().numpy()
    io_edges = [(i, int(k)) for i in range(n) for k in node_objects[i] if k >= 0]
    obj_pos = np.array([positions.get(object_instance.get(k, -1), (np.nan, np.nan))
                        for k in range(m)]).reshape(-1, 2)
    return GraphFrame(
        step=step, agent_position=tuple(info["agent_position"]),
        agent_heading=float(info["agent_heading"]),
        image_positions=recorder.positions[0, :n].cpu().numpy().copy(),
        object_positions=obj_pos, image_edges=list(zip(rows.tolist(), cols.tolist(),
                                                       strict=True)),
        image_object_edges=io_edges, current=int(s.current_node[0]), event=event,
    )


def draw_graph_episode(path: str | Path, house, episode: GraphEpisode, upto: int | None = None,
                       title: str | None = None, dpi: int = 120) -> Path:
    """One PNG: house, path (coloured by time) up to frame ``upto``, start/goal, the graph."""
    import matplotlib.pyplot as plt

    from tsgm.viz.topdown import draw_graph, draw_house, draw_path, draw_start_goal

    frame = episode.frames[-1 if upto is None else upto]
    k = len(episode.frames) if upto is None else upto + 1
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * house.height / max(house.width, 1) * 0.85 + 0.5))
    draw_house(ax, house, legend=False)
    draw_path(ax, episode.path[:k])
    draw_start_goal(ax, episode.start, episode.start_heading, episode.goal)
    draw_graph(ax, frame.image_positions, frame.object_positions, frame.image_edges,
               frame.image_object_edges, current=frame.current)
    ax.set_title(title or f"step {frame.step}: {len(frame.image_positions)} image nodes, "
                 f"{len(frame.object_positions)} object nodes", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_graph_gif(path: str | Path, house, episode: GraphEpisode, every: int = 2,
                   fps: int = 6) -> Path:
    """A GIF of the graph growing along the episode (every ``every``-th step, and the last)."""
    import tempfile

    import imageio.v2 as imageio

    idx = list(range(0, len(episode.frames), every))
    if idx[-1] != len(episode.frames) - 1:
        idx.append(len(episode.frames) - 1)
    images = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in idx:
            png = draw_graph_episode(Path(tmp) / f"{i:04d}.png", house, episode, upto=i, dpi=70)
            images.append(imageio.imread(png))
    shape = images[0].shape
    images = [im[: shape[0], : shape[1]] for im in images]
    path = Path(path)
    imageio.mimsave(path, images, duration=1.0 / fps, loop=0)
    return path


__all__ = ["GraphEpisode", "GraphEvent", "build_graph_along_oracle", "draw_graph_episode",
           "save_graph_gif"]
