"""The episode measures of image-goal navigation, one definition each, as small classes in the
manner of habitat-lab's ``Measure``: the env updates them after every reset and step and puts
their values in ``info``; the evaluator and PPO read those keys (:data:`MEASURE_NAMES`); the
oracle's rollout uses the same formulas.

* :class:`DistanceToGoal`: the geodesic distance to the goal now.
* :class:`Success`: STOP called within ``success_distance`` (1 m) of the goal, geodesic.
* :class:`SPL` (Anderson et al. 2018): ``S * l / max(p, l)``, ``l`` the shortest path length,
  ``p`` the path the agent took; 0 until the episode ends.
* :class:`SoftSPL` (habitat-lab): ``(1 - d_T / d_0) * l / max(p, l)`` clipped at 0, ``d_T`` /
  ``d_0`` the final / initial geodesic distance to the goal: progress instead of success; 0
  until the episode ends.
* :class:`Collisions`: the steps that hit a wall so far.
* :class:`ClosestDistance`: the least geodesic distance to the goal so far; :class:`Reached`:
  whether that came within ``success_distance``, i.e. the success a perfect stop rule would
  have had on the same path (habitat's "oracle success"): what separates an agent that never
  got to the goal from one that got there and did not stop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

__all__ = ["MEASURE_NAMES", "SPL", "ClosestDistance", "Collisions", "DistanceToGoal",
           "EpisodeMeasures", "EpisodeProgress", "Measure", "Reached", "SoftSPL", "Success",
           "efficiency", "soft_spl", "spl", "stop_succeeds"]


def stop_succeeds(geodesic_to_goal: float, success_distance: float) -> bool:
    """Whether a STOP at this geodesic distance to the goal is a success."""
    return geodesic_to_goal <= success_distance


def efficiency(shortest: float, path_length: float) -> float:
    """``l / max(p, l)`` (1 for a zero-length episode)."""
    longest = max(path_length, shortest)
    return 1.0 if longest <= 0 else shortest / longest


def spl(success: bool, shortest: float, path_length: float) -> float:
    return float(success) * efficiency(shortest, path_length)


def soft_spl(final_distance: float, start_distance: float, shortest: float,
             path_length: float) -> float:
    progress = max(0.0, 1.0 - final_distance / max(start_distance, 1e-9))
    return progress * efficiency(shortest, path_length)


@dataclass(frozen=True)
class EpisodeProgress:
    """What the measures read: the episode's state after a reset or a step."""

    shortest: float  # l: the episode's geodesic start-goal distance
    start_distance: float  # d_0: geodesic distance to the goal at the start
    distance: float  # geodesic distance to the goal now
    path_length: float  # p: metres walked so far
    collided: bool  # this step hit a wall
    stopped: bool  # the agent called STOP (the episode is over)
    done: bool  # the episode is over (STOP, the step limit or stuck)


class Measure:
    """One episode measure: ``reset`` at the start of an episode, ``update`` after each step;
    ``value`` is its current value (the key :attr:`name` in the env's ``info``)."""

    name: ClassVar[str]

    def __init__(self) -> None:
        self.value: float | bool | int = 0

    def reset(self, p: EpisodeProgress) -> None:
        self.update(p)

    def update(self, p: EpisodeProgress) -> None:
        raise NotImplementedError


class DistanceToGoal(Measure):
    name = "distance_to_goal"

    def update(self, p: EpisodeProgress) -> None:
        self.value = p.distance


class Success(Measure):
    name = "success"

    def __init__(self, success_distance: float = 1.0) -> None:
        super().__init__()
        self.success_distance = float(success_distance)
        self.value = False

    def update(self, p: EpisodeProgress) -> None:
        self.value = bool(p.stopped and stop_succeeds(p.distance, self.success_distance))


class SPL(Measure):
    name = "spl"

    def __init__(self, success: Success) -> None:
        super().__init__()
        self.success = success  # updated before this one (EpisodeMeasures' order)

    def update(self, p: EpisodeProgress) -> None:
        self.value = spl(bool(self.success.value), p.shortest, p.path_length) if p.done else 0.0


class SoftSPL(Measure):
    name = "soft_spl"

    def update(self, p: EpisodeProgress) -> None:
        self.value = (soft_spl(p.distance, p.start_distance, p.shortest, p.path_length)
                      if p.done else 0.0)


class Collisions(Measure):
    name = "collisions"

    def reset(self, p: EpisodeProgress) -> None:
        self.value = 0

    def update(self, p: EpisodeProgress) -> None:
        self.value = int(self.value) + int(p.collided)


class ClosestDistance(Measure):
    name = "closest_distance_to_goal"

    def reset(self, p: EpisodeProgress) -> None:
        self.value = p.distance

    def update(self, p: EpisodeProgress) -> None:
        self.value = min(float(self.value), p.distance)


class Reached(Measure):
    name = "reached"

    def __init__(self, closest: ClosestDistance, success_distance: float = 1.0) -> None:
        super().__init__()
        self.closest = closest  # updated before this one (EpisodeMeasures' order)
        self.success_distance = float(success_distance)
        self.value = False

    def update(self, p: EpisodeProgress) -> None:
        self.value = stop_succeeds(float(self.closest.value), self.success_distance)


class EpisodeMeasures:
    """The standard measures of one env, in dependency order (Success before SPL, the closest
    distance before Reached)."""

    #: measures added after env states were first saved: a state without them restores them
    #: from the step it was saved at (the closest distance becomes the distance then)
    ADDED_LATER = ("closest_distance_to_goal", "reached")

    def __init__(self, success_distance: float = 1.0) -> None:
        success = Success(success_distance)
        closest = ClosestDistance()
        self.measures: list[Measure] = [DistanceToGoal(), success, SPL(success), SoftSPL(),
                                        Collisions(), closest,
                                        Reached(closest, success_distance)]

    def reset(self, p: EpisodeProgress) -> None:
        for m in self.measures:
            m.reset(p)

    def update(self, p: EpisodeProgress) -> None:
        for m in self.measures:
            m.update(p)

    def __getitem__(self, name: str) -> float | bool | int:
        for m in self.measures:
            if m.name == name:
                return m.value
        raise KeyError(f"no measure named {name!r}; the measures are {list(MEASURE_NAMES)}")

    def values(self) -> dict[str, float | bool | int]:
        return {m.name: m.value for m in self.measures}

    def set_values(self, values: dict[str, float | bool | int],
                   progress: EpisodeProgress | None = None) -> None:
        """Restore what :meth:`values` returned (an env resumed mid-episode); measures of
        :attr:`ADDED_LATER` it lacks are reset from ``progress`` (the saved step's)."""
        missing = [m.name for m in self.measures if m.name not in values
                   and (progress is None or m.name not in self.ADDED_LATER)]
        if missing:
            raise ValueError(f"measure values lack {missing}")
        for m in self.measures:
            if m.name in values:
                m.value = values[m.name]
            else:
                m.reset(progress)


#: the keys the standard measures put in the env's info (the evaluator's and PPO's metrics)
MEASURE_NAMES: tuple[str, ...] = (DistanceToGoal.name, Success.name, SPL.name, SoftSPL.name,
                                  Collisions.name, ClosestDistance.name, Reached.name)
