"""Shortest-path oracle: the expert that collection and behaviour cloning imitate.

:class:`ShortestPathFollower` turns a :class:`~tsgm.sim.navgrid.GeodesicField` into discrete
actions, habitat-style:

1. ``STOP`` once the geodesic distance ``d`` to the goal is ``<= stop_radius``.
2. *Waypoint*: follow the field's shortest-path tree from the agent for up to ``lookahead``
   metres and take the farthest point on it that the agent sees (free segment).
3. *Target heading*, among the headings reachable by whole turns (``heading + k *
   turn_angle``): the one within half a turn of the waypoint bearing, if a forward step there
   is free and gets closer to the goal; otherwise (grazing a wall, a tight corner) the
   reachable heading whose free forward step ends closest to the goal by geodesic distance,
   if that step gets closer at all. Turn toward the target the shorter way, or
   ``MOVE_FORWARD`` once it is reached.
4. *Escape search*, when no single forward step gets closer (a squeeze the 0.25 m / 10 degree
   action lattice cannot take head-on): a bounded best-first search over action sequences,
   run with the simulator's own :func:`~tsgm.sim.motion.apply_action`, for a pose at least
   half a step closer; the plan is then executed while the poses match its prediction. If the
   search finds none, the follower returns ``STOP`` (the goal is not reachable for this
   agent from here; episode generation should reject such episodes).

Termination: every forward step of rules 3-4 ends strictly closer to the goal than where the
last escape started or the step began, so positions never cycle. Turning happens in place, so
the waypoint and the lattice of reachable headings stay fixed (shifted by one index per turn)
and the target is the same absolute heading at every call until it is reached: no left-right
flip-flop; ties are broken toward the fewest turns, which keeps that choice stable too. Only
actuation noise (inexact turns) can break the lattice argument, so the follower also remembers
its last turn and never reverses it at the same position -- it moves forward when that is free
and gets closer, and otherwise keeps turning the same way. All forward steps are checked with
the simulator's exact segment test, so without noise the oracle never collides; for the same
reason its actions do not depend on whether blocked moves slide (:mod:`tsgm.sim.motion`).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tsgm.env.measures import spl, stop_succeeds
from tsgm.sim.actions import DEFAULT_FORWARD_STEP, DEFAULT_TURN_ANGLE, Action
from tsgm.sim.motion import ActuationNoise, apply_action, forward_target, wrap_angle
from tsgm.sim.navgrid import GeodesicField, NavGrid

__all__ = ["RolloutResult", "ShortestPathFollower", "rollout_oracle"]

_TIE_EPS = 1e-6  # metres per turn: breaks exact score ties toward the fewest turns
_TURN_COST = 0.01  # metres-equivalent cost of a turn in the escape search


class SupportsNextAction(Protocol):
    """An expert: an action id for a pose."""

    def next_action(self, position: ArrayLike, heading: float) -> int: ...


class ShortestPathFollower:
    """Greedy waypoint follower of a geodesic field (see the module docstring).

    Args:
        navgrid: navigable space (collision checks).
        field: geodesic field to the goal, computed on ``navgrid``.
        forward_step: metres per ``MOVE_FORWARD`` (must match the simulator).
        turn_angle: radians per turn (must match the simulator).
        stop_radius: ``STOP`` when the geodesic distance is at most this (metres).
        lookahead: how far (metres of path) ahead waypoints are searched.
        search_budget: node expansions allowed to one escape search (rule 4).

    The follower keeps a little state (its last turn, a pending escape plan); call
    :meth:`reset` at the start of each episode.
    """

    def __init__(
        self,
        navgrid: NavGrid,
        field: GeodesicField,
        forward_step: float = DEFAULT_FORWARD_STEP,
        turn_angle: float = DEFAULT_TURN_ANGLE,
        stop_radius: float = 0.5,
        lookahead: float = 1.0,
        search_budget: int = 3000,
    ) -> None:
        if field.navgrid is not navgrid:
            raise ValueError("field was computed on a different NavGrid")
        if not (forward_step > 0 and 0 < turn_angle <= math.pi):
            raise ValueError(
                f"need forward_step > 0 and 0 < turn_angle <= pi, got {forward_step}, {turn_angle}"
            )
        self.navgrid = navgrid
        self.field = field
        self.forward_step = float(forward_step)
        self.turn_angle = float(turn_angle)
        self.stop_radius = float(stop_radius)
        self.lookahead = float(lookahead)
        self.search_budget = int(search_budget)
        # Offsets -K..K cover the whole circle (both ends are the same heading when 2K*turn=2pi).
        self._k_max = int(math.ceil(math.pi / self.turn_angle - 1e-9))
        self.reset()

    def reset(self) -> None:
        """Forget the anti-flip-flop state (call at the start of an episode)."""
        self._last_position: NDArray[np.float64] | None = None
        self._last_action: Action | None = None
        # Pending escape plan: (position, heading) expected before each action, and the action.
        self._plan: list[tuple[NDArray[np.float64], float, Action]] = []

    # -- pieces (public for inspection / visualisation) ---------------------------------------

    def waypoint(self, position: ArrayLike) -> NDArray[np.float64] | None:
        """Farthest visible point on the shortest path within ``lookahead``; ``None`` if none."""
        q = np.asarray(position, dtype=np.float64).reshape(2)
        pts = self.field.path(q, max_length=self.lookahead)
        if len(pts) < 2:
            return None
        cand = pts[1:]
        seen = np.flatnonzero(self.navgrid.segments_are_free(q, cand))
        if seen.size == 0:
            return None
        return cand[seen[-1]]

    def _forward_is_useful(self, q: NDArray[np.float64], heading: float, d: float) -> bool:
        """Forward at ``heading`` is free (the simulator's exact check) and gets closer."""
        t = forward_target(q, heading, self.forward_step)
        return self.navgrid.segment_is_free(q, t) and self.field.distance(t) < d

    def target_offset(self, position: ArrayLike, heading: float) -> int | None:
        """Rule 3: turns (``+`` left, ``-`` right) to the target heading, then forward.

        ``0`` means move forward now; ``None`` means no single forward step at any reachable
        heading is free and gets closer to the goal (rule 4 applies).
        """
        q = np.asarray(position, dtype=np.float64).reshape(2)
        d = self.field.distance(q)
        w = self.waypoint(q)
        if w is not None and np.linalg.norm(w - q) > 1e-6:
            err = wrap_angle(math.atan2(w[1] - q[1], w[0] - q[0]) - heading)
            k = int(np.clip(round(err / self.turn_angle), -self._k_max, self._k_max))
            if self._forward_is_useful(q, heading + k * self.turn_angle, d):
                return k
        # Fallback: best free forward step over all reachable headings, by geodesic distance.
        ks = np.arange(-self._k_max, self._k_max + 1)
        hs = heading + ks * self.turn_angle
        targets = q + self.forward_step * np.stack([np.cos(hs), np.sin(hs)], axis=-1)
        free = self.navgrid.segments_are_free(q, targets)
        # "Forward now" must be judged exactly as the simulator will execute it.
        free[ks == 0] = self.navgrid.segment_is_free(
            q, forward_target(q, heading, self.forward_step)
        )
        dist = np.asarray(self.field.distance(targets))
        score = np.where(free & (dist < d), dist + _TIE_EPS * np.abs(ks), np.inf)
        if not np.isfinite(score).any():
            return None
        return int(ks[int(np.argmin(score))])

    def plan_escape(
        self, position: ArrayLike, heading: float
    ) -> list[tuple[NDArray[np.float64], float, Action]] | None:
        """Rule 4: best-first search for a pose at least half a step closer to the goal.

        Returns ``[(position, heading, action), ...]`` -- the pose before each action and the
        action -- or ``None`` if none is found within ``search_budget`` expansions. It is an
        A* search: cost = metres moved (+ 1 cm per turn, to prefer fewer turns), heuristic =
        geodesic distance, so the plan is close to the shortest action sequence that gets
        closer. Poses are deduplicated on a (half-cell, half-turn) lattice.
        """
        q = np.array(position, dtype=np.float64).reshape(2)
        h0 = wrap_angle(heading)
        d0 = self.field.distance(q)
        goal_d = max(d0 - 0.5 * self.forward_step, self.stop_radius)
        res = self.navgrid.resolution

        def key(p: NDArray[np.float64], h: float) -> tuple[int, int, int]:
            return (
                math.floor(p[0] / (0.5 * res)),
                math.floor(p[1] / (0.5 * res)),
                round(h / (0.5 * self.turn_angle)),
            )

        # node: (position, heading, parent index, action that led here); heap: (f, g, index)
        nodes: list[tuple[NDArray[np.float64], float, int, Action | None]] = [(q, h0, -1, None)]
        seen = {key(q, h0)}
        heap: list[tuple[float, float, int]] = [(d0, 0.0, 0)]
        for _ in range(self.search_budget):
            if not heap:
                break
            f_node, g_node, i = heapq.heappop(heap)
            p, h = nodes[i][0], nodes[i][1]
            d_node = f_node - g_node
            for act in (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT):
                r = apply_action(self.navgrid, p, h, act, self.forward_step, self.turn_angle)
                if r.collided:
                    continue
                k = key(r.position, r.heading)
                if k in seen:
                    continue
                seen.add(k)
                if act == Action.MOVE_FORWARD:
                    d_new = self.field.distance(r.position)
                    g_new = g_node + self.forward_step
                else:
                    d_new, g_new = d_node, g_node + _TURN_COST
                if not math.isfinite(d_new):
                    continue
                nodes.append((r.position, r.heading, i, act))
                if d_new <= goal_d:
                    return self._unwind(nodes, len(nodes) - 1)
                heapq.heappush(heap, (g_new + d_new, g_new, len(nodes) - 1))
        return None

    @staticmethod
    def _unwind(
        nodes: list[tuple[NDArray[np.float64], float, int, Action | None]], i: int
    ) -> list[tuple[NDArray[np.float64], float, Action]]:
        plan = []
        while nodes[i][2] >= 0:
            parent = nodes[i][2]
            act = nodes[i][3]
            assert act is not None
            plan.append((nodes[parent][0], nodes[parent][1], act))
            i = parent
        return plan[::-1]

    # -- policy -------------------------------------------------------------------------------

    def next_action(self, position: ArrayLike, heading: float) -> int:
        """The oracle action (an ``int`` :class:`~tsgm.sim.actions.Action` id) at this pose.

        Returns ``STOP`` within ``stop_radius``, and also when the goal is unreachable or the
        escape search (rule 4) finds no way to get closer -- there is no better expert action
        in those cases.
        """
        q = np.asarray(position, dtype=np.float64).reshape(2)
        d = self.field.distance(q)
        if not math.isfinite(d) or d <= self.stop_radius:
            act = Action.STOP
            self._plan = []
        elif self._plan and _same_pose(self._plan[0], q, heading):
            act = self._plan.pop(0)[2]
        else:
            self._plan = []
            k = self.target_offset(q, heading)
            if k is None:
                plan = self.plan_escape(q, heading)
                if plan:
                    act = plan[0][2]
                    self._plan = plan[1:]
                else:
                    act = Action.STOP
            elif k == 0:
                act = Action.MOVE_FORWARD
            else:
                act = Action.TURN_LEFT if k > 0 else Action.TURN_RIGHT
                act = self._no_reversal(q, heading, d, act)
        self._last_position = q.copy()
        self._last_action = act
        return int(act)

    def _no_reversal(self, q: NDArray[np.float64], heading: float, d: float, act: Action) -> Action:
        """Never undo the previous turn at the same position (noise guard, see module doc)."""
        turns = {Action.TURN_LEFT: Action.TURN_RIGHT, Action.TURN_RIGHT: Action.TURN_LEFT}
        if (
            act in turns
            and self._last_action == turns[act]
            and self._last_position is not None
            and np.array_equal(self._last_position, q)
        ):
            if self._forward_is_useful(q, heading, d):
                return Action.MOVE_FORWARD
            return self._last_action
        return act


def _same_pose(
    step: tuple[NDArray[np.float64], float, Action], q: NDArray[np.float64], heading: float
) -> bool:
    """Whether the agent is exactly where the plan expects it (noise-free execution)."""
    return bool(np.array_equal(step[0], q)) and step[1] == wrap_angle(heading)


@dataclass(frozen=True)
class RolloutResult:
    """One oracle episode.

    ``positions[i]`` / ``headings[i]`` are the pose before ``actions[i]``; the last entry is the
    final pose. ``collided[i]`` is whether ``actions[i]`` was a blocked forward move.
    """

    actions: NDArray[np.int64]
    positions: NDArray[np.float64]
    headings: NDArray[np.float64]
    collided: NDArray[np.bool_]
    stopped: bool
    start_distance: float
    final_distance: float
    success: bool
    path_length: float

    @property
    def num_steps(self) -> int:
        """Number of actions taken (``STOP`` included)."""
        return int(self.actions.size)

    @property
    def spl(self) -> float:
        """Success weighted by path length, ``S * l / max(p, l)`` (Anderson et al. 2018)."""
        return spl(self.success, self.start_distance, self.path_length)


def rollout_oracle(
    navgrid: NavGrid,
    field: GeodesicField,
    start_pos: ArrayLike,
    start_heading: float,
    max_steps: int = 500,
    *,
    forward_step: float = DEFAULT_FORWARD_STEP,
    turn_angle: float = DEFAULT_TURN_ANGLE,
    stop_radius: float = 0.5,
    success_distance: float = 1.0,
    lookahead: float = 1.0,
    search_budget: int = 3000,
    noise: ActuationNoise | None = None,
    rng: np.random.Generator | None = None,
    sliding: bool = True,
    expert: SupportsNextAction | None = None,
) -> RolloutResult:
    """Run :class:`ShortestPathFollower` with :func:`~tsgm.sim.motion.apply_action`.

    The episode ends at the first ``STOP`` or after ``max_steps`` actions. ``success`` is the
    task's criterion: the agent called ``STOP`` with geodesic distance ``<= success_distance``
    (1 m in the paper). ``path_length`` sums the distances actually moved. ``sliding`` is the
    motion rule (:func:`~tsgm.sim.motion.apply_action`); the follower itself only plans free
    moves, so it matters only when actuation noise makes a planned move collide.

    ``expert`` acts instead of a follower built from the arguments (e.g. a
    :class:`~tsgm.sim.explorer.ExplorerExpert`); ``field`` still measures the episode.
    """
    follower = expert or ShortestPathFollower(
        navgrid, field, forward_step, turn_angle, stop_radius, lookahead, search_budget
    )
    pos = np.array(start_pos, dtype=np.float64).reshape(2)
    heading = wrap_angle(start_heading)
    positions = [pos]
    headings = [heading]
    actions: list[int] = []
    collided: list[bool] = []
    stopped = False
    path_length = 0.0
    for _ in range(int(max_steps)):
        act = follower.next_action(pos, heading)
        res = apply_action(navgrid, pos, heading, act, forward_step, turn_angle, rng, noise,
                           sliding)
        path_length += res.distance
        pos, heading = res.position, res.heading
        actions.append(act)
        collided.append(res.collided)
        positions.append(pos)
        headings.append(heading)
        if act == Action.STOP:
            stopped = True
            break
    final_distance = float(field.distance(pos))
    return RolloutResult(
        actions=np.array(actions, dtype=np.int64),
        positions=np.array(positions),
        headings=np.array(headings),
        collided=np.array(collided, dtype=bool),
        stopped=stopped,
        start_distance=float(field.distance(positions[0])),
        final_distance=final_distance,
        success=stopped and stop_succeeds(final_distance, success_distance),
        path_length=path_length,
    )
