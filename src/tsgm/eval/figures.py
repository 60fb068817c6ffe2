"""Trajectory figures of evaluated episodes (``tsgm-evaluate figures=N video=true``).

While an episode is played, :class:`EpisodeTrace` records what the paper's top-down figures
show: the agent path (coloured by time), the start pose (arrow) and the goal (flag) and, for an
agent with a graph memory, its image nodes at the positions where they were created (blue
circles) and its object nodes at their objects (pink triangles). The drawing is
:mod:`tsgm.viz.graph_episode`'s (``draw_graph_episode`` / ``save_graph_gif``); this module only
turns an evaluated episode into the :class:`~tsgm.viz.graph_episode.GraphEpisode` they draw.

Node positions are recorded for the figure only (the agent never sees them): an image node at
the agent pose of the step that created it (:class:`tsgm.memory.NodePositionRecorder`), an
object node at the object of the detection whose feature it holds (the detector reports
instance ids), as ``tsgm-draw-graph`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from tsgm.env.episodes import Episode
from tsgm.memory import GraphState, NodePositionRecorder
from tsgm.sim.house import House
from tsgm.viz.graph_episode import GraphEpisode, GraphFrame, _frame

__all__ = ["EpisodeTrace", "gif_stride"]

_NO_NODES = np.zeros((0, 2))


def gif_stride(num_frames: int, every: int, max_frames: int = 60) -> int:
    """Frames per GIF frame: ``every``, or (``every=0``) about ``max_frames`` frames in all."""
    return every if every > 0 else max(1, -(-num_frames // max_frames))


class EpisodeTrace:
    """One episode's path and (for graph agents) graph memory, step by step.

    Call :meth:`pose` with the info of the reset and of every step, :meth:`graph` after every
    ``act`` that saw this episode's observation (graph agents only), :meth:`finish` with the last
    graph once the episode ended (before the lane is reset), then :meth:`save`."""

    def __init__(self, index: int, episode: Episode, house: House) -> None:
        self.index = index
        self.episode = episode
        self.house = house
        self.poses: list[tuple[tuple[float, float], float]] = []
        self.frames: list[GraphFrame] = []
        self.recorder: NodePositionRecorder | None = None
        self.object_instance: dict[int, int] = {}  # object node -> instance id
        self.instance_position = {o.instance_id: o.position[:2] for o in house.objects}
        self.info: dict[str, Any] = {}

    def pose(self, info: dict[str, Any]) -> None:
        self.poses.append((tuple(info["agent_position"]), float(info["agent_heading"])))
        self.info = info

    def _pose_info(self) -> dict[str, Any]:
        pos, heading = self.poses[-1]
        return {"agent_position": pos, "agent_heading": heading}

    def graph(self, s: GraphState, event: int, object_features: Any,
              instance_ids: np.ndarray) -> None:
        """The graph (one lane: leading dim 1) right after the agent's update at the current
        pose; ``object_features`` is a callable giving the step's detection features (1, K, Do),
        only called when object nodes were added."""
        if self.recorder is None:
            self.recorder = NodePositionRecorder(1, s.image_mask.shape[1], position_dim=2,
                                                 device=s.image_mask.device)
        pos = torch.tensor([self.poses[-1][0]], dtype=torch.float64)
        self.recorder.record(torch.tensor([event]), s.current_node, pos)
        before, after = len(self.object_instance), int(s.num_object_nodes[0])
        if after > before:  # new object nodes hold the feature of the detection that made them
            dets = torch.nn.functional.normalize(object_features()[0].float(), dim=-1)
            for k in range(before, after):
                j = int((dets @ s.object_features[0, k].to(dets)).argmax())
                self.object_instance[k] = int(instance_ids[j])
        self.frames.append(_frame(s, self.recorder, self.object_instance,
                                  self.instance_position, len(self.frames), self._pose_info(),
                                  event))

    def finish(self, s: GraphState | None) -> None:
        """Close the episode: a last frame at the final pose (graph as after the last step)."""
        if s is None or self.recorder is None:  # no graph: one empty frame per pose
            self.frames = [GraphFrame(t, pos, heading, _NO_NODES, _NO_NODES, [], [], -1, 0)
                           for t, (pos, heading) in enumerate(self.poses)]
            return
        self.frames.append(_frame(s, self.recorder, self.object_instance,
                                  self.instance_position, len(self.frames), self._pose_info(),
                                  0))

    def graph_episode(self) -> GraphEpisode:
        ep = self.episode
        return GraphEpisode(ep.house_seed, ep.start_position, ep.start_heading,
                            ep.goal_position, path=np.asarray([p for p, _ in self.poses]),
                            frames=self.frames, info=self.info)

    def title(self, agent: str) -> str:
        ep, info, last = self.episode, self.info, self.frames[-1]
        nodes = (f"; {len(last.image_positions)} image / {len(last.object_positions)} object "
                 "nodes" if self.recorder is not None else "")
        return (f"{agent}: {ep.episode_id} {ep.difficulty}/{ep.path_type}, geodesic "
                f"{ep.geodesic_distance:.1f} m\nsuccess {bool(info['success'])}, SPL "
                f"{info['spl']:.2f}, {info['steps']} steps{nodes}")

    def save(self, out: Path, agent: str, video: bool, every: int = 0) -> list[Path]:
        """``<out>/ep<index>.png`` (and ``.gif``); returns the files written."""
        from tsgm.viz.graph_episode import draw_graph_episode, save_graph_gif

        episode = self.graph_episode()
        stem = out / f"ep{self.index:04d}_{self.episode.episode_id}"
        files = [draw_graph_episode(stem.with_suffix(".png"), self.house, episode,
                                    title=self.title(agent))]
        if video:
            files.append(save_graph_gif(stem.with_suffix(".gif"), self.house, episode,
                                        every=gif_stride(len(episode.frames), every)))
        return files
