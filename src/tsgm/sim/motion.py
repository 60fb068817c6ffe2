"""Agent kinematics on a :class:`~tsgm.sim.navgrid.NavGrid`: the four discrete actions.

* ``MOVE_FORWARD`` moves ``forward_step`` metres along the heading. The move is checked as a
  whole with the exact grid test (:meth:`NavGrid.segment_is_free`). A blocked move sets
  ``collided`` and, by default (``sliding=True``, as habitat-sim), **slides along the
  obstacle**: the agent moves up to the contact point (the farthest free point of the move),
  then keeps whichever axis component of the remaining move stays free, as far as it stays
  free. Navigable space is a grid, so every obstacle face is axis-aligned and this is the
  tangential component of the move: a diagonal step into a wall slides along it, a step
  straight into a wall or into a corner stops at the contact point. ``sliding=False`` is the
  old rule: a blocked step leaves the agent where it was.
* ``TURN_LEFT`` / ``TURN_RIGHT`` rotate by ``+turn_angle`` / ``-turn_angle`` in place and never
  collide. ``STOP`` does nothing (ending the episode is the environment's job).
* Optional actuation noise (:class:`ActuationNoise`, off by default) perturbs the forward
  distance and the turn angle with Gaussian noise drawn from the caller's
  :class:`numpy.random.Generator`, so a seeded generator reproduces a trajectory exactly.

Headings are radians counter-clockwise from +x, always returned wrapped to ``(-pi, pi]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tsgm.sim.actions import DEFAULT_FORWARD_STEP, DEFAULT_TURN_ANGLE, Action, parse_action
from tsgm.sim.navgrid import NavGrid

MOTION_VERSION = 2
"""Bumped when the motion rule changes what a step does (recorded with collected data); 2: blocked
forward steps slide."""

__all__ = [
    "MOTION_VERSION",
    "ActuationNoise", "MotionResult", "apply_action", "forward_target", "slide", "wrap_angle"
]


def wrap_angle(angle: float) -> float:
    """Wrap an angle in radians to ``(-pi, pi]``."""
    a = math.fmod(float(angle), 2.0 * math.pi)  # (-2pi, 2pi), exact
    if a <= -math.pi:
        a += 2.0 * math.pi
    elif a > math.pi:
        a -= 2.0 * math.pi
    return a


def forward_target(position: ArrayLike, heading: float, distance: float) -> NDArray[np.float64]:
    """Point ``distance`` metres ahead of ``position`` along ``heading``.

    :func:`apply_action` uses exactly this computation, so a planner that checks
    ``navgrid.segment_is_free(position, forward_target(...))`` gets the simulator's answer.
    """
    pos = np.asarray(position, dtype=np.float64).reshape(2)
    return pos + distance * np.array([math.cos(heading), math.sin(heading)])


@dataclass(frozen=True)
class ActuationNoise:
    """Gaussian actuation noise.

    Attributes:
        forward_std: std (m) of additive noise on the forward distance (clipped so the agent
            never moves backwards).
        turn_std: std (rad) of additive noise on the turn angle.
    """

    forward_std: float = 0.0
    turn_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("forward_std", "turn_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")

    @property
    def active(self) -> bool:
        """Whether any noise is applied."""
        return self.forward_std > 0 or self.turn_std > 0


@dataclass(frozen=True)
class MotionResult:
    """Outcome of one action: the new pose, whether a forward move was blocked, and the
    distance travelled (a slide: to the contact point, then along the obstacle)."""

    position: NDArray[np.float64]
    heading: float
    collided: bool
    distance: float = 0.0


def apply_action(
    navgrid: NavGrid,
    position: ArrayLike,
    heading: float,
    action: object,
    forward_step: float = DEFAULT_FORWARD_STEP,
    turn_angle: float = DEFAULT_TURN_ANGLE,
    rng: np.random.Generator | None = None,
    noise: ActuationNoise | None = None,
    sliding: bool = True,
) -> MotionResult:
    """Apply one discrete action to the pose ``(position, heading)``.

    Args:
        navgrid: navigable space; a forward move must keep the whole segment navigable.
        position: world ``(x, y)``.
        heading: radians counter-clockwise from +x (any value; the result is wrapped).
        action: an action id (see :func:`tsgm.sim.actions.parse_action`); anything else raises
            :class:`ValueError` naming the value.
        forward_step: metres per ``MOVE_FORWARD``.
        turn_angle: radians per turn.
        rng: generator for the noise; required when ``noise`` is active.
        noise: optional :class:`ActuationNoise`.
        sliding: a blocked forward move slides along the obstacle (module docstring);
            ``False``: it does not move at all.

    Returns:
        :class:`MotionResult` with a fresh position array.
    """
    act = parse_action(action)
    pos = np.array(position, dtype=np.float64).reshape(2)
    if not (np.isfinite(pos).all() and math.isfinite(heading)):
        raise ValueError(f"pose must be finite, got position={pos}, heading={heading}")
    forward_std = noise.forward_std if noise is not None else 0.0
    turn_std = noise.turn_std if noise is not None else 0.0
    if (forward_std > 0 or turn_std > 0) and rng is None:
        raise ValueError("actuation noise needs an explicit numpy Generator (rng) to be seeded")

    if act == Action.STOP:
        return MotionResult(pos, wrap_angle(heading), False, 0.0)

    if act in (Action.TURN_LEFT, Action.TURN_RIGHT):
        delta = turn_angle if act == Action.TURN_LEFT else -turn_angle
        if turn_std > 0 and rng is not None:
            delta += float(rng.normal(0.0, turn_std))
        return MotionResult(pos, wrap_angle(heading + delta), False, 0.0)

    # MOVE_FORWARD: the whole segment must be navigable, otherwise it is a collision.
    dist = forward_step
    if forward_std > 0 and rng is not None:
        dist = max(0.0, dist + float(rng.normal(0.0, forward_std)))
    target = forward_target(pos, heading, dist)
    if navgrid.segment_is_free(pos, target):
        return MotionResult(target, wrap_angle(heading), False, dist)
    if not sliding:
        return MotionResult(pos, wrap_angle(heading), True, 0.0)
    contact, end = slide(navgrid, pos, target)
    travelled = float(np.hypot(*(contact - pos)) + np.hypot(*(end - contact)))
    return MotionResult(end, wrap_angle(heading), True, travelled)


_CONTACT_TOLERANCE = 1e-4  # metres: how close to an obstacle the bisection gets


def _free_reach(navgrid: NavGrid, start: NDArray[np.float64], move: NDArray[np.float64]
                ) -> NDArray[np.float64]:
    """The farthest point of ``start -> start + move`` reached before it leaves free space.

    A prefix of a free segment is free, so freedom is monotone in the fraction travelled and
    bisection finds the contact point (to ``_CONTACT_TOLERANCE``, never beyond it)."""
    length = float(np.hypot(*move))
    if length == 0.0:
        return start.copy()
    if navgrid.segment_is_free(start, start + move):
        return start + move
    lo, hi = 0.0, 1.0  # free at lo, blocked at hi
    while (hi - lo) * length > _CONTACT_TOLERANCE:
        mid = 0.5 * (lo + hi)
        if navgrid.segment_is_free(start, start + mid * move):
            lo = mid
        else:
            hi = mid
    return start + lo * move


def slide(navgrid: NavGrid, position: ArrayLike, target: ArrayLike
          ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The contact point and the end point of a blocked move ``position -> target`` that
    slides (module docstring).

    The move goes to the contact point; of the rest, the x-only and the y-only component are
    each followed as far as they stay free, and the longer of the two is kept (the one along
    the obstacle face; the other is the blocked, normal one)."""
    pos = np.asarray(position, dtype=np.float64).reshape(2)
    contact = _free_reach(navgrid, pos, np.asarray(target, dtype=np.float64) - pos)
    rest = np.asarray(target, dtype=np.float64) - contact
    best = contact
    for component in (np.array([rest[0], 0.0]), np.array([0.0, rest[1]])):
        end = _free_reach(navgrid, contact, component)
        if np.hypot(*(end - contact)) > np.hypot(*(best - contact)):
            best = end
    return contact, best
