"""Shortest-path oracle: the expert that collection and behaviour cloning imitate.

:class:`ShortestPathFollower` turns a :class:`~tsgm.sim.navgrid.GeodesicField` into discrete
actions, habitat-style:

1. ``STOP`` once the geodesic distance to the goal is ``<= stop_radius``.
2. Otherwise pick a *waypoint*: follow the field's shortest-path tree from the agent for up to
   ``lookahead`` metres and take the farthest point on it that the agent sees (free segment).
3. Choose a target heading among the headings the agent can reach by whole turns
   (``heading + k * turn_angle``): the one closest to the waypoint bearing (``|error| <=
   turn_angle / 2``) if a forward step there is free and makes geodesic progress; otherwise
   (grazing a wall, turning a tight corner) the reachable heading whose free forward step
   ends closest to the goal by geodesic distance.
4. Turn toward the target heading by the shorter way, or ``MOVE_FORWARD`` once it is reached.

Why it cannot flip-flop: while the agent turns its position is fixed, so the waypoint and the set
of reachable headings (the same lattice shifted by one index per turn) are unchanged, and the
target is the same absolute heading at every call until it is reached; ties are broken toward
the fewest turns, which keeps that choice stable as well. Only actuation noise (turns that are
not exact multiples) can break the lattice argument; for that the follower also remembers its
last turn and refuses to reverse it at the same position -- it moves forward when that is free
and makes progress, and otherwise keeps turning the same way. It never issues a forward step
that it knows to be blocked, so without noise it never collides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tsgm.sim.actions import DEFAULT_FORWARD_STEP, DEFAULT_TURN_ANGLE, Action
from tsgm.sim.motion import ActuationNoise, apply_action, forward_target, wrap_angle
from tsgm.sim.navgrid import GeodesicField, NavGrid

__all__ = ["RolloutResult", "ShortestPathFollower", "rollout_oracle"]

_TIE_EPS = 1e-6  # metres per turn: breaks exact score ties toward the fewest turns


class ShortestPathFollower:
    """Greedy waypoint follower of a geodesic field (see the module docstring).

    Args:
        navgrid: navigable space (collision checks).
        field: geodesic field to the goal, computed on ``navgrid``.
        forward_step: metres per ``MOVE_FORWARD`` (must match the simulator).
        turn_angle: radians per turn (must match the simulator).
        stop_radius: ``STOP`` when the geodesic distance is at most this (metres).
        lookahead: how far (metres of path) ahead waypoints are searched.

    The follower keeps a little state (its last turn) only to guard against noise-induced
    flip-flops; call :meth:`reset` at the start of each episode.
    """

    def __init__(
        self,
        navgrid: NavGrid,
        field: GeodesicField,
        forward_step: float = DEFAULT_FORWARD_STEP,
        turn_angle: float = DEFAULT_TURN_ANGLE,
        stop_radius: float = 0.5,
        lookahead: float = 1.0,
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
        # Offsets -K..K cover the whole circle (both ends are the same heading when 2K*turn=2pi).
        self._k_max = int(math.ceil(math.pi / self.turn_angle - 1e-9))
        self.reset()

    def reset(self) -> None:
        """Forget the anti-flip-flop state (call at the start of an episode)."""
        self._last_position: NDArray[np.float64] | None = None
        self._last_action: Action | None = None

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
        """Number of turns (``+`` left, ``-`` right) to the target heading, then forward.

        ``0`` means move forward now; ``None`` means no forward move is free from here at any
        reachable heading (the agent is boxed in).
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
        score = np.where(free & np.isfinite(dist), dist + _TIE_EPS * np.abs(ks), np.inf)
        if not np.isfinite(score).any():
            return None
        return int(ks[int(np.argmin(score))])

    # -- policy -------------------------------------------------------------------------------

    def next_action(self, position: ArrayLike, heading: float) -> int:
        """The oracle action (an ``int`` :class:`~tsgm.sim.actions.Action` id) at this pose.

        Returns ``STOP`` within ``stop_radius``, and also when the goal is unreachable or the
        agent is boxed in (no reachable heading has a free forward step) -- there is no better
        expert action in those cases.
        """
        q = np.asarray(position, dtype=np.float64).reshape(2)
        d = self.field.distance(q)
        if not math.isfinite(d) or d <= self.stop_radius:
            act = Action.STOP
        else:
            k = self.target_offset(q, heading)
            if k is None:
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
        if not self.success:
            return 0.0
        longest = max(self.path_length, self.start_distance)
        return 1.0 if longest <= 0 else self.start_distance / longest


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
    noise: ActuationNoise | None = None,
    rng: np.random.Generator | None = None,
) -> RolloutResult:
    """Run :class:`ShortestPathFollower` with :func:`~tsgm.sim.motion.apply_action`.

    The episode ends at the first ``STOP`` or after ``max_steps`` actions. ``success`` is the
    task's criterion: the agent called ``STOP`` with geodesic distance ``<= success_distance``
    (1 m in the paper). ``path_length`` sums the distances actually moved.
    """
    follower = ShortestPathFollower(navgrid, field, forward_step, turn_angle, stop_radius, lookahead)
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
        res = apply_action(navgrid, pos, heading, act, forward_step, turn_angle, rng, noise)
        path_length += float(np.linalg.norm(res.position - pos))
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
        success=stopped and final_distance <= success_distance,
        path_length=path_length,
    )
