"""Exploring expert: an oracle that does not know where the goal is until it has seen it.

The shortest-path oracle (:mod:`tsgm.sim.oracle`) walks straight to the goal from the first
step, because it knows the goal's position. An image-goal agent knows only the goal's image,
and in these procedural houses that image does not point at the goal from afar
(``docs/imitation.md``: a direction probe of the goal image is at chance beyond a room). A
policy cloned from the oracle therefore learns a move pattern, not a search.
:class:`ExplorerExpert` demonstrates a search instead. It keeps what a 360-degree observer
has seen of the house, and acts in two phases:

1. **Search.** The goal has not been in sight yet. Head for the nearest *frontier*: a seen
   navigable cell with an unseen navigable 4-neighbour, nearest in actions (the forward steps
   of its geodesic distance plus the turns to face it), preferring frontiers at least
   ``min_frontier_distance`` away and ignoring pieces of fewer than ``min_frontier_cells``.
   The frontier is followed with the shortest-path follower's controller on a field to that
   cell. It is kept until it stops being a frontier or is reached; then the nearest one is
   chosen again.
2. **Approach.** The goal has been in sight (below). From then on the shortest-path oracle
   itself acts, its STOP rule included.

*Seen* means a navigable cell within ``view_radius`` of a visited position, reached by a
straight ray that crosses no obstacle cell (``rays`` rays a pose, sampled at the grid's
resolution; walls and furniture are opaque). The goal is *in sight* when its cell is seen so
within ``goal_view_radius``. Everything the expert uses is a function of the
positions visited so far, the house's map and the goal point. So it labels any trajectory: its
own, a noisy one, or an agent's own in DAgger, where :meth:`next_action` is called at each
pose the agent reaches. Call :meth:`new_goal` when a new goal begins in the same episode: the
seen map is kept, the approach phase ends.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from tsgm.sim.actions import DEFAULT_FORWARD_STEP, DEFAULT_TURN_ANGLE, Action
from tsgm.sim.navgrid import NavGrid
from tsgm.sim.oracle import ShortestPathFollower

__all__ = ["GOAL_VIEW_RADIUS", "VIEW_RADIUS", "ExplorerExpert"]

VIEW_RADIUS = 3.0  # metres a pose sees for the seen map
GOAL_VIEW_RADIUS = 3.0  # metres within which the goal, in line of sight, counts as in sight


class ExplorerExpert:
    """Frontier search until the goal is in sight, then the shortest-path oracle.

    Args:
        navgrid: the house's navigable space (sight lines and paths).
        goal_follower: the shortest-path oracle to the goal (its field and stop radius), used
            once the goal has been in sight.
        view_radius: metres a pose sees (in line of sight) for the seen map.
        goal_view_radius: the goal counts as in sight within this many metres, in line of sight.
        min_frontier_distance: frontiers nearer than this (geodesic metres) are taken only when
            there is no farther one (a frontier at the agent's feet is one ray's gap).
        min_frontier_cells: frontier pieces (8-connected) of fewer cells are ignored (the
            gaps between two rays, a sliver behind a chair leg).
        rays: sight rays cast from each pose.
        forward_step, turn_angle: the simulator's step (for the frontier follower).
    """

    def __init__(self, navgrid: NavGrid, goal_follower: ShortestPathFollower,
                 view_radius: float = VIEW_RADIUS, goal_view_radius: float = GOAL_VIEW_RADIUS,
                 min_frontier_distance: float = 0.5, min_frontier_cells: int = 5,
                 rays: int = 360,
                 forward_step: float = DEFAULT_FORWARD_STEP,
                 turn_angle: float = DEFAULT_TURN_ANGLE) -> None:
        if not 0 < goal_view_radius <= view_radius:
            raise ValueError(f"need 0 < goal_view_radius ({goal_view_radius}) <= view_radius "
                             f"({view_radius})")
        if rays < 4 or min_frontier_distance < 0:
            raise ValueError(f"need rays >= 4 and min_frontier_distance >= 0, got {rays}, "
                             f"{min_frontier_distance}")
        self.navgrid = navgrid
        self.goal_follower = goal_follower
        self.view_radius = float(view_radius)
        self.goal_view_radius = float(goal_view_radius)
        self.min_frontier_distance = float(min_frontier_distance)
        self.min_frontier_cells = int(min_frontier_cells)
        self.forward_step = float(forward_step)
        self.turn_angle = float(turn_angle)
        angles = np.linspace(0.0, 2 * math.pi, int(rays), endpoint=False)
        radii = np.arange(0.0, self.view_radius + 1e-9, navgrid.resolution)
        self._goal_samples = int(np.searchsorted(radii, self.goal_view_radius, side="right"))
        # (rays, samples, 2) offsets of the sight samples from the pose
        self._ray_offsets = radii[None, :, None] * np.stack([np.cos(angles), np.sin(angles)],
                                                            -1)[:, None, :]
        # world (x, y) of every cell centre, for the bearings of the frontier cost
        self._cell_xy = navgrid.cell_to_world(np.stack(np.indices(navgrid.shape), -1))
        self.seen = np.zeros(navgrid.shape, dtype=bool)
        #: steps the oracle acted before the goal was in sight (no frontier left or reachable)
        self.fallbacks = 0
        self.new_goal()

    # -- state ---------------------------------------------------------------------------------

    def new_goal(self, goal_follower: ShortestPathFollower | None = None) -> None:
        """A new goal (and its oracle); what has been seen stays seen."""
        if goal_follower is not None:
            self.goal_follower = goal_follower
        self.goal_follower.reset()
        self.found = False
        self.target: tuple[int, int] | None = None
        self._follower: ShortestPathFollower | None = None

    def observe(self, position: ArrayLike) -> None:
        """Mark what is seen from ``position``; the goal is found once it is in sight."""
        p = np.asarray(position, dtype=np.float64).reshape(2)
        g = self.navgrid
        rc = g.world_to_cell(p + self._ray_offsets)  # (rays, samples, 2)
        inside = g.in_bounds(rc)
        r = np.where(inside, rc[..., 0], 0)
        c = np.where(inside, rc[..., 1], 0)
        clear = inside & ~g.occupied[r, c]
        visible = np.cumprod(clear, axis=1).astype(bool)  # up to the first obstacle
        mark = visible & g.navigable[r, c]  # the map of where one can go: navigable cells
        self.seen[r[mark], c[mark]] = True
        if not self.found:
            goal = g.world_to_cell(self.goal_follower.field.goal_point)
            near = visible[:, : self._goal_samples]
            self.found = bool(((r[:, : self._goal_samples][near] == goal[0])
                               & (c[:, : self._goal_samples][near] == goal[1])).any())

    def frontier(self) -> NDArray[np.bool_]:
        """Seen navigable cells with an unseen navigable 4-neighbour."""
        nav = self.navgrid.navigable
        unseen = nav & ~self.seen
        pad = np.pad(unseen, 1)
        beside = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
        return nav & self.seen & beside

    # -- acting --------------------------------------------------------------------------------

    def _choose_target(self, position: NDArray[np.float64], heading: float,
                       front: NDArray[np.bool_]) -> bool:
        """The cell of ``front`` (the frontier) nearest in actions (see the module docstring);
        False when no frontier is reachable."""
        front = front.copy()
        if self.min_frontier_cells > 1 and front.any():
            labels, n = ndimage.label(front, structure=np.ones((3, 3), dtype=bool))
            sizes = np.bincount(labels.ravel(), minlength=n + 1)
            front &= sizes[labels] >= self.min_frontier_cells
        if not front.any():
            return False
        dist = self.navgrid.geodesic_field(position).distances  # symmetric: from the agent
        d = np.where(front, dist, np.inf)
        # actions to get there: forward steps plus the turns to face the cell first
        xy = self._cell_xy
        bearing = np.arctan2(xy[..., 1] - position[1], xy[..., 0] - position[0])
        turns = np.abs((bearing - heading + math.pi) % (2 * math.pi) - math.pi)
        cost = d / self.forward_step + turns / self.turn_angle
        far = np.where(d >= self.min_frontier_distance, cost, np.inf)
        pick = far if np.isfinite(far).any() else np.where(np.isfinite(d), cost, np.inf)
        if not np.isfinite(pick).any():
            return False
        r, c = np.unravel_index(int(np.argmin(pick)), pick.shape)
        self.target = (int(r), int(c))
        field = self.navgrid.geodesic_field(self.navgrid.cell_to_world(self.target))
        # stop short of the cell: its frontier is seen before the agent stands on it
        self._follower = ShortestPathFollower(
            self.navgrid, field, forward_step=self.forward_step, turn_angle=self.turn_angle,
            stop_radius=self.forward_step)
        return True

    def next_action(self, position: ArrayLike, heading: float) -> int:
        """The expert's action (an ``int`` :class:`~tsgm.sim.actions.Action` id) at this pose;
        it first marks what the pose sees."""
        p = np.asarray(position, dtype=np.float64).reshape(2)
        self.observe(p)
        front = None if self.found else self.frontier()  # this pose's; fixed until the next
        for _ in range(2):  # a reached target gets one replacement at this pose
            if front is None:
                break
            stale = self.target is None or not front[self.target]
            if stale and not self._choose_target(p, heading, front):
                break  # nothing left to search: the oracle takes over
            assert self._follower is not None
            act = self._follower.next_action(p, heading)
            if act != Action.STOP:
                return act
            self.target, self._follower = None, None
        if not self.found:
            self.fallbacks += 1
        return self.goal_follower.next_action(p, heading)
