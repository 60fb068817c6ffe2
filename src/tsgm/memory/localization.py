"""Localisation accuracy (appendix "Object helps localization").

A step is localised correctly when the image node chosen as the current one (by the graph
builder, or the node with the highest attention score as in the paper) is the valid image node
closest to the agent's true position. Node positions are recorded for evaluation only -- the
policy never sees them. The paper reports 38.5% without object nodes and 68.2% with.

Distances are Euclidean between the given coordinates by default (the appendix says "closest to
the agent location"); pass ``node_distances`` (e.g. geodesic distances) to use another metric.

Revisits (issue 17): most steps of a walk are at a place seen for the first time, where the
newest node is trivially the closest and nothing is being recognised. :class:`RevisitDetector`
marks the steps where the agent is back within ``radius`` of where it stood at least
``min_age`` steps earlier, the same steps for every graph built along one trajectory, and
:meth:`NodePositionRecorder.chance` scores two trivial choices on them: a uniformly random
valid node (its expected correctness) and the newest node.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from tsgm.memory.graph import GraphEvent, store_created_positions

__all__ = ["NodePositionRecorder", "RevisitDetector", "localization_accuracy",
           "localization_correct"]


def localization_correct(
    node_positions: Any,
    chosen_nodes: Any,
    agent_positions: Any,
    node_masks: Any,
    *,
    node_distances: Any = None,
    atol: float = 1e-6,
) -> tuple[Tensor, Tensor]:
    """Per-step correctness of a localisation choice.

    Args:
        node_positions: (..., N, P) position of each image node (ignored if node_distances).
        chosen_nodes: (...) long index of the chosen node; -1 (or an invalid node) is wrong.
        agent_positions: (..., P) true agent position.
        node_masks: (..., N) bool, which nodes exist at that step.
        node_distances: optional (..., N) agent-to-node distances replacing the Euclidean ones.
        atol: a chosen node within ``atol`` of the closest distance counts as closest (ties).

    Leading dims broadcast (e.g. node positions (B, N, P) against a (T, B) rollout).
    Tensors or numpy arrays are accepted.

    Returns:
        ``(correct, evaluable)`` bool tensors of the broadcast leading shape; ``evaluable`` is
        False on steps with no node (they are not counted by ``localization_accuracy``).
    """
    chosen = torch.as_tensor(chosen_nodes, dtype=torch.long)
    mask = torch.as_tensor(node_masks, dtype=torch.bool)
    if node_distances is None:
        pos = torch.as_tensor(node_positions, dtype=torch.float64)
        agent = torch.as_tensor(agent_positions, dtype=torch.float64)
        dist = torch.linalg.vector_norm(pos - agent[..., None, :], dim=-1)
    else:
        dist = torch.as_tensor(node_distances, dtype=torch.float64)
    chosen, mask = chosen.to(dist.device), mask.to(dist.device)
    N = dist.shape[-1]
    lead = torch.broadcast_shapes(dist.shape[:-1], mask.shape[:-1], chosen.shape)
    dist = dist.expand(*lead, N)
    mask = mask.expand(*lead, N)
    chosen = chosen.expand(lead)

    closest = dist.masked_fill(~mask, float("inf")).min(-1).values
    c0 = chosen.clamp(0, N - 1)[..., None]
    chosen_ok = (chosen >= 0) & (chosen < N) & mask.gather(-1, c0).squeeze(-1)
    correct = chosen_ok & (dist.gather(-1, c0).squeeze(-1) <= closest + atol)
    return correct, mask.any(-1)


def localization_accuracy(
    node_positions: Any,
    chosen_nodes: Any,
    agent_positions: Any,
    node_masks: Any,
    step_mask: Any = None,
    *,
    node_distances: Any = None,
    atol: float = 1e-6,
) -> float:
    """Fraction of evaluable steps whose chosen node is the one closest to the agent.

    Same arguments as :func:`localization_correct`, plus ``step_mask`` (...) bool to ignore
    padded steps of a rollout. Returns NaN when no step is evaluable.
    """
    correct, evaluable = localization_correct(
        node_positions, chosen_nodes, agent_positions, node_masks,
        node_distances=node_distances, atol=atol,
    )
    if step_mask is not None:
        evaluable = evaluable & torch.as_tensor(step_mask, dtype=torch.bool).to(evaluable.device)
    n = int(evaluable.sum())
    return float("nan") if n == 0 else float((correct & evaluable).sum()) / n


class NodePositionRecorder:
    """Records where each image node was created, alongside a :class:`GraphBuilder`.

    Call :meth:`record` after every ``GraphBuilder.update`` with its events. A node keeps the
    agent position of the step that created it; re-localising to it later does not move it
    (its feature is refreshed, its place is the same). A slot reused by ``replace_lru`` gets the
    new node's position. Call :meth:`reset` with the same mask as ``GraphBuilder.reset``.
    """

    def __init__(
        self,
        num_envs: int,
        max_image_nodes: int,
        position_dim: int = 3,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        self.positions = torch.zeros(num_envs, max_image_nodes, position_dim, dtype=dtype,
                                     device=device)
        self.mask = torch.zeros(num_envs, max_image_nodes, dtype=torch.bool, device=device)
        #: per node, the lane's step count when it was created (for the newest-node baseline)
        self.created = torch.full((num_envs, max_image_nodes), -1, dtype=torch.long,
                                  device=device)
        self.steps = torch.zeros(num_envs, dtype=torch.long, device=device)

    def reset(self, env_mask: Tensor | None = None) -> None:
        idx: Tensor | slice = slice(None)
        if env_mask is not None:
            idx = torch.as_tensor(env_mask, dtype=torch.bool, device=self.mask.device)
        self.positions[idx] = 0.0
        self.mask[idx] = False
        self.created[idx] = -1
        self.steps[idx] = 0

    def record(self, events: Tensor, current_node: Tensor, agent_positions: Any) -> None:
        """Store the agent position for the envs whose update created a node (current_node)."""
        dev = self.mask.device
        events = events.to(dev)
        pos = torch.as_tensor(agent_positions, dtype=self.positions.dtype).to(dev)
        b = store_created_positions(self.positions, events, current_node, pos)
        node = current_node.to(dev)[b]
        self.mask[b, node] = True
        self.created[b, node] = self.steps[b]
        self.steps += events != int(GraphEvent.INACTIVE)

    def chance(self, agent_positions: Any, atol: float = 1e-6) -> tuple[Tensor, Tensor]:
        """Two trivial choices at this step, ``(random, newest)`` (B,): the expected
        correctness of a uniformly random valid node (the share of valid nodes that are the
        closest), and whether the most recently created node is the closest."""
        pos = torch.as_tensor(agent_positions, dtype=self.positions.dtype).to(self.mask.device)
        dist = torch.linalg.vector_norm(self.positions - pos[:, None], dim=-1)
        dist = dist.masked_fill(~self.mask, float("inf"))
        closest = dist.min(-1, keepdim=True).values
        hits = ((dist <= closest + atol) & self.mask).sum(-1)
        n = self.mask.sum(-1)
        random = torch.where(n > 0, hits / n.clamp(min=1), torch.zeros_like(hits, dtype=dist.dtype))
        newest = self.created.masked_fill(~self.mask, -1).argmax(-1)
        newest = torch.where(n > 0, newest, -1)
        return random.to(torch.float64), self.correct(newest, agent_positions)[0]

    def correct(self, chosen_nodes: Tensor, agent_positions: Any) -> tuple[Tensor, Tensor]:
        """This step's ``(correct, evaluable)`` (B,) for the chosen nodes."""
        return localization_correct(self.positions, chosen_nodes.to(self.mask.device),
                                    agent_positions, self.mask)


