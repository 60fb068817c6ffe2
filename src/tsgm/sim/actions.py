"""Discrete action space of the navigation task.

The order is habitat-lab's (``STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT``) so policies, logged
trajectories and habitat-style tooling agree on the integer ids. The step sizes are the paper's
(Appendix: forward 0.25 m, rotation 10 degrees); ``TURN_LEFT`` is a counter-clockwise turn, i.e.
it *adds* ``DEFAULT_TURN_ANGLE`` to the heading (world frame: heading counter-clockwise from +x).
"""

from __future__ import annotations

import math
import operator
from enum import IntEnum

import numpy as np

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_FORWARD_STEP",
    "DEFAULT_TURN_ANGLE",
    "MOVE_FORWARD",
    "NUM_ACTIONS",
    "STOP",
    "TURN_LEFT",
    "TURN_RIGHT",
    "Action",
    "parse_action",
]


class Action(IntEnum):
    """The four discrete actions, with habitat-lab's integer ids."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


STOP = Action.STOP
MOVE_FORWARD = Action.MOVE_FORWARD
TURN_LEFT = Action.TURN_LEFT
TURN_RIGHT = Action.TURN_RIGHT

NUM_ACTIONS = len(Action)
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in Action)
"""``ACTION_NAMES[i]`` is the name of action id ``i``."""

DEFAULT_FORWARD_STEP = 0.25
"""Metres moved by ``MOVE_FORWARD``."""

DEFAULT_TURN_ANGLE = math.radians(10.0)
"""Radians turned by ``TURN_LEFT`` (+) / ``TURN_RIGHT`` (-)."""


def parse_action(value: object) -> Action:
    """Return ``value`` as an :class:`Action`.

    Accepts anything integer-like (``int``, numpy integers, 0-d integer arrays or tensors,
    :class:`Action`) in ``0..NUM_ACTIONS-1``. Floats, booleans, strings, ``None`` and out-of-range
    ids raise :class:`ValueError` naming the offending value, so a policy bug (e.g. passing
    logits or a float sample) fails loudly instead of being truncated to some action.
    """
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"invalid action {value!r}: expected an integer in 0..{NUM_ACTIONS - 1}")
    try:
        index = operator.index(value)  # int, np.integer, IntEnum, 0-d int arrays/tensors
    except TypeError:
        raise ValueError(
            f"invalid action {value!r}: expected an integer in 0..{NUM_ACTIONS - 1}"
        ) from None
    if not 0 <= index < NUM_ACTIONS:
        raise ValueError(f"invalid action {value!r}: expected an integer in 0..{NUM_ACTIONS - 1}")
    return Action(index)