class RevisitDetector:
    """Per lane, the positions of its steps so far; :meth:`step` says which lanes are now back
    within ``radius`` (m) of a position they held at least ``min_age`` steps before (a revisit:
    where recognising the place is the task). Built from the trajectory alone, so every graph
    built along it is scored on the same steps."""

    def __init__(self, num_envs: int, radius: float, min_age: int) -> None:
        if radius <= 0 or min_age < 1:
            raise ValueError(f"revisit radius {radius} must be > 0 and min_age {min_age} >= 1")
        self.radius, self.min_age = float(radius), int(min_age)
        self.history: list[list[tuple[float, float]]] = [[] for _ in range(num_envs)]

    def reset(self, lanes: Any = None) -> None:
        for b in range(len(self.history)) if lanes is None else lanes:
            self.history[b] = []

    def step(self, positions: Any, active: Any = None) -> Tensor:
        """Record this step's ``positions`` (B, 2) for the ``active`` lanes; (B,) bool."""
        pos = torch.as_tensor(positions, dtype=torch.float64).reshape(len(self.history), -1)
        act = (torch.ones(len(self.history), dtype=torch.bool) if active is None
               else torch.as_tensor(active, dtype=torch.bool))
        out = torch.zeros(len(self.history), dtype=torch.bool)
        for b in act.nonzero().flatten().tolist():
            h = self.history[b]
            old = h[: max(0, len(h) - self.min_age + 1)]  # steps at least min_age ago
            if old:
                d = torch.linalg.vector_norm(torch.tensor(old) - pos[b, :2], dim=-1)
                out[b] = bool((d <= self.radius).any())
            h.append((float(pos[b, 0]), float(pos[b, 1])))
        return out
